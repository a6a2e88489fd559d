//! `knowledgeable` (docs/methods.md#knowledgeable): the idealised reference. It is told each point's true current event
//! probability `p` (simulation only) and applies docs/methods.md#the-decision-rule's inequality: stay iff
//! `p · retT ≥ (1 − p) · procT` (ties stay). It is not an oracle: it still loses when the coin falls
//! the other way.

use serde::{Deserialize, Serialize};

use crate::decision::go_slow::{SlowSpeed, best_of_three};
use crate::decision::{
    Decision, DecisionError, DecisionMethod, Geometry, MissionBrief, check_points, load_versioned, save_versioned,
};
use crate::payload::sim::Truth;

const VERSION: u32 = 1;

/// Decides from the true probabilities of the current mission.
pub struct Knowledgeable {
    geometry: Geometry,
    /// This mission's probabilities, from `truth` at its start.
    p: Vec<f64>,
    /// Slower speeds to choose from (`knowledgeable-slow`); empty for the two-way reference.
    slow_speeds: Vec<SlowSpeed>,
    /// The simulation's truth, handed over by whoever built the reference (the simulator, the
    /// evaluation): the seams a real drone flies through know nothing of it.
    truth: Truth,
}

#[derive(Serialize, Deserialize)]
struct State {
    p: Vec<f64>,
}

/// docs/methods.md#the-decision-rule: stay iff `p · retT ≥ (1 − p) · procT`.
pub fn decide_with(p: f64, proc_t: f64, ret_t: f64) -> Decision {
    if p * ret_t >= (1.0 - p) * proc_t { Decision::Stay } else { Decision::Go }
}

impl Knowledgeable {
    pub fn new(geometry: Geometry, truth: Truth) -> Self {
        let p = vec![1.0; geometry.len()];
        Knowledgeable { geometry, p, slow_speeds: Vec::new(), truth }
    }

    /// The three-way `knowledgeable-slow`: the cheapest of stay, go and a slow go at one of `speeds`
    /// in expectation (see [`crate::decision::go_slow`]).
    pub fn with_slow_speeds(mut self, speeds: Vec<SlowSpeed>) -> Self {
        self.slow_speeds = speeds;
        self
    }
}

impl DecisionMethod for Knowledgeable {
    fn name(&self) -> &'static str {
        if self.slow_speeds.is_empty() { "knowledgeable" } else { "knowledgeable-slow" }
    }

    fn mission_begin(&mut self, brief: &MissionBrief) -> Result<(), DecisionError> {
        self.geometry.begin(brief);
        let p = (self.truth)(brief.mission).ok_or(DecisionError::NeedsTruth(self.name()))?;
        check_points("the probability map", p.len(), self.geometry.len())?;
        self.p = p;
        Ok(())
    }

    fn decide(&mut self, point: usize, proc_t: f64) -> Decision {
        if self.slow_speeds.is_empty() {
            decide_with(self.p[point], proc_t, self.geometry.ret_t(point, proc_t))
        } else {
            best_of_three(&self.geometry, point, self.p[point], proc_t, &self.slow_speeds)
        }
    }

    fn feedback(&mut self, _point: usize, _decision: Decision, _event: bool) {}

    fn mission_end(&mut self) {}

    fn save(&self) -> Result<serde_json::Value, DecisionError> {
        save_versioned(VERSION, &State { p: self.p.clone() })
    }

    fn load(&mut self, state: serde_json::Value) -> Result<(), DecisionError> {
        let s: State = load_versioned(VERSION, state)?;
        check_points("knowledgeable state", s.p.len(), self.geometry.len())?;
        if s.p.iter().any(|p| !(0.0..=1.0).contains(p)) {
            return Err(DecisionError::Incompatible("knowledgeable state: p must be probabilities".into()));
        }
        self.p = s.p;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::decision::test_support::line;

    #[test]
    fn threshold_is_proc_t_over_proc_t_plus_ret_t() {
        // 50 m legs, procT 10 s: retT = 13.2 s, p* = 10 / 23.2 = 0.431
        assert_eq!(decide_with(0.43, 10.0, 13.2), Decision::Go);
        assert_eq!(decide_with(0.44, 10.0, 13.2), Decision::Stay);
        assert_eq!(decide_with(0.2, 10.0, 13.2), Decision::Go);
        assert_eq!(decide_with(0.8, 10.0, 13.2), Decision::Stay);
        // A tie stays: p = 0.5, retT = procT.
        assert_eq!(decide_with(0.5, 10.0, 10.0), Decision::Stay);
    }

    #[test]
    fn uses_this_missions_probabilities() {
        let truth: Truth = std::sync::Arc::new(|k| match k {
            1 => Some(vec![0.2, 0.8]),
            2 => Some(vec![0.1]),
            _ => None,
        });
        let mut m = Knowledgeable::new(line(2, 50.0), truth);
        m.mission_begin(&MissionBrief::new(1)).unwrap();
        assert_eq!([m.decide(0, 10.0), m.decide(1, 10.0)], [Decision::Go, Decision::Stay]);
        assert!(m.mission_begin(&MissionBrief::new(2)).is_err(), "a map of the wrong size");
        assert_eq!(m.mission_begin(&MissionBrief::new(3)), Err(DecisionError::NeedsTruth("knowledgeable")));
    }
}
