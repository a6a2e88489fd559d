//! The kinematic flight model of docs/methods.md#the-flight-model, shared by the simulated vehicle, the mock autopilot and the
//! decision methods' `retT`, so what the learners assume is what the simulated vehicle does.
//!
//! A multicopter flies straight legs with a trapezoidal speed profile: it accelerates at `a` up to the
//! cruise speed `v`, cruises, and decelerates at `a` to stop on the target. Take-off and landing are
//! vertical at constant climb and descent rates.

use serde::{Deserialize, Serialize};

use crate::check::{FieldError, Validate};

/// Flight constants (docs/methods.md#the-flight-model). Every field is configuration (`[flight]` in the TOML config).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FlightModel {
    /// Horizontal cruise speed `v`, m/s.
    pub cruise_speed: f64,
    /// Horizontal acceleration and deceleration `a`, m/s² (ArduPilot's WPNAV default is 2.5).
    pub acceleration: f64,
    /// Climb rate during take-off, m/s.
    pub climb_rate: f64,
    /// Descent rate during landing, m/s.
    pub descent_rate: f64,
    /// Distance from a target within which the vehicle counts as arrived, m.
    pub arrival_tolerance: f64,
}

impl Default for FlightModel {
    fn default() -> Self {
        FlightModel { cruise_speed: 4.0, acceleration: 2.5, climb_rate: 2.5, descent_rate: 1.5, arrival_tolerance: 1.0 }
    }
}

/// Where a vehicle is on a rest-to-rest leg: distance flown from the start and current speed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LegState {
    pub distance: f64,
    pub speed: f64,
}

/// The phases of flying on from speed `u` to a target ahead (see [`FlightModel::onward_state`]).
#[derive(Debug, Clone, Copy)]
struct Onward {
    u: f64,
    peak: f64,
    change_t: f64,
    change_d: f64,
    cruise_t: f64,
    stop_t: f64,
}

/// What a go at a slower speed costs on one leg (see [`FlightModel::slow_leg`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SlowLeg {
    /// Seconds later at the next point than a vehicle that flew the leg at cruise speed, when
    /// processing finds nothing.
    pub lost: f64,
    /// Seconds from the event report to being back at the point, as `retT` for a plain go.
    pub ret_t: f64,
}

/// Every constant must be in its range (`config/staygo.toml`).
impl Validate for FlightModel {
    type Context = ();

    fn validate_in(&self, (): ()) -> Result<(), FieldError> {
        use crate::check::range::float;
        float("cruise_speed", self.cruise_speed, 0.1, 30.0, " m/s")?;
        float("acceleration", self.acceleration, 0.1, 20.0, " m/s²")?;
        float("climb_rate", self.climb_rate, 0.1, 20.0, " m/s")?;
        float("descent_rate", self.descent_rate, 0.1, 20.0, " m/s")?;
        float("arrival_tolerance", self.arrival_tolerance, 0.05, 50.0, " m")
    }
}

impl FlightModel {
    /// The same vehicle flying at cruise speed `speed` (`None`: unchanged).
    pub fn with_cruise_speed(self, speed: Option<f64>) -> FlightModel {
        FlightModel { cruise_speed: speed.unwrap_or(self.cruise_speed), ..self }
    }

    /// Distance needed to reach cruise speed from rest and stop again: `v² / a`.
    fn full_speed_distance(&self) -> f64 {
        self.cruise_speed * self.cruise_speed / self.acceleration
    }

    /// Rest-to-rest time over `x` metres (docs/methods.md#the-flight-model):
    /// `T(x) = 2·sqrt(x/a)` if `x < v²/a`, else `x/v + v/a`.
    pub fn rest_to_rest_t(&self, x: f64) -> f64 {
        let (v, a) = (self.cruise_speed, self.acceleration);
        if x <= 0.0 {
            0.0
        } else if x < self.full_speed_distance() {
            2.0 * (x / a).sqrt()
        } else {
            x / v + v / a
        }
    }

    /// Position and speed `t` seconds into a rest-to-rest leg of length `leg`; at rest on the target
    /// once the leg's time has passed.
    pub fn leg_state(&self, leg: f64, t: f64) -> LegState {
        let a = self.acceleration;
        let total = self.rest_to_rest_t(leg);
        if leg <= 0.0 || t >= total {
            return LegState { distance: leg.max(0.0), speed: 0.0 };
        }
        if t <= 0.0 {
            return LegState { distance: 0.0, speed: 0.0 };
        }
        // Peak speed: the cruise speed, or less on a leg too short to reach it (triangular profile).
        let peak = if leg < self.full_speed_distance() { (a * leg).sqrt() } else { self.cruise_speed };
        let t_accel = peak / a;
        if t < t_accel {
            LegState { distance: 0.5 * a * t * t, speed: a * t }
        } else if t < total - t_accel {
            LegState { distance: 0.5 * peak * t_accel + peak * (t - t_accel), speed: peak }
        } else {
            let left = total - t;
            LegState { distance: leg - 0.5 * a * left * left, speed: a * left }
        }
    }

    /// The profile of flying on towards a target `d` metres ahead from speed `u` (at or below it, or
    /// above it after a speed change): change speed at `a` to the cruise speed (or less, on a leg too
    /// short to reach it), cruise, and stop on the target. Needs room to stop: `d ≥ u²/2a`.
    fn onward_profile(&self, u: f64, d: f64) -> Onward {
        let a = self.acceleration;
        let v = self.cruise_speed;
        let u = u.max(0.0);
        // Peak speed w: the cruise speed, or on a short leg the speed at which accelerating from u
        // and braking to 0 exactly fill d: (w² − u²)/2a + w²/2a = d.
        let peak = if u > v { v } else { v.min((a * d + 0.5 * u * u).sqrt()).max(u) };
        let change_t = (peak - u).abs() / a;
        let change_d = (peak * peak - u * u).abs() / (2.0 * a);
        let stop_d = peak * peak / (2.0 * a);
        let cruise_d = (d - change_d - stop_d).max(0.0);
        let cruise_t = if peak > 0.0 { cruise_d / peak } else { 0.0 };
        Onward { u, peak, change_t, change_d, cruise_t, stop_t: peak / a }
    }

    /// Time to fly on from speed `u` to a target `d` metres ahead and stop on it (see
    /// [`FlightModel::onward_state`]).
    pub fn onward_t(&self, u: f64, d: f64) -> f64 {
        let o = self.onward_profile(u, d);
        o.change_t + o.cruise_t + o.stop_t
    }

    /// Distance flown and speed `t` seconds after flying on from speed `u` towards a target `d` metres
    /// ahead: the speed changes at `a` towards the cruise speed, holds, and falls to stop on the target.
    /// With `u = 0` this is the rest-to-rest leg of [`FlightModel::leg_state`].
    pub fn onward_state(&self, u: f64, d: f64, t: f64) -> LegState {
        let a = self.acceleration;
        let o = self.onward_profile(u, d);
        let total = o.change_t + o.cruise_t + o.stop_t;
        if t >= total {
            return LegState { distance: d.max(0.0), speed: 0.0 };
        }
        let t = t.max(0.0);
        let sign = if o.peak >= o.u { 1.0 } else { -1.0 };
        if t < o.change_t {
            LegState { distance: o.u * t + 0.5 * sign * a * t * t, speed: o.u + sign * a * t }
        } else if t < o.change_t + o.cruise_t {
            LegState { distance: o.change_d + o.peak * (t - o.change_t), speed: o.peak }
        } else {
            let left = total - t;
            LegState { distance: d - 0.5 * a * left * left, speed: a * left }
        }
    }

    /// A go at the slower cruise speed `speed` (docs/methods.md#the-mission-and-its-time's third decision, "go slowly") on a leg of
    /// `leg` metres while processing takes `proc_t` seconds: what it costs if processing finds
    /// nothing (the vehicle speeds up to the cruise speed for the rest of the leg) and the time to be
    /// back if it finds an event (brake from the slower speed, fly back at the cruise speed).
    /// At the cruise speed itself this is a plain go: no time lost, `ret_t` of [`FlightModel::ret_t`].
    pub fn slow_leg(&self, leg: f64, proc_t: f64, speed: f64) -> SlowLeg {
        let slow = self.with_cruise_speed(Some(speed.clamp(f64::MIN_POSITIVE, self.cruise_speed)));
        let LegState { distance: s, speed: u } = slow.leg_state(leg, proc_t);
        let on_time = self.rest_to_rest_t(leg);
        let lost = if s >= leg {
            // Arrived before processing ended: it waits there, as after a plain go.
            (proc_t - on_time).max(0.0)
        } else {
            (proc_t + self.onward_t(u, leg - s) - on_time).max(0.0)
        };
        let (t_brake, d_brake) = self.braking(u);
        SlowLeg { lost, ret_t: t_brake + self.rest_to_rest_t(s + d_brake) }
    }

    /// Time to stop from `speed`, s, and the distance covered meanwhile, m.
    pub fn braking(&self, speed: f64) -> (f64, f64) {
        let a = self.acceleration;
        (speed / a, speed * speed / (2.0 * a))
    }

    /// `retT(i, procT)` of docs/methods.md#the-flight-model: the time, from the moment processing at `wp_i` reports an event,
    /// for a drone that left `wp_i` on a leg of `leg` metres `proc_t` seconds earlier to be back at
    /// `wp_i`: brake, then fly rest-to-rest back over `s + u²/2a`.
    pub fn ret_t(&self, leg: f64, proc_t: f64) -> f64 {
        let LegState { distance: s, speed: u } = self.leg_state(leg, proc_t);
        let (t_brake, d_brake) = self.braking(u);
        t_brake + self.rest_to_rest_t(s + d_brake)
    }

    /// Vertical take-off from the ground to `altitude` metres above home, s.
    pub fn takeoff_t(&self, altitude: f64) -> f64 {
        altitude.max(0.0) / self.climb_rate
    }

    /// Vertical landing from `altitude` metres above home, s.
    pub fn land_t(&self, altitude: f64) -> f64 {
        altitude.max(0.0) / self.descent_rate
    }
}

/// The event probability above which staying is cheaper (docs/methods.md#the-mission-and-its-time): `procT / (procT + retT)`.
pub fn stay_threshold(proc_t: f64, ret_t: f64) -> f64 {
    proc_t / (proc_t + ret_t)
}

#[cfg(test)]
mod tests {
    use super::*;

    const EPS: f64 = 1e-9;

    #[test]
    fn rest_to_rest_long_leg_cruises() {
        let m = FlightModel::default();
        // 50 m: 50/4 + 4/2.5 = 12.5 + 1.6
        assert!((m.rest_to_rest_t(50.0) - 14.1).abs() < EPS);
    }

    #[test]
    fn rest_to_rest_short_leg_is_triangular() {
        let m = FlightModel::default();
        // v²/a = 6.4 m; 2.5 m: 2·sqrt(2.5/2.5) = 2
        assert!((m.rest_to_rest_t(2.5) - 2.0).abs() < EPS);
        // The two branches meet at v²/a: 2·sqrt(6.4/2.5) = 3.2 = 6.4/4 + 1.6
        assert!((m.rest_to_rest_t(6.4 - 1e-12) - 3.2).abs() < 1e-6);
        assert!((m.rest_to_rest_t(6.4) - 3.2).abs() < EPS);
    }

    #[test]
    fn ret_t_of_the_study_case_is_13_2_s() {
        let m = FlightModel::default();
        let s = m.leg_state(50.0, 10.0);
        assert!((s.distance - 36.8).abs() < EPS, "{s:?}");
        assert!((s.speed - 4.0).abs() < EPS);
        assert!((m.ret_t(50.0, 10.0) - 13.2).abs() < EPS);
        let p = stay_threshold(10.0, m.ret_t(50.0, 10.0));
        assert!((p - 10.0 / 23.2).abs() < EPS && (p - 0.43).abs() < 0.01);
    }

    #[test]
    fn ret_t_after_arrival_is_the_whole_leg_back() {
        let m = FlightModel::default();
        // Processing longer than the 14.1 s leg: at rest on wp_{i+1}, so back is T(50).
        assert!((m.ret_t(50.0, 20.0) - 14.1).abs() < EPS);
    }

    #[test]
    fn ret_t_while_still_accelerating() {
        let m = FlightModel::default();
        // 1 s in: s = 1.25 m, u = 2.5; brake 1 s over 1.25 m; back 2.5 m takes 2 s.
        assert!((m.ret_t(50.0, 1.0) - 3.0).abs() < EPS);
    }

    #[test]
    fn leg_state_is_continuous_and_ends_at_rest() {
        let m = FlightModel::default();
        let total = m.rest_to_rest_t(50.0);
        let mut last = 0.0;
        for k in 0..=1410 {
            let s = m.leg_state(50.0, k as f64 * 0.01);
            assert!(s.distance + 1e-9 >= last, "moves backwards at step {k}");
            assert!(s.distance - last < 0.05, "jumps at step {k}");
            last = s.distance;
        }
        assert_eq!(m.leg_state(50.0, total), LegState { distance: 50.0, speed: 0.0 });
    }

    #[test]
    fn flying_on_from_rest_is_the_rest_to_rest_leg() {
        let m = FlightModel::default();
        for leg in [2.5, 6.4, 50.0] {
            assert!((m.onward_t(0.0, leg) - m.rest_to_rest_t(leg)).abs() < EPS, "{leg}");
            for k in 0..=150 {
                let t = k as f64 * 0.1;
                let (a, b) = (m.onward_state(0.0, leg, t), m.leg_state(leg, t));
                assert!((a.distance - b.distance).abs() < 1e-9 && (a.speed - b.speed).abs() < 1e-9, "{leg} m at {t} s");
            }
        }
    }

    #[test]
    fn flying_on_speeds_up_or_slows_down_to_the_cruise_speed() {
        let m = FlightModel::default();
        // From 2 m/s over 30.8 m: 0.8 s to reach 4 m/s (2.4 m), 6.3 s at 4 m/s, 1.6 s to stop (3.2 m).
        assert!((m.onward_t(2.0, 30.8) - 8.7).abs() < EPS);
        let s = m.onward_state(2.0, 30.8, 0.8);
        assert!((s.distance - 2.4).abs() < EPS && (s.speed - 4.0).abs() < EPS);
        // From 6 m/s, above the cruise speed, over 50 m: 0.8 s down to 4 m/s (4 m), 42.8 m at 4, stop.
        assert!((m.onward_t(6.0, 50.0) - (0.8 + (50.0 - 4.0 - 3.2) / 4.0 + 1.6)).abs() < EPS);
        assert_eq!(m.onward_state(6.0, 50.0, 100.0), LegState { distance: 50.0, speed: 0.0 });
    }

    #[test]
    fn a_slow_go_trades_a_later_arrival_for_a_shorter_return() {
        let m = FlightModel::default();
        // At 2 m/s: 0.8 s to reach it, 19.2 m flown after 10 s. No event: 0.8 s up to 4 m/s, 6.3 s
        // cruise, 1.6 s stop, so at wp_{i+1} after 18.7 s instead of 14.1. Event: brake 0.8 s
        // (0.8 m), back over 20 m in 6.6 s.
        let slow = m.slow_leg(50.0, 10.0, 2.0);
        assert!((slow.lost - 4.6).abs() < EPS && (slow.ret_t - 7.4).abs() < EPS, "{slow:?}");
        // At 3 m/s: 28.2 m after 10 s; 16.3 s to wp_{i+1}; back in 1.2 + 7.5 + 1.6 s.
        let slow = m.slow_leg(50.0, 10.0, 3.0);
        assert!((slow.lost - 2.2).abs() < EPS && (slow.ret_t - 10.3).abs() < EPS, "{slow:?}");
        // At the cruise speed it is a plain go.
        let plain = m.slow_leg(50.0, 10.0, 4.0);
        assert!(plain.lost.abs() < EPS && (plain.ret_t - m.ret_t(50.0, 10.0)).abs() < EPS, "{plain:?}");
        // Arriving before processing ends, it waits there like a plain go.
        let short = m.slow_leg(10.0, 10.0, 3.0);
        assert!((short.lost - (10.0 - m.rest_to_rest_t(10.0))).abs() < EPS);
        assert!((short.ret_t - m.rest_to_rest_t(10.0)).abs() < EPS);
    }

    #[test]
    fn takeoff_and_landing_are_vertical() {
        let m = FlightModel::default();
        assert!((m.takeoff_t(20.0) - 8.0).abs() < EPS);
        assert!((m.land_t(20.0) - 40.0 / 3.0).abs() < EPS);
    }

    #[test]
    fn validate_names_the_bad_field() {
        let m = FlightModel { acceleration: 0.0, ..FlightModel::default() };
        assert_eq!(m.validate(), Err(FieldError::new("acceleration", "0 m/s² is out of range 0.1..=20 m/s²")));
        let m = FlightModel { acceleration: 1e-300, ..FlightModel::default() };
        assert_eq!(m.validate().unwrap_err().path(), "acceleration");
        assert!(FlightModel::default().validate().is_ok());
    }
}
