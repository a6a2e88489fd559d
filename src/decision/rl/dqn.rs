//! DQN as Stable-Baselines3 2.x implements it (docs/methods.md#dqn): `learning_starts` random steps, then
//! ε-greedy collection with one gradient step every `train_freq` steps on a minibatch sampled
//! uniformly from the replay buffer, Huber loss against `r + γ·(1 − done)·max Q_target(s')`, global
//! gradient clipping, Adam, and a hard target copy every `target_update_interval` steps (a counter
//! never reset). ε decays linearly over the first `exploration_fraction` of *each* `learn` call;
//! each call also restarts the warm-up. The replay buffer, weights and Adam moments persist.

use rand::RngExt;
use rand::rngs::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::check::{FieldError, Validate};
use crate::decision::rl::buffers::{Distinct, ReplayBuffer};
use crate::decision::rl::nn::{Activation, BatchBackprop, BatchTrace, Init, Input, Mlp, Trace};
use crate::decision::rl::optim::{Adam, Sparsity, clip_scale};
use crate::decision::rl::policies::argmax;
use crate::decision::rl::{Agent, Common, Mode, Numbering, Observation, OutcomeEnv, linear_schedule};

/// DQN's hyper-parameters; defaults are the study's (and SB3's where it published none).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DqnParams {
    pub learning_rate: f32,
    pub gamma: f32,
    pub buffer_size: usize,
    pub learning_starts: u64,
    pub batch_size: usize,
    pub train_freq: u64,
    pub gradient_steps: u64,
    pub target_update_interval: u64,
    pub exploration_fraction: f64,
    pub exploration_initial_eps: f64,
    pub exploration_final_eps: f64,
    pub max_grad_norm: f32,
    pub adam_eps: f32,
    pub net_arch: Vec<usize>,
    /// Timesteps of re-training after each mission.
    pub timesteps: u64,
    pub mode: Mode,
    /// How the network sees the point: `one-hot` or `index` (what the method names without
    /// `-index` use; those with it always use `index`).
    #[serde(skip_serializing_if = "Observation::is_one_hot")]
    pub observation: Observation,
    /// The number `index` holds: `study` (k + 2), `zero` (k) or `normalised` ((k + 2) / (n + 2)).
    #[serde(skip_serializing_if = "Numbering::is_study")]
    pub index: Numbering,
    /// Greedy decisions (`true`), or SB3's stochastic `predict` (ε-greedy).
    pub deterministic: bool,
}

impl Default for DqnParams {
    fn default() -> Self {
        DqnParams {
            learning_rate: 1e-4,
            gamma: 0.99,
            buffer_size: 1_000_000,
            learning_starts: 100,
            batch_size: 32,
            train_freq: 4,
            gradient_steps: 1,
            target_update_interval: 10_000,
            exploration_fraction: 0.1,
            exploration_initial_eps: 1.0,
            exploration_final_eps: 0.05,
            max_grad_norm: 10.0,
            adam_eps: 1e-8,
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
impl Validate for DqnParams {
    type Context = ();

    fn validate_in(&self, (): ()) -> Result<(), FieldError> {
        use crate::decision::rl::check::*;
        rate("learning_rate", self.learning_rate)?;
        unit("gamma", f64::from(self.gamma))?;
        count("buffer_size", self.buffer_size, 1, 10_000_000, "")?;
        whole("learning_starts", self.learning_starts, 0, 10_000_000, "")?;
        count("batch_size", self.batch_size, 1, 65_536, "")?;
        whole("train_freq", self.train_freq, 1, 1_000_000, "")?;
        whole("gradient_steps", self.gradient_steps, 1, 1000, "")?;
        whole("target_update_interval", self.target_update_interval, 1, 1_000_000_000, "")?;
        unit("exploration_fraction", self.exploration_fraction)?;
        unit("exploration_initial_eps", self.exploration_initial_eps)?;
        unit("exploration_final_eps", self.exploration_final_eps)?;
        max_grad_norm(self.max_grad_norm)?;
        eps("adam_eps", self.adam_eps)?;
        net_arch(&self.net_arch)?;
        timesteps(self.timesteps)
    }
}

impl Common for DqnParams {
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

/// A DQN agent: Q-network, target network, Adam, replay buffer and counters.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Dqn {
    q: Mlp,
    params: Vec<f32>,
    target: Vec<f32>,
    optim: Adam,
    buffer: ReplayBuffer,
    /// SB3's `_n_calls`: steps ever taken; the target is copied when it divides by the interval.
    n_calls: u64,
    exploration_rate: f64,
    /// Gradient steps ever taken.
    pub updates: u64,
}

/// Per-training scratch space, so the hot loop allocates nothing.
#[derive(Default)]
struct Scratch {
    trace: Trace,
    grads: Vec<f32>,
    /// The forward passes of the minibatch's distinct observations.
    batch: BatchTrace,
    distinct: Distinct,
    /// The minibatch: slot of the observation, action, TD target.
    samples: Vec<(usize, usize, f32)>,
    back: BatchBackprop,
    d_out: Vec<f32>,
    /// `max_a Q_target(s, a)` for every state: the target only changes every 10 000 steps.
    target_max: Vec<f32>,
    /// The gradient's rows the minibatch does not touch.
    sparsity: Sparsity,
}

impl Dqn {
    /// Q-values at `obs` under `params`.
    fn q_values(&self, params: &[f32], obs: usize, trace: &mut Trace) -> usize {
        self.q.forward(params, obs, trace);
        argmax(trace.output())
    }

    fn refresh_target_max(&self, n_obs: usize, s: &mut Scratch) {
        s.target_max.clear();
        for obs in 0..n_obs {
            self.q.forward(&self.target, obs, &mut s.trace);
            s.target_max.push(s.trace.output().iter().copied().fold(f32::NEG_INFINITY, f32::max));
        }
    }

    /// One gradient step on a minibatch (SB3's `DQN.train` with `gradient_steps = 1`).
    fn train_step(&mut self, p: &DqnParams, rng: &mut ChaCha8Rng, s: &mut Scratch) {
        // Zero: the optimiser leaves it so after every step.
        s.grads.resize(self.params.len(), 0.0);
        let n = self.buffer.len();
        let batch = p.batch_size as f32;
        let n_out = self.q.n_out();
        s.distinct.clear();
        s.samples.clear();
        for _ in 0..p.batch_size {
            let (obs, action, reward, next, done) = self.buffer.get(rng.random_range(0..n));
            let target = reward + if done { 0.0 } else { p.gamma * s.target_max[next] };
            let (slot, _) = s.distinct.insert(obs);
            s.samples.push((slot, action, target));
        }
        // One forward pass per distinct observation, the whole minibatch at once.
        self.q.forward_batch(&self.params, &s.distinct.obs, &mut s.batch);
        s.d_out.clear();
        s.d_out.resize(s.distinct.len() * n_out, 0.0);
        for &(slot, action, target) in &s.samples {
            let x = s.batch.output(slot)[action] - target;
            // Smooth L1 (β = 1), mean over the batch.
            s.d_out[slot * n_out + action] += x.clamp(-1.0, 1.0) / batch;
        }
        self.q.backward_batch(&self.params, &s.batch, &s.d_out, &mut s.grads, &mut s.back);
        // The norm skips the first layer's rows of the observations not in the minibatch.
        s.sparsity.set_batch(&s.distinct.obs);
        let scale = clip_scale(&s.grads, p.max_grad_norm, &s.sparsity.zero);
        // Leaves the gradient zero for the next step.
        self.optim.update(&mut self.params, &mut s.grads, scale);
        self.updates += 1;
    }
}

impl Agent for Dqn {
    type Params = DqnParams;

    /// 2: the compact replay buffer (steps and reward tables instead of full transitions).
    const STATE_VERSION: u32 = 2;

    fn conforms(&self, fresh: &Dqn) -> Result<(), FieldError> {
        use crate::decision::rl::same;
        crate::decision::rl::same_network("q network", &self.q, &fresh.q)?;
        same("params", self.params.len(), fresh.params.len())?;
        same("target", self.target.len(), fresh.target.len())?;
        same("Adam m", self.optim.m.len(), fresh.params.len())?;
        same("Adam v", self.optim.v.len(), fresh.params.len())?;
        same("replay buffer capacity", self.buffer.capacity, fresh.buffer.capacity)?;
        self.buffer.fits(self.q.observations())
    }

    /// SB3 saves neither the replay buffer nor anything of it; `_n_calls`, ε, the target network
    /// and Adam's moments it saves.
    fn drop_unsaved(&mut self) {
        self.buffer = ReplayBuffer::new(self.buffer.capacity);
    }

    fn new(n_obs: usize, p: &DqnParams, rng: &mut ChaCha8Rng) -> Dqn {
        let q = Mlp::with_input(p.input(n_obs), n_obs, &p.net_arch, 2, Activation::Relu, 0);
        let mut params = vec![0f32; q.len()];
        q.init(&mut params, Init::PyTorchDefault, rng);
        Dqn {
            optim: Adam::new(params.len(), p.learning_rate, p.adam_eps),
            target: params.clone(),
            params,
            q,
            buffer: ReplayBuffer::new(p.buffer_size),
            n_calls: 0,
            exploration_rate: p.exploration_initial_eps,
            updates: 0,
        }
    }

    fn learn(&mut self, env: &OutcomeEnv, p: &DqnParams, rng: &mut ChaCha8Rng) {
        let mut s = Scratch { sparsity: Sparsity::new(&[self.q.one_hot_rows()]), ..Scratch::default() };
        self.refresh_target_max(env.n(), &mut s);
        self.buffer.begin(env);
        let mut obs = 0;
        let mut num_timesteps = 0u64;
        while num_timesteps < p.timesteps {
            for _ in 0..p.train_freq {
                let action = if num_timesteps < p.learning_starts || rng.random::<f64>() < self.exploration_rate {
                    rng.random_range(0..2)
                } else {
                    self.q_values(&self.params, obs, &mut s.trace)
                };
                let (_, next, _) = env.step(obs, action);
                num_timesteps += 1;
                // The buffer knows the reward and the next state from the environment.
                self.buffer.add(obs, action);
                let progress_remaining = 1.0 - num_timesteps as f64 / p.timesteps as f64;
                self.n_calls += 1;
                if self.n_calls.is_multiple_of(p.target_update_interval.max(1)) {
                    self.target.copy_from_slice(&self.params);
                    self.refresh_target_max(env.n(), &mut s);
                }
                self.exploration_rate = linear_schedule(
                    p.exploration_initial_eps,
                    p.exploration_final_eps,
                    p.exploration_fraction,
                    progress_remaining,
                );
                obs = next;
            }
            if num_timesteps > p.learning_starts {
                for _ in 0..p.gradient_steps {
                    self.train_step(p, rng, &mut s);
                }
            }
        }
    }

    fn predict(&self, obs: usize, deterministic: bool, rng: &mut ChaCha8Rng) -> usize {
        if !deterministic && rng.random::<f64>() < self.exploration_rate {
            return rng.random_range(0..2);
        }
        self.q_values(&self.params, obs, &mut Trace::default())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::decision::rl::{GO, STAY};
    use rand::SeedableRng;

    fn small() -> DqnParams {
        DqnParams { timesteps: 20_000, target_update_interval: 1000, learning_rate: 1e-3, ..DqnParams::default() }
    }

    #[test]
    fn learns_the_better_action_per_point() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let p = small();
        let mut agent = Dqn::new(6, &p, &mut rng);
        let outcomes = [Some(false), Some(true), Some(false), Some(true), Some(false), Some(false)];
        let env = OutcomeEnv::new(&outcomes, &[10.0; 6], &[13.2; 6]);
        agent.learn(&env, &p, &mut rng);
        let decisions: Vec<usize> = (0..6).map(|o| agent.predict(o, true, &mut rng)).collect();
        assert_eq!(decisions, [GO, STAY, GO, STAY, GO, GO]);
        // ≈ (timesteps − learning_starts) / train_freq gradient steps.
        assert_eq!(agent.updates, (20_000 - 100) / 4);
        assert_eq!(agent.n_calls, 20_000);
        assert!((agent.exploration_rate - 0.05).abs() < 1e-12);
    }

    #[test]
    fn training_is_deterministic_for_a_seed() {
        let p = DqnParams { timesteps: 2_000, ..small() };
        let env = OutcomeEnv::new(&[Some(true), Some(false)], &[10.0; 2], &[13.2; 2]);
        let run = || {
            let mut rng = ChaCha8Rng::seed_from_u64(7);
            let mut a = Dqn::new(2, &p, &mut rng);
            a.learn(&env, &p, &mut rng);
            a.params
        };
        assert_eq!(run(), run());
    }

    /// What crosses `learn` calls in continue mode, as SB3's default `learn()` called again on the
    /// model kept in memory between missions: the target-copy counter and the replay buffer persist; the step count of
    /// the call restarts, and with it the warm-up (and the ε schedule, computed from it).
    #[test]
    fn counters_buffer_and_warm_up_across_learn_calls() {
        let p = DqnParams { timesteps: 1_500, learning_starts: 100, train_freq: 4, ..small() };
        let env = OutcomeEnv::new(&[Some(true), Some(false)], &[10.0; 2], &[13.2; 2]);
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut a = Dqn::new(2, &p, &mut rng);
        a.learn(&env, &p, &mut rng);
        assert_eq!((a.n_calls, a.buffer.len(), a.updates), (1_500, 1_500, (1_500 - 100) / 4));
        a.learn(&env, &p, &mut rng);
        assert_eq!(a.n_calls, 3_000, "the target-copy counter persists across calls");
        assert_eq!(a.buffer.len(), 3_000, "the replay buffer persists across calls");
        // A warm-up that did not restart would give (3 000 − 100) / 4 = 725.
        assert_eq!(a.updates, 2 * ((1_500 - 100) / 4), "the warm-up restarts with each call");
        assert!((a.exploration_rate - p.exploration_final_eps).abs() < 1e-12);
    }

    /// The target network is copied every `target_update_interval` steps counted across calls:
    /// with 900 steps a call and an interval of 1 000, the first copy falls 100 steps into the
    /// second call; a counter reset per call would never copy.
    #[test]
    fn the_target_is_copied_on_the_counter_across_calls() {
        let p = DqnParams { timesteps: 900, learning_starts: 100, ..small() };
        let env = OutcomeEnv::new(&[Some(true), Some(false)], &[10.0; 2], &[13.2; 2]);
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let mut a = Dqn::new(2, &p, &mut rng);
        let initial = a.target.clone();
        a.learn(&env, &p, &mut rng);
        assert_eq!(a.target, initial, "no copy in the first 900 steps");
        assert_ne!(a.params, initial, "trained meanwhile");
        a.learn(&env, &p, &mut rng);
        assert_ne!(a.target, initial, "copied at step 1 000, 100 steps into the second call");
        assert_ne!(a.target, a.params, "and trained on for 800 steps since");
    }

    /// `reload` is SB3's `save` → `load` → `learn` between missions: the weights, the target
    /// network, Adam's moments and step, `_n_calls` and ε carry over; the replay buffer does not,
    /// so each mission trains on its own transitions only. Mission 1 is `continue`'s mission 1;
    /// mission 2 is `continue`'s agent after mission 1 with its buffer emptied, trained once more.
    #[test]
    fn reload_keeps_the_learner_and_drops_the_replay_buffer() {
        use crate::decision::DecisionMethod;
        use crate::decision::rl::RlMethod;
        use crate::decision::test_support::{fly, line};
        let p = DqnParams { timesteps: 1_200, target_update_interval: 1_000, learning_starts: 100, ..small() };
        let method = |mode| RlMethod::<Dqn>::new("dqn", line(3, 50.0), p.clone(), mode, 9);
        let (mut reload, mut cont) = (method(Mode::Reload), method(Mode::Continue));
        let first = [true, false, false];
        fly(&mut reload, 1, &first);
        fly(&mut cont, 1, &first);
        let (r, c) = (reload.agent().unwrap(), cont.agent().unwrap());
        assert_eq!(r.params, c.params, "the first training is the same");
        assert_eq!((r.buffer.len(), c.buffer.len()), (0, 1_200), "the buffer is not kept");
        assert_eq!((r.n_calls, r.optim.step, r.updates), (c.n_calls, c.optim.step, c.updates));

        // What reload's second training must start from: continue's agent without its buffer.
        let mut by_hand = cont.clone();
        by_hand.state.agent.as_mut().unwrap().drop_unsaved();
        let second = [false, true, false];
        for m in [&mut reload, &mut cont, &mut by_hand] {
            fly(m, 2, &second);
        }
        let (r, c, h) = (reload.agent().unwrap(), cont.agent().unwrap(), by_hand.agent().unwrap());
        assert_eq!(r.params, h.params, "reload = the kept learner trained on this mission only");
        assert_ne!(r.params, c.params, "the old transitions changed continue's training");
        assert_eq!(r.n_calls, 2_400, "the target-copy counter carries over");
        assert_ne!(r.target, r.params, "the target was copied at 1 000 and 2 000, then trained on");
        assert_eq!(r.optim.step, 2 * ((1_200 - 100) / 4), "Adam's step carries over");
        assert!((r.exploration_rate - p.exploration_final_eps).abs() < 1e-12);
        assert_eq!(r.buffer.len(), 0);
        // And it survives the state file, as a reload would.
        let mut restored = method(Mode::Reload);
        restored.load(reload.save().unwrap()).unwrap();
        assert_eq!(restored.agent().unwrap().params, r.params);
    }

    /// The gradient is clipped to `max_grad_norm` before the optimiser sees it.
    #[test]
    fn the_gradient_is_clipped_to_max_grad_norm() {
        let env = OutcomeEnv::new(&[Some(true), Some(false)], &[10.0; 2], &[13.2; 2]);
        let run = |max_grad_norm: f32| {
            let p = DqnParams { timesteps: 2_000, max_grad_norm, ..small() };
            let mut rng = ChaCha8Rng::seed_from_u64(7);
            let mut a = Dqn::new(2, &p, &mut rng);
            a.learn(&env, &p, &mut rng);
            a.params
        };
        assert_ne!(run(1e-4), run(1e6), "a small max_grad_norm changes training: the clip is applied");
        assert_eq!(run(1e6), run(1e9), "a norm never reached changes nothing");
    }
}
