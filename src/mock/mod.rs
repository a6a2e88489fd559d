//! The mock autopilot: the vehicle side of MAVLink, in PX4 or ArduPilot flavour, flying the shared
//! flight model in scaled real time. The daemon's tests fly against it — in-process over the
//! `memory:` transport under tokio's paused clock, and end to end over real sockets — and users can
//! try the daemon with it in two terminals.
//!
//! The parts: [`airframe`] is the vehicle (commands, modes, physics) as a pure state machine;
//! [`faults`] scripts what a real flight throws at the agent and plays it; [`gcs`] is the ground
//! station the mock can play; [`track`] is where the flown track goes; [`hostile`] is foreign
//! traffic on the link. This module is the shell: the link, the clock, the telemetry streams.

pub mod airframe;
pub mod faults;
pub mod gcs;
pub mod hostile;
pub mod mission;
pub mod track;

use std::collections::HashMap;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use mavlink::dialects::ardupilotmega::{
    COMMAND_ACK_DATA, COMMAND_LONG_DATA, MavCmd, MavMessage, MavParamType, MavResult, PARAM_VALUE_DATA, STATUSTEXT_DATA,
};
use serde_json::json;
use tokio::time::Instant;

use crate::flight::FlightModel;
use crate::plan::GeoPoint;
use crate::vehicle::mavlink::link::{Endpoint, Link, LinkError};
use crate::vehicle::mavlink::signing::KeyError;
use crate::vehicle::mavlink::{COMPANION_COMPONENT, Flavour};
use airframe::{Airframe, Command};
pub use faults::Faults;
use faults::{FaultPlayer, Scripted, Verdict};
use gcs::GroundStation;
pub use track::{Track, TrackBuffer};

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
    /// Where to write the flown track.
    pub track: Track,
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
    /// Simulated seconds of flight on a full battery (0: none reported; docs/battery.md).
    pub battery_s: f64,
    /// The mission the vehicle holds, as a `.waypoints` file (read again when it changes).
    pub mission: Option<PathBuf>,
    /// Answer only the deprecated `MISSION_REQUEST`, as an old autopilot does.
    pub old_mission_requests: bool,
    /// Answer each mission item request one request late (the mission protocol's messages out of
    /// order, and stale).
    pub late_mission_items: bool,
}

impl MockConfig {
    /// A mock of `flavour` at the demo plan's home, listening on `listen`, in real time, with no
    /// faults, no track and no ground station.
    pub fn new(flavour: Flavour, listen: &str) -> Self {
        MockConfig {
            flavour,
            listen: listen.to_string(),
            speedup: 1.0,
            home: GeoPoint { lat: 39.366, lon: 22.928, alt: Some(85.0) },
            system_id: 1,
            flight: FlightModel::default(),
            ready_after_s: 2.0,
            track: Track::Off,
            faults: Faults::default(),
            seed: 1,
            mission_start_after_s: None,
            mission_start_every_s: None,
            gcs_system_id: GCS_SYSTEM,
            signing_key: None,
            battery_s: 0.0,
            mission: None,
            old_mission_requests: false,
            late_mission_items: false,
        }
    }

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

/// Why the mock could not start.
#[derive(Debug, thiserror::Error)]
pub enum MockError {
    #[error(transparent)]
    Link(#[from] LinkError),
    #[error("signing_key: {0}")]
    Key(#[from] KeyError),
    #[error("{}: {source}", path.display())]
    Track { path: PathBuf, source: std::io::Error },
    #[error("--mission {0}")]
    Mission(String),
}

/// The ground station the mock plays when it sends a mission start.
pub const GCS_SYSTEM: u8 = 255;
const GCS_COMPONENT: u8 = 190;
/// How often the simulation steps, real time.
const TICK: Duration = Duration::from_millis(20);

/// The mock running: its link, its clock, and the parts around the airframe.
struct Mock {
    cfg: MockConfig,
    link: Link,
    started: Instant,
    airframe: Airframe,
    player: FaultPlayer,
    gcs: GroundStation,
    missions: mission::Missions,
    track: track::Writer,
    /// When each requested stream is next due (real time).
    stream_due: HashMap<u32, Instant>,
    next_heartbeat: Instant,
    last_sample: f64,
}

/// Runs the mock until `shutdown` resolves. `on_listening` is told the bound address (for a
/// `udpin` link) before anything else happens.
pub async fn run(
    cfg: MockConfig,
    on_listening: impl FnOnce(Option<SocketAddr>),
    shutdown: impl std::future::Future<Output = ()>,
) -> Result<(), MockError> {
    let endpoint = Endpoint::parse(&cfg.listen)?;
    let key = match &cfg.signing_key {
        Some(path) => Some(crate::vehicle::mavlink::signing::load_key(path)?),
        None => None,
    };
    let link = Link::open(&endpoint, cfg.system_id, 1, key).await?;
    // The track exists (empty) before anyone is told where to connect.
    let track = track::Writer::open(&cfg.track).map_err(|source| MockError::Track {
        path: match &cfg.track {
            Track::File(path) => path.clone(),
            _ => PathBuf::new(),
        },
        source,
    })?;
    let mut missions = match &cfg.mission {
        Some(path) => mission::Missions::from_file(cfg.flavour, cfg.home, path).map_err(MockError::Mission)?,
        None => mission::Missions::new(cfg.flavour, cfg.home),
    };
    missions.answers_int = !cfg.old_mission_requests;
    missions.late = cfg.late_mission_items;
    on_listening(link.local_addr());
    let now = Instant::now();
    let mut mock = Mock {
        airframe: Airframe::new(cfg.flavour, cfg.home, cfg.flight, cfg.default_speed(), cfg.ready_after_s)
            .with_battery(cfg.battery_s),
        player: FaultPlayer::new(cfg.faults.clone(), cfg.seed),
        gcs: GroundStation::new(cfg.mission_start_after_s, cfg.mission_start_every_s),
        missions,
        track,
        link,
        started: now,
        stream_due: HashMap::new(),
        next_heartbeat: now,
        last_sample: f64::NEG_INFINITY,
        cfg,
    };
    let mut messages = mock.link.subscribe();
    let mut tick = tokio::time::interval(TICK);
    tokio::pin!(shutdown);
    loop {
        tokio::select! {
            _ = &mut shutdown => break,
            m = messages.recv() => match m {
                Ok((header, msg)) => mock.receive(&header, msg).await,
                Err(tokio::sync::broadcast::error::RecvError::Lagged(_)) => {}
                Err(tokio::sync::broadcast::error::RecvError::Closed) => break,
            },
            _ = tick.tick() => mock.step().await,
        }
        mock.publish().await;
    }
    Ok(())
}

impl Mock {
    /// Simulated seconds since the mock started.
    fn now(&self) -> f64 {
        self.started.elapsed().as_secs_f64() * self.cfg.speedup
    }

    /// Sends unless the drop fault eats the packet.
    async fn send(&mut self, msg: MavMessage) {
        if self.player.drops() {
            return;
        }
        if let Err(e) = self.link.send(&msg).await {
            tracing::debug!(error = %e, "not sent");
        }
    }

    /// Writes what the airframe recorded to the track, and sends the STATUSTEXTs it said.
    async fn publish(&mut self) {
        let (lines, texts) = self.airframe.drain();
        for line in lines {
            self.track.write(line);
        }
        for (severity, text) in texts {
            self.send(MavMessage::STATUSTEXT(STATUSTEXT_DATA { severity, text: text.into(), ..Default::default() }))
                .await;
        }
    }

    async fn receive(&mut self, header: &mavlink::MavHeader, msg: MavMessage) {
        if self.player.drops() {
            return;
        }
        let from_comp = header.component_id;
        let now = self.now();
        let ours = |target: u8| target == self.cfg.system_id || target == 0;
        if let Some(target) = mission_target(&msg)
            && ours(target)
        {
            let from = (u8::try_from(header.system_id).unwrap_or(0), from_comp);
            let stored = self.missions.stored;
            for answer in self.missions.answer(Instant::now(), from, &msg) {
                self.send(answer).await;
            }
            if self.missions.stored != stored {
                self.airframe.note(now, "mission_stored", json!({"items": self.missions.items().len()}));
            }
            return;
        }
        match msg {
            MavMessage::HEARTBEAT(_) if from_comp == COMPANION_COMPONENT => self.gcs.heard_companion(Instant::now()),
            MavMessage::STATUSTEXT(t) if from_comp == COMPANION_COMPONENT => {
                // What a ground station would show in its message list.
                let text = t.text.to_str().unwrap_or("").trim_end_matches('\0').to_string();
                self.airframe.note(
                    now,
                    "companion_text",
                    json!({"text": text, "severity": format!("{:?}", t.severity)}),
                );
            }
            MavMessage::COMMAND_ACK(a) if a.command == MavCmd::MAV_CMD_MISSION_START => {
                self.gcs.answered(a.result == MavResult::MAV_RESULT_ACCEPTED);
                self.airframe.note(now, "mission_start_ack", json!({"result": format!("{:?}", a.result)}));
            }
            MavMessage::COMMAND_LONG(c) if ours(c.target_system) && c.command != MavCmd::MAV_CMD_MISSION_START => {
                let p = [c.param1, c.param2, c.param3, c.param4, c.param5, c.param6, c.param7];
                self.command(Command::long(c.command, p)).await;
            }
            MavMessage::COMMAND_INT(c) if ours(c.target_system) => {
                let p = [c.param1, c.param2, c.param3, c.param4, f32::NAN, f32::NAN, f32::NAN];
                self.command(Command { command: c.command, params: p, int: Some((c.x, c.y, c.z, c.frame)) }).await;
            }
            MavMessage::PARAM_REQUEST_READ(r) if ours(r.target_system) => {
                let name = r.param_id.to_str().unwrap_or("").trim_end_matches('\0').to_string();
                if let Some(value) = self.airframe.param(&name) {
                    let answer = PARAM_VALUE_DATA {
                        param_value: value,
                        param_count: 1,
                        param_index: 0,
                        param_id: name.as_str().into(),
                        param_type: MavParamType::MAV_PARAM_TYPE_REAL32,
                    };
                    self.send(MavMessage::PARAM_VALUE(answer)).await;
                }
            }
            MavMessage::SET_POSITION_TARGET_GLOBAL_INT(t) if ours(t.target_system) => {
                let (lat, lon) = (f64::from(t.lat_int) * 1e-7, f64::from(t.lon_int) * 1e-7);
                self.airframe.position_target(now, lat, lon, f64::from(t.alt), t.coordinate_frame);
            }
            _ => tracing::trace!(from_comp, "ignored"),
        }
    }

    /// A command through the fault player to the airframe, and its answer back (unless lost).
    async fn command(&mut self, command: Command) {
        let now = self.now();
        let name = format!("{:?}", command.command);
        let result = match self.player.command(&name) {
            Verdict::Ignore => {
                self.airframe.note(now, "command_ignored", json!({"command": name}));
                return;
            }
            Verdict::Deny(result) => result,
            Verdict::Execute => match self.airframe.execute(now, &command) {
                Some(result) => result,
                None => return,
            },
        };
        self.airframe.note(now, "command", json!({"command": name, "result": format!("{result:?}")}));
        if self.player.ack_lost(&name) {
            self.airframe.note(now, "ack_lost", json!({"command": name}));
            return;
        }
        // The STATUSTEXT explaining a refusal goes out before the refusal, as the autopilots do.
        self.publish().await;
        self.send(MavMessage::COMMAND_ACK(COMMAND_ACK_DATA { command: command.command, result, ..Default::default() }))
            .await;
        for reply in self.airframe.replies() {
            self.send(reply).await;
        }
    }

    /// Advances the simulation and plays the scripted faults, then sends what is due: heartbeats,
    /// the requested streams, the ground station's mission start.
    async fn step(&mut self) {
        let now = self.now();
        self.airframe.step(now);
        for fault in self.player.due(self.airframe.since_armed(now)) {
            match fault {
                Scripted::ModeChange(name) => match self.cfg.flavour.parse_mode(&name) {
                    Some(mode) => self.airframe.enter_mode(now, mode),
                    None => tracing::warn!(mode = %name, "unknown mode in the fault script"),
                },
                Scripted::GcsHold => self.airframe.gcs_hold(now),
                Scripted::Disarm => self.airframe.disarm(now, "scripted fault"),
            }
        }
        let since_armed = self.airframe.since_armed(now);
        let real = Instant::now();
        if real >= self.next_heartbeat {
            // 1 Hz of simulated time: at a speed-up the autopilot's own timers (ArduCopter's idle
            // disarm) run faster, and the agent must still see each state change in time.
            self.next_heartbeat = real + Duration::from_secs_f64(1.0 / self.cfg.speedup.max(1.0));
            if !self.player.faults().silent_at(since_armed) {
                let heartbeat = self.airframe.heartbeat(self.player.faults().critical_at(since_armed));
                if self.player.faults().second_autopilot {
                    hostile::second_autopilot(&self.link, &heartbeat).await;
                }
                self.send(MavMessage::HEARTBEAT(heartbeat.clone())).await;
                // A file standing for an upload may have changed: then MISSION_CURRENT says so.
                if self.missions.refresh() {
                    self.airframe.note(now, "mission_stored", json!({"items": self.missions.items().len()}));
                }
                self.send(self.missions.current()).await;
                if self.player.faults().junk {
                    hostile::junk(&self.link, self.cfg.system_id, &heartbeat).await;
                }
            }
        }
        let streams: Vec<(u32, Duration)> = self.airframe.streams().iter().map(|(&id, &every)| (id, every)).collect();
        self.stream_due.retain(|id, _| streams.iter().any(|(s, _)| s == id));
        for (id, every) in streams {
            let due = self.stream_due.entry(id).or_insert(real);
            if real < *due {
                continue;
            }
            *due = real + every;
            if let Some(msg) = self.airframe.stream_message(now, id) {
                self.send(msg).await;
            }
        }
        for ask in self.missions.tick(real) {
            self.send(ask).await;
        }
        if now - self.last_sample >= 1.0 && !self.airframe.motion().is_grounded() {
            self.last_sample = now;
            self.airframe.note(now, "pos", json!({}));
        }
        if self.gcs.due(real) {
            let start = MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
                command: MavCmd::MAV_CMD_MISSION_START,
                target_system: self.cfg.system_id,
                target_component: COMPANION_COMPONENT,
                ..Default::default()
            });
            if let Err(e) = self.link.send_as(self.cfg.gcs_system_id, GCS_COMPONENT, &start).await {
                tracing::warn!(error = %e, "mission start not sent");
            }
            self.airframe.note(now, "mission_start_sent", json!({}));
        }
    }
}

/// The system a mission-protocol message is for, if it is one the vehicle answers.
#[allow(deprecated)] // MISSION_REQUEST: answered, as the autopilots still do.
fn mission_target(msg: &MavMessage) -> Option<u8> {
    match msg {
        MavMessage::MISSION_REQUEST_LIST(m) => Some(m.target_system),
        MavMessage::MISSION_REQUEST_INT(m) => Some(m.target_system),
        MavMessage::MISSION_REQUEST(m) => Some(m.target_system),
        MavMessage::MISSION_COUNT(m) => Some(m.target_system),
        MavMessage::MISSION_ITEM_INT(m) => Some(m.target_system),
        _ => None,
    }
}
