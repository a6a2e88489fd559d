//! The static references `stay` and `go` (docs/methods.md#stay-go-and-go-slow): the same decision everywhere, always.

use serde::{Deserialize, Serialize};

use crate::decision::{Decision, DecisionError, DecisionMethod, MissionBrief, load_versioned, save_versioned};

const VERSION: u32 = 1;

/// Always the same decision; learns nothing.
#[derive(Debug, Clone, PartialEq)]
pub struct Fixed {
    decision: Decision,
}

#[derive(Serialize, Deserialize)]
struct State {
    decision: Decision,
}

impl Fixed {
    pub fn new(decision: Decision) -> Self {
        Fixed { decision }
    }
}

impl DecisionMethod for Fixed {
    fn name(&self) -> &'static str {
        match self.decision {
            Decision::Stay => "stay",
            Decision::Go => "go",
            Decision::GoSlow(_) => "go-slow",
        }
    }

    fn mission_begin(&mut self, _brief: &MissionBrief) -> Result<(), DecisionError> {
        Ok(())
    }

    fn decide(&mut self, _point: usize, _proc_t: f64) -> Decision {
        self.decision
    }

    fn feedback(&mut self, _point: usize, _decision: Decision, _event: bool) {}

    fn mission_end(&mut self) {}

    fn save(&self) -> Result<serde_json::Value, DecisionError> {
        save_versioned(VERSION, &State { decision: self.decision })
    }

    fn load(&mut self, state: serde_json::Value) -> Result<(), DecisionError> {
        let s: State = load_versioned(VERSION, state)?;
        if s.decision != self.decision {
            return Err(DecisionError::Incompatible(format!("state of {:?}, not {}", s.decision, self.name())));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::decision::test_support::fly;

    #[test]
    fn never_changes_its_mind() {
        let mut stay = Fixed::new(Decision::Stay);
        let mut go = Fixed::new(Decision::Go);
        for m in 1..4 {
            assert_eq!(fly(&mut stay, m, &[true, false]), [Decision::Stay; 2]);
            assert_eq!(fly(&mut go, m, &[true, true]), [Decision::Go; 2]);
        }
        assert!(go.load(stay.save().unwrap()).is_err());
    }
}
