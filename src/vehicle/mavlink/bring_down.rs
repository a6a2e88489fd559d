//! Bringing the vehicle down and seeing it down (docs/daemon.md#never-abandoning-the-vehicle).
//!
//! - [`MavlinkVehicle::look`]: what the vehicle is doing, from telemetry heard since its arming
//!   state and mode last changed (a position from before a landing says nothing of now).
//! - [`MavlinkVehicle::bring_down`]: the abort action with its fall-backs — return to launch,
//!   else land, else hold — each step told to the ground station.
//! - [`MavlinkVehicle::watch_down`]: a return or a landing watched until the disarm, bounded by
//!   the flight model's way home (the autopilot's return altitude included) in the vehicle's own
//!   clock, and extended for as long as the vehicle makes progress.

use std::time::Duration;

use mavlink::dialects::ardupilotmega::{MavCmd, MavMessage, PARAM_REQUEST_READ_DATA};

use super::{MavlinkVehicle, Telemetry};
use crate::custody::VehicleFacts;
use crate::geo::LocalFrame;
use crate::vehicle::{AbortAction, ModeKind, Vehicle, VehicleError};

/// Above home by more than this, a vehicle is in the air whatever its landed state says, m.
pub(super) const AIRBORNE_M: f64 = 2.0;
/// How long [`MavlinkVehicle::look`] waits for telemetry heard since the last change (wall clock:
/// it is the link's delay, not the vehicle's motion).
const LOOK_WAIT: Duration = Duration::from_secs(5);
/// A vehicle coming down that has neither come 1 m nearer home nor changed height by 0.5 m for this
/// long, once past the flight model's bound, has stalled: s of the vehicle's clock.
const STALL_S: f64 = 20.0;
/// Horizontal and vertical steps that count as progress, m.
const PROGRESS_M: f64 = 1.0;
const PROGRESS_UP_M: f64 = 0.5;
/// While the vehicle holds because returning and landing were refused, how often they are tried
/// again, s of the vehicle's clock.
const HOLD_RETRY_S: f64 = 15.0;
/// How long an accepted abort action is given to show in the autopilot's heartbeat (wall clock).
const MODE_WAIT: Duration = Duration::from_secs(3);
/// Between two log lines about a vehicle coming down, s of the vehicle's clock.
const SAY_EVERY_S: f64 = 10.0;

/// What the vehicle is doing.
#[derive(Debug, Clone, PartialEq)]
pub struct Seen {
    pub armed: bool,
    pub mode_name: String,
    pub kind: ModeKind,
    /// Its landed state, where the autopilot says.
    pub on_ground: Option<bool>,
    /// Metres above home and from home, where known.
    pub rel_alt: Option<f64>,
    pub from_home_m: Option<f64>,
}

impl Seen {
    pub fn facts(&self) -> VehicleFacts {
        VehicleFacts { armed: self.armed, mode: self.kind }
    }

    /// "armed in GUIDED, 18.2 m above home, 112 m from home", from the very facts
    /// [`Seen::refusal`] judges by.
    pub fn words(&self) -> String {
        let state = if self.armed { "armed" } else { "disarmed" };
        let height = match (self.rel_alt, self.on_ground) {
            (Some(up), _) if up > AIRBORNE_M => format!("{up:.1} m above home"),
            (_, Some(true)) => "on the ground".to_string(),
            (_, Some(false)) => "in the air by its landed state".to_string(),
            (Some(up), None) => format!("{up:.1} m above home"),
            (None, None) => "at an unknown height".to_string(),
        };
        let away = self.from_home_m.filter(|d| *d >= 1.0).map(|d| format!(", {d:.0} m from home")).unwrap_or_default();
        format!("{state} in {}, {height}{away}", self.mode_name)
    }

    /// Whether it stands on the ground: its landed state says so and its height does not say
    /// otherwise.
    pub fn standing(&self) -> bool {
        self.on_ground == Some(true) && self.rel_alt.is_none_or(|up| up <= AIRBORNE_M)
    }

    /// Why a mission cannot start from this vehicle, if it cannot: it is armed or in the air (a
    /// pilot's, a landing in progress, or a mission of an earlier run).
    pub fn refusal(&self) -> Option<String> {
        let airborne = self.on_ground == Some(false) || self.rel_alt.is_some_and(|up| up > AIRBORNE_M);
        (self.armed || airborne).then(|| {
            format!("the vehicle is {}: the agent starts only from a vehicle disarmed on the ground", self.words())
        })
    }
}

/// How a watch over a vehicle coming down ended.
#[derive(Debug, Clone, PartialEq)]
pub enum Watched {
    /// Disarmed.
    Down,
    /// No progress for a while, past the flight model's bound (or a hold, due to try again).
    Stalled { secs: f64 },
    /// Somebody else took the vehicle meanwhile.
    TakenOver(String),
    /// The autopilot's heartbeat stopped.
    LinkLost,
}

/// The actions tried, in order, to bring the vehicle down with `action`: a refused return to
/// launch (PX4 refuses one without a home or a position) falls back to landing where it is, and a
/// refused landing to holding, the last resort that leaves the vehicle where a pilot can take it.
pub fn fallbacks(action: AbortAction) -> &'static [AbortAction] {
    match action {
        AbortAction::Rtl => &[AbortAction::Rtl, AbortAction::Land, AbortAction::Hold],
        AbortAction::Land => &[AbortAction::Land, AbortAction::Hold],
        AbortAction::Hold => &[AbortAction::Hold],
    }
}

/// What an abort action does, for the ground station.
fn doing(action: AbortAction) -> &'static str {
    match action {
        AbortAction::Rtl => "returning to launch",
        AbortAction::Land => "landing where it is",
        AbortAction::Hold => "holding where it is",
    }
}

impl MavlinkVehicle {
    /// What the vehicle is doing, once telemetry heard since its arming state and mode last changed
    /// has come (or [`LOOK_WAIT`] has passed: then what is known).
    pub async fn look(&mut self) -> Seen {
        let _ =
            self.wait_until_wall("hear the vehicle", LOOK_WAIT, |t| t.last_heartbeat.is_some() && t.settled()).await;
        self.seen(&self.telemetry.borrow().clone())
    }

    fn seen(&self, t: &Telemetry) -> Seen {
        let home = self.home();
        Seen {
            armed: t.armed,
            mode_name: self.flavour.mode_name(t.custom_mode),
            kind: self.flavour.steps().mode_kind(t.custom_mode),
            on_ground: t.on_ground,
            rel_alt: t.fix.map(|f| f.rel_alt),
            from_home_m: t.fix.zip(home).map(|(f, h)| LocalFrame::new(h.lat, h.lon).to_enu(f.lat, f.lon, 0.0).norm()),
        }
    }

    /// Waits up to `secs` (wall clock) for the vehicle's home, which a return's way is measured to.
    pub async fn wait_for_home(&mut self, secs: f64) -> bool {
        let _ = self.wait_until_wall("hear the home", Duration::from_secs_f64(secs), |t| t.home.is_some()).await;
        self.home().is_some()
    }

    /// Takes charge of a vehicle to bring it down: the agent commands it, and a mode it did not ask
    /// for is somebody else's.
    pub fn take_charge(&mut self) {
        let mode = self.telemetry.borrow().custom_mode;
        self.in_control = true;
        self.bringing_down = true;
        self.target = None;
        self.climbing_to = None;
        // The autopilot may go from returning to landing by itself.
        let steps = self.flavour.steps();
        let coming_down = steps
            .modes()
            .iter()
            .map(|(m, _)| *m)
            .filter(|&m| matches!(steps.mode_kind(m), ModeKind::Returning | ModeKind::Landing));
        self.expected_modes = std::iter::once(mode).chain(coming_down).collect();
    }

    /// Commands `action`, falling back ([`fallbacks`]) while the autopilot refuses, and says each
    /// step to the ground station. Returns the action taken; an error if every one was refused, or
    /// if somebody else took the vehicle or the link was lost meanwhile.
    pub async fn bring_down(&mut self, action: AbortAction) -> Result<AbortAction, VehicleError> {
        let seen = self.seen(&self.telemetry.borrow().clone());
        if seen.standing() {
            // Armed on the ground (a take-off refused, say): nothing to fly down, only to disarm.
            let u = self.flavour.unused();
            let disarm = [0.0, 0.0, u, u, u, u, u];
            match self.command_long("disarm", MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, disarm).await {
                Ok(()) => {
                    tracing::warn!("the vehicle is armed on the ground: disarmed");
                    self.report("staygo: disarmed on the ground").await;
                    return Ok(AbortAction::Land);
                }
                Err(e) => tracing::warn!(error = %e, "the vehicle is armed on the ground and refuses to disarm"),
            }
        }
        let chain = fallbacks(action);
        let mut refusals = Vec::new();
        for (i, &a) in chain.iter().enumerate() {
            match self.obey(self.flavour.steps().abort(a)).await {
                Ok(()) => {
                    // Accepted: the autopilot's next heartbeat shows the mode (so that whoever looks
                    // next sees a return, not the mode it was in).
                    let steps = self.flavour.steps();
                    let taken = |t: &Telemetry| match a {
                        AbortAction::Rtl => steps.mode_kind(t.custom_mode) == ModeKind::Returning,
                        AbortAction::Land => steps.mode_kind(t.custom_mode) == ModeKind::Landing,
                        AbortAction::Hold => t.custom_mode == steps.hold_mode(),
                    };
                    let _ = self.wait_until_wall("take the abort action", MODE_WAIT, taken).await;
                    tracing::warn!(action = %a, "bringing the vehicle down: {}", doing(a));
                    self.report(&format!("staygo: {}", doing(a))).await;
                    return Ok(a);
                }
                Err(VehicleError::Refused { why, .. }) => {
                    let next = chain.get(i + 1).map_or("nothing left to try".to_string(), |n| format!("trying {n}"));
                    tracing::error!(action = %a, reason = %why, "{a} refused; {next}");
                    self.report(&format!("staygo: {a} refused; {next}")).await;
                    refusals.push(format!("{a}: {why}"));
                }
                Err(e) => return Err(e),
            }
        }
        self.report("staygo: cannot bring it down: take over").await;
        Err(VehicleError::Refused { step: "bring the vehicle down", why: refusals.join("; ") })
    }

    /// Reads one of the autopilot's parameters (`PARAM_REQUEST_READ`), a few tries; `None` if it
    /// does not answer.
    async fn read_param(&mut self, name: &str) -> Option<f32> {
        let (target_system, target_component) = self.autopilot;
        let request = MavMessage::PARAM_REQUEST_READ(PARAM_REQUEST_READ_DATA {
            param_index: -1,
            target_system,
            target_component,
            param_id: name.into(),
        });
        let mut answers = self.link.subscribe();
        for _ in 0..=self.config.command_retries {
            if self.link.send(&request).await.is_err() {
                return None;
            }
            let wait = Duration::from_secs_f64(self.config.command_timeout_s);
            let deadline = tokio::time::Instant::now() + wait;
            while let Ok(Ok((header, msg))) = tokio::time::timeout_at(deadline, answers.recv()).await {
                if let MavMessage::PARAM_VALUE(v) = msg
                    && header.system_id == u32::from(target_system)
                    && v.param_id.to_str().is_ok_and(|id| id.trim_end_matches('\0') == name)
                {
                    return Some(v.param_value);
                }
            }
        }
        None
    }

    /// The altitude the autopilot's return to launch climbs to, m above home: its parameter, read
    /// once, or the autopilot's default.
    pub async fn rtl_altitude(&mut self) -> f64 {
        if let Some(alt) = self.rtl_alt {
            return alt;
        }
        let (name, to_m, default) = self.flavour.steps().rtl_altitude_param();
        let alt = match self.read_param(name).await {
            Some(v) if v.is_finite() && v >= 0.0 => f64::from(v) * to_m,
            _ => {
                tracing::warn!(
                    param = name,
                    default_m = default,
                    "the autopilot did not say its return altitude; taking its default"
                );
                default
            }
        };
        self.rtl_alt = Some(alt);
        alt
    }

    /// The flight model's time to disarmed on the ground from `seen`: a return climbs to `rtl_alt`
    /// (if lower), flies home and lands; a landing descends; anything else is given the way home and
    /// the landing.
    fn time_down(&self, seen: &Seen, commanded: Option<AbortAction>, rtl_alt: f64) -> f64 {
        let up = seen.rel_alt.unwrap_or(0.0).max(0.0);
        let home = seen.from_home_m.unwrap_or(0.0);
        // Just commanded, the vehicle may not be in the new mode yet.
        let kind = match commanded {
            Some(AbortAction::Rtl) => ModeKind::Returning,
            Some(AbortAction::Land) => ModeKind::Landing,
            _ => seen.kind,
        };
        match kind {
            ModeKind::Landing => self.flight.land_t(up),
            ModeKind::Returning => {
                let climb = (rtl_alt - up).max(0.0) / self.flight.climb_rate;
                climb + self.flight.rest_to_rest_t(home) + self.flight.land_t(up.max(rtl_alt))
            }
            _ => self.flight.rest_to_rest_t(home) + self.flight.land_t(up),
        }
    }

    /// Watches the vehicle come down until it disarms; `commanded` is what the agent told it (none:
    /// the autopilot's own failsafe flies it). Bounded by twice the flight model's time down plus
    /// 15 s of the vehicle's clock, and extended for as long as it makes progress (nearer home, or
    /// a height that changes); says what it sees every few seconds.
    pub async fn watch_down(&mut self, commanded: Option<AbortAction>) -> Watched {
        let rtl_alt = self.rtl_altitude().await;
        let first = self.seen(&self.telemetry.borrow().clone());
        let expected = self.time_down(&first, commanded, rtl_alt);
        let started = self.now();
        let bound = started + Self::allowance(expected);
        let mut mark = (started, first.from_home_m, first.rel_alt);
        let mut said = started;
        tracing::warn!(
            state = %first.words(), expected_s = expected.round(), rtl_alt_m = rtl_alt,
            "watching the vehicle come down: about {:.0} s by the flight model", expected
        );
        let mut news = self.telemetry.clone();
        let mut quiet_since = tokio::time::Instant::now();
        loop {
            let t = news.borrow_and_update().clone();
            if !t.armed {
                return Watched::Down;
            }
            match self.check_with(&t) {
                Err(VehicleError::LinkLost { .. }) => return Watched::LinkLost,
                Err(e) => return Watched::TakenOver(e.to_string()),
                Ok(()) => {}
            }
            let seen = self.seen(&t);
            let now = t.boot_s.unwrap_or(started);
            let nearer = match (seen.from_home_m, mark.1) {
                (Some(d), Some(m)) => d < m - PROGRESS_M,
                _ => false,
            };
            let moved_up = match (seen.rel_alt, mark.2) {
                (Some(a), Some(m)) => (a - m).abs() > PROGRESS_UP_M,
                (Some(_), None) => true,
                _ => false,
            };
            if nearer || moved_up {
                mark = (now, seen.from_home_m, seen.rel_alt);
                quiet_since = tokio::time::Instant::now();
            }
            if now - said >= SAY_EVERY_S {
                said = now;
                tracing::info!(
                    state = %seen.words(), elapsed_s = (now - started).round(), expected_s = expected.round(),
                    "the vehicle is coming down"
                );
            }
            let hold_due = commanded == Some(AbortAction::Hold) && now - started >= HOLD_RETRY_S;
            let stalled = now > bound && now - mark.0 >= STALL_S;
            // The vehicle's clock stopped (no timestamped telemetry): the wall clock decides.
            let frozen = quiet_since.elapsed() > Duration::from_secs_f64(3.0 * Self::allowance(expected));
            if hold_due || stalled || frozen {
                return Watched::Stalled { secs: now - started };
            }
            if tokio::time::timeout(Duration::from_secs(1), news.changed()).await.is_ok_and(|r| r.is_err()) {
                return Watched::LinkLost;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn seen(armed: bool, on_ground: Option<bool>, rel_alt: Option<f64>) -> Seen {
        Seen { armed, mode_name: "LAND".into(), kind: ModeKind::Landing, on_ground, rel_alt, from_home_m: Some(0.3) }
    }

    #[test]
    fn the_refusal_is_worded_from_the_facts_it_judges() {
        assert_eq!(seen(false, Some(true), Some(0.1)).refusal(), None);
        assert_eq!(seen(false, None, Some(1.9)).refusal(), None);
        let high = seen(false, Some(true), Some(3.4)).refusal().unwrap();
        assert!(high.contains("disarmed in LAND, 3.4 m above home"), "{high}");
        let words = high.split(':').next().unwrap();
        assert!(!words.contains("on the ground"), "not the self-contradiction of issue 26: {high}");
        let flying = seen(false, Some(false), Some(0.5)).refusal().unwrap();
        assert!(flying.contains("in the air by its landed state"), "{flying}");
        let armed = seen(true, Some(true), Some(0.0)).refusal().unwrap();
        assert!(armed.starts_with("the vehicle is armed in LAND, on the ground"), "{armed}");
    }

    #[test]
    fn a_refused_return_falls_back_to_landing_then_holding() {
        assert_eq!(fallbacks(AbortAction::Rtl), [AbortAction::Rtl, AbortAction::Land, AbortAction::Hold]);
        assert_eq!(fallbacks(AbortAction::Land), [AbortAction::Land, AbortAction::Hold]);
        assert_eq!(fallbacks(AbortAction::Hold), [AbortAction::Hold]);
    }
}
