//! The third decision, *go slowly* (the study's suggestion for future work): fly on while processing
//! runs, but at a lower cruise speed, so that coming back after an event costs less; once processing
//! finds nothing, speed up to the cruise speed for the rest of the leg.
//!
//! Expected cost of each decision at a point with event probability `p`, counted from the moment
//! processing starts and leaving out what every decision pays (`senseT`, `p·actT`, the leg itself):
//!
//! ```text
//! stay            procT
//! go              (1 − p)·max(0, procT − flyT) + p·(procT + retT)
//! go slowly (v')  (1 − p)·lost(v')             + p·(procT + retT(v'))
//! ```
//!
//! with `lost(v')` and `retT(v')` from [`FlightModel::slow_leg`]. The three-way choice takes the
//! cheapest; ties keep the simpler decision (stay, then go, then the faster slow speed).

use serde::{Deserialize, Deserializer, Serialize, Serializer};

use crate::check::{FieldError, Validate};
use crate::decision::{Decision, Geometry};
use crate::flight::FlightModel;
use crate::geo::Enu;

/// A slower cruise speed, in whole centimetres per second, so that decisions compare exactly.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct SlowSpeed(u16);

impl SlowSpeed {
    /// The speed `m_s` metres per second rounded to the centimetre; `None` unless it is between
    /// 1 cm/s and 655 m/s.
    pub fn from_m_s(m_s: f64) -> Option<SlowSpeed> {
        let cm = (m_s * 100.0).round();
        (cm.is_finite() && (1.0..=f64::from(u16::MAX)).contains(&cm)).then_some(SlowSpeed(cm as u16))
    }

    pub fn m_s(self) -> f64 {
        f64::from(self.0) / 100.0
    }
}

impl Serialize for SlowSpeed {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_f64(self.m_s())
    }
}

impl<'de> Deserialize<'de> for SlowSpeed {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let m_s = f64::deserialize(d)?;
        SlowSpeed::from_m_s(m_s)
            .ok_or_else(|| serde::de::Error::custom(format!("{m_s} is not a speed in m/s (0.01 to 655)")))
    }
}

/// `[methods.go_slow]`: the slower speeds the three-way methods (`knowledgeable-slow`,
/// `bayes-slow`) choose from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GoSlowParams {
    /// Cruise speeds for a slow go, m/s, each below `flight.cruise_speed`.
    pub speeds: Vec<f64>,
}

impl Default for GoSlowParams {
    fn default() -> Self {
        GoSlowParams { speeds: vec![1.0, 1.5, 2.0, 2.5, 3.0, 3.5] }
    }
}

/// Every speed must be a positive number below the cruise speed, the context.
impl Validate for GoSlowParams {
    type Context = f64;

    fn validate_in(&self, cruise_speed: f64) -> Result<(), FieldError> {
        if self.speeds.is_empty() {
            return Err(FieldError::new("speeds", "is empty: give at least one speed in m/s"));
        }
        match self.speeds.iter().find(|v| !(v.is_finite() && **v >= 0.01 && **v < cruise_speed)) {
            Some(v) => Err(FieldError::new(
                "speeds",
                format!("{v} m/s must be at least 0.01 and below the cruise speed {cruise_speed}"),
            )),
            None => Ok(()),
        }
    }
}

impl GoSlowParams {
    /// The speeds below `cruise_speed` as decisions can carry them, fastest first (ties keep the
    /// faster one).
    pub fn slow_speeds(&self, cruise_speed: f64) -> Vec<SlowSpeed> {
        let mut v: Vec<SlowSpeed> =
            self.speeds.iter().filter_map(|&s| SlowSpeed::from_m_s(s)).filter(|v| v.m_s() < cruise_speed).collect();
        v.sort_unstable_by(|a, b| b.cmp(a));
        v.dedup();
        v
    }
}

/// The expected cost, in seconds, of `decision` at point `point` with event probability `p` (see the
/// module's table).
pub fn expected_cost(geometry: &Geometry, point: usize, p: f64, proc_t: f64, decision: Decision) -> f64 {
    let leg = geometry.next_leg[point];
    let scale = geometry.scale;
    match decision {
        Decision::Stay => proc_t,
        Decision::Go => {
            (1.0 - p) * (proc_t - geometry.leg_t(point)).max(0.0) + p * (proc_t + geometry.ret_t(point, proc_t))
        }
        Decision::GoSlow(v) => {
            // The calibration is measured at the cruise speed; a slow leg is scaled alike.
            let slow = geometry.flight.slow_leg(leg, proc_t, v.m_s());
            (1.0 - p) * scale.leg * slow.lost + p * (proc_t + scale.ret * slow.ret_t)
        }
    }
}

/// The cheapest of stay, go and a slow go at each of `speeds` (fastest first), for event
/// probability `p`. Ties keep the earlier candidate: stay, go, then the faster speed.
pub fn best_of_three(geometry: &Geometry, point: usize, p: f64, proc_t: f64, speeds: &[SlowSpeed]) -> Decision {
    let candidates = [Decision::Stay, Decision::Go].into_iter().chain(speeds.iter().map(|&v| Decision::GoSlow(v)));
    let mut best = (Decision::Stay, f64::INFINITY);
    for d in candidates {
        let cost = expected_cost(geometry, point, p, proc_t, d);
        if cost < best.1 {
            best = (d, cost);
        }
    }
    best.0
}

/// One line of `staygo-agent sweep go-slow`: the expected cost of each decision at probability `p`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SweepRow {
    pub p: f64,
    pub stay: f64,
    pub go: f64,
    /// The cheapest slow go: its speed and cost.
    pub slow: (SlowSpeed, f64),
    /// What the three-way choice decides.
    pub best: Decision,
    /// Seconds the three-way choice saves over the two-way one (0 where it is the same decision).
    pub gain: f64,
}

/// The expected costs of stay, go and the best slow go at `speeds` for each probability in `ps`, on a
/// leg of `leg` metres with processing taking `proc_t` seconds.
pub fn sweep(flight: FlightModel, leg: f64, proc_t: f64, speeds: &[SlowSpeed], ps: &[f64]) -> Vec<SweepRow> {
    let g = Geometry { flight, scale: Default::default(), positions: vec![Enu::default()], next_leg: vec![leg] };
    ps.iter()
        .filter_map(|&p| {
            let cost = |d| expected_cost(&g, 0, p, proc_t, d);
            // The first of equally cheap speeds: the faster one.
            let slow = speeds.iter().map(|&v| (v, cost(Decision::GoSlow(v)))).min_by(|a, b| a.1.total_cmp(&b.1))?;
            let (stay, go) = (cost(Decision::Stay), cost(Decision::Go));
            let best = best_of_three(&g, 0, p, proc_t, speeds);
            Some(SweepRow { p, stay, go, slow, best, gain: stay.min(go) - cost(best) })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::decision::test_support::line;

    fn speeds(list: &[f64]) -> Vec<SlowSpeed> {
        GoSlowParams { speeds: list.to_vec() }.slow_speeds(4.0)
    }

    #[test]
    fn costs_by_hand_on_the_study_leg() {
        let g = line(2, 50.0);
        // p = 0.3: stay 10; go 0.3·(10 + 13.2) = 6.96; 2 m/s 0.7·4.6 + 0.3·17.4 = 8.44.
        assert!((expected_cost(&g, 0, 0.3, 10.0, Decision::Stay) - 10.0).abs() < 1e-9);
        assert!((expected_cost(&g, 0, 0.3, 10.0, Decision::Go) - 6.96).abs() < 1e-9);
        let two = Decision::GoSlow(SlowSpeed::from_m_s(2.0).unwrap());
        assert!((expected_cost(&g, 0, 0.3, 10.0, two) - 8.44).abs() < 1e-9);
    }

    #[test]
    fn the_three_way_choice_is_the_two_way_one_away_from_the_threshold() {
        let g = line(2, 50.0);
        let s = speeds(&[1.0, 2.0, 3.0, 3.5]);
        assert_eq!(best_of_three(&g, 0, 0.2, 10.0, &s), Decision::Go);
        assert_eq!(best_of_three(&g, 0, 0.4, 10.0, &s), Decision::Go);
        assert_eq!(best_of_three(&g, 0, 0.45, 10.0, &s), Decision::Stay);
        assert_eq!(best_of_three(&g, 0, 0.8, 10.0, &s), Decision::Stay);
        // 3.5 m/s loses 1.075 s without an event and is back in 11.75 s after one. At p = 0.43: go
        // 0.43·23.2 = 9.976 s, stay 10, 3.5 m/s 0.57·1.075 + 0.43·21.75 = 9.96525 — the only window
        // where it wins is p in about [0.4258, 0.4317] (see docs/go-slow.md).
        let fast_slow = Decision::GoSlow(SlowSpeed::from_m_s(3.5).unwrap());
        assert_eq!(best_of_three(&g, 0, 0.43, 10.0, &s), fast_slow);
        assert!((expected_cost(&g, 0, 0.43, 10.0, fast_slow) - 9.96525).abs() < 1e-9);
        assert_eq!(best_of_three(&g, 0, 0.425, 10.0, &s), Decision::Go);
        assert_eq!(best_of_three(&g, 0, 0.432, 10.0, &s), Decision::Stay);
    }

    #[test]
    fn the_sweep_finds_the_narrow_window_where_a_slow_go_pays() {
        let ps: Vec<f64> = (0..=1000).map(|k| f64::from(k) / 1000.0).collect();
        let rows = sweep(FlightModel::default(), 50.0, 10.0, &speeds(&[1.0, 2.0, 3.0, 3.5]), &ps);
        let wins: Vec<&SweepRow> = rows.iter().filter(|r| matches!(r.best, Decision::GoSlow(_))).collect();
        assert_eq!(wins.first().map(|r| r.p), Some(0.426));
        assert_eq!(wins.last().map(|r| r.p), Some(0.431));
        let best = wins.iter().map(|r| r.gain).fold(0.0, f64::max);
        // Largest at p = 0.431: go 0.431·23.2 = 9.9992 s, 3.5 m/s 0.569·1.075 + 0.431·21.75 = 9.985925.
        assert!((best - 0.013275).abs() < 1e-9, "{best}");
        assert!(rows.iter().all(|r| r.gain >= 0.0 && (r.gain > 0.0) == matches!(r.best, Decision::GoSlow(_))));
    }

    #[test]
    fn speeds_are_checked_and_sorted_fastest_first() {
        assert!(GoSlowParams::default().validate_in(4.0).is_ok());
        assert_eq!(GoSlowParams { speeds: vec![] }.validate_in(4.0).unwrap_err().path(), "speeds");
        let err = GoSlowParams { speeds: vec![2.0, 4.0] }.validate_in(4.0).unwrap_err().problem().to_string();
        assert_eq!(err, "4 m/s must be at least 0.01 and below the cruise speed 4");
        assert_eq!(speeds(&[1.0, 3.0, 3.0, 2.0, 4.5]).iter().map(|v| v.m_s()).collect::<Vec<_>>(), [3.0, 2.0, 1.0]);
        let json = serde_json::to_string(&Decision::GoSlow(SlowSpeed::from_m_s(2.5).unwrap())).unwrap();
        assert_eq!(json, r#"{"go-slow":2.5}"#);
        assert_eq!(
            serde_json::from_str::<Decision>(r#"{"go-slow":2.5}"#).unwrap(),
            serde_json::from_str(&json).unwrap()
        );
        assert!(serde_json::from_str::<Decision>(r#"{"go-slow":-1}"#).is_err());
    }
}
