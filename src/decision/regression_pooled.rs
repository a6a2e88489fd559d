//! `regression-pooled` (docs/methods.md#regression): the regression baseline read as one model over
//! all points. One CART regression tree (squared error, two features: the point's index and the
//! mission index) is fitted to every outcome in memory, and predicts each point's event
//! probability for the next mission; the anomaly detector and the decision rule are those of
//! [`super::regression`].
//!
//! A split on the point's index puts neighbours along the path in one leaf, so what is seen at one
//! point moves the estimate of the points beside it, as the `index` observation does for the RL
//! agents, with no reward to correct it.
//!
//! Every sample is a cell of the grid (point, mission), and an axis-aligned split of a rectangle of
//! it gives two rectangles: every node of the tree is a rectangle, whose counts come from 2-D
//! prefix sums in O(1). Only the path to the query (the point, at a mission after every one in
//! memory) is grown. Ties between splits go to the first found: the point's index before the
//! mission index, lower cuts first (scikit-learn draws the feature order at random).

use serde::{Deserialize, Serialize};

use crate::decision::knowledgeable::decide_with;
use crate::decision::regression::{RegressionParams, is_anomaly};
use crate::decision::{
    Decision, DecisionError, DecisionMethod, Geometry, MissionBrief, check_points, load_versioned, save_versioned,
};

const VERSION: u32 = 1;

/// Counts over the grid of outcomes (points × missions), as 2-D prefix sums.
struct Grid {
    points: usize,
    missions: usize,
    /// `n[(p, m)]`: samples in points `< p`, missions `< m`; `ones` the events among them.
    n: Vec<i64>,
    ones: Vec<i64>,
}

impl Grid {
    /// `memory[m][p]`: point `p`'s outcome in the `m`-th mission of memory.
    fn new(memory: &[Vec<Option<bool>>], points: usize) -> Grid {
        let missions = memory.len();
        let w = missions + 1;
        let (mut n, mut ones) = (vec![0i64; (points + 1) * w], vec![0i64; (points + 1) * w]);
        for p in 0..points {
            for m in 0..missions {
                let e = memory[m].get(p).copied().flatten();
                let at = (p + 1) * w + m + 1;
                let (sn, so) = (i64::from(e.is_some()), i64::from(e == Some(true)));
                n[at] = sn + n[p * w + m + 1] + n[(p + 1) * w + m] - n[p * w + m];
                ones[at] = so + ones[p * w + m + 1] + ones[(p + 1) * w + m] - ones[p * w + m];
            }
        }
        Grid { points, missions, n, ones }
    }

    /// Samples and events in points `p0..p1`, missions `m0..m1`.
    fn count(&self, (p0, p1): (usize, usize), (m0, m1): (usize, usize)) -> (i64, i64) {
        let w = self.missions + 1;
        let s = |v: &[i64]| v[p1 * w + m1] - v[p0 * w + m1] - v[p1 * w + m0] + v[p0 * w + m0];
        (s(&self.n), s(&self.ones))
    }
}

/// `s·(n − s)/n` as an exact fraction (numerator, denominator): a node's squared error.
fn sse(n: i64, s: i64) -> (i128, i128) {
    (i128::from(s * (n - s)), i128::from(n.max(1)))
}

/// The tree's prediction at `point` for the mission after every one in memory; `None` with
/// nothing in memory. `max_depth` 0: unlimited (scikit-learn's default).
fn predict(grid: &Grid, point: usize, max_depth: usize) -> Option<f64> {
    let (mut ps, mut ms) = ((0, grid.points), (0, grid.missions));
    let mut depth = 0;
    loop {
        let (n, ones) = grid.count(ps, ms);
        if n == 0 {
            return None;
        }
        if ones == 0 || ones == n || (max_depth > 0 && depth >= max_depth) {
            return Some(ones as f64 / n as f64);
        }
        // The best split of the rectangle: (feature 0 = point / 1 = mission, cut, error).
        let mut best: Option<(usize, usize, i128, i128)> = None;
        for feature in 0..2 {
            let (lo, hi) = if feature == 0 { ps } else { ms };
            for cut in lo + 1..hi {
                let (left, right) = if feature == 0 {
                    (grid.count((lo, cut), ms), grid.count((cut, hi), ms))
                } else {
                    (grid.count(ps, (lo, cut)), grid.count(ps, (cut, hi)))
                };
                if left.0 == 0 || right.0 == 0 {
                    continue;
                }
                let ((a, b), (c, d)) = (sse(left.0, left.1), sse(right.0, right.1));
                let (num, den) = (a * d + c * b, b * d);
                if best.is_none_or(|(_, _, bn, bd)| num * bd < bn * den) {
                    best = Some((feature, cut, num, den));
                }
            }
        }
        let Some((feature, cut, _, _)) = best else { return Some(ones as f64 / n as f64) };
        if feature == 0 {
            ps = if point < cut { (ps.0, cut) } else { (cut, ps.1) };
        } else {
            // The next mission is beyond every one in memory: always the later side.
            ms = (cut, ms.1);
        }
        depth += 1;
    }
}

/// The pooled regression baseline.
#[derive(Debug, Clone, PartialEq)]
pub struct PooledRegression {
    geometry: Geometry,
    params: RegressionParams,
    state: State,
    pending: Vec<Option<bool>>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct State {
    /// The missions in memory, oldest first: each point's outcome (`None`: not known).
    memory: Vec<Vec<Option<bool>>>,
    predicted: Vec<Option<f64>>,
    anomalies: u64,
}

impl PooledRegression {
    pub fn new(geometry: Geometry, params: RegressionParams) -> Self {
        let n = geometry.len();
        PooledRegression {
            geometry,
            params,
            state: State { memory: Vec::new(), predicted: vec![None; n], anomalies: 0 },
            pending: vec![None; n],
        }
    }

    /// The probability predicted for point `i` this mission.
    pub fn predicted(&self, i: usize) -> Option<f64> {
        self.state.predicted[i]
    }

    fn trim(&mut self) {
        if self.params.window > 0 && self.state.memory.len() > self.params.window {
            let extra = self.state.memory.len() - self.params.window;
            self.state.memory.drain(..extra);
        }
    }
}

impl DecisionMethod for PooledRegression {
    fn name(&self) -> &'static str {
        "regression-pooled"
    }

    fn mission_begin(&mut self, brief: &MissionBrief) -> Result<(), DecisionError> {
        self.geometry.begin(brief);
        self.pending.fill(None);
        let n = self.geometry.len();
        let grid = Grid::new(&self.state.memory, n);
        for (i, p) in self.state.predicted.iter_mut().enumerate() {
            *p = predict(&grid, i, self.params.max_depth);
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
            self.state.memory.clear();
        }
        self.state.memory.push(std::mem::replace(&mut self.pending, vec![None; self.geometry.len()]));
        self.trim();
    }

    fn save(&self) -> Result<serde_json::Value, DecisionError> {
        save_versioned(VERSION, &self.state)
    }

    fn load(&mut self, state: serde_json::Value) -> Result<(), DecisionError> {
        let s: State = load_versioned(VERSION, state)?;
        check_points("regression predictions", s.predicted.len(), self.geometry.len())?;
        if let Some(m) = s.memory.iter().find(|m| m.len() != self.geometry.len()) {
            check_points("regression memory", m.len(), self.geometry.len())?;
        }
        if s.predicted.iter().flatten().any(|p| !(0.0..=1.0).contains(p)) {
            return Err(DecisionError::Incompatible("regression predictions must be probabilities".into()));
        }
        self.state = s;
        self.trim();
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::decision::test_support::{fly, line};

    fn grid(rows: &[&[u8]]) -> Grid {
        // rows[m][p]: 1 event, 0 none, 2 unknown.
        let memory: Vec<Vec<Option<bool>>> =
            rows.iter().map(|r| r.iter().map(|&x| (x < 2).then_some(x == 1)).collect()).collect();
        Grid::new(&memory, rows[0].len())
    }

    #[test]
    fn prefix_sums_count_every_rectangle() {
        let g = grid(&[&[1, 0, 2, 1], &[0, 0, 1, 1]]);
        assert_eq!(g.count((0, 4), (0, 2)), (7, 4));
        assert_eq!(g.count((2, 4), (1, 2)), (2, 2));
        assert_eq!(g.count((2, 3), (0, 1)), (0, 0));
    }

    /// Unlimited, the tree isolates a point whose outcomes differ from its neighbours' in every
    /// mission; depth-limited, it pools them.
    #[test]
    fn the_tree_pools_neighbours_until_their_outcomes_part_them() {
        let g = grid(&[&[0, 0, 1, 1, 1, 1], &[0, 0, 1, 1, 1, 1], &[0, 0, 1, 1, 1, 1]]);
        assert_eq!(predict(&g, 0, 0), Some(0.0));
        assert_eq!(predict(&g, 5, 0), Some(1.0));
        // One split (on the point, after 2): a pure left and a pure right.
        assert_eq!(predict(&g, 1, 1), Some(0.0));
        // Depth 1 with one event: cutting the points after the fourth and cutting the missions
        // tie (squared error 7/8 each); the point's cut is found first, and pools point 3 with
        // its three neighbours: 1 event in 8 samples.
        let odd = grid(&[&[0, 0, 0, 1, 0, 0, 0, 0], &[0, 0, 0, 0, 0, 0, 0, 0]]);
        assert_eq!(predict(&odd, 3, 1), Some(0.125));
        assert_eq!(predict(&odd, 6, 1), Some(0.0));
        // Unlimited, it isolates the event and the newer mission: quiet.
        assert_eq!(predict(&odd, 3, 0), Some(0.0));
        // A change of regime in time: the newest missions win.
        let change = grid(&[&[0, 0, 0], &[0, 0, 0], &[1, 1, 1]]);
        assert_eq!(predict(&change, 1, 0), Some(1.0));
        assert_eq!(predict(&grid(&[&[2, 2]]), 0, 0), None);
    }

    #[test]
    fn it_learns_and_its_state_round_trips() {
        let mut m = PooledRegression::new(line(4, 50.0), RegressionParams::PREDECESSOR);
        assert!(fly(&mut m, 1, &[true, true, false, false]).iter().all(|d| *d == Decision::Stay));
        fly(&mut m, 2, &[true, true, false, false]);
        m.mission_begin(&MissionBrief::new(3)).unwrap();
        assert_eq!(m.predicted(0), Some(1.0));
        assert_eq!(m.predicted(3), Some(0.0));
        let saved = m.save().unwrap();
        let mut again = PooledRegression::new(line(4, 50.0), RegressionParams::PREDECESSOR);
        again.load(saved).unwrap();
        assert_eq!(again.state, m.state);
        let mut other = PooledRegression::new(line(5, 50.0), RegressionParams::PREDECESSOR);
        assert!(other.load(m.save().unwrap()).is_err());
    }
}
