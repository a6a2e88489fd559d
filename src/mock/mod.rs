//! The mock autopilot: the vehicle side of MAVLink, in PX4 or ArduPilot flavour, flying the shared
//! flight model ([`Motion`]) in scaled real time. The daemon's integration tests fly against it over
//! real sockets, and users can try the daemon with it in two terminals.
//!
//! It answers the way the real autopilots do where the agent depends on it: ArduPilot ignores a
//! position target outside GUIDED; arming is refused (FAILED plus a STATUSTEXT) until it has a
//! position fix; ArduCopter disarms ~10 s after arming without a take-off; both disarm after landing;
//! PX4 switches to AUTO.LOITER after a take-off or a reposition. It streams what was requested with
//! `MAV_CMD_SET_MESSAGE_INTERVAL`, writes its flown track as JSON lines, and plays [`Faults`].

pub mod faults;

use std::collections::HashMap;
use std::fs::File;
use std::io::{BufWriter, Write as _};
use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use tokio::time::Instant;

use mavlink::dialects::ardupilotmega::{
    COMMAND_ACK_DATA, COMMAND_LONG_DATA, EXTENDED_SYS_STATE_DATA, GLOBAL_POSITION_INT_DATA, HEARTBEAT_DATA,
    HOME_POSITION_DATA, MavAutopilot, MavCmd, MavFrame, MavLandedState, MavMessage, MavModeFlag, MavResult,
    MavSeverity, MavState, MavType, MavVtolState, POSITION_TARGET_GLOBAL_INT_DATA, PositionTargetTypemask,
    STATUSTEXT_DATA,
};
use rand::rngs::ChaCha8Rng;
use rand::{RngExt, SeedableRng};
use serde_json::json;

use crate::flight::FlightModel;
use crate::geo::{Enu, LocalFrame};
use crate::motion::Motion;
use crate::plan::GeoPoint;
use crate::vehicle::mavlink::link::{Endpoint, Link};
use crate::vehicle::mavlink::{COMPANION_COMPONENT, Flavour, flavour::copter, flavour::px4};
pub use faults::Faults;

/// How the mock is set up (the `staygo-mock-autopilot` flags).
#[derive(Debug, Clone)]
pub struct MockConfig {
    pub flavour: Flavour,
    /// Connection string to listen on, e.g. `udpin:127.0.0.1:14540` (port 0 picks a free one).
    pub listen: String,
    /// Simulated seconds per real second.
    pub speedup: f64,
    /// Home, with its altitude AMSL.
    pub home: GeoPoint,
    pub system_id: u8,
    pub flight: FlightModel,
    /// Simulated seconds after start until the position fix and home are there.
    pub ready_after_s: f64,
    /// Where to write the flown track (JSON lines).
    pub track: Option<PathBuf>,
    pub faults: Faults,
    /// Seed of the packet-drop fault.
    pub seed: u64,
    /// Play a ground station: send `MAV_CMD_MISSION_START` to the companion this many real seconds
    /// after its first heartbeat.
    pub mission_start_after_s: Option<f64>,
    /// Send it again every this many real seconds (a ground station operator pressing "start"
    /// again).
    pub mission_start_every_s: Option<f64>,
    /// The system id that ground station sends from.
    pub gcs_system_id: u8,
    /// MAVLink 2 signing key file (the agent's must hold the same secret).
    pub signing_key: Option<PathBuf>,
}

impl MockConfig {
    /// The horizontal speed the autopilot flies at unless told otherwise: ArduCopter's
    /// WPNAV_SPEED default (10 m/s), PX4's MPC_XY_CRUISE default (5 m/s). Not the agent's 4 m/s, so
    /// that a speed the agent failed to set shows.
    pub fn default_speed(&self) -> f64 {
        match self.flavour {
            Flavour::ArduPilot => 10.0,
            Flavour::Px4 => 5.0,
        }
    }
}

/// The ground station the mock plays when it sends a mission start.
pub const GCS_SYSTEM: u8 = 255;
/// How long the mock's ground station waits for its mission start to be accepted before sending
/// it again, real time.
const START_RETRY: Duration = Duration::from_secs(1);
/// The other system of the hostile-traffic faults.
const OTHER_SYSTEM: u8 = 42;
const GCS_COMPONENT: u8 = 190;

/// ArduCopter's disarm delay after arming without a take-off, simulated seconds.
const ARDUPILOT_IDLE_DISARM_S: f64 = 10.0;
/// Delay before disarming once landed, simulated seconds.
const LANDED_DISARM_S: f64 = 1.0;

/// Everything the mock vehicle is doing.
struct Mock {
    cfg: MockConfig,
    link: Link,
    frame: LocalFrame,
    home_amsl: f64,
    started: Instant,
    flight: FlightModel,
    motion: Motion,
    armed: bool,
    armed_at: Option<f64>,
    first_armed_at: Option<f64>,
    took_off: bool,
    landed_at: Option<f64>,
    returning: bool,
    mode: u32,
    /// The position target being flown to, for ArduPilot's POSITION_TARGET_GLOBAL_INT echo.
    target: Option<(f64, f64, f64)>,
    streams: HashMap<u32, (Duration, Instant)>,
    next_heartbeat: Instant,
    companion_seen: Option<Instant>,
    mission_start_sent: bool,
    next_mission_start: Option<Instant>,
    /// When the last mission start was sent, until one is accepted.
    start_unaccepted: Option<Instant>,
    deny_left: Vec<u32>,
    lose_left: Vec<u32>,
    gcs_holds_done: Vec<bool>,
    /// ArduCopter's GUIDED is in its waypoint sub-mode (a position target came since take-off).
    guided_wp: bool,
    mode_changes_done: Vec<bool>,
    disarms_done: Vec<bool>,
    rng: ChaCha8Rng,
    track: Option<BufWriter<File>>,
    last_sample: f64,
}

/// Runs the mock until `shutdown` resolves. `on_listening` is told the bound address (for a
/// `udpin` link) before anything else happens.
pub async fn run(
    cfg: MockConfig,
    on_listening: impl FnOnce(Option<SocketAddr>),
    shutdown: impl std::future::Future<Output = ()>,
) -> Result<(), String> {
    let endpoint = Endpoint::parse(&cfg.listen).map_err(|e| e.to_string())?;
    let key = match &cfg.signing_key {
        Some(path) => Some(crate::vehicle::mavlink::signing::load_key(path)?),
        None => None,
    };
    let link = Link::open(&endpoint, cfg.system_id, 1, key).await.map_err(|e| e.to_string())?;
    // The track exists (empty) before anyone is told where to connect.
    let track = match &cfg.track {
        Some(path) => Some(BufWriter::new(File::create(path).map_err(|e| format!("{}: {e}", path.display()))?)),
        None => None,
    };
    on_listening(link.local_addr());
    let now = Instant::now();
    let mut mock = Mock {
        frame: LocalFrame::new(cfg.home.lat, cfg.home.lon),
        home_amsl: cfg.home.alt.unwrap_or(0.0),
        started: now,
        flight: FlightModel { cruise_speed: cfg.default_speed(), ..cfg.flight },
        motion: Motion::Grounded { at: Enu::default() },
        armed: false,
        armed_at: None,
        first_armed_at: None,
        took_off: false,
        landed_at: None,
        returning: false,
        mode: match cfg.flavour {
            Flavour::ArduPilot => copter::STABILIZE,
            Flavour::Px4 => px4::LOITER,
        },
        target: None,
        streams: HashMap::new(),
        next_heartbeat: now,
        companion_seen: None,
        mission_start_sent: false,
        next_mission_start: None,
        start_unaccepted: None,
        deny_left: cfg.faults.deny.iter().map(|d| d.count).collect(),
        lose_left: cfg.faults.lose_ack.iter().map(|d| d.count).collect(),
        gcs_holds_done: vec![false; cfg.faults.gcs_hold.len()],
        guided_wp: false,
        mode_changes_done: vec![false; cfg.faults.mode_change.len()],
        disarms_done: vec![false; cfg.faults.disarm.len()],
        rng: ChaCha8Rng::seed_from_u64(cfg.seed),
        track,
        last_sample: f64::NEG_INFINITY,
        link,
        cfg,
    };
    let mut messages = mock.link.subscribe();
    let mut tick = tokio::time::interval(Duration::from_millis(20));
    tokio::pin!(shutdown);
    loop {
        tokio::select! {
            _ = &mut shutdown => break,
            m = messages.recv() => match m {
                Ok((header, msg)) => mock.receive(u8::try_from(header.system_id).unwrap_or(0), header.component_id, msg).await,
                Err(tokio::sync::broadcast::error::RecvError::Lagged(_)) => {}
                Err(tokio::sync::broadcast::error::RecvError::Closed) => break,
            },
            _ = tick.tick() => mock.step().await,
        }
    }
    mock.flush_track();
    Ok(())
}

impl Mock {
    fn now(&self) -> f64 {
        self.started.elapsed().as_secs_f64() * self.cfg.speedup
    }

    fn ready(&self) -> bool {
        self.now() >= self.cfg.ready_after_s
    }

    fn since_armed(&self) -> Option<f64> {
        self.first_armed_at.map(|t| self.now() - t)
    }

    fn mode_name(&self) -> String {
        self.cfg.flavour.mode_name(self.mode)
    }

    fn record(&mut self, event: &str, extra: serde_json::Value) {
        let t = self.now();
        let (pos, vel) = self.motion.state_at(t);
        let (lat, lon) = self.frame.to_lat_lon(pos);
        let mut line = json!({
            "t": (t * 1000.0).round() / 1000.0, "event": event, "lat": lat, "lon": lon,
            "alt": (pos.up * 1000.0).round() / 1000.0, "speed": (vel.norm() * 1000.0).round() / 1000.0,
            "mode": self.mode_name(), "armed": self.armed,
        });
        if let (Some(obj), serde_json::Value::Object(more)) = (line.as_object_mut(), extra) {
            obj.extend(more);
        }
        if let Some(w) = &mut self.track {
            // Flushed per line: the track is read while the mock runs, and it may be killed.
            let _ = writeln!(w, "{line}").and_then(|()| w.flush());
        }
    }

    fn flush_track(&mut self) {
        if let Some(w) = &mut self.track {
            let _ = w.flush();
        }
    }

    /// Sends unless the drop fault eats the packet.
    async fn send(&mut self, msg: MavMessage) {
        if self.cfg.faults.drop > 0.0 && self.rng.random::<f64>() < self.cfg.faults.drop {
            return;
        }
        if let Err(e) = self.link.send(&msg).await {
            tracing::debug!(error = %e, "not sent");
        }
    }

    async fn status_text(&mut self, severity: MavSeverity, text: &str) {
        self.send(MavMessage::STATUSTEXT(STATUSTEXT_DATA { severity, text: text.into() })).await;
    }

    async fn receive(&mut self, from_sys: u8, from_comp: u8, msg: MavMessage) {
        if self.cfg.faults.drop > 0.0 && self.rng.random::<f64>() < self.cfg.faults.drop {
            return;
        }
        let ours = |target: u8| target == self.cfg.system_id || target == 0;
        match msg {
            MavMessage::HEARTBEAT(_) if from_comp == COMPANION_COMPONENT => {
                self.companion_seen.get_or_insert_with(Instant::now);
            }
            MavMessage::STATUSTEXT(t) if from_comp == COMPANION_COMPONENT => {
                // What a ground station would show in its message list.
                let text = t.text.to_str().unwrap_or("").trim_end_matches('\0').to_string();
                self.record("companion_text", json!({"text": text, "severity": format!("{:?}", t.severity)}));
            }
            MavMessage::COMMAND_ACK(a) if a.command == MavCmd::MAV_CMD_MISSION_START => {
                if a.result == MavResult::MAV_RESULT_ACCEPTED {
                    self.start_unaccepted = None;
                }
                self.record("mission_start_ack", json!({"result": format!("{:?}", a.result)}));
            }
            MavMessage::COMMAND_LONG(c) if ours(c.target_system) && c.command != MavCmd::MAV_CMD_MISSION_START => {
                let p = [c.param1, c.param2, c.param3, c.param4, c.param5, c.param6, c.param7];
                self.command(c.command, p, None).await;
            }
            MavMessage::COMMAND_INT(c) if ours(c.target_system) => {
                let p = [c.param1, c.param2, c.param3, c.param4, f32::NAN, f32::NAN, f32::NAN];
                self.command(c.command, p, Some((c.x, c.y, c.z, c.frame))).await;
            }
            MavMessage::SET_POSITION_TARGET_GLOBAL_INT(t) if ours(t.target_system) => {
                self.position_target(
                    f64::from(t.lat_int) * 1e-7,
                    f64::from(t.lon_int) * 1e-7,
                    f64::from(t.alt),
                    t.coordinate_frame,
                );
            }
            _ => tracing::trace!(from_sys, "ignored"),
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

    fn flying(&self) -> bool {
        self.armed && self.took_off && !self.motion.is_grounded() && self.landed_at.is_none()
    }

    fn fly_to(&mut self, lat: f64, lon: f64, rel_alt: f64) {
        let now = self.now();
        let to = self.frame.to_enu(lat, lon, rel_alt);
        self.motion = self.motion.fly_to(now, to, self.flight);
        self.target = Some((lat, lon, rel_alt));
        self.returning = false;
        self.record("goto", json!({"target": {"lat": lat, "lon": lon, "alt": rel_alt}}));
    }

    /// ArduPilot takes a position target only in GUIDED, while flying; PX4 only in OFFBOARD, which
    /// the agent never uses.
    fn position_target(&mut self, lat: f64, lon: f64, alt: f64, frame: MavFrame) {
        if self.cfg.flavour != Flavour::ArduPilot || self.mode != copter::GUIDED || !self.flying() {
            self.record("target_ignored", json!({"target": {"lat": lat, "lon": lon}}));
            return;
        }
        if !self.guided_wp {
            // ArduCopter leaves the take-off sub-mode for the waypoint one, whose controller starts
            // again from WPNAV_SPEED: a DO_CHANGE_SPEED sent before the first target is lost.
            self.guided_wp = true;
            self.flight.cruise_speed = self.cfg.default_speed();
            self.record("speed", json!({"cruise_speed": self.flight.cruise_speed, "why": "guided waypoint sub-mode"}));
        }
        let rel = self.relative(alt, frame);
        self.fly_to(lat, lon, rel);
    }

    /// A ground station's Hold (QGroundControl's pause): PX4 is sent to hold where it is — a
    /// reposition in the AUTO.LOITER it is already in, so only its position target shows it;
    /// ArduCopter is switched to BRAKE.
    fn gcs_hold(&mut self) {
        match self.cfg.flavour {
            Flavour::Px4 => {
                self.hold();
                let now = self.now();
                let stop = self.motion.ends_at().map_or(self.motion.state_at(now).0, |end| self.motion.state_at(end).0);
                let (lat, lon) = self.frame.to_lat_lon(stop);
                self.target = Some((lat, lon, stop.up));
                self.record("gcs_hold", json!({"target": {"lat": lat, "lon": lon}}));
            }
            Flavour::ArduPilot => {
                self.enter_mode(copter::BRAKE);
                self.record("gcs_hold", json!({}));
            }
        }
    }

    fn start_landing(&mut self) {
        let now = self.now();
        let (pos, vel) = self.motion.state_at(now);
        let stop = if vel.norm() > 0.0 { self.motion.fly_to(now, pos, self.flight).state_at(now).0 } else { pos };
        self.motion = Motion::Hovering { at: stop }.vertical_to(now, 0.0, self.flight.descent_rate);
        self.target = None;
        self.record("land", json!({}));
    }

    fn hold(&mut self) {
        let now = self.now();
        let (pos, vel) = self.motion.state_at(now);
        let stop = pos + vel.scale(self.flight.braking(vel.norm()).0 / 2.0);
        if self.flying() {
            self.motion = self.motion.fly_to(now, stop, self.flight);
        }
        self.target = None;
        self.returning = false;
    }

    fn return_to_launch(&mut self) {
        let now = self.now();
        let up = self.motion.state_at(now).0.up;
        self.motion = self.motion.fly_to(now, Enu::new(0.0, 0.0, up), self.flight);
        self.returning = true;
        self.target = None;
        self.record("rtl", json!({}));
    }

    /// Enters a flight mode, with what the mode does.
    fn enter_mode(&mut self, mode: u32) {
        if self.cfg.flavour == Flavour::Px4 && mode == self.mode {
            // PX4 ignores a switch to the mode it is in: a Hold in AUTO.LOITER changes nothing.
            return;
        }
        self.mode = mode;
        let flying = self.flying();
        match (self.cfg.flavour, mode) {
            (Flavour::ArduPilot, copter::LAND) | (Flavour::Px4, px4::LAND) if flying => self.start_landing(),
            (Flavour::ArduPilot, copter::RTL) | (Flavour::Px4, px4::RTL) if flying => self.return_to_launch(),
            (Flavour::ArduPilot, copter::LOITER | copter::BRAKE) | (Flavour::Px4, px4::LOITER) => self.hold(),
            _ => {}
        }
        self.record("mode", json!({}));
    }

    async fn command(&mut self, command: MavCmd, p: [f32; 7], int: Option<(i32, i32, f32, MavFrame)>) {
        let name = format!("{command:?}");
        if self.cfg.faults.ignore.iter().any(|i| i.command == name) {
            self.record("command_ignored", json!({"command": name}));
            return;
        }
        let climbing = matches!(self.motion, Motion::Vertical { to_up, .. } if to_up > 0.0);
        if self.cfg.flavour == Flavour::Px4 && command == MavCmd::MAV_CMD_NAV_TAKEOFF && self.took_off && climbing {
            // PX4 does not answer a take-off sent again during the climb (seen on SITL).
            self.record("command_unanswered", json!({"command": name}));
            return;
        }
        let denied = self.cfg.faults.deny.iter().position(|d| d.command == name).filter(|&i| self.deny_left[i] > 0);
        let result = match denied {
            Some(i) => {
                self.deny_left[i] -= 1;
                faults::parse_result(&self.cfg.faults.deny[i].result).unwrap_or(MavResult::MAV_RESULT_DENIED)
            }
            None => self.execute(command, p, int).await,
        };
        self.record("command", json!({"command": name, "result": format!("{result:?}")}));
        let lost = self.cfg.faults.lose_ack.iter().position(|l| l.command == name).filter(|&i| self.lose_left[i] > 0);
        if let Some(i) = lost {
            self.lose_left[i] -= 1;
            self.record("ack_lost", json!({"command": name}));
            return;
        }
        self.send(MavMessage::COMMAND_ACK(COMMAND_ACK_DATA { command, result })).await;
    }

    async fn execute(&mut self, command: MavCmd, p: [f32; 7], int: Option<(i32, i32, f32, MavFrame)>) -> MavResult {
        use MavResult::*;
        let flavour = self.cfg.flavour;
        match command {
            MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL => {
                let id = p[0] as u32;
                if p[1] < 0.0 {
                    self.streams.remove(&id);
                } else {
                    let us = if p[1] == 0.0 { 1e6 } else { f64::from(p[1]) };
                    self.streams.insert(id, (Duration::from_secs_f64(us.max(1e4) / 1e6), Instant::now()));
                }
                MAV_RESULT_ACCEPTED
            }
            MavCmd::MAV_CMD_DO_SET_MODE => {
                let mode = match flavour {
                    Flavour::ArduPilot => p[1] as u32,
                    Flavour::Px4 => px4::mode(p[1] as u32, p[2] as u32),
                };
                if flavour.parse_mode(&flavour.mode_name(mode)).is_none() {
                    return MAV_RESULT_UNSUPPORTED;
                }
                self.enter_mode(mode);
                MAV_RESULT_ACCEPTED
            }
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM if p[0] >= 0.5 => {
                if self.armed {
                    return MAV_RESULT_ACCEPTED;
                }
                if !self.ready() {
                    let text = match flavour {
                        Flavour::ArduPilot => "PreArm: Need 3D Fix",
                        Flavour::Px4 => "Preflight Fail: No valid position estimate",
                    };
                    self.status_text(MavSeverity::MAV_SEVERITY_CRITICAL, text).await;
                    return MAV_RESULT_FAILED;
                }
                if flavour == Flavour::ArduPilot
                    && !matches!(self.mode, copter::GUIDED | copter::LOITER | copter::STABILIZE)
                {
                    self.status_text(MavSeverity::MAV_SEVERITY_CRITICAL, "Arm: Mode not armable").await;
                    return MAV_RESULT_FAILED;
                }
                let now = self.now();
                if flavour == Flavour::ArduPilot {
                    // ArduCopter announces it, at INFO: it explains no refusal that follows.
                    self.status_text(MavSeverity::MAV_SEVERITY_INFO, "Arming motors").await;
                }
                self.armed = true;
                self.armed_at = Some(now);
                self.first_armed_at.get_or_insert(now);
                self.took_off = false;
                self.landed_at = None;
                self.record("arm", json!({}));
                MAV_RESULT_ACCEPTED
            }
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM => {
                if self.flying() && p[1] != 21196.0 {
                    return MAV_RESULT_FAILED;
                }
                self.disarm("commanded");
                MAV_RESULT_ACCEPTED
            }
            MavCmd::MAV_CMD_NAV_TAKEOFF => {
                // A take-off once off the ground: ArduCopter refuses it ("already flying"), PX4
                // accepts it once hovering (a resent one during the climb it does not answer:
                // see `command`).
                if self.armed && self.took_off && self.landed_at.is_none() {
                    return if flavour == Flavour::Px4 { MAV_RESULT_ACCEPTED } else { MAV_RESULT_FAILED };
                }
                if !self.armed || !self.motion.is_grounded() {
                    return MAV_RESULT_FAILED;
                }
                if flavour == Flavour::ArduPilot && self.mode != copter::GUIDED {
                    return MAV_RESULT_FAILED;
                }
                let alt = match flavour {
                    Flavour::ArduPilot => f64::from(p[6]),
                    Flavour::Px4 => f64::from(p[6]) - self.home_amsl,
                };
                if !(alt.is_finite() && alt > 0.0) {
                    return MAV_RESULT_DENIED;
                }
                if flavour == Flavour::Px4 {
                    self.mode = px4::TAKEOFF;
                }
                let now = self.now();
                self.motion = self.motion.vertical_to(now, alt, self.flight.climb_rate);
                self.took_off = true;
                // ArduCopter's GUIDED starts in its take-off sub-mode.
                self.guided_wp = false;
                self.record("takeoff", json!({"target_alt": alt}));
                MAV_RESULT_ACCEPTED
            }
            MavCmd::MAV_CMD_DO_CHANGE_SPEED => {
                if !(p[1] > 0.0 && p[1].is_finite()) {
                    // -1 (or 0 for PX4) means "no change".
                    return MAV_RESULT_ACCEPTED;
                }
                self.flight.cruise_speed = f64::from(p[1]);
                // Like both autopilots, apply it to the target being flown to, mid-leg.
                let now = self.now();
                self.motion = self.motion.with_speed(now, self.flight);
                self.record("speed", json!({"cruise_speed": p[1]}));
                MAV_RESULT_ACCEPTED
            }
            MavCmd::MAV_CMD_NAV_LAND => {
                if !self.flying() {
                    return MAV_RESULT_FAILED;
                }
                self.mode = if flavour == Flavour::Px4 { px4::LAND } else { copter::LAND };
                self.start_landing();
                MAV_RESULT_ACCEPTED
            }
            MavCmd::MAV_CMD_NAV_RETURN_TO_LAUNCH => {
                if !self.flying() {
                    return MAV_RESULT_FAILED;
                }
                self.mode = if flavour == Flavour::Px4 { px4::RTL } else { copter::RTL };
                self.return_to_launch();
                MAV_RESULT_ACCEPTED
            }
            MavCmd::MAV_CMD_DO_REPOSITION => {
                let Some((x, y, z, frame)) = int else { return MAV_RESULT_COMMAND_INT_ONLY };
                if !self.flying() {
                    return MAV_RESULT_FAILED;
                }
                if p[0] > 0.0 && p[0].is_finite() {
                    self.flight.cruise_speed = f64::from(p[0]);
                }
                if flavour == Flavour::Px4 {
                    self.mode = px4::LOITER;
                }
                let rel = self.relative(f64::from(z), frame);
                self.fly_to(f64::from(x) * 1e-7, f64::from(y) * 1e-7, rel);
                MAV_RESULT_ACCEPTED
            }
            _ => MAV_RESULT_UNSUPPORTED,
        }
    }

    fn disarm(&mut self, why: &str) {
        if self.armed {
            self.armed = false;
            self.armed_at = None;
            self.record("disarm", json!({"why": why}));
        }
    }

    /// Advances the simulation: manoeuvres ending, automatic disarms, scripted mode changes,
    /// heartbeats and the requested streams.
    async fn step(&mut self) {
        let now = self.now();
        let before = self.motion;
        self.motion = self.motion.settled(now);
        if self.motion != before {
            match (before, self.motion) {
                (Motion::Vertical { .. }, Motion::Hovering { .. }) => {
                    if self.mode == px4::TAKEOFF && self.cfg.flavour == Flavour::Px4 {
                        self.mode = px4::LOITER;
                    }
                    self.record("airborne", json!({}));
                }
                (Motion::Flying { .. } | Motion::Onward { .. }, Motion::Hovering { .. }) => {
                    self.record("arrive", json!({}));
                    if self.returning {
                        self.returning = false;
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
            self.disarm("landed");
        }
        let idle = self.armed_at.is_some_and(|t| now - t >= ARDUPILOT_IDLE_DISARM_S);
        if self.cfg.flavour == Flavour::ArduPilot && self.armed && !self.took_off && idle {
            self.disarm("no take-off within 10 s");
            self.status_text(MavSeverity::MAV_SEVERITY_INFO, "Disarming motors").await;
        }
        if let Some(since) = self.since_armed() {
            for i in 0..self.cfg.faults.mode_change.len() {
                let change = &self.cfg.faults.mode_change[i];
                if !self.mode_changes_done[i] && since >= change.at_s {
                    self.mode_changes_done[i] = true;
                    match self.cfg.flavour.parse_mode(&change.mode.clone()) {
                        Some(mode) => self.enter_mode(mode),
                        None => tracing::warn!(mode = %change.mode, "unknown mode in the fault script"),
                    }
                }
            }
        }
        if let Some(since) = self.since_armed() {
            for i in 0..self.cfg.faults.gcs_hold.len() {
                if !self.gcs_holds_done[i] && since >= self.cfg.faults.gcs_hold[i].at_s {
                    self.gcs_holds_done[i] = true;
                    self.gcs_hold();
                }
            }
        }
        if let Some(since) = self.since_armed() {
            for i in 0..self.cfg.faults.disarm.len() {
                if !self.disarms_done[i] && since >= self.cfg.faults.disarm[i].at_s {
                    self.disarms_done[i] = true;
                    self.disarm("scripted fault");
                }
            }
        }
        let real = Instant::now();
        if real >= self.next_heartbeat {
            // 1 Hz of simulated time: at a speed-up the autopilot's own timers (ArduCopter's idle
            // disarm) run faster, and the agent must still see each state change in time.
            self.next_heartbeat = real + Duration::from_secs_f64(1.0 / self.cfg.speedup.max(1.0));
            if !self.cfg.faults.silent_at(self.since_armed()) {
                if self.cfg.faults.second_autopilot {
                    self.send_second_autopilot().await;
                }
                let hb = self.heartbeat();
                self.send(hb).await;
                if self.cfg.faults.junk {
                    self.send_junk().await;
                }
            }
        }
        let due: Vec<u32> = self.streams.iter().filter(|(_, (_, next))| real >= *next).map(|(&id, _)| id).collect();
        for id in due {
            if let Some((interval, next)) = self.streams.get_mut(&id) {
                *next = real + *interval;
            }
            if let Some(msg) = self.stream_message(id) {
                self.send(msg).await;
            }
        }
        if now - self.last_sample >= 1.0 && !self.motion.is_grounded() {
            self.last_sample = now;
            self.record("pos", json!({}));
        }
        let first = matches!(
            (self.cfg.mission_start_after_s, self.companion_seen, self.mission_start_sent),
            (Some(after), Some(seen), false) if seen.elapsed().as_secs_f64() >= after
        );
        let again = self.next_mission_start.is_some_and(|t| real >= t);
        // An operator presses "start" again when the last press was not accepted.
        let retry = self.start_unaccepted.is_some_and(|t| real >= t + START_RETRY);
        if first || again || retry {
            self.mission_start_sent = true;
            self.start_unaccepted = Some(real);
            self.next_mission_start = self.cfg.mission_start_every_s.map(|s| real + Duration::from_secs_f64(s));
            let start = MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
                command: MavCmd::MAV_CMD_MISSION_START,
                target_system: self.cfg.system_id,
                target_component: COMPANION_COMPONENT,
                ..Default::default()
            });
            if let Err(e) = self.link.send_as(self.cfg.gcs_system_id, GCS_COMPONENT, &start).await {
                tracing::warn!(error = %e, "mission start not sent");
            }
            self.record("mission_start_sent", json!({}));
        }
    }

    /// The `second_autopilot` fault: a heartbeat like the vehicle's, from another system.
    async fn send_second_autopilot(&mut self) {
        let mut other = self.heartbeat();
        if let MavMessage::HEARTBEAT(hb) = &mut other {
            hb.base_mode.remove(MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED);
            hb.system_status = MavState::MAV_STATE_STANDBY;
        }
        let _ = self.link.send_as(OTHER_SYSTEM, 1, &other).await;
    }

    /// Hostile traffic (the `junk` fault): what a shared radio link can carry besides our vehicle.
    async fn send_junk(&mut self) {
        use mavlink::{MAVLinkMessageRaw, MAVLinkV2MessageRaw, MavHeader};
        let us = self.cfg.system_id;
        let heartbeat = |mavtype, autopilot| {
            MavMessage::HEARTBEAT(HEARTBEAT_DATA {
                custom_mode: 0,
                mavtype,
                autopilot,
                base_mode: MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                system_status: MavState::MAV_STATE_CRITICAL,
                mavlink_version: 3,
            })
        };
        let ours = self.cfg.flavour.autopilot();
        let far = MavMessage::GLOBAL_POSITION_INT(GLOBAL_POSITION_INT_DATA {
            lat: 100_000_000,
            lon: 100_000_000,
            relative_alt: 500_000,
            ..Default::default()
        });
        let mut plausible = vec![
            // A ground station, a fixed-wing autopilot of another system, a camera of ours.
            (OTHER_SYSTEM, 1, heartbeat(MavType::MAV_TYPE_GCS, MavAutopilot::MAV_AUTOPILOT_INVALID)),
            (OTHER_SYSTEM + 1, 1, heartbeat(MavType::MAV_TYPE_FIXED_WING, ours)),
            (us, 100, heartbeat(MavType::MAV_TYPE_CAMERA, ours)),
            // Another component of our own vehicle, looking like its autopilot.
            (us, 2, heartbeat(MavType::MAV_TYPE_QUADROTOR, ours)),
            (OTHER_SYSTEM, 1, far.clone()),
            (us, 2, far),
            (
                OTHER_SYSTEM,
                1,
                MavMessage::STATUSTEXT(STATUSTEXT_DATA {
                    severity: MavSeverity::MAV_SEVERITY_EMERGENCY,
                    text: "junk from another system".into(),
                }),
            ),
        ];
        for command in
            [MavCmd::MAV_CMD_NAV_TAKEOFF, MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, MavCmd::MAV_CMD_DO_CHANGE_SPEED]
        {
            let ack = MavMessage::COMMAND_ACK(COMMAND_ACK_DATA { command, result: MavResult::MAV_RESULT_DENIED });
            plausible.push((OTHER_SYSTEM, 1, ack));
        }
        for (sys, comp, msg) in &plausible {
            let _ = self.link.send_as(*sys, *comp, msg).await;
        }
        // A frame of ours with its checksum broken, and one with an id no dialect has.
        let header = MavHeader { system_id: u32::from(us), component_id: 1, sequence: 0 };
        let mut broken = MAVLinkV2MessageRaw::new();
        broken.serialize_message(header, &self.heartbeat());
        let len = broken.raw_bytes().len();
        broken.as_mut_slice()[len - 1] ^= 0x5a;
        let mut unknown = MAVLinkV2MessageRaw::new();
        unknown.serialize_message(header, &self.heartbeat());
        // Message id 0x00_ff_fe.
        unknown.as_mut_slice()[7] = 0xfe;
        unknown.as_mut_slice()[8] = 0xff;
        for raw in [broken, unknown] {
            let _ = self.link.send_raw(&MAVLinkMessageRaw::V2(raw)).await;
        }
    }

    fn heartbeat(&self) -> MavMessage {
        let mut base_mode =
            MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | MavModeFlag::MAV_MODE_FLAG_STABILIZE_ENABLED;
        if self.armed {
            base_mode |= MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED;
        }
        MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: self.mode,
            mavtype: MavType::MAV_TYPE_QUADROTOR,
            autopilot: self.cfg.flavour.autopilot(),
            base_mode,
            system_status: if self.cfg.faults.critical_at(self.since_armed()) {
                MavState::MAV_STATE_CRITICAL
            } else if self.armed {
                MavState::MAV_STATE_ACTIVE
            } else {
                MavState::MAV_STATE_STANDBY
            },
            mavlink_version: 3,
        })
    }

    fn stream_message(&self, id: u32) -> Option<MavMessage> {
        let now = self.now();
        // The autopilot's clock: simulated time, as SITL's at a speed-up.
        let boot_ms = ((now * 1000.0) as u64 % u64::from(u32::MAX)) as u32;
        let (pos, vel) = self.motion.state_at(now);
        let (lat, lon) = self.frame.to_lat_lon(pos);
        let deg7 = |d: f64| (d * 1e7).round() as i32;
        let ready = self.ready();
        Some(match id {
            33 => MavMessage::GLOBAL_POSITION_INT(if ready {
                GLOBAL_POSITION_INT_DATA {
                    time_boot_ms: boot_ms,
                    lat: deg7(lat),
                    lon: deg7(lon),
                    alt: ((self.home_amsl + pos.up) * 1000.0).round() as i32,
                    relative_alt: (pos.up * 1000.0).round() as i32,
                    vx: (vel.north * 100.0).round() as i16,
                    vy: (vel.east * 100.0).round() as i16,
                    vz: (-vel.up * 100.0).round() as i16,
                    hdg: u16::MAX,
                }
            } else {
                GLOBAL_POSITION_INT_DATA { time_boot_ms: boot_ms, hdg: u16::MAX, ..Default::default() }
            }),
            242 if ready => MavMessage::HOME_POSITION(HOME_POSITION_DATA {
                latitude: deg7(self.cfg.home.lat),
                longitude: deg7(self.cfg.home.lon),
                altitude: (self.home_amsl * 1000.0).round() as i32,
                q: [1.0, 0.0, 0.0, 0.0],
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
                let (lat, lon, alt) = self.target?;
                MavMessage::POSITION_TARGET_GLOBAL_INT(POSITION_TARGET_GLOBAL_INT_DATA {
                    time_boot_ms: boot_ms,
                    lat_int: deg7(lat),
                    lon_int: deg7(lon),
                    alt: alt as f32,
                    type_mask: PositionTargetTypemask::from_bits_truncate(0x0DF8),
                    coordinate_frame: MavFrame::MAV_FRAME_GLOBAL_RELATIVE_ALT,
                    ..Default::default()
                })
            }
            _ => return None,
        })
    }
}
