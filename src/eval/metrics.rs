//! The study's metrics (docs/results.md#the-evaluations-setup): per mission, the decisions opposite to `knowledgeable`'s and the
//! relative mission-time increase `(T_method − T_knowledgeable) / T_knowledgeable`, both averaged
//! over the runs; per method and scenario, the maximum and the median of the per-mission increase,
//! ignoring the first mission (when no method knows anything yet).

use serde::Serialize;

use crate::eval::runner::MissionOutcome;

/// A method's per-mission averages in one scenario.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Series {
    pub method: String,
    /// Mean opposite decisions per mission.
    pub opposite: Vec<f64>,
    /// Mean relative time increase per mission (0.05 = 5 %).
    pub increase: Vec<f64>,
    /// Mean mission time per mission, s: what compares setups whose references differ (a
    /// calibrated and an uncalibrated experiment, docs/calibration.md).
    pub time_s: Vec<f64>,
    /// Per mission, the share of runs whose decisions were all the same (stay everywhere, or go
    /// everywhere).
    pub uniform: Vec<f64>,
    /// Per mission, the share of runs whose decisions were all the same while knowledgeable's were
    /// not: what tells a constant from a learner on plans whose best decisions are often uniform
    /// themselves (the study's plateaus).
    pub uniform_alone: Vec<f64>,
}

/// What the table shows for one method in one scenario.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Figures {
    pub max_increase: f64,
    pub median_increase: f64,
    pub mean_increase: f64,
    pub mean_opposite: f64,
    /// Mean mission time, s.
    pub mean_time_s: f64,
    /// The share of missions, over the runs, whose decisions were all the same.
    pub uniform: f64,
    /// The share of missions, over the runs, whose decisions were all the same and knowledgeable's
    /// were not.
    pub uniform_alone: f64,
}

/// Averages over runs: `runs[r]` is run `r` of the method, `reference[r]` of knowledgeable.
pub fn series(method: &str, runs: &[&[MissionOutcome]], reference: &[&[MissionOutcome]]) -> Series {
    let missions = reference.first().map_or(0, |r| r.len());
    let n = runs.len().max(1) as f64;
    let mut opposite = vec![0.0; missions];
    let mut increase = vec![0.0; missions];
    let mut time_s = vec![0.0; missions];
    let mut uniform = vec![0.0; missions];
    let mut uniform_alone = vec![0.0; missions];
    for (run, refr) in runs.iter().zip(reference) {
        for (k, (m, r)) in run.iter().zip(refr.iter()).enumerate() {
            opposite[k] += m.decisions.iter().zip(&r.decisions).filter(|(a, b)| a != b).count() as f64 / n;
            increase[k] += (m.time_s - r.time_s) / r.time_s / n;
            time_s[k] += m.time_s / n;
            let (same, best_same) = (is_uniform(&m.decisions), is_uniform(&r.decisions));
            uniform[k] += f64::from(u8::from(same)) / n;
            uniform_alone[k] += f64::from(u8::from(same && !best_same)) / n;
        }
    }
    Series { method: method.to_string(), opposite, increase, time_s, uniform, uniform_alone }
}

/// Whether every point decided got the same decision (points left undecided do not count).
pub fn is_uniform<T: PartialEq>(decisions: &[Option<T>]) -> bool {
    let mut decided = decisions.iter().flatten();
    match decided.next() {
        Some(first) => decided.all(|d| d == first),
        None => true,
    }
}

/// The median of `xs` (mean of the middle two for an even count); 0 for none.
pub fn median(xs: &[f64]) -> f64 {
    let mut v = xs.to_vec();
    v.sort_by(f64::total_cmp);
    match v.len() {
        0 => 0.0,
        n if n % 2 == 1 => v[n / 2],
        n => (v[n / 2 - 1] + v[n / 2]) / 2.0,
    }
}

/// What a box plot of some values draws: the box from the first to the third quartile with the
/// median in it, whiskers to the most extreme values within 1.5 × IQR of the box (never beyond
/// the data, as a whisker at the fence itself would be), every value outside them, and the
/// maximum (the table's headline figure) whether it is an outlier or not.
#[derive(Debug, Clone, PartialEq)]
pub struct BoxStats {
    pub q1: f64,
    pub median: f64,
    pub q3: f64,
    pub low: f64,
    pub high: f64,
    pub outliers: Vec<f64>,
    pub max: f64,
}

/// The `p`-quantile of sorted `v` by linear interpolation between order statistics (NumPy's and
/// R's default, type 7).
fn quantile(v: &[f64], p: f64) -> f64 {
    let h = (v.len() - 1) as f64 * p;
    let (lo, hi) = (h.floor() as usize, h.ceil() as usize);
    v[lo] + (h - lo as f64) * (v[hi] - v[lo])
}

/// [`BoxStats`] of `xs`; `None` for no values.
pub fn box_stats(xs: &[f64]) -> Option<BoxStats> {
    let mut v: Vec<f64> = xs.iter().copied().filter(|x| x.is_finite()).collect();
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    let (q1, median, q3) = (quantile(&v, 0.25), quantile(&v, 0.5), quantile(&v, 0.75));
    let iqr = q3 - q1;
    let (lower_fence, upper_fence) = (q1 - 1.5 * iqr, q3 + 1.5 * iqr);
    let inside = || v.iter().copied().filter(|&x| x >= lower_fence && x <= upper_fence);
    let low = inside().fold(f64::INFINITY, f64::min);
    let high = inside().fold(f64::NEG_INFINITY, f64::max);
    let outliers = v.iter().copied().filter(|&x| x < lower_fence || x > upper_fence).collect();
    Some(BoxStats { q1, median, q3, low, high, outliers, max: v[v.len() - 1] })
}

/// The table's figures, ignoring the first mission.
pub fn figures(s: &Series) -> Figures {
    let inc = s.increase.get(1..).unwrap_or(&[]);
    let opp = s.opposite.get(1..).unwrap_or(&[]);
    let mean = |xs: &[f64]| if xs.is_empty() { 0.0 } else { xs.iter().sum::<f64>() / xs.len() as f64 };
    Figures {
        max_increase: if inc.is_empty() { 0.0 } else { inc.iter().copied().fold(f64::NEG_INFINITY, f64::max) },
        median_increase: median(inc),
        mean_increase: mean(inc),
        mean_opposite: mean(opp),
        mean_time_s: mean(s.time_s.get(1..).unwrap_or(&[])),
        uniform: mean(s.uniform.get(1..).unwrap_or(&[])),
        uniform_alone: mean(s.uniform_alone.get(1..).unwrap_or(&[])),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_mission_is_uniform_when_every_decided_point_got_the_same_decision() {
        use crate::decision::Decision::{Go, Stay};
        assert!(is_uniform(&[Some(Go), None, Some(Go)]));
        assert!(!is_uniform(&[Some(Go), Some(Stay), Some(Go)]));
        assert!(is_uniform::<crate::decision::Decision>(&[None, None]));
        let m = |d: Vec<Option<crate::decision::Decision>>| MissionOutcome { time_s: 100.0, decisions: d };
        // The reference is uniform in the first mission and not in the second.
        let refr = [m(vec![Some(Stay), Some(Stay)]), m(vec![Some(Stay), Some(Go)])];
        let constant = [m(vec![Some(Stay), Some(Stay)]), m(vec![Some(Go), Some(Go)])];
        let learner = [m(vec![Some(Stay), Some(Stay)]), m(vec![Some(Stay), Some(Go)])];
        let s = series("x", &[&constant, &learner], &[&refr, &refr]);
        assert_eq!(s.uniform, [1.0, 0.5]);
        assert_eq!(s.uniform_alone, [0.0, 0.5], "uniform like the reference is not counted");
        let f = figures(&s);
        assert_eq!((f.uniform, f.uniform_alone), (0.5, 0.5), "missions 2..N");
        let best = series("knowledgeable", &[&refr], &[&refr]);
        assert_eq!(best.uniform_alone, [0.0, 0.0]);
    }

    #[test]
    fn whiskers_stay_within_the_data_and_outliers_are_kept() {
        // Mostly 0 with a few large values: the box is flat at 0, and the maximum is an outlier.
        let mut xs = vec![0.0; 36];
        xs.extend([0.5, 2.0, 24.0]);
        let b = box_stats(&xs).unwrap();
        assert_eq!((b.q1, b.median, b.q3), (0.0, 0.0, 0.0));
        assert_eq!((b.low, b.high), (0.0, 0.0), "whiskers at the data, not at fences of ±0");
        assert_eq!(b.outliers, [0.5, 2.0, 24.0]);
        assert_eq!(b.max, 24.0, "the headline figure is drawn");
        // Spread data: quartiles by interpolation, whiskers at the extreme values inside the fences.
        let b = box_stats(&[1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 100.0]).unwrap();
        assert_eq!((b.q1, b.median, b.q3), (3.0, 5.0, 7.0));
        assert_eq!((b.low, b.high), (1.0, 8.0), "fences at -3 and 13; no whisker below the smallest value");
        assert_eq!((b.outliers.as_slice(), b.max), ([100.0].as_slice(), 100.0));
        // Counts of opposite decisions never get whiskers below 0 or above the most seen.
        let b = box_stats(&[0.0, 0.0, 1.0, 80.0, 81.0, 81.0]).unwrap();
        assert!(b.low >= 0.0 && b.high <= 81.0, "{b:?}");
        assert_eq!(box_stats(&[]), None);
        assert_eq!(box_stats(&[3.0]).map(|b| (b.low, b.high, b.max)), Some((3.0, 3.0, 3.0)));
    }

    use crate::decision::Decision;

    fn m(t: f64, went: &[bool]) -> MissionOutcome {
        let decisions = went.iter().map(|&g| Some(if g { Decision::Go } else { Decision::Stay })).collect();
        MissionOutcome { time_s: t, decisions }
    }

    #[test]
    fn knowledgeable_against_itself_is_zero() {
        let r = vec![m(100.0, &[true, false]), m(90.0, &[false, false])];
        let s = series("knowledgeable", &[&r, &r], &[&r, &r]);
        assert_eq!(s.opposite, [0.0, 0.0]);
        assert_eq!(s.increase, [0.0, 0.0]);
        let f = figures(&s);
        assert_eq!((f.max_increase, f.median_increase, f.mean_opposite), (0.0, 0.0, 0.0));
    }

    #[test]
    fn averages_over_runs_and_ignores_the_first_mission() {
        let k = vec![m(100.0, &[true, true]), m(100.0, &[true, true]), m(100.0, &[true, true])];
        let a = vec![m(200.0, &[false, false]), m(110.0, &[false, true]), m(100.0, &[true, true])];
        let b = vec![m(200.0, &[false, false]), m(130.0, &[false, false]), m(104.0, &[true, true])];
        let s = series("x", &[&a, &b], &[&k, &k]);
        assert_eq!(s.opposite, [2.0, 1.5, 0.0]);
        assert!((s.increase[1] - 0.2).abs() < 1e-12 && (s.increase[2] - 0.02).abs() < 1e-12);
        let f = figures(&s);
        assert!((f.max_increase - 0.2).abs() < 1e-12, "the first mission's 100 % is ignored");
        assert!((f.median_increase - 0.11).abs() < 1e-12);
        assert!((f.mean_opposite - 0.75).abs() < 1e-12);
        // The method's own mission time, averaged over runs: 120 and 102 s after the first.
        assert_eq!(s.time_s, [200.0, 120.0, 102.0]);
        assert!((f.mean_time_s - 111.0).abs() < 1e-12);
    }

    #[test]
    fn median_of_odd_and_even_counts() {
        assert_eq!(median(&[3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(&[4.0, 1.0, 2.0, 3.0]), 2.5);
        assert_eq!(median(&[]), 0.0);
    }
}
