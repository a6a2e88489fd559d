//! Stable-Baselines3's buffers: the DQN replay buffer (circular, uniform sampling) and the on-policy
//! rollout buffer with generalised advantage estimation (A2C, PPO).

use base64::Engine as _;
use base64::engine::general_purpose::STANDARD as B64;
use serde::{Deserialize, Deserializer, Serialize, Serializer};

/// The distinct observations of a minibatch, in order of first appearance. The networks are
/// functions of the observation alone, so a minibatch needs one forward and one backward pass per
/// distinct observation — with its samples' output gradients summed — not one per sample: the
/// same gradient up to the order of the additions, with ≈ 20–30 % fewer passes on the study's
/// 81 points.
#[derive(Debug, Clone, Default)]
pub struct Distinct {
    slot: Vec<u32>,
    pub obs: Vec<usize>,
}

impl Distinct {
    const NONE: u32 = u32::MAX;

    /// Forgets the last minibatch.
    pub fn clear(&mut self) {
        for &o in &self.obs {
            self.slot[o] = Self::NONE;
        }
        self.obs.clear();
    }

    /// The slot of `obs`, and whether it is new.
    pub fn insert(&mut self, obs: usize) -> (usize, bool) {
        if self.slot.len() <= obs {
            self.slot.resize(obs + 1, Self::NONE);
        }
        match self.slot[obs] {
            Self::NONE => {
                self.slot[obs] = self.obs.len() as u32;
                self.obs.push(obs);
                (self.obs.len() - 1, true)
            }
            s => (s as usize, false),
        }
    }

    pub fn len(&self) -> usize {
        self.obs.len()
    }

    pub fn is_empty(&self) -> bool {
        self.obs.is_empty()
    }
}

/// Transitions `(obs, action, reward, next_obs, done)`, overwritten oldest first once full.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ReplayBuffer {
    pub capacity: usize,
    obs: Vec<u16>,
    next_obs: Vec<u16>,
    actions: Vec<u8>,
    rewards: Vec<f32>,
    dones: Vec<bool>,
    pos: usize,
}

impl ReplayBuffer {
    pub fn new(capacity: usize) -> ReplayBuffer {
        ReplayBuffer { capacity, ..Default::default() }
    }

    pub fn len(&self) -> usize {
        self.obs.len()
    }

    pub fn is_empty(&self) -> bool {
        self.obs.is_empty()
    }

    pub fn add(&mut self, obs: usize, action: usize, reward: f32, next_obs: usize, done: bool) {
        let (o, n, a) = (obs as u16, next_obs as u16, action as u8);
        if self.obs.len() < self.capacity {
            self.obs.push(o);
            self.next_obs.push(n);
            self.actions.push(a);
            self.rewards.push(reward);
            self.dones.push(done);
        } else {
            let i = self.pos;
            (self.obs[i], self.next_obs[i], self.actions[i], self.rewards[i], self.dones[i]) = (o, n, a, reward, done);
        }
        self.pos = (self.pos + 1) % self.capacity.max(1);
    }

    /// Transition `i`: `(obs, action, reward, next_obs, done)`.
    pub fn get(&self, i: usize) -> (usize, usize, f32, usize, bool) {
        (
            usize::from(self.obs[i]),
            usize::from(self.actions[i]),
            self.rewards[i],
            usize::from(self.next_obs[i]),
            self.dones[i],
        )
    }
}

/// The replay buffer on disk: base64 of little-endian arrays (a million transitions in JSON numbers
/// would be tens of megabytes).
#[derive(Serialize, Deserialize)]
struct ReplayOnDisk {
    capacity: usize,
    pos: usize,
    obs: String,
    next_obs: String,
    actions: String,
    rewards: String,
    dones: String,
}

impl Serialize for ReplayBuffer {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        let u16s = |v: &[u16]| B64.encode(v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>());
        ReplayOnDisk {
            capacity: self.capacity,
            pos: self.pos,
            obs: u16s(&self.obs),
            next_obs: u16s(&self.next_obs),
            actions: B64.encode(&self.actions),
            rewards: B64.encode(self.rewards.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>()),
            dones: B64.encode(self.dones.iter().map(|&d| u8::from(d)).collect::<Vec<u8>>()),
        }
        .serialize(s)
    }
}

impl<'de> Deserialize<'de> for ReplayBuffer {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        use serde::de::Error;
        let disk = ReplayOnDisk::deserialize(d)?;
        let bytes = |s: &str| B64.decode(s).map_err(D::Error::custom);
        let obs: Vec<u16> = bytes(&disk.obs)?.chunks_exact(2).map(|c| u16::from_le_bytes([c[0], c[1]])).collect();
        let next_obs: Vec<u16> =
            bytes(&disk.next_obs)?.chunks_exact(2).map(|c| u16::from_le_bytes([c[0], c[1]])).collect();
        let actions = bytes(&disk.actions)?;
        let rewards: Vec<f32> =
            bytes(&disk.rewards)?.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
        let dones: Vec<bool> = bytes(&disk.dones)?.into_iter().map(|b| b != 0).collect();
        let n = obs.len();
        if [next_obs.len(), actions.len(), rewards.len(), dones.len()].iter().any(|&l| l != n)
            || n > disk.capacity
            || (disk.capacity > 0 && disk.pos >= disk.capacity)
        {
            return Err(D::Error::custom("replay buffer arrays of different lengths"));
        }
        Ok(ReplayBuffer { capacity: disk.capacity, obs, next_obs, actions, rewards, dones, pos: disk.pos })
    }
}

/// One on-policy rollout, with its returns and advantages once computed.
#[derive(Debug, Clone, Default)]
pub struct Rollout {
    pub obs: Vec<usize>,
    pub actions: Vec<usize>,
    pub rewards: Vec<f32>,
    pub episode_starts: Vec<bool>,
    pub values: Vec<f32>,
    pub log_probs: Vec<f32>,
    pub advantages: Vec<f32>,
    pub returns: Vec<f32>,
}

impl Rollout {
    pub fn push(&mut self, obs: usize, action: usize, reward: f32, episode_start: bool, value: f32, log_prob: f32) {
        self.obs.push(obs);
        self.actions.push(action);
        self.rewards.push(reward);
        self.episode_starts.push(episode_start);
        self.values.push(value);
        self.log_probs.push(log_prob);
    }

    pub fn len(&self) -> usize {
        self.obs.len()
    }

    pub fn is_empty(&self) -> bool {
        self.obs.is_empty()
    }

    /// GAE(λ) as SB3's `compute_returns_and_advantage`: `last_value` is the value of the state after
    /// the last step, `done` whether that step ended an episode (then it is not bootstrapped).
    pub fn compute_returns_and_advantage(&mut self, last_value: f32, done: bool, gamma: f32, lambda: f32) {
        let n = self.len();
        self.advantages = vec![0.0; n];
        let mut gae = 0.0f32;
        for step in (0..n).rev() {
            let (next_non_terminal, next_value) = if step == n - 1 {
                (if done { 0.0 } else { 1.0 }, last_value)
            } else {
                (if self.episode_starts[step + 1] { 0.0 } else { 1.0 }, self.values[step + 1])
            };
            let delta = self.rewards[step] + gamma * next_value * next_non_terminal - self.values[step];
            gae = delta + gamma * lambda * next_non_terminal * gae;
            self.advantages[step] = gae;
        }
        self.returns = self.advantages.iter().zip(&self.values).map(|(a, v)| a + v).collect();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn distinct_observations_get_slots_in_order_of_first_appearance() {
        let mut d = Distinct::default();
        let slots: Vec<(usize, bool)> = [5, 2, 5, 9, 2].iter().map(|&o| d.insert(o)).collect();
        assert_eq!(slots, [(0, true), (1, true), (0, false), (2, true), (1, false)]);
        assert_eq!(d.obs, [5, 2, 9]);
        d.clear();
        assert!(d.is_empty());
        assert_eq!(d.insert(9), (0, true));
        assert_eq!(d.insert(5), (1, true));
    }

    #[test]
    fn replay_buffer_wraps_and_round_trips() {
        let mut b = ReplayBuffer::new(3);
        for i in 0..5 {
            b.add(i, i % 2, i as f32 * 0.5, i + 1, i == 4);
        }
        assert_eq!(b.len(), 3);
        assert_eq!(b.get(0), (3, 1, 1.5, 4, false));
        assert_eq!(b.get(1), (4, 0, 2.0, 5, true));
        let text = serde_json::to_string(&b).unwrap();
        let back: ReplayBuffer = serde_json::from_str(&text).unwrap();
        assert_eq!(back, b);
        let broken = text.replace("\"pos\":2", "\"pos\":7");
        assert!(serde_json::from_str::<ReplayBuffer>(&broken).is_err());
    }

    #[test]
    fn gae_by_hand() {
        // Two steps, the second ends the episode: no bootstrap.
        let mut r = Rollout::default();
        r.push(0, 0, 1.0, true, 0.5, 0.0);
        r.push(1, 1, 2.0, false, 1.0, 0.0);
        r.compute_returns_and_advantage(9.0, true, 0.9, 0.5);
        // step 1: delta = 2 − 1 = 1 → A = 1; step 0: delta = 1 + 0.9·1 − 0.5 = 1.4, A = 1.4 + 0.45·1
        assert!((r.advantages[1] - 1.0).abs() < 1e-6);
        assert!((r.advantages[0] - 1.85).abs() < 1e-6);
        assert!((r.returns[0] - 2.35).abs() < 1e-6);
        // Not done: the last value is bootstrapped.
        r.compute_returns_and_advantage(9.0, false, 0.9, 0.5);
        assert!((r.advantages[1] - (2.0 + 8.1 - 1.0)).abs() < 1e-5);
    }
}
