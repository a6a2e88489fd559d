//! The simulated payload: sensing, processing and action take the plan's `senseT`, `procT` and
//! `actT` of virtual time, and events come from a per-point probability map (drawn with a seed) or
//! from a replayed [`EventTrace`].
//!
//! Draws are seeded by `(seed, mission index)`, so mission 4 has the same events whether it is flown
//! in one run of 4 missions or in a second run after 3: a continued run is the same experiment.

use std::sync::Arc;

use rand::rngs::ChaCha8Rng;
use rand::{RngExt, SeedableRng};

use crate::clock::VirtualClock;
use crate::payload::{Capture, Payload, PayloadError};
use crate::plan::{Timing, Waypoint};
use crate::seed::mission_seed;
use crate::trace::EventTrace;

/// The true event probability of every point for mission `k` (counted from 1), which only a
/// simulation knows: what the knowledgeable reference is built with.
pub type Truth = Arc<dyn Fn(u64) -> Option<Vec<f64>> + Send + Sync>;

/// Where simulated events come from.
#[derive(Debug, Clone, PartialEq)]
pub enum EventSource {
    /// Each point `i` has an event with probability `p[i]`, drawn independently per mission.
    Probabilities { p: Vec<f64>, seed: u64 },
    /// Mission `k` has exactly the events of row `k` of the trace.
    Trace(EventTrace),
    /// The evaluation's replay: mission `k` has the events of row `k`, drawn from the probabilities
    /// of row `k`, which the knowledgeable reference is told.
    Replay { events: Arc<Vec<Vec<bool>>>, truth: Arc<Vec<Vec<f64>>> },
}

impl EventSource {
    /// The true probabilities behind the events, per mission, for the knowledgeable reference: a
    /// replayed trace has none.
    pub fn truth(&self) -> Option<Truth> {
        match self {
            EventSource::Probabilities { p, .. } => {
                let p = p.clone();
                Some(Arc::new(move |_| Some(p.clone())))
            }
            EventSource::Trace(_) => None,
            EventSource::Replay { truth, .. } => {
                let truth = truth.clone();
                Some(Arc::new(move |mission| row(&truth, mission).ok().cloned()))
            }
        }
    }
}

/// Draws one mission's events from per-point probabilities.
pub fn draw_events(p: &[f64], seed: u64, mission: u64) -> Vec<bool> {
    let mut rng = ChaCha8Rng::seed_from_u64(mission_seed(seed, mission));
    p.iter().map(|&p| rng.random::<f64>() < p).collect()
}

/// A probability map or event trace that does not fit the plan.
#[derive(Debug, thiserror::Error)]
#[error("{file}: {problem}")]
pub struct SimInputError {
    pub file: std::path::PathBuf,
    pub problem: String,
}

/// Reads a probability map: a JSON array with one probability per point of interest, in route order.
pub fn load_prob_map(path: &std::path::Path, points: usize) -> Result<Vec<f64>, SimInputError> {
    let fail = |problem: String| SimInputError { file: path.into(), problem };
    let text =
        crate::files::read_text(path, crate::files::limit::PROB_MAP).map_err(|e| fail(format!("cannot read: {e}")))?;
    let p: Vec<f64> = serde_json::from_str(&text).map_err(|e| fail(format!("not a JSON array of numbers: {e}")))?;
    if p.len() != points {
        return Err(fail(format!("{} probabilities for {points} points of interest", p.len())));
    }
    if let Some((i, v)) = p.iter().enumerate().find(|(_, v)| !(0.0..=1.0).contains(*v)) {
        return Err(fail(format!("[{i}]: {v} is not a probability (0..=1)")));
    }
    Ok(p)
}

/// Checks a trace names the plan's points, in the plan's order.
pub fn check_trace(path: &std::path::Path, trace: &EventTrace, ids: &[String]) -> Result<(), SimInputError> {
    if trace.points == ids {
        return Ok(());
    }
    let problem = match trace.points.iter().zip(ids).position(|(a, b)| a != b) {
        Some(k) => format!("line 1: column {} is {:?}, the plan's point there is {:?}", k + 2, trace.points[k], ids[k]),
        None => format!("line 1: {} points, the plan has {}", trace.points.len(), ids.len()),
    };
    Err(SimInputError { file: path.into(), problem })
}

/// Row `mission` (counted from 1) of per-mission data.
fn row<T>(rows: &[T], mission: u64) -> Result<&T, PayloadError> {
    usize::try_from(mission).ok().and_then(|m| m.checked_sub(1)).and_then(|k| rows.get(k)).ok_or_else(|| {
        PayloadError::NoEvents(format!("the event trace has {} missions; mission {mission} has no row", rows.len()))
    })
}

/// A payload simulated in virtual time.
#[derive(Debug)]
pub struct SimPayload {
    clock: VirtualClock,
    timing: Timing,
    source: EventSource,
    events: Vec<bool>,
    mission: u64,
}

impl SimPayload {
    pub fn new(clock: VirtualClock, timing: Timing, source: EventSource) -> Self {
        SimPayload { clock, timing, source, events: Vec::new(), mission: 0 }
    }

    /// This mission's events (after [`Payload::begin_mission`]).
    pub fn events(&self) -> &[bool] {
        &self.events
    }
}

impl Payload for SimPayload {
    type Processing = std::pin::Pin<Box<dyn Future<Output = Result<bool, PayloadError>> + Send>>;

    fn begin_mission(&mut self, mission: u64) -> Result<(), PayloadError> {
        self.mission = mission;
        self.events = match &self.source {
            EventSource::Probabilities { p, seed } => draw_events(p, *seed, mission),
            EventSource::Trace(trace) => row(&trace.missions, mission)?.clone(),
            EventSource::Replay { events, .. } => row(events, mission)?.clone(),
        };
        Ok(())
    }

    async fn sense(&mut self, _point: usize, _at: &Waypoint) -> Result<Capture, PayloadError> {
        self.clock.advance_by(self.timing.sense_t);
        Ok(Capture::default())
    }

    fn start_processing(&mut self, point: usize, _capture: Capture) -> Self::Processing {
        let ready_at = self.clock.now() + self.timing.proc_t;
        let clock = self.clock.clone();
        let event = self.events.get(point).copied().ok_or_else(|| {
            PayloadError::NoEvents(format!("no simulated event for point {point}: begin_mission was not called"))
        });
        Box::pin(async move {
            clock.advance_to(ready_at);
            event
        })
    }

    async fn act(&mut self, _point: usize, _at: &Waypoint) -> Result<(), PayloadError> {
        self.clock.advance_by(self.timing.act_t);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn draws_are_reproducible_per_mission_and_follow_p() {
        let p = vec![0.3; 10_000];
        let a = draw_events(&p, 7, 4);
        assert_eq!(a, draw_events(&p, 7, 4));
        assert_ne!(a, draw_events(&p, 7, 5));
        assert_ne!(a, draw_events(&p, 8, 4));
        let rate = a.iter().filter(|&&e| e).count() as f64 / p.len() as f64;
        assert!((rate - 0.3).abs() < 0.02, "{rate}");
        assert!(draw_events(&[0.0, 1.0], 1, 1) == [false, true]);
    }

    #[test]
    fn a_trace_shorter_than_the_missions_is_an_error_not_a_panic() {
        let trace = EventTrace { points: vec!["a".into()], missions: vec![vec![true]] };
        let mut payload = SimPayload::new(VirtualClock::new(), Timing::default(), EventSource::Trace(trace));
        assert!(payload.begin_mission(1).is_ok());
        assert_eq!(payload.events(), [true]);
        assert!(payload.begin_mission(2).unwrap_err().to_string().contains("has 1 missions"));
        assert!(payload.begin_mission(0).is_err());
        assert!(EventSource::Trace(EventTrace { points: vec![], missions: vec![] }).truth().is_none());
    }
}
