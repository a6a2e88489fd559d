//! The daemon end to end: the real `staygo-agent` binary flies the 3×3 demo plan against
//! `staygo-mock-autopilot` (both flavours) over real UDP sockets on 127.0.0.1, with external
//! payload commands. What the drone did is read back from the mock's track.
//!
//! Every wait here is bounded: processes are killed after a deadline.

mod common;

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
    let mut child = Command::new(AGENT).args(args).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
    let deadline = Instant::now() + limit;
    while child.try_wait().unwrap().is_none() {
        if Instant::now() > deadline {
            let _ = child.kill();
            let out = child.wait_with_output().unwrap();
            panic!("agent did not finish within {limit:?}: {}", String::from_utf8_lossy(&out.stderr));
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let out = child.wait_with_output().unwrap();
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

/// Metres between two lat/lon pairs (small distances).
fn metres(a: (f64, f64), b: (f64, f64)) -> f64 {
    let dn = (a.0 - b.0).to_radians() * 6_371_000.0;
    let de = (a.1 - b.1).to_radians() * 6_371_000.0 * a.0.to_radians().cos();
    dn.hypot(de)
}

fn at(v: &Value) -> (f64, f64) {
    (v["lat"].as_f64().unwrap(), v["lon"].as_f64().unwrap())
}

fn target(v: &Value) -> Option<(f64, f64)> {
    Some((v["target"]["lat"].as_f64()?, v["target"]["lon"].as_f64()?))
}

fn point(id: &str) -> (f64, f64) {
    let plan: Value = serde_json::from_str(&std::fs::read_to_string(demo_plan()).unwrap()).unwrap();
    let p = plan["points"].as_array().unwrap().iter().find(|p| p["id"] == id).unwrap();
    (p["lat"].as_f64().unwrap(), p["lon"].as_f64().unwrap())
}

/// Whether track entry `e` sends the vehicle to `p`.
fn is_goto_to(e: &Value, p: (f64, f64)) -> bool {
    e["event"] == "goto" && target(e).is_some_and(|t| metres(t, p) < 0.5)
}

/// The go-then-event sequence at r2c2: left for r2c1, broke off mid-leg, flew back, acted, went on.
fn assert_broke_off_flew_back_acted_and_went_on(track: &[Value]) {
    let (r2c2, r2c1) = (point("r2c2"), point("r2c1"));
    let leave = track.iter().position(|e| is_goto_to(e, r2c1)).expect("went on towards r2c1");
    let back = leave + track[leave..].iter().position(|e| is_goto_to(e, r2c2)).expect("was sent back to r2c2");
    let e = &track[back];
    assert!(e["speed"].as_f64().unwrap() > 0.5, "broke off while flying: {e}");
    let from_r2c2 = metres(at(e), r2c2);
    assert!(from_r2c2 > 2.0 && from_r2c2 < 48.0, "broke off mid-leg, {from_r2c2:.1} m out: {e}");
    let arrived = back + track[back..].iter().position(|e| e["event"] == "arrive").expect("arrived back");
    assert!(metres(at(&track[arrived]), r2c2) < 1.0, "arrived back at r2c2: {}", track[arrived]);
    let again = arrived + track[arrived..].iter().position(|e| is_goto_to(e, r2c1)).expect("went on again");
    let hovered = track[again]["t"].as_f64().unwrap() - track[arrived]["t"].as_f64().unwrap();
    assert!(hovered >= 0.8 * ACT_S * SPEEDUP, "hovered {hovered:.1} s at r2c2 while acting");
    let reached = again + track[again..].iter().position(|e| e["event"] == "arrive").expect("reached r2c1");
    assert!(metres(at(&track[reached]), r2c1) < 1.0);
}

fn go_with_an_event_breaks_off_and_returns(flavour: &str) {
    let dir = tempfile::tempdir().unwrap();
    let mock = start_mock(dir.path(), flavour, &[]);
    let config = write_config(dir.path(), "");
    let out = agent(&agent_args(&mock, &config, &dir.path().join("state"), "go"), Duration::from_secs(120));
    let m = summaries(&out);
    assert_eq!(m.len(), 1);
    assert_eq!((m[0]["goes"].as_u64(), m[0]["events"].as_u64(), m[0]["returns"].as_u64()), (Some(9), Some(1), Some(1)));
    let flown = track(&mock);
    assert_broke_off_flew_back_acted_and_went_on(&flown);
    let events: Vec<&str> = flown.iter().filter_map(|e| e["event"].as_str()).collect();
    for step in ["arm", "takeoff", "land", "landed", "disarm"] {
        assert!(events.contains(&step), "{flavour}: no {step} in the track");
    }
    let arrivals: Vec<&Value> = flown.iter().filter(|e| e["event"] == "arrive").collect();
    assert!(arrivals.len() >= 11, "every point, the return and home: {}", arrivals.len());
    assert!(arrivals.iter().all(|e| (e["alt"].as_f64().unwrap() - 20.0).abs() < 0.5), "at mission altitude");
    let data = dir.path().join("data/mission-000001");
    assert!(data.join("r2c2/acted").exists(), "the action ran at r2c2");
    assert!(!data.join("r2c1/acted").exists(), "and nowhere else");
    assert!(data.join("r1c1/image.txt").exists(), "sensing ran");
}

/// `go-slow` at 2 m/s: every leg starts at 2 m/s and speeds up to 4 once processing is done; at
/// r2c2 (an event) it breaks off nearer than a 4 m/s go would be.
fn a_slow_go_changes_speed_mid_leg(flavour: &str) {
    let dir = tempfile::tempdir().unwrap();
    let mock = start_mock(dir.path(), flavour, &[]);
    let config = write_config(dir.path(), "[methods.go_slow]\nspeeds = [2.0]\n");
    let out = agent(&agent_args(&mock, &config, &dir.path().join("state"), "go-slow"), Duration::from_secs(120));
    let m = summaries(&out);
    assert_eq!((m[0]["slow_goes"].as_u64(), m[0]["returns"].as_u64()), (Some(9), Some(1)), "{}", m[0]);
    assert_eq!(m[0]["decisions"], "ggggggggg");
    let flown = track(&mock);
    assert_broke_off_flew_back_acted_and_went_on(&flown);
    let changes: Vec<(usize, f64)> = flown
        .iter()
        .enumerate()
        .filter(|(_, e)| e["event"] == "speed")
        .map(|(k, e)| (k, e["cruise_speed"].as_f64().unwrap()))
        .collect();
    let slow: Vec<usize> = changes.iter().filter(|c| c.1 == 2.0).map(|c| c.0).collect();
    assert_eq!(slow.len(), 9, "a slow-down at every point: {changes:?}");
    for &k in &slow {
        // Slowed down at the point, then sped up again mid-leg, before arriving anywhere.
        let next = flown[k + 1..].iter().position(|e| e["event"] == "speed" || e["event"] == "arrive").unwrap();
        let e = &flown[k + 1 + next];
        assert_eq!((e["event"].as_str(), e["cruise_speed"].as_f64()), (Some("speed"), Some(4.0)), "{e}");
        let moving = e["speed"].as_f64().unwrap();
        assert!(moving > 1.0 && moving < 2.1, "sped up from about 2 m/s mid-leg: {e}");
    }
    let r2c2 = point("r2c2");
    let back = flown
        .iter()
        .position(|e| is_goto_to(e, r2c2) && e["speed"].as_f64().unwrap() > 0.5)
        .expect("sent back to r2c2");
    // Out at 2 m/s for the processing time dt (about 5 simulated seconds): 0.8 s to reach 2 m/s,
    // then 2 m/s; a 4 m/s go would be 1.6 s accelerating, then 4 m/s, much further out.
    let r2c1 = point("r2c1");
    let left = flown[..back].iter().rposition(|e| is_goto_to(e, r2c1)).expect("left r2c2 for r2c1");
    let dt = flown[back]["t"].as_f64().unwrap() - flown[left]["t"].as_f64().unwrap();
    assert!(dt > 1.6, "processing took {dt:.1} s");
    let (at_2, at_4) = (0.8 + 2.0 * (dt - 0.8), 3.2 + 4.0 * (dt - 1.6));
    let out_m = metres(at(&flown[back]), r2c2);
    assert!((out_m - at_2).abs() < 1.0, "broke off {out_m:.1} m out after {dt:.1} s, expected {at_2:.1}");
    assert!(at_4 > out_m + 2.5, "nearer than a 4 m/s go ({at_4:.1} m)");
}

#[test]
fn ardupilot_slow_go_changes_speed_mid_leg() {
    a_slow_go_changes_speed_mid_leg("ardupilot");
}

#[test]
fn px4_slow_go_changes_speed_mid_leg() {
    a_slow_go_changes_speed_mid_leg("px4");
}

fn stays_then_learns_to_go_across_runs(flavour: &str, mission_start: bool) {
    let dir = tempfile::tempdir().unwrap();
    let state = dir.path().join("state");
    let mock_extra: &[&str] = if mission_start { &["--send-mission-start", "0.5"] } else { &[] };
    let config_extra = if mission_start { "start = \"mission-start\"" } else { "" };
    let config = write_config(dir.path(), config_extra);
    let first = {
        let mock = start_mock(dir.path(), flavour, mock_extra);
        let out = agent(&agent_args(&mock, &config, &state, "2bit"), Duration::from_secs(120));
        let flown = track(&mock);
        // Staying everywhere: every goto after the first (sent as the climb finishes) leaves a point
        // at rest, and nothing flies back.
        let gotos: Vec<&Value> = flown.iter().filter(|e| e["event"] == "goto").collect();
        assert!(gotos.len() >= 10, "{}", gotos.len());
        assert!(gotos[1..].iter().all(|e| e["speed"].as_f64().unwrap() < 0.1), "a goto while moving: {gotos:?}");
        if mission_start {
            let sent = flown.iter().position(|e| e["event"] == "mission_start_sent").expect("start sent");
            let armed = flown.iter().position(|e| e["event"] == "arm").expect("armed");
            assert!(sent < armed, "armed only after the ground station said start");
        }
        summaries(&out)
    };
    assert_eq!(first[0]["mission"], 1);
    assert_eq!(first[0]["decisions"], "SSSSSSSSS");
    // A second daemon run on the same state continues: quiet points now go, r2c2 (an event) stays.
    let mock = start_mock(dir.path(), flavour, mock_extra);
    let second = summaries(&agent(&agent_args(&mock, &config, &state, "2bit"), Duration::from_secs(120)));
    assert_eq!(second[0]["mission"], 2);
    assert_eq!(second[0]["decisions"], "GGGGSGGGG");
    assert_eq!(second[0]["returns"], 0);
    let log = common::plan_folder(&state).unwrap().join("2bit.missions.jsonl");
    assert_eq!(std::fs::read_to_string(log).unwrap().lines().count(), 2);
}

#[test]
fn ardupilot_go_with_an_event_breaks_off_and_returns() {
    go_with_an_event_breaks_off_and_returns("ardupilot");
}

#[test]
fn px4_go_with_an_event_breaks_off_and_returns() {
    go_with_an_event_breaks_off_and_returns("px4");
}

#[test]
fn ardupilot_stays_then_learns_to_go_across_runs() {
    stays_then_learns_to_go_across_runs("ardupilot", false);
}

#[test]
fn px4_waits_for_mission_start_and_learns_across_runs() {
    stays_then_learns_to_go_across_runs("px4", true);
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

#[test]
fn sigterm_mid_flight_lands_or_holds_as_configured() {
    sigterm_mid_flight_commands_the_abort_action("px4", "land", "AUTO.LAND");
    sigterm_mid_flight_commands_the_abort_action("ardupilot", "hold", "LOITER");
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

fn mission_log(dir: &Path) -> Vec<Value> {
    mission_log_of(dir, "go")
}

/// The mission log of `method` under `dir/state`.
fn mission_log_of(dir: &Path, method: &str) -> Vec<Value> {
    let state = dir.join("state");
    let Some(folder) = common::plan_folder(&state) else { return Vec::new() };
    let text = std::fs::read_to_string(folder.join(format!("{method}.missions.jsonl"))).unwrap_or_default();
    text.lines().map(|l| serde_json::from_str(l).unwrap()).collect()
}

#[test]
fn a_pilot_mode_change_aborts_and_the_agent_sends_no_further_target() {
    let (out, flown, dir) = fly_with_faults("ardupilot", &["--mode-change", "40:LOITER"], "");
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("flight mode changed to LOITER by someone else"), "{err}");
    let changed = flown.iter().find(|e| e["event"] == "mode" && e["mode"] == "LOITER").expect("mode changed");
    // The agent hears of the change with the next heartbeat (1 simulated second): from then on,
    // nothing, not even a target the autopilot ignores outside GUIDED.
    let after = movement_after(&flown, changed["t"].as_f64().unwrap() + HEARD_WITHIN_S);
    assert!(after.is_empty(), "commanded after the pilot took over: {after:?}");
    let log = mission_log(dir.path());
    assert_eq!(log.len(), 1);
    assert!(log[0]["reason"].as_str().unwrap().starts_with("control taken away"), "{}", log[0]);
    let state_files = common::plan_folder(&dir.path().join("state")).unwrap();
    assert!(!state_files.join("go.state.json").exists(), "an aborted mission is not learned from");
}

#[test]
fn link_loss_stops_commanding_and_a_returning_link_does_not_resume_the_mission() {
    // Silent from 40 simulated seconds for 125 (5 s real): the agent gives up after 3 s real,
    // then hears the vehicle again and only reports what it is doing.
    let (out, flown, dir) = fly_with_faults("px4", &["--heartbeat-stop", "40:125"], "link_wait_s = 20");
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("link lost"), "{err}");
    assert!(err.contains("link back after"), "{err}");
    assert!(err.contains("the vehicle is armed in"), "{err}");
    let deadline = armed_at(&flown) + 40.0 + (3.0 + 1.5) * SPEEDUP;
    let late: Vec<&Value> = flown
        .iter()
        .filter(|e| e["event"] == "command" || e["event"] == "goto")
        .filter(|e| e["t"].as_f64().unwrap() > deadline)
        .collect();
    assert!(late.is_empty(), "commands after the link was lost, or after it came back: {late:?}");
    let aborted = mission_log(dir.path())[0]["reason"].as_str().unwrap().to_string();
    assert!(aborted.contains("link lost") && !aborted.contains("abort action"), "{aborted}");
}

#[test]
fn a_link_that_stays_down_is_reported_after_the_wait() {
    let (out, _, _dir) = fly_with_faults("ardupilot", &["--heartbeat-stop", "40:100000"], "link_wait_s = 1");
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("the link is still down after 1 s; not resumed"), "{err}");
}

#[test]
fn a_denied_command_aborts_with_the_autopilots_answer() {
    let (out, _, _dir) = fly_with_faults("ardupilot", &["--deny", "MAV_CMD_NAV_TAKEOFF:DENIED"], "");
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("take off: MAV_CMD_NAV_TAKEOFF: MAV_RESULT_DENIED"), "{err}");
}

#[test]
fn temporary_rejections_and_a_lossy_link_still_complete_the_mission() {
    // PX4: ArduCopter's 10 s idle disarm would fire during the back-off at this speed-up, as it
    // would on a real vehicle whose take-off stays rejected for 10 s.
    let faults = ["--deny", "MAV_CMD_NAV_TAKEOFF:TEMPORARILY_REJECTED:2", "--drop", "0.2"];
    // Each try survives both ways with p = 0.64: allow ten resends (the default is 3).
    let (out, flown, _dir) = fly_with_faults("px4", &faults, "command_timeout_s = 0.2\ncommand_retries = 10");
    let m = summaries(&out);
    assert_eq!((m[0]["goes"].as_u64(), m[0]["returns"].as_u64()), (Some(9), Some(1)));
    let rejected = flown
        .iter()
        .filter(|e| e["command"] == "MAV_CMD_NAV_TAKEOFF" && e["result"] == "MAV_RESULT_TEMPORARILY_REJECTED")
        .count();
    assert_eq!(rejected, 2);
}

/// Simulated time of the first arming in a track.
fn armed_at(flown: &[Value]) -> f64 {
    flown.iter().find(|e| e["event"] == "arm").expect("armed")["t"].as_f64().unwrap()
}

/// How long after a change on the vehicle the agent can know of it, simulated seconds: a
/// heartbeat period and the link's latency.
const HEARD_WITHIN_S: f64 = 1.5;

/// Movement commands after simulated time `t`: targets flown to, and those the autopilot ignored
/// (ArduPilot outside GUIDED), repositions, RTL.
fn movement_after(flown: &[Value], t: f64) -> Vec<&Value> {
    flown
        .iter()
        .filter(|e| e["t"].as_f64().unwrap_or(0.0) > t)
        .filter(|e| {
            e["event"] == "goto"
                || e["event"] == "target_ignored"
                || e["event"] == "rtl"
                || e["command"] == "MAV_CMD_DO_REPOSITION"
        })
        .collect()
}

#[test]
fn an_unexpected_disarm_aborts_and_the_agent_takes_no_control_back() {
    let (out, flown, dir) = fly_with_faults("ardupilot", &["--disarm-at", "40"], "");
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("control taken away: the vehicle disarmed"), "{err}");
    let disarmed = flown.iter().find(|e| e["event"] == "disarm").expect("disarmed")["t"].as_f64().unwrap();
    let after = movement_after(&flown, disarmed + HEARD_WITHIN_S);
    assert!(after.is_empty(), "commanded after the disarm: {after:?}");
    let log = mission_log(dir.path());
    assert!(log[0]["reason"].as_str().unwrap().contains("the vehicle disarmed"), "{}", log[0]);
    assert!(!log[0]["reason"].as_str().unwrap().contains("abort action"), "no abort action when hands off");
}

#[test]
fn a_critical_system_status_aborts_the_mission() {
    let (out, flown, dir) = fly_with_faults("px4", &["--critical-at", "40"], "");
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("control taken away: system status Some(MAV_STATE_CRITICAL)"), "{err}");
    // The next heartbeat says so (1 simulated second) and the agent polls at telemetry rate.
    let noticed = armed_at(&flown) + 40.0 + 1.0 + 1.0 * SPEEDUP;
    assert!(movement_after(&flown, noticed).is_empty(), "commanded after the critical status");
    assert!(mission_log(dir.path())[0]["reason"].as_str().unwrap().contains("MAV_STATE_CRITICAL"));
}

#[test]
fn unsupported_and_failed_commands_abort_the_step_with_the_autopilots_answer() {
    // Before take-off: the mission never leaves the ground.
    let (out, flown, _dir) = fly_with_faults("px4", &["--deny", "MAV_CMD_NAV_TAKEOFF:UNSUPPORTED"], "");
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("take off: MAV_CMD_NAV_TAKEOFF: MAV_RESULT_UNSUPPORTED"), "{err}");
    let tries = flown.iter().filter(|e| e["command"] == "MAV_CMD_NAV_TAKEOFF").count();
    assert_eq!(tries, 1, "a final answer is not retried");
    // In the air: the step fails, the mission is given up and the abort action (RTL) flies home.
    let (out, flown, dir) = fly_with_faults("ardupilot", &["--deny", "MAV_CMD_DO_CHANGE_SPEED:FAILED"], "");
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("MAV_CMD_DO_CHANGE_SPEED: MAV_RESULT_FAILED"), "{err}");
    assert!(flown.iter().any(|e| e["event"] == "mode" && e["mode"] == "RTL"), "abort action flown");
    assert!(mission_log(dir.path())[0]["reason"].as_str().unwrap().contains("(abort action: rtl)"));
}

#[test]
fn an_unanswered_command_is_resent_a_bounded_number_of_times() {
    let config = "command_timeout_s = 0.2\ncommand_retries = 3";
    let (out, flown, _dir) = fly_with_faults("px4", &["--ignore", "MAV_CMD_NAV_TAKEOFF"], config);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("no COMMAND_ACK for MAV_CMD_NAV_TAKEOFF after 4 tries"), "{err}");
    let ignored = flown.iter().filter(|e| e["event"] == "command_ignored").count();
    assert_eq!(ignored, 4, "one send and three resends");
}

#[test]
fn hostile_traffic_on_the_link_changes_nothing() {
    // Bad checksums, unknown message ids, and heartbeats, positions, acknowledgements and
    // emergencies from another system and from another component of the vehicle.
    let (out, flown, _dir) = fly_with_faults("ardupilot", &["--junk"], "system_id = 1");
    let m = summaries(&out);
    assert_eq!((m[0]["goes"].as_u64(), m[0]["returns"].as_u64()), (Some(9), Some(1)));
    assert_broke_off_flew_back_acted_and_went_on(&flown);
}

/// The same with `system_id = 0`, the default: no heartbeat that is not a multicopter's autopilot
/// (a ground station, a fixed wing, a camera, another component of the vehicle) is adopted.
#[test]
fn hostile_traffic_with_the_default_system_id_changes_nothing() {
    let (out, flown, _dir) = fly_with_faults("px4", &["--junk"], "");
    let m = summaries(&out);
    assert_eq!((m[0]["goes"].as_u64(), m[0]["returns"].as_u64()), (Some(9), Some(1)));
    assert_broke_off_flew_back_acted_and_went_on(&flown);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("\"system\":1,"), "the vehicle, system 1, was adopted: {err}");
}

/// Another vehicle's autopilot heard first: with no system pinned the agent does not guess; with
/// the vehicle's pinned it flies, and says the other one is ignored.
#[test]
fn a_second_autopilot_on_the_link_is_never_adopted_by_guess() {
    let (out, flown, _dir) = fly_with_faults("ardupilot", &["--second-autopilot"], "");
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("more than one autopilot on udpout:127.0.0.1:"), "{err}");
    assert!(err.contains("system 42 (ArduPilot), system 1 (ArduPilot); set mavlink.system_id"), "{err}");
    assert!(!flown.iter().any(|e| e["event"] == "arm"), "armed with a guessed vehicle");
    let (out, flown, _dir) = fly_with_faults("ardupilot", &["--second-autopilot"], "system_id = 1");
    let m = summaries(&out);
    assert_eq!(m[0]["returns"].as_u64(), Some(1));
    assert_broke_off_flew_back_acted_and_went_on(&flown);
    assert!(String::from_utf8_lossy(&out.stderr).contains("another autopilot on the link: ignored"));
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

#[test]
fn mission_start_from_another_system_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let mock = start_mock(dir.path(), "px4", &["--send-mission-start", "0.3", "--gcs-system-id", "200"]);
    let config = write_config(dir.path(), "start = \"mission-start\"\ngcs_system_id = 255");
    let log = dir.path().join("agent.log");
    let mut child = Command::new(AGENT)
        .args(agent_args(&mock, &config, &dir.path().join("state"), "stay"))
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(&log).unwrap())
        .spawn()
        .unwrap();
    let deadline = Instant::now() + Duration::from_secs(30);
    let ack = loop {
        if let Some(ack) = track(&mock).into_iter().find(|e| e["event"] == "mission_start_ack") {
            break ack;
        }
        assert!(Instant::now() < deadline, "the mission start was never answered");
        std::thread::sleep(Duration::from_millis(50));
    };
    assert_eq!(ack["result"], "MAV_RESULT_DENIED");
    // Still waiting, and nothing flown.
    std::thread::sleep(Duration::from_millis(500));
    assert!(child.try_wait().unwrap().is_none(), "the agent is still waiting for a valid start");
    let _ = child.kill();
    let _ = child.wait();
    assert!(!track(&mock).iter().any(|e| e["event"] == "arm"), "armed on a refused start");
    let err = std::fs::read_to_string(&log).unwrap();
    assert!(err.contains("mission start from an unknown system refused"), "{err}");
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
    std::fs::write(&config, text).unwrap();
    let state = dir.path().join("state");
    let started = Instant::now();
    let out = agent(&agent_args(&mock, &config, &state, "2bit"), Duration::from_secs(120));
    let m = summaries(&out);
    assert_eq!(m.len(), 1, "the mission went on to the end");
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
    let first_dir = dir.path().join("mock1");
    std::fs::create_dir_all(&first_dir).unwrap();
    let first = start_mock(&first_dir, "ardupilot", &[]);
    let m = summaries(&agent(&agent_args(&first, &config, &state, "2bit"), Duration::from_secs(60)));
    assert_eq!(m.len(), 1);
    let folder = common::plan_folder(&state).unwrap();
    let learned = std::fs::read(folder.join("2bit.state.json")).unwrap();
    drop(first);

    // Mission 2, killed with SIGKILL once the drone has reached a point.
    let second_dir = dir.path().join("mock2");
    std::fs::create_dir_all(&second_dir).unwrap();
    let second = start_mock(&second_dir, "ardupilot", &[]);
    let mut child = Command::new(AGENT)
        .args(agent_args(&second, &config, &state, "2bit"))
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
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
    let out = agent(&agent_args(&third, &config, &state, "2bit"), Duration::from_secs(60));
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

fn key_file(dir: &Path, name: &str, mode: u32) -> PathBuf {
    let path = dir.join(name);
    std::fs::write(&path, "a1".repeat(32)).unwrap();
    std::fs::set_permissions(&path, std::os::unix::fs::PermissionsExt::from_mode(mode)).unwrap();
    path
}

#[test]
fn mavlink_signing_flies_with_the_shared_key_and_hears_nothing_without_it() {
    let dir = tempfile::tempdir().unwrap();
    let key = key_file(dir.path(), "mavlink.key", 0o600);
    let key_line = format!("signing_key = \"{}\"\nconnect_timeout_s = 2", key.display());
    // Both sides signed: the mission flies.
    let (out, flown, _d) = fly_with_faults("px4", &["--signing-key", &key.display().to_string()], &key_line);
    let m = summaries(&out);
    assert_eq!((m[0]["goes"].as_u64(), m[0]["returns"].as_u64()), (Some(9), Some(1)));
    assert_broke_off_flew_back_acted_and_went_on(&flown);
    // The agent signed, the autopilot not: its unsigned heartbeats are dropped.
    let (out, flown, _d) = fly_with_faults("px4", &[], &key_line);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("no multicopter autopilot heartbeat"), "{err}");
    assert!(err.contains("unsigned frames arrived and were dropped: the autopilot does not sign"), "{err}");
    assert!(!flown.iter().any(|e| e["event"] == "command"), "the autopilot obeyed an unsigned peer");
    // The autopilot signs and the agent does not: said at once, not a silent wait.
    let (out, flown, _d) =
        fly_with_faults("px4", &["--signing-key", &key.display().to_string()], "connect_timeout_s = 5");
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("the autopilot signs its messages (MAVLink 2 signing) and mavlink.signing_key is not set"),
        "{err}"
    );
    assert!(!flown.iter().any(|e| e["event"] == "arm"));
    // Both sign, with different keys: the agent hears frames it cannot trust, and says why.
    let other = dir.path().join("other.key");
    std::fs::write(&other, "b2".repeat(32)).unwrap();
    std::fs::set_permissions(&other, std::os::unix::fs::PermissionsExt::from_mode(0o600)).unwrap();
    let other_line = format!("signing_key = \"{}\"\nconnect_timeout_s = 2", other.display());
    let (out, _, _d) = fly_with_faults("px4", &["--signing-key", &key.display().to_string()], &other_line);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("frames arrived signed with another key: check that mavlink.signing_key"), "{err}");
    // A key others can read is refused before anything is sent.
    let open = key_file(dir.path(), "open.key", 0o644);
    let line = format!("signing_key = \"{}\"", open.display());
    let (out, _, _d) = fly_with_faults("px4", &[], &line);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("mavlink.signing_key:") && err.contains("(mode 0644); run chmod 600"), "{err}");
}

#[test]
fn after_a_takeover_a_new_mission_start_is_refused_while_the_vehicle_is_armed() {
    let dir = tempfile::tempdir().unwrap();
    let faults = ["--send-mission-start", "0.3", "--mission-start-every", "1.0", "--mode-change", "40:POSCTL"];
    let mock = start_mock(dir.path(), "px4", &faults);
    let config = write_config(dir.path(), "start = \"mission-start\"");
    // The agent's log goes to a file: a pipe nobody reads would fill up and block it.
    let log = dir.path().join("agent.log");
    let mut child = Command::new(AGENT)
        .args(agent_args(&mock, &config, &dir.path().join("state"), "go"))
        .args(["--missions", "0"])
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(&log).unwrap())
        .spawn()
        .unwrap();
    let deadline = Instant::now() + Duration::from_secs(60);
    // The starts pressed while the vehicle is still armed after the takeover are refused.
    let refused_armed =
        || std::fs::read_to_string(&log).unwrap().contains("mission start refused: the vehicle is armed");
    while !refused_armed() && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(50));
    }
    let _ = child.kill();
    let _ = child.wait();
    let err = std::fs::read_to_string(&log).unwrap();
    assert!(refused_armed(), "no mission start refused while armed: {err}");
    let flown = track(&mock);
    assert!(
        flown.iter().any(|e| e["event"] == "mission_start_ack" && e["result"] == "MAV_RESULT_TEMPORARILY_REJECTED"),
        "the ground station heard no TEMPORARILY_REJECTED"
    );
    let arms = flown.iter().filter(|e| e["event"] == "arm").count();
    assert_eq!(arms, 1, "armed again after the takeover");
}

/// Starts the agent in the background, its log in a file (a pipe nobody reads would fill up).
fn spawn_agent(args: &[String], log: &Path) -> Child {
    Command::new(AGENT).args(args).stdout(Stdio::null()).stderr(std::fs::File::create(log).unwrap()).spawn().unwrap()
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

/// After `kill -9` mid-leg the vehicle hovers with nobody flying it. The next start sees the
/// interrupted mission, finds the vehicle armed in the agent's own mode, commands the abort action
/// (RTL), waits for it to land and disarm, and does not start a new mission by itself.
fn a_restart_after_a_kill_mid_flight_brings_the_abandoned_vehicle_home(flavour: &str, mode: &str) {
    let dir = tempfile::tempdir().unwrap();
    let mock = start_mock(dir.path(), flavour, &[]);
    let config = write_config(dir.path(), "");
    let state = dir.path().join("state");
    let mut first = spawn_agent(&agent_args(&mock, &config, &state, "go"), &dir.path().join("first.log"));
    wait_track(&mock, Duration::from_secs(60), "a leg flown", |t| {
        t.iter().filter(|e| e["event"] == "goto").count() >= 3
    });
    first.kill().unwrap();
    first.wait().unwrap();
    let killed_at = track(&mock).last().unwrap()["t"].as_f64().unwrap();
    let out = agent(&agent_args(&mock, &config, &state, "go"), Duration::from_secs(120));
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains(&format!("left the vehicle armed in {mode}")), "{err}");
    assert!(err.contains("abandoned; commanding rtl"), "{err}");
    assert!(err.contains("not starting a new mission by itself"), "{err}");
    let flown = track(&mock);
    let after: Vec<&Value> = flown.iter().filter(|e| e["t"].as_f64().unwrap() > killed_at).collect();
    assert!(after.iter().any(|e| e["event"] == "rtl"), "no RTL: {after:?}");
    assert!(after.iter().any(|e| e["event"] == "disarm"), "never disarmed");
    assert!(!after.iter().any(|e| e["event"] == "takeoff" || e["event"] == "arm"), "a new mission was started");
    let log = mission_log(dir.path());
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

/// A vehicle armed in a mode the agent did not set (a pilot's, after a takeover) is not taken:
/// the agent says why and flies nothing.
#[test]
fn a_vehicle_that_is_still_armed_is_never_taken_for_a_mission() {
    let dir = tempfile::tempdir().unwrap();
    let mock = start_mock(dir.path(), "px4", &["--mode-change", "40:POSCTL"]);
    let config = write_config(dir.path(), "");
    let state = dir.path().join("state");
    let first = agent(&agent_args(&mock, &config, &state, "go"), Duration::from_secs(60));
    assert!(String::from_utf8_lossy(&first.stderr).contains("flight mode changed to POSCTL"));
    let taken_over_at = track(&mock).last().unwrap()["t"].as_f64().unwrap();
    let out = agent(&agent_args(&mock, &config, &state, "go"), Duration::from_secs(60));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(err.contains("not starting mission 2: the vehicle is armed in POSCTL"), "{err}");
    let flown = track(&mock);
    assert!(
        !flown
            .iter()
            .any(|e| e["t"].as_f64().unwrap() > taken_over_at && (e["event"] == "takeoff" || e["event"] == "goto")),
        "the pilot's vehicle was taken"
    );
}

/// A pilot who takes over while the agent waits for processing (a stay): the agent notices at
/// once, kills processing, never runs the action, and sends nothing more.
fn a_takeover_during_a_stay_cancels_the_payload(flavour: &str, mode: &str) {
    let dir = tempfile::tempdir().unwrap();
    // r1c1 is reached about 22 simulated seconds after arming; processing there takes 50.
    let mock = start_mock(dir.path(), flavour, &["--mode-change", &format!("30:{mode}")]);
    let config = write_config(dir.path(), "");
    let process = dir.path().join("slow.sh");
    let finished = dir.path().join("finished");
    let acted = dir.path().join("acted");
    std::fs::write(&process, format!("#!/bin/sh\nsleep 2\ntouch {}\necho '{{\"event\": true}}'\n", finished.display()))
        .unwrap();
    std::fs::set_permissions(&process, std::os::unix::fs::PermissionsExt::from_mode(0o755)).unwrap();
    let text = std::fs::read_to_string(&config).unwrap();
    let text = text.replace(
        &text[text.find("process = ").unwrap()..].lines().next().unwrap().to_string(),
        &format!("process = \"{}\"", process.display()),
    );
    let text = text.replace("act = \"sleep 0.25; touch {out}/acted\"", &format!("act = \"touch {}\"", acted.display()));
    std::fs::write(&config, text).unwrap();
    let started = Instant::now();
    let out = agent(&agent_args(&mock, &config, &dir.path().join("state"), "stay"), Duration::from_secs(60));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(err.contains("control taken away"), "{err}");
    std::thread::sleep(Duration::from_millis(2500));
    assert!(!finished.exists(), "processing ran on after the takeover");
    assert!(!acted.exists(), "the action ran after the takeover");
    let flown = track(&mock);
    let changed =
        flown.iter().find(|e| e["event"] == "mode" && e["mode"] == mode).expect("mode changed")["t"].as_f64().unwrap();
    // Noticed within a heartbeat, not when processing would have ended (50 s later).
    let log = mission_log_of(dir.path(), "stay");
    assert!(log[0]["reason"].as_str().unwrap().contains("control taken away"), "{}", log[0]);
    let after = movement_after(&flown, changed + HEARD_WITHIN_S);
    assert!(after.is_empty(), "commanded after the takeover: {after:?}");
    assert!(started.elapsed() < Duration::from_secs(20));
}

#[test]
fn ardupilot_takeover_during_a_stay_cancels_the_payload() {
    a_takeover_during_a_stay_cancels_the_payload("ardupilot", "LOITER");
}

#[test]
fn px4_takeover_during_a_stay_cancels_the_payload() {
    a_takeover_during_a_stay_cancels_the_payload("px4", "POSCTL");
}

/// ArduCopter's GUIDED resets the speed to WPNAV_SPEED (10 m/s) when its first position target
/// arrives: the agent sets the cruise speed again then, and every leg flies at 4 m/s.
#[test]
fn ardupilot_flies_the_cruise_speed_not_wpnav_speed() {
    let (out, flown, _dir) = fly_with_faults("ardupilot", &[], "");
    summaries(&out);
    let fastest = flown.iter().filter_map(|e| e["speed"].as_f64()).fold(0.0, f64::max);
    assert!(fastest <= 4.05, "flew at {fastest} m/s, not the cruise speed 4");
    let resets = flown.iter().filter(|e| e["why"] == "guided waypoint sub-mode").count();
    assert_eq!(resets, 1, "the mock models ArduCopter's reset");
}

/// The take-off's ACK lost: the resend is answered FAILED (ArduCopter: already flying) or not at
/// all (PX4). The vehicle is climbing, so the first one was obeyed and the mission goes on.
fn a_lost_takeoff_ack_is_not_fatal(flavour: &str) {
    let (out, flown, _dir) = fly_with_faults(flavour, &["--lose-ack", "MAV_CMD_NAV_TAKEOFF"], "");
    let m = summaries(&out);
    assert_eq!(m[0]["returns"], 1);
    assert!(flown.iter().any(|e| e["event"] == "ack_lost"));
    let takeoffs =
        flown.iter().filter(|e| e["command"] == "MAV_CMD_NAV_TAKEOFF" || e["event"] == "command_unanswered").count();
    assert!(takeoffs >= 2, "the take-off was not resent");
    if flavour == "ardupilot" {
        // PX4 answers a take-off once hovering: only ArduCopter's FAILED needs explaining.
        assert!(String::from_utf8_lossy(&out.stderr).contains("it was obeyed"));
    }
}

#[test]
fn ardupilot_lost_takeoff_ack_is_not_fatal() {
    a_lost_takeoff_ack_is_not_fatal("ardupilot");
}

#[test]
fn px4_lost_takeoff_ack_is_not_fatal() {
    a_lost_takeoff_ack_is_not_fatal("px4");
}

/// PX4's Hold from a ground station is a reposition to where the vehicle is, in the AUTO.LOITER
/// the agent's own repositions use: only the autopilot's target shows it. The agent notices.
#[test]
fn px4_a_ground_station_hold_mid_leg_is_a_takeover() {
    let (out, flown, dir) = fly_with_faults("px4", &["--gcs-hold-at", "30"], "");
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("the vehicle was sent elsewhere by someone else"), "{err}");
    let held = flown.iter().find(|e| e["event"] == "gcs_hold").expect("held")["t"].as_f64().unwrap();
    let after = movement_after(&flown, held + HEARD_WITHIN_S);
    assert!(after.is_empty(), "commanded after the hold: {after:?}");
    assert!(mission_log(dir.path())[0]["reason"].as_str().unwrap().contains("sent elsewhere"));
}

/// A Hold pressed during PX4's take-off switches it to AUTO.LOITER below the altitude.
#[test]
fn px4_a_hold_during_the_take_off_is_a_takeover() {
    let (out, flown, _dir) = fly_with_faults("px4", &["--mode-change", "3:AUTO.LOITER"], "");
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("the take-off was put on hold by someone else"), "{err}");
    assert!(!flown.iter().any(|e| e["event"] == "goto" || e["event"] == "rtl"), "flew on after the hold");
}

/// A refusal is explained only by a message that belongs to it: not by ArduCopter's INFO
/// "Arming motors" that came just before.
#[test]
fn a_refusal_is_explained_only_by_its_own_message() {
    let (out, _, _dir) = fly_with_faults("ardupilot", &["--deny", "MAV_CMD_NAV_TAKEOFF:FAILED"], "");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("take off: MAV_CMD_NAV_TAKEOFF: MAV_RESULT_FAILED"), "{err}");
    assert!(!err.contains("(Arming motors)"), "{err}");
}

/// The mission time is the vehicle's own, from arming to disarm: not the wait for a fix, and not
/// the wall clock of a simulator run faster than real time.
#[test]
fn the_mission_time_is_the_vehicles_own_from_arming_to_disarm() {
    let (out, flown, _dir) = fly_with_faults("ardupilot", &["--ready-after", "60"], "");
    let m = summaries(&out);
    let armed = flown.iter().find(|e| e["event"] == "arm").unwrap()["t"].as_f64().unwrap();
    let disarmed = flown.iter().find(|e| e["event"] == "disarm").unwrap()["t"].as_f64().unwrap();
    let time = m[0]["mission_time_s"].as_f64().unwrap();
    // Telemetry at 20 Hz of simulated time, a heartbeat period for the disarm.
    assert!((time - (disarmed - armed)).abs() < 1.5, "mission time {time} s, the vehicle flew {} s", disarmed - armed);
    assert!(time > 100.0, "{time} s: wall time at the speed-up, or the wait for a fix");
}

/// The ground station sees the agent: mission start, each decision, each fly-back, the summary.
#[test]
fn the_ground_station_is_told_what_the_agent_does() {
    let (out, flown, _dir) = fly_with_faults("px4", &[], "");
    summaries(&out);
    let texts: Vec<&str> =
        flown.iter().filter(|e| e["event"] == "companion_text").map(|e| e["text"].as_str().unwrap()).collect();
    assert!(texts.contains(&"staygo: mission 1 start (go)"), "{texts:?}");
    assert!(texts.contains(&"staygo: r1c1 GO"), "{texts:?}");
    assert!(texts.contains(&"staygo: r2c2 event: flying back"), "{texts:?}");
    assert!(texts.iter().any(|t| t.starts_with("staygo: mission 1 done")), "{texts:?}");
    assert!(texts.iter().all(|t| t.len() <= 50));
}

/// Arming retried while pre-arm checks settle is said once, not three times a second.
#[test]
fn arming_retries_are_not_a_flood_of_log_lines() {
    // Refused for about 8 s, as ArduCopter refuses until its EKF uses GPS.
    let (out, _, _dir) = fly_with_faults("ardupilot", &["--deny", "MAV_CMD_COMPONENT_ARM_DISARM:FAILED:8"], "");
    summaries(&out);
    let err = String::from_utf8_lossy(&out.stderr);
    let said = err.lines().filter(|l| l.contains("arming refused")).count();
    assert!(said <= 2, "{said} lines: {err}");
}
