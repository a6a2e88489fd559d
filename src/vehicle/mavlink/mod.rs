//! The MAVLink vehicle: drives a PX4 or ArduPilot multicopter through the same seam as the
//! simulator (docs/daemon.md#mavlink-behaviour).
//!
//! A companion heartbeat goes out at 1 Hz as `MAV_TYPE_ONBOARD_CONTROLLER`, component 191, with the
//! vehicle's system id. One reader task ([`link::Link`]) fans messages out; a telemetry task keeps the
//! latest state in a `watch` channel; every wait checks the link and whether someone else took
//! control, so the agent stops commanding at once when it should (docs/daemon.md#safety-and-failure-behaviour).
//!
//! The files: `link` (the transports and framing), `telemetry` (what the autopilot says and
//! whom to trust), `command` (the ACK/retry protocol), `start` (mission starts from the ground
//! station), `flavour/` (what differs between PX4 and ArduPilot, one method per step), `signing`;
//! this one has the configuration and the [`Vehicle`] impl.

mod bring_down;
mod command;
pub mod download;
pub mod flavour;
pub mod link;
mod memory;
pub mod signing;
mod start;
mod telemetry;
pub mod tlog;

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use tokio::time::Instant;

use mavlink::dialects::ardupilotmega::{
    COMMAND_LONG_DATA, HEARTBEAT_DATA, MavAutopilot, MavCmd, MavMessage, MavModeFlag, MavSeverity, MavState, MavType,
    STATUSTEXT_DATA,
};
use serde::{Deserialize, Serialize};
use tokio::sync::watch;
use tokio::task::JoinHandle;

use crate::check::{FieldError, Validate};
use crate::flight::FlightModel;
use crate::geo::LocalFrame;
use crate::plan::{GeoPoint, Waypoint};
use crate::vehicle::{AbortAction, Vehicle, VehicleError, check_speed};
pub use bring_down::{Seen, Watched, fallbacks};
pub use flavour::Flavour;
use flavour::{Goto, GotoTarget};
use link::{Endpoint, Link};
use start::{StartGate, StartGuard, answer_mission_starts};
use telemetry::track_telemetry;
pub use telemetry::{Autopilot, Echo, Fix, Telemetry};

/// MAV_COMP_ID_ONBOARD_COMPUTER: the companion's component id.
pub const COMPANION_COMPONENT: u8 = 191;

/// Message ids for `MAV_CMD_SET_MESSAGE_INTERVAL`.
const MSG_GLOBAL_POSITION_INT: f32 = 33.0;
const MSG_POSITION_TARGET_GLOBAL_INT: f32 = 87.0;
const MSG_HOME_POSITION: f32 = 242.0;
const MSG_EXTENDED_SYS_STATE: f32 = 245.0;
const MSG_SYS_STATUS: f32 = 1.0;
const MSG_BATTERY_STATUS: f32 = 147.0;

/// What starts a mission.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum StartTrigger {
    /// At once, as soon as the vehicle is ready.
    #[default]
    Now,
    /// When the ground station sends `MAV_CMD_MISSION_START` to the companion.
    MissionStart,
}

/// `[mavlink]` configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MavlinkConfig {
    /// Connection string (`--connect`).
    pub connect: String,
    /// The vehicle's system id; 0 = the first autopilot heard.
    pub system_id: u8,
    /// The ground station allowed to start missions.
    pub gcs_system_id: u8,
    /// MAVLink 2 signing: a key file (32 bytes, raw or hex) readable by its owner only. Unset: no
    /// signing.
    pub signing_key: Option<std::path::PathBuf>,
    /// What starts each mission (`--start`).
    pub start: StartTrigger,
    /// What the vehicle does when the agent gives a mission up (docs/daemon.md#safety-and-failure-behaviour).
    pub abort_action: AbortAction,
    /// No autopilot heartbeat for this long means the link is lost, s.
    pub heartbeat_timeout_s: f64,
    /// After a link loss, how long to wait for the link to come back to report the vehicle's
    /// state (the mission is never resumed), s.
    pub link_wait_s: f64,
    /// How long to wait for the autopilot's first heartbeat, s.
    pub connect_timeout_s: f64,
    /// How long to wait for a position fix and a home position, s.
    pub ready_timeout_s: f64,
    /// How long to keep retrying arming while pre-arm checks fail, s.
    pub arm_timeout_s: f64,
    /// How long to wait for a COMMAND_ACK before resending, s.
    pub command_timeout_s: f64,
    /// Resends of an unanswered command (and retries of a temporarily rejected one).
    pub command_retries: u32,
    /// How long the vehicle must stay within tolerance and slow to count as arrived, s.
    pub arrival_hold_s: f64,
    /// Ground speed below which the vehicle counts as stopped, m/s.
    pub arrival_speed: f64,
    /// Rate of position telemetry requested from the autopilot, Hz.
    pub telemetry_hz: f64,
    /// Write every frame sent and heard to `<state-dir>/tlog/` (`--tlog`, docs/daemon.md#telemetry-log).
    pub tlog: bool,
    /// A telemetry log file's largest size, MB.
    pub tlog_max_mb: u64,
    /// How many telemetry log files to keep.
    pub tlog_keep: u64,
}

impl Default for MavlinkConfig {
    fn default() -> Self {
        MavlinkConfig {
            connect: "udpin:127.0.0.1:14540".into(),
            system_id: 0,
            gcs_system_id: 255,
            signing_key: None,
            start: StartTrigger::Now,
            abort_action: AbortAction::Rtl,
            heartbeat_timeout_s: 3.0,
            link_wait_s: 30.0,
            connect_timeout_s: 30.0,
            ready_timeout_s: 120.0,
            arm_timeout_s: 60.0,
            command_timeout_s: 1.0,
            command_retries: 3,
            arrival_hold_s: 1.0,
            arrival_speed: 0.5,
            telemetry_hz: 10.0,
            tlog: false,
            tlog_max_mb: 64,
            tlog_keep: 20,
        }
    }
}

impl Validate for MavlinkConfig {
    type Context = ();

    fn validate_in(&self, (): ()) -> Result<(), FieldError> {
        use crate::check::range::{float, whole};
        Endpoint::parse(&self.connect).map_err(|e| FieldError::new("connect", e.to_string()))?;
        whole("gcs_system_id", u64::from(self.gcs_system_id), 1, 255, "")?;
        float("heartbeat_timeout_s", self.heartbeat_timeout_s, 0.5, 60.0, " s")?;
        float("link_wait_s", self.link_wait_s, 1.0, 3600.0, " s")?;
        float("connect_timeout_s", self.connect_timeout_s, 1.0, 86400.0, " s")?;
        float("ready_timeout_s", self.ready_timeout_s, 1.0, 86400.0, " s")?;
        float("arm_timeout_s", self.arm_timeout_s, 1.0, 3600.0, " s")?;
        float("command_timeout_s", self.command_timeout_s, 0.05, 60.0, " s")?;
        whole("command_retries", u64::from(self.command_retries), 0, 20, "")?;
        float("arrival_hold_s", self.arrival_hold_s, 0.0, 60.0, " s")?;
        float("arrival_speed", self.arrival_speed, 0.01, 10.0, " m/s")?;
        float("telemetry_hz", self.telemetry_hz, 0.5, 100.0, " Hz")?;
        whole("tlog_max_mb", self.tlog_max_mb, 1, 100_000, " MB")?;
        whole("tlog_keep", self.tlog_keep, 1, 10_000, "")
    }
}

/// After a new target, how long echoes of the old one may still arrive (real time).
const ECHO_GRACE: Duration = Duration::from_secs(1);

/// How often a wait for the autopilot (its connection, its first heartbeat) says that it is still
/// waiting, and on which link, as MAVProxy does.
const WAIT_REPORT: Duration = Duration::from_secs(5);
/// How far below the take-off altitude a PX4 switch to LOITER counts as a Hold, m.
const TAKEOFF_HOLD_MARGIN_M: f64 = 3.0;

/// Metres between a fix and a waypoint, horizontally and vertically.
fn offset(fix: &Fix, wp: &Waypoint) -> (f64, f64) {
    let frame = LocalFrame::new(wp.lat, wp.lon);
    (frame.to_enu(fix.lat, fix.lon, 0.0).norm(), (fix.rel_alt - wp.alt).abs())
}

/// [`offset`] to where the vehicle was told to go: its height measured in the frame of the
/// command. PX4 is sent AMSL altitudes and corrects its home's altitude after take-off (by a metre
/// and more on SIH): its height above home then no longer says whether it got there.
fn offset_to(fix: &Fix, target: &Target) -> (f64, f64) {
    let (off, up) = offset(fix, &target.waypoint);
    match &target.goto {
        Goto::Acked(c) => (off, (fix.alt_amsl - f64::from(c.z)).abs()),
        Goto::Echoed(_) => (off, up),
    }
}

/// The target being flown to (or, once there, held), when it was set, and when arriving there is
/// overdue.
#[derive(Debug, Clone)]
struct Target {
    waypoint: Waypoint,
    /// What was sent for it: the autopilot's target must then be this one.
    goto: Goto,
    set_at: Instant,
    /// When arriving is overdue, s of the vehicle's clock.
    deadline_s: f64,
    arrived: bool,
}

/// A PX4 or ArduPilot multicopter over MAVLink.
pub struct MavlinkVehicle {
    link: Arc<Link>,
    telemetry: watch::Receiver<Telemetry>,
    /// The telemetry task's sender, shared so that [`MavlinkVehicle::connect`] can set the adopted
    /// autopilot.
    telemetry_tx: Arc<watch::Sender<Telemetry>>,
    tasks: Vec<JoinHandle<()>>,
    config: MavlinkConfig,
    flight: FlightModel,
    /// The cruise speed set by [`Vehicle::set_speed`], if not the configured one.
    speed: Option<f64>,
    flavour: Flavour,
    autopilot: (u8, u8),
    started: Instant,
    home: Option<GeoPoint>,
    target: Option<Target>,
    /// Flight modes the agent expects the vehicle in: any other means someone else took over.
    expected_modes: Vec<u32>,
    /// Whether the agent has the vehicle armed and is commanding it.
    in_control: bool,
    /// Whether it is bringing the vehicle down ([`MavlinkVehicle::bring_down`]): a critical status
    /// (a failsafe's) then does not stop it.
    bringing_down: bool,
    /// The autopilot's return-to-launch altitude, once read, m above home.
    rtl_alt: Option<f64>,
    /// The autopilot's board's unique id (AUTOPILOT_VERSION), where it gives one.
    uid: Option<u64>,
    starts: Arc<StartGate>,
    /// The take-off altitude while climbing to it.
    climbing_to: Option<f64>,
    /// Whether PX4 has entered AUTO.TAKEOFF for this climb.
    takeoff_seen: AtomicBool,
    /// Send the cruise speed again once the first target is confirmed (ArduCopter).
    speed_after_first_target: bool,
    /// The ground station's share of STATUSTEXTs.
    reports: RateLimit,
    /// The id of the last chunked STATUSTEXT.
    statustext_id: u16,
}

impl Drop for MavlinkVehicle {
    fn drop(&mut self) {
        for t in &self.tasks {
            t.abort();
        }
    }
}

fn heartbeat() -> MavMessage {
    MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        custom_mode: 0,
        mavtype: MavType::MAV_TYPE_ONBOARD_CONTROLLER,
        autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
        base_mode: MavModeFlag::empty(),
        system_status: MavState::MAV_STATE_ACTIVE,
        mavlink_version: 3,
    })
}

impl MavlinkVehicle {
    /// Opens the link, sends the companion heartbeat, and waits for an autopilot.
    pub async fn connect(config: MavlinkConfig, flight: FlightModel) -> Result<Self, VehicleError> {
        MavlinkVehicle::connect_recorded(config, flight, tlog::Tlog::off()).await
    }

    /// [`MavlinkVehicle::connect`], writing every frame sent and heard to `tlog` from the first.
    pub async fn connect_recorded(
        config: MavlinkConfig,
        flight: FlightModel,
        tlog: Arc<tlog::Tlog>,
    ) -> Result<Self, VehicleError> {
        let endpoint = Endpoint::parse(&config.connect).map_err(|e| VehicleError::Link(e.to_string()))?;
        let initial_system = if config.system_id == 0 { 1 } else { config.system_id };
        let key = match &config.signing_key {
            Some(path) => {
                Some(signing::load_key(path).map_err(|e| VehicleError::Link(format!("mavlink.signing_key: {e}")))?)
            }
            None => None,
        };
        // One deadline for the whole search: a tcpin link first waits for the autopilot to
        // connect, and must give up on time as every other wait does.
        let wait_s = config.connect_timeout_s;
        let deadline = tokio::time::Instant::now() + Duration::from_secs_f64(wait_s);
        let opened = Link::open_recorded(&endpoint, initial_system, COMPANION_COMPONENT, key, tlog);
        tokio::pin!(opened);
        let since = tokio::time::Instant::now();
        let mut say = tokio::time::interval_at(since + WAIT_REPORT, WAIT_REPORT);
        let link = loop {
            tokio::select! {
                opened = &mut opened => match opened {
                    Ok(link) => break Arc::new(link),
                    Err(e) => return Err(VehicleError::Link(format!("{}: {e}", config.connect))),
                },
                _ = say.tick() => tracing::info!(
                    "still waiting for the autopilot to connect on {} ({:.0} s of {wait_s:.0} s)",
                    config.connect,
                    since.elapsed().as_secs_f64()
                ),
                () = tokio::time::sleep_until(deadline) => {
                    return Err(VehicleError::Link(format!(
                        "{}: no autopilot connected within {wait_s:.0} s (mavlink.connect_timeout_s)",
                        config.connect
                    )));
                }
            }
        };
        let (tx, rx) = watch::channel(Telemetry::default());
        let tx = Arc::new(tx);
        let telemetry_tx = tx.clone();
        let mut tasks = Vec::new();
        let mut messages = link.subscribe();
        let pinned = config.system_id;
        tasks.push(tokio::spawn(async move {
            loop {
                match messages.recv().await {
                    Ok((header, msg)) => tx.send_modify(|t| track_telemetry(t, &header, &msg, pinned)),
                    Err(tokio::sync::broadcast::error::RecvError::Lagged(n)) => {
                        tracing::warn!(missed = n, "telemetry fell behind")
                    }
                    Err(tokio::sync::broadcast::error::RecvError::Closed) => return,
                }
            }
        }));
        let heartbeat_timeout = Duration::from_secs_f64(config.heartbeat_timeout_s);
        tasks.push(tokio::spawn(telemetry::watch_heartbeats(telemetry_tx.clone(), heartbeat_timeout)));
        let (accepted_tx, accepted) = tokio::sync::mpsc::channel(1);
        let starts = Arc::new(StartGate {
            waiting: AtomicBool::new(false),
            accepted_tx,
            accepted: tokio::sync::Mutex::new(accepted),
        });
        tasks.push(tokio::spawn(answer_mission_starts(link.clone(), rx.clone(), starts.clone(), config.gcs_system_id)));
        let hb_link = link.clone();
        tasks.push(tokio::spawn(async move {
            let mut tick = tokio::time::interval(Duration::from_secs(1));
            loop {
                tick.tick().await;
                if let Err(e) = hb_link.send(&heartbeat()).await {
                    tracing::debug!(error = %e, "heartbeat not sent");
                }
            }
        }));
        let mut vehicle = MavlinkVehicle {
            link,
            telemetry: rx,
            telemetry_tx,
            tasks,
            flight,
            speed: None,
            flavour: Flavour::ArduPilot,
            autopilot: (0, 0),
            started: Instant::now(),
            home: None,
            target: None,
            expected_modes: Vec::new(),
            in_control: false,
            bringing_down: false,
            rtl_alt: None,
            uid: None,
            starts,
            climbing_to: None,
            takeoff_seen: AtomicBool::new(false),
            speed_after_first_target: false,
            reports: RateLimit::new(5.0, 2.0),
            statustext_id: 0,
            config,
        };
        let Autopilot { system: sys, component: comp, flavour } = vehicle.find_autopilot(deadline).await?;
        vehicle.telemetry_tx.send_modify(|t| t.adopt(Autopilot { system: sys, component: comp, flavour }));
        vehicle.link.set_system_id(sys);
        vehicle.flavour = flavour;
        vehicle.autopilot = (sys, comp);
        tracing::info!(system = sys, component = comp, ?flavour, "autopilot found");
        let interval_us = 1e6 / vehicle.config.telemetry_hz;
        // The target echo: ArduPilot's confirmation of a GUIDED target, and on both autopilots
        // the sign that somebody else sent the vehicle elsewhere.
        let streams = [
            (MSG_GLOBAL_POSITION_INT, interval_us),
            (MSG_EXTENDED_SYS_STATE, 2.0 * interval_us),
            (MSG_HOME_POSITION, 1e6),
            (MSG_POSITION_TARGET_GLOBAL_INT, 2.0 * interval_us),
            // ArduCopter streams neither by default (its SRn_ rates are 0); PX4 does.
            (MSG_SYS_STATUS, 1e6),
            (MSG_BATTERY_STATUS, 1e6),
        ];
        for (id, us) in streams {
            let u = vehicle.flavour.unused();
            if let Err(e) = vehicle
                .command_long(
                    "request telemetry",
                    MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
                    [id, us as f32, u, u, u, u, 0.0],
                )
                .await
            {
                // Unanswered because of signing: nothing else will be answered either.
                if let Some(hint) = vehicle.signing_hint() {
                    return Err(VehicleError::Link(format!("the autopilot does not answer: {hint}")));
                }
                tracing::warn!(message_id = id, error = %e, "telemetry rate not set");
            }
        }
        vehicle.uid = vehicle.read_uid().await;
        tracing::info!(uid = vehicle.uid.map(|u| format!("{u:016x}")), "the autopilot's board");
        Ok(vehicle)
    }

    /// The unique id of the autopilot's board (`AUTOPILOT_VERSION.uid`), asked for with
    /// `MAV_CMD_REQUEST_MESSAGE`; `None` if it does not say (or says 0).
    async fn read_uid(&mut self) -> Option<u64> {
        let mut messages = self.link.subscribe();
        let u = self.flavour.unused();
        let asked = self.command_long(
            "request AUTOPILOT_VERSION",
            MavCmd::MAV_CMD_REQUEST_MESSAGE,
            [148.0, u, u, u, u, u, 0.0],
        );
        if let Err(e) = asked.await {
            tracing::debug!(error = %e, "AUTOPILOT_VERSION not given");
            return None;
        }
        let sys = u32::from(self.autopilot.0);
        let wait = Duration::from_secs_f64(2.0 * self.config.command_timeout_s);
        let deadline = tokio::time::Instant::now() + wait;
        while let Ok(Ok((header, msg))) = tokio::time::timeout_at(deadline, messages.recv()).await {
            if let MavMessage::AUTOPILOT_VERSION(v) = msg
                && header.system_id == sys
            {
                return (v.uid != 0).then_some(v.uid);
            }
        }
        None
    }

    /// The autopilot's board's unique id, where it gives one.
    pub fn uid(&self) -> Option<u64> {
        self.uid
    }

    /// The autopilot's system id.
    pub fn system_id(&self) -> u8 {
        self.autopilot.0
    }

    pub fn flavour(&self) -> Flavour {
        self.flavour
    }

    /// How long, after the first autopilot heartbeat, the link is listened to for a second
    /// autopilot before one is adopted with `system_id = 0`: more than a heartbeat period.
    const SECOND_AUTOPILOT_WAIT: Duration = Duration::from_millis(1500);

    /// Waits for the heartbeat of a multicopter's autopilot (of the pinned system, if one is),
    /// until `deadline`. With no system pinned, refuses to guess between two autopilots.
    async fn find_autopilot(&mut self, deadline: tokio::time::Instant) -> Result<Autopilot, VehicleError> {
        let wait_s = self.config.connect_timeout_s;
        let pinned = self.config.system_id;
        let wanted = move |a: &Autopilot| pinned == 0 || a.system == pinned;
        let which = if pinned == 0 { "an autopilot's".to_string() } else { format!("autopilot system {pinned}'s") };
        let on = match self.link.local_addr() {
            Some(local) if !self.config.connect.contains(&local.to_string()) => {
                format!("{} (listening on {local})", self.config.connect)
            }
            _ => self.config.connect.clone(),
        };
        tracing::info!("waiting for {which} heartbeat on {on}, up to {wait_s:.0} s");
        let since = tokio::time::Instant::now();
        let first = loop {
            let until = (tokio::time::Instant::now() + WAIT_REPORT).min(deadline);
            match tokio::time::timeout_at(until, self.telemetry.wait_for(|t| t.autopilots.iter().any(wanted))).await {
                Ok(seen) => break seen.ok().and_then(|t| t.autopilots.iter().copied().find(wanted)),
                Err(_) if until >= deadline => break None,
                Err(_) => {
                    let frames = self.link.signing_stats().accepted.load(std::sync::atomic::Ordering::Relaxed);
                    let heard = match frames {
                        0 => "nothing heard yet".to_string(),
                        n => format!("{n} frames heard, none an autopilot's heartbeat"),
                    };
                    tracing::info!(
                        "still waiting for {which} heartbeat on {on}: {heard} ({:.0} s of {wait_s:.0} s)",
                        since.elapsed().as_secs_f64()
                    );
                }
            }
        };
        let Some(first) = first else {
            let mut why = format!("no multicopter autopilot heartbeat on {} within {wait_s:.0} s", self.config.connect);
            let heard: Vec<String> = self
                .telemetry
                .borrow()
                .not_autopilots
                .iter()
                .map(|(sys, comp, t)| format!("system {sys} component {comp} ({t:?})"))
                .collect();
            if !heard.is_empty() {
                why.push_str(&format!(
                    "; heard only heartbeats that are no multicopter's autopilot: {}",
                    heard.join(", ")
                ));
            }
            let others: Vec<String> =
                self.telemetry.borrow().autopilots.iter().map(|a| format!("system {}", a.system)).collect();
            if !others.is_empty() {
                why.push_str(&format!(" (mavlink.system_id is {pinned}; heard autopilots of {})", others.join(", ")));
            }
            if let Some(hint) = self.signing_hint() {
                why.push_str(&format!("; {hint}"));
            }
            return Err(VehicleError::Link(why));
        };
        if self.config.system_id == 0 {
            let settle = (tokio::time::Instant::now() + Self::SECOND_AUTOPILOT_WAIT).min(deadline);
            let _ = tokio::time::timeout_at(settle, self.telemetry.wait_for(|t| t.autopilots.len() > 1)).await;
            let heard = self.telemetry.borrow().autopilots.clone();
            let systems: Vec<u8> = heard.iter().map(|a| a.system).collect();
            if systems.iter().any(|&s| s != first.system) {
                let list: Vec<String> =
                    heard.iter().map(|a| format!("system {} ({:?})", a.system, a.flavour)).collect();
                return Err(VehicleError::Link(format!(
                    "more than one autopilot on {}: {}; set mavlink.system_id to the vehicle's (the agent does not guess)",
                    self.config.connect,
                    list.join(", ")
                )));
            }
        }
        for other in self.telemetry.borrow().autopilots.iter().filter(|a| a.system != first.system) {
            tracing::info!(
                system = other.system,
                ours = first.system,
                "another autopilot on the link: ignored (mavlink.system_id = {pinned})"
            );
        }
        if let Some(hint) = self.signing_hint() {
            tracing::warn!("{hint}");
        }
        Ok(first)
    }

    /// Why commands or telemetry may be going unanswered, if MAVLink signing is the likely cause.
    fn signing_hint(&self) -> Option<String> {
        self.link.signing_stats().hint(self.link.keyed())
    }

    /// The vehicle's home, once it reported one.
    pub fn home(&self) -> Option<GeoPoint> {
        self.home.or(self.telemetry.borrow().home)
    }

    /// Waits (up to `mavlink.ready_timeout_s`) for the vehicle to report its home: a plan without
    /// `home` takes the vehicle's.
    pub async fn wait_home(&self) -> Result<GeoPoint, VehicleError> {
        let wait_s = self.config.ready_timeout_s;
        let mut news = self.telemetry.clone();
        match tokio::time::timeout(Duration::from_secs_f64(wait_s), news.wait_for(|t| t.home.is_some())).await {
            Ok(Ok(t)) => t.home.ok_or_else(|| VehicleError::Link("no home".into())),
            Ok(Err(_)) => Err(VehicleError::Link("link closed".into())),
            Err(_) => Err(VehicleError::Timeout {
                step: "wait for the vehicle's home (the plan has none)",
                secs: wait_s,
                vehicle_clock: false,
            }),
        }
    }

    /// Waits until the ground station sends `MAV_CMD_MISSION_START` to the companion and the
    /// start is accepted (see [`answer_mission_starts`]).
    pub async fn wait_mission_start(&self) -> Result<(), VehicleError> {
        let mut starts = self.starts.accepted.lock().await;
        // A start accepted while nobody waited any more (a stop came first) is stale.
        while starts.try_recv().is_ok() {}
        tracing::info!(gcs = self.config.gcs_system_id, "waiting for MAV_CMD_MISSION_START from the ground station");
        let _waiting = StartGuard::open(&self.starts);
        match starts.recv().await {
            Some(()) => Ok(()),
            None => Err(VehicleError::Link("link closed".into())),
        }
    }

    /// After a link loss (docs/daemon.md#safety-and-failure-behaviour): waits up to `mavlink.link_wait_s` for the autopilot's heartbeat
    /// to come back, sending nothing but the companion's heartbeat, and says what the vehicle is
    /// doing then — it may have failsafed, so the mission is not resumed. `None` if the link stays
    /// down.
    pub async fn wait_link_back(&mut self) -> Option<String> {
        self.in_control = false;
        let lost = Instant::now();
        let deadline = lost + Duration::from_secs_f64(self.config.link_wait_s);
        tracing::warn!(wait_s = self.config.link_wait_s, "link lost: commanding nothing, waiting for the link");
        let mut news = self.telemetry.clone();
        let back = news.wait_for(|t| t.last_heartbeat.is_some_and(|h| h > lost));
        if !matches!(tokio::time::timeout_at(deadline, back).await, Ok(Ok(_))) {
            return None;
        }
        let back_after = lost.elapsed().as_secs_f64();
        let seen = self.look().await;
        // The autopilot's target since the link came back, if it sends one: whether somebody sent the
        // vehicle elsewhere meanwhile ([`MavlinkVehicle::sent_elsewhere_meanwhile`]).
        let heard = Instant::now();
        let _ = tokio::time::timeout(ECHO_GRACE, news.wait_for(|t| t.target_echo.is_some_and(|e| e.at > heard))).await;
        Some(format!("link back after {back_after:.1} s: the vehicle is {}", seen.words()))
    }

    /// After the link came back: whether the autopilot's target is no longer the agent's last one
    /// (somebody sent the vehicle elsewhere, a PX4 Hold included, while the agent could not hear).
    pub fn sent_elsewhere_meanwhile(&self) -> Option<String> {
        self.sent_elsewhere(&self.telemetry.borrow())
    }

    /// Fails if the link is lost or someone else took control (docs/daemon.md#safety-and-failure-behaviour).
    fn check(&self) -> Result<(), VehicleError> {
        self.check_with(&self.telemetry.borrow())
    }

    /// [`MavlinkVehicle::check`] against the telemetry `t`.
    fn check_with(&self, t: &Telemetry) -> Result<(), VehicleError> {
        let silent = t.last_heartbeat.map_or(f64::INFINITY, |h| h.elapsed().as_secs_f64());
        if silent > self.config.heartbeat_timeout_s {
            return Err(VehicleError::LinkLost { secs: silent });
        }
        if self.in_control {
            if !t.armed {
                return Err(VehicleError::Overridden("the vehicle disarmed".into()));
            }
            if !self.expected_modes.contains(&t.custom_mode) {
                return Err(VehicleError::Overridden(format!(
                    "flight mode changed to {} by someone else",
                    self.flavour.mode_name(t.custom_mode)
                )));
            }
            if self.bringing_down {
                return Ok(());
            }
            match t.system_status {
                Some(MavState::MAV_STATE_CRITICAL) => {
                    return Err(VehicleError::Overridden("the autopilot reports a critical state".into()));
                }
                Some(MavState::MAV_STATE_EMERGENCY) => {
                    return Err(VehicleError::Overridden("the autopilot reports an emergency".into()));
                }
                _ => {}
            }
            if let Some(why) = self.hold_in_takeoff(t).or_else(|| self.sent_elsewhere(t)) {
                return Err(VehicleError::Overridden(why));
            }
        }
        Ok(())
    }

    /// PX4 leaves AUTO.TAKEOFF for AUTO.LOITER by itself only at the take-off altitude (its
    /// [`Steps::takeoff_modes`](flavour::Steps::takeoff_modes)): in LOITER well below it during
    /// the climb, somebody pressed Hold.
    fn hold_in_takeoff(&self, t: &Telemetry) -> Option<String> {
        let climb = self.climbing_to?;
        let (climbing, holding) = self.flavour.steps().takeoff_modes()?;
        if t.custom_mode == climbing {
            self.takeoff_seen.store(true, Ordering::Relaxed);
        }
        if !self.takeoff_seen.load(Ordering::Relaxed) {
            // Not climbing yet: still in the mode it was armed in.
            return None;
        }
        // Only a position heard in the new mode: on a lossy link the last one may be from lower
        // in the climb.
        let below = t.fix_in_this_mode().is_some_and(|f| f.rel_alt < climb - TAKEOFF_HOLD_MARGIN_M);
        (t.custom_mode == holding && below).then(|| {
            format!(
                "the take-off was put on hold by someone else ({} at {:.1} m)",
                self.flavour.mode_name(t.custom_mode),
                t.fix.map_or(0.0, |f| f.rel_alt)
            )
        })
    }

    /// The autopilot flies somewhere else than the agent's last target: somebody sent it there. A
    /// ground station's Hold on PX4 is a reposition to where the vehicle is, in the very mode the
    /// agent's own repositions use: when the vehicle hovers at the agent's point, only the exact
    /// numbers of the autopilot's target tell it from the agent's own ([`Steps::target_is_ours`](flavour::Steps::target_is_ours)).
    fn sent_elsewhere(&self, t: &Telemetry) -> Option<String> {
        let target = self.target.as_ref()?;
        let echo = t.target_echo?;
        if echo.at < target.set_at + ECHO_GRACE || self.flavour.steps().target_is_ours(&target.goto, &echo) {
            return None;
        }
        let off = LocalFrame::new(target.waypoint.lat, target.waypoint.lon).to_enu(echo.lat(), echo.lon(), 0.0).norm();
        Some(format!(
            "the vehicle was sent elsewhere by someone else (a Hold?): it flies to {:.7}, {:.7} at {:.2} m, {off:.1} m from the agent's target {}",
            echo.lat(),
            echo.lon(),
            echo.alt,
            target.waypoint.id
        ))
    }

    /// Waits until `done` holds, checking the link and control with every news on the way (the
    /// heartbeat watchdog makes silence news too), for at most `secs` of the vehicle's own clock
    /// (docs/daemon.md#whose-clock): a simulator at a speed-up, or a vehicle whose telemetry lags,
    /// is given the time it needs in its own seconds, not the wall's. If the vehicle's clock stops
    /// (no timestamped telemetry, a reboot), the wall clock ends the wait at three times as long.
    async fn wait_until(
        &mut self,
        step: &'static str,
        secs: f64,
        mut done: impl FnMut(&Telemetry) -> bool,
    ) -> Result<(), VehicleError> {
        let until = self.now() + secs;
        let mut news = self.telemetry.clone();
        let mut failed = None;
        let mut late = false;
        let settled = news.wait_for(|t| match self.check_with(t) {
            Err(e) => {
                failed = Some(e);
                true
            }
            Ok(()) if done(t) => true,
            Ok(()) => {
                late = t.boot_s.is_some_and(|b| b >= until);
                late
            }
        });
        let backstop = Duration::from_secs_f64(3.0 * secs + 30.0);
        match tokio::time::timeout(backstop, settled).await {
            Err(_) => Err(VehicleError::Timeout { step, secs: backstop.as_secs_f64(), vehicle_clock: false }),
            Ok(Err(_)) => Err(VehicleError::Link("the telemetry task stopped".into())),
            Ok(Ok(_)) if late && failed.is_none() => Err(VehicleError::Timeout { step, secs, vehicle_clock: true }),
            Ok(Ok(_)) => failed.map_or(Ok(()), Err),
        }
    }

    /// [`MavlinkVehicle::wait_until`] for a wait on the link rather than on the vehicle's motion (an
    /// echo, an acknowledged mode): bounded by the wall clock.
    async fn wait_until_wall(
        &mut self,
        step: &'static str,
        timeout: Duration,
        mut done: impl FnMut(&Telemetry) -> bool,
    ) -> Result<(), VehicleError> {
        let mut news = self.telemetry.clone();
        let mut failed = None;
        let settled = news.wait_for(|t| match self.check_with(t) {
            Err(e) => {
                failed = Some(e);
                true
            }
            Ok(()) => done(t),
        });
        match tokio::time::timeout(timeout, settled).await {
            Err(_) => Err(VehicleError::Timeout { step, secs: timeout.as_secs_f64(), vehicle_clock: false }),
            Ok(Err(_)) => Err(VehicleError::Link("the telemetry task stopped".into())),
            Ok(Ok(_)) => failed.map_or(Ok(()), Err),
        }
    }

    /// Home AMSL: PX4 takes AMSL altitudes.
    fn home_amsl(&self) -> f64 {
        // The autopilot's latest: PX4 corrects its home's altitude after take-off.
        self.telemetry.borrow().home.or(self.home).and_then(|h| h.alt).unwrap_or(0.0)
    }

    /// Generous time for a manoeuvre the flight model says takes `t` seconds, s of the vehicle's
    /// clock: twice the model (real vehicles fly slower than it: docs/calibration.md) and 15 s for
    /// the autopilot's own settling.
    fn allowance(t: f64) -> f64 {
        2.0 * t + 15.0
    }

    async fn arm(&mut self) -> Result<(), VehicleError> {
        let started = Instant::now();
        let deadline = started + Duration::from_secs_f64(self.config.arm_timeout_s);
        let u = self.flavour.unused();
        // Pre-arm checks take a while to settle (ArduCopter: until its EKF uses GPS, about 40 s of
        // its clock): say each new reason once, then again only every ARM_LOG_EVERY.
        let mut said: Option<(String, Instant)> = None;
        // ArduCopter gives a pre-arm reason once, not with every refusal of a retry (seen on SITL:
        // "Arm: Gyros inconsistent", then a bare FAILED): a bare refusal is the last one explained.
        let mut explained: Option<String> = None;
        loop {
            match self.command_long("arm", MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, [1.0, 0.0, u, u, u, u, u]).await {
                Ok(()) => break,
                Err(VehicleError::Refused { why, .. }) => {
                    let why = if why.contains(" (") {
                        explained = Some(why.clone());
                        why
                    } else {
                        explained.clone().unwrap_or(why)
                    };
                    if Instant::now() >= deadline {
                        return Err(VehicleError::Refused {
                            step: "arm",
                            why: format!("still refused after {:.0} s: {why}", self.config.arm_timeout_s),
                        });
                    }
                    let repeat = said.as_ref().is_some_and(|(w, at)| *w == why && at.elapsed() < ARM_LOG_EVERY);
                    if !repeat {
                        tracing::info!(
                            reason = %why, waited_s = started.elapsed().as_secs(),
                            "arming refused; retrying while pre-arm checks settle"
                        );
                        said = Some((why, Instant::now()));
                    }
                    tokio::time::sleep(Duration::from_secs(1)).await;
                }
                Err(e) => return Err(e),
            }
        }
        self.wait_until_wall("arm", Duration::from_secs(5), |t| t.armed).await
    }
}

/// Between two log lines saying arming is still refused for the same reason.
const ARM_LOG_EVERY: Duration = Duration::from_secs(10);
/// The longest STATUSTEXT: MAVLink's 50 characters.
const STATUSTEXT_LEN: usize = 50;

/// `text` as STATUSTEXTs: one if it fits in 50 bytes (id 0), else MAVLink 2's chunks, all with
/// the nonzero `id` and `chunk_seq` 0, 1, …, cut at character boundaries, the last one shorter
/// than 50 bytes (an empty one follows a text that fills its last chunk), so that a ground station
/// that reassembles shows the whole line and one that does not shows it in pieces.
fn statustext_chunks(text: &str, id: u16, severity: MavSeverity) -> Vec<STATUSTEXT_DATA> {
    let message = |part: &str, id: u16, chunk_seq: u8| STATUSTEXT_DATA { severity, text: part.into(), id, chunk_seq };
    if text.len() <= STATUSTEXT_LEN {
        return vec![message(text, 0, 0)];
    }
    let mut chunks = Vec::new();
    let (mut rest, mut last_cut) = (text, 0);
    // At most 256 chunks (chunk_seq is a byte): 12 kB, far beyond any report.
    while !rest.is_empty() && chunks.len() < 255 {
        last_cut = rest.len().min(STATUSTEXT_LEN);
        while !rest.is_char_boundary(last_cut) {
            last_cut -= 1;
        }
        let (part, tail) = rest.split_at(last_cut);
        chunks.push(message(part, id, chunks.len() as u8));
        rest = tail;
    }
    if last_cut == STATUSTEXT_LEN {
        chunks.push(message("", id, chunks.len() as u8));
    }
    chunks
}

impl Vehicle for MavlinkVehicle {
    /// The autopilot's clock (its last timestamped position): at a simulator's speed-up it runs
    /// faster than the wall clock, and its mission times are its own.
    fn now(&self) -> f64 {
        self.telemetry.borrow().boot_s.unwrap_or_else(|| self.started.elapsed().as_secs_f64())
    }

    async fn arm_and_takeoff(&mut self, altitude: f64) -> Result<f64, VehicleError> {
        self.in_control = false;
        self.bringing_down = false;
        self.target = None;
        let ready = self.config.ready_timeout_s;
        tracing::info!("waiting for a position fix and a home position");
        self.wait_until("wait for position fix and home", ready, |t| t.fix.is_some() && t.home.is_some()).await?;
        self.home = self.telemetry.borrow().home;
        if let Some(why) = self.look().await.refusal() {
            return Err(VehicleError::InvalidState { step: "start the mission", why });
        }
        let u = self.flavour.unused();
        let steps = self.flavour.steps();
        let before = steps.before_arming(self.telemetry.borrow().custom_mode);
        self.expected_modes = before.expected;
        if let Some(mode) = before.enter {
            self.set_mode("set GUIDED", mode).await?;
            self.wait_until_wall("enter GUIDED", Duration::from_secs(5), |t| t.custom_mode == mode).await?;
        }
        self.arm().await?;
        let armed_at = self.now();
        // ArduCopter disarms ~10 s after arming without a take-off: send it right away.
        self.in_control = true;
        let takeoff_alt = steps.takeoff_altitude(self.home_amsl(), altitude);
        let climbing =
            |t: &Telemetry| t.armed && (t.on_ground == Some(false) || t.fix.is_some_and(|f| f.rel_alt > 0.5));
        let takeoff = MavCmd::MAV_CMD_NAV_TAKEOFF;
        self.climbing_to = Some(altitude);
        self.takeoff_seen.store(false, Ordering::Relaxed);
        let (sys, comp) = self.autopilot;
        let sent = self
            .command_unless(
                "take off",
                takeoff,
                |confirmation| {
                    MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
                        param1: u,
                        param2: u,
                        param3: u,
                        param4: u,
                        param5: u,
                        param6: u,
                        param7: takeoff_alt,
                        command: takeoff,
                        target_system: sys,
                        target_component: comp,
                        confirmation,
                    })
                },
                climbing,
            )
            .await;
        let climb = Self::allowance(self.flight.takeoff_t(altitude));
        let below = self.flight.arrival_tolerance.max(0.05 * altitude);
        // In the frame of the command: PX4 climbs to an AMSL altitude, and corrects its home's
        // altitude during the climb, after which its height above home falls short of it.
        let amsl = steps.takeoff_is_amsl();
        let up = move |f: &Fix| {
            if amsl { f.alt_amsl >= f64::from(takeoff_alt) - below } else { f.rel_alt >= altitude - below }
        };
        let climbed = match sent {
            Ok(()) => self.wait_until("take off", climb, |t| t.fix.is_some_and(|f| up(&f))).await,
            Err(e) => Err(e),
        };
        self.climbing_to = None;
        climbed?;
        if let Some(modes) = steps.after_climb() {
            self.expected_modes = modes;
        }
        // A new mission starts at the configured speed, whatever an aborted one left set.
        self.speed = None;
        self.send_cruise_speed("set cruise speed").await?;
        self.speed_after_first_target = steps.speed_again_after_first_target();
        Ok(armed_at)
    }

    async fn goto(&mut self, target: &Waypoint) -> Result<(), VehicleError> {
        self.check()?;
        // Until the new target is taken, neither it nor the old one tells an override.
        self.target = None;
        let speed = self.flight.with_cruise_speed(self.speed).cruise_speed;
        let to = GotoTarget { waypoint: target, home_amsl: self.home_amsl(), speed, autopilot: self.autopilot };
        let goto = self.flavour.steps().goto(to);
        match goto.clone() {
            Goto::Echoed(position_target) => {
                self.send_until_echoed(target, position_target).await?;
                if std::mem::take(&mut self.speed_after_first_target) {
                    self.send_cruise_speed("set cruise speed").await?;
                }
            }
            Goto::Acked(command) => {
                self.command("goto", command.command, |_| MavMessage::COMMAND_INT(command.clone())).await?;
            }
        }
        // Taken now: the grace for echoes of the old target starts here, not at the first send (on
        // a lossy link the resends can take longer than the grace; seen on PX4 SITL, whose
        // navigator takes up a reposition a moment after acknowledging it).
        let set_at = Instant::now();
        let distance = self.telemetry.borrow().fix.map_or(0.0, |f| offset(&f, target).0);
        let deadline_s =
            self.now() + Self::allowance(self.flight.with_cruise_speed(self.speed).rest_to_rest_t(distance));
        self.target = Some(Target { waypoint: target.clone(), goto, set_at, deadline_s, arrived: false });
        Ok(())
    }

    async fn set_speed(&mut self, speed: Option<f64>) -> Result<(), VehicleError> {
        self.check()?;
        check_speed(speed)?;
        self.speed = speed;
        self.send_cruise_speed("change speed").await
    }

    async fn wait_arrival(&mut self) -> Result<(), VehicleError> {
        let Some(target) = self.target.clone().filter(|t| !t.arrived) else { return Ok(()) };
        let tolerance = self.flight.arrival_tolerance;
        let slow = self.config.arrival_speed;
        // Held for `arrival_hold_s` of the vehicle's own clock: a simulator run faster than real
        // time holds as long as a real vehicle would.
        let hold = self.config.arrival_hold_s;
        let mut since: Option<f64> = None;
        let timeout = (target.deadline_s - self.now()).max(0.0);
        let aim = target.clone();
        let started = Instant::now();
        let mut within = move |t: &Telemetry| {
            let ok = t
                .fix
                .map(|f| (offset_to(&f, &aim), f.ground_speed))
                .is_some_and(|((h, v), speed)| h <= tolerance && v <= tolerance.max(1.0) && speed <= slow);
            let now = t.boot_s.unwrap_or_else(|| started.elapsed().as_secs_f64());
            match (ok, since) {
                (false, _) => {
                    since = None;
                    false
                }
                (true, None) => {
                    since = Some(now);
                    hold == 0.0
                }
                (true, Some(s)) => now - s >= hold,
            }
        };
        if let Err(e) = self.wait_until("wait for arrival", timeout, &mut within).await {
            return Err(match e {
                // Not there because somebody sent it elsewhere: a takeover, not a failure of ours,
                // so nothing is commanded over it (issue 26, item 4: RTL over a pilot's Hold).
                VehicleError::Timeout { .. } if self.sent_elsewhere_meanwhile().is_some() => {
                    VehicleError::Overridden(self.sent_elsewhere_meanwhile().unwrap_or_default())
                }
                VehicleError::Timeout { secs, .. } => {
                    let t = self.telemetry.borrow();
                    let ((off, up), speed) =
                        t.fix.map_or(((f64::NAN, f64::NAN), f64::NAN), |f| (offset_to(&f, &target), f.ground_speed));
                    VehicleError::Refused {
                        step: "wait for arrival",
                        why: format!(
                            "not at {} after {secs:.0} s: {off:.1} m away ({up:.1} m in height) at {speed:.1} m/s, in {}",
                            target.waypoint.id,
                            self.flavour.mode_name(t.custom_mode)
                        ),
                    }
                }
                other => other,
            });
        }
        // Held there from now on: the target stays, for [`MavlinkVehicle::sent_elsewhere`].
        if let Some(t) = &mut self.target {
            t.arrived = true;
        }
        Ok(())
    }

    async fn land_and_disarm(&mut self) -> Result<f64, VehicleError> {
        self.target = None;
        self.obey(self.flavour.steps().land()).await?;
        let altitude = self.telemetry.borrow().fix.map_or(0.0, |f| f.rel_alt);
        // Both autopilots disarm by themselves once landed; disarming is checked, not commanded.
        self.in_control = false;
        self.wait_until("land and disarm", Self::allowance(self.flight.land_t(altitude)), |t| !t.armed).await?;
        Ok(self.now())
    }

    async fn abort(&mut self, action: AbortAction) -> Result<(), VehicleError> {
        let was_in_control = std::mem::replace(&mut self.in_control, false);
        self.target = None;
        self.climbing_to = None;
        let (armed, link_ok) = {
            let t = self.telemetry.borrow();
            let silent = t.last_heartbeat.map_or(f64::INFINITY, |h| h.elapsed().as_secs_f64());
            (t.armed, silent <= self.config.heartbeat_timeout_s)
        };
        if !was_in_control || !armed || !link_ok {
            tracing::warn!(%action, was_in_control, armed, link_ok, "abort: not commanding the vehicle");
            return Ok(());
        }
        tracing::warn!(%action, "abort: commanding the vehicle");
        self.take_charge();
        self.bring_down(action).await.map(|_| ())
    }

    async fn control_lost(&self) -> VehicleError {
        let mut news = self.telemetry.clone();
        let mut lost = None;
        let _ = news
            .wait_for(|t| {
                lost = self.check_with(t).err();
                lost.is_some()
            })
            .await;
        lost.unwrap_or_else(|| VehicleError::Link("the telemetry task stopped".into()))
    }

    fn battery(&self) -> Option<f64> {
        self.telemetry.borrow().battery_pct
    }

    /// STATUSTEXT from the companion, severity INFO, for the ground station's message list:
    /// rate-limited (a burst of a few, then about two a second), cut to MAVLink's 50 characters.
    async fn report(&mut self, text: &str) {
        if !self.reports.take() {
            tracing::debug!(text, "ground station report dropped (rate limit)");
            return;
        }
        self.statustext_id = self.statustext_id.wrapping_add(1).max(1);
        for chunk in statustext_chunks(text, self.statustext_id, MavSeverity::MAV_SEVERITY_INFO) {
            if let Err(e) = self.link.send(&MavMessage::STATUSTEXT(chunk)).await {
                tracing::debug!(error = %e, "ground station report not sent");
                return;
            }
        }
    }
}

/// A token bucket: a burst of `capacity`, then `per_s` a second.
#[derive(Debug)]
struct RateLimit {
    tokens: f64,
    capacity: f64,
    per_s: f64,
    last: Instant,
}

impl RateLimit {
    fn new(capacity: f64, per_s: f64) -> Self {
        RateLimit { tokens: capacity, capacity, per_s, last: Instant::now() }
    }

    /// Takes a token, if there is one.
    fn take(&mut self) -> bool {
        let now = Instant::now();
        self.tokens = (self.tokens + now.duration_since(self.last).as_secs_f64() * self.per_s).min(self.capacity);
        self.last = now;
        if self.tokens >= 1.0 {
            self.tokens -= 1.0;
            true
        } else {
            false
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn texts(chunks: &[STATUSTEXT_DATA]) -> Vec<(String, u16, u8)> {
        chunks.iter().map(|c| (c.text.to_str().unwrap().to_string(), c.id, c.chunk_seq)).collect()
    }

    /// A report longer than a STATUSTEXT arrives whole at a ground station that reassembles
    /// MAVLink 2's chunks, instead of cut at 50 characters (an abort's reason was lost so).
    #[test]
    fn long_reports_go_out_as_chunks_and_short_ones_as_one_message() {
        let info = MavSeverity::MAV_SEVERITY_INFO;
        assert_eq!(
            texts(&statustext_chunks("staygo: r1c1 GO p=0.31", 7, info)),
            [("staygo: r1c1 GO p=0.31".into(), 0, 0)]
        );
        let reason = "staygo: mission 1 aborted: control taken away: flight mode changed to HOLD by someone else";
        let chunks = texts(&statustext_chunks(reason, 7, info));
        assert!(chunks.len() == 2 && chunks.iter().all(|c| c.1 == 7), "{chunks:?}");
        assert_eq!(chunks.iter().map(|c| c.2).collect::<Vec<_>>(), [0, 1]);
        assert_eq!(chunks.iter().map(|c| c.0.as_str()).collect::<String>(), reason, "nothing lost");
        assert_eq!(chunks[0].0.len(), 50);
        // A text that fills its last chunk is ended by an empty one; characters are never split.
        let exact = "x".repeat(100);
        let chunks = texts(&statustext_chunks(&exact, 9, info));
        assert_eq!(chunks.iter().map(|c| c.0.len()).collect::<Vec<_>>(), [50, 50, 0]);
        let wide = "é".repeat(30);
        let chunks = texts(&statustext_chunks(&wide, 9, info));
        assert_eq!(chunks.iter().map(|c| c.0.as_str()).collect::<String>(), wide);
        assert!(chunks.iter().all(|c| c.0.len() <= 50));
    }
}
