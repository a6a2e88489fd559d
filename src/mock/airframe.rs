//! The mock's vehicle: a PX4 or ArduPilot multicopter as a pure state machine, with no link and no
//! clock of its own. [`Airframe::execute`] answers a command the way the real autopilot does where
//! the agent depends on it, [`Airframe::step`] lets simulated time pass, and what happened is kept
//! for the track ([`Airframe::drain`]) and for the ground station (STATUSTEXTs). Every method takes
//! the simulated time, in seconds since the mock started.
//!
//! What it copies from the real autopilots (seen on SITL): ArduPilot ignores a position target
//! outside GUIDED and starts its GUIDED waypoint controller again from WPNAV_SPEED; arming is
//! refused (FAILED plus a STATUSTEXT) until there is a position fix; ArduCopter disarms ~10 s after
//! arming without a take-off, refuses arming in a mode it cannot arm in and answers a resent
//! take-off FAILED; PX4 does not answer a take-off resent during the climb, switches to AUTO.LOITER
//! after a take-off or a reposition, and ignores a switch to the mode it is in; both disarm after
//! landing.

use std::collections::BTreeMap;
use std::time::Duration;

use mavlink::dialects::ardupilotmega::{
    AUTOPILOT_VERSION_DATA, BATTERY_STATUS_DATA, EXTENDED_SYS_STATE_DATA, GLOBAL_POSITION_INT_DATA, HEARTBEAT_DATA,
    HOME_POSITION_DATA, MavCmd, MavFrame, MavLandedState, MavMessage, MavModeFlag, MavResult, MavSeverity, MavState,
    MavType, MavVtolState, POSITION_TARGET_GLOBAL_INT_DATA, PositionTargetTypemask, SYS_STATUS_DATA,
};
use serde_json::{Value, json};

use crate::flight::FlightModel;
use crate::geo::{Enu, LocalFrame};
use crate::motion::Motion;
use crate::plan::GeoPoint;
use crate::vehicle::mavlink::Flavour;
use crate::vehicle::mavlink::flavour::{copter, px4};

/// The disarm delay after arming without a take-off, s: ArduCopter's (DISARM_DELAY) and PX4's
/// (COM_DISARM_PRFLT) defaults.
const IDLE_DISARM_S: f64 = 10.0;
/// Delay before disarming once landed, s.
const LANDED_DISARM_S: f64 = 1.0;
/// The force-disarm magic number of `MAV_CMD_COMPONENT_ARM_DISARM`'s param 2.
const FORCE_DISARM: f32 = 21196.0;

/// A command as it arrived: its parameters, and for a `COMMAND_INT` its position and frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Command {
    pub command: MavCmd,
    pub params: [f32; 7],
    pub int: Option<(i32, i32, f32, MavFrame)>,
}

impl Command {
    pub fn long(command: MavCmd, params: [f32; 7]) -> Self {
        Command { command, params, int: None }
    }
}

type Handler = fn(&mut Airframe, &Command) -> Option<MavResult>;

/// Every command the mock answers, with what it does: the one place commands are handled, so the
/// list of commands a fault may name ([`commands`]) is this table's.
const HANDLERS: &[(MavCmd, Handler)] = &[
    (MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL, Airframe::set_message_interval),
    (MavCmd::MAV_CMD_DO_SET_MODE, Airframe::set_mode),
    (MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, Airframe::arm_disarm),
    (MavCmd::MAV_CMD_NAV_TAKEOFF, Airframe::takeoff),
    (MavCmd::MAV_CMD_DO_CHANGE_SPEED, Airframe::change_speed),
    (MavCmd::MAV_CMD_NAV_LAND, Airframe::land),
    (MavCmd::MAV_CMD_NAV_RETURN_TO_LAUNCH, Airframe::return_to_launch_command),
    (MavCmd::MAV_CMD_DO_REPOSITION, Airframe::reposition),
    (MavCmd::MAV_CMD_BATTERY_RESET, Airframe::battery_reset),
    (MavCmd::MAV_CMD_REQUEST_MESSAGE, Airframe::request_message),
];

/// The commands the mock answers (any other is UNSUPPORTED).
pub fn commands() -> impl Iterator<Item = MavCmd> {
    HANDLERS.iter().map(|(command, _)| *command)
}

/// How long PX4's navigator takes to take up a reposition after acknowledging it, simulated s.
const NAVIGATOR_LAG_S: f64 = 0.3;

/// ArduCopter's `RTL_ALT` default, cm above home, and PX4's `RTL_RETURN_ALT`, m.
const RTL_ALT_CM: f32 = 1500.0;
const RTL_RETURN_ALT_M: f32 = 60.0;

/// How far a hovering PX4's altitude estimate is from its setpoint, m: a Hold at the agent's point
/// takes it as the altitude to hold at. Measured on PX4 SIH (main, 2026): a Hold 1 s into a stay
/// at r1c2 held at 104.44 m AMSL for the agent's 105.00, 0.2 m off horizontally.
const HOVER_ERROR_M: f64 = -0.56;

/// PX4's correction of its home's altitude after a take-off, m, and how long after it comes, s.
pub const HOME_CORRECTION_M: f64 = 1.5;
const HOME_CORRECTION_AFTER_S: f64 = 5.0;

/// The mock's board's unique id (AUTOPILOT_VERSION.uid).
pub const MOCK_BOARD_UID: u64 = 0x5354_4159_474f_0001;

/// The phase of a return to launch.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Return {
    Climbing,
    Home,
}

/// The vehicle the mock flies.
#[derive(Debug)]
pub struct Airframe {
    flavour: Flavour,
    frame: LocalFrame,
    home: GeoPoint,
    home_amsl: f64,
    /// The horizontal speed flown unless told otherwise (WPNAV_SPEED, MPC_XY_CRUISE).
    default_speed: f64,
    ready_after_s: f64,
    flight: FlightModel,
    motion: Motion,
    now: f64,
    armed: bool,
    armed_at: Option<f64>,
    first_armed_at: Option<f64>,
    took_off: bool,
    /// When the vehicle last took off (PX4 corrects its home's altitude soon after).
    took_off_at: Option<f64>,
    landed_at: Option<f64>,
    /// A return to launch under way: climbing to the return altitude first, or on the way home.
    returning: Option<Return>,
    mode: u32,
    /// The position target being flown to, `(lat, lon, alt above home)`: POSITION_TARGET_GLOBAL_INT.
    target: Option<(f64, f64, f64)>,
    /// PX4's navigator takes a reposition up a moment after the command is acknowledged (seen on
    /// SITL): until then its setpoint, and the echo, is still the old target.
    old_target_until: Option<((f64, f64, f64), f64)>,
    /// ArduCopter's GUIDED is in its waypoint sub-mode (a position target came since take-off).
    guided_wp: bool,
    /// Message intervals requested with `MAV_CMD_SET_MESSAGE_INTERVAL`, by message id.
    streams: BTreeMap<u32, Duration>,
    /// Track lines not yet drained.
    track: Vec<Value>,
    /// STATUSTEXTs not yet sent.
    texts: Vec<(MavSeverity, &'static str)>,
    /// Messages asked for (MAV_CMD_REQUEST_MESSAGE), not yet sent.
    replies: Vec<MavMessage>,
    /// Seconds of flight on a full battery (0: no battery reported), and flown on this one in
    /// flights before the current.
    battery_s: f64,
    battery_used_s: f64,
}

impl Airframe {
    /// A vehicle disarmed on the ground at `home` (with its altitude AMSL), in the mode it boots in
    /// (ArduCopter STABILIZE, PX4 AUTO.LOITER), with a position fix after `ready_after_s`.
    pub fn new(flavour: Flavour, home: GeoPoint, flight: FlightModel, default_speed: f64, ready_after_s: f64) -> Self {
        Airframe {
            flavour,
            frame: LocalFrame::new(home.lat, home.lon),
            home,
            home_amsl: home.alt.unwrap_or(0.0),
            default_speed,
            ready_after_s,
            flight: FlightModel { cruise_speed: default_speed, ..flight },
            motion: Motion::Grounded { at: Enu::default() },
            now: 0.0,
            armed: false,
            armed_at: None,
            first_armed_at: None,
            took_off: false,
            took_off_at: None,
            landed_at: None,
            returning: None,
            mode: match flavour {
                Flavour::ArduPilot => copter::STABILIZE,
                Flavour::Px4 => px4::LOITER,
            },
            target: None,
            old_target_until: None,
            guided_wp: false,
            streams: BTreeMap::new(),
            track: Vec::new(),
            texts: Vec::new(),
            replies: Vec::new(),
            battery_s: 0.0,
            battery_used_s: 0.0,
        }
    }

    pub fn flavour(&self) -> Flavour {
        self.flavour
    }

    pub fn armed(&self) -> bool {
        self.armed
    }

    pub fn mode(&self) -> u32 {
        self.mode
    }

    pub fn motion(&self) -> Motion {
        self.motion
    }

    pub fn cruise_speed(&self) -> f64 {
        self.flight.cruise_speed
    }

    /// Where it is at `now`: latitude, longitude, metres above home, ground speed.
    pub fn position(&self, now: f64) -> (f64, f64, f64, f64) {
        let (pos, vel) = self.motion.state_at(now);
        let (lat, lon) = self.frame.to_lat_lon(pos);
        (lat, lon, pos.up, vel.norm())
    }

    /// Simulated seconds since the vehicle first armed.
    pub fn since_armed(&self, now: f64) -> Option<f64> {
        self.first_armed_at.map(|t| now - t)
    }

    /// The requested message intervals.
    pub fn streams(&self) -> &BTreeMap<u32, Duration> {
        &self.streams
    }

    /// What happened since the last call: track lines, and STATUSTEXTs to send.
    pub fn drain(&mut self) -> (Vec<Value>, Vec<(MavSeverity, &'static str)>) {
        (std::mem::take(&mut self.track), std::mem::take(&mut self.texts))
    }

    /// Messages asked for since the last call, to send.
    pub fn replies(&mut self) -> Vec<MavMessage> {
        std::mem::take(&mut self.replies)
    }

    fn ready(&self) -> bool {
        self.now >= self.ready_after_s
    }

    fn flying(&self) -> bool {
        self.armed && self.took_off && !self.motion.is_grounded() && self.landed_at.is_none()
    }

    /// A track line: when, what, where, how fast, in which mode, armed or not, and `extra`.
    fn record(&mut self, event: &str, extra: Value) {
        let t = self.now;
        let (lat, lon, up, speed) = self.position(t);
        let mut line = json!({
            "t": (t * 1000.0).round() / 1000.0, "event": event, "lat": lat, "lon": lon,
            "alt": (up * 1000.0).round() / 1000.0, "speed": (speed * 1000.0).round() / 1000.0,
            "mode": self.flavour.mode_name(self.mode), "armed": self.armed,
        });
        if let (Some(obj), Value::Object(more)) = (line.as_object_mut(), extra) {
            obj.extend(more);
        }
        self.track.push(line);
    }

    /// Records `event` at `now` (what the mock saw on the link, for the track).
    pub fn note(&mut self, now: f64, event: &str, extra: Value) {
        self.now = now;
        self.record(event, extra);
    }

    /// Answers a command at `now`; `None` is no answer at all.
    pub fn execute(&mut self, now: f64, command: &Command) -> Option<MavResult> {
        self.now = now;
        match HANDLERS.iter().find(|(c, _)| *c == command.command) {
            Some((_, handle)) => handle(self, command),
            None => Some(MavResult::MAV_RESULT_UNSUPPORTED),
        }
    }

    fn set_message_interval(&mut self, c: &Command) -> Option<MavResult> {
        let id = c.params[0] as u32;
        if c.params[1] < 0.0 {
            self.streams.remove(&id);
        } else {
            let us = if c.params[1] == 0.0 { 1e6 } else { f64::from(c.params[1]) };
            self.streams.insert(id, Duration::from_secs_f64(us.max(1e4) / 1e6));
        }
        Some(MavResult::MAV_RESULT_ACCEPTED)
    }

    fn set_mode(&mut self, c: &Command) -> Option<MavResult> {
        let mode = match self.flavour {
            Flavour::ArduPilot => c.params[1] as u32,
            Flavour::Px4 => px4::mode(c.params[1] as u32, c.params[2] as u32),
        };
        if self.flavour.parse_mode(&self.flavour.mode_name(mode)).is_none() {
            return Some(MavResult::MAV_RESULT_UNSUPPORTED);
        }
        self.enter_mode(self.now, mode);
        Some(MavResult::MAV_RESULT_ACCEPTED)
    }

    fn arm_disarm(&mut self, c: &Command) -> Option<MavResult> {
        use MavResult::*;
        if c.params[0] < 0.5 {
            if self.flying() && c.params[1] != FORCE_DISARM {
                return Some(MAV_RESULT_FAILED);
            }
            self.disarm(self.now, "commanded");
            return Some(MAV_RESULT_ACCEPTED);
        }
        if self.armed {
            return Some(MAV_RESULT_ACCEPTED);
        }
        if !self.ready() {
            let text = match self.flavour {
                Flavour::ArduPilot => "PreArm: Need 3D Fix",
                Flavour::Px4 => "Preflight Fail: No valid position estimate",
            };
            self.texts.push((MavSeverity::MAV_SEVERITY_CRITICAL, text));
            return Some(MAV_RESULT_FAILED);
        }
        if self.flavour == Flavour::ArduPilot
            && !matches!(self.mode, copter::GUIDED | copter::LOITER | copter::STABILIZE)
        {
            self.texts.push((MavSeverity::MAV_SEVERITY_CRITICAL, "Arm: Mode not armable"));
            return Some(MAV_RESULT_FAILED);
        }
        if self.flavour == Flavour::ArduPilot {
            // ArduCopter announces it, at INFO: it explains no refusal that follows.
            self.texts.push((MavSeverity::MAV_SEVERITY_INFO, "Arming motors"));
        }
        self.armed = true;
        self.armed_at = Some(self.now);
        self.first_armed_at.get_or_insert(self.now);
        self.took_off = false;
        self.landed_at = None;
        self.record("arm", json!({}));
        Some(MAV_RESULT_ACCEPTED)
    }

    fn takeoff(&mut self, c: &Command) -> Option<MavResult> {
        use MavResult::*;
        let climbing = matches!(self.motion, Motion::Vertical { to_up, .. } if to_up > 0.0);
        if self.flavour == Flavour::Px4 && self.took_off && climbing {
            // PX4 does not answer a take-off sent again during the climb (seen on SITL).
            self.record("command_unanswered", json!({"command": "MAV_CMD_NAV_TAKEOFF"}));
            return None;
        }
        // A take-off once off the ground: ArduCopter refuses it ("already flying"), PX4 accepts
        // it once hovering.
        if self.armed && self.took_off && self.landed_at.is_none() {
            return Some(if self.flavour == Flavour::Px4 { MAV_RESULT_ACCEPTED } else { MAV_RESULT_FAILED });
        }
        if !self.armed || !self.motion.is_grounded() {
            return Some(MAV_RESULT_FAILED);
        }
        if self.flavour == Flavour::ArduPilot && self.mode != copter::GUIDED {
            return Some(MAV_RESULT_FAILED);
        }
        let alt = match self.flavour {
            Flavour::ArduPilot => f64::from(c.params[6]),
            Flavour::Px4 => f64::from(c.params[6]) - self.home_amsl,
        };
        if !(alt.is_finite() && alt > 0.0) {
            return Some(MAV_RESULT_DENIED);
        }
        if self.flavour == Flavour::Px4 {
            self.mode = px4::TAKEOFF;
            // PX4's setpoint is the take-off point above home, then the hold there.
            self.target = Some((self.home.lat, self.home.lon, alt));
        }
        self.motion = self.motion.vertical_to(self.now, alt, self.flight.climb_rate);
        self.took_off = true;
        self.took_off_at = Some(self.now);
        // ArduCopter's GUIDED starts in its take-off sub-mode.
        self.guided_wp = false;
        self.record("takeoff", json!({"target_alt": alt}));
        Some(MAV_RESULT_ACCEPTED)
    }

    fn change_speed(&mut self, c: &Command) -> Option<MavResult> {
        let speed = c.params[1];
        if !(speed > 0.0 && speed.is_finite()) {
            // -1 (or 0 for PX4) means "no change".
            return Some(MavResult::MAV_RESULT_ACCEPTED);
        }
        self.flight.cruise_speed = f64::from(speed);
        // Like both autopilots, apply it to the target being flown to, mid-leg.
        self.motion = self.motion.with_speed(self.now, self.flight);
        self.record("speed", json!({"cruise_speed": speed}));
        Some(MavResult::MAV_RESULT_ACCEPTED)
    }

    fn land(&mut self, _: &Command) -> Option<MavResult> {
        if !self.flying() {
            return Some(MavResult::MAV_RESULT_FAILED);
        }
        self.mode = if self.flavour == Flavour::Px4 { px4::LAND } else { copter::LAND };
        self.start_landing();
        Some(MavResult::MAV_RESULT_ACCEPTED)
    }

    fn return_to_launch_command(&mut self, _: &Command) -> Option<MavResult> {
        if !self.flying() {
            return Some(MavResult::MAV_RESULT_FAILED);
        }
        self.mode = if self.flavour == Flavour::Px4 { px4::RTL } else { copter::RTL };
        self.return_to_launch();
        Some(MavResult::MAV_RESULT_ACCEPTED)
    }

    fn reposition(&mut self, c: &Command) -> Option<MavResult> {
        let Some((x, y, z, frame)) = c.int else { return Some(MavResult::MAV_RESULT_COMMAND_INT_ONLY) };
        // PX4 (main, 2026) takes a COMMAND_INT only in MAV_FRAME_GLOBAL_INT (seen on SITL).
        #[allow(deprecated)]
        if self.flavour == Flavour::Px4 && frame != MavFrame::MAV_FRAME_GLOBAL_INT {
            return Some(MavResult::MAV_RESULT_COMMAND_UNSUPPORTED_MAV_FRAME);
        }
        if !self.flying() {
            return Some(MavResult::MAV_RESULT_FAILED);
        }
        if c.params[0] > 0.0 && c.params[0].is_finite() {
            self.flight.cruise_speed = f64::from(c.params[0]);
        }
        if self.flavour == Flavour::Px4 {
            self.mode = px4::LOITER;
        }
        let rel = self.relative(f64::from(z), frame);
        let old = self.target;
        self.fly_to(f64::from(x) * 1e-7, f64::from(y) * 1e-7, rel);
        if self.flavour == Flavour::Px4 {
            self.old_target_until = old.map(|old| (old, self.now + NAVIGATOR_LAG_S));
        }
        Some(MavResult::MAV_RESULT_ACCEPTED)
    }

    /// `SET_POSITION_TARGET_GLOBAL_INT`: ArduPilot takes it only in GUIDED, while flying; PX4 only
    /// in OFFBOARD, which the agent never uses.
    pub fn position_target(&mut self, now: f64, lat: f64, lon: f64, alt: f64, frame: MavFrame) {
        self.now = now;
        if self.flavour != Flavour::ArduPilot || self.mode != copter::GUIDED || !self.flying() {
            self.record("target_ignored", json!({"target": {"lat": lat, "lon": lon}}));
            return;
        }
        if !self.guided_wp {
            // ArduCopter leaves the take-off sub-mode for the waypoint one, whose controller starts
            // again from WPNAV_SPEED: a DO_CHANGE_SPEED sent before the first target is lost.
            self.guided_wp = true;
            self.flight.cruise_speed = self.default_speed;
            self.record("speed", json!({"cruise_speed": self.flight.cruise_speed, "why": "guided waypoint sub-mode"}));
        }
        let rel = self.relative(alt, frame);
        self.fly_to(lat, lon, rel);
    }

    /// A ground station's Hold (QGroundControl's pause): PX4 is sent to hold where it is — a
    /// reposition in the AUTO.LOITER it is already in, so only its position target shows it;
    /// ArduCopter is switched to BRAKE.
    pub fn gcs_hold(&mut self, now: f64) {
        self.now = now;
        match self.flavour {
            Flavour::Px4 => {
                self.hold();
                let stop = self.motion.ends_at().map_or(self.motion.state_at(now).0, |end| self.motion.state_at(end).0);
                let (lat, lon) = self.frame.to_lat_lon(stop);
                // PX4 holds at its estimate of where it is, which a real vehicle hovering at the
                // agent's point is never exactly on: the mock's own hover is exact, so it gives its
                // Hold the estimator's error.
                self.target = Some((lat, lon, stop.up + HOVER_ERROR_M));
                self.record("gcs_hold", json!({"target": {"lat": lat, "lon": lon}}));
            }
            Flavour::ArduPilot => {
                self.enter_mode(now, copter::BRAKE);
                self.record("gcs_hold", json!({}));
            }
        }
    }

    /// Enters a flight mode, with what the mode does (a pilot's switch, or a commanded one).
    pub fn enter_mode(&mut self, now: f64, mode: u32) {
        self.now = now;
        if self.flavour == Flavour::Px4 && mode == self.mode {
            // PX4 ignores a switch to the mode it is in: a Hold in AUTO.LOITER changes nothing.
            return;
        }
        self.mode = mode;
        let flying = self.flying();
        match (self.flavour, mode) {
            (Flavour::ArduPilot, copter::LAND) | (Flavour::Px4, px4::LAND) if flying => self.start_landing(),
            (Flavour::ArduPilot, copter::RTL) | (Flavour::Px4, px4::RTL) if flying => self.return_to_launch(),
            (Flavour::ArduPilot, copter::LOITER | copter::BRAKE) | (Flavour::Px4, px4::LOITER) => self.hold(),
            _ => {}
        }
        self.record("mode", json!({}));
    }

    /// A battery of `battery_s` seconds of flight, drained linearly while armed (0: none).
    pub fn with_battery(self, battery_s: f64) -> Self {
        Airframe { battery_s, ..self }
    }

    /// The battery left, %, if there is one.
    pub fn battery_pct(&self, now: f64) -> Option<f64> {
        let flying = self.armed_at.map_or(0.0, |armed| (now - armed).max(0.0));
        (self.battery_s > 0.0).then(|| (100.0 * (1.0 - (self.battery_used_s + flying) / self.battery_s)).max(0.0))
    }

    /// `MAV_CMD_REQUEST_MESSAGE`: AUTOPILOT_VERSION (148), with the board's unique id, as both
    /// autopilots give it.
    fn request_message(&mut self, c: &Command) -> Option<MavResult> {
        if c.params[0] as u32 != 148 {
            return Some(MavResult::MAV_RESULT_DENIED);
        }
        self.replies
            .push(MavMessage::AUTOPILOT_VERSION(AUTOPILOT_VERSION_DATA { uid: MOCK_BOARD_UID, ..Default::default() }));
        Some(MavResult::MAV_RESULT_ACCEPTED)
    }

    /// `MAV_CMD_BATTERY_RESET` (ArduPilot, after a swap): param 2 is the new battery's charge, %.
    fn battery_reset(&mut self, c: &Command) -> Option<MavResult> {
        if self.flavour != Flavour::ArduPilot || self.armed || !(0.0..=100.0).contains(&c.params[1]) {
            return Some(MavResult::MAV_RESULT_DENIED);
        }
        self.battery_used_s = (1.0 - f64::from(c.params[1]) / 100.0) * self.battery_s;
        self.record("battery-reset", json!({"pct": c.params[1]}));
        Some(MavResult::MAV_RESULT_ACCEPTED)
    }

    /// Disarms at once (a motor failure, or commanded).
    pub fn disarm(&mut self, now: f64, why: &str) {
        self.now = now;
        if self.armed {
            if let Some(armed) = self.armed_at {
                self.battery_used_s += now - armed;
            }
            if self.flavour == Flavour::Px4 {
                // PX4's SIH battery simulator refills on disarm.
                self.battery_used_s = 0.0;
            }
            self.armed = false;
            self.armed_at = None;
            self.record("disarm", json!({"why": why}));
        }
    }

    /// Altitude above home of an altitude in `frame`.
    fn relative(&self, alt: f64, frame: MavFrame) -> f64 {
        #[allow(deprecated)]
        match frame {
            MavFrame::MAV_FRAME_GLOBAL | MavFrame::MAV_FRAME_GLOBAL_INT => alt - self.home_amsl,
            _ => alt,
        }
    }

    fn fly_to(&mut self, lat: f64, lon: f64, rel_alt: f64) {
        let to = self.frame.to_enu(lat, lon, rel_alt);
        self.motion = self.motion.fly_to(self.now, to, self.flight);
        self.target = Some((lat, lon, rel_alt));
        self.returning = None;
        self.record("goto", json!({"target": {"lat": lat, "lon": lon, "alt": rel_alt}}));
    }

    fn start_landing(&mut self) {
        let now = self.now;
        let (pos, vel) = self.motion.state_at(now);
        let stop = if vel.norm() > 0.0 { self.motion.fly_to(now, pos, self.flight).state_at(now).0 } else { pos };
        self.motion = Motion::Hovering { at: stop }.vertical_to(now, 0.0, self.flight.descent_rate);
        self.target = None;
        self.record("land", json!({}));
    }

    fn hold(&mut self) {
        let now = self.now;
        let (pos, vel) = self.motion.state_at(now);
        let stop = pos + vel.scale(self.flight.braking(vel.norm()).0 / 2.0);
        if self.flying() {
            self.motion = self.motion.fly_to(now, stop, self.flight);
        }
        self.target = None;
        self.returning = None;
    }

    /// Both autopilots climb to their return altitude first if lower (ArduCopter's `RTL_ALT`, PX4's
    /// `RTL_RETURN_ALT`), stopping where they are, then fly home and land.
    fn return_to_launch(&mut self) {
        let now = self.now;
        let (pos, vel) = self.motion.state_at(now);
        let rtl_alt = self.rtl_altitude();
        if pos.up < rtl_alt - 0.5 {
            let stop = if vel.norm() > 0.0 { self.motion.fly_to(now, pos, self.flight).state_at(now).0 } else { pos };
            self.motion = Motion::Hovering { at: stop }.vertical_to(now, rtl_alt, self.flight.climb_rate);
            self.returning = Some(Return::Climbing);
        } else {
            self.motion = self.motion.fly_to(now, Enu::new(0.0, 0.0, pos.up), self.flight);
            self.returning = Some(Return::Home);
        }
        self.target = None;
        self.record("rtl", json!({"rtl_alt": rtl_alt}));
    }

    /// The return altitude, m above home: the autopilots' defaults.
    fn rtl_altitude(&self) -> f64 {
        match self.flavour {
            Flavour::ArduPilot => f64::from(RTL_ALT_CM) / 100.0,
            Flavour::Px4 => f64::from(RTL_RETURN_ALT_M),
        }
    }

    /// A parameter, as `PARAM_REQUEST_READ` asks for it: the few the agent reads.
    pub fn param(&self, name: &str) -> Option<f32> {
        match (self.flavour, name) {
            (Flavour::ArduPilot, "RTL_ALT") => Some(RTL_ALT_CM),
            (Flavour::Px4, "RTL_RETURN_ALT") => Some(RTL_RETURN_ALT_M),
            _ => None,
        }
    }

    /// Lets time pass until `now`: manoeuvres end, PX4 holds after its take-off, a return to
    /// launch lands, a landed vehicle disarms, and ArduCopter disarms when armed too long without
    /// a take-off.
    pub fn step(&mut self, now: f64) {
        self.now = now;
        let before = self.motion;
        self.motion = self.motion.settled(now);
        if self.motion != before {
            match (before, self.motion) {
                (Motion::Vertical { .. }, Motion::Hovering { .. }) if self.returning == Some(Return::Climbing) => {
                    let up = self.motion.state_at(now).0.up;
                    self.motion = self.motion.fly_to(now, Enu::new(0.0, 0.0, up), self.flight);
                    self.returning = Some(Return::Home);
                    self.record("rtl_climbed", json!({}));
                }
                (Motion::Vertical { .. }, Motion::Hovering { .. }) => {
                    if self.mode == px4::TAKEOFF && self.flavour == Flavour::Px4 {
                        self.mode = px4::LOITER;
                    }
                    self.record("airborne", json!({}));
                }
                (Motion::Flying { .. } | Motion::Onward { .. }, Motion::Hovering { .. }) => {
                    self.record("arrive", json!({}));
                    if self.returning.take().is_some() {
                        self.start_landing();
                    }
                }
                (_, Motion::Grounded { .. }) => {
                    self.landed_at = Some(now);
                    self.record("landed", json!({}));
                }
                _ => {}
            }
        }
        if self.armed && self.landed_at.is_some_and(|t| now - t >= LANDED_DISARM_S) {
            self.disarm(now, "landed");
        }
        let idle = self.armed_at.is_some_and(|t| now - t >= IDLE_DISARM_S);
        if self.armed && !self.took_off && idle {
            self.disarm(now, "no take-off within 10 s");
            if self.flavour == Flavour::ArduPilot {
                self.texts.push((MavSeverity::MAV_SEVERITY_INFO, "Disarming motors"));
            }
        }
    }

    /// The heartbeat, with system status CRITICAL when `critical`.
    pub fn heartbeat(&self, critical: bool) -> HEARTBEAT_DATA {
        let mut base_mode =
            MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | MavModeFlag::MAV_MODE_FLAG_STABILIZE_ENABLED;
        if self.armed {
            base_mode |= MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED;
        }
        HEARTBEAT_DATA {
            custom_mode: self.mode,
            mavtype: MavType::MAV_TYPE_QUADROTOR,
            autopilot: self.flavour.autopilot(),
            base_mode,
            system_status: if critical {
                MavState::MAV_STATE_CRITICAL
            } else if self.armed {
                MavState::MAV_STATE_ACTIVE
            } else {
                MavState::MAV_STATE_STANDBY
            },
            mavlink_version: 3,
        }
    }

    /// `battery_remaining` as the autopilots send it: whole percent, −1 for none.
    fn battery_remaining(&self, now: f64) -> i8 {
        self.battery_pct(now).map_or(-1, |p| p.ceil().clamp(0.0, 100.0) as i8)
    }

    /// How much PX4 has raised its home's altitude by, m: in the first seconds after a take-off it
    /// corrects it from its barometer and GPS (PX4 main's `HomePosition`; 0.9–1.5 m seen on SIH),
    /// so its height above home is then that much less than the height above the take-off point.
    /// ArduPilot keeps its home.
    fn home_correction(&self, now: f64) -> f64 {
        match (self.flavour, self.took_off_at) {
            (Flavour::Px4, Some(t)) if self.armed && now >= t + HOME_CORRECTION_AFTER_S => HOME_CORRECTION_M,
            _ => 0.0,
        }
    }

    /// Message `id` of the requested streams at `now`, if the vehicle has it to say.
    pub fn stream_message(&self, now: f64, id: u32) -> Option<MavMessage> {
        // The autopilot's clock: simulated time, as SITL's at a speed-up.
        let boot_ms = ((now * 1000.0) as u64 % u64::from(u32::MAX)) as u32;
        let (pos, vel) = self.motion.state_at(now);
        let (lat, lon) = self.frame.to_lat_lon(pos);
        let deg7 = |d: f64| (d * 1e7).round() as i32;
        let ready = now >= self.ready_after_s;
        Some(match id {
            33 => MavMessage::GLOBAL_POSITION_INT(if ready {
                GLOBAL_POSITION_INT_DATA {
                    time_boot_ms: boot_ms,
                    lat: deg7(lat),
                    lon: deg7(lon),
                    alt: ((self.home_amsl + pos.up) * 1000.0).round() as i32,
                    relative_alt: ((pos.up - self.home_correction(now)) * 1000.0).round() as i32,
                    vx: (vel.north * 100.0).round() as i16,
                    vy: (vel.east * 100.0).round() as i16,
                    vz: (-vel.up * 100.0).round() as i16,
                    hdg: u16::MAX,
                }
            } else {
                GLOBAL_POSITION_INT_DATA { time_boot_ms: boot_ms, hdg: u16::MAX, ..Default::default() }
            }),
            242 if ready => MavMessage::HOME_POSITION(HOME_POSITION_DATA {
                latitude: deg7(self.home.lat),
                longitude: deg7(self.home.lon),
                altitude: ((self.home_amsl + self.home_correction(now)) * 1000.0).round() as i32,
                q: [1.0, 0.0, 0.0, 0.0],
                ..Default::default()
            }),
            1 => MavMessage::SYS_STATUS(SYS_STATUS_DATA {
                battery_remaining: self.battery_remaining(now),
                ..Default::default()
            }),
            147 => MavMessage::BATTERY_STATUS(BATTERY_STATUS_DATA {
                id: 0,
                battery_remaining: self.battery_remaining(now),
                current_consumed: -1,
                energy_consumed: -1,
                current_battery: -1,
                voltages: [u16::MAX; 10],
                ..Default::default()
            }),
            245 => MavMessage::EXTENDED_SYS_STATE(EXTENDED_SYS_STATE_DATA {
                vtol_state: MavVtolState::MAV_VTOL_STATE_UNDEFINED,
                landed_state: match self.motion {
                    Motion::Grounded { .. } => MavLandedState::MAV_LANDED_STATE_ON_GROUND,
                    Motion::Vertical { to_up, .. } if to_up <= 0.0 => MavLandedState::MAV_LANDED_STATE_LANDING,
                    Motion::Vertical { .. } => MavLandedState::MAV_LANDED_STATE_TAKEOFF,
                    _ => MavLandedState::MAV_LANDED_STATE_IN_AIR,
                },
            }),
            87 => {
                let (lat, lon, alt) = match self.old_target_until {
                    Some((old, until)) if now < until => old,
                    _ => self.target?,
                };
                // PX4 sends its setpoint's altitude AMSL (MAV_FRAME_GLOBAL_INT, as the float it was
                // given), ArduPilot above home.
                #[allow(deprecated)]
                let (alt, coordinate_frame) = match self.flavour {
                    Flavour::Px4 => ((self.home_amsl + alt) as f32, MavFrame::MAV_FRAME_GLOBAL_INT),
                    Flavour::ArduPilot => (alt as f32, MavFrame::MAV_FRAME_GLOBAL_RELATIVE_ALT),
                };
                MavMessage::POSITION_TARGET_GLOBAL_INT(POSITION_TARGET_GLOBAL_INT_DATA {
                    time_boot_ms: boot_ms,
                    lat_int: deg7(lat),
                    lon_int: deg7(lon),
                    alt,
                    type_mask: PositionTargetTypemask::from_bits_truncate(0x0DF8),
                    coordinate_frame,
                    ..Default::default()
                })
            }
            _ => return None,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use MavResult::*;

    const HOME: GeoPoint = GeoPoint { lat: 39.366, lon: 22.928, alt: Some(85.0) };

    fn airframe(flavour: Flavour) -> Airframe {
        let default_speed = if flavour == Flavour::ArduPilot { 10.0 } else { 5.0 };
        Airframe::new(flavour, HOME, FlightModel::default(), default_speed, 2.0)
    }

    fn cmd(command: MavCmd, params: [f32; 7]) -> Command {
        Command::long(command, params)
    }

    fn arm() -> Command {
        cmd(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    }

    fn mode(flavour: Flavour, custom: u32) -> Command {
        let p = match flavour {
            Flavour::ArduPilot => [1.0, custom as f32, 0.0, 0.0, 0.0, 0.0, 0.0],
            Flavour::Px4 => {
                let (main, sub) = px4::split(custom);
                [1.0, main as f32, sub as f32, 0.0, 0.0, 0.0, 0.0]
            }
        };
        cmd(MavCmd::MAV_CMD_DO_SET_MODE, p)
    }

    fn takeoff(alt: f32) -> Command {
        cmd(MavCmd::MAV_CMD_NAV_TAKEOFF, [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, alt])
    }

    fn events(a: &mut Airframe) -> Vec<String> {
        a.drain().0.iter().map(|l| l["event"].as_str().unwrap().to_string()).collect()
    }

    /// An ArduCopter climbed to 20 m in GUIDED at `t` = 10 + the climb.
    fn ardupilot_in_the_air() -> (Airframe, f64) {
        let mut a = airframe(Flavour::ArduPilot);
        assert_eq!(a.execute(3.0, &mode(Flavour::ArduPilot, copter::GUIDED)), Some(MAV_RESULT_ACCEPTED));
        assert_eq!(a.execute(3.0, &arm()), Some(MAV_RESULT_ACCEPTED));
        assert_eq!(a.execute(3.0, &takeoff(20.0)), Some(MAV_RESULT_ACCEPTED));
        let up = 3.0 + 20.0 / FlightModel::default().climb_rate + 0.1;
        a.step(up);
        (a, up)
    }

    #[test]
    fn arming_is_refused_with_a_reason_until_there_is_a_position_fix() {
        for flavour in [Flavour::ArduPilot, Flavour::Px4] {
            let mut a = airframe(flavour);
            assert_eq!(a.execute(1.0, &arm()), Some(MAV_RESULT_FAILED));
            let (_, texts) = a.drain();
            assert_eq!(texts.len(), 1);
            assert_eq!(texts[0].0, MavSeverity::MAV_SEVERITY_CRITICAL);
            assert!(!a.armed());
            assert_eq!(a.execute(2.5, &arm()), Some(MAV_RESULT_ACCEPTED));
            assert!(a.armed());
            assert_eq!(a.execute(2.6, &arm()), Some(MAV_RESULT_ACCEPTED), "arming an armed vehicle is fine");
        }
    }

    #[test]
    fn ardupilot_arms_only_in_an_armable_mode_and_disarms_without_a_take_off() {
        let mut a = airframe(Flavour::ArduPilot);
        a.execute(3.0, &mode(Flavour::ArduPilot, copter::AUTO));
        assert_eq!(a.execute(3.0, &arm()), Some(MAV_RESULT_FAILED));
        assert_eq!(a.drain().1, vec![(MavSeverity::MAV_SEVERITY_CRITICAL, "Arm: Mode not armable")]);
        a.execute(3.0, &mode(Flavour::ArduPilot, copter::GUIDED));
        assert_eq!(a.execute(3.0, &arm()), Some(MAV_RESULT_ACCEPTED));
        assert_eq!(a.drain().1, vec![(MavSeverity::MAV_SEVERITY_INFO, "Arming motors")]);
        a.step(12.9);
        assert!(a.armed());
        a.step(13.0);
        assert!(!a.armed(), "disarmed 10 s after arming without a take-off");
    }

    #[test]
    fn ardupilot_takes_off_only_in_guided_and_refuses_a_second_take_off() {
        let mut a = airframe(Flavour::ArduPilot);
        a.execute(3.0, &arm());
        assert_eq!(a.execute(3.0, &takeoff(20.0)), Some(MAV_RESULT_FAILED), "STABILIZE");
        let (mut a, up) = ardupilot_in_the_air();
        assert!(events(&mut a).contains(&"airborne".to_string()));
        assert!((a.position(up).2 - 20.0).abs() < 1e-6);
        assert_eq!(a.execute(up, &takeoff(20.0)), Some(MAV_RESULT_FAILED), "already flying");
    }

    #[test]
    fn px4_does_not_answer_a_take_off_resent_during_the_climb_and_holds_once_up() {
        let mut a = airframe(Flavour::Px4);
        a.execute(3.0, &arm());
        assert_eq!(a.execute(3.0, &takeoff(85.0)), Some(MAV_RESULT_DENIED), "PX4 takes AMSL: 0 m above home");
        assert_eq!(a.execute(3.0, &takeoff(105.0)), Some(MAV_RESULT_ACCEPTED));
        assert_eq!(a.mode(), px4::TAKEOFF);
        assert_eq!(a.execute(4.0, &takeoff(105.0)), None);
        a.step(30.0);
        assert_eq!(a.mode(), px4::LOITER);
        assert_eq!(a.execute(30.0, &takeoff(105.0)), Some(MAV_RESULT_ACCEPTED), "accepted once hovering");
    }

    #[test]
    fn ardupilot_takes_position_targets_only_in_guided_and_starts_them_at_wpnav_speed() {
        let (mut a, up) = ardupilot_in_the_air();
        let speed = cmd(MavCmd::MAV_CMD_DO_CHANGE_SPEED, [1.0, 4.0, -1.0, 0.0, 0.0, 0.0, 0.0]);
        assert_eq!(a.execute(up, &speed), Some(MAV_RESULT_ACCEPTED));
        assert_eq!(a.cruise_speed(), 4.0);
        a.drain();
        a.position_target(up, 39.3665, 22.928, 20.0, MavFrame::MAV_FRAME_GLOBAL_RELATIVE_ALT);
        assert_eq!(a.cruise_speed(), 10.0, "the waypoint sub-mode starts from WPNAV_SPEED");
        assert_eq!(events(&mut a), ["speed", "goto"]);
        assert!(a.stream_message(up, 87).is_some(), "the target is echoed");
        a.execute(up, &speed);
        a.position_target(up + 1.0, 39.3666, 22.928, 20.0, MavFrame::MAV_FRAME_GLOBAL_RELATIVE_ALT);
        assert_eq!(a.cruise_speed(), 4.0, "only the first target resets the speed");
        a.execute(up + 1.0, &mode(Flavour::ArduPilot, copter::LOITER));
        a.drain();
        a.position_target(up + 2.0, 39.3667, 22.928, 20.0, MavFrame::MAV_FRAME_GLOBAL_RELATIVE_ALT);
        assert_eq!(events(&mut a), ["target_ignored"]);
    }

    #[test]
    fn px4_repositions_only_by_command_int_and_ignores_a_switch_to_its_own_mode() {
        let mut a = airframe(Flavour::Px4);
        a.execute(3.0, &arm());
        a.execute(3.0, &takeoff(105.0));
        a.step(30.0);
        #[allow(deprecated)]
        let to = Command {
            command: MavCmd::MAV_CMD_DO_REPOSITION,
            params: [4.0, 1.0, f32::NAN, f32::NAN, 0.0, 0.0, 0.0],
            int: Some((393_665_000, 229_280_000, 105.0, MavFrame::MAV_FRAME_GLOBAL_INT)),
        };
        assert_eq!(a.execute(30.0, &Command { int: None, ..to.clone() }), Some(MAV_RESULT_COMMAND_INT_ONLY));
        let global = Command { int: Some((393_665_000, 229_280_000, 105.0, MavFrame::MAV_FRAME_GLOBAL)), ..to.clone() };
        assert_eq!(a.execute(30.0, &global), Some(MAV_RESULT_COMMAND_UNSUPPORTED_MAV_FRAME), "as PX4 main (2026)");
        assert_eq!(a.execute(30.0, &to), Some(MAV_RESULT_ACCEPTED));
        assert_eq!((a.mode(), a.cruise_speed()), (px4::LOITER, 4.0));
        let leg = 0.0005f64.to_radians() * 6_371_000.0;
        assert!(a.motion().ends_at().is_some_and(|t| t > 30.0 + leg / 4.0), "flies the leg at 4 m/s");
        a.drain();
        a.execute(31.0, &mode(Flavour::Px4, px4::LOITER));
        assert!(events(&mut a).is_empty(), "a Hold in AUTO.LOITER changes nothing");
        assert!(a.motion().ends_at().is_some_and(|t| t > 40.0), "still flying there");
    }

    #[test]
    fn a_return_to_launch_lands_and_disarms_by_itself() {
        let (mut a, up) = ardupilot_in_the_air();
        a.position_target(up, 39.3665, 22.928, 20.0, MavFrame::MAV_FRAME_GLOBAL_RELATIVE_ALT);
        a.step(up + 60.0);
        assert_eq!(a.execute(up + 60.0, &mode(Flavour::ArduPilot, copter::RTL)), Some(MAV_RESULT_ACCEPTED));
        let mut t = up + 60.0;
        while a.armed() && t < up + 300.0 {
            t += 0.5;
            a.step(t);
        }
        assert!(!a.armed(), "disarmed after landing");
        let (lat, lon, alt, _) = a.position(t);
        assert!((lat - HOME.lat).abs() < 1e-7 && (lon - HOME.lon).abs() < 1e-7 && alt.abs() < 1e-9, "at home");
        let seen = events(&mut a);
        for e in ["rtl", "arrive", "land", "landed", "disarm"] {
            assert!(seen.contains(&e.to_string()), "{e} in {seen:?}");
        }
    }

    #[test]
    fn a_flying_vehicle_refuses_a_disarm_unless_forced_and_unknown_commands_are_unsupported() {
        let (mut a, up) = ardupilot_in_the_air();
        let disarm = cmd(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, [0.0; 7]);
        assert_eq!(a.execute(up, &disarm), Some(MAV_RESULT_FAILED));
        let forced = cmd(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, [0.0, FORCE_DISARM, 0.0, 0.0, 0.0, 0.0, 0.0]);
        assert_eq!(a.execute(up, &forced), Some(MAV_RESULT_ACCEPTED));
        assert!(!a.armed());
        assert_eq!(a.execute(up, &cmd(MavCmd::MAV_CMD_DO_FLIGHTTERMINATION, [0.0; 7])), Some(MAV_RESULT_UNSUPPORTED));
        assert_eq!(a.execute(up, &mode(Flavour::ArduPilot, 99)), Some(MAV_RESULT_UNSUPPORTED), "no such mode");
    }

    #[test]
    fn the_commands_are_those_handled() {
        let all: Vec<MavCmd> = commands().collect();
        assert_eq!(all.len(), HANDLERS.len());
        assert!(all.contains(&MavCmd::MAV_CMD_DO_REPOSITION) && all.contains(&MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL));
        let mut a = airframe(Flavour::Px4);
        for command in all {
            // Mode 4/3 is PX4's AUTO.LOITER: a mode it knows, so DO_SET_MODE is judged on it.
            let answer = a.execute(3.0, &cmd(command, [1.0, 4.0, 3.0, 0.0, 0.0, 0.0, 0.0]));
            assert_ne!(answer, Some(MAV_RESULT_UNSUPPORTED), "{command:?} is handled");
        }
    }

    #[test]
    fn streams_are_what_was_requested_and_say_nothing_before_the_fix() {
        let mut a = airframe(Flavour::ArduPilot);
        let interval = |id: f32, us: f32| cmd(MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL, [id, us, 0.0, 0.0, 0.0, 0.0, 0.0]);
        a.execute(0.0, &interval(33.0, 100_000.0));
        a.execute(0.0, &interval(242.0, 0.0));
        a.execute(0.0, &interval(245.0, 1.0));
        assert_eq!(a.streams().get(&33), Some(&Duration::from_millis(100)));
        assert_eq!(a.streams().get(&242), Some(&Duration::from_secs(1)), "0: the default rate");
        assert_eq!(a.streams().get(&245), Some(&Duration::from_millis(10)), "at most 100 Hz");
        a.execute(0.0, &interval(245.0, -1.0));
        assert!(!a.streams().contains_key(&245), "-1: stopped");
        assert!(matches!(a.stream_message(1.0, 33), Some(MavMessage::GLOBAL_POSITION_INT(p)) if p.lat == 0));
        assert!(a.stream_message(1.0, 242).is_none(), "no home before the fix");
        assert!(matches!(a.stream_message(2.0, 33), Some(MavMessage::GLOBAL_POSITION_INT(p)) if p.lat != 0));
        assert!(a.stream_message(2.0, 87).is_none(), "no target yet");
    }
}
