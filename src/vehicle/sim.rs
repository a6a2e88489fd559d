//! The simulated vehicle: flies SPEC §3's flight model in virtual time.
//!
//! Motion is computed in closed form rather than integrated: a new target while moving means
//! "brake along the current velocity, then fly rest-to-rest to the target", which is exactly the
//! manoeuvre behind `retT`. Arrival moves the shared [`VirtualClock`] to the arrival time, so no
//! real time passes and the simulated mission time equals SPEC §2's closed form.

use crate::clock::VirtualClock;
use crate::flight::FlightModel;
use crate::geo::Enu;
use crate::plan::Waypoint;
use crate::vehicle::{Vehicle, VehicleError};

/// What the simulated vehicle is doing.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Motion {
    OnGround {
        at: Enu,
    },
    Hovering {
        at: Enu,
    },
    /// Started at `t0` from `start` with velocity `speed · dir`: braking first (if moving), then
    /// rest-to-rest from `leg_from` to `to`.
    Flying {
        t0: f64,
        start: Enu,
        dir: Enu,
        speed: f64,
        leg_from: Enu,
        to: Enu,
    },
}

/// One line of the simulated track: what happened, when, and where.
#[derive(Debug, Clone, PartialEq)]
pub struct TrackPoint {
    pub t: f64,
    pub what: &'static str,
    pub target: String,
    pub at: Enu,
}

/// A multicopter flying the flight model on a virtual clock.
#[derive(Debug)]
pub struct SimVehicle {
    flight: FlightModel,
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
            clock,
            motion: Motion::OnGround { at: Enu::default() },
            target: String::new(),
            track: Vec::new(),
        }
    }

    /// Everything the vehicle did, in order: take-off, each goto, arrival, landing.
    pub fn track(&self) -> &[TrackPoint] {
        &self.track
    }

    /// Position and velocity at time `t`.
    pub fn state_at(&self, t: f64) -> (Enu, Enu) {
        match self.motion {
            Motion::OnGround { at } | Motion::Hovering { at } => (at, Enu::default()),
            Motion::Flying { t0, start, dir, speed, leg_from, to } => {
                let (t_brake, _) = self.flight.braking(speed);
                let tau = t - t0;
                if tau < t_brake {
                    let s = speed * tau - 0.5 * self.flight.acceleration * tau * tau;
                    let u = speed - self.flight.acceleration * tau;
                    (start + dir.scale(s), dir.scale(u))
                } else {
                    let leg = to - leg_from;
                    let len = leg.norm();
                    if len == 0.0 {
                        return (to, Enu::default());
                    }
                    let unit = leg.scale(1.0 / len);
                    let st = self.flight.leg_state(len, tau - t_brake);
                    (leg_from + unit.scale(st.distance), unit.scale(st.speed))
                }
            }
        }
    }

    fn arrival_time(&self) -> Option<f64> {
        match self.motion {
            Motion::Flying { t0, speed, leg_from, to, .. } => {
                Some(t0 + self.flight.braking(speed).0 + self.flight.rest_to_rest_t(leg_from.distance(to)))
            }
            _ => None,
        }
    }

    fn record(&mut self, what: &'static str) {
        let t = self.clock.now();
        let at = self.state_at(t).0;
        self.track.push(TrackPoint { t, what, target: self.target.clone(), at });
    }
}

impl Vehicle for SimVehicle {
    fn now(&self) -> f64 {
        self.clock.now()
    }

    async fn arm_and_takeoff(&mut self, altitude: f64) -> Result<(), VehicleError> {
        let Motion::OnGround { at } = self.motion else {
            return Err(VehicleError::InvalidState { step: "take off", why: "already flying".into() });
        };
        self.target = "takeoff".into();
        self.record("takeoff");
        self.clock.advance_by(self.flight.takeoff_t(altitude));
        self.motion = Motion::Hovering { at: Enu::new(at.east, at.north, altitude) };
        self.record("airborne");
        Ok(())
    }

    async fn goto(&mut self, target: &Waypoint) -> Result<(), VehicleError> {
        if let Motion::OnGround { .. } = self.motion {
            return Err(VehicleError::InvalidState { step: "go to a waypoint", why: "on the ground".into() });
        }
        let t0 = self.clock.now();
        let (start, velocity) = self.state_at(t0);
        let speed = velocity.norm();
        let dir = if speed > 0.0 { velocity.scale(1.0 / speed) } else { Enu::default() };
        let leg_from = start + dir.scale(self.flight.braking(speed).1);
        self.motion = Motion::Flying { t0, start, dir, speed, leg_from, to: target.enu };
        self.target = target.id.clone();
        self.record("goto");
        Ok(())
    }

    async fn wait_arrival(&mut self) -> Result<(), VehicleError> {
        if let (Some(t), Motion::Flying { to, .. }) = (self.arrival_time(), self.motion) {
            self.clock.advance_to(t);
            self.motion = Motion::Hovering { at: to };
            self.record("arrive");
        }
        Ok(())
    }

    async fn land_and_disarm(&mut self) -> Result<(), VehicleError> {
        self.wait_arrival().await?;
        let Motion::Hovering { at } = self.motion else {
            return Err(VehicleError::InvalidState { step: "land", why: "not flying".into() });
        };
        self.target = "land".into();
        self.clock.advance_by(self.flight.land_t(at.up));
        self.motion = Motion::OnGround { at: Enu::new(at.east, at.north, 0.0) };
        self.record("landed");
        Ok(())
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
