//! The daemon against real autopilots: ArduCopter SITL and PX4 SITL with the SIH quadrotor. These
//! run only when environment variables point at an installed SITL, and are skipped with one line
//! otherwise (see `sitl/README.md`):
//!
//! - `STAYGO_SITL_ARDUPILOT`: the `arducopter` binary (`…/build/sitl/bin/arducopter`); its default
//!   parameters are taken from `…/Tools/autotest/default_params/copter.parm` of the same checkout,
//!   or from `STAYGO_SITL_ARDUPILOT_DEFAULTS`.
//! - `STAYGO_SITL_PX4`: PX4's build directory (`…/build/px4_sitl_default`, with `bin/px4`, `etc/`).
//! - `STAYGO_SITL_SPEEDUP`: simulated seconds per real second (default 5).
//!
//! One simulator runs at a time (they need the machine's cores). Each test starts its own, at the
//! demo plan's home, in a fresh directory, and kills it at the end. What the vehicle did is read
//! from a ground-station link of the test's own (the `staygo_agent` MAVLink link, system 255),
//! and the mission-start test uses a ground station written with pymavlink (`sitl/gcs.py`), in a
//! venv the test makes under `target/`.

use nix::sys::signal::{Signal, killpg};
use nix::unistd::Pid;
use std::io::{BufRead, BufReader};
use std::net::UdpSocket;
use std::os::unix::process::CommandExt as _;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use mavlink::dialects::ardupilotmega::{
    COMMAND_INT_DATA, COMMAND_LONG_DATA, HEARTBEAT_DATA, MavAutopilot, MavCmd, MavFrame, MavMessage, MavModeFlag,
    MavState, MavType,
};
use serde_json::Value;

use staygo_agent::vehicle::mavlink::link::{Endpoint, Link};

mod common;

const AGENT: &str = env!("CARGO_BIN_EXE_staygo-agent");
/// The demo plan's home, where every simulator is started.
const HOME: (f64, f64, f64) = (39.366, 22.928, 85.0);
/// Real seconds processing takes in the scripts below.
const PROCESS_S: f64 = 1.0;
/// Real seconds the action takes.
const ACT_S: f64 = 0.5;

/// One simulator at a time.
static ONE_AT_A_TIME: Mutex<()> = Mutex::new(());

fn repo(path: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(path)
}

fn speedup() -> f64 {
    std::env::var("STAYGO_SITL_SPEEDUP").ok().and_then(|s| s.parse().ok()).unwrap_or(5.0)
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Flavour {
    ArduPilot,
    Px4,
}

/// Where an installed SITL is, or `None` (and the one line saying the test is skipped).
fn installed(flavour: Flavour, test: &str) -> Option<PathBuf> {
    let var = match flavour {
        Flavour::ArduPilot => "STAYGO_SITL_ARDUPILOT",
        Flavour::Px4 => "STAYGO_SITL_PX4",
    };
    match std::env::var_os(var).map(PathBuf::from) {
        Some(path) if path.exists() => Some(path),
        _ => {
            println!("skipped {test}: set {var} to an installed SITL (sitl/README.md)");
            None
        }
    }
}

/// A free UDP port on 127.0.0.1.
fn free_port() -> u16 {
    UdpSocket::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

/// A running simulator, stopped (its whole process group) when dropped.
struct Sitl {
    child: Child,
    _dir: tempfile::TempDir,
    /// Where the autopilot sends the companion's link (UDP).
    agent_port: u16,
    /// How a ground station reaches it.
    gcs: String,
}

impl Sitl {
    /// The simulator's last lines of output, for a failure's message.
    fn tail(&self) -> String {
        let text = std::fs::read_to_string(self._dir.path().join("sitl.log")).unwrap_or_default();
        let lines: Vec<&str> = text.lines().collect();
        format!("\n--- simulator, last lines ---\n{}", lines[lines.len().saturating_sub(30)..].join("\n"))
    }
}

impl Drop for Sitl {
    fn drop(&mut self) {
        let group = Pid::from_raw(self.child.id() as i32);
        // The simulator's own process group, made at spawn.
        let _ = killpg(group, Signal::SIGTERM);
        let deadline = Instant::now() + Duration::from_secs(5);
        while self.child.try_wait().ok().flatten().is_none() && Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(50));
        }
        let _ = killpg(group, Signal::SIGKILL);
        let _ = self.child.wait();
    }
}

/// Starts the simulator at the demo's home; the companion link goes to UDP `agent_port`.
fn start_sitl(flavour: Flavour, path: &Path, agent_port: u16) -> Sitl {
    start_sitl_with(flavour, path, agent_port, &[])
}

/// [`start_sitl`] with parameters set at boot: ArduPilot's from an extra defaults file, PX4's
/// from `PX4_PARAM_*` variables.
fn start_sitl_with(flavour: Flavour, path: &Path, agent_port: u16, params: &[(&str, f64)]) -> Sitl {
    start_sitl_at(flavour, path, agent_port, params, speedup())
}

/// [`start_sitl_with`] at speed-up `s`, whatever `STAYGO_SITL_SPEEDUP` says.
fn start_sitl_at(flavour: Flavour, path: &Path, agent_port: u16, params: &[(&str, f64)], s: f64) -> Sitl {
    let dir = tempfile::tempdir().unwrap();
    let log = std::fs::File::create(dir.path().join("sitl.log")).unwrap();
    let (mut cmd, gcs) = match flavour {
        Flavour::ArduPilot => {
            let defaults = std::env::var_os("STAYGO_SITL_ARDUPILOT_DEFAULTS").map(PathBuf::from).unwrap_or_else(|| {
                path.ancestors().nth(4).unwrap_or(path).join("Tools/autotest/default_params/copter.parm")
            });
            let extra = dir.path().join("extra.parm");
            let lines: String = params.iter().map(|(k, v)| format!("{k} {v}\n")).collect();
            std::fs::write(&extra, lines).unwrap();
            let gcs_port = free_port();
            let mut cmd = Command::new(path);
            cmd.args(["--model", "quad", "--speedup", &s.to_string(), "-I", "0", "--sysid", "1"])
                .arg("--home")
                .arg(format!("{},{},{},0", HOME.0, HOME.1, HOME.2))
                .arg("--defaults")
                .arg(format!("{},{}", defaults.display(), extra.display()))
                .args(["--serial0", "tcp:0"])
                .arg("--serial1")
                .arg(format!("udpclient:127.0.0.1:{agent_port}"))
                .arg("--serial2")
                .arg(format!("udpclient:127.0.0.1:{gcs_port}"));
            (cmd, format!("udpin:127.0.0.1:{gcs_port}"))
        }
        Flavour::Px4 => {
            let mut cmd = Command::new(path.join("bin/px4"));
            cmd.args(["-d", "-i", "0", "-w"])
                .arg(dir.path())
                .arg(path.join("etc"))
                .env("PX4_SYS_AUTOSTART", "10040")
                .env("PX4_SIMULATOR", "sihsim")
                .env("PX4_SIM_MODEL", "sihsim_quadx")
                .env("PX4_SIM_SPEED_FACTOR", s.to_string())
                .env("PX4_HOME_LAT", HOME.0.to_string())
                .env("PX4_HOME_LON", HOME.1.to_string())
                .env("PX4_HOME_ALT", HOME.2.to_string())
                .env("PX4_PARAM_SDLOG_MODE", "-1");
            // SIH's default battery drains by half in a minute, then holds at 50 %: unlike any
            // battery, and read in flight as one about to be empty. Unless a test sets its own,
            // one that lasts an hour.
            if !params.iter().any(|(k, _)| *k == "SIM_BAT_DRAIN") {
                cmd.env("PX4_PARAM_SIM_BAT_DRAIN", "3600");
            }
            for (k, v) in params {
                cmd.env(format!("PX4_PARAM_{k}"), v.to_string());
            }
            assert_eq!(agent_port, 14540, "PX4 instance 0 sends its onboard link to 14540");
            (cmd, "udpout:127.0.0.1:18570".to_string())
        }
    };
    cmd.current_dir(dir.path()).stdin(Stdio::null()).stdout(log.try_clone().unwrap()).stderr(log).process_group(0);
    let child = cmd.spawn().unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    Sitl { child, _dir: dir, agent_port, gcs }
}

/// What the test's own ground-station link saw of the vehicle.
#[derive(Debug, Clone, Copy, Default)]
struct Sample {
    /// Vehicle time, s.
    t: f64,
    ground_speed: f64,
    rel_alt: f64,
    armed: bool,
}

/// A ground-station link of the test's: sends a GCS heartbeat, records the vehicle's positions
/// and state, and can send commands as the operator would.
struct Gcs {
    runtime: tokio::runtime::Runtime,
    link: Arc<Link>,
    samples: Arc<Mutex<Vec<Sample>>>,
    stop: Arc<AtomicBool>,
}

impl Gcs {
    fn open(sitl: &Sitl) -> Gcs {
        let runtime = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build().unwrap();
        let endpoint = Endpoint::parse(&sitl.gcs).unwrap();
        let link = Arc::new(runtime.block_on(Link::open(&endpoint, 255, 190, None)).unwrap());
        let samples = Arc::new(Mutex::new(Vec::new()));
        let stop = Arc::new(AtomicBool::new(false));
        let (l, s, st) = (link.clone(), samples.clone(), stop.clone());
        runtime.spawn(async move {
            let mut messages = l.subscribe();
            let (mut armed, mut last) = (false, Instant::now() - Duration::from_secs(5));
            while !st.load(Ordering::Relaxed) {
                if last.elapsed() > Duration::from_secs(1) {
                    last = Instant::now();
                    let hb = MavMessage::HEARTBEAT(HEARTBEAT_DATA {
                        custom_mode: 0,
                        mavtype: MavType::MAV_TYPE_GCS,
                        autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
                        base_mode: MavModeFlag::empty(),
                        system_status: MavState::MAV_STATE_ACTIVE,
                        mavlink_version: 3,
                    });
                    let _ = l.send(&hb).await;
                    // ArduPilot streams to a link only what it is asked for.
                    let interval = MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
                        command: MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
                        param1: 33.0,
                        param2: 100_000.0,
                        target_system: 1,
                        target_component: 1,
                        ..Default::default()
                    });
                    let _ = l.send(&interval).await;
                }
                let Ok(Ok((header, msg))) = tokio::time::timeout(Duration::from_millis(200), messages.recv()).await
                else {
                    continue;
                };
                if header.system_id != 1 || header.component_id != 1 {
                    continue;
                }
                match msg {
                    MavMessage::HEARTBEAT(hb) => {
                        armed = hb.base_mode.contains(MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED);
                    }
                    MavMessage::GLOBAL_POSITION_INT(p) if p.lat != 0 => s.lock().unwrap().push(Sample {
                        t: f64::from(p.time_boot_ms) / 1000.0,
                        ground_speed: f64::from(p.vx).hypot(f64::from(p.vy)) / 100.0,
                        rel_alt: f64::from(p.relative_alt) / 1000.0,
                        armed,
                    }),
                    _ => {}
                }
            }
        });
        Gcs { runtime, link, samples, stop }
    }

    fn samples(&self) -> Vec<Sample> {
        self.samples.lock().unwrap().clone()
    }

    fn last(&self) -> Sample {
        self.samples().last().copied().unwrap_or_default()
    }

    /// Waits (bounded) until `until` holds for the last sample.
    fn wait_for(&self, limit: Duration, what: &str, until: impl Fn(&Sample) -> bool) {
        let deadline = Instant::now() + limit;
        while !until(&self.last()) {
            assert!(Instant::now() < deadline, "{what}: not within {limit:?} (last: {:?})", self.last());
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// [`Gcs::command`] as COMMAND_INT with no position (x, y, z unset), as QGroundControl sends
    /// a reposition.
    fn command_int(&self, command: MavCmd, p: [f32; 4]) {
        let msg = MavMessage::COMMAND_INT(COMMAND_INT_DATA {
            command,
            param1: p[0],
            param2: p[1],
            param3: p[2],
            param4: p[3],
            x: i32::MAX,
            y: i32::MAX,
            z: f32::NAN,
            // PX4 takes COMMAND_INT only in this frame.
            #[allow(deprecated)]
            frame: MavFrame::MAV_FRAME_GLOBAL_INT,
            target_system: 1,
            target_component: 1,
            current: 0,
            autocontinue: 0,
        });
        let link = self.link.clone();
        self.runtime.block_on(async move {
            for _ in 0..3 {
                let _ = link.send(&msg).await;
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
        });
    }

    /// Sends a command to the autopilot as the ground station's operator would.
    fn command(&self, command: MavCmd, p: [f32; 7]) {
        let msg = MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
            command,
            param1: p[0],
            param2: p[1],
            param3: p[2],
            param4: p[3],
            param5: p[4],
            param6: p[5],
            param7: p[6],
            target_system: 1,
            target_component: 1,
            confirmation: 0,
        });
        let link = self.link.clone();
        self.runtime.block_on(async move {
            for _ in 0..3 {
                let _ = link.send(&msg).await;
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
        });
    }
}

impl Drop for Gcs {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
    }
}

/// A test's files: the payload scripts, the config, the plan, the state directory.
struct Setup {
    dir: tempfile::TempDir,
    config: PathBuf,
    plan: PathBuf,
}

impl Setup {
    /// `process` runs for PROCESS_S real seconds (touching `started` first and `finished` last)
    /// and reports an event at r2c2 only; the action touches `acted`. The plan's timing says the
    /// same in the vehicle's time, so the flight model predicts the mission.
    fn new(connect: &str, extra: &str) -> Setup {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        let process = d.join("process.sh");
        std::fs::write(
            &process,
            format!(
                "#!/bin/sh\ntouch {started}/started-$STAYGO_POINT\nsleep {PROCESS_S}\ntouch {started}/finished-$STAYGO_POINT\n\
                 if [ \"$STAYGO_POINT\" = r2c2 ]; then echo '{{\"event\": true}}'; else echo '{{\"event\": false}}'; fi\n",
                started = d.display()
            ),
        )
        .unwrap();
        std::fs::set_permissions(&process, std::os::unix::fs::PermissionsExt::from_mode(0o755)).unwrap();
        let config = d.join("staygo.toml");
        // 1 s unless the test sets its own.
        let timeout = if extra.contains("command_timeout_s") { "" } else { "command_timeout_s = 1.0\n" };
        std::fs::write(
            &config,
            format!(
                "[mavlink]\nconnect = \"{connect}\"\n{timeout}{extra}\n[log]\nformat = \"json\"\n\
                 [payload]\nprocess = \"{}\"\nact = \"sleep {ACT_S}; touch {}/acted-$STAYGO_POINT\"\noutput_dir = \"{}\"\n",
                process.display(),
                d.display(),
                d.join("data").display()
            ),
        )
        .unwrap();
        let mut plan: Value =
            serde_json::from_str(&std::fs::read_to_string(repo("examples/demo3x3.json")).unwrap()).unwrap();
        let s = speedup();
        plan["timing"] = serde_json::json!({"senseT": 0.0, "procT": PROCESS_S * s, "actT": ACT_S * s});
        let plan_path = d.join("plan.json");
        std::fs::write(&plan_path, plan.to_string()).unwrap();
        Setup { dir, config, plan: plan_path }
    }

    fn args(&self, method: &str, missions: u32, more: &[&str]) -> Vec<String> {
        let mut args: Vec<String> = [
            "--mission",
            self.plan.to_str().unwrap(),
            "--autopilot",
            "mavlink",
            "--config",
            self.config.to_str().unwrap(),
            "--state-dir",
            self.dir.path().join("state").to_str().unwrap(),
            "--method",
            method,
            "--missions",
            &missions.to_string(),
            "--summary",
            "json",
        ]
        .iter()
        .map(|s| s.to_string())
        .collect();
        args.extend(more.iter().map(|s| s.to_string()));
        args
    }

    fn file(&self, name: &str) -> PathBuf {
        self.dir.path().join(name)
    }

    fn mission_log(&self, method: &str) -> Vec<Value> {
        let folder = common::plan_folder(&self.dir.path().join("state")).unwrap();
        let text = std::fs::read_to_string(folder.join(format!("{method}.missions.jsonl"))).unwrap_or_default();
        text.lines().map(|l| serde_json::from_str(l).unwrap()).collect()
    }
}

/// Runs the agent to the end (killed after `limit`), its stderr to a file.
fn run_agent(args: &[String], log: &Path, limit: Duration) -> Output {
    let mut child = spawn_agent(args, log);
    let deadline = Instant::now() + limit;
    while child.try_wait().unwrap().is_none() {
        if Instant::now() > deadline {
            let _ = child.kill();
            panic!("agent did not finish within {limit:?}: {}", std::fs::read_to_string(log).unwrap_or_default());
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    let out = child.wait_with_output().unwrap();
    common::json_log_lines(&std::fs::read_to_string(log).unwrap());
    out
}

/// An agent's process, killed when dropped while it still runs: a test that fails with one running
/// must not leave it to hold the link's port for the next test.
struct AgentProcess(Option<Child>);

impl std::ops::Deref for AgentProcess {
    type Target = Child;

    fn deref(&self) -> &Child {
        self.0.as_ref().expect("the agent's process")
    }
}

impl std::ops::DerefMut for AgentProcess {
    fn deref_mut(&mut self) -> &mut Child {
        self.0.as_mut().expect("the agent's process")
    }
}

impl AgentProcess {
    fn wait_with_output(mut self) -> std::io::Result<Output> {
        self.0.take().expect("the agent's process").wait_with_output()
    }
}

impl Drop for AgentProcess {
    fn drop(&mut self) {
        if let Some(child) = &mut self.0 {
            let _ = child.kill();
            let _ = child.wait();
        }
    }
}

fn spawn_agent(args: &[String], log: &Path) -> AgentProcess {
    let child =
        Command::new(AGENT).args(args).stdout(Stdio::piped()).stderr(std::fs::File::create(log).unwrap()).spawn();
    AgentProcess(Some(child.unwrap()))
}

fn summaries(out: &Output, log: &Path) -> Vec<Value> {
    assert!(out.status.success(), "agent failed: {}", std::fs::read_to_string(log).unwrap_or_default());
    String::from_utf8_lossy(&out.stdout).lines().map(|l| serde_json::from_str(l).unwrap()).collect()
}

fn agent_connect(sitl: &Sitl) -> String {
    format!("udpin:127.0.0.1:{}", sitl.agent_port)
}

fn agent_port(flavour: Flavour) -> u16 {
    match flavour {
        Flavour::ArduPilot => free_port(),
        Flavour::Px4 => 14540,
    }
}

/// The flight model's prediction of a mission flown with `decisions` and `events`, at the plan's
/// timing and the speed the vehicle flew.
fn predicted_time(plan: &Path, cruise: f64, m: &Value) -> f64 {
    use staygo_agent::decision::Decision;
    let route = staygo_agent::plan::load(plan).unwrap().route(None).unwrap();
    let flight = staygo_agent::flight::FlightModel { cruise_speed: cruise, ..Default::default() };
    let decisions: Vec<Decision> = m["decisions"]
        .as_str()
        .unwrap()
        .chars()
        .map(|c| if c == 'S' { Decision::Stay } else { Decision::Go })
        .collect();
    // The scripts report one event, at r2c2 (the fifth point).
    let events: Vec<bool> = (0..decisions.len()).map(|i| i == 4).collect();
    staygo_agent::time_model::mission_time(&route, &flight, &decisions, &events)
}

/// Two missions of the demo plan, learning between them; the speed flown is the cruise speed.
fn two_missions_at_the_cruise_speed(flavour: Flavour, test: &str) {
    let Some(path) = installed(flavour, test) else { return };
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let sitl = start_sitl(flavour, &path, agent_port(flavour));
    let gcs = Gcs::open(&sitl);
    let setup = Setup::new(&agent_connect(&sitl), "");
    let log = setup.file("agent.log");
    // One mission a run, on a fresh battery each.
    let mut m = Vec::new();
    for _ in 0..2 {
        let out = run_agent(&setup.args("2bit", 1, &[]), &log, Duration::from_secs(600));
        assert!(
            out.status.success(),
            "agent failed: {}{}",
            std::fs::read_to_string(&log).unwrap_or_default(),
            sitl.tail()
        );
        m.extend(summaries(&out, &log));
        fresh_battery(flavour, &gcs);
    }
    assert_eq!(m.len(), 2);
    assert_eq!(m[0]["decisions"], "SSSSSSSSS");
    assert_eq!(m[1]["decisions"], "GGGGSGGGG", "learned between the missions");
    let err = std::fs::read_to_string(&log).unwrap();
    for refusal in err.lines().filter(|l| l.contains("arming refused")) {
        let line: Value = serde_json::from_str(refusal).unwrap();
        let reason = line["fields"]["reason"].as_str().unwrap_or("");
        println!("{test}: arming refused: {reason}");
        assert!(!reason.contains("Arming motors"), "an INFO text given as the reason: {reason}");
        if flavour == Flavour::ArduPilot {
            assert!(reason.contains("(Arm: ") || reason.contains("(PreArm: "), "ArduCopter's own reason: {reason}");
        }
    }
    let flying: Vec<Sample> = gcs.samples().into_iter().filter(|s| s.armed && s.rel_alt > 15.0).collect();
    let fastest = flying.iter().map(|s| s.ground_speed).fold(0.0, f64::max);
    println!("{test}: fastest ground speed flown {fastest:.2} m/s (cruise_speed 4)");
    assert!((3.6..=4.6).contains(&fastest), "flew at {fastest:.2} m/s, not the cruise speed 4");
    for mission in &m {
        let measured = mission["mission_time_s"].as_f64().unwrap();
        let model = predicted_time(&setup.plan, 4.0, mission);
        println!(
            "{test}: mission {} ({}) measured {measured:.1} s of vehicle time, flight model {model:.1} s at 4 m/s: {:+.0} %",
            mission["mission"],
            mission["decisions"],
            100.0 * (measured / model - 1.0)
        );
        assert!(measured > 0.8 * model && measured < 2.5 * model, "{measured} s against {model} s");
    }
}

/// The flight model calibrated by flying (docs/calibration.md): a mission of stays times every
/// leg, the take-off and the landing; two missions of goes then fly calibrated, the second with its
/// fly-back calibrated too. Each mission's time is predicted by the bare model and by the
/// calibration in force, and the calibrated one must be the closer.
fn calibration_brings_the_prediction_to_the_flown_time(flavour: Flavour, test: &str) {
    let Some(path) = installed(flavour, test) else { return };
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let sitl = start_sitl(flavour, &path, agent_port(flavour));
    let gcs = Gcs::open(&sitl);
    let setup = Setup::new(&agent_connect(&sitl), "[calibration]\nmin_samples = 1\n");
    let log = setup.file("agent.log");
    for method in ["stay", "go", "go"] {
        let out = run_agent(&setup.args(method, 1, &[]), &log, Duration::from_secs(600));
        assert!(
            out.status.success(),
            "agent failed: {}{}",
            std::fs::read_to_string(&log).unwrap_or_default(),
            sitl.tail()
        );
        fresh_battery(flavour, &gcs);
    }
    let records: Vec<Value> = ["stay", "go"].iter().flat_map(|m| setup.mission_log(m)).collect();
    assert_eq!(records.len(), 3);
    let route = staygo_agent::plan::load(&setup.plan).unwrap().route(None).unwrap();
    let flight = staygo_agent::flight::FlightModel::default();
    let mut errors = Vec::new();
    for r in &records {
        let measured = r["mission_time_s"].as_f64().unwrap();
        let calibrated = r["predicted_time_s"].as_f64().unwrap();
        let decisions: Vec<staygo_agent::decision::Decision> = r["points"]
            .as_array()
            .unwrap()
            .iter()
            .map(|p| serde_json::from_value(p["decision"].clone()).unwrap())
            .collect();
        let events: Vec<bool> = r["points"].as_array().unwrap().iter().map(|p| p["event"].as_bool().unwrap()).collect();
        let model = staygo_agent::time_model::mission_time(&route, &flight, &decisions, &events);
        let legs = r["legs"].as_array().unwrap();
        let ratios: Vec<String> = legs
            .iter()
            .map(|l| {
                format!(
                    "{} {:.2}",
                    l["kind"].as_str().unwrap(),
                    l["measured_s"].as_f64().unwrap() / l["model_s"].as_f64().unwrap()
                )
            })
            .collect();
        println!(
            "{test}: mission {} ({}): measured {measured:.1} s; bare model {model:.1} s ({:+.1} %); calibrated {calibrated:.1} s ({:+.1} %); scale {}; measured/model per leg: {}",
            r["mission"],
            r["method"].as_str().unwrap(),
            100.0 * (model / measured - 1.0),
            100.0 * (calibrated / measured - 1.0),
            r["scale"],
            ratios.join(", ")
        );
        errors.push(((model / measured - 1.0).abs(), (calibrated / measured - 1.0).abs()));
    }
    let calibration: Value = serde_json::from_str(
        &std::fs::read_to_string(common::autopilot_calibration(&setup.dir.path().join("state"))).unwrap(),
    )
    .unwrap();
    println!("{test}: calibration after three missions: {calibration}");
    // Mission 1 flew the bare model: the two predictions are one.
    assert!((errors[0].0 - errors[0].1).abs() < 1e-9, "{errors:?}");
    for &(model, calibrated) in &errors[1..] {
        assert!(calibrated < model, "the calibration did not bring the prediction closer: {errors:?}");
    }
    assert!(errors[2].1 < 0.10, "calibrated prediction more than 10 % off: {errors:?}");
}

#[test]
fn ardupilot_calibration_brings_the_prediction_to_the_flown_time() {
    calibration_brings_the_prediction_to_the_flown_time(
        Flavour::ArduPilot,
        "ardupilot_calibration_brings_the_prediction_to_the_flown_time",
    );
}

#[test]
fn px4_calibration_brings_the_prediction_to_the_flown_time() {
    calibration_brings_the_prediction_to_the_flown_time(
        Flavour::Px4,
        "px4_calibration_brings_the_prediction_to_the_flown_time",
    );
}

/// A mission longer than the battery (docs/battery.md): the simulated battery lasts about 280 s
/// (ArduCopter) or 300 s (PX4) of flight, the demo plan of stays about 280–320 s. Each run of the agent (`start = "now"`) flies
/// one flight and lands above the reserve; between runs the battery is swapped (PX4 refills its
/// own on disarm; ArduCopter is told `MAV_CMD_BATTERY_RESET`). The last run finishes the mission:
/// one record, every point once, two or more flights.
fn a_mission_longer_than_the_battery(flavour: Flavour, test: &str) {
    let Some(path) = installed(flavour, test) else { return };
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let params: &[(&str, f64)] = match flavour {
        // About 28 A at hover: 2200 mAh is about 280 s. With less, the far points of the demo
        // plan cannot be flown to and back above the reserve.
        Flavour::ArduPilot => &[("BATT_CAPACITY", 2200.0)],
        // 100 % in 300 s armed, down to 0 (default floor 50 %). PX4 SIH flies its legs 35 % and
        // its take-off and landing 2× longer than the model, so its flights fly fewer points.
        Flavour::Px4 => &[("SIM_BAT_DRAIN", 300.0), ("SIM_BAT_MIN_PCT", 0.0)],
    };
    let sitl = start_sitl_with(flavour, &path, agent_port(flavour), params);
    let gcs = Gcs::open(&sitl);
    let setup = Setup::new(&agent_connect(&sitl), "[battery]\nreserve_pct = 25.0\nendurance_s = 200.0\n");
    let log = setup.file("agent.log");
    let mut runs = 0;
    let finished = loop {
        let out = run_agent(&setup.args("stay", 1, &[]), &log, Duration::from_secs(600));
        runs += 1;
        assert!(
            out.status.success(),
            "run {runs}: {}{}",
            std::fs::read_to_string(&log).unwrap_or_default(),
            sitl.tail()
        );
        let m = summaries(&out, &log);
        if !m.is_empty() || runs == 8 {
            break m;
        }
        // The operator swaps the battery and tells the autopilot so.
        fresh_battery(flavour, &gcs);
    };
    assert_eq!(finished.len(), 1, "the mission did not end in {runs} runs: {}", sitl.tail());
    let records = setup.mission_log("stay");
    assert_eq!(records.len(), 1, "one record for the mission: {records:?}");
    let r = &records[0];
    let ids: Vec<&str> = r["points"].as_array().unwrap().iter().map(|p| p["id"].as_str().unwrap()).collect();
    assert_eq!(ids, ["r1c1", "r1c2", "r1c3", "r2c3", "r2c2", "r2c1", "r3c1", "r3c2", "r3c3"], "every point once");
    let flights = r["flights"].as_array().unwrap();
    for f in flights {
        println!("{test}: flight {f}");
    }
    println!("{test}: mission time {} s in {} flights", r["mission_time_s"], flights.len());
    assert!(flights.len() >= 2, "{r}");
    for f in flights {
        let end = f["battery_end_pct"].as_f64().unwrap();
        assert!(end >= 20.0, "landed with {end} %, below the 25 % reserve by more than the reading's noise: {f}");
        // A drain sample describes its own flight (issue 26, item 6: 552.9 s for a 145.0 s flight).
        let (span, time) = (f["battery_span_s"].as_f64().unwrap(), f["time_s"].as_f64().unwrap());
        assert!(span <= time + 1e-6, "a battery span longer than its flight: {f}");
    }
}

/// ArduCopter SITL's simulated battery does not refill on disarm, as PX4 SIH's does: a test that
/// means "a fresh battery" for its next mission swaps it, as an operator would (issue 26, item
/// 16: without it, the agent rightly refused the second take-off with 33 % left).
fn fresh_battery(flavour: Flavour, gcs: &Gcs) {
    if flavour == Flavour::ArduPilot {
        gcs.command(MavCmd::MAV_CMD_BATTERY_RESET, [1.0, 100.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
        std::thread::sleep(Duration::from_secs(2));
    }
}

#[test]
fn ardupilot_a_mission_longer_than_the_battery() {
    a_mission_longer_than_the_battery(Flavour::ArduPilot, "ardupilot_a_mission_longer_than_the_battery");
}

#[test]
fn px4_a_mission_longer_than_the_battery() {
    a_mission_longer_than_the_battery(Flavour::Px4, "px4_a_mission_longer_than_the_battery");
}

#[test]
fn ardupilot_two_missions_at_the_cruise_speed() {
    two_missions_at_the_cruise_speed(Flavour::ArduPilot, "ardupilot_two_missions_at_the_cruise_speed");
}

#[test]
fn px4_two_missions_at_the_cruise_speed() {
    two_missions_at_the_cruise_speed(Flavour::Px4, "px4_two_missions_at_the_cruise_speed");
}

/// Starts the agent staying everywhere, processing taking `process_s` real seconds, and waits until it
/// stays at r1c2 (processing started there); returns the agent and its log.
fn stay_at_r1c2(setup: &Setup, sitl: &Sitl, process_s: u32) -> (AgentProcess, PathBuf) {
    let script = std::fs::read_to_string(setup.file("process.sh"))
        .unwrap()
        .replace(&format!("sleep {PROCESS_S}"), &format!("sleep {process_s}"));
    std::fs::write(setup.file("process.sh"), script).unwrap();
    let log = setup.file("agent.log");
    let mut agent = spawn_agent(&setup.args("stay", 1, &[]), &log);
    let started = setup.file("started-r1c2");
    let deadline = Instant::now() + Duration::from_secs(300);
    while !started.exists() {
        let said = || std::fs::read_to_string(&log).unwrap_or_default();
        assert!(Instant::now() < deadline, "never stayed at r1c2: {}", said());
        assert!(agent.try_wait().unwrap().is_none(), "{}{}", said(), sitl.tail());
        std::thread::sleep(Duration::from_millis(50));
    }
    (agent, log)
}

/// The pilot takes over while the agent waits for processing (a stay): the agent notices within a
/// second or two, kills processing, never runs the action, sends nothing more.
fn pilot_takeover_during_a_stay(flavour: Flavour, test: &str) {
    let Some(path) = installed(flavour, test) else { return };
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let sitl = start_sitl(flavour, &path, agent_port(flavour));
    let gcs = Gcs::open(&sitl);
    // Processing long enough to be interrupted.
    let setup = Setup::new(&agent_connect(&sitl), "");
    let (mut agent, log) = stay_at_r1c2(&setup, &sitl, 6);
    let (name, mode) = match flavour {
        // The pilot switches to LOITER (ArduCopter mode 5) and lands from there.
        Flavour::ArduPilot => ("LOITER", [1.0, 5.0, 0.0, 0.0, 0.0, 0.0, 0.0]),
        // PX4: AUTO.LAND (main 4, sub 6).
        Flavour::Px4 => ("AUTO.LAND", [1.0, 4.0, 6.0, 0.0, 0.0, 0.0, 0.0]),
    };
    let took_over = Instant::now();
    gcs.command(MavCmd::MAV_CMD_DO_SET_MODE, mode);
    let deadline = Instant::now() + Duration::from_secs(30);
    while agent.try_wait().unwrap().is_none() {
        assert!(Instant::now() < deadline, "the agent went on after the takeover");
        std::thread::sleep(Duration::from_millis(20));
    }
    let noticed = took_over.elapsed();
    let err = std::fs::read_to_string(&log).unwrap();
    common::json_log_lines(&err);
    println!("{test}: takeover to {name} during a stay noticed after {:.2} s (real)", noticed.as_secs_f64());
    assert!(err.contains("control taken away"), "{err}");
    assert!(noticed < Duration::from_secs(3), "noticed after {noticed:?}");
    std::thread::sleep(Duration::from_secs(7));
    assert!(!setup.file("finished-r1c2").exists(), "processing ran on after the takeover");
    assert!(!setup.file("acted-r1c2").exists(), "the action ran after the takeover");
    let log = setup.mission_log("stay");
    assert!(log[0]["reason"].as_str().unwrap().contains("control taken away"), "{}", log[0]);
    if flavour == Flavour::ArduPilot {
        // The pilot lands it: still theirs, the agent does not interfere.
        gcs.command(MavCmd::MAV_CMD_DO_SET_MODE, [1.0, 9.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
    }
    gcs.wait_for(Duration::from_secs(120), "landed and disarmed", |s| !s.armed);
}

#[test]
fn ardupilot_pilot_takeover_during_a_stay() {
    pilot_takeover_during_a_stay(Flavour::ArduPilot, "ardupilot_pilot_takeover_during_a_stay");
}

#[test]
fn px4_pilot_takeover_during_a_stay() {
    pilot_takeover_during_a_stay(Flavour::Px4, "px4_pilot_takeover_during_a_stay");
}

/// Waits until the agent has flown on from its second point (a leg is under way).
fn wait_mid_leg(setup: &Setup, agent: &mut Child, log: &Path) {
    let deadline = Instant::now() + Duration::from_secs(300);
    while !setup.file("started-r1c2").exists() {
        assert!(Instant::now() < deadline, "never reached r1c2");
        assert!(agent.try_wait().unwrap().is_none(), "{}", std::fs::read_to_string(log).unwrap_or_default());
        std::thread::sleep(Duration::from_millis(50));
    }
    // The go at r1c2 leaves at once: half a second later it is mid-leg.
    std::thread::sleep(Duration::from_millis(500));
}

/// SIGTERM mid-leg: the agent commands RTL, logs the abort and exits 0; the vehicle comes home,
/// lands and disarms.
fn sigterm_mid_leg_returns_to_launch(flavour: Flavour, test: &str) {
    let Some(path) = installed(flavour, test) else { return };
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let sitl = start_sitl(flavour, &path, agent_port(flavour));
    let gcs = Gcs::open(&sitl);
    let setup = Setup::new(&agent_connect(&sitl), "");
    let log = setup.file("agent.log");
    let mut agent = spawn_agent(&setup.args("go", 1, &[]), &log);
    wait_mid_leg(&setup, &mut agent, &log);
    assert!(gcs.last().ground_speed > 1.0, "not mid-leg: {:?}", gcs.last());
    nix::sys::signal::kill(Pid::from_raw(agent.id() as i32), Signal::SIGTERM).unwrap();
    let status = agent.wait().unwrap();
    let err = std::fs::read_to_string(&log).unwrap();
    assert!(status.success(), "{err}");
    assert!(err.contains("abort: commanding the vehicle"), "{err}");
    assert_eq!(setup.mission_log("go")[0]["outcome"], "aborted");
    let t0 = gcs.last().t;
    gcs.wait_for(Duration::from_secs(180), "home, landed and disarmed", |s| !s.armed);
    println!("{test}: RTL from mid-leg to disarmed on the ground in {:.0} s of vehicle time", gcs.last().t - t0);
    assert!(gcs.last().rel_alt < 1.0);
}

#[test]
fn ardupilot_sigterm_mid_leg_returns_to_launch() {
    sigterm_mid_leg_returns_to_launch(Flavour::ArduPilot, "ardupilot_sigterm_mid_leg_returns_to_launch");
}

#[test]
fn px4_sigterm_mid_leg_returns_to_launch() {
    sigterm_mid_leg_returns_to_launch(Flavour::Px4, "px4_sigterm_mid_leg_returns_to_launch");
}

/// `kill -9` mid-leg leaves the vehicle hovering with nobody flying it; the restarted agent finds
/// the interrupted mission, brings the vehicle home and does not fly again by itself.
fn kill_9_mid_leg_then_restart(flavour: Flavour, test: &str, s: f64) {
    let Some(path) = installed(flavour, test) else { return };
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let sitl = start_sitl_at(flavour, &path, agent_port(flavour), &[], s);
    let gcs = Gcs::open(&sitl);
    let setup = Setup::new(&agent_connect(&sitl), "");
    let log = setup.file("agent.log");
    let mut agent = spawn_agent(&setup.args("go", 1, &[]), &log);
    wait_mid_leg(&setup, &mut agent, &log);
    agent.kill().unwrap();
    agent.wait().unwrap();
    std::thread::sleep(Duration::from_secs(2));
    assert!(gcs.last().armed && gcs.last().rel_alt > 10.0, "not left in the air: {:?}", gcs.last());
    let restart_log = setup.file("restart.log");
    let restarted = Instant::now();
    let out = run_agent(&setup.args("go", 1, &[]), &restart_log, Duration::from_secs(600));
    let err = std::fs::read_to_string(&restart_log).unwrap();
    assert!(!out.status.success(), "{err}");
    assert!(err.contains("abandoned; bringing it down with rtl"), "{err}");
    assert!(err.contains("not starting a new mission by itself"), "{err}");
    // The agent saw the disarm; the ground station's link hears of it with the autopilot's next
    // heartbeat on that link, which PX4 schedules per link.
    gcs.wait_for(Duration::from_secs(10), "disarmed on the ground station's link", |s| !s.armed);
    assert_eq!(setup.mission_log("go")[0]["outcome"], "interrupted");
    let watched = err.lines().find(|l| l.contains("watching the vehicle come down")).unwrap_or("");
    let watched: Value = serde_json::from_str(watched).unwrap_or_default();
    println!(
        "{test}: restart at speed-up {s} found the abandoned vehicle, brought it home with RTL ({} s by the flight model, return altitude {} m), disarmed after {:.0} s (real)",
        watched["fields"]["expected_s"],
        watched["fields"]["rtl_alt_m"],
        restarted.elapsed().as_secs_f64()
    );
}

#[test]
fn ardupilot_kill_9_mid_leg_then_restart() {
    kill_9_mid_leg_then_restart(Flavour::ArduPilot, "ardupilot_kill_9_mid_leg_then_restart", speedup());
}

#[test]
fn px4_kill_9_mid_leg_then_restart() {
    kill_9_mid_leg_then_restart(Flavour::Px4, "px4_kill_9_mid_leg_then_restart", speedup());
}

/// The same at speed-up 1, where the vehicle's clock is the wall's: PX4's return from the far
/// row (climb to RTL_RETURN_ALT, fly back, descend) takes over a minute, longer than the wall
/// seconds the agent once gave it (issue 26, item 3: "not done after 42 s").
#[test]
fn px4_kill_9_mid_leg_then_restart_at_speed_up_1() {
    kill_9_mid_leg_then_restart(Flavour::Px4, "px4_kill_9_mid_leg_then_restart_at_speed_up_1", 1.0);
}

/// QGroundControl's Hold (pause) on PX4 is a reposition to where the vehicle is, sent from the
/// ground station, in the AUTO.LOITER the agent's own repositions use: the agent notices it by the
/// autopilot's target and stops commanding.
#[test]
fn px4_a_ground_station_hold_mid_leg_is_noticed() {
    let test = "px4_a_ground_station_hold_mid_leg_is_noticed";
    let Some(path) = installed(Flavour::Px4, test) else { return };
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let sitl = start_sitl(Flavour::Px4, &path, agent_port(Flavour::Px4));
    let gcs = Gcs::open(&sitl);
    let setup = Setup::new(&agent_connect(&sitl), "");
    let log = setup.file("agent.log");
    let mut agent = spawn_agent(&setup.args("go", 1, &[]), &log);
    wait_mid_leg(&setup, &mut agent, &log);
    let held = Instant::now();
    // MAV_CMD_DO_REPOSITION: default speed, change mode, lat/lon/alt NaN: hold where you are.
    let nan = f32::NAN;
    gcs.command_int(MavCmd::MAV_CMD_DO_REPOSITION, [-1.0, 1.0, 0.0, nan]);
    let deadline = Instant::now() + Duration::from_secs(30);
    while agent.try_wait().unwrap().is_none() {
        assert!(Instant::now() < deadline, "the agent flew on after the Hold{}", sitl.tail());
        std::thread::sleep(Duration::from_millis(20));
    }
    let noticed = held.elapsed();
    let err = std::fs::read_to_string(&log).unwrap();
    println!("{test}: Hold noticed after {:.2} s (real)", noticed.as_secs_f64());
    assert!(err.contains("the vehicle was sent elsewhere by someone else"), "{err}");
    assert!(noticed < Duration::from_secs(5));
    // Held where it was, not flown on by the agent.
    std::thread::sleep(Duration::from_secs(2));
    assert!(gcs.last().ground_speed < 1.0, "still flying: {:?}", gcs.last());
    gcs.command(MavCmd::MAV_CMD_NAV_LAND, [nan; 7]);
    gcs.wait_for(Duration::from_secs(120), "landed and disarmed", |s| !s.armed);
}

/// QGroundControl's Hold pressed while the vehicle hovers at the agent's own point, 1 s into a
/// stay's processing wait: the Hold is a reposition to where PX4 estimates it is, a few
/// centimetres from the agent's own target, and only the exact numbers of PX4's target tell them
/// apart (issue 26, item 4: the agent flew on 9.98 s later). The agent stops at once, kills
/// processing and never runs the action; the Hold's target is printed beside the agent's.
#[test]
fn px4_a_ground_station_hold_during_a_stay_is_noticed() {
    let test = "px4_a_ground_station_hold_during_a_stay_is_noticed";
    let Some(path) = installed(Flavour::Px4, test) else { return };
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let sitl = start_sitl(Flavour::Px4, &path, agent_port(Flavour::Px4));
    let gcs = Gcs::open(&sitl);
    let setup = Setup::new(&agent_connect(&sitl), "");
    let (mut agent, log) = stay_at_r1c2(&setup, &sitl, 8);
    std::thread::sleep(Duration::from_secs(1));
    let held = Instant::now();
    let nan = f32::NAN;
    gcs.command_int(MavCmd::MAV_CMD_DO_REPOSITION, [-1.0, 1.0, 0.0, nan]);
    let deadline = Instant::now() + Duration::from_secs(30);
    while agent.try_wait().unwrap().is_none() {
        assert!(Instant::now() < deadline, "the agent went on after the Hold{}", sitl.tail());
        std::thread::sleep(Duration::from_millis(20));
    }
    let noticed = held.elapsed();
    let err = std::fs::read_to_string(&log).unwrap();
    common::json_log_lines(&err);
    let why = err.lines().find(|l| l.contains("sent elsewhere")).unwrap_or("");
    let why: Value = serde_json::from_str(why).unwrap_or_default();
    println!(
        "{test}: Hold during a stay noticed after {:.2} s (real): {}",
        noticed.as_secs_f64(),
        why["fields"]["reason"]
    );
    assert!(err.contains("the vehicle was sent elsewhere by someone else"), "{err}");
    assert!(noticed < Duration::from_secs(3), "noticed after {noticed:?}");
    std::thread::sleep(Duration::from_secs(8));
    assert!(!setup.file("finished-r1c2").exists(), "processing ran on after the Hold");
    assert!(!setup.file("acted-r1c2").exists(), "the action ran after the Hold");
    assert!(gcs.last().ground_speed < 1.0, "flown on: {:?}", gcs.last());
    gcs.command(MavCmd::MAV_CMD_NAV_LAND, [nan; 7]);
    gcs.wait_for(Duration::from_secs(120), "landed and disarmed", |s| !s.armed);
}

/// A real ground station (pymavlink, not our MAVLink code) presses start; the agent flies and the
/// ground station sees its STATUSTEXTs. On ArduPilot every link is signed: the ground station gives
/// the autopilot the key, and the agent and the ground station sign with it.
fn ground_station_starts_the_mission(flavour: Flavour, test: &str) {
    let Some(path) = installed(flavour, test) else { return };
    let python = common::pymavlink_python();
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let sitl = start_sitl(flavour, &path, agent_port(flavour));
    let signed = flavour == Flavour::ArduPilot;
    let key_hex = "5a".repeat(32);
    let setup = Setup::new(&agent_connect(&sitl), "start = \"mission-start\"");
    let mut gcs_args = vec!["--connect".to_string(), sitl.gcs.clone(), "--timeout".into(), "400".into()];
    if signed {
        let key = setup.file("mavlink.key");
        std::fs::write(&key, &key_hex).unwrap();
        std::fs::set_permissions(&key, std::os::unix::fs::PermissionsExt::from_mode(0o600)).unwrap();
        let text = std::fs::read_to_string(&setup.config).unwrap();
        let text = text.replace("[mavlink]\n", &format!("[mavlink]\nsigning_key = \"{}\"\n", key.display()));
        std::fs::write(&setup.config, text).unwrap();
        gcs_args.extend(["--key".to_string(), key_hex.clone(), "--setup-signing".to_string()]);
    }
    let mut gcs = Command::new(&python)
        .arg(repo("sitl/gcs.py"))
        .args(&gcs_args)
        .stdout(Stdio::piped())
        .stderr(std::fs::File::create(setup.file("gcs.err")).unwrap())
        .spawn()
        .unwrap();
    let stdout = gcs.stdout.take().unwrap();
    let lines = Arc::new(Mutex::new(Vec::<Value>::new()));
    let sink = lines.clone();
    std::thread::spawn(move || {
        for line in BufReader::new(stdout).lines().map_while(Result::ok) {
            if let Ok(v) = serde_json::from_str(&line) {
                sink.lock().unwrap().push(v);
            }
        }
    });
    if signed {
        // The autopilot has the key before the agent connects: from then on, only signed traffic.
        let deadline = Instant::now() + Duration::from_secs(60);
        while !lines.lock().unwrap().iter().any(|l| l["event"] == "signing") {
            assert!(Instant::now() < deadline, "the ground station never set up signing");
            std::thread::sleep(Duration::from_millis(50));
        }
    }
    let log = setup.file("agent.log");
    let out = run_agent(&setup.args("go", 1, &["--tlog"]), &log, Duration::from_secs(400));
    let m = summaries(&out, &log);
    // The telemetry log of the real autopilot's traffic reads back in pymavlink, frame for frame.
    let mut tlogs: Vec<PathBuf> =
        std::fs::read_dir(setup.dir.path().join("state/tlog")).unwrap().map(|e| e.unwrap().path()).collect();
    tlogs.sort();
    let read = common::pymavlink_reads_tlogs(&python, &tlogs, signed.then_some(key_hex.as_str()));
    println!("{test}: pymavlink read {read:?}");
    let parts: Vec<String> =
        tlogs.iter().map(|p| p.to_string_lossy().rsplit('.').nth(1).unwrap().to_string()).collect();
    assert_eq!(parts, ["start", "mission-1"], "{tlogs:?}");
    for (file, read) in tlogs.iter().zip(&read) {
        let ours = staygo_agent::vehicle::mavlink::tlog::read(file).unwrap();
        assert_eq!(read["count"].as_u64(), Some(ours.len() as u64), "{}: {read}", file.display());
        assert!(read["types"].get("BAD_DATA").is_none(), "{read}");
        if signed {
            assert_eq!(read["signed"], read["count"], "{read}");
        }
    }
    assert!(read[1]["types"]["STATUSTEXT"].as_u64().unwrap_or(0) > 5, "{:?}", read[1]);
    let deadline = Instant::now() + Duration::from_secs(30);
    while gcs.try_wait().unwrap().is_none() && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(50));
    }
    let _ = gcs.kill();
    let seen = lines.lock().unwrap().clone();
    let texts: Vec<&str> = seen.iter().filter(|l| l["event"] == "text").filter_map(|l| l["text"].as_str()).collect();
    println!("{test}: the ground station saw {texts:?}");
    assert_eq!(m[0]["returns"], 1);
    assert!(
        seen.iter().any(|l| l["event"] == "mission start ack" && l["result"] == 0 && l["component"] == 191),
        "the agent did not accept the start: {seen:?}"
    );
    assert!(texts.contains(&"staygo: mission 1 start (go)"), "{texts:?}");
    assert!(texts.contains(&"staygo: r1c1 GO"), "{texts:?}");
    assert!(texts.contains(&"staygo: r2c2 event: flying back"), "{texts:?}");
    assert!(texts.iter().any(|t| t.starts_with("staygo: mission 1 done")), "{texts:?}");
}

#[test]
fn ardupilot_ground_station_starts_the_mission_signed() {
    ground_station_starts_the_mission(Flavour::ArduPilot, "ardupilot_ground_station_starts_the_mission_signed");
}

#[test]
fn px4_ground_station_starts_the_mission() {
    ground_station_starts_the_mission(Flavour::Px4, "px4_ground_station_starts_the_mission");
}

/// `--mission autopilot` against the real autopilots: a ground station written with pymavlink
/// uploads a mission (sitl/gcs.py --upload, the mission protocol as QGC speaks it), the agent reads
/// it and flies it, and a second upload between the missions is read before the second one.
fn mission_uploaded_from_the_ground_station(flavour: Flavour, test: &str) {
    let Some(path) = installed(flavour, test) else { return };
    let python = common::pymavlink_python();
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    // A battery for both missions: ArduCopter SITL's default one leaves 67 % after the first,
    // which the agent rightly refuses to take off with (a 25 % reserve at its measured drain).
    let battery: &[(&str, f64)] = if flavour == Flavour::ArduPilot { &[("BATT_CAPACITY", 100_000.0)] } else { &[] };
    let sitl = start_sitl_with(flavour, &path, agent_port(flavour), battery);
    let setup = Setup::new(&agent_connect(&sitl), "start = \"mission-start\"");
    let demo: Value = serde_json::from_str(&std::fs::read_to_string(repo("examples/demo3x3.json")).unwrap()).unwrap();
    let points: Vec<(f64, f64)> = demo["points"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| (p["lat"].as_f64().unwrap(), p["lon"].as_f64().unwrap()))
        .collect();
    let waypoints = |name: &str, chosen: &[(f64, f64)]| {
        let mut text =
            "QGC WPL 110\n0\t1\t0\t16\t0\t0\t0\t0\t39.366\t22.928\t85\t1\n1\t0\t3\t22\t0\t0\t0\t0\t0\t0\t20\t1\n"
                .to_string();
        for (i, (lat, lon)) in chosen.iter().enumerate() {
            text.push_str(&format!("{}\t0\t3\t16\t0\t0\t0\t0\t{lat:.9}\t{lon:.9}\t20\t1\n", i + 2));
        }
        // RTL in frame 2 (MISSION), as QGC writes it: PX4 refuses a return to launch in a global frame.
        text.push_str(&format!("{}\t0\t2\t20\t0\t0\t0\t0\t0\t0\t0\t1\n", chosen.len() + 2));
        let file = setup.file(name);
        std::fs::write(&file, text).unwrap();
        file
    };
    let (first, second) = (waypoints("a.waypoints", &points[..4]), waypoints("b.waypoints", &points[6..]));
    // One port for every gcs.py run: PX4 answers only the first port a ground station spoke from.
    let source_port = free_port().to_string();
    let from: &[&str] = if sitl.gcs.starts_with("udpout:") { &["--source-port", &source_port] } else { &[] };
    let gcs = |more: &[&str]| -> Vec<Value> {
        let out = Command::new(&python)
            .arg(repo("sitl/gcs.py"))
            .args(["--connect", &sitl.gcs, "--timeout", "300"])
            .args(from)
            .args(more)
            .stderr(Stdio::inherit())
            .output()
            .unwrap();
        let lines: Vec<Value> =
            String::from_utf8_lossy(&out.stdout).lines().filter_map(|l| serde_json::from_str(l).ok()).collect();
        println!("{test}: gcs.py {more:?}: {lines:?}");
        let agent_log = std::fs::read_to_string(setup.file("agent.log")).unwrap_or_default();
        assert!(out.status.success(), "gcs.py {more:?} failed: {lines:?}\nthe agent's log:\n{agent_log}");
        lines
    };
    let uploaded = |lines: &[Value]| lines.iter().any(|l| l["event"] == "upload ack" && l["result"] == 0);
    assert!(uploaded(&gcs(&["--upload", first.to_str().unwrap()])));
    let log = setup.file("agent.log");
    let mut args = setup.args("go", 2, &[]);
    let at = args.iter().position(|a| a == "--mission").unwrap() + 1;
    args[at] = "autopilot".into();
    let agent = spawn_agent(&args, &log);
    let done = |lines: &[Value]| lines.iter().any(|l| l["text"].as_str().is_some_and(|t| t.contains(" done: ")));
    assert!(done(&gcs(&[])), "mission 1 not done: {}", std::fs::read_to_string(&log).unwrap_or_default());
    assert!(uploaded(&gcs(&["--upload", second.to_str().unwrap()])));
    assert!(done(&gcs(&[])), "mission 2 not done: {}", std::fs::read_to_string(&log).unwrap_or_default());
    let deadline = Instant::now() + Duration::from_secs(120);
    let mut agent = agent;
    while agent.try_wait().unwrap().is_none() {
        assert!(Instant::now() < deadline, "the agent did not exit after its two missions");
        std::thread::sleep(Duration::from_millis(100));
    }
    let out = agent.wait_with_output().unwrap();
    let m = summaries(&out, &log);
    let flown: Vec<usize> = m.iter().map(|s| s["decisions"].as_str().unwrap().len()).collect();
    assert_eq!(flown, [4, 3], "{}", std::fs::read_to_string(&log).unwrap_or_default());
    let text = std::fs::read_to_string(&log).unwrap();
    assert!(text.contains("the mission read from the autopilot: 4 points"), "{text}");
    assert!(text.contains("a new plan, learned apart in"), "{text}");
}

#[test]
fn ardupilot_flies_the_mission_uploaded_from_the_ground_station() {
    mission_uploaded_from_the_ground_station(
        Flavour::ArduPilot,
        "ardupilot_flies_the_mission_uploaded_from_the_ground_station",
    );
}

#[test]
fn px4_flies_the_mission_uploaded_from_the_ground_station() {
    mission_uploaded_from_the_ground_station(Flavour::Px4, "px4_flies_the_mission_uploaded_from_the_ground_station");
}

/// A loopback proxy that drops a fraction of the datagrams each way, between an autopilot that
/// sends to `listen` and an agent listening on `agent`.
struct LossyProxy {
    stop: Arc<AtomicBool>,
    threads: Vec<std::thread::JoinHandle<(u64, u64)>>,
}

impl LossyProxy {
    fn start(listen: u16, agent: u16, loss: f64) -> LossyProxy {
        use rand::{RngExt, SeedableRng};
        let vehicle_side = UdpSocket::bind(("127.0.0.1", listen)).unwrap();
        let agent_side = UdpSocket::bind("127.0.0.1:0").unwrap();
        for s in [&vehicle_side, &agent_side] {
            s.set_read_timeout(Some(Duration::from_millis(100))).unwrap();
        }
        let vehicle_addr: Arc<Mutex<Option<std::net::SocketAddr>>> = Arc::new(Mutex::new(None));
        let stop = Arc::new(AtomicBool::new(false));
        let mut threads = Vec::new();
        for direction in 0..2 {
            let (from, to) = if direction == 0 {
                (vehicle_side.try_clone().unwrap(), agent_side.try_clone().unwrap())
            } else {
                (agent_side.try_clone().unwrap(), vehicle_side.try_clone().unwrap())
            };
            let (vehicle_addr, stop) = (vehicle_addr.clone(), stop.clone());
            threads.push(std::thread::spawn(move || {
                let mut rng = rand::rngs::ChaCha8Rng::seed_from_u64(20 + direction);
                let (mut passed, mut dropped) = (0u64, 0u64);
                let mut buf = [0u8; 2048];
                let mut takeoff_ack_dropped = false;
                while !stop.load(Ordering::Relaxed) {
                    let Ok((n, src)) = from.recv_from(&mut buf) else { continue };
                    if direction == 0 {
                        *vehicle_addr.lock().unwrap() = Some(src);
                        // The first take-off ACK is always lost: its resend is what ArduCopter
                        // answers FAILED once climbing.
                        if !takeoff_ack_dropped && is_takeoff_ack(&buf[..n]) {
                            takeoff_ack_dropped = true;
                            dropped += 1;
                            continue;
                        }
                    }
                    if rng.random::<f64>() < loss {
                        dropped += 1;
                        continue;
                    }
                    passed += 1;
                    let dest = if direction == 0 {
                        Some(std::net::SocketAddr::from(([127, 0, 0, 1], agent)))
                    } else {
                        *vehicle_addr.lock().unwrap()
                    };
                    if let Some(dest) = dest {
                        let _ = to.send_to(&buf[..n], dest);
                    }
                }
                (passed, dropped)
            }));
        }
        LossyProxy { stop, threads }
    }

    /// Stops it; the datagrams passed and dropped, each way.
    fn stop(mut self) -> Vec<(u64, u64)> {
        self.stop.store(true, Ordering::Relaxed);
        self.threads.drain(..).map(|t| t.join().unwrap()).collect()
    }
}

impl Drop for LossyProxy {
    /// A test that failed with the proxy running must not leave its port bound for the next ones.
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

/// Whether a datagram is a MAVLink 2 COMMAND_ACK (id 77) of MAV_CMD_NAV_TAKEOFF (22).
fn is_takeoff_ack(datagram: &[u8]) -> bool {
    // STX, len, incompat, compat, seq, sysid, compid, msgid (3 bytes), then the payload, whose
    // first two bytes are the command.
    datagram.len() >= 12
        && datagram[0] == 0xFD
        && datagram[7..10] == [77, 0, 0]
        && u16::from_le_bytes([datagram[10], datagram[11]]) == 22
}

/// 20 % of the datagrams lost each way: resends carry the mission through (a lost take-off ACK
/// included, whose resend ArduCopter answers FAILED once climbing, ACCEPTED before).
fn lossy_link_still_flies(flavour: Flavour, test: &str) {
    let Some(path) = installed(flavour, test) else { return };
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let listen = agent_port(flavour);
    let agent = free_port();
    let proxy = LossyProxy::start(listen, agent, 0.2);
    let sitl = start_sitl(flavour, &path, listen);
    // ArduCopter disarms 10 s of its clock after arming without a take-off: 2 s of ours at the
    // speed-up of 5, where the default 1 s time-out leaves one resend of a lost take-off. A time-out
    // of 0.3 s gives about six, as a real vehicle has ten at the default.
    let config = "command_retries = 10\ncommand_timeout_s = 0.3\nheartbeat_timeout_s = 5";
    let setup = Setup::new(&format!("udpin:127.0.0.1:{agent}"), config);
    let log = setup.file("agent.log");
    let out = run_agent(&setup.args("go", 1, &[]), &log, Duration::from_secs(600));
    let m = summaries(&out, &log);
    drop(sitl);
    let counts = proxy.stop();
    println!(
        "{test}: mission flown through 20 % loss: {} s; datagrams (passed, dropped) each way: {counts:?}",
        m[0]["mission_time_s"]
    );
    assert_eq!(m[0]["returns"], 1);
    let err = std::fs::read_to_string(&log).unwrap();
    let resent = err.contains("it was obeyed");
    let what = if resent { "was refused or unanswered while climbing: taken as obeyed" } else { "was accepted" };
    // ArduCopter answers the resend FAILED once it is climbing, ACCEPTED before (V4.7.0-dev did
    // both, by when the resend came): either way the mission flies, which is what is asserted.
    println!("{test}: the first take-off ACK was dropped; the resend {what}");
    for (passed, dropped) in counts {
        let loss = dropped as f64 / (passed + dropped) as f64;
        assert!((0.15..0.25).contains(&loss), "the proxy dropped {loss:.2}");
    }
}

#[test]
fn ardupilot_lossy_link_still_flies() {
    lossy_link_still_flies(Flavour::ArduPilot, "ardupilot_lossy_link_still_flies");
}

#[test]
fn px4_lossy_link_still_flies() {
    lossy_link_still_flies(Flavour::Px4, "px4_lossy_link_still_flies");
}
