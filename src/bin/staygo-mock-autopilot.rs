//! `staygo-mock-autopilot`: the vehicle side of MAVLink, for trying and testing the daemon without
//! a drone. It flies the same flight model as the simulator, `--speedup` times faster than real time.

use std::io::Write as _;
use std::path::PathBuf;
use std::process::ExitCode;

use clap::Parser;

use staygo_agent::check::Validate;
use staygo_agent::flight::FlightModel;
use staygo_agent::mock::{self, Faults, MockConfig};
use staygo_agent::plan::GeoPoint;
use staygo_agent::vehicle::mavlink::Flavour;

#[derive(Debug, Parser)]
#[command(name = "staygo-mock-autopilot", version, about = "A mock PX4 / ArduPilot multicopter over MAVLink")]
struct Cli {
    /// Which autopilot to behave like.
    #[arg(long, value_enum, default_value_t = Flavour::ArduPilot)]
    flavour: Flavour,
    /// Where to listen: udpin:HOST:PORT (port 0 picks a free port, printed on stdout), tcpin:HOST:PORT, …
    #[arg(long, default_value = "udpin:127.0.0.1:14550")]
    listen: String,
    /// Simulated seconds per real second.
    #[arg(long, default_value_t = 1.0)]
    speedup: f64,
    /// Home as LAT,LON,ALT_AMSL.
    #[arg(long, default_value = "39.366,22.928,85", value_parser = parse_home)]
    home: GeoPoint,
    /// MAVLink system id of the vehicle.
    #[arg(long, default_value_t = 1)]
    system_id: u8,
    /// Simulated seconds of flight on a full battery, reported in SYS_STATUS and BATTERY_STATUS;
    /// 0: none. PX4 swaps it on disarm (as SIH does), ArduPilot on MAV_CMD_BATTERY_RESET.
    #[arg(long, default_value_t = 0.0)]
    battery_s: f64,
    /// The mission the vehicle holds, as a Mission Planner .waypoints file (QGC WPL 110), as if a
    /// ground station had uploaded it; read again whenever the file changes. Ground stations may
    /// also upload one over MAVLink.
    #[arg(long, value_name = "FILE")]
    mission: Option<PathBuf>,
    /// Answer only the deprecated MISSION_REQUEST, not MISSION_REQUEST_INT, as an old autopilot.
    #[arg(long)]
    old_mission_requests: bool,
    /// Answer each mission item request only when the next one comes: out of order, and stale.
    #[arg(long)]
    late_mission_items: bool,
    /// Simulated seconds until the position fix and home are there (arming is refused before).
    #[arg(long, default_value_t = 2.0)]
    ready_after: f64,
    /// Write the flown track here (JSON lines).
    #[arg(long)]
    track: Option<PathBuf>,
    /// Scripted faults (TOML; see the README).
    #[arg(long)]
    faults: Option<PathBuf>,
    /// Drop this fraction of packets, each way.
    #[arg(long)]
    drop: Option<f64>,
    /// Answer a command with a failure (COUNT times, default once), e.g. MAV_CMD_NAV_TAKEOFF:DENIED.
    #[arg(long, value_name = "CMD:RESULT[:COUNT]", value_parser = Faults::parse_deny)]
    deny: Vec<mock::faults::Denial>,
    /// Go silent at AT for DURATION, simulated seconds after first arming.
    #[arg(long, value_name = "AT:DURATION", value_parser = Faults::parse_heartbeat_stop)]
    heartbeat_stop: Vec<mock::faults::HeartbeatStop>,
    /// Switch to MODE as a pilot would, AT simulated seconds after first arming.
    #[arg(long, value_name = "AT:MODE", value_parser = Faults::parse_mode_change)]
    mode_change: Vec<mock::faults::ModeChange>,
    /// Never answer this command (or only its first COUNT sends).
    #[arg(long, value_name = "CMD[:COUNT]", value_parser = Faults::parse_ignore)]
    ignore: Vec<mock::faults::Ignore>,
    /// Disarm by itself (a motor failure) at AT simulated seconds after first arming.
    #[arg(long, value_name = "AT", value_parser = Faults::parse_at)]
    disarm_at: Vec<mock::faults::At>,
    /// Report system status CRITICAL from AT simulated seconds after first arming.
    #[arg(long, value_name = "AT", value_parser = Faults::parse_at)]
    critical_at: Vec<mock::faults::At>,
    /// Send hostile traffic with every heartbeat: bad frames and messages from other systems.
    #[arg(long)]
    junk: bool,
    /// Another multicopter's autopilot (system 42) on the link, heard just before the vehicle.
    #[arg(long)]
    second_autopilot: bool,
    /// Obey this command but lose its acknowledgement (COUNT times, default once).
    #[arg(long, value_name = "CMD[:COUNT]", value_parser = Faults::parse_lose_ack)]
    lose_ack: Vec<mock::faults::LostAck>,
    /// A ground station presses Hold at AT simulated seconds after first arming.
    #[arg(long, value_name = "AT", value_parser = Faults::parse_at)]
    gcs_hold_at: Vec<mock::faults::At>,
    /// The system id the mock's ground station sends MAV_CMD_MISSION_START from.
    #[arg(long, default_value_t = mock::GCS_SYSTEM)]
    gcs_system_id: u8,
    /// Sign with this MAVLink 2 key file and accept only signed messages.
    #[arg(long)]
    signing_key: Option<PathBuf>,
    /// Act as the ground station too: send MAV_CMD_MISSION_START this many seconds after the
    /// companion's first heartbeat.
    #[arg(long)]
    send_mission_start: Option<f64>,
    /// Send the mission start again every this many seconds.
    #[arg(long, requires = "send_mission_start")]
    mission_start_every: Option<f64>,
    /// Seed of the packet-drop fault.
    #[arg(long, default_value_t = 1)]
    seed: u64,
}

fn parse_home(s: &str) -> Result<GeoPoint, String> {
    let v: Vec<f64> =
        s.split(',').map(|x| x.trim().parse::<f64>()).collect::<Result<_, _>>().map_err(|e| e.to_string())?;
    match v[..] {
        [lat, lon, alt] if (-90.0..=90.0).contains(&lat) && (-180.0..=180.0).contains(&lon) => {
            Ok(GeoPoint { lat, lon, alt: Some(alt) })
        }
        _ => Err(format!("{s:?}: expected LAT,LON,ALT_AMSL")),
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> Result<(), String> {
    let mut faults = match &cli.faults {
        Some(path) => Faults::load(path).map_err(|e| e.to_string())?,
        None => Faults::default(),
    };
    if let Some(d) = cli.drop {
        faults.drop = d;
    }
    faults.deny.extend(cli.deny);
    faults.heartbeat_stop.extend(cli.heartbeat_stop);
    faults.mode_change.extend(cli.mode_change);
    faults.ignore.extend(cli.ignore);
    faults.disarm.extend(cli.disarm_at);
    faults.critical.extend(cli.critical_at);
    faults.junk |= cli.junk;
    faults.second_autopilot |= cli.second_autopilot;
    faults.lose_ack.extend(cli.lose_ack);
    faults.gcs_hold.extend(cli.gcs_hold_at);
    faults.validate().map_err(|e| format!("faults: {e}"))?;
    if !(cli.speedup.is_finite() && cli.speedup > 0.0) {
        return Err(format!("--speedup: {} must be a positive number", cli.speedup));
    }
    if !(cli.battery_s.is_finite() && (0.0..=86_400.0).contains(&cli.battery_s)) {
        return Err(format!("--battery-s: {} must be 0 (none) to 86400 s", cli.battery_s));
    }
    let config = MockConfig {
        flavour: cli.flavour,
        listen: cli.listen,
        speedup: cli.speedup,
        home: cli.home,
        system_id: cli.system_id,
        flight: FlightModel::default(),
        ready_after_s: cli.ready_after,
        track: cli.track.map(mock::Track::File).unwrap_or_default(),
        faults,
        seed: cli.seed,
        mission_start_after_s: cli.send_mission_start,
        mission_start_every_s: cli.mission_start_every,
        gcs_system_id: cli.gcs_system_id,
        signing_key: cli.signing_key,
        battery_s: cli.battery_s,
        mission: cli.mission,
        old_mission_requests: cli.old_mission_requests,
        late_mission_items: cli.late_mission_items,
    };
    let runtime = tokio::runtime::Builder::new_current_thread().enable_all().build().map_err(|e| e.to_string())?;
    runtime.block_on(async {
        let flavour = config.flavour;
        let shutdown = async {
            let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()).ok();
            tokio::select! {
                _ = tokio::signal::ctrl_c() => {}
                _ = async { match term.as_mut() { Some(t) => { t.recv().await; } None => std::future::pending::<()>().await } } => {}
            }
        };
        mock::run(
            config,
            |addr| {
                if let Some(addr) = addr {
                    println!("listening on {addr}");
                    let _ = std::io::stdout().flush();
                }
                tracing::info!(?flavour, "mock autopilot up");
            },
            shutdown,
        )
        .await
        .map_err(|e| e.to_string())
    })
}
