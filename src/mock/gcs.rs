//! The ground station the mock can play: an operator who presses "start mission"
//! (`MAV_CMD_MISSION_START` to the companion) a while after the companion appears, presses it
//! again after a second while it is not accepted, and, if asked, again every so often. Times are
//! real (tokio) time: an operator does not speed up with the simulation.

use std::time::Duration;

use tokio::time::Instant;

/// How long the operator waits for a start to be accepted before pressing again.
pub const START_RETRY: Duration = Duration::from_secs(1);

/// When the mock's ground station sends a mission start.
#[derive(Debug, Clone)]
pub struct GroundStation {
    /// After the companion's first heartbeat, seconds; `None`: never.
    after: Option<Duration>,
    /// Again every this long.
    every: Option<Duration>,
    companion_seen: Option<Instant>,
    sent: bool,
    next: Option<Instant>,
    /// When the last start was sent, until one is accepted.
    unaccepted: Option<Instant>,
}

impl GroundStation {
    pub fn new(after_s: Option<f64>, every_s: Option<f64>) -> Self {
        GroundStation {
            after: after_s.map(Duration::from_secs_f64),
            every: every_s.map(Duration::from_secs_f64),
            companion_seen: None,
            sent: false,
            next: None,
            unaccepted: None,
        }
    }

    /// A companion heartbeat arrived at `now`.
    pub fn heard_companion(&mut self, now: Instant) {
        self.companion_seen.get_or_insert(now);
    }

    /// The companion answered a mission start.
    pub fn answered(&mut self, accepted: bool) {
        if accepted {
            self.unaccepted = None;
        }
    }

    /// Whether to send a mission start at `now` (and, if so, it counts as sent).
    pub fn due(&mut self, now: Instant) -> bool {
        let first = matches!((self.after, self.companion_seen, self.sent), (Some(after), Some(seen), false) if now >= seen + after);
        let again = self.next.is_some_and(|t| now >= t);
        let retry = self.unaccepted.is_some_and(|t| now >= t + START_RETRY);
        if !(first || again || retry) {
            return false;
        }
        self.sent = true;
        self.unaccepted = Some(now);
        self.next = self.every.map(|every| now + every);
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test(start_paused = true)]
    async fn the_operator_presses_start_after_the_companion_appears_and_again_until_accepted() {
        let t0 = Instant::now();
        let s = Duration::from_secs_f64;
        let mut gcs = GroundStation::new(Some(0.5), None);
        assert!(!gcs.due(t0 + s(10.0)), "no companion, no start");
        gcs.heard_companion(t0 + s(1.0));
        gcs.heard_companion(t0 + s(2.0));
        assert!(!gcs.due(t0 + s(1.4)));
        assert!(gcs.due(t0 + s(1.5)), "0.5 s after the first heartbeat");
        assert!(!gcs.due(t0 + s(2.4)));
        assert!(gcs.due(t0 + s(2.5)), "pressed again after a second without an answer");
        gcs.answered(false);
        assert!(gcs.due(t0 + s(3.5)), "a refusal is no acceptance");
        gcs.answered(true);
        assert!(!gcs.due(t0 + s(100.0)), "accepted: done");
    }

    #[tokio::test(start_paused = true)]
    async fn with_every_the_operator_presses_start_again_and_again() {
        let t0 = Instant::now();
        let s = Duration::from_secs_f64;
        let mut gcs = GroundStation::new(Some(0.0), Some(5.0));
        gcs.heard_companion(t0);
        assert!(gcs.due(t0));
        gcs.answered(true);
        assert!(!gcs.due(t0 + s(4.9)));
        assert!(gcs.due(t0 + s(5.0)));
        gcs.answered(true);
        assert!(gcs.due(t0 + s(10.0)));
        assert!(!GroundStation::new(None, None).due(t0 + s(1000.0)), "no ground station played");
    }
}
