//! What several integration tests share.

use staygo_agent::decision::{Decision, DecisionError, DecisionMethod, MissionBrief};

/// Decides from a script, so a test chooses every decision, and remembers what it was told.
#[allow(dead_code)]
pub struct Scripted {
    pub decisions: Vec<Decision>,
    pub feedback: Vec<(usize, Decision, bool)>,
    pub ended: bool,
}

#[allow(dead_code)]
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
    fn save(&self) -> Result<serde_json::Value, DecisionError> {
        Ok(serde_json::Value::Null)
    }
    fn load(&mut self, _: serde_json::Value) -> Result<(), DecisionError> {
        Ok(())
    }
}

/// The plan's folder under a state directory (beside the directory's lock file), if there is one.
#[allow(dead_code)]
pub fn plan_folder(state: &std::path::Path) -> Option<std::path::PathBuf> {
    std::fs::read_dir(state).ok()?.filter_map(Result::ok).map(|e| e.path()).find(|p| p.is_dir())
}
