//! Virtual time for the simulator: a shared clock that jumps instead of sleeping, so a 30-minute
//! mission runs in microseconds and every timing is exact and reproducible.
//!
//! The simulated vehicle and the simulated payload hold clones of one [`VirtualClock`]: hovering,
//! sensing and acting advance it; waiting for an arrival or a processing result moves it forward to
//! the moment that happens.

use std::sync::{Arc, Mutex, PoisonError};

/// Seconds of virtual mission time, shared by clones.
#[derive(Debug, Clone, Default)]
pub struct VirtualClock(Arc<Mutex<f64>>);

impl VirtualClock {
    pub fn new() -> Self {
        Self::default()
    }

    pub fn now(&self) -> f64 {
        *self.0.lock().unwrap_or_else(PoisonError::into_inner)
    }

    /// Moves the clock forward to `t`; never backwards (an event already in the past has happened).
    pub fn advance_to(&self, t: f64) {
        let mut now = self.0.lock().unwrap_or_else(PoisonError::into_inner);
        if t > *now {
            *now = t;
        }
    }

    /// Lets `dt` seconds pass.
    pub fn advance_by(&self, dt: f64) {
        let mut now = self.0.lock().unwrap_or_else(PoisonError::into_inner);
        *now += dt.max(0.0);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn clones_share_time_and_time_never_runs_backwards() {
        let a = VirtualClock::new();
        let b = a.clone();
        a.advance_by(2.5);
        assert_eq!(b.now(), 2.5);
        b.advance_to(1.0);
        assert_eq!(a.now(), 2.5);
        b.advance_to(4.0);
        assert_eq!(a.now(), 4.0);
    }
}
