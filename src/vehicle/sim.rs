//! The simulated vehicle: flies docs/methods.md#the-flight-model's flight model ([`Motion`]) in virtual time.
//!
//! Arrival moves the shared [`VirtualClock`] to the arrival time, so no real time passes and the
//! simulated mission time equals docs/methods.md#the-mission-and-its-time's closed form.
//!
//! It can also fly otherwise than the configured model ([`SimFlight`]: its own constants and a
//! hold on arrival), as a real vehicle does, to show what the calibration (docs/calibration.md) is
//! for.

use serde::{Deserialize, Serialize};

use crate::check::{FieldError, Validate};
use crate::clock::VirtualClock;
use crate::flight::FlightModel;
use crate::geo::Enu;
use crate::motion::Motion;
use crate::plan::Waypoint;
use crate::vehicle::{AbortAction, Vehicle, VehicleError, check_speed};

/// One line of the simulated track: what happened, when, and where.
#[derive(Debug, Clone, PartialEq)]
pub struct TrackPoint {
    pub t: f64,
    pub what: &'static str,
    pub target: String,
    pub at: Enu,
}

/// `[sim.vehicle]`: how the simulated vehicle really flies, when not as the configured `[flight]`
/// model the decisions assume.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimFlight {
    /// Its own flight constants (`[sim.vehicle.flight]`; a key left out takes `[flight]`'s
    /// default); unset: the configured model.
    pub flight: Option<FlightModel>,
    /// Seconds it takes on each arrival at a waypoint, after it has stopped, before it counts as
    /// arrived (a real autopilot settles, and the agent waits for the position to hold).
    pub arrival_hold_s: f64,
    /// Seconds of flight on its full battery, drained linearly while armed; 0: it reports no
    /// battery. Each simulated mission (each `--missions` step) starts on a full one.
    pub battery_s: f64,
}

impl SimFlight {
    /// Whether it flies exactly the configured model.
    pub fn is_model(&self) -> bool {
        *self == SimFlight::default()
    }
}

impl Validate for SimFlight {
    type Context = ();

    fn validate_in(&self, (): ()) -> Result<(), FieldError> {
        if let Some(flight) = &self.flight {
            flight.validate().map_err(|e| e.within("flight"))?;
        }
        crate::check::range::float("arrival_hold_s", self.arrival_hold_s, 0.0, 60.0, " s")?;
        crate::check::range::float("battery_s", self.battery_s, 0.0, 86_400.0, " s")
    }
}

/// A multicopter flying the flight model on a virtual clock.
#[derive(Debug)]
pub struct SimVehicle {
    flight: FlightModel,
    /// Seconds of each horizontal arrival spent holding on the target ([`SimFlight::arrival_hold_s`]).
    arrival_hold: f64,
    /// Seconds of flight on a full battery (0: none reported), flown before the current flight,
    /// and when the current one armed.
    battery_s: f64,
    flown_s: f64,
    armed_at: Option<f64>,
    /// The cruise speed set by [`Vehicle::set_speed`], if not the configured one.
    speed: Option<f64>,
    clock: VirtualClock,
    motion: Motion,
    target: String,
    track: Vec<TrackPoint>,
}

impl SimVehicle {
    /// A disarmed vehicle on the ground at home.
    pub fn new(flight: FlightModel, clock: VirtualClock) -> Self {
        SimVehicle {
            flight,
            arrival_hold: 0.0,
            battery_s: 0.0,
            flown_s: 0.0,
            armed_at: None,
            speed: None,
            clock,
            motion: Motion::Grounded { at: Enu::default() },
            target: String::new(),
            track: Vec::new(),
        }
    }

    /// The same vehicle flying as `sim` says rather than as the configured model.
    pub fn flying_as(self, sim: &SimFlight) -> Self {
        SimVehicle {
            flight: sim.flight.unwrap_or(self.flight),
            arrival_hold: sim.arrival_hold_s,
            battery_s: sim.battery_s,
            ..self
        }
    }

    /// Everything the vehicle did, in order: take-off, each goto, arrival, landing.
    pub fn track(&self) -> &[TrackPoint] {
        &self.track
    }

    /// Position and velocity at time `t`.
    pub fn state_at(&self, t: f64) -> (Enu, Enu) {
        self.motion.state_at(t)
    }

    fn record(&mut self, what: &'static str) {
        let t = self.clock.now();
        let at = self.state_at(t).0;
        self.track.push(TrackPoint { t, what, target: self.target.clone(), at });
    }

    /// Lets the current manoeuvre run to its end.
    fn finish_manoeuvre(&mut self) {
        if let Some(end) = self.motion.ends_at() {
            self.clock.advance_to(end);
            self.motion = self.motion.settled(end);
        }
    }
}

impl Vehicle for SimVehicle {
    fn now(&self) -> f64 {
        self.clock.now()
    }

    async fn arm_and_takeoff(&mut self, altitude: f64) -> Result<f64, VehicleError> {
        if !self.motion.is_grounded() {
            return Err(VehicleError::InvalidState { step: "take off", why: "already flying".into() });
        }
        let armed = self.clock.now();
        self.armed_at = Some(armed);
        self.target = "takeoff".into();
        self.record("takeoff");
        self.motion = self.motion.vertical_to(self.clock.now(), altitude, self.flight.climb_rate);
        self.finish_manoeuvre();
        self.record("airborne");
        Ok(armed)
    }

    async fn goto(&mut self, target: &Waypoint) -> Result<(), VehicleError> {
        if self.motion.is_grounded() {
            return Err(VehicleError::InvalidState { step: "go to a waypoint", why: "on the ground".into() });
        }
        self.motion = self.motion.fly_to(self.clock.now(), target.enu, self.flight.with_cruise_speed(self.speed));
        self.target = target.id.clone();
        self.record("goto");
        Ok(())
    }

    async fn set_speed(&mut self, speed: Option<f64>) -> Result<(), VehicleError> {
        check_speed(speed)?;
        self.speed = speed;
        self.motion = self.motion.with_speed(self.clock.now(), self.flight.with_cruise_speed(self.speed));
        self.record("speed");
        Ok(())
    }

    async fn wait_arrival(&mut self) -> Result<(), VehicleError> {
        if let Motion::Flying { .. } | Motion::Onward { .. } = self.motion {
            let stopped = self.motion.ends_at();
            self.finish_manoeuvre();
            // The hold starts when it stops; it may have passed already (while processing ran).
            if let Some(stopped) = stopped {
                self.clock.advance_to(stopped + self.arrival_hold);
            }
            self.record("arrive");
        }
        Ok(())
    }

    async fn land_and_disarm(&mut self) -> Result<f64, VehicleError> {
        self.wait_arrival().await?;
        if self.motion.is_grounded() {
            return Err(VehicleError::InvalidState { step: "land", why: "not flying".into() });
        }
        self.target = "land".into();
        self.motion = self.motion.vertical_to(self.clock.now(), 0.0, self.flight.descent_rate);
        self.finish_manoeuvre();
        self.record("landed");
        if let Some(armed) = self.armed_at.take() {
            self.flown_s += self.clock.now() - armed;
        }
        Ok(self.clock.now())
    }

    async fn abort(&mut self, action: AbortAction) -> Result<(), VehicleError> {
        self.target = action.to_string();
        self.record("abort");
        Ok(())
    }

    /// Nobody else flies the simulated vehicle.
    async fn control_lost(&self) -> VehicleError {
        std::future::pending().await
    }

    async fn report(&mut self, _text: &str) {}

    fn battery(&self) -> Option<f64> {
        let flying = self.armed_at.map_or(0.0, |armed| self.clock.now() - armed);
        (self.battery_s > 0.0).then(|| (100.0 * (1.0 - (self.flown_s + flying) / self.battery_s)).max(0.0))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn wp(id: &str, east: f64, north: f64) -> Waypoint {
        Waypoint { id: id.into(), lat: 0.0, lon: 0.0, alt: 20.0, enu: Enu::new(east, north, 20.0) }
    }

    fn block_on<F: std::future::Future>(f: F) -> F::Output {
        tokio::runtime::Builder::new_current_thread().build().expect("runtime").block_on(f)
    }

    #[test]
    fn a_leg_takes_the_rest_to_rest_time() {
        block_on(async {
            let clock = VirtualClock::new();
            let mut v = SimVehicle::new(FlightModel::default(), clock.clone());
            v.arm_and_takeoff(20.0).await.unwrap();
            assert_eq!(clock.now(), 8.0);
            v.goto(&wp("a", 50.0, 0.0)).await.unwrap();
            v.wait_arrival().await.unwrap();
            assert!((clock.now() - 22.1).abs() < 1e-9);
            assert!(v.state_at(clock.now()).0.distance(Enu::new(50.0, 0.0, 20.0)) < 1e-9);
        });
    }

    #[test]
    fn breaking_off_after_proc_t_takes_ret_t_to_get_back() {
        block_on(async {
            let clock = VirtualClock::new();
            let flight = FlightModel::default();
            let mut v = SimVehicle::new(flight, clock.clone());
            v.arm_and_takeoff(20.0).await.unwrap();
            v.goto(&wp("a", 0.0, 0.0)).await.unwrap();
            v.wait_arrival().await.unwrap();
            let left = clock.now();
            v.goto(&wp("b", 50.0, 0.0)).await.unwrap();
            clock.advance_by(10.0);
            let (pos, vel) = v.state_at(clock.now());
            assert!((pos.east - 36.8).abs() < 1e-9 && (vel.east - 4.0).abs() < 1e-9);
            v.goto(&wp("a", 0.0, 0.0)).await.unwrap();
            v.wait_arrival().await.unwrap();
            assert!((clock.now() - left - 10.0 - flight.ret_t(50.0, 10.0)).abs() < 1e-9);
            let track: Vec<&str> = v.track().iter().map(|p| p.what).collect();
            assert_eq!(track, ["takeoff", "airborne", "goto", "arrive", "goto", "goto", "arrive"]);
        });
    }

    #[test]
    fn goto_on_the_ground_is_refused() {
        block_on(async {
            let mut v = SimVehicle::new(FlightModel::default(), VirtualClock::new());
            assert!(v.goto(&wp("a", 1.0, 0.0)).await.is_err());
        });
    }
}
