//! `regression` and `regression-tuned` (docs/methods.md#regression): the method of Polychronis,
//! Koutsoubelias & Lalis ("Should I Stay or Should I Go", arXiv 2409.04764), as reconstructed here.
//!
//! Per point, a CART decision-tree regressor (squared error, one feature: the mission index) is fitted
//! to the outcomes in memory and predicts the event probability of the next mission;
//! docs/methods.md#the-decision-rule's inequality decides. With one feature and a query beyond every
//! training index, the prediction is the mean of the right-most leaf: the tree finds the most recent
//! regime. An anomaly detector clears every point's memory (keeping the newest mission) when the mean
//! absolute difference between a mission's outcomes and the probabilities predicted for it exceeds
//! `anomaly_threshold`. First mission: stay everywhere (nothing to predict from).
//!
//! `regression` is the predecessor's method as described: the memory holds everything since the
//! last reset and the tree is grown as scikit-learn grows it by default (no depth limit).
//! `regression-tuned` is the configuration `staygo-agent sweep regression` chose: a sliding window
//! of 10 missions and trees of depth 3.

use std::collections::VecDeque;

use serde::{Deserialize, Serialize};

use crate::check::{FieldError, Validate};
use crate::decision::knowledgeable::decide_with;
use crate::decision::{
    Decision, DecisionError, DecisionMethod, Geometry, MissionBrief, check_points, load_versioned, save_versioned,
};

const VERSION: u32 = 1;

/// The regression method's parameters (config `[methods.regression]` and
/// `[methods.regression_tuned]`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RegressionParams {
    /// Missions kept in memory, `M`; 0: every mission since the last reset.
    pub window: usize,
    /// Maximum depth of each tree; 0: none (split until the leaves are pure).
    pub max_depth: usize,
    /// Mean absolute prediction error of a mission above which memory is cleared; above 1 never.
    pub anomaly_threshold: f64,
}

impl RegressionParams {
    /// The predecessor's method: memory since the last reset, scikit-learn's unlimited depth.
    pub const PREDECESSOR: RegressionParams = RegressionParams { window: 0, max_depth: 0, anomaly_threshold: 0.5 };

    /// The sweep's choice (docs/results.md#regression-tuneds-parameters).
    pub const TUNED: RegressionParams = RegressionParams { window: 10, max_depth: 3, anomaly_threshold: 0.6 };

    /// The window as a bound: `None` for everything since the last reset.
    fn window(&self) -> Option<usize> {
        (self.window > 0).then_some(self.window)
    }
}

impl Default for RegressionParams {
    fn default() -> Self {
        RegressionParams::PREDECESSOR
    }
}

/// `[methods.regression_tuned]`: the same parameters, whose omitted keys default to
/// [`RegressionParams::TUNED`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(from = "TunedKeys", into = "RegressionParams")]
pub struct TunedRegressionParams(pub RegressionParams);

impl Default for TunedRegressionParams {
    fn default() -> Self {
        TunedRegressionParams(RegressionParams::TUNED)
    }
}

impl From<TunedRegressionParams> for RegressionParams {
    fn from(t: TunedRegressionParams) -> RegressionParams {
        t.0
    }
}

/// The keys of `[methods.regression_tuned]` as written.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct TunedKeys {
    window: Option<usize>,
    max_depth: Option<usize>,
    anomaly_threshold: Option<f64>,
}

impl From<TunedKeys> for TunedRegressionParams {
    fn from(k: TunedKeys) -> TunedRegressionParams {
        let t = RegressionParams::TUNED;
        TunedRegressionParams(RegressionParams {
            window: k.window.unwrap_or(t.window),
            max_depth: k.max_depth.unwrap_or(t.max_depth),
            anomaly_threshold: k.anomaly_threshold.unwrap_or(t.anomaly_threshold),
        })
    }
}

impl Validate for RegressionParams {
    type Context = ();

    fn validate_in(&self, (): ()) -> Result<(), FieldError> {
        use crate::check::range::{count, float};
        count("window", self.window, 0, 1000, " missions")?;
        count("max_depth", self.max_depth, 0, 32, "")?;
        float("anomaly_threshold", self.anomaly_threshold, 0.0, 1000.0, "")
    }
}

/// Sum of squared errors around the mean of `s` ones among `n` binary outcomes, as the exact
/// fraction `s·(n − s) / n` (numerator, denominator), so that ties are ties.
fn sse(s: i64, n: i64) -> (i64, i64) {
    (s * (n - s), n.max(1))
}

/// CART's prediction, at an index beyond all of `outcomes` (in mission order), of a tree of depth
/// `max_depth` (0: unlimited): follow the best squared-error split into the right child until the
/// depth is spent, the node is pure or cannot be split.
///
/// Unlimited, the tree splits until its leaves are pure, and the right-most leaf is the trailing run
/// of equal outcomes: the prediction is the last outcome. That is computed directly.
pub fn predict_next(outcomes: &[bool], max_depth: usize) -> Option<f64> {
    if max_depth == 0 {
        return outcomes.last().map(|&e| if e { 1.0 } else { 0.0 });
    }
    let mut node = outcomes;
    for _ in 0..max_depth {
        let n = node.len() as i64;
        let ones = node.iter().filter(|&&e| e).count() as i64;
        if n < 2 || ones == 0 || ones == n {
            break;
        }
        // The first split with the least total squared error (left + right), compared exactly.
        let mut best: Option<(usize, i128, i128)> = None;
        let mut left_ones = 0i64;
        for cut in 1..node.len() {
            left_ones += i64::from(node[cut - 1]);
            let (a, b) = sse(left_ones, cut as i64);
            let (c, d) = sse(ones - left_ones, n - cut as i64);
            let (num, den) =
                (i128::from(a) * i128::from(d) + i128::from(c) * i128::from(b), i128::from(b) * i128::from(d));
            let better = best.is_none_or(|(_, bn, bd)| num * bd < bn * den);
            if better {
                best = Some((cut, num, den));
            }
        }
        match best {
            Some((cut, _, _)) => node = &node[cut..],
            None => break,
        }
    }
    (!node.is_empty()).then(|| node.iter().filter(|&&e| e).count() as f64 / node.len() as f64)
}

/// The anomaly detector: whether the mean absolute difference between the probabilities
/// `predicted` for a mission and its outcomes exceeds `threshold` (points with either unknown do
/// not count; a mission with none is no anomaly).
pub(crate) fn is_anomaly(predicted: &[Option<f64>], outcomes: &[Option<bool>], threshold: f64) -> bool {
    let errors: Vec<f64> = predicted
        .iter()
        .zip(outcomes)
        .filter_map(|(p, e)| Some((p.as_ref()? - if (*e)? { 1.0 } else { 0.0 }).abs()))
        .collect();
    !errors.is_empty() && errors.iter().sum::<f64>() / errors.len() as f64 > threshold
}

/// The regression baseline for every point of interest.
#[derive(Debug, Clone, PartialEq)]
pub struct Regression {
    name: &'static str,
    geometry: Geometry,
    params: RegressionParams,
    state: State,
    /// This mission's outcomes, committed at `mission_end`.
    pending: Vec<Option<bool>>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct State {
    /// `memory[i]`: point `i`'s outcomes of the last missions, oldest first.
    memory: Vec<VecDeque<bool>>,
    /// The probability predicted for each point this mission (`None`: nothing to predict from).
    predicted: Vec<Option<f64>>,
    /// Memory clears by the anomaly detector so far.
    anomalies: u64,
}

impl Regression {
    /// `name`: `regression` or `regression-tuned`, as the method registry calls it.
    pub fn new(name: &'static str, geometry: Geometry, params: RegressionParams) -> Self {
        let n = geometry.len();
        Regression {
            name,
            geometry,
            params,
            state: State { memory: vec![VecDeque::new(); n], predicted: vec![None; n], anomalies: 0 },
            pending: vec![None; n],
        }
    }

    /// The probability predicted for point `i` this mission.
    pub fn predicted(&self, i: usize) -> Option<f64> {
        self.state.predicted[i]
    }

    /// How often the anomaly detector cleared the memory.
    pub fn anomalies(&self) -> u64 {
        self.state.anomalies
    }
}

impl DecisionMethod for Regression {
    fn name(&self) -> &'static str {
        self.name
    }

    fn mission_begin(&mut self, brief: &MissionBrief) -> Result<(), DecisionError> {
        self.geometry.begin(brief);
        self.pending.fill(None);
        let depth = self.params.max_depth;
        for (p, mem) in self.state.predicted.iter_mut().zip(self.state.memory.iter_mut()) {
            *p = predict_next(mem.make_contiguous(), depth);
        }
        Ok(())
    }

    fn decide(&mut self, point: usize, proc_t: f64) -> Decision {
        match self.state.predicted[point] {
            Some(p) => decide_with(p, proc_t, self.geometry.ret_t(point, proc_t)),
            None => Decision::Stay,
        }
    }

    fn feedback(&mut self, point: usize, _decision: Decision, event: bool) {
        self.pending[point] = Some(event);
    }

    fn mission_end(&mut self) {
        if is_anomaly(&self.state.predicted, &self.pending, self.params.anomaly_threshold) {
            self.state.anomalies += 1;
            for mem in &mut self.state.memory {
                mem.clear();
            }
        }
        for (mem, e) in self.state.memory.iter_mut().zip(self.pending.iter_mut()) {
            if let Some(e) = e.take() {
                mem.push_back(e);
                if let Some(window) = self.params.window() {
                    while mem.len() > window {
                        mem.pop_front();
                    }
                }
            }
        }
    }

    fn save(&self) -> Result<serde_json::Value, DecisionError> {
        save_versioned(VERSION, &self.state)
    }

    fn load(&mut self, state: serde_json::Value) -> Result<(), DecisionError> {
        let mut s: State = load_versioned(VERSION, state)?;
        check_points("regression memory", s.memory.len(), self.geometry.len())?;
        check_points("regression predictions", s.predicted.len(), self.geometry.len())?;
        if s.predicted.iter().flatten().any(|p| !(0.0..=1.0).contains(p)) {
            return Err(DecisionError::Incompatible("regression predictions must be probabilities".into()));
        }
        for m in &mut s.memory {
            // The window may have shrunk since: keep the newest missions.
            if let Some(window) = self.params.window() {
                while m.len() > window {
                    m.pop_front();
                }
            }
        }
        self.state = s;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::decision::test_support::{fly, line};
    use Decision::{Go, Stay};

    #[test]
    fn the_tree_finds_the_latest_regime() {
        let t = true;
        let f = false;
        // Depth 1: best split of [0,0,0,0,1,1] is after the fourth: right leaf = 1.0.
        assert_eq!(predict_next(&[f, f, f, f, t, t], 1), Some(1.0));
        // Pure memory: no split needed.
        assert_eq!(predict_next(&[f, f, f], 3), Some(0.0));
        // [1,0,1,0,0,0]: depth 1 cuts after index 3 (SSE 2/3 + 0 beats the rest): right = 0.
        assert_eq!(predict_next(&[t, f, t, f, f, f], 1), Some(0.0));
        // Depth 0 would be the mean; depth 1 on [1,0] splits into pure leaves.
        assert_eq!(predict_next(&[t, f], 1), Some(0.0));
        assert_eq!(predict_next(&[], 2), None);
        // A single noisy event in a quiet memory, depth 2: [0,0,0,1,0,0,0,0] → first cut isolates the
        // tail after the event, whose mean is 0.
        assert_eq!(predict_next(&[f, f, f, t, f, f, f, f], 2), Some(0.0));
    }

    /// Grown without a limit, the tree's right-most leaf is the trailing run of equal outcomes:
    /// the shortcut for depth 0 is what the full splitting gives, for every memory up to 12 long.
    #[test]
    fn an_unlimited_tree_predicts_the_last_outcome() {
        for n in 1..=12usize {
            for bits in 0u32..1 << n {
                let outcomes: Vec<bool> = (0..n).map(|k| bits >> k & 1 == 1).collect();
                let full = predict_next(&outcomes, n);
                assert_eq!(predict_next(&outcomes, 0), full, "{outcomes:?}");
                assert_eq!(full, Some(if outcomes[n - 1] { 1.0 } else { 0.0 }));
            }
        }
        assert_eq!(predict_next(&[], 0), None);
    }

    #[test]
    fn the_predecessors_memory_holds_everything_since_the_last_reset() {
        let mut m = Regression::new("regression", line(1, 50.0), RegressionParams::PREDECESSOR);
        for k in 1..=25 {
            fly(&mut m, k, &[false]);
        }
        assert_eq!(m.state.memory[0].len(), 25, "no window: nothing slides out");
        // Depth 0 predicts the last outcome: no event, so go.
        assert_eq!(m.predicted(0), Some(0.0));
        assert_eq!(fly(&mut m, 26, &[true]), [Go]);
        // Predicted 0, an event: error 1 > 0.5 clears the memory but the newest mission.
        assert_eq!(m.anomalies(), 1);
        assert_eq!(m.state.memory[0], [true]);
    }

    #[test]
    fn the_tuned_table_defaults_to_the_tuned_values() {
        #[derive(Debug, Deserialize)]
        struct Methods {
            regression: RegressionParams,
            regression_tuned: TunedRegressionParams,
        }
        let m: Methods = toml::from_str("[regression]\nwindow = 7\n[regression_tuned]\nwindow = 20\n").unwrap();
        assert_eq!(m.regression, RegressionParams { window: 7, ..RegressionParams::PREDECESSOR });
        assert_eq!(m.regression_tuned.0, RegressionParams { window: 20, ..RegressionParams::TUNED });
        let err = toml::from_str::<Methods>("[regression]\n[regression_tuned]\nwindo = 20\n").unwrap_err();
        assert!(err.to_string().contains("unknown field `windo`"), "{err}");
        let bad = RegressionParams { max_depth: 33, ..RegressionParams::TUNED };
        assert_eq!(bad.validate().unwrap_err().to_string(), "max_depth: 33 is out of range 0..=32");
    }

    #[test]
    fn stays_first_then_follows_the_memory() {
        let mut m = Regression::new("regression", line(2, 50.0), RegressionParams::TUNED);
        assert_eq!(fly(&mut m, 1, &[true, false]), [Stay, Stay]);
        assert_eq!(fly(&mut m, 2, &[true, false]), [Stay, Go]);
        assert_eq!(m.predicted(0), Some(1.0));
    }

    #[test]
    fn the_window_slides() {
        let params = RegressionParams { window: 3, max_depth: 1, anomaly_threshold: 2.0 };
        let mut m = Regression::new("regression", line(1, 50.0), params);
        for (k, e) in [true, true, true, false, false, false].into_iter().enumerate() {
            fly(&mut m, k as u64 + 1, &[e]);
        }
        assert_eq!(m.state.memory[0], [false, false, false]);
    }

    #[test]
    fn a_sudden_change_clears_the_memory() {
        let params = RegressionParams { window: 10, max_depth: 1, anomaly_threshold: 0.5 };
        let mut m = Regression::new("regression", line(4, 50.0), params);
        for k in 1..=5 {
            fly(&mut m, k, &[false; 4]);
        }
        // Everything predicted 0, everything has an event: error 1 > 0.5.
        fly(&mut m, 6, &[true; 4]);
        assert_eq!(m.anomalies(), 1);
        assert_eq!(m.state.memory[0], [true]);
        assert_eq!(fly(&mut m, 7, &[true; 4]), [Stay; 4]);
    }
}
