//! Stable-Baselines3's buffers: the DQN replay buffer (circular, uniform sampling) and the on-policy
//! rollout buffer with generalised advantage estimation (A2C, PPO).

use base64::Engine as _;
use base64::engine::general_purpose::STANDARD as B64;
use serde::{Deserialize, Deserializer, Serialize, Serializer};
use std::collections::VecDeque;

use crate::check::FieldError;
use crate::decision::rl::OutcomeEnv;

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
///
/// Stored compactly: the walk is fixed (point `i` leads to `i + 1`; the last point ends the
/// episode) and the reward is a function of the mission's outcomes, the point and the action. So a
/// transition is its observation and action in two bytes, and the buffer keeps the reward table of
/// every mission whose transitions it still holds. A full buffer of a million transitions is 2 MB,
/// not 10: the daemon stays well inside docs/results.md#memory-and-cpu's 20 MB, and its state file is small enough to
/// rewrite after every mission.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ReplayBuffer {
    pub capacity: usize,
    /// `obs << 1 | action` per slot.
    steps: Vec<u16>,
    pos: usize,
    /// Transitions ever added.
    added: u64,
    /// The reward tables of the missions still in the buffer, oldest first.
    tables: VecDeque<RewardTable>,
}

/// The rewards of one mission's environment, for the transitions from number `first` on.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct RewardTable {
    first: u64,
    rewards: Vec<[f32; 2]>,
}

/// The most points a transition can name (`obs` takes 15 bits).
pub const MAX_OBS: usize = 1 << 15;

impl ReplayBuffer {
    pub fn new(capacity: usize) -> ReplayBuffer {
        ReplayBuffer { capacity, ..Default::default() }
    }

    pub fn len(&self) -> usize {
        self.steps.len()
    }

    pub fn is_empty(&self) -> bool {
        self.steps.is_empty()
    }

    /// The transitions added from now on come from `env` (one call per training run).
    pub fn begin(&mut self, env: &OutcomeEnv) {
        let rewards = env.rewards().to_vec();
        match self.tables.back_mut() {
            // Nothing added from the previous table: replace it.
            Some(t) if t.first == self.added => t.rewards = rewards,
            _ => self.tables.push_back(RewardTable { first: self.added, rewards }),
        }
        // Drop the tables every transition of which has been overwritten.
        let oldest = self.added - self.steps.len() as u64;
        while self.tables.len() > 1 && self.tables[1].first <= oldest {
            self.tables.pop_front();
        }
    }

    /// Adds a transition from `obs` with `action`, of the environment given to [`Self::begin`].
    pub fn add(&mut self, obs: usize, action: usize) {
        debug_assert!(obs < MAX_OBS && action < 2 && !self.tables.is_empty());
        let step = ((obs as u16) << 1) | (action as u16 & 1);
        if self.steps.len() < self.capacity {
            self.steps.push(step);
        } else if self.capacity > 0 {
            self.steps[self.pos] = step;
        }
        self.pos = (self.pos + 1) % self.capacity.max(1);
        self.added += 1;
    }

    /// The reward table of the transition in slot `i`: slots fill in order, then wrap at `pos`.
    /// Whether every mission the buffer holds has `n_obs` points: a buffer from another plan would
    /// index past the networks' inputs.
    pub fn fits(&self, n_obs: usize) -> Result<(), FieldError> {
        match self.tables.iter().find(|t| t.rewards.len() != n_obs) {
            Some(t) => Err(FieldError::new(
                "replay buffer",
                format!("a mission of {} points, the plan has {n_obs}", t.rewards.len()),
            )),
            None => Ok(()),
        }
    }

    fn table_of(&self, i: usize) -> Option<&RewardTable> {
        let (len, cap) = (self.steps.len() as u64, self.capacity as u64);
        let number =
            if self.added <= cap { i as u64 } else { self.added - len + (i as u64 + cap - self.pos as u64) % cap };
        self.tables.partition_point(|t| t.first <= number).checked_sub(1).map(|k| &self.tables[k])
    }

    /// Transition `i`: `(obs, action, reward, next_obs, done)`.
    pub fn get(&self, i: usize) -> (usize, usize, f32, usize, bool) {
        let t = self.table_of(i).expect("every stored transition has its mission's table");
        let step = self.steps[i];
        let (obs, action) = (usize::from(step >> 1), usize::from(step & 1));
        let done = obs + 1 >= t.rewards.len();
        (obs, action, t.rewards[obs][action], if done { 0 } else { obs + 1 }, done)
    }
}

/// The replay buffer on disk: the steps as base64 of little-endian `u16`s, and the reward tables.
#[derive(Serialize, Deserialize)]
struct ReplayOnDisk {
    capacity: usize,
    pos: usize,
    added: u64,
    steps: String,
    tables: VecDeque<RewardTable>,
}

impl Serialize for ReplayBuffer {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        ReplayOnDisk {
            capacity: self.capacity,
            pos: self.pos,
            added: self.added,
            steps: B64.encode(self.steps.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>()),
            tables: self.tables.clone(),
        }
        .serialize(s)
    }
}

impl<'de> Deserialize<'de> for ReplayBuffer {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        use serde::de::Error;
        let disk = ReplayOnDisk::deserialize(d)?;
        let bytes = B64.decode(&disk.steps).map_err(D::Error::custom)?;
        if bytes.len() % 2 != 0 {
            return Err(D::Error::custom("replay buffer steps: odd number of bytes"));
        }
        let steps: Vec<u16> = bytes.chunks_exact(2).map(|c| u16::from_le_bytes([c[0], c[1]])).collect();
        let (n, cap) = (steps.len(), disk.capacity);
        let wrapped = disk.added > cap as u64;
        let consistent = n <= cap
            && (cap == 0 || disk.pos < cap)
            && if wrapped { n == cap } else { disk.added == n as u64 && disk.pos == n % cap.max(1) }
            && (n == 0 || !disk.tables.is_empty())
            && disk.tables.iter().all(|t| t.first <= disk.added && !t.rewards.is_empty())
            && disk.tables.iter().zip(disk.tables.iter().skip(1)).all(|(a, b)| a.first <= b.first);
        if !consistent {
            return Err(D::Error::custom("replay buffer: positions and lengths do not fit together"));
        }
        let buffer = ReplayBuffer { capacity: cap, steps, pos: disk.pos, added: disk.added, tables: disk.tables };
        // Every step must name a point of its mission's table, and every reward must be a number.
        for i in 0..n {
            if buffer.table_of(i).is_none_or(|t| usize::from(buffer.steps[i] >> 1) >= t.rewards.len()) {
                return Err(D::Error::custom("replay buffer: a step names no point of its mission"));
            }
        }
        if buffer.tables.iter().flat_map(|t| t.rewards.iter().flatten()).any(|r| !r.is_finite()) {
            return Err(D::Error::custom("replay buffer: a reward is not a finite number"));
        }
        Ok(buffer)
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
        // Three points; mission 1 (no events) adds 4 transitions, mission 2 (an event at point 1)
        // adds 2 more; capacity 5: the oldest is overwritten.
        let m1 = OutcomeEnv::new(&[Some(false); 3], &[10.0; 3], &[13.2; 3]);
        let m2 = OutcomeEnv::new(&[Some(false), Some(true), None], &[10.0; 3], &[13.2; 3]);
        let mut b = ReplayBuffer::new(5);
        b.begin(&m1);
        for (obs, action) in [(0, 0), (1, 1), (2, 0), (0, 1)] {
            b.add(obs, action);
        }
        assert_eq!(b.get(1), (1, 1, 10.0, 2, false));
        assert_eq!(b.get(2), (2, 0, -10.0, 0, true), "the last point ends the episode");
        b.begin(&m2);
        b.add(1, 1);
        b.add(1, 0);
        assert_eq!(b.len(), 5);
        assert_eq!(b.get(0), (1, 0, 13.2, 2, false), "slot 0 now holds mission 2's second step");
        assert_eq!(b.get(4), (1, 1, -13.2, 2, false));
        assert_eq!(b.get(3), (0, 1, 10.0, 1, false), "still mission 1's");
        assert_eq!(b.get(1), (1, 1, 10.0, 2, false));
        let text = serde_json::to_string(&b).unwrap();
        let back: ReplayBuffer = serde_json::from_str(&text).unwrap();
        assert_eq!(back, b);
        // Once mission 1's transitions are all overwritten, its table goes.
        for _ in 0..4 {
            b.add(2, 1);
        }
        b.begin(&m1);
        assert_eq!(b.tables.len(), 2);
        assert_eq!(b.get(b.pos), (1, 0, 13.2, 2, false), "the oldest left: mission 2's second step");
        for broken in [text.replace("\"pos\":1", "\"pos\":7"), text.replace("\"added\":6", "\"added\":3")] {
            assert!(serde_json::from_str::<ReplayBuffer>(&broken).is_err(), "{broken}");
        }
    }

    #[test]
    fn a_full_buffer_of_a_million_transitions_is_two_megabytes() {
        let env = OutcomeEnv::new(&[Some(true); 81], &[10.0; 81], &[13.2; 81]);
        let mut b = ReplayBuffer::new(1_000_000);
        for mission in 0..11 {
            b.begin(&env);
            for k in 0..100_000 {
                b.add((k + mission) % 81, k % 2);
            }
        }
        assert_eq!(b.len(), 1_000_000);
        assert!(b.steps.capacity() * 2 <= 2_100_000, "{}", b.steps.capacity());
        assert!(b.tables.len() <= 11, "{}", b.tables.len());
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
