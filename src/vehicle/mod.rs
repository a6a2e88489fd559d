//! The vehicle seam of the mission executor (SPEC §4): what the mission loop asks of a drone.
//!
//! Its methods read like the paper's pseudo-code. Implementations: [`sim::SimVehicle`] flies the
//! flight model in virtual time; the MAVLink vehicle drives a PX4 or ArduPilot autopilot.

pub mod sim;

use std::future::Future;

use crate::plan::Waypoint;

/// Why a vehicle step failed. The mission is aborted with this as its reason.
#[derive(Debug, thiserror::Error)]
pub enum VehicleError {
    /// The step is not possible in the vehicle's current state (e.g. goto while on the ground).
    #[error("vehicle cannot {step}: {why}")]
    InvalidState { step: &'static str, why: String },
}

/// A drone the mission executor can fly.
pub trait Vehicle: Send {
    /// Seconds on the mission clock: virtual in the simulator, monotonic wall time on a real vehicle.
    fn now(&self) -> f64;

    /// Arms and climbs to `altitude` metres above home; returns once there.
    fn arm_and_takeoff(&mut self, altitude: f64) -> impl Future<Output = Result<(), VehicleError>> + Send;

    /// Starts flying to `target`, replacing any target being flown to; returns at once.
    fn goto(&mut self, target: &Waypoint) -> impl Future<Output = Result<(), VehicleError>> + Send;

    /// Returns once the vehicle has arrived at the last target given to [`Vehicle::goto`].
    fn wait_arrival(&mut self) -> impl Future<Output = Result<(), VehicleError>> + Send;

    /// Lands where it is and disarms; returns once disarmed on the ground.
    fn land_and_disarm(&mut self) -> impl Future<Output = Result<(), VehicleError>> + Send;
}
