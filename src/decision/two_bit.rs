//! `2bit` (docs/methods.md#2bit): per point a 2-bit saturating counter, as in a branch predictor.
//!
//! States 0b00..=0b11; the high bit is the prediction (1 = go). No event moves the counter up
//! (towards go), an event moves it down. It starts at 0b01: stay, one quiet mission from going.

use serde::{Deserialize, Serialize};

use crate::decision::{
    Decision, DecisionError, DecisionMethod, MissionBrief, check_points, load_versioned, save_versioned,
};

const VERSION: u32 = 1;
const INITIAL: u8 = 0b01;
const MAX: u8 = 0b11;

/// One saturating counter per point of interest.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TwoBit {
    counters: Vec<u8>,
}

impl TwoBit {
    pub fn new(points: usize) -> Self {
        TwoBit { counters: vec![INITIAL; points] }
    }

    /// The counter of point `i`.
    pub fn counter(&self, i: usize) -> u8 {
        self.counters[i]
    }
}

impl DecisionMethod for TwoBit {
    fn name(&self) -> &'static str {
        "2bit"
    }

    fn mission_begin(&mut self, _brief: &MissionBrief) -> Result<(), DecisionError> {
        Ok(())
    }

    fn decide(&mut self, point: usize, _proc_t: f64) -> Decision {
        if self.counters[point] & 0b10 != 0 { Decision::Go } else { Decision::Stay }
    }

    fn feedback(&mut self, point: usize, _decision: Decision, event: bool) {
        let c = &mut self.counters[point];
        *c = if event { c.saturating_sub(1) } else { (*c + 1).min(MAX) };
    }

    fn mission_end(&mut self) {}

    fn save(&self) -> Result<serde_json::Value, DecisionError> {
        save_versioned(VERSION, self)
    }

    fn load(&mut self, state: serde_json::Value) -> Result<(), DecisionError> {
        let s: TwoBit = load_versioned(VERSION, state)?;
        check_points("2bit state", s.counters.len(), self.counters.len())?;
        if let Some(bad) = s.counters.iter().find(|&&c| c > MAX) {
            return Err(DecisionError::Incompatible(format!("counter {bad} is not a 2-bit value")));
        }
        *self = s;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::decision::test_support::fly;
    use Decision::{Go, Stay};

    #[test]
    fn transitions_saturate_at_both_ends() {
        let mut m = TwoBit::new(1);
        assert_eq!(m.counter(0), 0b01);
        let steps =
            [(false, 0b10), (false, 0b11), (false, 0b11), (true, 0b10), (true, 0b01), (true, 0b00), (true, 0b00)];
        for (event, expected) in steps {
            m.feedback(0, Stay, event);
            assert_eq!(m.counter(0), expected, "after event={event}");
        }
    }

    #[test]
    fn high_bit_is_the_prediction() {
        let mut m = TwoBit::new(2);
        // Mission 1: everything stays (01). Point 0 quiet, point 1 eventful.
        assert_eq!(fly(&mut m, 1, &[false, true]), [Stay, Stay]);
        // Point 0 is now 10 (go), point 1 is 00 (stay).
        assert_eq!(fly(&mut m, 2, &[true, false]), [Go, Stay]);
        // Point 0 back to 01 (stay), point 1 up to 01 (stay).
        assert_eq!(fly(&mut m, 3, &[false, false]), [Stay, Stay]);
        assert_eq!(fly(&mut m, 4, &[false, false]), [Go, Go]);
    }

    #[test]
    fn refuses_a_state_for_another_plan_or_out_of_range() {
        let mut m = TwoBit::new(2);
        assert!(m.load(TwoBit::new(3).save().unwrap()).is_err());
        let bad = serde_json::json!({"version": 1, "counters": [0, 7]});
        assert!(m.load(bad).is_err());
        assert_eq!(m, TwoBit::new(2));
    }
}
