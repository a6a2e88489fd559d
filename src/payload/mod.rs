//! The payload seam of the mission executor (docs/daemon.md#the-mission-loop, docs/daemon.md#the-payload-commands): sense at a point, process the data
//! concurrently with the flight, act on an event.
//!
//! Implementations: [`sim::SimPayload`] draws events from a probability map or replays an event
//! trace in virtual time; [`command::CommandPayload`] runs the operator's programs.

pub mod command;
pub mod ready;
pub mod sim;

use std::future::Future;
use std::path::PathBuf;

use crate::plan::Waypoint;

/// Why a payload step failed. Processing failures are recorded but never learned from.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PayloadError {
    /// The simulated events ran out (an event trace shorter than the missions flown).
    #[error("{0}")]
    NoEvents(String),
    /// A payload command cannot run (its program is missing, the output folder unwritable).
    #[error(transparent)]
    NotReady(#[from] ready::NotReady),
    /// Sensing or processing failed at this many points in a row: the mission flies blind.
    #[error(
        "{count} points in a row whose sensing or processing failed (payload.max_consecutive_failures), the last: {last}"
    )]
    KeepsFailing { count: usize, last: String },
    /// An external sense/process/act command failed, hung, or printed something unreadable.
    #[error("{step}: {why}")]
    Command {
        step: &'static str,
        why: String,
        /// Whether the mission should act as if processing had found an event (configured).
        assume_event: bool,
    },
}

impl PayloadError {
    /// Whether the configured policy is to treat this failure as an event (act, to be safe). Either
    /// way nothing is learned from it.
    pub fn assume_event(&self) -> bool {
        matches!(self, PayloadError::Command { assume_event: true, .. })
    }
}

/// What sensing produced, handed to processing.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Capture {
    /// Where the sensed data was written, when it was written to a file.
    pub path: Option<PathBuf>,
}

/// The sensing, processing and action at points of interest.
pub trait Payload: Send {
    /// A processing run in flight; resolves to whether it found an event.
    type Processing: Future<Output = Result<bool, PayloadError>> + Send + 'static;

    /// Prepares for mission number `mission` (counted from 1 across runs).
    fn begin_mission(&mut self, mission: u64) -> Result<(), PayloadError>;

    /// Whether the payload can run at all, checked on the ground before every mission
    /// (docs/daemon.md#before-arming): what was found, one line each. `next` is the mission about
    /// to begin (not one continued between flights), whose outputs must not exist yet.
    fn ready(&self, _next: Option<u64>) -> Result<Vec<String>, PayloadError> {
        Ok(Vec::new())
    }

    /// After how many points in a row whose sensing or processing failed the mission is given up
    /// (docs/daemon.md#the-payload-commands); `None`: never.
    fn failures_allowed(&self) -> Option<usize> {
        None
    }

    /// Names where this run's outputs go: the plan (its state folder's name) and the method, so
    /// that two plans or methods with the same point ids never write into each other's folders.
    fn outputs_for(&mut self, _plan: &str, _method: &str) {}

    /// Takes over the daemon's state directory `state_dir`: what an earlier run left running (it
    /// was killed mid-command) is killed, and what this one starts is recorded there. Says what was
    /// killed. Nothing to do for a payload that starts no processes.
    fn take_over(&mut self, _state_dir: &std::path::Path) -> Vec<String> {
        Vec::new()
    }

    /// Senses at point of interest `point` (index into the route's points), while hovering there.
    fn sense(&mut self, point: usize, at: &Waypoint) -> impl Future<Output = Result<Capture, PayloadError>> + Send;

    /// Starts processing a capture; runs concurrently with whatever the vehicle does next.
    fn start_processing(&mut self, point: usize, capture: Capture) -> Self::Processing;

    /// Performs the follow-up action at `point` after an event, while hovering there.
    fn act(&mut self, point: usize, at: &Waypoint) -> impl Future<Output = Result<(), PayloadError>> + Send;
}
