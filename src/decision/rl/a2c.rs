//! A2C as Stable-Baselines3 2.x implements it (docs/methods.md#a2c): rollouts of `n_steps` with actions
//! sampled from the policy, GAE(λ = 1) returns, one gradient step per rollout on
//! `−mean(A·log π(a)) + vf_coef·MSE(R, V)` (entropy coefficient 0, no advantage normalisation),
//! global gradient clipping, PyTorch RMSprop (α = 0.99, ε = 1e-5 outside the square root).

use rand::rngs::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::check::{FieldError, Validate};
use crate::decision::rl::nn::{BatchBackprop, Input};
use crate::decision::rl::optim::{RmsProp, Sparsity, clip_scale};
use crate::decision::rl::policies::{ActorCritic, Cursor, RolloutPasses};
use crate::decision::rl::{
    Agent, Common, Distribution, Mode, N_ACTIONS, Numbering, Observation, OutcomeEnv, sample_categorical,
};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct A2cParams {
    pub learning_rate: f32,
    pub n_steps: usize,
    pub gamma: f32,
    pub gae_lambda: f32,
    pub ent_coef: f32,
    pub vf_coef: f32,
    pub max_grad_norm: f32,
    pub rms_prop_eps: f32,
    pub alpha: f32,
    pub normalize_advantage: bool,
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

impl Default for A2cParams {
    fn default() -> Self {
        A2cParams {
            learning_rate: 7e-4,
            n_steps: 5,
            gamma: 0.99,
            gae_lambda: 1.0,
            ent_coef: 0.0,
            vf_coef: 0.5,
            max_grad_norm: 0.5,
            rms_prop_eps: 1e-5,
            alpha: 0.99,
            normalize_advantage: false,
            net_arch: vec![64, 64],
            timesteps: 100_000,
            mode: Mode::Continue,
            observation: Observation::OneHot,
            index: Numbering::Study,
            deterministic: true,
        }
    }
}

/// Checks the values serde cannot.
impl Validate for A2cParams {
    type Context = ();

    fn validate_in(&self, (): ()) -> Result<(), FieldError> {
        use crate::decision::rl::check::*;
        rate("learning_rate", self.learning_rate)?;
        count("n_steps", self.n_steps, 1, 1_000_000, "")?;
        unit("gamma", f64::from(self.gamma))?;
        unit("gae_lambda", f64::from(self.gae_lambda))?;
        coefficient("ent_coef", self.ent_coef)?;
        coefficient("vf_coef", self.vf_coef)?;
        max_grad_norm(self.max_grad_norm)?;
        eps("rms_prop_eps", self.rms_prop_eps)?;
        unit("alpha", f64::from(self.alpha))?;
        net_arch(&self.net_arch)?;
        on_policy_mode(self.mode)?;
        timesteps(self.timesteps)
    }
}

impl Common for A2cParams {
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

/// An A2C agent: the actor-critic policy and its RMSprop state.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct A2c {
    policy: ActorCritic,
    optim: RmsProp,
    pub updates: u64,
}

/// One sample's share of the actor-critic loss
/// `−mean(w·A·log π(a)) + vf_coef·mean((R − V)²) − ent_coef·mean(H)` over a batch of `n`.
#[derive(Debug, Clone, Copy)]
pub struct LossTerm {
    pub action: usize,
    pub advantage: f32,
    pub value: f32,
    pub ret: f32,
    /// `w`: 1 for A2C; PPO's clipped-surrogate weight.
    pub policy_weight: f32,
    pub vf_coef: f32,
    pub ent_coef: f32,
    pub n: f32,
}

/// The gradient of a [`LossTerm`] with respect to the logits and the value, given the policy's
/// distribution at the sample (the [`softmax`](crate::decision::rl::softmax) of its logits).
pub fn actor_critic_gradient(dist: &Distribution, t: &LossTerm) -> ([f32; N_ACTIONS], f32) {
    let (probs, log_probs) = dist;
    // d log π(a) / dz = onehot(a) − π; the loss has −w·A·(that) / n.
    let scale = t.policy_weight * t.advantage / t.n;
    let mut d_logits = probs.map(|p| scale * p);
    d_logits[t.action] -= scale;
    if t.ent_coef != 0.0 {
        // H = −Σ π log π; dH/dz_k = −π_k (log π_k + H); the loss has −ent_coef·H / n.
        let h: f32 = -probs.iter().zip(log_probs).map(|(p, l)| p * l).sum::<f32>();
        for (k, d) in d_logits.iter_mut().enumerate() {
            *d += t.ent_coef * probs[k] * (log_probs[k] + h) / t.n;
        }
    }
    (d_logits, t.vf_coef * 2.0 * (t.value - t.ret) / t.n)
}

impl Agent for A2c {
    type Params = A2cParams;

    fn conforms(&self, fresh: &A2c) -> Result<(), FieldError> {
        use crate::decision::rl::same;
        crate::decision::rl::same_network("actor network", &self.policy.actor, &fresh.policy.actor)?;
        crate::decision::rl::same_network("critic network", &self.policy.critic, &fresh.policy.critic)?;
        same("params", self.policy.params.len(), fresh.policy.params.len())?;
        same("RMSprop averages", self.optim.square_avg.len(), fresh.policy.len())
    }

    fn new(n_obs: usize, p: &A2cParams, rng: &mut ChaCha8Rng) -> A2c {
        let policy = ActorCritic::new(p.input(n_obs), n_obs, &p.net_arch, rng);
        A2c { optim: RmsProp::new(policy.len(), p.learning_rate, p.alpha, p.rms_prop_eps), policy, updates: 0 }
    }

    fn learn(&mut self, env: &OutcomeEnv, p: &A2cParams, rng: &mut ChaCha8Rng) {
        let mut cursor = Cursor::default();
        let mut num_timesteps = 0u64;
        let mut passes = RolloutPasses::default();
        let mut grads = vec![0f32; self.policy.len()];
        let mut scratch = BatchBackprop::default();
        let (mut d_logits, mut d_values) = (Vec::new(), Vec::new());
        let mut sparsity = Sparsity::new(&self.policy.one_hot_rows());
        while num_timesteps < p.timesteps {
            let rollout = self.policy.collect(env, &mut cursor, p.n_steps, &mut passes, p.gamma, p.gae_lambda, rng);
            num_timesteps += p.n_steps as u64;
            let mut adv = rollout.advantages.clone();
            if p.normalize_advantage && adv.len() > 1 {
                normalize(&mut adv);
            }
            // `grads` is zero: the optimiser leaves it so.
            // The rollout's own forward passes are the loss's (the parameters have not changed);
            // the gradient goes through the steps' samples, not the bootstrap one after them. Steps
            // at the same point share one sample (their output gradients summed: the same gradient,
            // rounded differently from one pass per step). That needs a plan of at most `n_steps`
            // points; the study's 81 never repeat within a rollout. The steps' samples are the ones
            // that went through the actor, each with its distribution.
            let used = passes.dists.len();
            d_logits.clear();
            d_logits.resize(used * N_ACTIONS, 0.0);
            d_values.clear();
            d_values.resize(used, 0.0);
            let n = rollout.len() as f32;
            for (i, &slot) in passes.slots[..rollout.len()].iter().enumerate() {
                let term = LossTerm {
                    action: rollout.actions[i],
                    advantage: adv[i],
                    value: passes.evals.value(slot),
                    ret: rollout.returns[i],
                    policy_weight: 1.0,
                    vf_coef: p.vf_coef,
                    ent_coef: p.ent_coef,
                    n,
                };
                let (d_l, d_v) = actor_critic_gradient(&passes.dists[slot], &term);
                for (d, g) in d_logits[slot * N_ACTIONS..(slot + 1) * N_ACTIONS].iter_mut().zip(&d_l) {
                    *d += g;
                }
                d_values[slot] += d_v;
            }
            self.policy.backward_batch(&passes.evals, &d_logits, &d_values, &mut grads, &mut scratch);
            // Most of the first layers' rows have no gradient: the norm and RMSprop skip them.
            sparsity.set_batch(&passes.distinct.obs[..used]);
            let scale = clip_scale(&grads, p.max_grad_norm, &sparsity.zero);
            // Leaves the gradient zero for the next update.
            self.optim.update_sparse(&mut self.policy.params, &mut grads, scale, &mut sparsity);
            self.updates += 1;
        }
        self.optim.settle(&mut sparsity);
    }

    fn predict(&self, obs: usize, deterministic: bool, rng: &mut ChaCha8Rng) -> usize {
        if deterministic { self.policy.greedy(obs) } else { sample_categorical(&self.policy.probabilities(obs), rng) }
    }
}

/// `(x − mean) / (std + 1e-8)` with the unbiased standard deviation (`torch.std`).
pub fn normalize(x: &mut [f32]) {
    let n = x.len() as f32;
    let mean = x.iter().sum::<f32>() / n;
    let var = x.iter().map(|a| (a - mean) * (a - mean)).sum::<f32>() / (n - 1.0).max(1.0);
    let std = var.sqrt();
    for a in x.iter_mut() {
        *a = (*a - mean) / (std + 1e-8);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::decision::rl::softmax;
    use crate::decision::rl::{GO, STAY};
    use rand::SeedableRng;

    #[test]
    fn the_loss_gradient_matches_finite_differences() {
        let logits = [0.3f32, -0.2];
        let (adv, v, ret, n) = (1.7f32, 0.4f32, 2.0f32, 5.0f32);
        let loss = |z: &[f32], v: f32| {
            let (p, lp) = softmax(z);
            let h: f32 = -p.iter().zip(&lp).map(|(a, b)| a * b).sum::<f32>();
            (-adv * lp[1] + 0.5 * (ret - v).powi(2) - 0.1 * h) / n
        };
        let term =
            LossTerm { action: 1, advantage: adv, value: v, ret, policy_weight: 1.0, vf_coef: 0.5, ent_coef: 0.1, n };
        let (d, dv) = actor_critic_gradient(&softmax(&logits), &term);
        let h = 1e-3;
        for k in 0..2 {
            let mut a = logits;
            a[k] += h;
            let mut b = logits;
            b[k] -= h;
            let numeric = (loss(&a, v) - loss(&b, v)) / (2.0 * h);
            assert!((numeric - d[k]).abs() < 1e-3, "logit {k}: {} vs {numeric}", d[k]);
        }
        let numeric = (loss(&logits, v + h) - loss(&logits, v - h)) / (2.0 * h);
        assert!((numeric - dv).abs() < 1e-3);
    }

    #[test]
    fn learns_the_better_action_per_point() {
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let p = A2cParams { timesteps: 30_000, ..A2cParams::default() };
        let mut agent = A2c::new(4, &p, &mut rng);
        let env = OutcomeEnv::new(&[Some(false), Some(true), Some(true), Some(false)], &[10.0; 4], &[13.2; 4]);
        agent.learn(&env, &p, &mut rng);
        let decisions: Vec<usize> = (0..4).map(|o| agent.predict(o, true, &mut rng)).collect();
        assert_eq!(decisions, [GO, STAY, STAY, GO]);
        assert_eq!(agent.updates, 30_000 / 5);
    }

    #[test]
    fn normalize_uses_the_unbiased_std() {
        let mut x = [1.0f32, 3.0];
        normalize(&mut x);
        // mean 2, unbiased std √2
        assert!((x[0] + 1.0 / 2f32.sqrt()).abs() < 1e-6);
    }
}
