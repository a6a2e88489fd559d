//! The flight model calibrated by flying (docs/calibration.md).
//!
//! Every decision weighs the processing time against the fly-back time `retT` of the flight model,
//! and real vehicles are slower than the model: ArduCopter SITL flew its legs about 35 % longer, PX4
//! about 50 %. So the mission loop measures every leg and every fly-back it flies, and this module
//! keeps, per vehicle, the ratio of measured to modelled time of the recent ones. Its estimate, a
//! [`TimeScale`], multiplies the model's leg times and `retT` once enough were measured.
//!
//! The estimator is the median of the ratios (on their logarithms, so that 2× slower and 2× faster
//! weigh alike) over a window of the most recent samples: half of them can be wrong (a gust, a
//! pilot's takeover) before it moves much, and an old vehicle's samples leave the window when it is
//! repaired or replaced. Legs and fly-backs are kept apart: an arrival overhead weighs more on the
//! shorter fly-back. Take-offs and landings are kept too: they do not weigh in any decision, but
//! in the mission time and the battery a mission needs.

use std::collections::VecDeque;

use serde::{Deserialize, Serialize};

use crate::check::{FieldError, Validate};
use crate::flight::FlightModel;

/// How much longer than the flight model the vehicle flies, as factors on the model's times: what
/// the decisions use in place of the bare model.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TimeScale {
    /// Factor on a rest-to-rest leg's time.
    pub leg: f64,
    /// Factor on `retT`, the fly-back after a go.
    pub ret: f64,
    /// Factor on the take-off's time (arming to mission altitude).
    pub take_off: f64,
    /// Factor on the landing's time (the landing command to disarmed).
    pub landing: f64,
}

impl Default for TimeScale {
    /// The bare flight model.
    fn default() -> Self {
        TimeScale { leg: 1.0, ret: 1.0, take_off: 1.0, landing: 1.0 }
    }
}

impl TimeScale {
    pub fn is_identity(&self) -> bool {
        *self == TimeScale::default()
    }

    /// The factor on times of `kind`.
    pub fn of(&self, kind: LegKind) -> f64 {
        match kind {
            LegKind::Leg => self.leg,
            LegKind::FlyBack => self.ret,
            LegKind::TakeOff => self.take_off,
            LegKind::Landing => self.landing,
        }
    }
}

/// The flight model and the calibration in force for a mission: what it predicts for each leg.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Prediction {
    pub flight: FlightModel,
    pub scale: TimeScale,
}

impl Prediction {
    /// The bare model.
    pub fn uncalibrated(flight: FlightModel) -> Self {
        Prediction { flight, scale: TimeScale::default() }
    }

    /// A rest-to-rest leg of `x` metres, calibrated.
    pub fn leg_t(&self, x: f64) -> f64 {
        self.scale.leg * self.flight.rest_to_rest_t(x)
    }

    /// `retT` on a leg of `leg` metres left `t` seconds ago, calibrated.
    pub fn ret_t(&self, leg: f64, t: f64) -> f64 {
        self.scale.ret * self.flight.ret_t(leg, t)
    }

    /// The take-off to `altitude`, calibrated.
    pub fn take_off_t(&self, altitude: f64) -> f64 {
        self.scale.take_off * self.flight.takeoff_t(altitude)
    }

    /// The landing from `altitude`, calibrated.
    pub fn landing_t(&self, altitude: f64) -> f64 {
        self.scale.landing * self.flight.land_t(altitude)
    }
}

/// What was measured: a leg from one waypoint to the next, a fly-back after a go, the take-off or
/// the landing.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LegKind {
    Leg,
    FlyBack,
    TakeOff,
    Landing,
}

/// One leg as flown, beside what the model and the calibration predicted for it (a line of the
/// mission log's `legs`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LegTime {
    pub kind: LegKind,
    /// The waypoint the leg ends at (a fly-back ends at the point it left; a take-off and a landing
    /// name home).
    pub to: String,
    /// Distance flown, m: a leg's length; for a fly-back, the leg the vehicle had left on; for a
    /// take-off or a landing, the mission altitude.
    pub distance_m: f64,
    /// The bare flight model's time, s.
    pub model_s: f64,
    /// The time the decisions assumed (the model times the calibration in force), s.
    pub predicted_s: f64,
    /// As flown, s of the vehicle's clock.
    pub measured_s: f64,
}

impl LegTime {
    /// `measured / model`, if the sample is one to learn from: a leg of a few seconds is mostly
    /// timing noise, and a ratio beyond 4× either way is not the vehicle's flight but something
    /// else (a hold, a takeover, a leg cut short).
    pub fn ratio(&self) -> Option<f64> {
        let r = self.measured_s / self.model_s;
        (self.model_s >= MIN_MODEL_S && r.is_finite() && (1.0 / MAX_RATIO..=MAX_RATIO).contains(&r)).then_some(r)
    }
}

/// Legs the model says are shorter than this are not learned from, s.
const MIN_MODEL_S: f64 = 1.0;
/// Samples slower or faster than the model by more than this factor are not learned from.
const MAX_RATIO: f64 = 4.0;

/// `[calibration]`: whether decisions use the calibrated flight times, and how they are estimated.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CalibrationParams {
    /// Use the calibrated times in decisions (they are measured and logged either way).
    pub enabled: bool,
    /// Samples of a kind (legs, fly-backs) needed before its factor is used (at most `window`);
    /// until then, the model.
    pub min_samples: usize,
    /// The most recent samples of each kind the estimate is taken over.
    pub window: usize,
}

impl Default for CalibrationParams {
    fn default() -> Self {
        CalibrationParams { enabled: true, min_samples: 5, window: 50 }
    }
}

impl Validate for CalibrationParams {
    type Context = ();

    fn validate_in(&self, (): ()) -> Result<(), FieldError> {
        use crate::check::range::count;
        count("min_samples", self.min_samples, 1, 1000, "")?;
        count("window", self.window, 1, 1000, "")
    }
}

/// Version of the calibration file.
pub const SCHEMA: u32 = 1;

/// A vehicle's calibration: the recent measured/model ratios of its legs and fly-backs. It belongs
/// to the vehicle, not to a method or a plan, and is kept in its own file.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Calibration {
    pub schema: u32,
    /// Flights whose legs were added (a mission is one flight unless the battery made it more).
    pub flights: u64,
    /// measured/model of the most recent legs, oldest first.
    pub legs: VecDeque<f64>,
    /// measured/model of the most recent fly-backs, oldest first.
    pub fly_backs: VecDeque<f64>,
    #[serde(default)]
    pub take_offs: VecDeque<f64>,
    #[serde(default)]
    pub landings: VecDeque<f64>,
    /// The battery's drain of the recent flights, %/s (docs/battery.md).
    #[serde(default)]
    pub drains: crate::battery::Drains,
}

impl Calibration {
    pub fn new() -> Self {
        Calibration { schema: SCHEMA, ..Calibration::default() }
    }

    /// Adds a flight's measured legs, keeping the `window` most recent of each kind.
    pub fn add(&mut self, legs: &[LegTime], params: &CalibrationParams) {
        for leg in legs {
            let Some(r) = leg.ratio() else {
                tracing::debug!(?leg, "leg not learned from: too short, or not the vehicle's own flight");
                continue;
            };
            let kept = match leg.kind {
                LegKind::Leg => &mut self.legs,
                LegKind::FlyBack => &mut self.fly_backs,
                LegKind::TakeOff => &mut self.take_offs,
                LegKind::Landing => &mut self.landings,
            };
            kept.push_back(r);
            while kept.len() > params.window {
                kept.pop_front();
            }
        }
        self.flights += 1;
    }

    /// The factors the decisions use: each kind's robust estimate once it has `min_samples`, else 1
    /// (the model); always 1 when calibration is off.
    pub fn scale(&self, params: &CalibrationParams) -> TimeScale {
        if !params.enabled {
            return TimeScale::default();
        }
        let factor = |ratios: &VecDeque<f64>| {
            let recent = ratios.iter().rev().take(params.window);
            if ratios.len() >= params.min_samples.min(params.window) { log_median(recent.copied()) } else { 1.0 }
        };
        TimeScale {
            leg: factor(&self.legs),
            ret: factor(&self.fly_backs),
            take_off: factor(&self.take_offs),
            landing: factor(&self.landings),
        }
    }

    /// Refuses a file whose numbers cannot be ratios of flight times.
    pub fn check(&self) -> Result<(), FieldError> {
        if self.schema != SCHEMA {
            return Err(FieldError::new(
                "schema",
                format!("{} is not {SCHEMA}, the version this agent reads", self.schema),
            ));
        }
        let kinds = [
            ("legs", &self.legs),
            ("fly_backs", &self.fly_backs),
            ("take_offs", &self.take_offs),
            ("landings", &self.landings),
        ];
        if let Some(i) = self.drains.0.iter().position(|d| !(d.is_finite() && *d > 0.0 && *d < 100.0)) {
            return Err(FieldError::here(format!("{} is not a drain in %/s", self.drains.0[i]))
                .at_index(i)
                .within("drains"));
        }
        for (key, ratios) in kinds {
            if ratios.len() > 1000 {
                return Err(FieldError::new(
                    key,
                    format!("{} samples, more than the largest window (1000)", ratios.len()),
                ));
            }
            if let Some(i) = ratios.iter().position(|r| !(1.0 / MAX_RATIO..=MAX_RATIO).contains(r)) {
                return Err(FieldError::here(format!("{} is not a ratio of flight times", ratios[i]))
                    .at_index(i)
                    .within(key));
            }
        }
        Ok(())
    }
}

/// The median of `ratios` taken on their logarithms: for an even count, the geometric mean of the
/// two middle ones. 1 for none.
fn log_median(ratios: impl Iterator<Item = f64>) -> f64 {
    let mut logs: Vec<f64> = ratios.map(f64::ln).collect();
    if logs.is_empty() {
        return 1.0;
    }
    logs.sort_by(f64::total_cmp);
    let n = logs.len();
    let mid = if n % 2 == 1 { logs[n / 2] } else { 0.5 * (logs[n / 2 - 1] + logs[n / 2]) };
    mid.exp()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn leg(kind: LegKind, model_s: f64, measured_s: f64) -> LegTime {
        LegTime { kind, to: "p".into(), distance_m: 50.0, model_s, predicted_s: model_s, measured_s }
    }

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-12
    }

    #[test]
    fn the_estimate_is_the_median_ratio_once_enough_legs_were_measured() {
        let params = CalibrationParams { enabled: true, min_samples: 3, window: 50 };
        let mut c = Calibration::new();
        // Ratios 1.5 and 1.2: two samples, fewer than min_samples, so the bare model.
        c.add(&[leg(LegKind::Leg, 14.0, 21.0), leg(LegKind::Leg, 10.0, 12.0)], &params);
        assert_eq!(c.scale(&params), TimeScale::default());
        // A third, 1.4: the median of {1.2, 1.4, 1.5} is 1.4.
        c.add(&[leg(LegKind::Leg, 10.0, 14.0)], &params);
        assert!(close(c.scale(&params).leg, 1.4), "{:?}", c.scale(&params));
        // A fourth, 1.6: the middle two are 1.4 and 1.5, their geometric mean sqrt(2.1).
        c.add(&[leg(LegKind::Leg, 10.0, 16.0)], &params);
        assert!(close(c.scale(&params).leg, 2.1_f64.sqrt()));
        // Fly-backs are kept apart: none yet.
        assert_eq!(c.scale(&params).ret, 1.0);
        assert_eq!((c.flights, c.legs.len(), c.fly_backs.len()), (3, 4, 0));
        // Off: the model, whatever was measured.
        assert_eq!(c.scale(&CalibrationParams { enabled: false, ..params }), TimeScale::default());
    }

    #[test]
    fn a_few_bad_legs_hardly_move_it() {
        let params = CalibrationParams::default();
        let mut c = Calibration::new();
        let steady: Vec<LegTime> =
            (0..20).map(|i| leg(LegKind::FlyBack, 13.2, 13.2 * (1.30 + 0.001 * i as f64))).collect();
        c.add(&steady, &params);
        let before = c.scale(&params).ret;
        assert!(close(before, (1.309_f64 * 1.310).sqrt()), "{before}");
        // Three legs three times as long (a gust, a takeover, a hold): the median moves by one and
        // a half places in the sorted ratios, 0.1 %. A mean would have moved by 23 %.
        c.add(
            &[leg(LegKind::FlyBack, 13.2, 39.6), leg(LegKind::FlyBack, 13.2, 39.6), leg(LegKind::FlyBack, 13.2, 39.6)],
            &params,
        );
        let after = c.scale(&params).ret;
        assert!(close(after, 1.311), "{after}");
        assert!((after / before - 1.0).abs() < 2e-3);
    }

    #[test]
    fn samples_that_are_not_the_vehicles_flight_are_left_out() {
        let params = CalibrationParams { min_samples: 1, ..CalibrationParams::default() };
        let mut c = Calibration::new();
        c.add(
            &[
                leg(LegKind::Leg, 0.5, 0.7),   // too short to time
                leg(LegKind::Leg, 14.0, 70.0), // 5×: a hold or a takeover
                leg(LegKind::Leg, 14.0, 3.0),  // cut short
                leg(LegKind::Leg, 14.0, f64::NAN),
                leg(LegKind::Leg, 14.0, 28.0), // 2×: slow, but a flight
            ],
            &params,
        );
        assert_eq!(c.legs, [2.0]);
        assert_eq!(c.scale(&params).leg, 2.0);
    }

    #[test]
    fn the_window_keeps_the_most_recent_samples() {
        let params = CalibrationParams { enabled: true, min_samples: 2, window: 3 };
        let mut c = Calibration::new();
        let legs: Vec<LegTime> = [1.1, 1.2, 1.3, 1.9, 2.0].iter().map(|r| leg(LegKind::Leg, 10.0, 10.0 * r)).collect();
        c.add(&legs, &params);
        assert_eq!(c.legs.len(), 3);
        // A repaired vehicle: only 1.3, 1.9 and 2.0 remain, and their median is 1.9.
        assert!(close(c.scale(&params).leg, 1.9));
    }

    #[test]
    fn a_file_with_impossible_ratios_is_refused_naming_the_sample() {
        let mut c = Calibration::new();
        c.legs = [1.2, 1.3].into();
        assert!(c.check().is_ok());
        c.fly_backs = [1.1, 0.0].into();
        let e = c.check().unwrap_err();
        assert_eq!(e.path(), "fly_backs[1]");
        c.schema = 7;
        assert_eq!(c.check().unwrap_err().path(), "schema");
    }

    #[test]
    fn min_samples_above_the_window_waits_for_a_full_window() {
        let params = CalibrationParams { enabled: true, min_samples: 9, window: 3 };
        let mut c = Calibration::new();
        c.add(&[leg(LegKind::Leg, 10.0, 12.0), leg(LegKind::Leg, 10.0, 12.0)], &params);
        assert_eq!(c.scale(&params).leg, 1.0);
        c.add(&[leg(LegKind::Leg, 10.0, 12.0)], &params);
        assert!(close(c.scale(&params).leg, 1.2));
    }
}
