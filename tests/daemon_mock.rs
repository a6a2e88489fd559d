//! The daemon end to end: the real `staygo-agent` binary flies the 3×3 demo plan against
//! `staygo-mock-autopilot` (both flavours) over real UDP sockets on 127.0.0.1, with external
//! payload commands. What the drone did is read back from the mock's track.
//!
//! Only what needs real processes and sockets is here: a whole mission with the payload's shell
//! commands, SIGTERM and `kill -9`, a restart after a crash, a hanging processing command, MAVLink
//! signing on the wire, `tcpin`. Every other daemon behaviour (faults, takeovers, link loss, the
//! ground station, learning across runs) is proven in `tests/daemon.rs`, in-process in paused
//! time.
//!
//! Every wait here is bounded: processes are killed after a deadline.

mod common;

use common::track::assert_broke_off_flew_back_acted_and_went_on;

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

use serde_json::Value;

const AGENT: &str = env!("CARGO_BIN_EXE_staygo-agent");
const MOCK: &str = env!("CARGO_BIN_EXE_staygo-mock-autopilot");
/// Simulated seconds per real second: a 50 m leg takes 0.56 s.
const SPEEDUP: f64 = 25.0;
/// Real seconds processing takes: 5 simulated seconds, well inside a 14.1 s leg.
const PROCESS_S: f64 = 0.2;
/// Real seconds the action takes.
const ACT_S: f64 = 0.25;

fn demo_plan() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/demo3x3.json")
}

/// A running mock autopilot, killed when dropped.
struct Mock {
    child: Child,
    port: u16,
    track: PathBuf,
}

impl Mock {
    /// No mock at all: for a test of what the agent does with nobody to talk to.
    fn none() -> Mock {
        Mock { child: Command::new("true").spawn().expect("true runs"), port: 9, track: PathBuf::new() }
    }
}

impl Drop for Mock {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn start_mock(dir: &Path, flavour: &str, extra: &[&str]) -> Mock {
    let track = dir.join(format!("track-{flavour}.jsonl"));
    let mut child = Command::new(MOCK)
        .args(["--flavour", flavour, "--listen", "udpin:127.0.0.1:0", "--speedup", &SPEEDUP.to_string()])
        .arg("--track")
        .arg(&track)
        .args(extra)
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .expect("mock starts");
    let stdout = child.stdout.take().expect("stdout");
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let mut line = String::new();
        let _ = BufReader::new(stdout).read_line(&mut line);
        let _ = tx.send(line);
    });
    let line = rx.recv_timeout(Duration::from_secs(20)).expect("mock says where it listens within 20 s");
    let port = line.trim().rsplit(':').next().and_then(|p| p.parse().ok()).unwrap_or_else(|| panic!("{line:?}"));
    Mock { child, port, track }
}

/// Writes the payload scripts and a config using them; returns the config's path.
fn write_config(dir: &Path, extra: &str) -> PathBuf {
    let process = dir.join("process.sh");
    std::fs::write(
        &process,
        format!(
            "#!/bin/sh\nsleep {PROCESS_S}\nif [ \"$STAYGO_POINT\" = r2c2 ]; then echo '{{\"event\": true}}'; else echo '{{\"event\": false}}'; fi\n"
        ),
    )
    .unwrap();
    let mut perms = std::fs::metadata(&process).unwrap().permissions();
    std::os::unix::fs::PermissionsExt::set_mode(&mut perms, 0o755);
    std::fs::set_permissions(&process, perms).unwrap();
    let config = dir.join("staygo.toml");
    std::fs::write(
        &config,
        format!(
            r#"
[mavlink]
arrival_hold_s = 0.05
telemetry_hz = 20
{extra}
[log]
format = "json"
[payload]
sense = "echo sensed > {{out}}/image.txt"
process = ["{process}", "{{capture}}"]
act = "sleep {ACT_S}; touch {{out}}/acted"
output_dir = "{out}"
"#,
            process = process.display(),
            out = dir.join("data").display(),
        ),
    )
    .unwrap();
    config
}

/// Runs the agent to the end, killing it after `limit`.
fn agent(args: &[String], limit: Duration) -> Output {
    let out = common::run_bounded(Command::new(AGENT).args(args).env_remove("JOURNAL_STREAM"), limit);
    common::json_log_lines(&String::from_utf8_lossy(&out.stderr));
    out
}

fn agent_args(mock: &Mock, config: &Path, state: &Path, method: &str) -> Vec<String> {
    [
        "--mission",
        &demo_plan().display().to_string(),
        "--autopilot",
        "mavlink",
        "--connect",
        &format!("udpout:127.0.0.1:{}", mock.port),
        "--config",
        &config.display().to_string(),
        "--state-dir",
        &state.display().to_string(),
        "--method",
        method,
        "--summary",
        "json",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect()
}

fn summaries(out: &Output) -> Vec<Value> {
    assert!(out.status.success(), "agent failed: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8_lossy(&out.stdout).lines().map(|l| serde_json::from_str(l).unwrap()).collect()
}

fn track(mock: &Mock) -> Vec<Value> {
    let text = std::fs::read_to_string(&mock.track).unwrap_or_default();
    text.lines().filter_map(|l| serde_json::from_str(l).ok()).collect()
}

fn go_with_an_event_breaks_off_and_returns(flavour: &str) {
    let dir = tempfile::tempdir().unwrap();
    let mock = start_mock(dir.path(), flavour, &[]);
    let config = write_config(dir.path(), "");
    let out = agent(&agent_args(&mock, &config, &dir.path().join("state"), "go"), Duration::from_secs(120));
    let m = summaries(&out);
    assert_eq!(m.len(), 1);
    assert_eq!((m[0]["goes"].as_u64(), m[0]["events"].as_u64(), m[0]["returns"].as_u64()), (Some(9), Some(1), Some(1)));
    // The companion's own log follows the mission point by point, as the ground station does.
    let points: Vec<String> = common::json_log_lines(&String::from_utf8_lossy(&out.stderr))
        .iter()
        .filter(|l| l["target"] == "staygo::point")
        .map(|l| l["fields"]["message"].as_str().unwrap().to_string())
        .collect();
    assert_eq!(points.len(), 9, "{points:?}");
    assert_eq!(points[0], "r1c1: GO: no event");
    assert!(points.contains(&"r2c2: GO: event, flew back".to_string()), "{points:?}");
    let flown = track(&mock);
    assert_broke_off_flew_back_acted_and_went_on(&flown, 0.8 * ACT_S * SPEEDUP);
    let events: Vec<&str> = flown.iter().filter_map(|e| e["event"].as_str()).collect();
    for step in ["arm", "takeoff", "land", "landed", "disarm"] {
        assert!(events.contains(&step), "{flavour}: no {step} in the track");
    }
    let arrivals: Vec<&Value> = flown.iter().filter(|e| e["event"] == "arrive").collect();
    assert!(arrivals.len() >= 11, "every point, the return and home: {}", arrivals.len());
    assert!(arrivals.iter().all(|e| (e["alt"].as_f64().unwrap() - 20.0).abs() < 0.5), "at mission altitude");
    // Outputs go under the plan's folder (named as in the state directory) and the method's.
    let plan_folder = common::plan_folder(&dir.path().join("state")).unwrap();
    let data = dir.path().join("data").join(plan_folder.file_name().unwrap()).join("go/mission-000001");
    assert!(data.join("r2c2/acted").exists(), "the action ran at r2c2");
    assert!(!data.join("r2c1/acted").exists(), "and nowhere else");
    assert!(data.join("r1c1/image.txt").exists(), "sensing ran");
    // Timed in the vehicle's clock (the mock's, 25× real time) for the calibration: the leg from
    // home, the fly-back at r2c2 and the leg after its action; no go without an event.
    let state = dir.path().join("state");
    let log = std::fs::read_to_string(common::plan_folder(&state).unwrap().join("go.missions.jsonl")).unwrap();
    let record: Value = serde_json::from_str(log.lines().next().unwrap()).unwrap();
    let legs = record["legs"].as_array().unwrap();
    let timed: Vec<(&str, &str)> =
        legs.iter().map(|l| (l["kind"].as_str().unwrap(), l["to"].as_str().unwrap())).collect();
    assert_eq!(
        timed,
        [("take-off", "home"), ("leg", "r1c1"), ("fly-back", "r2c2"), ("leg", "r2c1"), ("landing", "home")],
        "{flavour}"
    );
    for leg in legs {
        let (model, measured) = (leg["model_s"].as_f64().unwrap(), leg["measured_s"].as_f64().unwrap());
        assert!(model > 5.0 && measured > 0.8 * model && measured < 4.0 * model, "{flavour}: {leg}");
    }
    assert!(record["predicted_time_s"].as_f64().is_some_and(|t| t > 100.0), "{record}");
    let calibration: Value =
        serde_json::from_str(&std::fs::read_to_string(common::autopilot_calibration(&state)).unwrap()).unwrap();
    let kept = |kind: &str| calibration[kind].as_array().unwrap().len();
    assert_eq!((kept("take_offs"), kept("legs"), kept("fly_backs"), kept("landings")), (1, 2, 1, 1));
}

#[test]
fn ardupilot_go_with_an_event_breaks_off_and_returns() {
    go_with_an_event_breaks_off_and_returns("ardupilot");
}

/// SIGTERM mid-flight commands `action`, which shows in the mock's track as `mode`.
fn sigterm_mid_flight_commands_the_abort_action(flavour: &str, action: &str, mode: &str) {
    let dir = tempfile::tempdir().unwrap();
    let mock = start_mock(dir.path(), flavour, &[]);
    let config = write_config(dir.path(), &format!("abort_action = \"{action}\""));
    let state = dir.path().join("state");
    let mut child = Command::new(AGENT)
        .args(agent_args(&mock, &config, &state, "stay"))
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let deadline = Instant::now() + Duration::from_secs(60);
    while !track(&mock).iter().any(|e| e["event"] == "arrive") {
        assert!(Instant::now() < deadline, "never arrived anywhere");
        std::thread::sleep(Duration::from_millis(50));
    }
    let killed = Command::new("kill").arg("-TERM").arg(child.id().to_string()).status().unwrap();
    assert!(killed.success());
    let deadline = Instant::now() + Duration::from_secs(20);
    let status = loop {
        if let Some(status) = child.try_wait().unwrap() {
            break status;
        }
        if Instant::now() > deadline {
            let _ = child.kill();
            panic!("agent did not exit after SIGTERM");
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    assert!(status.success(), "clean exit after SIGTERM");
    let flown = track(&mock);
    assert!(flown.iter().any(|e| e["mode"] == mode), "{mode} commanded: {flown:?}");
    let log = common::plan_folder(&state).unwrap().join("stay.missions.jsonl");
    let line: Value = serde_json::from_str(std::fs::read_to_string(log).unwrap().lines().next().unwrap()).unwrap();
    assert!(line["reason"].as_str().unwrap().starts_with("stopped by SIGTERM"), "{line}");
}

#[test]
fn sigterm_mid_flight_returns_to_launch_and_exits_cleanly() {
    sigterm_mid_flight_commands_the_abort_action("ardupilot", "rtl", "RTL");
}

/// Runs the agent (go everywhere) against a mock with `faults`; returns the output and the track.
fn fly_with_faults(flavour: &str, faults: &[&str], config: &str) -> (Output, Vec<Value>, tempfile::TempDir) {
    let dir = tempfile::tempdir().unwrap();
    let mock = start_mock(dir.path(), flavour, faults);
    let config = write_config(dir.path(), config);
    let out = agent(&agent_args(&mock, &config, &dir.path().join("state"), "go"), Duration::from_secs(120));
    let flown = track(&mock);
    (out, flown, dir)
}

/// A `tcpin` link waits for the autopilot to connect, says so, and gives up on time.
#[test]
fn tcpin_gives_up_after_the_connect_timeout() {
    let dir = tempfile::tempdir().unwrap();
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let config = write_config(dir.path(), "connect_timeout_s = 1");
    let mut args = agent_args(&Mock::none(), &config, &dir.path().join("state"), "go");
    let at = args.iter().position(|a| a == "--connect").unwrap() + 1;
    args[at] = format!("tcpin:127.0.0.1:{port}");
    let started = Instant::now();
    let out = agent(&args, Duration::from_secs(30));
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("waiting for the autopilot to connect"), "{err}");
    assert!(err.contains(&format!("tcpin:127.0.0.1:{port}: no autopilot connected within 1 s")), "{err}");
    assert!(started.elapsed() < Duration::from_secs(20));
}

/// A `tcpin:HOST:0` link says which port it picked, and every wait for the autopilot says at once,
/// and again every few seconds, what it waits for and on which link.
#[test]
fn waiting_for_the_autopilot_is_said_at_once_and_again_while_it_lasts() {
    let dir = tempfile::tempdir().unwrap();
    let config = write_config(dir.path(), "connect_timeout_s = 6");
    let mut args = agent_args(&Mock::none(), &config, &dir.path().join("state"), "go");
    let at = args.iter().position(|a| a == "--connect").unwrap() + 1;
    args[at] = "tcpin:127.0.0.1:0".into();
    let out = agent(&args, Duration::from_secs(30));
    let err = String::from_utf8_lossy(&out.stderr);
    let said = err.split("waiting for the autopilot to connect on tcp 127.0.0.1:").nth(1).expect(&err);
    let port: u16 = said.chars().take_while(char::is_ascii_digit).collect::<String>().parse().expect(&err);
    assert_ne!(port, 0, "the port it listens on, not the 0 asked for");
    assert!(err.contains("still waiting for the autopilot to connect on tcpin:127.0.0.1:0 (5 s of 6 s)"), "{err}");
    // Listening for heartbeats that never come.
    let port = std::net::UdpSocket::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    args[at] = format!("udpin:127.0.0.1:{port}");
    let out = agent(&args, Duration::from_secs(30));
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    let link = format!("udpin:127.0.0.1:{port}");
    assert!(err.contains(&format!("waiting for an autopilot's heartbeat on {link}, up to 6 s")), "{err}");
    assert!(
        err.contains(&format!("still waiting for an autopilot's heartbeat on {link}: nothing heard yet (5 s of 6 s)")),
        "{err}"
    );
    assert!(err.contains("no multicopter autopilot heartbeat"), "{err}");
    // Hearing a ground station's heartbeats, and no autopilot's: said so while waiting, and in
    // the last line.
    let port = std::net::UdpSocket::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    args[at] = format!("udpin:127.0.0.1:{port}");
    let gcs = std::thread::spawn(move || {
        use mavlink::dialects::ardupilotmega::{HEARTBEAT_DATA, MavMessage, MavType};
        let socket = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
        let heartbeat = MavMessage::HEARTBEAT(HEARTBEAT_DATA { mavtype: MavType::MAV_TYPE_GCS, ..Default::default() });
        for sequence in 0..40u8 {
            let mut raw = mavlink::MAVLinkV2MessageRaw::new();
            raw.serialize_message(mavlink::MavHeader { system_id: 255, component_id: 190, sequence }, &heartbeat);
            let _ = socket.send_to(raw.raw_bytes(), ("127.0.0.1", port));
            std::thread::sleep(Duration::from_millis(200));
        }
    });
    let out = agent(&args, Duration::from_secs(30));
    gcs.join().unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    let heard = err
        .split(&format!("still waiting for an autopilot's heartbeat on udpin:127.0.0.1:{port}: "))
        .nth(1)
        .expect(&err);
    let frames: u32 = heard.chars().take_while(char::is_ascii_digit).collect::<String>().parse().expect(&err);
    assert!(
        frames >= 10
            && heard[frames.to_string().len()..]
                .starts_with(" frames heard, none an autopilot's heartbeat (5 s of 6 s)"),
        "{err}"
    );
    assert!(
        err.contains(
            "heard only heartbeats that are no multicopter's autopilot: system 255 component 190 (MAV_TYPE_GCS)"
        ),
        "{err}"
    );
}

/// Under systemd (`Type=notify`), the daemon says READY=1 once connected and feeds the watchdog
/// while it flies.
#[test]
fn systemd_hears_ready_and_the_watchdog() {
    let dir = tempfile::tempdir().unwrap();
    let mock = start_mock(dir.path(), "ardupilot", &[]);
    let config = write_config(dir.path(), "");
    let socket = dir.path().join("notify");
    let systemd = std::os::unix::net::UnixDatagram::bind(&socket).unwrap();
    let args = agent_args(&mock, &config, &dir.path().join("state"), "go");
    let mut cmd = Command::new(AGENT);
    cmd.args(&args).env_remove("JOURNAL_STREAM").env("NOTIFY_SOCKET", &socket).env("WATCHDOG_USEC", "400000");
    let out = common::run_bounded(&mut cmd, Duration::from_secs(120));
    assert_eq!(summaries(&out).len(), 1);
    systemd.set_nonblocking(true).unwrap();
    let mut heard = Vec::new();
    let mut buf = [0u8; 256];
    while let Ok(n) = systemd.recv(&mut buf) {
        heard.push(String::from_utf8_lossy(&buf[..n]).to_string());
    }
    assert_eq!(heard.first().map(String::as_str), Some("READY=1"), "{heard:?}");
    assert!(heard.iter().filter(|h| *h == "WATCHDOG=1").count() >= 2, "fed while flying: {heard:?}");
}

/// The first array under `key` anywhere in `v`.
fn find_array<'a>(v: &'a Value, key: &str) -> Option<&'a Vec<Value>> {
    match v {
        Value::Object(map) => {
            map.get(key).and_then(Value::as_array).or_else(|| map.values().find_map(|x| find_array(x, key)))
        }
        Value::Array(xs) => xs.iter().find_map(|x| find_array(x, key)),
        _ => None,
    }
}

#[test]
fn a_hanging_crashing_or_babbling_processing_command_is_not_learned_from() {
    let dir = tempfile::tempdir().unwrap();
    let mock = start_mock(dir.path(), "ardupilot", &[]);
    let config = write_config(dir.path(), "");
    // Replace the processing script: r1c1 hangs, r1c2 crashes, r1c3 prints garbage.
    std::fs::write(
        dir.path().join("process.sh"),
        "#!/bin/sh\ncase \"$STAYGO_POINT\" in\n  r1c1) sleep 60 ;;\n  r1c2) echo oops >&2; exit 3 ;;\n  r1c3) echo 'event: maybe {' ;;\n  r2c2) sleep 0.2; echo '{\"event\": true}' ;;\n  *) sleep 0.2; echo '{\"event\": false}' ;;\nesac\n",
    )
    .unwrap();
    let mut text = std::fs::read_to_string(&config).unwrap();
    text.push_str("process_timeout_s = 1.0\non_process_failure = \"no-event\"\n");
    std::fs::write(&config, &text).unwrap();
    // Three failures in a row: by default the mission is given up, and the vehicle comes home
    // (issue 26, item 9: it flew on blind and exited 0).
    let state = dir.path().join("state");
    let out = agent(&agent_args(&mock, &config, &state, "2bit"), Duration::from_secs(120));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{err}");
    assert!(err.contains("3 points in a row whose sensing or processing failed"), "{err}");
    let record = common::track::mission_log(&state, "2bit");
    assert_eq!(record[0]["outcome"], "aborted", "{record:?}");
    assert!(record[0]["reason"].as_str().unwrap().contains("(abort action: rtl)"), "{record:?}");
    assert!(track(&mock).iter().any(|e| e["event"] == "rtl"), "sent home");
    wait_track(&mock, Duration::from_secs(30), "the landing", |t| t.iter().any(|e| e["event"] == "disarm"));
    // With no limit, the same failures are flown past and not learned from. A fresh state
    // directory numbers its missions from 1 again: mission 1's outputs exist, and the agent
    // refuses to start over them, on the ground.
    text.push_str("max_consecutive_failures = 0\n");
    std::fs::write(&config, &text).unwrap();
    let state = dir.path().join("state-no-limit");
    let out = agent(&agent_args(&mock, &config, &state, "2bit"), Duration::from_secs(60));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(err.contains("mission-000001 exists already: the outputs of an earlier mission 1"), "{err}");
    let output_dir = dir.path().join("data").display().to_string();
    std::fs::write(&config, text.replace(&output_dir, &format!("{output_dir}-2"))).unwrap();
    let started = Instant::now();
    let out = agent(&agent_args(&mock, &config, &state, "2bit"), Duration::from_secs(120));
    let m = summaries(&out);
    assert_eq!(m.len(), 1, "the mission went on to the end");
    assert_eq!(m[0]["payload_failures"], serde_json::json!({"sense": 0, "process": 3, "act": 0}), "{}", m[0]);
    let folder = common::plan_folder(&state).unwrap();
    let log: Value = serde_json::from_str(
        std::fs::read_to_string(folder.join("2bit.missions.jsonl")).unwrap().lines().next().unwrap(),
    )
    .unwrap();
    let points = log["points"].as_array().unwrap();
    for p in &points[..3] {
        assert!(p["event"].is_null(), "{p}");
        assert!(p["payload_error"].as_str().unwrap().starts_with("process:"), "{p}");
    }
    assert_eq!(points[4]["event"], true);
    assert!(points[3]["payload_error"].is_null());
    // The hang was cut at the time-out, not waited for.
    assert!(started.elapsed() < Duration::from_secs(50));
    // Learned: every point but the three failures moved its counter.
    let stored: Value =
        serde_json::from_str(&std::fs::read_to_string(folder.join("2bit.state.json")).unwrap()).unwrap();
    let c: Vec<u64> = find_array(&stored, "counters").unwrap().iter().map(|x| x.as_u64().unwrap()).collect();
    let fresh = c[0];
    assert_eq!((c[1], c[2]), (fresh, fresh), "failed points learned something: {c:?}");
    assert!(c[3..].iter().all(|&x| x != fresh), "the other points learned: {c:?}");
}

#[test]
fn kill_9_mid_mission_leaves_the_state_of_the_last_completed_mission_and_the_next_start_says_so() {
    let dir = tempfile::tempdir().unwrap();
    let config = write_config(dir.path(), "");
    let state = dir.path().join("state");
    // Three points of the demo plan: three short missions, the second killed mid-flight.
    let plan = short_plan(dir.path(), 3);
    let args = |mock: &Mock| with_plan(agent_args(mock, &config, &state, "2bit"), &plan);
    let first_dir = dir.path().join("mock1");
    std::fs::create_dir_all(&first_dir).unwrap();
    let first = start_mock(&first_dir, "ardupilot", &[]);
    let m = summaries(&agent(&args(&first), Duration::from_secs(60)));
    assert_eq!(m.len(), 1);
    let folder = common::plan_folder(&state).unwrap();
    let learned = std::fs::read(folder.join("2bit.state.json")).unwrap();
    drop(first);

    // Mission 2, killed with SIGKILL once the drone has reached a point.
    let second_dir = dir.path().join("mock2");
    std::fs::create_dir_all(&second_dir).unwrap();
    let second = start_mock(&second_dir, "ardupilot", &[]);
    let mut child =
        Command::new(AGENT).args(args(&second)).stdout(Stdio::null()).stderr(Stdio::null()).spawn().unwrap();
    let deadline = Instant::now() + Duration::from_secs(60);
    while !track(&second).iter().any(|e| e["event"] == "arrive") {
        assert!(Instant::now() < deadline, "never arrived anywhere");
        std::thread::sleep(Duration::from_millis(20));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    assert_eq!(std::fs::read(folder.join("2bit.state.json")).unwrap(), learned, "state changed by a killed mission");
    assert!(folder.join("2bit.in-flight.json").exists());
    drop(second);

    // The next start reports it, logs it, and flies mission 2 again from the same state.
    let third_dir = dir.path().join("mock3");
    std::fs::create_dir_all(&third_dir).unwrap();
    let third = start_mock(&third_dir, "ardupilot", &[]);
    let out = agent(&args(&third), Duration::from_secs(60));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("the last run stopped during mission 2 without recording it"), "{err}");
    let m = summaries(&out);
    assert_eq!(m[0]["mission"], 3, "mission numbers go on past the interrupted one");
    let log: Vec<Value> = std::fs::read_to_string(folder.join("2bit.missions.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(log.len(), 3);
    assert_eq!(
        (&log[1]["mission"], &log[1]["outcome"], &log[1]["learned"]),
        (&2.into(), &"interrupted".into(), &false.into())
    );
    assert!(log[1]["reason"].as_str().unwrap().starts_with("interrupted"), "{}", log[1]);
    assert_eq!((&log[2]["mission"], &log[2]["outcome"]), (&3.into(), &"learned".into()));
    assert!(!folder.join("2bit.in-flight.json").exists());
}

/// The first `n` points of the demo plan, written to `dir`.
fn short_plan(dir: &Path, n: usize) -> PathBuf {
    let mut plan: Value = serde_json::from_str(&std::fs::read_to_string(demo_plan()).unwrap()).unwrap();
    plan["points"].as_array_mut().unwrap().truncate(n);
    let path = dir.join("short.json");
    std::fs::write(&path, plan.to_string()).unwrap();
    path
}

/// `args` with `--mission` pointing at `plan`.
fn with_plan(mut args: Vec<String>, plan: &Path) -> Vec<String> {
    let at = args.iter().position(|a| a == "--mission").unwrap() + 1;
    args[at] = plan.display().to_string();
    args
}

fn key_file(dir: &Path, name: &str, mode: u32) -> PathBuf {
    let path = dir.join(name);
    std::fs::write(&path, "a1".repeat(32)).unwrap();
    std::fs::set_permissions(&path, std::os::unix::fs::PermissionsExt::from_mode(mode)).unwrap();
    path
}

#[test]
fn mavlink_signing_flies_with_the_shared_key() {
    let dir = tempfile::tempdir().unwrap();
    let key = key_file(dir.path(), "mavlink.key", 0o600);
    let key_line = format!("signing_key = \"{}\"\nconnect_timeout_s = 2", key.display());
    // Both sides signed: the mission flies.
    let (out, flown, _d) = fly_with_faults("px4", &["--signing-key", &key.display().to_string()], &key_line);
    let m = summaries(&out);
    assert_eq!((m[0]["goes"].as_u64(), m[0]["returns"].as_u64()), (Some(9), Some(1)));
    assert_broke_off_flew_back_acted_and_went_on(&flown, 0.8 * ACT_S * SPEEDUP);
    // Mismatched keys, an unkeyed side, a key file others can read: tests/daemon.rs.
}

/// Starts the agent in the background, its log in a file (a pipe nobody reads would fill up).
fn spawn_agent(args: &[String], log: &Path) -> Child {
    Command::new(AGENT)
        .args(args)
        .env_remove("JOURNAL_STREAM")
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(log).unwrap())
        .spawn()
        .unwrap()
}

/// Waits (bounded) until the mock's track has an entry `until` says is there; returns the track.
fn wait_track(mock: &Mock, limit: Duration, what: &str, until: impl Fn(&[Value]) -> bool) -> Vec<Value> {
    let deadline = Instant::now() + limit;
    loop {
        let flown = track(mock);
        if until(&flown) {
            return flown;
        }
        assert!(Instant::now() < deadline, "{what}: not seen within {limit:?}");
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Runs the agent until it ends or kills itself at crash point `step` (`STAYGO_CRASH_AT`).
fn agent_crashing_at(args: &[String], step: &str, limit: Duration) -> Output {
    common::run_bounded(Command::new(AGENT).args(args).env("STAYGO_CRASH_AT", step), limit)
}

/// After `kill -9` mid-leg the vehicle hovers with nobody flying it. Every later start must bring
/// it down, whatever crashes when: here the first restart is killed right after it wrote that it
/// brings the vehicle down (before any command), the second right after its RTL was accepted, and
/// the third sees the return through to the disarm — and none starts a new mission
/// (docs/daemon.md#never-abandoning-the-vehicle).
fn a_restart_after_a_kill_mid_flight_brings_the_abandoned_vehicle_home(flavour: &str, mode: &str) {
    let dir = tempfile::tempdir().unwrap();
    let mock = start_mock(dir.path(), flavour, &[]);
    let config = write_config(dir.path(), "");
    let state = dir.path().join("state");
    let args = agent_args(&mock, &config, &state, "go");
    let mut first = spawn_agent(&args, &dir.path().join("first.log"));
    wait_track(&mock, Duration::from_secs(60), "a leg flown", |t| {
        t.iter().filter(|e| e["event"] == "goto").count() >= 3
    });
    first.kill().unwrap();
    first.wait().unwrap();
    let killed_at = track(&mock).last().unwrap()["t"].as_f64().unwrap();
    let custody = state.join("vehicle.custody.json");
    assert!(std::fs::read_to_string(&custody).unwrap().contains("\"flying\""), "the custody of a mission in flight");

    let killed = |out: &Output| {
        use std::os::unix::process::ExitStatusExt as _;
        out.status.signal() == Some(9)
    };
    let out = agent_crashing_at(&args, "custody.rename", Duration::from_secs(60));
    assert!(killed(&out), "not killed at custody.rename: {}", String::from_utf8_lossy(&out.stderr));
    assert!(std::fs::read_to_string(&custody).unwrap().contains("bringing-down"));
    let after_kill = |t: &Value| t["t"].as_f64().unwrap() > killed_at;
    assert!(
        !track(&mock).iter().any(|e| after_kill(e) && e["event"] == "rtl"),
        "commanded before its custody was written"
    );

    let out = agent_crashing_at(&args, "recovery.commanded", Duration::from_secs(60));
    assert!(killed(&out), "not killed at recovery.commanded: {}", String::from_utf8_lossy(&out.stderr));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains(&format!("the vehicle is armed in {mode}")), "{err}");
    assert!(err.contains("abandoned; bringing it down with rtl"), "{err}");

    let out = agent(&args, Duration::from_secs(120));
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("the vehicle is coming down (the agent's command): seeing it to the ground"), "{err}");
    assert!(err.contains("not starting a new mission by itself"), "{err}");
    let flown = wait_track(&mock, Duration::from_secs(10), "the disarm in the track", |t| {
        t.iter().any(|e| after_kill(e) && e["event"] == "disarm")
    });
    let after: Vec<&Value> = flown.iter().filter(|e| after_kill(e)).collect();
    assert_eq!(after.iter().filter(|e| e["event"] == "rtl").count(), 1, "one RTL: {after:?}");
    assert!(!after.iter().any(|e| e["event"] == "takeoff" || e["event"] == "arm"), "a new mission was started");
    assert!(!custody.exists(), "the vehicle is down: its custody is over");
    let log = common::track::mission_log(&dir.path().join("state"), "go");
    assert_eq!(log.len(), 1, "{log:?}");
    assert_eq!(log[0]["outcome"], "interrupted", "{log:?}");
}

#[test]
fn ardupilot_restart_after_a_kill_mid_flight_brings_the_vehicle_home() {
    a_restart_after_a_kill_mid_flight_brings_the_abandoned_vehicle_home("ardupilot", "GUIDED");
}

#[test]
fn px4_restart_after_a_kill_mid_flight_brings_the_vehicle_home() {
    a_restart_after_a_kill_mid_flight_brings_the_abandoned_vehicle_home("px4", "AUTO.LOITER");
}

/// A vehicle armed in the agent's own mode is abandoned whatever the files say: an agent on
/// another state directory (no custody, no in-flight note) still brings it down.
#[test]
fn a_vehicle_hovering_in_the_agents_mode_is_brought_down_whatever_the_files_say() {
    let dir = tempfile::tempdir().unwrap();
    let mock = start_mock(dir.path(), "ardupilot", &[]);
    let config = write_config(dir.path(), "");
    let mut first =
        spawn_agent(&agent_args(&mock, &config, &dir.path().join("state"), "go"), &dir.path().join("first.log"));
    wait_track(&mock, Duration::from_secs(60), "a leg flown", |t| {
        t.iter().filter(|e| e["event"] == "goto").count() >= 3
    });
    first.kill().unwrap();
    first.wait().unwrap();
    // The unit's ExecStartPre: the vehicle in the air is the daemon's to see to, whatever else the
    // check finds: it passes, and says so.
    let mut check = agent_args(&mock, &config, &dir.path().join("elsewhere"), "go");
    check.insert(0, "check".into());
    check.retain(|a| a != "--summary" && a != "json");
    let out = agent(&check, Duration::from_secs(60));
    let said = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{said}{}", String::from_utf8_lossy(&out.stderr));
    assert!(said.contains("note: the vehicle is armed in GUIDED"), "{said}");
    let out = agent(&agent_args(&mock, &config, &dir.path().join("elsewhere"), "go"), Duration::from_secs(120));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(err.contains("abandoned; bringing it down with rtl"), "{err}");
    wait_track(&mock, Duration::from_secs(10), "the disarm in the track", |t| t.iter().any(|e| e["event"] == "disarm"));
}

/// A mission longer than the battery against the mock PX4 (whose simulated battery, as SIH's,
/// refills on disarm): each run of the agent flies one flight, lands for the battery and stops
/// (`start = "now"`); the next run continues at the next point. One mission in the log, every
/// point once, learned once.
#[test]
fn a_mission_longer_than_the_battery_is_flown_one_flight_per_run_of_the_agent() {
    let dir = tempfile::tempdir().unwrap();
    let mock = start_mock(dir.path(), "px4", &["--battery-s", "260"]);
    let config = write_config(dir.path(), "\n[battery]\nreserve_pct = 20.0\nendurance_s = 260.0\n");
    let state = dir.path().join("state");
    let args = agent_args(&mock, &config, &state, "stay");
    let first = agent(&args, Duration::from_secs(120));
    assert!(first.status.success(), "{}", String::from_utf8_lossy(&first.stderr));
    assert!(summaries(&first).is_empty(), "no mission finished in the first run");
    let err = String::from_utf8_lossy(&first.stderr);
    assert!(err.contains("landed for the battery"), "{err}");
    let folder = common::plan_folder(&state).unwrap();
    let progress: Value =
        serde_json::from_str(&std::fs::read_to_string(folder.join("stay.progress.json")).unwrap()).unwrap();
    let done = progress["points"].as_array().unwrap().len();
    assert!((1..9).contains(&done), "{progress}");

    // Each run flies one flight; the one that finishes the mission prints its summary.
    let mut runs = 1;
    let m = loop {
        let next = agent(&args, Duration::from_secs(120));
        runs += 1;
        let m = summaries(&next);
        if !m.is_empty() || runs >= 5 {
            break m;
        }
    };
    assert_eq!(m.len(), 1, "the mission ended within {runs} runs");
    assert_eq!(m[0]["mission"], 1, "the same mission, continued");
    assert!(!folder.join("stay.progress.json").exists());
    let log = std::fs::read_to_string(folder.join("stay.missions.jsonl")).unwrap();
    assert_eq!(log.lines().count(), 1, "one record for the mission: {log}");
    let record: Value = serde_json::from_str(log.lines().next().unwrap()).unwrap();
    let ids: Vec<&str> = record["points"].as_array().unwrap().iter().map(|p| p["id"].as_str().unwrap()).collect();
    assert_eq!(ids, ["r1c1", "r1c2", "r1c3", "r2c3", "r2c2", "r2c1", "r3c1", "r3c2", "r3c3"], "every point once");
    let flights = record["flights"].as_array().unwrap();
    assert_eq!(flights.len(), runs, "{record}");
    assert_eq!(flights[1]["first_point"], done);
    for pair in flights.windows(2) {
        assert_eq!(pair[1]["first_point"].as_u64().unwrap(), pair[0]["last_point"].as_u64().unwrap() + 1);
    }
    for f in flights {
        let (start, end) = (f["battery_start_pct"].as_f64().unwrap(), f["battery_end_pct"].as_f64().unwrap());
        assert!(start >= 95.0 && end >= 20.0, "landed above the reserve: {f}");
    }
    // The vehicle flew that many flights: as many arms and landings.
    let flown = track(&mock);
    let count = |what: &str| flown.iter().filter(|e| e["event"] == what).count();
    assert_eq!((count("arm"), count("landed")), (runs, runs), "{flown:?}");
    let calibration: Value =
        serde_json::from_str(&std::fs::read_to_string(common::autopilot_calibration(&state)).unwrap()).unwrap();
    let drains = calibration["drains"].as_array().unwrap();
    assert_eq!(drains.len(), runs, "each flight measured the drain: {flights:?}");
    for d in drains {
        // 100 % in 260 s of flight, in the readings' whole percent.
        assert!((d.as_f64().unwrap() - 100.0 / 260.0).abs() < 0.05, "{d}");
    }
}

/// Whether process `pid` is alive (no signal sent).
fn alive(pid: i32) -> bool {
    nix::sys::signal::kill(nix::unistd::Pid::from_raw(pid), None).is_ok()
}

/// A payload command running when the agent is killed dies with it (its parent-death signal),
/// and what it started in the background is killed by the next start, from the process groups
/// the agent recorded (issue 26, item 7: both were reparented to PID 1 and ran on).
#[test]
fn payload_commands_die_with_a_killed_agent() {
    let dir = tempfile::tempdir().unwrap();
    let mock = start_mock(dir.path(), "px4", &[]);
    let pids = dir.path().join("pids");
    let script = dir.path().join("slow.sh");
    std::fs::write(&script, format!("#!/bin/sh\nsleep 300 &\necho \"$$ $!\" > {}\nwait\n", pids.display())).unwrap();
    let mut perms = std::fs::metadata(&script).unwrap().permissions();
    std::os::unix::fs::PermissionsExt::set_mode(&mut perms, 0o755);
    std::fs::set_permissions(&script, perms).unwrap();
    let config = write_config(dir.path(), "");
    let text = std::fs::read_to_string(&config).unwrap();
    let text = text.lines().map(|l| {
        if l.starts_with("process = ") { format!("process = [\"{}\"]", script.display()) } else { l.to_string() }
    });
    std::fs::write(&config, text.collect::<Vec<_>>().join("\n") + "\nprocess_timeout_s = 600\n").unwrap();
    let args = agent_args(&mock, &config, &dir.path().join("state"), "stay");
    let mut first = spawn_agent(&args, &dir.path().join("first.log"));
    let deadline = Instant::now() + Duration::from_secs(60);
    let (shell, background) = loop {
        let text = std::fs::read_to_string(&pids).unwrap_or_default();
        let ids: Vec<i32> = text.split_whitespace().filter_map(|p| p.parse().ok()).collect();
        if ids.len() == 2 && text.ends_with('\n') {
            break (ids[0], ids[1]);
        }
        assert!(Instant::now() < deadline, "processing never started");
        std::thread::sleep(Duration::from_millis(20));
    };
    first.kill().unwrap();
    first.wait().unwrap();
    let deadline = Instant::now() + Duration::from_secs(5);
    while alive(shell) {
        assert!(Instant::now() < deadline, "the processing command outlived the agent");
        std::thread::sleep(Duration::from_millis(20));
    }
    assert!(alive(background), "what it started in the background runs on until the next start");
    let out = agent(&args, Duration::from_secs(120));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("a payload command the last run left running"), "{err}");
    let deadline = Instant::now() + Duration::from_secs(5);
    while alive(background) {
        assert!(Instant::now() < deadline, "the restart left the dead agent's payload running");
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// `staygo-agent check`: what a run would need, checked without arming; a payload program that is
/// not there fails it, and the run itself, on the ground, naming the path (issue 26, item 8: the
/// vehicle took off, every point logged "sensing failed; flying on", and the run exited 0).
#[test]
fn check_and_a_run_fail_on_the_ground_for_a_missing_payload_program() {
    let dir = tempfile::tempdir().unwrap();
    let mock = start_mock(dir.path(), "ardupilot", &[]);
    let config = write_config(dir.path(), "");
    let state = dir.path().join("state");
    let mut check = agent_args(&mock, &config, &state, "go");
    check.insert(0, "check".into());
    check.retain(|a| a != "--summary" && a != "json");
    let out = agent(&check, Duration::from_secs(60));
    let said = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{said}{}", String::from_utf8_lossy(&out.stderr));
    for line in ["ok: payload.process: ", "ok: autopilot: ArduPilot, system 1", "ok: plan home: 0 m", "ready: "] {
        assert!(said.contains(line), "{line}: {said}");
    }
    // The README's own camera command, on a machine without it.
    let text = std::fs::read_to_string(&config).unwrap();
    let text: Vec<String> = text
        .lines()
        .map(|l| {
            if l.starts_with("sense = ") {
                "sense = \"libcamera-still -n -o {out}/image.jpg\"".into()
            } else {
                l.into()
            }
        })
        .collect();
    std::fs::write(&config, text.join("\n")).unwrap();
    let out = agent(&check, Duration::from_secs(60));
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("payload.sense: libcamera-still: not found on PATH"), "{err}");
    let out = agent(&agent_args(&mock, &config, &state, "go"), Duration::from_secs(60));
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("payload.sense: libcamera-still: not found on PATH"));
    assert!(!track(&mock).iter().any(|e| e["event"] == "arm"), "armed with a payload that cannot run");
}

/// `--tlog` writes every frame sent and heard, one file before the first mission and one per
/// mission, in the format pymavlink (so MAVProxy and QGC) reads: the same frames our reader sees,
/// in time order, the companion's and the autopilot's, signed as they went over the wire.
#[test]
fn the_telemetry_log_is_read_back_by_pymavlink() {
    use mavlink::dialects::ardupilotmega::MavMessage;
    use staygo_agent::vehicle::mavlink::tlog;
    let python = common::pymavlink_python();
    let dir = tempfile::tempdir().unwrap();
    let key = key_file(dir.path(), "mavlink.key", 0o600);
    let mock = start_mock(dir.path(), "ardupilot", &["--signing-key", &key.display().to_string()]);
    let config = write_config(dir.path(), &format!("signing_key = \"{}\"", key.display()));
    let state = dir.path().join("state");
    let mut args = with_plan(agent_args(&mock, &config, &state, "go"), &short_plan(dir.path(), 3));
    args.extend(["--missions", "2", "--tlog"].map(String::from));
    let began = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_micros() as u64;
    let out = agent(&args, Duration::from_secs(120));
    assert_eq!(summaries(&out).len(), 2);
    let ended = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_micros() as u64;

    let mut files: Vec<PathBuf> = std::fs::read_dir(state.join("tlog")).unwrap().map(|e| e.unwrap().path()).collect();
    files.sort();
    let names: Vec<String> = files.iter().map(|p| p.file_name().unwrap().to_string_lossy().into_owned()).collect();
    let parts: Vec<&str> = names.iter().map(|n| n.trim_end_matches(".tlog").rsplit('.').next().unwrap()).collect();
    assert_eq!(parts, ["start", "mission-1", "mission-2"], "{names:?}");

    let mut ours = Vec::new();
    for file in &files {
        let frames = tlog::read(file).unwrap();
        assert!(frames.windows(2).all(|w| w[0].0 <= w[1].0), "{}: frames out of time order", file.display());
        assert!(frames.iter().all(|(t, _)| (began..=ended).contains(t)), "{}: a time outside the run", file.display());
        let mut statustexts = String::new();
        let (mut from_autopilot, mut from_companion) = (0, 0);
        for (_, bytes) in &frames {
            let raw = mavlink::MavlinkReader::new(&bytes[..]).read_any_raw_message::<MavMessage>().unwrap();
            match raw.component_id() {
                191 => from_companion += 1,
                1 => from_autopilot += 1,
                _ => {}
            }
            let message = <MavMessage as mavlink::Message>::parse(raw.version(), raw.message_id(), raw.payload());
            if let Ok(MavMessage::STATUSTEXT(t)) = message {
                statustexts.push_str(t.text.to_str().unwrap_or("").trim_end_matches('\0'));
            }
        }
        assert!(
            from_autopilot > 10 && from_companion > 0,
            "{}: {from_autopilot} heard, {from_companion} sent",
            file.display()
        );
        if file.to_string_lossy().ends_with("mission-2.tlog") {
            assert!(statustexts.contains("mission 2"), "{statustexts}");
        }
        ours.push(frames);
    }

    let theirs = common::pymavlink_reads_tlogs(&python, &files, Some(&"a1".repeat(32)));
    assert_eq!(theirs.len(), 3);
    for ((file, frames), read) in files.iter().zip(&ours).zip(&theirs) {
        let types = &read["types"];
        assert_eq!(read["count"].as_u64(), Some(frames.len() as u64), "{}: {read}", file.display());
        assert!(types.get("BAD_DATA").is_none(), "{}: {read}", file.display());
        assert_eq!(read["signed"].as_u64(), Some(frames.len() as u64), "every frame signed with the key: {read}");
        for kind in ["HEARTBEAT", "GLOBAL_POSITION_INT"] {
            assert!(types[kind].as_u64().unwrap_or(0) > 0, "{}: no {kind}: {read}", file.display());
        }
        let first = (read["first"].as_f64().unwrap() * 1e6).round() as i64;
        assert!(
            (first - frames[0].0 as i64).abs() <= 1,
            "{}: pymavlink's time {first} µs, ours {}",
            file.display(),
            frames[0].0
        );
    }
    for mission in &theirs[1..] {
        let types = &mission["types"];
        assert!(
            types["STATUSTEXT"].as_u64().unwrap_or(0) > 0 && types["COMMAND_LONG"].as_u64().unwrap_or(0) > 0,
            "{mission}"
        );
    }
}
