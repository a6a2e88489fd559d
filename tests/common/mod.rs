//! What several integration tests share.

use staygo_agent::decision::{Decision, DecisionError, DecisionMethod, MissionBrief};

/// Decides from a script, so a test chooses every decision, and remembers what it was told.
pub struct Scripted {
    pub decisions: Vec<Decision>,
    pub feedback: Vec<(usize, Decision, bool)>,
    pub ended: bool,
}

impl Scripted {
    pub fn new(decisions: Vec<Decision>) -> Self {
        Scripted { decisions, feedback: Vec::new(), ended: false }
    }
}

impl DecisionMethod for Scripted {
    fn name(&self) -> &'static str {
        "scripted"
    }
    fn mission_begin(&mut self, _: &MissionBrief<'_>) -> Result<(), DecisionError> {
        Ok(())
    }
    fn decide(&mut self, point: usize, _: f64) -> Decision {
        self.decisions[point]
    }
    fn feedback(&mut self, point: usize, d: Decision, e: bool) {
        self.feedback.push((point, d, e));
    }
    fn mission_end(&mut self) {
        self.ended = true;
    }
    fn save(&self) -> serde_json::Value {
        serde_json::Value::Null
    }
    fn load(&mut self, _: serde_json::Value) -> Result<(), DecisionError> {
        Ok(())
    }
}
