//! Stable-Baselines3's `ActorCriticPolicy` for a discrete action space, as A2C and PPO use it:
//! separate actor and critic MLPs (2 × 64 tanh each), orthogonal initialisation (gain √2 for hidden
//! layers, 0.01 for the action head, 1 for the value head, zero biases), all parameters in one flat
//! vector for one optimiser and one global gradient clip.

use rand::rngs::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::decision::rl::nn::{Activation, Backprop, Init, Mlp, Trace};
use crate::decision::rl::softmax;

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

    /// Adds the gradient of a loss with `d_logits` at the action logits and `d_value` at the value.
    pub fn backward(
        &self,
        eval: &Evaluation,
        d_logits: &[f32],
        d_value: f32,
        grads: &mut [f32],
        scratch: &mut Backprop,
    ) {
        self.actor.backward(&self.params, &eval.actor, d_logits, grads, scratch);
        self.critic.backward(&self.params, &eval.critic, &[d_value], grads, scratch);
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
