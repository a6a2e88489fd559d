//! `perceptron` (docs/methods.md#perceptron): a spatial perceptron per point of interest.
//!
//! Point `i` looks at its neighbours `N_i = {j : dist(wp_i, wp_j) < D}` (itself included), each
//! with its `H` most recent outcomes `x_{j,h}` (+1 event, −1 none, newest first):
//!
//! `y_i = B + Σ_j Σ_h x_{j,h} · q_{j,h} · w_{j,h}`, with `q = procT` if `x = −1` and
//! `q = retT(i, procT)` if `x = +1`; stay if `y_i > 0`, else go.
//!
//! At every `mission_begin` each weight is reset to 1 and trained once on the stored outcomes:
//! `+η` where `x_{j,h}` equals the point's own newest outcome `x_{i,1}`, `−η` otherwise. Outcomes of
//! the mission being flown are committed in `mission_end`, so all decisions of a mission see the same
//! history. With fewer than `H` missions of history, the terms that exist are used; with none,
//! `y_i = B > 0` and the point stays.

use std::collections::VecDeque;

use serde::{Deserialize, Serialize};

use crate::check::{FieldError, Validate};
use crate::decision::{
    Decision, DecisionError, DecisionMethod, Geometry, MissionBrief, check_points, load_versioned, save_versioned,
};

const VERSION: u32 = 1;

/// Plan coordinates are rounded, so a neighbour exactly `D` away (150 m on the study's 50 m grid)
/// may come out a hair shorter; distances within this many metres of `D` count as not less than `D`.
const RADIUS_TOLERANCE_M: f64 = 0.01;

/// The perceptron's parameters (config `[methods.perceptron]`); defaults are docs/methods.md#perceptron's.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PerceptronParams {
    /// Bias `B`: positive, so that with no history the point stays.
    pub bias: f64,
    /// Neighbourhood radius `D`, metres.
    pub radius_m: f64,
    /// Outcomes kept per point, `H`.
    pub history: usize,
    /// Training step `η`.
    pub learning_rate: f64,
    /// The most neighbours a point's perceptron takes, the nearest first: bounds the memory of a
    /// dense plan (the study's grid has at most 25 within 150 m).
    pub max_neighbours: usize,
}

impl Default for PerceptronParams {
    fn default() -> Self {
        PerceptronParams { bias: 0.001, radius_m: 150.0, history: 2, learning_rate: 0.1, max_neighbours: 128 }
    }
}

impl Validate for PerceptronParams {
    type Context = ();

    fn validate_in(&self, (): ()) -> Result<(), FieldError> {
        use crate::check::range::{count, float};
        float("bias", self.bias, -1e6, 1e6, "")?;
        float("radius_m", self.radius_m, 0.01, 100_000.0, " m")?;
        count("history", self.history, 1, 64, " missions")?;
        float("learning_rate", self.learning_rate, 0.0, 0.999, "")?;
        count("max_neighbours", self.max_neighbours, 1, 4096, "")
    }
}

/// The spatial perceptron of every point of interest.
#[derive(Debug, Clone, PartialEq)]
pub struct Perceptron {
    geometry: Geometry,
    params: PerceptronParams,
    /// `neighbours[i]`: the `j` with `dist(i, j) < D` (the `max_neighbours` nearest), ascending, `i`
    /// included. As `u32`: a plan of 100 000 points keeps them in megabytes.
    neighbours: Vec<Vec<u32>>,
    /// `history[j]`: outcomes of point `j`, newest first, at most `H`; +1 event, −1 none.
    history: Vec<VecDeque<i8>>,
    /// The history the weights were last trained on, at `mission_begin`: the weights are a
    /// function of it ([`Perceptron::weight_of`]), so none is stored.
    trained: Vec<VecDeque<i8>>,
    /// Outcomes observed in the mission being flown, committed at `mission_end`.
    pending: Vec<Option<bool>>,
}

#[derive(Serialize, Deserialize)]
struct State {
    history: Vec<VecDeque<i8>>,
}

/// The points within `radius` of each point (itself included), at most `max` of them (the nearest;
/// ties by index), ascending: from a grid of `radius`-sized cells, so a plan of `n` points costs
/// `n` times its neighbourhoods, not `n²`.
fn neighbourhoods(positions: &[crate::geo::Enu], radius: f64, max: usize) -> Vec<Vec<u32>> {
    use std::collections::HashMap;
    let cell = |p: &crate::geo::Enu| ((p.east / radius).floor() as i64, (p.north / radius).floor() as i64);
    let mut grid: HashMap<(i64, i64), Vec<u32>> = HashMap::new();
    for (j, p) in positions.iter().enumerate() {
        grid.entry(cell(p)).or_default().push(j as u32);
    }
    positions
        .iter()
        .map(|p| {
            let (cx, cy) = cell(p);
            let mut near: Vec<(f64, u32)> = (cx - 1..=cx + 1)
                .flat_map(|x| (cy - 1..=cy + 1).map(move |y| (x, y)))
                .filter_map(|c| grid.get(&c))
                .flatten()
                .map(|&j| (p.distance(positions[j as usize]), j))
                .filter(|&(d, _)| d < radius - RADIUS_TOLERANCE_M)
                .collect();
            if near.len() > max {
                near.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
                near.truncate(max);
            }
            let mut ids: Vec<u32> = near.into_iter().map(|(_, j)| j).collect();
            ids.sort_unstable();
            ids
        })
        .collect()
}

impl Perceptron {
    pub fn new(geometry: Geometry, params: PerceptronParams) -> Self {
        let n = geometry.len();
        let neighbours = neighbourhoods(&geometry.positions, params.radius_m, params.max_neighbours);
        Perceptron {
            geometry,
            params,
            neighbours,
            history: vec![VecDeque::new(); n],
            trained: vec![VecDeque::new(); n],
            pending: vec![None; n],
        }
    }

    /// The neighbourhood `N_i`.
    pub fn neighbours(&self, i: usize) -> Vec<usize> {
        self.neighbours[i].iter().map(|&j| j as usize).collect()
    }

    /// Neighbours per point, on average and at most: what a plan costs this method.
    pub fn neighbourhood_sizes(&self) -> (f64, usize) {
        let total: usize = self.neighbours.iter().map(Vec::len).sum();
        let most = self.neighbours.iter().map(Vec::len).max().unwrap_or(0);
        (total as f64 / self.neighbours.len().max(1) as f64, most)
    }

    /// The weight of outcome `h` of neighbour `j` in point `i`'s perceptron, as training left it
    /// at the last `mission_begin`: reset to 1, then `+η` where the outcome equals `i`'s newest own
    /// outcome, `−η` where it does not.
    fn weight_of(&self, i: usize, j: usize, h: usize) -> f64 {
        let eta = self.params.learning_rate;
        match (self.trained[i].front(), self.trained[j].get(h)) {
            (Some(own), Some(x)) if x == own => 1.0 + eta,
            (Some(_), Some(_)) => 1.0 - eta,
            _ => 1.0,
        }
    }

    /// Weight `w_{j,h}` of point `i`'s perceptron (`j` a neighbour, `h = 0` the newest outcome).
    pub fn weight(&self, i: usize, j: usize, h: usize) -> Option<f64> {
        self.neighbours[i].iter().position(|&n| n as usize == j)?;
        (h < self.params.history).then(|| self.weight_of(i, j, h))
    }

    /// The perceptron's output `y_i` for processing time `proc_t`.
    pub fn output(&self, i: usize, proc_t: f64) -> f64 {
        let ret_t = self.geometry.ret_t(i, proc_t);
        let h_max = self.params.history;
        let mut y = self.params.bias;
        for &j in &self.neighbours[i] {
            let j = j as usize;
            for (h, &x) in self.history[j].iter().take(h_max).enumerate() {
                let q = if x > 0 { ret_t } else { proc_t };
                y += f64::from(x) * q * self.weight_of(i, j, h);
            }
        }
        y
    }

    /// Resets every weight to 1 and trains it once against the point's newest own outcome: the
    /// weights follow from the history as it is now ([`Perceptron::weight_of`]).
    fn train(&mut self) {
        self.trained.clone_from(&self.history);
    }
}

impl DecisionMethod for Perceptron {
    fn name(&self) -> &'static str {
        "perceptron"
    }

    fn mission_begin(&mut self, brief: &MissionBrief) -> Result<(), DecisionError> {
        self.geometry.begin(brief);
        self.pending.fill(None);
        self.train();
        Ok(())
    }

    fn decide(&mut self, point: usize, proc_t: f64) -> Decision {
        if self.output(point, proc_t) > 0.0 { Decision::Stay } else { Decision::Go }
    }

    fn feedback(&mut self, point: usize, _decision: Decision, event: bool) {
        self.pending[point] = Some(event);
    }

    fn mission_end(&mut self) {
        for (hist, outcome) in self.history.iter_mut().zip(self.pending.iter_mut()) {
            if let Some(event) = outcome.take() {
                hist.push_front(if event { 1 } else { -1 });
                hist.truncate(self.params.history);
            }
        }
    }

    fn save(&self) -> Result<serde_json::Value, DecisionError> {
        save_versioned(VERSION, &State { history: self.history.clone() })
    }

    fn load(&mut self, state: serde_json::Value) -> Result<(), DecisionError> {
        let mut s: State = load_versioned(VERSION, state)?;
        check_points("perceptron state", s.history.len(), self.geometry.len())?;
        if s.history.iter().flatten().any(|&x| x != 1 && x != -1) {
            return Err(DecisionError::Incompatible("outcomes must be +1 or -1".into()));
        }
        for h in &mut s.history {
            h.truncate(self.params.history);
        }
        self.history = s.history;
        self.train();
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::decision::test_support::{fly, line};
    use crate::flight::FlightModel;
    use crate::geo::Enu;
    use Decision::{Go, Stay};

    /// The study's 9×9 grid, 50 m apart, in boustrophedon order.
    fn grid9() -> Geometry {
        let mut positions = Vec::new();
        for row in 0..9 {
            for k in 0..9 {
                let col = if row % 2 == 0 { k } else { 8 - k };
                positions.push(Enu::new(col as f64 * 50.0, row as f64 * 50.0, 20.0));
            }
        }
        Geometry { flight: FlightModel::default(), scale: Default::default(), positions, next_leg: vec![50.0; 81] }
    }

    #[test]
    fn neighbourhood_of_a_corner_and_the_centre() {
        let p = Perceptron::new(grid9(), PerceptronParams::default());
        // Corner (0, 0): the 3×3 block; 150 m away (3 steps) is not < 150.
        assert_eq!(p.neighbours(0), [0, 1, 2, 15, 16, 17, 18, 19, 20]);
        // Centre (4, 4) is point 40: the 5×5 block (its corners are 141 m away).
        assert_eq!(p.neighbours(40).len(), 25);
        assert!(p.neighbours(40).contains(&40) && p.neighbours(40).contains(&20));
        // A point 150.004 m away, as rounded coordinates give, is still outside.
        let mut g = line(4, 50.0);
        g.positions[3].east = 150.004;
        assert_eq!(Perceptron::new(g, PerceptronParams::default()).neighbours(0), [0, 1, 2]);
    }

    #[test]
    fn weights_after_training_and_the_decision() {
        let mut p = Perceptron::new(line(3, 50.0), PerceptronParams::default());
        // No history: y = B > 0, stay everywhere.
        assert_eq!(fly(&mut p, 1, &[true, false, false]), [Stay, Stay, Stay]);
        p.mission_begin(&MissionBrief::new(2)).unwrap();
        // Point 0's newest outcome is +1: its own weight and nobody else's are raised.
        assert_eq!(p.weight(0, 0, 0), Some(1.1));
        assert_eq!(p.weight(0, 1, 0), Some(0.9));
        assert_eq!(p.weight(1, 0, 0), Some(0.9));
        assert_eq!(p.weight(1, 2, 0), Some(1.1));
        // y_0 = 0.001 + 13.2·1.1 − 10·0.9 − 10·0.9 = −3.479
        assert!((p.output(0, 10.0) + 3.479).abs() < 1e-9, "{}", p.output(0, 10.0));
        // y_1 = 0.001 + 13.2·0.9 − 10·1.1 − 10·1.1 = −10.119
        assert!((p.output(1, 10.0) + 10.119).abs() < 1e-9);
        assert_eq!(p.decide(0, 10.0), Go);
    }

    #[test]
    fn two_missions_of_history_are_used_and_events_make_it_stay() {
        let mut p = Perceptron::new(line(3, 50.0), PerceptronParams::default());
        fly(&mut p, 1, &[true, true, true]);
        fly(&mut p, 2, &[true, true, true]);
        p.mission_begin(&MissionBrief::new(3)).unwrap();
        // Every outcome agrees with every point's own: y = 0.001 + 6 · 13.2 · 1.1
        assert!((p.output(1, 10.0) - (0.001 + 6.0 * 13.2 * 1.1)).abs() < 1e-9);
        assert_eq!(p.decide(1, 10.0), Stay);
        // A third mission pushes the oldest outcome out (H = 2).
        fly(&mut p, 3, &[false, false, false]);
        assert_eq!(p.history[0], [-1, 1]);
    }

    #[test]
    fn decisions_in_a_mission_use_only_earlier_missions() {
        let mut p = Perceptron::new(line(2, 50.0), PerceptronParams::default());
        // Point 0's event in this mission does not change point 1's decision in the same mission.
        assert_eq!(fly(&mut p, 1, &[true, true]), [Stay, Stay]);
    }

    /// The grid finds exactly the neighbourhoods of the definition, and a dense plan keeps only the
    /// nearest `max_neighbours` (issue 26, item 15: 100 000 points on a 5 m grid took 6.87 GB).
    #[test]
    fn neighbourhoods_are_the_definitions_and_the_cap_keeps_the_nearest() {
        let mut rng = 12345u64;
        let mut next = || {
            rng = rng.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (rng >> 11) as f64 / (1u64 << 53) as f64
        };
        let positions: Vec<Enu> = (0..400).map(|_| Enu::new(1000.0 * next() - 300.0, 800.0 * next(), 20.0)).collect();
        let found = neighbourhoods(&positions, 150.0, usize::MAX);
        for (i, p) in positions.iter().enumerate() {
            let brute: Vec<u32> = (0..positions.len() as u32)
                .filter(|&j| p.distance(positions[j as usize]) < 150.0 - RADIUS_TOLERANCE_M)
                .collect();
            assert_eq!(found[i], brute, "point {i}");
        }
        // A 5 m grid: hundreds within 150 m, the 64 nearest kept, itself among them.
        let dense: Vec<Enu> =
            (0..40 * 40).map(|k| Enu::new(5.0 * (k % 40) as f64, 5.0 * (k / 40) as f64, 20.0)).collect();
        let capped = neighbourhoods(&dense, 150.0, 64);
        let centre = 20 * 40 + 20;
        assert_eq!(capped[centre].len(), 64);
        assert!(capped[centre].contains(&(centre as u32)));
        let farthest = capped[centre].iter().map(|&j| dense[centre].distance(dense[j as usize])).fold(0.0, f64::max);
        assert!(farthest <= 25.0, "the nearest were kept: {farthest} m");
    }

    #[test]
    fn params_are_validated() {
        let bad = PerceptronParams { history: 0, ..PerceptronParams::default() };
        assert_eq!(bad.validate().unwrap_err().path(), "history");
        assert!(PerceptronParams::default().validate().is_ok());
    }
}
