//! `bayes`: a change-aware, spatially pooled Bayesian estimate of each point's event probability,
//! decided with docs/methods.md#the-decision-rule's inequality (see `docs/bayes.md` for the idea and the maths).
//!
//! For point `i` the evidence is the outcomes `x_{j,a}` (1 event, 0 none) of its neighbours `j`
//! (distance `d_ij < radius_m`) in the `a`-th most recent mission (`a = 0` the newest), weighted
//! `w = K(d_ij) · λ^a` with a Gaussian kernel `K(d) = exp(−d² / 2σ²)`, over the newest `r_i`
//! missions (the point's *run*):
//!
//! `α_i = α₀ + Σ w·x`, `β_i = β₀ + Σ w·(1 − x)`, and the estimate is the posterior mean
//! `p̂_i = α_i / (α_i + β_i)`, moved along the run's weighted least-squares trend towards the next
//! mission where that trend is significant. Stay iff `p̂_i · retT(i) ≥ (1 − p̂_i) · procT`.
//!
//! Change detection by prediction: after each mission, every run length `r = 1 … memory` is scored
//! on how well its estimate predicted that mission's outcomes around `i` (kernel-weighted log loss,
//! decayed over missions), and the point continues with the best one. While the probability stays
//! put the longest memory predicts best and noise averages out; after a jump the short runs that
//! start after it win within a mission or two, and the old regime is forgotten.
//!
//! The whole plan as one pool: where the probability is the same everywhere, every point's
//! neighbourhood estimate is a noisier copy of the plan-wide one, and the few that stray across the
//! decision threshold are noise. So after each mission the plan-wide estimate (every point weighted
//! alike, its own run length chosen the same way) is compared with the neighbourhood estimates *by
//! the decision they give*: if at most `global_share` of the points would decide otherwise, every
//! point uses the plan-wide estimate for the next mission. A change that moves a region moves many
//! points together across the threshold and switches back to the neighbourhoods.

use std::collections::VecDeque;

use serde::{Deserialize, Serialize};

use crate::check::{FieldError, Validate};
use crate::decision::go_slow::{SlowSpeed, best_of_three};
use crate::decision::{
    Decision, DecisionError, DecisionMethod, Geometry, MissionBrief, check_points, load_versioned, save_versioned,
};

const VERSION: u32 = 1;

/// The estimator's parameters (config `[methods.bayes]`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BayesParams {
    /// Neighbours closer than this pool their outcomes, metres.
    pub radius_m: f64,
    /// Width σ of the Gaussian spatial kernel, metres.
    pub sigma_m: f64,
    /// Missions remembered (the longest run).
    pub memory: usize,
    /// Weight of each older mission relative to the next newer one, `λ` in (0, 1].
    pub forgetting: f64,
    /// Decay of each run length's running prediction loss, in [0, 1): how many recent missions
    /// decide which memory predicts best (0: the newest alone).
    pub selection_decay: f64,
    /// How far the estimate follows the run's trend into the next mission, 0 (not at all) to 1.
    pub trend: f64,
    /// A shorter run is taken only if its prediction loss beats the longest run within this many
    /// nats of the best (0: always the best), so that noise does not cut the memory.
    pub selection_margin: f64,
    /// The trend is followed only where it is significant: `|slope| > trend_z · se(slope)`.
    pub trend_z: f64,
    /// Prior pseudo-counts `α₀ = β₀`.
    pub prior: f64,
    /// The trend is followed only over runs of at least this many missions: a line through two or
    /// three missions of coin flips extrapolates noise.
    pub trend_min_run: usize,
    /// Use the plan-wide estimate everywhere when the neighbourhood estimates of at most this share
    /// of the points decide otherwise (0 turns the plan-wide pool off).
    pub global_share: f64,
    /// Prior probability that a mission's probabilities all shift together from the estimates
    /// (tested on the mission's own outcomes as it is flown; 0 turns the test off).
    pub shift_prior: f64,
    /// Prior standard deviation of that shift, in log-odds.
    pub shift_sd: f64,
}

impl Default for BayesParams {
    fn default() -> Self {
        BayesParams {
            radius_m: 160.0,
            sigma_m: 110.0,
            memory: 8,
            forgetting: 0.8,
            selection_decay: 0.0,
            selection_margin: 3.0,
            trend: 1.0,
            trend_z: 1.0,
            prior: 0.5,
            trend_min_run: 4,
            global_share: 0.1,
            shift_prior: 1e-4,
            shift_sd: 2.0,
        }
    }
}

impl Validate for BayesParams {
    type Context = ();

    fn validate_in(&self, (): ()) -> Result<(), FieldError> {
        use crate::check::range::{count, float};
        float("radius_m", self.radius_m, 0.01, 100_000.0, " m")?;
        float("sigma_m", self.sigma_m, 0.01, 100_000.0, " m")?;
        count("memory", self.memory, 1, 64, " missions")?;
        float("forgetting", self.forgetting, 0.001, 1.0, "")?;
        float("selection_decay", self.selection_decay, 0.0, 0.999, "")?;
        float("selection_margin", self.selection_margin, 0.0, 1000.0, " nats")?;
        float("trend", self.trend, 0.0, 1.0, "")?;
        float("trend_z", self.trend_z, 0.0, 100.0, "")?;
        count("trend_min_run", self.trend_min_run, 0, 64, " missions")?;
        float("prior", self.prior, 0.001, 1000.0, "")?;
        float("global_share", self.global_share, 0.0, 0.999, "")?;
        float("shift_prior", self.shift_prior, 0.0, 0.999, "")?;
        float("shift_sd", self.shift_sd, 0.001, 100.0, "")
    }
}

/// The estimator of every point of interest.
#[derive(Debug, Clone, PartialEq)]
pub struct Bayes {
    geometry: Geometry,
    params: BayesParams,
    /// `neighbours[i]`: `(j, K(d_ij))` for the `j` within the radius, `i` included.
    neighbours: Vec<Vec<(usize, f64)>>,
    /// Outcomes per mission, newest first; `None` where processing failed.
    missions: VecDeque<Vec<Option<bool>>>,
    /// The run length each point uses now (at least 1 once there is a mission).
    run: Vec<usize>,
    /// `losses[i][r − 1]`: decayed prediction loss of run length `r` around point `i`.
    losses: Vec<Vec<f64>>,
    /// The whole-plan pool (every point, weight 1).
    everyone: Vec<(usize, f64)>,
    /// Its run length and the decayed prediction loss of each run length over the whole plan.
    plan_run: usize,
    plan_losses: Vec<f64>,
    /// Whether the next mission is flown with the plan-wide estimate everywhere.
    plan_wide: bool,
    /// The processing time each point was decided with in the mission being flown.
    proc_t: Vec<Option<f64>>,
    /// The estimates the current mission is flown with.
    estimates: Vec<f64>,
    /// Outcomes of the mission being flown, committed at `mission_end`.
    pending: Vec<Option<bool>>,
    /// The test of a plan-wide shift within the mission being flown.
    shift: MissionShift,
    /// Slower speeds to choose from (`bayes-slow`); empty for the two-way `bayes`.
    slow_speeds: Vec<SlowSpeed>,
}

#[derive(Serialize, Deserialize)]
struct State {
    missions: VecDeque<Vec<Option<bool>>>,
    run: Vec<usize>,
    losses: Vec<Vec<f64>>,
    // Absent from states saved before the plan-wide pool: it starts unscored and unused.
    #[serde(default)]
    plan_run: usize,
    #[serde(default)]
    plan_losses: Vec<f64>,
    #[serde(default)]
    plan_wide: bool,
}

impl Bayes {
    /// The three-way `bayes-slow`: also chooses a slow go, at one of `speeds` (see [`crate::decision::go_slow`]).
    pub fn with_slow_speeds(mut self, speeds: Vec<SlowSpeed>) -> Self {
        self.slow_speeds = speeds;
        self
    }

    pub fn new(geometry: Geometry, params: BayesParams) -> Self {
        let n = geometry.len();
        let neighbours = (0..n)
            .map(|i| {
                (0..n)
                    .filter_map(|j| {
                        let d = geometry.positions[i].distance(geometry.positions[j]);
                        (d < params.radius_m).then(|| (j, (-(d * d) / (2.0 * params.sigma_m * params.sigma_m)).exp()))
                    })
                    .collect()
            })
            .collect();
        let mut b = Bayes {
            geometry,
            params,
            neighbours,
            missions: VecDeque::new(),
            run: vec![0; n],
            losses: vec![vec![0.0; params.memory]; n],
            everyone: (0..n).map(|j| (j, 1.0)).collect(),
            plan_run: 0,
            plan_losses: vec![0.0; params.memory],
            plan_wide: false,
            proc_t: vec![None; n],
            estimates: vec![0.0; n],
            pending: vec![None; n],
            shift: MissionShift::default(),
            slow_speeds: Vec::new(),
        };
        b.refresh();
        b
    }

    /// The event probability point `i` is estimated to have in the next mission.
    pub fn estimate(&self, i: usize) -> f64 {
        self.estimates[i]
    }

    /// Missions in point `i`'s current run.
    pub fn run(&self, i: usize) -> usize {
        self.run[i]
    }

    /// Whether the current mission is flown with the plan-wide estimate at every point.
    pub fn plan_wide(&self) -> bool {
        self.plan_wide
    }

    /// `p̂` of a pool (`(point, kernel weight)`) from the newest `run` missions: the posterior
    /// mean, moved along the trend.
    fn posterior(&self, pool: &[(usize, f64)], run: usize) -> f64 {
        let BayesParams { prior, forgetting, trend, .. } = self.params;
        let trend_z = self.params.trend_z;
        // Weighted sums over (mission age a, neighbour j): Σw, Σw·x, Σw·t, Σw·t², Σw·t·x with t = −a,
        // and Σw², Σw²·t, Σw²·t² for the slope's standard error.
        let (mut sw, mut swx, mut swt, mut swtt, mut swtx) = (0.0, 0.0, 0.0, 0.0, 0.0);
        let (mut sww, mut swwt, mut swwtt) = (0.0, 0.0, 0.0);
        let mut decay = 1.0;
        for (a, row) in self.missions.iter().take(run).enumerate() {
            let t = -(a as f64);
            for &(j, k) in pool {
                if let Some(event) = row[j] {
                    let (w, x) = (k * decay, f64::from(u8::from(event)));
                    sw += w;
                    swx += w * x;
                    swt += w * t;
                    swtt += w * t * t;
                    swtx += w * t * x;
                    sww += w * w;
                    swwt += w * w * t;
                    swwtt += w * w * t * t;
                }
            }
            decay *= forgetting;
        }
        let mean = (prior + swx) / (2.0 * prior + sw);
        if trend == 0.0 || sw == 0.0 || run < self.params.trend_min_run {
            return mean;
        }
        let (t_bar, x_bar) = (swt / sw, swx / sw);
        let var_t = swtt / sw - t_bar * t_bar;
        if var_t < 1e-9 {
            return mean;
        }
        let slope = (swtx / sw - t_bar * x_bar) / var_t;
        // Var(slope) = σ² · Σw²(t − t̄)² / (Σw(t − t̄)²)², with σ² = x̄(1 − x̄) for 0/1 outcomes.
        let spread = swwtt - 2.0 * t_bar * swwt + t_bar * t_bar * sww;
        let se = (x_bar * (1.0 - x_bar) * spread).max(0.0).sqrt() / (var_t * sw);
        if slope.abs() <= trend_z * se {
            return mean;
        }
        // From the posterior mean (at the data's mean time t̄) to the next mission (t = 1).
        (mean + trend * slope * (1.0 - t_bar)).clamp(0.01, 0.99)
    }

    /// Recomputes every estimate from the stored missions, runs and pool.
    /// With `choose_pool`, first decides whether the plan-wide pool is used (at most
    /// `global_share` of the points' neighbourhood estimates decide unlike the plan-wide one at the
    /// processing times of the mission just flown; points not decided in it count as agreeing).
    fn refresh_choosing(&mut self, choose_pool: bool) {
        let plan = self.posterior(&self.everyone, self.plan_run);
        let local: Vec<f64> = (0..self.run.len()).map(|i| self.posterior(&self.neighbours[i], self.run[i])).collect();
        if choose_pool {
            let differ = (0..local.len())
                .filter(|&i| {
                    self.proc_t[i].is_some_and(|proc_t| {
                        let go = |p: f64| p * self.geometry.ret_t(i, proc_t) < (1.0 - p) * proc_t;
                        go(plan) != go(local[i])
                    })
                })
                .count();
            self.plan_wide =
                self.params.global_share > 0.0 && differ as f64 <= self.params.global_share * local.len() as f64;
        }
        self.estimates = if self.plan_wide { vec![plan; local.len()] } else { local };
    }

    fn refresh(&mut self) {
        self.refresh_choosing(false);
    }

    /// The weighted log loss of predicting the outcomes in `row` of a pool's points with probability `p`.
    fn log_loss(&self, pool: &[(usize, f64)], row: &[Option<bool>], p: f64) -> f64 {
        let p = p.clamp(1e-3, 1.0 - 1e-3);
        pool.iter().filter_map(|&(j, k)| row[j].map(|event| -k * if event { p.ln() } else { (1.0 - p).ln() })).sum()
    }
}

impl DecisionMethod for Bayes {
    fn name(&self) -> &'static str {
        if self.slow_speeds.is_empty() { "bayes" } else { "bayes-slow" }
    }

    fn estimate(&self, point: usize) -> Option<f64> {
        self.estimates.get(point).copied()
    }

    fn mission_begin(&mut self, brief: &MissionBrief) -> Result<(), DecisionError> {
        self.geometry.begin(brief);
        self.pending.fill(None);
        self.proc_t.fill(None);
        self.shift = MissionShift::default();
        Ok(())
    }

    fn decide(&mut self, point: usize, proc_t: f64) -> Decision {
        self.proc_t[point] = Some(proc_t);
        let p = self.shift.probability(self.estimates[point]);
        if self.run[point] > 0 && !self.slow_speeds.is_empty() {
            best_of_three(&self.geometry, point, p, proc_t, &self.slow_speeds)
        } else if self.run[point] > 0 && p * self.geometry.ret_t(point, proc_t) < (1.0 - p) * proc_t {
            Decision::Go
        } else {
            // No evidence yet, or an event likely enough: stay (docs/daemon.md#the-mission-loop's first mission stays too).
            Decision::Stay
        }
    }

    fn feedback(&mut self, point: usize, _decision: Decision, event: bool) {
        self.pending[point] = Some(event);
        if self.run[point] > 0 && self.params.shift_prior > 0.0 {
            self.shift.observe(self.estimates[point], event, self.params.shift_prior, self.params.shift_sd);
        }
    }

    fn mission_end(&mut self) {
        let row = std::mem::replace(&mut self.pending, vec![None; self.run.len()]);
        if row.iter().all(Option::is_none) {
            return;
        }
        let (memory, decay) = (self.params.memory, self.params.selection_decay);
        let known = self.missions.len().min(memory);
        let score = |l: &mut f64, loss: f64| *l = decay * *l + (1.0 - decay) * loss;
        for i in 0..self.run.len() {
            for r in 1..=known {
                let loss = self.log_loss(&self.neighbours[i], &row, self.posterior(&self.neighbours[i], r));
                score(&mut self.losses[i][r - 1], loss);
            }
        }
        for r in 1..=known {
            let loss = self.log_loss(&self.everyone, &row, self.posterior(&self.everyone, r));
            score(&mut self.plan_losses[r - 1], loss);
        }
        // A run length that becomes possible starts with the score of the longest one so far.
        if (1..memory).contains(&known) {
            for losses in self.losses.iter_mut().chain([&mut self.plan_losses]) {
                losses[known] = losses[known - 1];
            }
        }
        self.missions.push_front(row);
        self.missions.truncate(memory);
        let (candidates, margin) = (self.missions.len(), self.params.selection_margin);
        for i in 0..self.run.len() {
            self.run[i] = longest_within(&self.losses[i][..candidates], margin);
        }
        self.plan_run = longest_within(&self.plan_losses[..candidates], margin);
        self.refresh_choosing(true);
        self.proc_t.fill(None);
        self.shift = MissionShift::default();
    }

    fn save(&self) -> Result<serde_json::Value, DecisionError> {
        save_versioned(
            VERSION,
            &State {
                missions: self.missions.clone(),
                run: self.run.clone(),
                losses: self.losses.clone(),
                plan_run: self.plan_run,
                plan_losses: self.plan_losses.clone(),
                plan_wide: self.plan_wide,
            },
        )
    }

    fn load(&mut self, state: serde_json::Value) -> Result<(), DecisionError> {
        let mut s: State = load_versioned(VERSION, state)?;
        let n = self.geometry.len();
        check_points("bayes state", s.run.len(), n)?;
        check_points("bayes losses", s.losses.len(), n)?;
        if s.losses.iter().flatten().chain(&s.plan_losses).any(|l| !l.is_finite()) {
            return Err(DecisionError::Incompatible("bayes losses must be finite numbers".into()));
        }
        for l in s.losses.iter_mut().chain([&mut s.plan_losses]) {
            l.resize(self.params.memory, 0.0);
        }
        if let Some(row) = s.missions.iter().find(|r| r.len() != n) {
            check_points("bayes mission", row.len(), n)?;
        }
        s.missions.truncate(self.params.memory);
        for r in s.run.iter_mut().chain([&mut s.plan_run]) {
            *r = (*r).min(s.missions.len());
        }
        self.missions = s.missions;
        self.run = s.run;
        self.losses = s.losses;
        self.plan_run = s.plan_run;
        self.plan_losses = s.plan_losses;
        self.plan_wide = s.plan_wide && self.params.global_share > 0.0 && self.plan_run > 0;
        self.refresh();
        Ok(())
    }
}

/// The test, as a mission is flown, of one shift `δ` of every point's log-odds away from the
/// estimates the mission started with (docs/bayes.md, "Within a mission").
///
/// Two hypotheses: no shift (prior `1 − π`), or `logit p_i = logit p̂_i + δ` with `δ ~ N(0, τ²)`
/// (prior `π`). After each outcome `δ̂` is the posterior mode under the shift (Newton's method on
/// a concave objective), the Bayes factor of the shift comes from the Laplace approximation, and
/// the next points are decided with the posterior predictive `(1 − w)·p̂ + w·σ(logit p̂ + δ̂)`,
/// `w` the posterior probability of the shift. A mission like the ones before keeps `w ≈ π`; a
/// mission where the outcomes keep surprising in one direction pushes `w` to 1 within a dozen points.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct MissionShift {
    /// `(logit p̂, event)` of every outcome so far in the mission.
    seen: Vec<(f64, bool)>,
    delta: f64,
    weight: f64,
}

/// `ln(1 + eˣ)` without overflow.
fn softplus(x: f64) -> f64 {
    x.max(0.0) + (-x.abs()).exp().ln_1p()
}

fn sigmoid(x: f64) -> f64 {
    1.0 / (1.0 + (-x).exp())
}

/// Log-odds, the probability kept off 0 and 1.
fn logit(p: f64) -> f64 {
    let p = p.clamp(1e-6, 1.0 - 1e-6);
    (p / (1.0 - p)).ln()
}

impl MissionShift {
    /// The log-likelihood of the outcomes so far with every log-odds moved by `delta`.
    fn log_likelihood(&self, delta: f64) -> f64 {
        self.seen.iter().map(|&(l, y)| if y { -softplus(-(l + delta)) } else { -softplus(l + delta) }).sum()
    }

    /// Takes the outcome of a point estimated at `p_hat`; `prior` is `π`, `sd` is `τ`.
    pub fn observe(&mut self, p_hat: f64, event: bool, prior: f64, sd: f64) {
        self.seen.push((logit(p_hat), event));
        let precision = 1.0 / (sd * sd);
        // Newton on f(δ) = ln L(δ) − δ²/2τ², concave: f' = Σ(y − σ) − δ/τ², f'' = −Σσ(1 − σ) − 1/τ².
        let mut curvature = precision;
        for _ in 0..50 {
            let (mut slope, mut c) = (-self.delta * precision, precision);
            for &(l, y) in &self.seen {
                let q = sigmoid(l + self.delta);
                slope += f64::from(u8::from(y)) - q;
                c += q * (1.0 - q);
            }
            curvature = c;
            let step = slope / c;
            self.delta += step;
            if step.abs() < 1e-10 {
                break;
            }
        }
        // Laplace: ln m₁ = ln L(δ̂) − δ̂²/2τ² − ½ ln(τ²·H), H the curvature at δ̂; m₀ = L(0).
        let log_bf = self.log_likelihood(self.delta)
            - self.delta * self.delta * precision / 2.0
            - 0.5 * (curvature / precision).ln()
            - self.log_likelihood(0.0);
        self.weight = sigmoid(logit(prior) + log_bf);
    }

    /// The posterior predictive probability of a point estimated at `p_hat`.
    pub fn probability(&self, p_hat: f64) -> f64 {
        if self.weight == 0.0 {
            return p_hat;
        }
        (1.0 - self.weight) * p_hat + self.weight * sigmoid(logit(p_hat) + self.delta)
    }

    /// The posterior probability that this mission has shifted.
    pub fn weight(&self) -> f64 {
        self.weight
    }

    /// The shift's posterior mode `δ̂`, in log-odds.
    pub fn delta(&self) -> f64 {
        self.delta
    }
}

/// The longest run (1-based) whose loss is within `margin` of the best of `losses`.
fn longest_within(losses: &[f64], margin: f64) -> usize {
    let best = losses.iter().copied().fold(f64::INFINITY, f64::min);
    (1..=losses.len()).rev().find(|&r| losses[r - 1] <= best + margin).unwrap_or(1)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::decision::test_support::{fly, line};

    fn params(selection_decay: f64, trend: f64) -> BayesParams {
        BayesParams {
            radius_m: 1.0,
            sigma_m: 1.0,
            memory: 8,
            forgetting: 1.0,
            selection_decay,
            selection_margin: 0.0,
            trend,
            trend_z: 0.0,
            prior: 0.5,
            trend_min_run: 0,
            global_share: 0.0,
            shift_prior: 0.0,
            shift_sd: 2.0,
        }
    }

    #[test]
    fn the_posterior_mean_by_hand() {
        // One point, no neighbours (radius 1 m on a 50 m line), no forgetting, no trend:
        // events 1, 0, 1 → α = 0.5 + 2, β = 0.5 + 1 → p̂ = 2.5 / 4 = 0.625.
        let mut b = Bayes::new(line(1, 50.0), params(0.0, 0.0));
        for (m, e) in [true, false, true].into_iter().enumerate() {
            fly(&mut b, m as u64 + 1, &[e]);
        }
        assert!((b.estimate(0) - 0.625).abs() < 1e-12, "{}", b.estimate(0));
        // Forgetting λ = 0.5, newest first 1, 0, 1: Σw·x = 1 + 0.25, Σw = 1.75 → (0.5 + 1.25) / 2.75.
        let mut b = Bayes::new(line(1, 50.0), BayesParams { forgetting: 0.5, ..params(0.0, 0.0) });
        for (m, e) in [true, false, true].into_iter().enumerate() {
            fly(&mut b, m as u64 + 1, &[e]);
        }
        assert!((b.estimate(0) - 1.75 / 2.75).abs() < 1e-12, "{}", b.estimate(0));
    }

    #[test]
    fn neighbours_pool_with_the_kernel() {
        // Two points 50 m apart, σ = 50 m: K = exp(−1/2). Point 0 saw an event, point 1 none:
        // p̂_0 = (0.5 + 1) / (1 + 1 + K).
        let p = BayesParams { radius_m: 60.0, sigma_m: 50.0, ..params(0.0, 0.0) };
        let mut b = Bayes::new(line(2, 50.0), p);
        fly(&mut b, 1, &[true, false]);
        let k = (-0.5f64).exp();
        assert!((b.estimate(0) - 1.5 / (2.0 + k)).abs() < 1e-12);
        assert!((b.estimate(1) - (0.5 + k) / (2.0 + k)).abs() < 1e-12);
    }

    #[test]
    fn a_step_is_detected_and_the_old_regime_forgotten() {
        // 20 points pooled together (the radius covers the line), p = 0.1 for 6 missions: the
        // longest memory predicts best. Then every point has events: after the first such mission
        // the run that starts there predicts the second best, and the old regime is dropped.
        let p = BayesParams { radius_m: 2000.0, sigma_m: 1e6, ..params(0.0, 0.0) };
        let mut b = Bayes::new(line(20, 50.0), p);
        for m in 1..=6 {
            let events: Vec<bool> = (0..20).map(|i| (i + m) % 10 == 0).collect();
            fly(&mut b, m as u64, &events);
        }
        assert_eq!(b.run(0), 6);
        assert!(b.estimate(0) < 0.15);
        fly(&mut b, 7, &[true; 20]);
        fly(&mut b, 8, &[true; 20]);
        assert!(b.run(0) <= 2, "run {}", b.run(0));
        assert!(b.estimate(0) > 0.9, "{}", b.estimate(0));
    }

    #[test]
    fn the_shift_posterior_by_hand() {
        // One event at p̂ = 1/2 (log-odds 0), τ = 1, π = 0.1. The mode solves δ = 1 − σ(δ).
        let mut shift = MissionShift::default();
        shift.observe(0.5, true, 0.1, 1.0);
        let d = shift.delta();
        let q = sigmoid(d);
        assert!((d - (1.0 - q)).abs() < 1e-12, "δ̂ = {d}");
        assert!((d - 0.401_03).abs() < 1e-4);
        // ln BF = ln σ(δ̂) − δ̂²/2 − ½ ln(1 + σ(1 − σ)) − ln ½; w = σ(logit π + ln BF).
        let log_bf = q.ln() - d * d / 2.0 - 0.5 * (1.0 + q * (1.0 - q)).ln() - 0.5f64.ln();
        let w = 1.0 / (1.0 + (0.9 / 0.1) * (-log_bf).exp());
        assert!((shift.weight() - w).abs() < 1e-12, "{} vs {w}", shift.weight());
        // One event is no evidence of a shift: the weight stays near its prior.
        assert!((w - 0.1).abs() < 0.01);
        let p = shift.probability(0.3);
        // σ(logit 0.3 + δ̂) = 1 / (1 + (0.7 / 0.3)·e^−δ̂).
        let shifted = 1.0 / (1.0 + (0.7 / 0.3) * (-d).exp());
        assert!((p - ((1.0 - w) * 0.3 + w * shifted)).abs() < 1e-12);
        // A non-event the other way round gives the mirror image.
        let mut other = MissionShift::default();
        other.observe(0.5, false, 0.1, 1.0);
        assert!((other.delta() + d).abs() < 1e-12 && (other.weight() - w).abs() < 1e-12);
    }

    #[test]
    fn a_mission_wide_shift_is_detected_within_a_few_points_and_noise_is_not() {
        // Estimates of 0.2 everywhere. A mission where 4 points in 5 have events: the shift is
        // more likely than not within 15 points (13), and then moves every estimate above 0.6.
        let (prior, sd) = (BayesParams::default().shift_prior, BayesParams::default().shift_sd);
        let mut shifted = MissionShift::default();
        let mut detected = None;
        for i in 0..40 {
            shifted.observe(0.2, i % 5 != 4, prior, sd);
            if detected.is_none() && shifted.weight() > 0.5 {
                detected = Some(i + 1);
            }
        }
        assert!(detected.is_some_and(|n| n <= 15), "detected after {detected:?} points");
        assert!(shifted.weight() > 0.999 && shifted.probability(0.2) > 0.6, "{shifted:?}");
        // A mission like the estimates (1 in 5): the weight never strays far above its prior and
        // ends below it, and the estimates stay put.
        let mut calm = MissionShift::default();
        for i in 0..80 {
            calm.observe(0.2, i % 5 == 4, prior, sd);
            assert!(calm.weight() < 2.0 * prior, "point {i}: {}", calm.weight());
        }
        assert!(calm.weight() < prior / 2.0, "{}", calm.weight());
        assert!((calm.probability(0.2) - 0.2).abs() < 1e-3);
    }

    #[test]
    fn bayes_stops_going_when_a_mission_turns_out_unlike_the_estimates() {
        // 20 pooled points with rare events: bayes goes everywhere. Then every point has an event:
        // with the shift test it stays from a few points in; without it, it goes on.
        let pooled = BayesParams { radius_m: 2000.0, sigma_m: 1e6, ..params(0.0, 0.0) };
        let fly_shift = |p: BayesParams| {
            let mut b = Bayes::new(line(20, 50.0), p);
            for m in 1..=6 {
                let events: Vec<bool> = (0..20).map(|i| (i + m) % 10 == 0).collect();
                fly(&mut b, m as u64, &events);
            }
            fly(&mut b, 7, &[true; 20])
        };
        let with = fly_shift(BayesParams { shift_prior: 0.001, ..pooled });
        let first_stay = with.iter().position(|&d| d == Decision::Stay).expect("stays at some point");
        assert!(first_stay > 0 && first_stay <= 6, "{with:?}");
        assert!(with[first_stay..].iter().all(|&d| d == Decision::Stay), "{with:?}");
        assert_eq!(fly_shift(pooled), [Decision::Go; 20]);
    }

    #[test]
    fn the_prediction_loss_by_hand() {
        // One point: p = 0.25 predicting an event costs −ln 0.25; no event −ln 0.75.
        let b = Bayes::new(line(1, 50.0), params(0.0, 0.0));
        assert!((b.log_loss(&b.neighbours[0], &[Some(true)], 0.25) - 4f64.ln()).abs() < 1e-12);
        assert!((b.log_loss(&b.neighbours[0], &[Some(false)], 0.25) + 0.75f64.ln()).abs() < 1e-12);
        assert_eq!(b.log_loss(&b.neighbours[0], &[None], 0.25), 0.0);
    }

    #[test]
    fn the_trend_extrapolates_a_ramp() {
        // One point whose pooled frequency rises 0.2, 0.4, 0.6 (20 pooled points): the least-squares
        // line says 0.8 next; with trend 1 the estimate is the posterior mean moved along it.
        let p = BayesParams { radius_m: 2000.0, sigma_m: 1e6, prior: 1e-9, ..params(0.0, 1.0) };
        let mut b = Bayes::new(line(20, 50.0), p);
        for (m, k) in [4, 8, 12].into_iter().enumerate() {
            let events: Vec<bool> = (0..20).map(|i| i < k).collect();
            fly(&mut b, m as u64 + 1, &events);
        }
        assert!((b.estimate(0) - 0.8).abs() < 1e-6, "{}", b.estimate(0));
        // Over three missions the line is not trusted with a minimum run of 4: the posterior mean
        // (4 + 8 + 12) / 60 = 0.4 stands. A fourth mission at 0.8 makes the run long enough: the
        // line through 0.2, 0.4, 0.6, 0.8 says 1.0, clamped to 0.99.
        // (A large selection margin keeps the whole run.)
        let p = BayesParams { trend_min_run: 4, selection_margin: 100.0, ..p };
        let mut b = Bayes::new(line(20, 50.0), p);
        for (m, k) in [4, 8, 12].into_iter().enumerate() {
            let events: Vec<bool> = (0..20).map(|i| i < k).collect();
            fly(&mut b, m as u64 + 1, &events);
        }
        assert!((b.estimate(0) - 0.4).abs() < 1e-6, "{}", b.estimate(0));
        fly(&mut b, 4, &(0..20).map(|i| i < 16).collect::<Vec<_>>());
        assert!((b.estimate(0) - 0.99).abs() < 1e-6, "{}", b.estimate(0));
    }

    /// 40 points 50 m apart, each pooled with its two neighbours (K = exp(−1/2)), no forgetting.
    fn pooled_line(global_share: f64) -> Bayes {
        Bayes::new(line(40, 50.0), BayesParams { radius_m: 60.0, sigma_m: 50.0, global_share, ..params(0.0, 0.0) })
    }

    #[test]
    fn stray_neighbourhoods_give_way_to_the_plan_wide_estimate() {
        // Events at points 0 and 20 only. Their neighbourhood estimates are (0.5 + 1) / (2 + K) and
        // (0.5 + 1) / (2 + 2K), above the stay threshold; every other point's is below it. Two points
        // of 40 (5 %) deciding unlike the plan-wide estimate are within a 10 % share: the whole plan
        // is one pool, p̂ = (0.5 + 2) / (1 + 40) everywhere, and every point goes.
        let events: Vec<bool> = (0..40).map(|i| i % 20 == 0).collect();
        let mut local = pooled_line(0.0);
        fly(&mut local, 1, &events);
        let k = (-0.5f64).exp();
        assert!((local.estimate(0) - 1.5 / (2.0 + k)).abs() < 1e-12);
        assert!((local.estimate(20) - 1.5 / (2.0 + 2.0 * k)).abs() < 1e-12);
        let strays: Vec<usize> =
            (0..40).filter(|&i| fly(&mut local.clone(), 2, &events)[i] == Decision::Stay).collect();
        assert_eq!(strays, [0, 20], "without the plan-wide pool the two neighbourhoods stay");
        assert!(!local.plan_wide());

        let mut b = pooled_line(0.1);
        fly(&mut b, 1, &events);
        assert!(b.plan_wide());
        assert!((0..40).all(|i| (b.estimate(i) - 2.5 / 41.0).abs() < 1e-12), "{}", b.estimate(0));
        assert_eq!(fly(&mut b, 2, &events), [Decision::Go; 40]);
    }

    #[test]
    fn a_region_that_differs_keeps_its_neighbourhoods() {
        // Events at points 0..10 (a quarter of the plan, together): about ten neighbourhoods stay
        // while the plan-wide estimate (0.5 + 10) / 41 ≈ 0.26 would go. That is more than 10 % of
        // the points, so each keeps its own estimate: the region stays, the rest goes.
        let events: Vec<bool> = (0..40).map(|i| i < 10).collect();
        let mut b = pooled_line(0.1);
        fly(&mut b, 1, &events);
        assert!(!b.plan_wide());
        let decisions = fly(&mut b, 2, &events);
        assert!(decisions[..9].iter().all(|d| *d == Decision::Stay), "{decisions:?}");
        assert!(decisions[11..].iter().all(|d| *d == Decision::Go), "{decisions:?}");
    }

    #[test]
    fn a_state_saved_before_the_plan_wide_pool_still_loads() {
        let mut b = pooled_line(0.1);
        let events: Vec<bool> = (0..40).map(|i| i % 20 == 0).collect();
        fly(&mut b, 1, &events);
        let mut old = b.save().unwrap();
        let state = old.as_object_mut().unwrap();
        for key in ["plan_run", "plan_losses", "plan_wide"] {
            assert!(state.remove(key).is_some(), "{key}");
        }
        let mut copy = pooled_line(0.1);
        copy.load(old).unwrap();
        assert!(!copy.plan_wide());
        let mut local = pooled_line(0.0);
        fly(&mut local, 1, &events);
        assert_eq!(copy.estimate(0), local.estimate(0), "the neighbourhood estimate, as before");
        // It scores the plan-wide pool from the next mission on.
        fly(&mut copy, 2, &events);
        assert!(copy.plan_wide());
    }

    #[test]
    fn stays_without_evidence_goes_when_events_are_rare_and_round_trips_its_state() {
        let mut b = Bayes::new(line(3, 50.0), BayesParams::default());
        assert_eq!(fly(&mut b, 1, &[false, false, false]), [Decision::Stay; 3]);
        for m in 2..6 {
            fly(&mut b, m, &[false, false, false]);
        }
        assert_eq!(fly(&mut b, 6, &[false, false, false]), [Decision::Go; 3]);
        let mut copy = Bayes::new(line(3, 50.0), BayesParams::default());
        copy.load(b.save().unwrap()).unwrap();
        assert_eq!(copy, b);
        assert!(copy.load(Bayes::new(line(4, 50.0), BayesParams::default()).save().unwrap()).is_err());
        assert!(BayesParams { trend: 2.0, ..BayesParams::default() }.validate().is_err());
    }
}
