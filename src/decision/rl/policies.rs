//! Stable-Baselines3's `ActorCriticPolicy` for a discrete action space, as A2C and PPO use it:
//! separate actor and critic MLPs (2 × 64 tanh each), orthogonal initialisation (gain √2 for hidden
//! layers, 0.01 for the action head, 1 for the value head, zero biases), all parameters in one flat
//! vector for one optimiser and one global gradient clip.

use rand::rngs::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::decision::rl::buffers::Rollout;
use crate::decision::rl::nn::{Activation, BatchBackprop, Init, Mlp, Trace};
use crate::decision::rl::{OutcomeEnv, sample_categorical, softmax};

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

/// One observation's forward pass through both networks.
#[derive(Debug, Clone, Default)]
pub struct Evaluation {
    pub actor: Trace,
    pub critic: Trace,
}

impl Evaluation {
    pub fn logits(&self) -> &[f32] {
        self.actor.output()
    }

    pub fn value(&self) -> f32 {
        self.critic.output().first().copied().unwrap_or(0.0)
    }
}

impl ActorCritic {
    pub fn new(n_obs: usize, hidden: &[usize], n_actions: usize, rng: &mut ChaCha8Rng) -> ActorCritic {
        let actor = Mlp::new(n_obs, hidden, n_actions, Activation::Tanh, 0);
        let critic = Mlp::new(n_obs, hidden, 1, Activation::Tanh, actor.end());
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

    pub fn evaluate(&self, obs: usize, out: &mut Evaluation) {
        self.actor.forward(&self.params, obs, &mut out.actor);
        self.critic.forward(&self.params, obs, &mut out.critic);
    }

    /// Adds the gradient of a loss whose gradient for sample `b` is `d_logits[b·n_actions..]` at
    /// the action logits and `d_values[b]` at the value (the same bits as sample by sample).
    pub fn backward_batch(
        &self,
        evals: &[Evaluation],
        d_logits: &[f32],
        d_values: &[f32],
        grads: &mut [f32],
        scratch: &mut BatchBackprop,
    ) {
        let n = d_values.len();
        self.actor.backward_batch(&self.params, evals[..n].iter().map(|e| &e.actor), d_logits, grads, scratch);
        self.critic.backward_batch(&self.params, evals[..n].iter().map(|e| &e.critic), d_values, grads, scratch);
    }

    /// SB3's `collect_rollouts` for A2C and PPO: `evals.len()` steps with actions sampled from the
    /// policy, each step's forward pass kept in `evals`, then GAE(λ) with the last state's value.
    pub fn collect(
        &self,
        env: &OutcomeEnv,
        cursor: &mut Cursor,
        evals: &mut [Evaluation],
        gamma: f32,
        lambda: f32,
        rng: &mut ChaCha8Rng,
    ) -> Rollout {
        let mut rollout = Rollout::default();
        let mut done = false;
        for eval in evals.iter_mut() {
            self.evaluate(cursor.obs, eval);
            let (probs, log_probs) = softmax(eval.logits());
            let action = sample_categorical(&probs, rng);
            let (reward, next, d) = env.step(cursor.obs, action);
            rollout.push(cursor.obs, action, reward, cursor.episode_start, eval.value(), log_probs[action]);
            (cursor.obs, cursor.episode_start, done) = (next, d, d);
        }
        let mut last = Evaluation::default();
        self.evaluate(cursor.obs, &mut last);
        rollout.compute_returns_and_advantage(last.value(), done, gamma, lambda);
        rollout
    }

    /// The most likely action.
    pub fn greedy(&self, obs: usize) -> usize {
        let mut eval = Evaluation::default();
        self.actor.forward(&self.params, obs, &mut eval.actor);
        argmax(eval.logits())
    }

    /// Action probabilities at `obs`.
    pub fn probabilities(&self, obs: usize) -> Vec<f32> {
        let mut eval = Evaluation::default();
        self.actor.forward(&self.params, obs, &mut eval.actor);
        softmax(eval.logits()).0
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
