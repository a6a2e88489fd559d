//! Stable-Baselines3's `ActorCriticPolicy` for a discrete action space, as A2C and PPO use it:
//! separate actor and critic MLPs (2 × 64 tanh each), orthogonal initialisation (gain √2 for hidden
//! layers, 0.01 for the action head, 1 for the value head, zero biases), all parameters in one flat
//! vector for one optimiser and one global gradient clip.

use rand::rngs::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::decision::rl::buffers::{Distinct, Rollout};
use crate::decision::rl::nn::{Activation, BatchBackprop, BatchTrace, Init, Input, Mlp, OneHotRows, Trace};
use crate::decision::rl::{Distribution, N_ACTIONS, OutcomeEnv, sample_categorical, softmax};

/// Where the environment stands between rollouts of one `learn` call.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Cursor {
    pub obs: usize,
    pub episode_start: bool,
}

impl Default for Cursor {
    /// `learn` starts from a reset environment: the first point, a new episode.
    fn default() -> Self {
        Cursor { obs: 0, episode_start: true }
    }
}

/// Actor and critic over one parameter vector.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ActorCritic {
    pub actor: Mlp,
    pub critic: Mlp,
    pub params: Vec<f32>,
}

/// Forward passes of a batch of observations through both networks.
#[derive(Debug, Clone, Default)]
pub struct EvalBatch {
    pub actor: BatchTrace,
    pub critic: BatchTrace,
}

impl EvalBatch {
    /// The action logits of sample `b`.
    pub fn logits(&self, b: usize) -> &[f32] {
        self.actor.output(b)
    }

    /// The value estimate of sample `b`.
    pub fn value(&self, b: usize) -> f32 {
        self.critic.output(b).first().copied().unwrap_or(0.0)
    }
}

/// A rollout's forward passes: one per distinct observation, and which one each step used.
#[derive(Debug, Clone, Default)]
pub struct RolloutPasses {
    pub distinct: Distinct,
    pub evals: EvalBatch,
    /// The policy's distribution at each sample of `evals` that a step uses (the actor's passes).
    pub dists: Vec<Distribution>,
    /// `slots[i]`: the sample of `evals` for step `i`; `slots[n_steps]` for the observation after
    /// the rollout (its value bootstraps the returns).
    pub slots: Vec<usize>,
}

impl ActorCritic {
    pub fn new(input: Input, n_obs: usize, hidden: &[usize], rng: &mut ChaCha8Rng) -> ActorCritic {
        let actor = Mlp::with_input(input, n_obs, hidden, N_ACTIONS, Activation::Tanh, 0);
        let critic = Mlp::with_input(input, n_obs, hidden, 1, Activation::Tanh, actor.end());
        let mut params = vec![0f32; critic.end()];
        let sqrt2 = 2f64.sqrt();
        actor.init(&mut params, Init::Orthogonal { hidden_gain: sqrt2, output_gain: 0.01 }, rng);
        critic.init(&mut params, Init::Orthogonal { hidden_gain: sqrt2, output_gain: 1.0 }, rng);
        ActorCritic { actor, critic, params }
    }

    pub fn len(&self) -> usize {
        self.params.len()
    }

    pub fn is_empty(&self) -> bool {
        self.params.is_empty()
    }

    /// Forward passes of `obs` through both networks.
    pub fn evaluate_batch(&self, obs: &[usize], out: &mut EvalBatch) {
        self.actor.forward_batch(&self.params, obs, &mut out.actor);
        self.critic.forward_batch(&self.params, obs, &mut out.critic);
    }

    /// Adds the gradient of a loss whose gradient for sample `b` of `evals` is
    /// `d_logits[b·n_actions..]` at the action logits and `d_values[b]` at the value, for the first
    /// `d_values.len()` samples (the same bits as sample by sample).
    pub fn backward_batch(
        &self,
        evals: &EvalBatch,
        d_logits: &[f32],
        d_values: &[f32],
        grads: &mut [f32],
        scratch: &mut BatchBackprop,
    ) {
        self.actor.backward_batch(&self.params, &evals.actor, d_logits, grads, scratch);
        self.critic.backward_batch(&self.params, &evals.critic, d_values, grads, scratch);
    }

    /// Both networks' first layers, the actor's first.
    pub fn one_hot_rows(&self) -> [OneHotRows; 2] {
        [self.actor.one_hot_rows(), self.critic.one_hot_rows()]
    }

    /// SB3's `collect_rollouts` for A2C and PPO: `n_steps` steps with actions sampled from the
    /// policy, then GAE(λ) with the value of the state after the last step.
    ///
    /// The walk over the points does not depend on the actions, and the parameters do not change
    /// during a rollout: the rollout's observations are known in advance, and each distinct one is
    /// evaluated once, all in one batch (81 forward passes instead of 2 049 for PPO's rollout); the
    /// observation after the rollout only through the critic, unless a step shares it. The passes
    /// are left in `passes` for A2C's gradient.
    #[allow(clippy::too_many_arguments)]
    pub fn collect(
        &self,
        env: &OutcomeEnv,
        cursor: &mut Cursor,
        n_steps: usize,
        passes: &mut RolloutPasses,
        gamma: f32,
        lambda: f32,
        rng: &mut ChaCha8Rng,
    ) -> Rollout {
        passes.distinct.clear();
        passes.slots.clear();
        let mut obs = cursor.obs;
        for _ in 0..=n_steps {
            passes.slots.push(passes.distinct.insert(obs).0);
            obs = env.next(obs);
        }
        // The bootstrap observation, when no step shares it, needs only the critic.
        let acting = passes.slots[..n_steps].iter().max().map_or(0, |s| s + 1);
        self.actor.forward_batch(&self.params, &passes.distinct.obs[..acting], &mut passes.evals.actor);
        self.critic.forward_batch(&self.params, &passes.distinct.obs, &mut passes.evals.critic);
        passes.dists.clear();
        passes.dists.extend((0..acting).map(|s| softmax(passes.evals.logits(s))));
        let mut rollout = Rollout::default();
        let mut done = false;
        for &slot in &passes.slots[..n_steps] {
            let (probs, log_probs) = passes.dists[slot];
            let action = sample_categorical(&probs, rng);
            let (reward, next, d) = env.step(cursor.obs, action);
            rollout.push(cursor.obs, action, reward, cursor.episode_start, passes.evals.value(slot), log_probs[action]);
            (cursor.obs, cursor.episode_start, done) = (next, d, d);
        }
        rollout.compute_returns_and_advantage(passes.evals.value(passes.slots[n_steps]), done, gamma, lambda);
        rollout
    }

    /// The most likely action.
    pub fn greedy(&self, obs: usize) -> usize {
        let mut trace = Trace::default();
        self.actor.forward(&self.params, obs, &mut trace);
        argmax(trace.output())
    }

    /// Action probabilities at `obs`.
    pub fn probabilities(&self, obs: usize) -> [f32; N_ACTIONS] {
        let mut trace = Trace::default();
        self.actor.forward(&self.params, obs, &mut trace);
        softmax(trace.output()).0
    }
}

/// Index of the largest value; the first on ties (as `argmax`).
pub fn argmax(xs: &[f32]) -> usize {
    let mut best = 0;
    for (i, &x) in xs.iter().enumerate() {
        if x > xs[best] {
            best = i;
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    /// The rollout built from one batched pass per distinct observation is the rollout of one
    /// forward pass per step, even when the walk wraps and points repeat within it.
    #[test]
    fn a_rollout_from_distinct_passes_is_the_step_by_step_rollout() {
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let policy = ActorCritic::new(Input::OneHot, 3, &[16, 16], &mut rng);
        let env = OutcomeEnv::new(&[Some(true), Some(false), None], &[10.0; 3], &[13.0; 3]);
        let (n_steps, gamma, lambda) = (7, 0.99, 0.95);
        let (mut cursor, mut passes) = (Cursor { obs: 1, episode_start: false }, RolloutPasses::default());
        let batched =
            policy.collect(&env, &mut cursor, n_steps, &mut passes, gamma, lambda, &mut ChaCha8Rng::seed_from_u64(9));
        assert_eq!(passes.distinct.len(), 3, "7 steps over 3 points evaluate each point once");
        // One forward pass per step, with the same random draws.
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let (mut obs, mut start, mut done) = (1, false, false);
        let mut by_step = Rollout::default();
        let (mut actor, mut critic) = (Trace::default(), Trace::default());
        for _ in 0..n_steps {
            policy.actor.forward(&policy.params, obs, &mut actor);
            policy.critic.forward(&policy.params, obs, &mut critic);
            let (probs, log_probs) = softmax(actor.output());
            let action = sample_categorical(&probs, &mut rng);
            let (reward, next, d) = env.step(obs, action);
            by_step.push(obs, action, reward, start, critic.output()[0], log_probs[action]);
            (obs, start, done) = (next, d, d);
        }
        policy.critic.forward(&policy.params, obs, &mut critic);
        by_step.compute_returns_and_advantage(critic.output()[0], done, gamma, lambda);
        assert_eq!(batched.obs, [1, 2, 0, 1, 2, 0, 1]);
        assert_eq!(batched.obs, by_step.obs);
        assert_eq!(batched.actions, by_step.actions);
        let bits = |xs: &[f32]| xs.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&batched.values), bits(&by_step.values));
        assert_eq!(bits(&batched.log_probs), bits(&by_step.log_probs));
        assert_eq!(bits(&batched.returns), bits(&by_step.returns));
        assert_eq!((cursor.obs, cursor.episode_start), (obs, start));
    }

    /// A bootstrap observation that no step shares goes through the critic only.
    #[test]
    fn the_observation_after_the_rollout_needs_only_the_critic() {
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let policy = ActorCritic::new(Input::OneHot, 10, &[8, 8], &mut rng);
        let env = OutcomeEnv::new(&[Some(false); 10], &[10.0; 10], &[13.0; 10]);
        let (mut cursor, mut passes) = (Cursor::default(), RolloutPasses::default());
        policy.collect(&env, &mut cursor, 5, &mut passes, 0.99, 1.0, &mut rng);
        assert_eq!(passes.distinct.obs, [0, 1, 2, 3, 4, 5]);
        assert_eq!((passes.evals.actor.len(), passes.evals.critic.len(), passes.dists.len()), (5, 6, 5));
    }
}
