//! Missions longer than one battery (docs/battery.md): what a flight may still do.
//!
//! Before it decides at each point of interest, the mission loop asks whether the battery left
//! covers the worst case from here: this point's visit with a fly-back, the leg to the next point,
//! that point's visit with a fly-back, the way home and the landing — and still leaves the
//! configured reserve. If it does not, this point is the flight's last: it is flown as a stay
//! (whatever the method said), and the drone flies home and lands. The next flight continues at
//! the next point. So the reserve is never spent by a decision; the autopilot's own battery
//! failsafe stays the last line behind it.
//!
//! The drain is learned per vehicle, in %/s of flight, from each flight's battery at take-off and
//! at landing (the median of the recent flights), starting from the configured endurance.

use std::collections::VecDeque;

use serde::{Deserialize, Serialize};

use crate::check::{FieldError, Validate};

/// `[battery]`: the reserve a flight keeps and what the drain is before one was measured.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BatteryParams {
    /// Check the battery before each point (when the vehicle reports one).
    pub enabled: bool,
    /// Battery, %, that a flight never plans to spend: it lands with at least this.
    pub reserve_pct: f64,
    /// Seconds of flight on a full battery, for the drain until flights measured it.
    pub endurance_s: f64,
    /// The most recent flights the drain is the median of.
    pub window: usize,
}

impl Default for BatteryParams {
    fn default() -> Self {
        BatteryParams { enabled: true, reserve_pct: 25.0, endurance_s: 1200.0, window: 10 }
    }
}

impl Validate for BatteryParams {
    type Context = ();

    fn validate_in(&self, (): ()) -> Result<(), FieldError> {
        use crate::check::range::{count, float};
        float("reserve_pct", self.reserve_pct, 0.0, 90.0, " %")?;
        float("endurance_s", self.endurance_s, 10.0, 86_400.0, " s")?;
        count("window", self.window, 1, 1000, "")
    }
}

/// Flights shorter than this, s, or that used less than [`MIN_USED_PCT`], measure no drain: the
/// battery reading's 1 % steps would dominate.
const MIN_FLIGHT_S: f64 = 30.0;
const MIN_USED_PCT: f64 = 2.0;

/// How long after arming the reading that a flight's own drain is measured from is taken, s.
pub const SETTLE_S: f64 = 20.0;

/// The drain the readings show over `flight_s` seconds of the flight under way, %/s: from
/// `start_pct` at take-off to `now_pct`, once the flight has lasted [`MIN_FLIGHT_S`] and used
/// [`MIN_USED_PCT`] (before, the readings' whole-percent steps would dominate).
pub fn drain_seen(start_pct: f64, now_pct: f64, flight_s: f64) -> Option<f64> {
    let used = start_pct - now_pct;
    (flight_s >= MIN_FLIGHT_S && used >= MIN_USED_PCT).then(|| used / flight_s).filter(|d| d.is_finite() && *d < 100.0)
}

/// The vehicle's measured drains, %/s of flight, oldest first (kept in its calibration file).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Drains(pub VecDeque<f64>);

impl Drains {
    /// Adds one flight's drain, from the battery at take-off and at landing over `flight_s`
    /// seconds; says whether it was one to learn from.
    pub fn add(&mut self, start_pct: f64, end_pct: f64, flight_s: f64, params: &BatteryParams) -> bool {
        let used = start_pct - end_pct;
        let drain = used / flight_s;
        if !(flight_s >= MIN_FLIGHT_S && used >= MIN_USED_PCT && drain.is_finite() && drain < 100.0) {
            return false;
        }
        self.0.push_back(drain);
        while self.0.len() > params.window {
            self.0.pop_front();
        }
        true
    }

    /// The drain a flight plans with, %/s: the median of the measured ones, or the configured
    /// endurance's until a flight measured one.
    pub fn estimate(&self, params: &BatteryParams) -> f64 {
        if self.0.is_empty() {
            return 100.0 / params.endurance_s;
        }
        let mut v: Vec<f64> = self.0.iter().rev().take(params.window).copied().collect();
        v.sort_by(f64::total_cmp);
        let n = v.len();
        if n % 2 == 1 { v[n / 2] } else { 0.5 * (v[n / 2 - 1] + v[n / 2]) }
    }
}

/// What a flight has left, and what it may spend.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Budget {
    /// The battery now, %.
    pub remaining_pct: f64,
    /// %/s of flight.
    pub drain_pct_s: f64,
    pub reserve_pct: f64,
}

impl Budget {
    /// Whether `seconds` more of flight leave at least the reserve.
    pub fn covers(&self, seconds: f64) -> bool {
        self.remaining_pct - self.drain_pct_s * seconds >= self.reserve_pct
    }

    /// The battery left after `seconds` more of flight, %.
    pub fn after(&self, seconds: f64) -> f64 {
        self.remaining_pct - self.drain_pct_s * seconds
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_drain_is_the_median_flight_and_the_endurance_before_any() {
        let params = BatteryParams { window: 3, ..BatteryParams::default() };
        let mut d = Drains::default();
        assert_eq!(d.estimate(&params), 100.0 / 1200.0);
        // 100 → 40 % in 600 s: 0.1 %/s.
        assert!(d.add(100.0, 40.0, 600.0, &params));
        assert_eq!(d.estimate(&params), 0.1);
        assert!(d.add(100.0, 70.0, 200.0, &params)); // 0.15
        assert!((d.estimate(&params) - 0.125).abs() < 1e-12);
        assert!(d.add(90.0, 10.0, 1000.0, &params)); // 0.08
        assert_eq!(d.estimate(&params), 0.1);
        // A flight on a bad cell (1 %/s) moves the median of three by one place only.
        assert!(d.add(100.0, 40.0, 60.0, &params));
        assert_eq!(d.0.len(), 3, "the window keeps the last three");
        assert_eq!(d.estimate(&params), 0.15);
    }

    #[test]
    fn short_or_shallow_flights_measure_nothing() {
        let params = BatteryParams::default();
        let mut d = Drains::default();
        assert!(!d.add(100.0, 90.0, 20.0, &params), "20 s");
        assert!(!d.add(100.0, 99.0, 300.0, &params), "1 %: one step of the reading");
        assert!(!d.add(100.0, 100.0, 300.0, &params));
        assert!(!d.add(50.0, 60.0, 300.0, &params), "charged in flight: a reading, not a drain");
        assert!(d.0.is_empty());
    }

    #[test]
    fn the_budget_refuses_a_flight_that_would_end_below_the_reserve() {
        let b = Budget { remaining_pct: 50.0, drain_pct_s: 0.1, reserve_pct: 25.0 };
        assert!(b.covers(250.0), "lands with exactly the reserve");
        assert!(!b.covers(250.001));
        assert_eq!(b.after(100.0), 40.0);
    }
}
