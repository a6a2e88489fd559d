//! PPO as Stable-Baselines3 2.x implements it (docs/methods.md#ppo): rollouts of `n_steps` (2048), GAE(0.95),
//! then `n_epochs` passes over shuffled minibatches of `batch_size` with per-minibatch advantage
//! normalisation, the clipped surrogate `−min(A·r, A·clip(r, 1 ± ε))`, an unclipped value loss,
//! global gradient clipping and Adam (ε = 1e-5).

use rand::rngs::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::check::{FieldError, Validate};
use crate::decision::rl::a2c::{LossTerm, actor_critic_gradient, normalize};
use crate::decision::rl::buffers::Distinct;
use crate::decision::rl::nn::{BatchBackprop, Input};
use crate::decision::rl::optim::{Adam, clip_scale};
use crate::decision::rl::policies::{ActorCritic, Cursor, EvalBatch, RolloutPasses};
use crate::decision::rl::{
    Agent, Common, Mode, N_ACTIONS, Numbering, Observation, OutcomeEnv, sample_categorical, softmax,
};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PpoParams {
    pub learning_rate: f32,
    pub n_steps: usize,
    pub batch_size: usize,
    pub n_epochs: usize,
    pub gamma: f32,
    pub gae_lambda: f32,
    pub clip_range: f32,
    pub normalize_advantage: bool,
    pub ent_coef: f32,
    pub vf_coef: f32,
    pub max_grad_norm: f32,
    pub adam_eps: f32,
    pub net_arch: Vec<usize>,
    pub timesteps: u64,
    pub mode: Mode,
    /// How the network sees the point: `one-hot` or `index` (what the method names without
    /// `-index` use; those with it always use `index`).
    #[serde(skip_serializing_if = "Observation::is_one_hot")]
    pub observation: Observation,
    /// The number `index` holds: `study` (k + 2), `zero` (k) or `normalised` ((k + 2) / (n + 2)).
    #[serde(skip_serializing_if = "Numbering::is_study")]
    pub index: Numbering,
    pub deterministic: bool,
}

impl Default for PpoParams {
    fn default() -> Self {
        PpoParams {
            learning_rate: 5e-5,
            n_steps: 2048,
            batch_size: 64,
            n_epochs: 10,
            gamma: 0.99,
            gae_lambda: 0.95,
            clip_range: 0.2,
            normalize_advantage: true,
            ent_coef: 0.0,
            vf_coef: 0.5,
            max_grad_norm: 0.5,
            adam_eps: 1e-5,
            net_arch: vec![64, 64],
            timesteps: 10_000,
            mode: Mode::Continue,
            observation: Observation::OneHot,
            index: Numbering::Study,
            deterministic: true,
        }
    }
}

/// Checks the values serde cannot.
impl Validate for PpoParams {
    type Context = ();

    fn validate_in(&self, (): ()) -> Result<(), FieldError> {
        use crate::decision::rl::check::*;
        rate("learning_rate", self.learning_rate)?;
        count("n_steps", self.n_steps, 1, 1_000_000, "")?;
        count("batch_size", self.batch_size, 1, 65_536, "")?;
        count("n_epochs", self.n_epochs, 1, 1000, "")?;
        unit("gamma", f64::from(self.gamma))?;
        unit("gae_lambda", f64::from(self.gae_lambda))?;
        float32("clip_range", self.clip_range, 1e-6, 10.0, "")?;
        coefficient("ent_coef", self.ent_coef)?;
        coefficient("vf_coef", self.vf_coef)?;
        max_grad_norm(self.max_grad_norm)?;
        eps("adam_eps", self.adam_eps)?;
        net_arch(&self.net_arch)?;
        on_policy_mode(self.mode)?;
        timesteps(self.timesteps)
    }
}

impl Common for PpoParams {
    fn mode(&self) -> Mode {
        self.mode
    }
    fn deterministic(&self) -> bool {
        self.deterministic
    }
    fn input(&self, n: usize) -> Input {
        self.observation.input(self.index, n)
    }
}

/// A PPO agent: the actor-critic policy and its Adam state.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Ppo {
    policy: ActorCritic,
    optim: Adam,
    pub updates: u64,
}

/// The weight the clipped surrogate puts on `A·log π` for ratio `r`: `r` where the unclipped term
/// is the minimum, 0 where clipping holds it constant.
fn surrogate_weight(ratio: f32, advantage: f32, clip: f32) -> f32 {
    let clipped = ratio.clamp(1.0 - clip, 1.0 + clip);
    if advantage * ratio <= advantage * clipped || (1.0 - clip..=1.0 + clip).contains(&ratio) { ratio } else { 0.0 }
}

impl Agent for Ppo {
    type Params = PpoParams;

    fn conforms(&self, fresh: &Ppo) -> Result<(), FieldError> {
        use crate::decision::rl::same;
        crate::decision::rl::same_network("actor network", &self.policy.actor, &fresh.policy.actor)?;
        crate::decision::rl::same_network("critic network", &self.policy.critic, &fresh.policy.critic)?;
        same("params", self.policy.params.len(), fresh.policy.params.len())?;
        same("Adam m", self.optim.m.len(), fresh.policy.len())?;
        same("Adam v", self.optim.v.len(), fresh.policy.len())
    }

    fn new(n_obs: usize, p: &PpoParams, rng: &mut ChaCha8Rng) -> Ppo {
        let policy = ActorCritic::new(p.input(n_obs), n_obs, &p.net_arch, rng);
        Ppo { optim: Adam::new(policy.len(), p.learning_rate, p.adam_eps), policy, updates: 0 }
    }

    fn learn(&mut self, env: &OutcomeEnv, p: &PpoParams, rng: &mut ChaCha8Rng) {
        use rand::seq::SliceRandom;
        let mut cursor = Cursor::default();
        let mut num_timesteps = 0u64;
        let mut passes = RolloutPasses::default();
        let mut grads = vec![0f32; self.policy.len()];
        let mut scratch = BatchBackprop::default();
        let (mut d_logits, mut d_values) = (Vec::new(), Vec::new());
        let mut indices: Vec<usize> = (0..p.n_steps).collect();
        // One evaluation per distinct observation of a minibatch, all in one batch.
        let mut evals = EvalBatch::default();
        let mut distinct = Distinct::default();
        let mut slots: Vec<usize> = Vec::new();
        while num_timesteps < p.timesteps {
            let rollout = self.policy.collect(env, &mut cursor, p.n_steps, &mut passes, p.gamma, p.gae_lambda, rng);
            num_timesteps += p.n_steps as u64;
            for _ in 0..p.n_epochs {
                indices.shuffle(rng);
                for batch in indices.chunks(p.batch_size) {
                    let mut adv: Vec<f32> = batch.iter().map(|&i| rollout.advantages[i]).collect();
                    if p.normalize_advantage && adv.len() > 1 {
                        normalize(&mut adv);
                    }
                    // `grads` is zero: the optimiser leaves it so.
                    distinct.clear();
                    slots.clear();
                    slots.extend(batch.iter().map(|&i| distinct.insert(rollout.obs[i]).0));
                    self.policy.evaluate_batch(&distinct.obs, &mut evals);
                    d_logits.clear();
                    d_logits.resize(distinct.len() * N_ACTIONS, 0.0);
                    d_values.clear();
                    d_values.resize(distinct.len(), 0.0);
                    let n = batch.len() as f32;
                    for (k, (&i, &slot)) in batch.iter().zip(&slots).enumerate() {
                        let dist = softmax(evals.logits(slot));
                        let log_probs = dist.1;
                        let a = rollout.actions[i];
                        let ratio = (log_probs[a] - rollout.log_probs[i]).exp();
                        let weight = surrogate_weight(ratio, adv[k], p.clip_range);
                        let term = LossTerm {
                            action: a,
                            advantage: adv[k],
                            value: evals.value(slot),
                            ret: rollout.returns[i],
                            policy_weight: weight,
                            vf_coef: p.vf_coef,
                            ent_coef: p.ent_coef,
                            n,
                        };
                        let (d_l, d_v) = actor_critic_gradient(&dist, &term);
                        for (d, g) in d_logits[slot * N_ACTIONS..(slot + 1) * N_ACTIONS].iter_mut().zip(&d_l) {
                            *d += g;
                        }
                        d_values[slot] += d_v;
                    }
                    self.policy.backward_batch(&evals, &d_logits, &d_values, &mut grads, &mut scratch);
                    let scale = clip_scale(&grads, p.max_grad_norm, &[]);
                    // Leaves the gradient zero for the next minibatch.
                    self.optim.update(&mut self.policy.params, &mut grads, scale);
                    self.updates += 1;
                }
            }
        }
    }

    fn predict(&self, obs: usize, deterministic: bool, rng: &mut ChaCha8Rng) -> usize {
        if deterministic { self.policy.greedy(obs) } else { sample_categorical(&self.policy.probabilities(obs), rng) }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::decision::rl::{GO, STAY};
    use rand::SeedableRng;

    #[test]
    fn the_clipped_surrogate_stops_the_gradient_outside_the_range() {
        // Inside the range: the ratio itself.
        assert_eq!(surrogate_weight(1.1, 1.0, 0.2), 1.1);
        // A > 0 and r > 1 + ε: the clipped term is the minimum, constant in θ.
        assert_eq!(surrogate_weight(1.5, 1.0, 0.2), 0.0);
        // A > 0 and r < 1 − ε: the unclipped term is smaller, the gradient flows.
        assert_eq!(surrogate_weight(0.5, 1.0, 0.2), 0.5);
        // A < 0 and r < 1 − ε: clipped is the minimum.
        assert_eq!(surrogate_weight(0.5, -1.0, 0.2), 0.0);
        assert_eq!(surrogate_weight(1.5, -1.0, 0.2), 1.5);
    }

    #[test]
    fn learns_the_better_action_per_point() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let p = PpoParams { timesteps: 20_000, learning_rate: 3e-4, ..PpoParams::default() };
        let mut agent = Ppo::new(4, &p, &mut rng);
        let env = OutcomeEnv::new(&[Some(true), Some(false), Some(false), Some(true)], &[10.0; 4], &[13.2; 4]);
        agent.learn(&env, &p, &mut rng);
        let decisions: Vec<usize> = (0..4).map(|o| agent.predict(o, true, &mut rng)).collect();
        assert_eq!(decisions, [STAY, GO, GO, STAY]);
        // 20 000 timesteps = 10 rollouts of 2048, each 10 epochs × 32 minibatches.
        assert_eq!(agent.updates, 10 * 10 * 32);
    }
}
