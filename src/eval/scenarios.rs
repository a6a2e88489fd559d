//! Event-probability scenarios (docs/results.md#scenarios): one probability map per mission.
//!
//! The study's patterns are a documented reconstruction (the published figures' exact states are
//! not available). Probabilities are computed in whole steps of 0.05 (integers of 1/20) so that no
//! floating-point drift moves a point across the decision threshold (`p* ≈ 0.431` on the study's
//! grid, between 0.40 and 0.45). "Rings" are the Chebyshev distance, in grid steps, from the centre
//! point (0..4 on the 9×9 grid).
//!
//! - **A** (gradual): from StateL = 0.2 everywhere, probabilities rise from the centre outwards to
//!   StateH = 0.8, then fall back starting from the periphery. State `k` of a 20-transition cycle:
//!   rise `k = 0..10`: `p(r) = clamp(0.2 + 0.1·(k − r))`; fall `k = 10..20`:
//!   `p(r) = clamp(0.8 − 0.1·((k − 10) − (4 − r)))`, clamped to [0.2, 0.8]. Two cycles: 41 missions.
//! - **B** (abrupt rise): ring `r` jumps 0.2 → 0.8 at `k = r + 1` (`k = 1..5`), then falls gradually
//!   from the centre: `k = 5..15`: `p(r) = clamp(0.8 − 0.1·((k − 5) − r))`. 15 transitions a cycle,
//!   four cycles: 61 missions.
//! - **Slow** rates split every transition in two by inserting the midpoint state: A slow has 81
//!   missions, B slow 121 (B's jumps gain a 0.5 midpoint).
//!
//! Beyond the study: `random-walk` (each point's probability takes a ±0.05 step or stays, per
//! mission, bounded to [0.05, 0.95], seeded), `global-shift` (0.2 everywhere, then suddenly 0.8
//! everywhere, then 0.2 again, 20 missions each), and `stationary-low` / `stationary-high` (0.2 or
//! 0.8 everywhere, 30 missions: what every learner should get right).

use std::path::Path;

use rand::rngs::ChaCha8Rng;
use rand::{RngExt, SeedableRng};
use serde::{Deserialize, Serialize};

use crate::check::{FieldError, Validate};
use crate::geo::Enu;

/// Probabilities in units of 0.05.
type Twentieths = u8;
const STATE_L: i32 = 4;
const STATE_H: i32 = 16;

/// A named sequence of probability maps, one per mission, one probability per point.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scenario {
    pub name: String,
    #[serde(default)]
    pub description: String,
    /// `missions[k][i]`: event probability of point `i` in mission `k + 1`.
    pub missions: Vec<Vec<f64>>,
}

/// The built-in scenario names, the study's four first.
pub const STUDY: &[&str] = &["A-fast", "A-slow", "B-fast", "B-slow"];
pub const EXTRA: &[&str] = &["random-walk", "global-shift", "stationary-low", "stationary-high"];

/// Each point's ring: Chebyshev distance from the centre point, in grid steps (the shortest
/// distance between two points).
pub fn rings(positions: &[Enu]) -> Vec<u32> {
    if positions.is_empty() {
        return Vec::new();
    }
    let n = positions.len() as f64;
    let (ce, cn) = positions.iter().fold((0.0, 0.0), |(e, no), p| (e + p.east / n, no + p.north / n));
    let centre = positions
        .iter()
        .min_by(|a, b| {
            let da = (a.east - ce).hypot(a.north - cn);
            let db = (b.east - ce).hypot(b.north - cn);
            da.total_cmp(&db)
        })
        .copied()
        .unwrap_or_default();
    let step = positions
        .iter()
        .enumerate()
        .flat_map(|(i, a)| positions[i + 1..].iter().map(move |b| a.horizontal_distance(*b)))
        .filter(|d| *d > 1e-6)
        .fold(f64::INFINITY, f64::min);
    let step = if step.is_finite() { step } else { 1.0 };
    positions
        .iter()
        .map(|p| ((p.east - centre.east).abs().max((p.north - centre.north).abs()) / step).round() as u32)
        .collect()
}

fn clamp(u: i32) -> Twentieths {
    u.clamp(STATE_L, STATE_H) as Twentieths
}

/// Pattern A at the fast rate, state `k` (0..=20) of a cycle, ring `r`.
fn pattern_a(k: i32, r: i32) -> Twentieths {
    if k <= 10 { clamp(STATE_L + 2 * (k - r)) } else { clamp(STATE_H - 2 * ((k - 10) - (4 - r))) }
}

/// Pattern B at the fast rate, state `k` (0..=15) of a cycle, ring `r`.
fn pattern_b(k: i32, r: i32) -> Twentieths {
    if k <= 5 {
        if k > r { STATE_H as Twentieths } else { STATE_L as Twentieths }
    } else {
        clamp(STATE_H - 2 * ((k - 5) - r))
    }
}

/// `cycles` cycles of `len` transitions: `len · cycles + 1` states, starting and ending at StateL.
fn cycle_states(rings: &[u32], len: i32, cycles: i32, state: fn(i32, i32) -> Twentieths) -> Vec<Vec<Twentieths>> {
    (0..=len * cycles)
        .map(|m| {
            let k = if m > 0 && m % len == 0 { len } else { m % len };
            rings.iter().map(|&r| state(k, r as i32)).collect()
        })
        .collect()
}

/// The slow rate: the midpoint inserted between every two consecutive states.
fn slow(fast: &[Vec<Twentieths>]) -> Vec<Vec<Twentieths>> {
    let mut out = Vec::with_capacity(2 * fast.len());
    for pair in fast.windows(2) {
        out.push(pair[0].clone());
        out.push(pair[0].iter().zip(&pair[1]).map(|(&a, &b)| (a + b) / 2).collect());
    }
    out.extend(fast.last().cloned());
    out
}

fn to_probabilities(states: Vec<Vec<Twentieths>>) -> Vec<Vec<f64>> {
    states.into_iter().map(|s| s.into_iter().map(|u| f64::from(u) / 20.0).collect()).collect()
}

/// A built-in scenario for points in `rings`; `seed` drives the random ones.
pub fn builtin(name: &str, rings: &[u32], seed: u64) -> Option<Scenario> {
    let n = rings.len();
    let (description, missions) = match name {
        "A-fast" => ("pattern A (gradual), fast rate", to_probabilities(cycle_states(rings, 20, 2, pattern_a))),
        "A-slow" => ("pattern A (gradual), slow rate", to_probabilities(slow(&cycle_states(rings, 20, 2, pattern_a)))),
        "B-fast" => ("pattern B (abrupt rise), fast rate", to_probabilities(cycle_states(rings, 15, 4, pattern_b))),
        "B-slow" => {
            ("pattern B (abrupt rise), slow rate", to_probabilities(slow(&cycle_states(rings, 15, 4, pattern_b))))
        }
        "random-walk" => {
            let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5eed_0000_0000_0001);
            let mut u: Vec<i32> = vec![STATE_L; n];
            let mut states = Vec::with_capacity(61);
            for _ in 0..61 {
                states.push(u.iter().map(|&x| x as Twentieths).collect());
                for x in &mut u {
                    let step = rng.random_range(-1..=1);
                    *x = (*x + step).clamp(1, 19);
                }
            }
            ("each point a bounded random walk in steps of 0.05", to_probabilities(states))
        }
        "global-shift" => {
            let phase = |u: i32| vec![vec![u as Twentieths; n]; 20];
            let states = [phase(STATE_L), phase(STATE_H), phase(STATE_L)].concat();
            ("0.2 everywhere, then suddenly 0.8 everywhere, then 0.2 again", to_probabilities(states))
        }
        "stationary-low" => ("0.2 everywhere", to_probabilities(vec![vec![STATE_L as Twentieths; n]; 30])),
        "stationary-high" => ("0.8 everywhere", to_probabilities(vec![vec![STATE_H as Twentieths; n]; 30])),
        _ => return None,
    };
    Some(Scenario { name: name.to_string(), description: description.to_string(), missions })
}

/// A scenario file that cannot be used.
#[derive(Debug, thiserror::Error)]
#[error("{file}: {problem}")]
pub struct ScenarioError {
    pub file: std::path::PathBuf,
    pub problem: String,
}

impl Scenario {
    /// Reads a scenario file (JSON, the shape [`Scenario::to_json`] writes) for `points` points.
    pub fn load(path: &Path, points: usize) -> Result<Scenario, ScenarioError> {
        let fail = |problem: String| ScenarioError { file: path.into(), problem };
        let text =
            crate::files::read_text(path, crate::files::limit::TRACE).map_err(|e| fail(format!("cannot read: {e}")))?;
        let mut de = serde_json::Deserializer::from_str(&text);
        let s: Scenario = serde_path_to_error::deserialize(&mut de).map_err(|e| {
            fail(format!(
                "{}{}",
                crate::field_prefix(&crate::field_path(e.path())),
                crate::one_line(&e.inner().to_string())
            ))
        })?;
        s.validate_in(points).map_err(|e| fail(e.to_string()))?;
        Ok(s)
    }

    pub fn to_json(&self) -> String {
        let rows: Vec<String> = self
            .missions
            .iter()
            .map(|m| format!("    [{}]", m.iter().map(|p| format!("{p}")).collect::<Vec<_>>().join(", ")))
            .collect();
        format!(
            "{{\n  \"name\": {},\n  \"description\": {},\n  \"missions\": [\n{}\n  ]\n}}\n",
            serde_json::Value::from(self.name.as_str()),
            serde_json::Value::from(self.description.as_str()),
            rows.join(",\n")
        )
    }
}

/// A folder name, and one probability in 0..=1 per point (the context) for every mission.
impl Validate for Scenario {
    type Context = usize;

    fn validate_in(&self, points: usize) -> Result<(), FieldError> {
        if self.name.is_empty() || self.name.contains(['/', '\\']) || self.name.starts_with('.') {
            return Err(FieldError::new("name", format!("{:?} cannot name a folder", self.name)));
        }
        if self.missions.is_empty() {
            return Err(FieldError::new("missions", "at least one mission"));
        }
        for (k, m) in self.missions.iter().enumerate() {
            let in_mission = |e: FieldError| e.at_index(k).within("missions");
            if m.len() != points {
                return Err(in_mission(FieldError::here(format!("{} probabilities for {points} points", m.len()))));
            }
            if let Some((i, p)) = m.iter().enumerate().find(|(_, p)| !(0.0..=1.0).contains(*p)) {
                return Err(in_mission(FieldError::here(format!("{p} is not a probability (0..=1)")).at_index(i)));
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The study's 9×9 grid's rings, in boustrophedon order.
    fn grid_rings() -> Vec<u32> {
        let mut pos = Vec::new();
        for row in 0..9 {
            for k in 0..9 {
                let col = if row % 2 == 0 { k } else { 8 - k };
                pos.push(Enu::new(col as f64 * 50.0, row as f64 * 50.0 + 50.0, 20.0));
            }
        }
        rings(&pos)
    }

    fn p(s: &Scenario, mission: usize, ring: u32) -> f64 {
        let rings = grid_rings();
        let i = rings.iter().position(|&r| r == ring).unwrap();
        s.missions[mission][i]
    }

    #[test]
    fn rings_of_the_grid() {
        let r = grid_rings();
        assert_eq!(r[40], 0);
        assert_eq!(r[0], 4);
        assert_eq!((0..=4).map(|k| r.iter().filter(|&&x| x == k).count()).collect::<Vec<_>>(), [1, 8, 16, 24, 32]);
    }

    #[test]
    fn pattern_a_fast_spot_checks() {
        let s = builtin("A-fast", &grid_rings(), 1).unwrap();
        assert_eq!(s.missions.len(), 41);
        assert!(s.missions[0].iter().all(|&x| x == 0.2) && s.missions[40].iter().all(|&x| x == 0.2));
        // k = 3: centre 0.5, ring 2 0.3, ring 4 0.2.
        assert_eq!((p(&s, 3, 0), p(&s, 3, 2), p(&s, 3, 4)), (0.5, 0.3, 0.2));
        // k = 10: everything at StateH.
        assert!(s.missions[10].iter().all(|&x| x == 0.8));
        // k = 13: fall from the periphery: ring 4 0.5, ring 1 0.8.
        assert_eq!((p(&s, 13, 4), p(&s, 13, 1)), (0.5, 0.8));
        // Second cycle repeats the first.
        assert_eq!(s.missions[23], s.missions[3]);
    }

    #[test]
    fn pattern_b_fast_spot_checks() {
        let s = builtin("B-fast", &grid_rings(), 1).unwrap();
        assert_eq!(s.missions.len(), 61);
        // k = 1: only the centre jumped; k = 3: rings 0..2.
        assert_eq!((p(&s, 1, 0), p(&s, 1, 1)), (0.8, 0.2));
        assert_eq!((p(&s, 3, 2), p(&s, 3, 3)), (0.8, 0.2));
        // k = 8: the centre falls first: ring 0 0.5, ring 3 0.8.
        assert_eq!((p(&s, 8, 0), p(&s, 8, 3)), (0.5, 0.8));
        assert!(s.missions[15].iter().all(|&x| x == 0.2));
        assert_eq!(s.missions[16], s.missions[1]);
    }

    #[test]
    fn slow_rates_insert_midpoints() {
        let fast = builtin("A-fast", &grid_rings(), 1).unwrap();
        let slow_a = builtin("A-slow", &grid_rings(), 1).unwrap();
        assert_eq!(slow_a.missions.len(), 81);
        assert_eq!(slow_a.missions[6], fast.missions[3]);
        assert_eq!(p(&slow_a, 7, 0), 0.55);
        let slow_b = builtin("B-slow", &grid_rings(), 1).unwrap();
        assert_eq!(slow_b.missions.len(), 121);
        // The centre's jump gains a 0.5 midpoint.
        assert_eq!((p(&slow_b, 0, 0), p(&slow_b, 1, 0), p(&slow_b, 2, 0)), (0.2, 0.5, 0.8));
    }

    #[test]
    fn probabilities_are_whole_twentieths() {
        for name in STUDY.iter().chain(EXTRA) {
            let s = builtin(name, &grid_rings(), 7).unwrap();
            for m in &s.missions {
                for &x in m {
                    assert!(((x * 20.0).round() - x * 20.0).abs() < 1e-12, "{name}: {x}");
                    assert!((0.0..=1.0).contains(&x));
                }
            }
        }
    }

    #[test]
    fn a_scenario_file_round_trips() {
        let s = builtin("random-walk", &grid_rings(), 3).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("s.json");
        std::fs::write(&path, s.to_json()).unwrap();
        assert_eq!(Scenario::load(&path, 81).unwrap(), s);
        let err = Scenario::load(&path, 80).unwrap_err().to_string();
        assert!(err.contains("missions[0]: 81 probabilities for 80 points"), "{err}");
    }
}
