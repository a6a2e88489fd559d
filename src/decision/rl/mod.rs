//! Reinforcement-learning agents (docs/methods.md#reinforcement-learning-agents): DQN, A2C and PPO, faithful to Stable-Baselines3 2.x,
//! in the library's own shape — one module per algorithm, the shared parts (networks, optimisers,
//! buffers, policies, the environment) beside them, hyper-parameters as one plain struct each with
//! the published defaults.
//!
//! The environment is built from the last mission's outcomes: the observation is the index of the
//! point of interest (one-hot), the actions are stay (0) and go (1), and the reward at point `i` is
//! `−procT` for a stay without event, `+procT` for a go without event, `−retT` for a go with an
//! event and `+retT` for a stay with an event. An episode is one pass over the points in mission
//! order. After every mission the agent is re-trained for a fixed number of timesteps — continuing
//! from its current weights (`continue`) or from scratch (`fresh`) — and decides greedily.

pub mod a2c;
pub mod buffers;
pub mod dqn;
pub mod nn;
pub mod optim;
pub mod policies;
pub mod ppo;

use rand::SeedableRng;
use rand::rngs::ChaCha8Rng;
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

use crate::check::FieldError;
use crate::decision::{
    Decision, DecisionError, DecisionMethod, Geometry, MissionBrief, check_points, load_versioned, save_versioned,
};
use crate::seed::mission_seed;

/// Action indices.
pub const STAY: usize = 0;
pub const GO: usize = 1;

/// How an agent is re-trained after each mission.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Mode {
    /// Weights, optimiser state and buffers carry over from mission to mission.
    #[default]
    Continue,
    /// A freshly initialised agent (seeded from the run seed and the mission index) every mission.
    Fresh,
    /// What Stable-Baselines3's `save` → `load` → `learn` between missions does: the weights, the
    /// optimiser state and the counters carry over, the replay buffer does not (SB3 saves it only
    /// on `save_replay_buffer`), and each `learn` counts its timesteps from 0. For A2C and PPO,
    /// whose rollouts are refilled every update, that is `continue`; the config refuses it there.
    Reload,
}

/// How an agent sees the point it is at (docs/methods.md#observation-encodings).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Observation {
    /// One input per point, 1 at the point: every point is learned apart.
    #[default]
    OneHot,
    /// One input holding the point's number ([`Numbering`]): what a network fed the study's
    /// "state is an integer i" as a gym `Box(1)` sees. What it learns at one point moves the
    /// others.
    Index,
}

/// Which number the `index` observation holds for the point at 0-based position `k` of `n`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Numbering {
    /// The study's `i = k + 2` (2 ≤ i ≤ N − 1, the take-off being 1).
    #[default]
    Study,
    /// `k` itself.
    Zero,
    /// The study's `i` over `N = n + 2`: in (0, 1).
    Normalised,
}

impl Observation {
    pub fn is_one_hot(&self) -> bool {
        *self == Observation::OneHot
    }

    /// The network input for `n` points.
    pub fn input(self, numbering: Numbering, n: usize) -> nn::Input {
        match (self, numbering) {
            (Observation::OneHot, _) => nn::Input::OneHot,
            (Observation::Index, Numbering::Study) => nn::Input::Index { n_obs: n, first: 2.0, divisor: 1.0 },
            (Observation::Index, Numbering::Zero) => nn::Input::Index { n_obs: n, first: 0.0, divisor: 1.0 },
            (Observation::Index, Numbering::Normalised) => {
                nn::Input::Index { n_obs: n, first: 2.0, divisor: (n + 2) as f32 }
            }
        }
    }
}

impl Numbering {
    pub fn is_study(&self) -> bool {
        *self == Numbering::Study
    }
}

/// The environment of one re-training: rewards per point and action, from the last outcomes.
#[derive(Debug, Clone, PartialEq)]
pub struct OutcomeEnv {
    rewards: Vec<[f32; 2]>,
}

impl OutcomeEnv {
    /// `outcomes[i]`: the last known outcome of point `i` (no reward where none is known).
    pub fn new(outcomes: &[Option<bool>], proc_t: &[f64], ret_t: &[f64]) -> OutcomeEnv {
        let rewards = outcomes
            .iter()
            .zip(proc_t.iter().zip(ret_t))
            .map(|(e, (&p, &r))| {
                let (p, r) = (p as f32, r as f32);
                match e {
                    Some(false) => [-p, p],
                    Some(true) => [r, -r],
                    None => [0.0, 0.0],
                }
            })
            .collect();
        OutcomeEnv { rewards }
    }

    /// Number of points (observations).
    pub fn n(&self) -> usize {
        self.rewards.len()
    }

    /// The reward of each action at each point.
    pub fn rewards(&self) -> &[[f32; 2]] {
        &self.rewards
    }

    /// Reward of `action` at point `obs`.
    pub fn reward(&self, obs: usize, action: usize) -> f32 {
        self.rewards[obs][action]
    }

    /// One step from `obs`: `(reward, next observation, done)`; after the last point the episode
    /// ends and the next observation is the first point again.
    pub fn step(&self, obs: usize, action: usize) -> (f32, usize, bool) {
        let done = obs + 1 >= self.n();
        (self.reward(obs, action), self.next(obs), done)
    }

    /// The observation after `obs`, whatever the action: the walk goes through the points in
    /// mission order and starts again after the last (the reset after a termination).
    pub fn next(&self, obs: usize) -> usize {
        if obs + 1 >= self.n() { 0 } else { obs + 1 }
    }
}

/// What each algorithm provides, as Stable-Baselines3's `learn` and `predict`.
pub trait Agent: Sized + Clone + Serialize + DeserializeOwned + Send {
    type Params: Clone + Send;

    /// Schema version of the saved learner state, raised when the agent's own part changes.
    const STATE_VERSION: u32 = 1;

    /// A freshly initialised agent for `n_obs` observations.
    fn new(n_obs: usize, params: &Self::Params, rng: &mut ChaCha8Rng) -> Self;

    /// Trains for the configured number of timesteps on `env`.
    fn learn(&mut self, env: &OutcomeEnv, params: &Self::Params, rng: &mut ChaCha8Rng);

    /// The greedy action (`deterministic`), or one drawn as SB3's `predict(deterministic=False)`.
    fn predict(&self, obs: usize, deterministic: bool, rng: &mut ChaCha8Rng) -> usize;

    /// Drops what SB3's `save` leaves out, as a reload would (`Mode::Reload`), after each `learn`:
    /// nothing for the on-policy agents.
    fn drop_unsaved(&mut self) {}

    /// Whether a stored agent has the shape of `fresh`, one built for the same plan and
    /// parameters: the same networks, parameter and optimiser vectors of the same lengths. A state
    /// file's numbers are not trusted to index anything until this holds.
    /// `Err` names the part that differs.
    fn conforms(&self, fresh: &Self) -> Result<(), FieldError>;
}

/// `Err` naming `what` unless `a == b`.
pub(crate) fn same<T: PartialEq + std::fmt::Debug>(what: &'static str, a: T, b: T) -> Result<(), FieldError> {
    if a == b {
        Ok(())
    } else {
        Err(FieldError::new(what, format!("{a:?}, expected {b:?} for this plan and these parameters")))
    }
}

/// `Err` naming `what` unless the two networks have the same shape, said in words (the
/// observation, then the widths) rather than as a dump of the layouts.
pub(crate) fn same_network(what: &'static str, stored: &nn::Mlp, fresh: &nn::Mlp) -> Result<(), FieldError> {
    if stored == fresh {
        return Ok(());
    }
    let problem = format!("{}, expected {} for this plan and these parameters", stored.describe(), fresh.describe());
    Err(FieldError::new(what, problem))
}

/// The parts of every agent's configuration the method wrapper needs.
pub trait Common {
    fn mode(&self) -> Mode;
    fn deterministic(&self) -> bool;
    /// The network input for `n` points.
    fn input(&self, n: usize) -> nn::Input;
}

/// A decision method backed by an RL agent.
#[derive(Debug, Clone)]
pub struct RlMethod<A: Agent> {
    name: &'static str,
    geometry: Geometry,
    params: A::Params,
    mode: Mode,
    seed: u64,
    state: RlState<A>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(bound = "A: Agent")]
struct RlState<A: Agent> {
    /// The mission being flown (from `mission_begin`).
    mission: u64,
    /// The last known outcome of each point.
    outcomes: Vec<Option<bool>>,
    /// The processing time each point was decided with.
    proc_t: Vec<f64>,
    /// `None` until the first re-training: stay everywhere.
    agent: Option<A>,
}

impl<A: Agent> RlMethod<A>
where
    A::Params: Common,
{
    pub fn new(name: &'static str, geometry: Geometry, params: A::Params, mode: Mode, seed: u64) -> Self {
        let n = geometry.len();
        RlMethod {
            name,
            geometry,
            params,
            mode,
            seed,
            state: RlState { mission: 0, outcomes: vec![None; n], proc_t: vec![10.0; n], agent: None },
        }
    }

    /// The trained agent, if any.
    pub fn agent(&self) -> Option<&A> {
        self.state.agent.as_ref()
    }

    fn rng(&self, salt: u64) -> ChaCha8Rng {
        ChaCha8Rng::seed_from_u64(mission_seed(self.seed ^ salt, self.state.mission))
    }
}

impl<A: Agent> DecisionMethod for RlMethod<A>
where
    A::Params: Common,
{
    fn name(&self) -> &'static str {
        self.name
    }

    fn mission_begin(&mut self, brief: &MissionBrief) -> Result<(), DecisionError> {
        self.geometry.begin(brief);
        self.state.mission = brief.mission;
        Ok(())
    }

    fn decide(&mut self, point: usize, proc_t: f64) -> Decision {
        self.state.proc_t[point] = proc_t;
        let deterministic = self.params.deterministic();
        let mut rng = self.rng(0xdec1_de00 + point as u64);
        match &self.state.agent {
            Some(agent) if agent.predict(point, deterministic, &mut rng) == GO => Decision::Go,
            _ => Decision::Stay,
        }
    }

    fn feedback(&mut self, point: usize, _decision: Decision, event: bool) {
        self.state.outcomes[point] = Some(event);
    }

    fn mission_end(&mut self) {
        let ret_t: Vec<f64> = (0..self.geometry.len()).map(|i| self.geometry.ret_t(i, self.state.proc_t[i])).collect();
        let env = OutcomeEnv::new(&self.state.outcomes, &self.state.proc_t, &ret_t);
        let mut rng = self.rng(0x7ea1_0000);
        let n = self.geometry.len();
        let mut agent = match (self.mode, self.state.agent.take()) {
            (Mode::Continue | Mode::Reload, Some(agent)) => agent,
            _ => A::new(n, &self.params, &mut rng),
        };
        agent.learn(&env, &self.params, &mut rng);
        if self.mode == Mode::Reload {
            agent.drop_unsaved();
        }
        self.state.agent = Some(agent);
    }

    fn save(&self) -> Result<serde_json::Value, DecisionError> {
        save_versioned(A::STATE_VERSION, &self.state)
    }

    fn load(&mut self, state: serde_json::Value) -> Result<(), DecisionError> {
        let s: RlState<A> = load_versioned(A::STATE_VERSION, state)?;
        check_points(self.name, s.outcomes.len(), self.geometry.len())?;
        check_points(self.name, s.proc_t.len(), self.geometry.len())?;
        if let Some(at) = s.proc_t.iter().position(|t| !(t.is_finite() && (0.0..=3600.0).contains(t))) {
            return Err(DecisionError::Incompatible(format!("proc_t[{at}]: {} is not a duration", s.proc_t[at])));
        }
        if let Some(agent) = &s.agent {
            let fresh = A::new(self.geometry.len(), &self.params, &mut self.rng(0));
            agent.conforms(&fresh).map_err(|e| DecisionError::Incompatible(e.to_string()))?;
            if let Some(at) = crate::check::first_non_finite(agent) {
                return Err(DecisionError::Incompatible(format!("{at} is not a finite number")));
            }
        }
        self.state = s;
        Ok(())
    }
}

/// `n` seeded from the mission index, so `fresh` agents differ between missions but not between
/// runs of the same seed.
pub fn sample_categorical(probs: &[f32], rng: &mut ChaCha8Rng) -> usize {
    use rand::RngExt;
    let u: f32 = rng.random();
    let mut acc = 0.0;
    for (i, p) in probs.iter().enumerate() {
        acc += p;
        if u < acc {
            return i;
        }
    }
    probs.len() - 1
}

/// Number of actions: stay and go.
pub const N_ACTIONS: usize = 2;

/// A policy's distribution over the actions: probabilities and their logarithms.
pub type Distribution = ([f32; N_ACTIONS], [f32; N_ACTIONS]);

/// Softmax of the actions' logits, and the log-probability of each action (arrays, not vectors:
/// PPO calls it for every sample of every minibatch).
pub fn softmax(logits: &[f32]) -> Distribution {
    let z: [f32; N_ACTIONS] = logits.try_into().expect("one logit per action");
    let max = z.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let sum: f32 = z.iter().map(|z| (z - max).exp()).sum();
    let log_sum = max + sum.ln();
    let log_probs = z.map(|z| z - log_sum);
    (log_probs.map(f32::exp), log_probs)
}

/// The checks of the agents' hyper-parameters that serde cannot make (each agent's `validate`);
/// `Err` names the key, as the other methods' parameters.
pub(crate) mod check {
    pub use crate::check::FieldError;
    pub use crate::check::range::{count, float, float32, whole};

    /// A learning rate.
    pub fn rate(key: &'static str, x: f32) -> Result<(), FieldError> {
        float32(key, x, 1e-9, 1.0, "")
    }

    /// A number in [0, 1] (discounts, λ, ε-greedy rates, fractions).
    pub fn unit(key: &'static str, x: f64) -> Result<(), FieldError> {
        float(key, x, 0.0, 1.0, "")
    }

    /// Timesteps of re-training per mission.
    pub fn timesteps(n: u64) -> Result<(), FieldError> {
        whole("timesteps", n, 1, 10_000_000, "")
    }

    /// A re-training mode an on-policy agent has: `reload` is `continue` there.
    pub fn on_policy_mode(mode: super::Mode) -> Result<(), FieldError> {
        if mode == super::Mode::Reload {
            let why = "\"reload\" keeps what \"continue\" keeps for this agent (docs/methods.md#re-training-modes); use \"continue\"";
            return Err(FieldError::new("mode", why));
        }
        Ok(())
    }

    /// A global gradient-norm clip.
    pub fn max_grad_norm(x: f32) -> Result<(), FieldError> {
        float32("max_grad_norm", x, 1e-6, 1e6, "")
    }

    /// An optimiser's ε.
    pub fn eps(key: &'static str, x: f32) -> Result<(), FieldError> {
        float32(key, x, 1e-12, 1.0, "")
    }

    /// A loss coefficient.
    pub fn coefficient(key: &'static str, x: f32) -> Result<(), FieldError> {
        float32(key, x, 0.0, 1000.0, "")
    }

    /// Hidden layers: at least one, each of 1..=1024 units.
    pub fn net_arch(net: &[usize]) -> Result<(), FieldError> {
        if net.is_empty() || net.len() > 8 || net.iter().any(|&w| !(1..=1024).contains(&w)) {
            return Err(FieldError::new("net_arch", format!("{net:?} must be 1 to 8 hidden layers of 1..=1024 units")));
        }
        Ok(())
    }
}

/// Linear interpolation from `start` to `end` over the first `fraction` of training
/// (SB3's `get_linear_fn`), as a function of the progress remaining (1 → 0).
pub fn linear_schedule(start: f64, end: f64, fraction: f64, progress_remaining: f64) -> f64 {
    let progress = 1.0 - progress_remaining;
    if progress > fraction { end } else { start + progress * (end - start) / fraction }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// FNV-1a of an agent's whole state after one short `learn` on the study's 81 points, with
    /// outcomes mixed so every point has a reward.
    fn trained_digest<A: Agent>(p: A::Params) -> String {
        let outcomes: Vec<Option<bool>> = (0..81).map(|i| if i % 7 == 3 { None } else { Some(i % 3 == 0) }).collect();
        let env =
            OutcomeEnv::new(&outcomes, &[10.0; 81], &(0..81).map(|i| 12.0 + f64::from(i) * 0.05).collect::<Vec<_>>());
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let mut agent = A::new(81, &p, &mut rng);
        agent.learn(&env, &p, &mut rng);
        let state = serde_json::to_string(&agent).unwrap();
        format!("{:016x}", crate::plan::fnv1a64(state.as_bytes()))
    }

    /// The agents' arithmetic is pinned: these digests were taken before the batched kernels and
    /// have not moved through any speed-up since (README, "Reinforcement-learning agents"). A
    /// change here changes every RL result and makes the runs kept by `experiment --resume` stale;
    /// update the digests only for a change meant to alter the numbers. Debug and release builds,
    /// AVX2 and portable loops give the same.
    #[test]
    fn training_gives_the_pinned_bits() {
        let dqn = dqn::DqnParams { timesteps: 2_000, target_update_interval: 500, ..Default::default() };
        let a2c = a2c::A2cParams { timesteps: 2_000, ..Default::default() };
        let ppo = ppo::PpoParams { timesteps: 256, n_steps: 256, ..Default::default() };
        let digests =
            [trained_digest::<dqn::Dqn>(dqn), trained_digest::<a2c::A2c>(a2c), trained_digest::<ppo::Ppo>(ppo)];
        assert_eq!(digests, ["c7429575c986a891", "bb76580bdac20388", "2e5699f9e5c13343"]);
    }

    /// The same for the `index` observation, pinned when it was added (both numberings' first
    /// layer, study and 0-based; the 0-based one meets x = 0 at the first point).
    #[test]
    fn index_training_gives_the_pinned_bits() {
        let index = Observation::Index;
        let dqn =
            dqn::DqnParams { timesteps: 2_000, target_update_interval: 500, observation: index, ..Default::default() };
        let a2c = a2c::A2cParams { timesteps: 2_000, observation: index, ..Default::default() };
        let ppo = ppo::PpoParams { timesteps: 256, n_steps: 256, observation: index, ..Default::default() };
        let zero = Numbering::Zero;
        let digests = [
            trained_digest::<dqn::Dqn>(dqn.clone()),
            trained_digest::<a2c::A2c>(a2c.clone()),
            trained_digest::<ppo::Ppo>(ppo.clone()),
            trained_digest::<dqn::Dqn>(dqn::DqnParams { index: zero, ..dqn }),
            trained_digest::<a2c::A2c>(a2c::A2cParams { index: zero, ..a2c }),
            trained_digest::<ppo::Ppo>(ppo::PpoParams { index: zero, ..ppo }),
        ];
        assert_eq!(
            digests,
            [
                "88ac3395a7676b0b",
                "00412339c6115da0",
                "0928dce69c1c2964",
                "c05017466c2dcb65",
                "73d051deece87aa8",
                "418d10b7eaeff888"
            ]
        );
    }

    /// Greedy decisions at `n` points after one `learn` on `outcomes` (no event → go pays).
    fn decisions_after<A: Agent>(p: &A::Params, outcomes: &[Option<bool>], seed: u64) -> Vec<usize> {
        let n = outcomes.len();
        let env = OutcomeEnv::new(outcomes, &vec![10.0; n], &vec![13.2; n]);
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut agent = A::new(n, p, &mut rng);
        agent.learn(&env, p, &mut rng);
        (0..n).map(|o| agent.predict(o, true, &mut rng)).collect()
    }

    /// The decision each outcome pays for: stay where there was an event, go where none.
    fn best(outcomes: &[Option<bool>]) -> Vec<usize> {
        outcomes.iter().map(|e| if *e == Some(true) { STAY } else { GO }).collect()
    }

    fn agreeing(a: &[usize], b: &[usize]) -> usize {
        a.iter().zip(b).filter(|(x, y)| x == y).count()
    }

    /// What an `index` observation does: what is learned at one point moves the others. Where
    /// most points share an outcome, one mission teaches the majority everywhere, the exceptions
    /// included; one-hot learns each point apart and repeats every outcome. Where outcomes
    /// alternate along the path, no function of the index with few pieces fits them, and
    /// `index` gets about half right; one-hot still gets them all.
    fn pools_over_the_path<A: Agent>(one_hot: A::Params, index: A::Params) {
        let n = 24;
        // Events at 3 points of 24 (as a probability 0.1 everywhere would give).
        let mostly: Vec<Option<bool>> = (0..n).map(|i| Some(i % 8 == 5)).collect();
        let alternating: Vec<Option<bool>> = (0..n).map(|i| Some(i % 2 == 0)).collect();
        let (hot, idx) = (decisions_after::<A>(&one_hot, &mostly, 4), decisions_after::<A>(&index, &mostly, 4));
        assert_eq!(hot, best(&mostly), "one-hot repeats each outcome");
        assert!(idx.iter().filter(|&&d| d == GO).count() >= n - 1, "index goes (nearly) everywhere: {idx:?}");
        let (hot, idx) =
            (decisions_after::<A>(&one_hot, &alternating, 4), decisions_after::<A>(&index, &alternating, 4));
        assert_eq!(hot, best(&alternating), "one-hot fits the alternation");
        let right = agreeing(&idx, &best(&alternating));
        assert!(right <= n * 3 / 4, "index cannot fit an alternation: {right} of {n} right, {idx:?}");
    }

    /// The three numberings of `index`, for the 0-based point `k` of `n`.
    #[test]
    fn each_numbering_feeds_its_number() {
        let x = |numbering, k| Observation::Index.input(numbering, 8).x(k);
        assert_eq!((x(Numbering::Study, 0), x(Numbering::Study, 7)), (2.0, 9.0));
        assert_eq!((x(Numbering::Zero, 0), x(Numbering::Zero, 7)), (0.0, 7.0));
        assert_eq!((x(Numbering::Normalised, 0), x(Numbering::Normalised, 7)), (0.2, 0.9));
        assert_eq!(Observation::OneHot.input(Numbering::Zero, 8), nn::Input::OneHot);
    }

    #[test]
    fn index_pools_over_the_path_dqn() {
        let p = dqn::DqnParams {
            timesteps: 20_000,
            target_update_interval: 1000,
            learning_rate: 1e-3,
            ..Default::default()
        };
        let index = dqn::DqnParams { observation: Observation::Index, ..p.clone() };
        pools_over_the_path::<dqn::Dqn>(p, index);
    }

    #[test]
    fn index_pools_over_the_path_a2c() {
        let p = a2c::A2cParams { timesteps: 30_000, ..Default::default() };
        let index = a2c::A2cParams { observation: Observation::Index, ..p.clone() };
        pools_over_the_path::<a2c::A2c>(p, index);
    }

    #[test]
    fn index_pools_over_the_path_ppo() {
        let p = ppo::PpoParams { timesteps: 20_000, learning_rate: 3e-4, ..Default::default() };
        let index = ppo::PpoParams { observation: Observation::Index, ..p.clone() };
        pools_over_the_path::<ppo::Ppo>(p, index);
    }

    /// `reload` drops only a replay buffer: the on-policy agents have none, so it is refused there.
    #[test]
    fn reload_is_a_dqn_mode_only() {
        use crate::check::Validate;
        let dqn = dqn::DqnParams { mode: Mode::Reload, ..Default::default() };
        assert!(dqn.validate().is_ok());
        let a2c = a2c::A2cParams { mode: Mode::Reload, ..Default::default() }.validate().unwrap_err();
        let ppo = ppo::PpoParams { mode: Mode::Reload, ..Default::default() }.validate().unwrap_err();
        for e in [a2c, ppo] {
            assert!(e.to_string().starts_with("mode: \"reload\" keeps what \"continue\" keeps"), "{e}");
        }
    }

    #[test]
    fn rewards_follow_the_last_outcomes() {
        let env = OutcomeEnv::new(&[Some(false), Some(true), None], &[10.0; 3], &[13.2; 3]);
        assert_eq!((env.reward(0, STAY), env.reward(0, GO)), (-10.0, 10.0));
        assert_eq!((env.reward(1, STAY), env.reward(1, GO)), (13.2, -13.2));
        assert_eq!((env.reward(2, STAY), env.reward(2, GO)), (0.0, 0.0));
        assert_eq!(env.step(1, GO), (-13.2, 2, false));
        assert_eq!(env.step(2, GO), (0.0, 0, true));
    }

    #[test]
    fn schedule_and_softmax() {
        assert_eq!(linear_schedule(1.0, 0.05, 0.1, 1.0), 1.0);
        assert!((linear_schedule(1.0, 0.05, 0.1, 0.95) - 0.525).abs() < 1e-12);
        assert_eq!(linear_schedule(1.0, 0.05, 0.1, 0.5), 0.05);
        let (p, lp) = softmax(&[0.0, 2f32.ln()]);
        assert!((p[0] - 1.0 / 3.0).abs() < 1e-6 && (p[1] - 2.0 / 3.0).abs() < 1e-6);
        assert!((lp[1] - (2.0f32 / 3.0).ln()).abs() < 1e-6);
    }
}
