//! The vehicle seam of the mission executor (docs/daemon.md#the-mission-loop): what the mission loop asks of a drone.
//!
//! Its methods read like the paper's pseudo-code. Implementations: [`sim::SimVehicle`] flies the
//! flight model in virtual time; [`mavlink::MavlinkVehicle`] drives a PX4 or ArduPilot autopilot.

pub mod mavlink;
pub mod sim;

use std::fmt;
use std::future::Future;

use serde::{Deserialize, Serialize};

use crate::plan::Waypoint;

/// Why a vehicle step failed. The mission is aborted with this as its reason.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum VehicleError {
    /// The step is not possible in the vehicle's current state (e.g. goto while on the ground).
    #[error("vehicle cannot {step}: {why}")]
    InvalidState { step: &'static str, why: String },
    /// The autopilot refused a command, or never answered it.
    #[error("{step}: {why}")]
    Refused { step: &'static str, why: String },
    /// A step did not finish in the time the flight model allows.
    #[error("{step}: not done after {secs:.0} s{}", if *.vehicle_clock { " of the vehicle's clock" } else { "" })]
    Timeout { step: &'static str, secs: f64, vehicle_clock: bool },
    /// No heartbeat from the autopilot for too long: stop commanding.
    #[error("link lost: no autopilot heartbeat for {secs:.1} s")]
    LinkLost { secs: f64 },
    /// Somebody else took control (pilot, failsafe): never take it back in this mission.
    #[error("control taken away: {0}")]
    Overridden(String),
    #[error("link: {0}")]
    Link(String),
}

/// What to make the vehicle do when the agent gives up a mission (docs/daemon.md#safety-and-failure-behaviour).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum AbortAction {
    /// Stop and hover where it is.
    Hold,
    /// Return to launch and land.
    #[default]
    Rtl,
    /// Land where it is.
    Land,
}

impl fmt::Display for AbortAction {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            AbortAction::Hold => "hold",
            AbortAction::Rtl => "rtl",
            AbortAction::Land => "land",
        })
    }
}

/// What a flight mode means for the agent (docs/daemon.md#never-abandoning-the-vehicle;
/// each autopilot sorts its own modes).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ModeKind {
    /// A mode the agent leaves the vehicle in while it flies a mission (ArduCopter's GUIDED, PX4's
    /// AUTO.LOITER and AUTO.TAKEOFF).
    Own,
    /// Returning to launch: the autopilot flies home and lands by itself.
    Returning,
    /// Landing where it is.
    Landing,
    /// Holding in a mode that is not the agent's own (ArduCopter's LOITER, BRAKE): the agent's last
    /// resort when returning and landing are refused, or a pilot's.
    Holding,
    /// Anything else: somebody flies it.
    Other,
}

/// Refuses a cruise speed for [`Vehicle::set_speed`] that is not a positive number of m/s.
pub(crate) fn check_speed(speed: Option<f64>) -> Result<(), VehicleError> {
    match speed.filter(|v| !(v.is_finite() && *v > 0.0)) {
        Some(v) => Err(VehicleError::InvalidState { step: "change speed", why: format!("{v} m/s is not a speed") }),
        None => Ok(()),
    }
}

/// A drone the mission executor can fly.
pub trait Vehicle: Send {
    /// Seconds on the vehicle's clock: virtual in the simulator, the autopilot's own time since boot
    /// on a real vehicle (so that a simulator run faster than real time measures its own time).
    fn now(&self) -> f64;

    /// Checks the vehicle is disarmed on the ground, arms it and climbs to `altitude` metres above
    /// home; returns once there, with [`Vehicle::now`] at the moment it armed. A vehicle already
    /// armed or in the air is refused: it is not the agent's to take.
    fn arm_and_takeoff(&mut self, altitude: f64) -> impl Future<Output = Result<f64, VehicleError>> + Send;

    /// Starts flying to `target`, replacing any target being flown to; returns at once.
    fn goto(&mut self, target: &Waypoint) -> impl Future<Output = Result<(), VehicleError>> + Send;

    /// Changes the horizontal cruise speed to `speed` m/s (`None`: back to the configured cruise
    /// speed), at once, also in the middle of a leg: the vehicle keeps its target and speeds up or
    /// slows down. Later legs fly at that speed too.
    fn set_speed(&mut self, speed: Option<f64>) -> impl Future<Output = Result<(), VehicleError>> + Send;

    /// Returns once the vehicle has arrived at the last target given to [`Vehicle::goto`].
    fn wait_arrival(&mut self) -> impl Future<Output = Result<(), VehicleError>> + Send;

    /// Lands where it is and disarms; returns once disarmed on the ground, with [`Vehicle::now`] at
    /// the moment it disarmed.
    fn land_and_disarm(&mut self) -> impl Future<Output = Result<f64, VehicleError>> + Send;

    /// Gives up the mission: commands `action` if the agent still has control, and stops commanding.
    fn abort(&mut self, action: AbortAction) -> impl Future<Output = Result<(), VehicleError>> + Send;

    /// Resolves as soon as the agent must stop commanding — somebody else took control, the
    /// vehicle disarmed, the link is lost, a critical status — with the reason; pending while all
    /// is well. The mission loop watches it through every wait that is not the vehicle's own
    /// (sensing, processing, the action), so that payload work is cancelled at once.
    fn control_lost(&self) -> impl Future<Output = VehicleError> + Send;

    /// Tells whoever watches the vehicle (the ground station) what the agent is doing, in a line of
    /// at most a few dozen characters. Best effort: nothing waits for it.
    fn report(&mut self, text: &str) -> impl Future<Output = ()> + Send;

    /// The battery left, %, if the vehicle reports it (docs/battery.md).
    fn battery(&self) -> Option<f64> {
        None
    }
}
