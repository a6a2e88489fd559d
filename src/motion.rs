//! A multicopter's motion under the flight model (docs/methods.md#the-flight-model), in closed form: where it is and how fast
//! it moves at any time, without integrating. The simulated vehicle and the mock autopilot both fly
//! with it, so what the learners assume is what both vehicles do.
//!
//! A new horizontal target while moving means "brake along the current velocity, then fly
//! rest-to-rest to the target": exactly the manoeuvre behind `retT`. Take-off and landing are
//! vertical at constant rates.

use crate::flight::FlightModel;
use crate::geo::Enu;

/// What the vehicle is doing, from which its state at any later time follows.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Motion {
    Grounded {
        at: Enu,
    },
    Hovering {
        at: Enu,
    },
    /// Climbing or descending from `from` to height `to_up` at `rate` m/s, from time `t0`.
    Vertical {
        t0: f64,
        from: Enu,
        to_up: f64,
        rate: f64,
    },
    /// From time `t0` at `start` with velocity `speed · dir`: braking first (if moving), then
    /// rest-to-rest from `leg_from` to `to`, under `flight`'s speed and acceleration.
    Flying {
        t0: f64,
        start: Enu,
        dir: Enu,
        speed: f64,
        leg_from: Enu,
        to: Enu,
        flight: FlightModel,
    },
    /// From time `t0` at `start`, moving at `speed` along `unit` straight at `to`: flying on after a
    /// change of the cruise speed (to `flight`'s), then stopping on `to`.
    Onward {
        t0: f64,
        start: Enu,
        unit: Enu,
        speed: f64,
        to: Enu,
        flight: FlightModel,
    },
}

impl Motion {
    /// Position and velocity at time `t` (not before the motion started).
    pub fn state_at(&self, t: f64) -> (Enu, Enu) {
        match *self {
            Motion::Grounded { at } | Motion::Hovering { at } => (at, Enu::default()),
            Motion::Vertical { t0, from, to_up, rate } => {
                let dist = (to_up - from.up).abs();
                let climbed = (rate * (t - t0).max(0.0)).min(dist);
                let sign = if to_up >= from.up { 1.0 } else { -1.0 };
                let moving = climbed < dist;
                (
                    Enu::new(from.east, from.north, from.up + sign * climbed),
                    Enu::new(0.0, 0.0, if moving { sign * rate } else { 0.0 }),
                )
            }
            Motion::Flying { t0, start, dir, speed, leg_from, to, flight } => {
                let (t_brake, _) = flight.braking(speed);
                let tau = (t - t0).max(0.0);
                if tau < t_brake {
                    let s = speed * tau - 0.5 * flight.acceleration * tau * tau;
                    let u = speed - flight.acceleration * tau;
                    return (start + dir.scale(s), dir.scale(u));
                }
                let leg = to - leg_from;
                let len = leg.norm();
                if len == 0.0 {
                    return (to, Enu::default());
                }
                let unit = leg.scale(1.0 / len);
                let st = flight.leg_state(len, tau - t_brake);
                (leg_from + unit.scale(st.distance), unit.scale(st.speed))
            }
            Motion::Onward { t0, start, unit, speed, to, flight } => {
                let st = flight.onward_state(speed, start.distance(to), t - t0);
                (start + unit.scale(st.distance), unit.scale(st.speed))
            }
        }
    }

    /// When the current manoeuvre ends, if it is one.
    pub fn ends_at(&self) -> Option<f64> {
        match *self {
            Motion::Grounded { .. } | Motion::Hovering { .. } => None,
            Motion::Vertical { t0, from, to_up, rate } => Some(t0 + (to_up - from.up).abs() / rate),
            Motion::Flying { t0, speed, leg_from, to, flight, .. } => {
                Some(t0 + flight.braking(speed).0 + flight.rest_to_rest_t(leg_from.distance(to)))
            }
            Motion::Onward { t0, start, speed, to, flight, .. } => {
                Some(t0 + flight.onward_t(speed, start.distance(to)))
            }
        }
    }

    /// The motion once the manoeuvre has ended by time `t`: hovering at the target, or on the
    /// ground after a descent to height 0; unchanged while it is still under way.
    pub fn settled(self, t: f64) -> Motion {
        match (self, self.ends_at()) {
            (Motion::Flying { to, .. } | Motion::Onward { to, .. }, Some(end)) if t >= end => {
                Motion::Hovering { at: to }
            }
            (Motion::Vertical { from, to_up, .. }, Some(end)) if t >= end => {
                let at = Enu::new(from.east, from.north, to_up);
                if to_up <= 0.0 { Motion::Grounded { at } } else { Motion::Hovering { at } }
            }
            (m, _) => m,
        }
    }

    /// Starts flying from wherever the vehicle is at time `t` to `target`.
    pub fn fly_to(self, t: f64, target: Enu, flight: FlightModel) -> Motion {
        let (start, velocity) = self.state_at(t);
        let speed = velocity.norm();
        let dir = if speed > 0.0 { velocity.scale(1.0 / speed) } else { Enu::default() };
        let leg_from = start + dir.scale(flight.braking(speed).1);
        Motion::Flying { t0: t, start, dir, speed, leg_from, to: target, flight }
    }

    /// Changes the cruise speed at time `t` to `flight`'s, keeping the target. Moving straight at the
    /// target with room to stop, the vehicle speeds up or slows down and flies on; otherwise (still
    /// braking out of an earlier leg, or too close to stop) it flies the manoeuvre again under the new
    /// speed. A vehicle not flying to a target is unchanged.
    pub fn with_speed(self, t: f64, flight: FlightModel) -> Motion {
        let to = match self.settled(t) {
            Motion::Flying { to, .. } | Motion::Onward { to, .. } => to,
            other => return other,
        };
        let (start, velocity) = self.state_at(t);
        let speed = velocity.norm();
        let ahead = to - start;
        let d = ahead.norm();
        let straight =
            speed > 0.0 && d > 0.0 && (ahead.scale(1.0 / d).dot(velocity) - speed).abs() < 1e-6 * speed.max(1.0);
        if straight && d >= flight.braking(speed).1 {
            Motion::Onward { t0: t, start, unit: ahead.scale(1.0 / d), speed, to, flight }
        } else {
            self.fly_to(t, to, flight)
        }
    }

    /// Starts climbing or descending, from wherever the vehicle is at time `t`, to height `to_up`.
    pub fn vertical_to(self, t: f64, to_up: f64, rate: f64) -> Motion {
        let (from, _) = self.state_at(t);
        Motion::Vertical { t0: t, from, to_up, rate }
    }

    pub fn is_grounded(&self) -> bool {
        matches!(self, Motion::Grounded { .. })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_leg_ends_at_rest_on_the_target() {
        let f = FlightModel::default();
        let m = Motion::Hovering { at: Enu::new(0.0, 0.0, 20.0) }.fly_to(0.0, Enu::new(50.0, 0.0, 20.0), f);
        assert!((m.ends_at().unwrap() - 14.1).abs() < 1e-9);
        assert_eq!(m.settled(15.0), Motion::Hovering { at: Enu::new(50.0, 0.0, 20.0) });
        assert_eq!(m.settled(14.0), m);
    }

    #[test]
    fn breaking_off_brakes_first_then_flies_back() {
        let f = FlightModel::default();
        let out = Motion::Hovering { at: Enu::new(0.0, 0.0, 20.0) }.fly_to(0.0, Enu::new(50.0, 0.0, 20.0), f);
        let back = out.fly_to(10.0, Enu::new(0.0, 0.0, 20.0), f);
        // Braking from 4 m/s takes 1.6 s and carries it on to 40 m.
        let (pos, vel) = back.state_at(10.0 + 1.6);
        assert!((pos.east - 40.0).abs() < 1e-9 && vel.norm() < 1e-9);
        assert!((back.ends_at().unwrap() - 10.0 - 13.2).abs() < 1e-9);
    }

    #[test]
    fn a_speed_change_mid_leg_flies_on_at_the_new_speed() {
        let slow = FlightModel { cruise_speed: 2.0, ..FlightModel::default() };
        let fast = FlightModel::default();
        let out = Motion::Hovering { at: Enu::new(0.0, 0.0, 20.0) }.fly_to(0.0, Enu::new(50.0, 0.0, 20.0), slow);
        let (pos, vel) = out.state_at(10.0);
        assert!((pos.east - 19.2).abs() < 1e-9 && (vel.east - 2.0).abs() < 1e-9);
        let on = out.with_speed(10.0, fast);
        assert!(matches!(on, Motion::Onward { .. }));
        // Unchanged at the moment of the change, then 8.7 s to the target (see flight.rs).
        assert!(on.state_at(10.0).0.distance(pos) < 1e-9);
        assert!((on.ends_at().unwrap() - 18.7).abs() < 1e-9);
        assert_eq!(on.settled(18.7 + 1e-9), Motion::Hovering { at: Enu::new(50.0, 0.0, 20.0) });
        // Breaking off from the slower speed brakes in 0.8 s and is back in 7.4 s.
        let back = out.with_speed(10.0, fast).fly_to(10.0, Enu::new(0.0, 0.0, 20.0), fast);
        assert!((back.ends_at().unwrap() - 17.4).abs() < 1e-9);
        // Hovering, a speed change changes nothing; the next leg flies at the new speed.
        let hover = Motion::Hovering { at: Enu::default() };
        assert_eq!(hover.with_speed(0.0, slow), hover);
    }

    #[test]
    fn a_speed_change_while_braking_flies_the_manoeuvre_again() {
        let f = FlightModel::default();
        let out = Motion::Hovering { at: Enu::new(0.0, 0.0, 20.0) }.fly_to(0.0, Enu::new(50.0, 0.0, 20.0), f);
        let back = out.fly_to(10.0, Enu::new(0.0, 0.0, 20.0), f);
        let changed = back.with_speed(10.5, FlightModel { cruise_speed: 2.0, ..f });
        assert!(matches!(changed, Motion::Flying { .. }));
        assert!(changed.state_at(10.5).0.distance(back.state_at(10.5).0) < 1e-9);
        assert_eq!(changed.settled(1e6), Motion::Hovering { at: Enu::new(0.0, 0.0, 20.0) });
    }

    #[test]
    fn take_off_and_landing_are_vertical() {
        let ground = Motion::Grounded { at: Enu::default() };
        let up = ground.vertical_to(0.0, 20.0, 2.5);
        assert_eq!(up.state_at(4.0).0.up, 10.0);
        assert_eq!(up.state_at(4.0).1.up, 2.5);
        assert_eq!(up.settled(8.0), Motion::Hovering { at: Enu::new(0.0, 0.0, 20.0) });
        let down = up.settled(8.0).vertical_to(8.0, 0.0, 1.5);
        assert!(down.settled(8.0 + 40.0 / 3.0).is_grounded());
    }
}
