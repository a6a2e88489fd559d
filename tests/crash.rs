//! The learned state and the mission log never disagree, whatever instant the agent dies at.
//!
//! The real binary flies the 3×3 demo plan in the simulator and is killed with SIGKILL at every
//! write, rename and fsync of a mission's save path in turn (`STAYGO_CRASH_AT`, see
//! `staygo_agent::state::crash_point`), and at random instants. After each restart: every mission
//! learned from is in the log exactly once, numbers strictly increase, the state is exactly the
//! log's learned missions replayed into a fresh method, and the restart said what it found.

use std::os::unix::process::ExitStatusExt as _;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::Duration;

use serde_json::Value;

use staygo_agent::config::Config;
use staygo_agent::decision::{Geometry, Method};
use staygo_agent::plan;

mod common;

const BIN: &str = env!("CARGO_BIN_EXE_staygo-agent");

fn repo(path: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(path)
}

/// Runs the agent, killing it after a minute (every wait here is bounded).
fn run(args: &[&str], crash_at: Option<&str>) -> Output {
    let mut cmd = Command::new(BIN);
    cmd.args(args).env("RUST_LOG", "info");
    if let Some(step) = crash_at {
        cmd.env("STAYGO_CRASH_AT", step);
    }
    let out = common::run_bounded(&mut cmd, Duration::from_secs(60));
    if crash_at.is_none() {
        common::json_log_lines(&String::from_utf8_lossy(&out.stderr));
    }
    out
}

fn args<'a>(state: &'a str, method: &'a str, missions: &'a str, config: &'a str) -> Vec<&'a str> {
    let plan = Box::leak(repo("examples/demo3x3.json").display().to_string().into_boxed_str());
    vec![
        "--mission",
        plan,
        "--autopilot",
        "sim",
        "--method",
        method,
        "--missions",
        missions,
        "--state-dir",
        state,
        "--config",
        config,
        "--summary",
        "json",
        "--log-format",
        "json",
    ]
}

/// A configuration that keeps DQN's training short, on a vehicle slower than the flight model, so
/// that from mission 2 on the decisions use a calibration (and learning again must use the one the
/// mission was flown with).
fn config(dir: &Path) -> PathBuf {
    let path = dir.join("staygo.toml");
    std::fs::write(
        &path,
        "[methods.dqn]\ntimesteps = 400\nlearning_starts = 50\ntarget_update_interval = 100\n\
         [sim.vehicle]\narrival_hold_s = 3.0\n[sim.vehicle.flight]\ncruise_speed = 3.2\nacceleration = 1.5\n\
         [calibration]\nmin_samples = 1\n",
    )
    .unwrap();
    path
}

/// Checks state ≡ log under `state`, and returns the log's records.
fn assert_state_is_the_log(state: &Path, method: &str, config: &Path, context: &str) -> Vec<Value> {
    let folder = common::plan_folder(state).unwrap_or_else(|| panic!("{context}: no plan folder"));
    let log = std::fs::read_to_string(folder.join(format!("{method}.missions.jsonl"))).unwrap_or_default();
    assert!(log.is_empty() || log.ends_with('\n'), "{context}: the log ends in a record cut short");
    let records: Vec<Value> =
        log.lines().map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("{context}: {e}: {l}"))).collect();
    let numbers: Vec<u64> = records.iter().map(|r| r["mission"].as_u64().unwrap()).collect();
    assert!(numbers.windows(2).all(|w| w[0] < w[1]), "{context}: numbers do not strictly increase: {numbers:?}");
    let learned: Vec<u64> =
        records.iter().filter(|r| r["outcome"] == "learned").map(|r| r["mission"].as_u64().unwrap()).collect();
    for r in &records {
        assert_eq!(r["learned"], r["outcome"] == "learned", "{context}: {r}");
    }

    let plan = plan::load(&repo("examples/demo3x3.json")).unwrap();
    let route = plan.route(None).unwrap();
    let cfg = Config::load(config).unwrap();
    let method: Method = method.parse().unwrap();
    let mut replayed = method.build(Geometry::from_route(&route, cfg.flight), &cfg.methods).unwrap();
    let n = staygo_agent::agent::replay_log(replayed.as_mut(), &log, route.timing.proc_t).unwrap();
    assert_eq!(n as usize, learned.len());

    let state_file = folder.join(format!("{method}.state.json"));
    match std::fs::read_to_string(&state_file) {
        Ok(text) => {
            let saved: Value = serde_json::from_str(&text).unwrap();
            assert_eq!(saved["missions_completed"], learned.len() as u64, "{context}");
            assert_eq!(saved["last_mission"], learned.last().copied().unwrap_or(0), "{context}");
            assert!(saved["learner"] == replayed.save().unwrap(), "{context}: the state is not the log replayed");
        }
        Err(_) => assert!(learned.is_empty(), "{context}: missions {learned:?} logged as learned, no state"),
    }
    assert!(!folder.join(format!("{method}.in-flight.json")).exists(), "{context}: the note outlived the start");
    records
}

/// Each step of the save path, and what the next start must report after a kill right after it.
const STEPS: &[(&str, Option<&str>)] = &[
    ("note.tmp-create", None),
    ("note.tmp-write", None),
    ("note.tmp-fsync", None),
    ("note.rename", Some("without recording it")),
    ("note.dir-fsync", Some("without recording it")),
    // The calibration is saved before the mission is logged: what was measured was flown.
    ("calibration.tmp-create", Some("without recording it")),
    ("calibration.tmp-write", Some("without recording it")),
    ("calibration.tmp-fsync", Some("without recording it")),
    ("calibration.rename", Some("without recording it")),
    ("calibration.dir-fsync", Some("without recording it")),
    ("log.open", Some("without recording it")),
    ("log.write-half", Some("cut short")),
    ("log.write", Some("learned it again from its record")),
    ("log.fsync", Some("learned it again from its record")),
    ("state.tmp-create", Some("learned it again from its record")),
    ("state.tmp-write", Some("learned it again from its record")),
    ("state.tmp-fsync", Some("learned it again from its record")),
    ("state.rename", Some("nothing was lost")),
    ("state.dir-fsync", Some("nothing was lost")),
    ("note.remove", None),
    ("note.remove-dir-fsync", None),
];

fn kill_at_every_step(method: &str, hits: &[u32]) {
    for &(step, said) in STEPS {
        for &k in hits {
            let dir = tempfile::tempdir().unwrap();
            let cfg = config(dir.path());
            let (state, cfg_s) = (dir.path().join("state"), cfg.display().to_string());
            let state_s = state.display().to_string();
            let context = format!("{method}, killed after {step} #{k}");
            let killed = run(&args(&state_s, method, "3", &cfg_s), Some(&format!("{step}#{k}")));
            assert_eq!(
                killed.status.signal(),
                Some(9),
                "{context}: not killed: {}",
                String::from_utf8_lossy(&killed.stderr)
            );
            let flown_before: Vec<Value> =
                String::from_utf8_lossy(&killed.stdout).lines().map(|l| serde_json::from_str(l).unwrap()).collect();
            assert_eq!(flown_before.len() as u32, k - 1, "{context}: missions summarised before the kill");

            let restart = run(&args(&state_s, method, "2", &cfg_s), None);
            let err = String::from_utf8_lossy(&restart.stderr);
            assert!(restart.status.success(), "{context}: restart failed: {err}");
            match said {
                Some(text) => assert!(err.contains(text), "{context}: the restart did not say {text:?}: {err}"),
                None => {
                    for text in ["cut short", "without recording it", "learned it again", "nothing was lost"] {
                        assert!(!err.contains(text), "{context}: the restart said {text:?} for nothing: {err}");
                    }
                }
            }
            let records = assert_state_is_the_log(&state, method, &cfg, &context);
            // The restart's two missions are the last two records, learned, numbered after the rest.
            let summaries: Vec<u64> = String::from_utf8_lossy(&restart.stdout)
                .lines()
                .map(|l| serde_json::from_str::<Value>(l).unwrap()["mission"].as_u64().unwrap())
                .collect();
            let tail: Vec<u64> = records[records.len() - 2..].iter().map(|r| r["mission"].as_u64().unwrap()).collect();
            assert_eq!(summaries, tail, "{context}");
            let interrupted = records.iter().filter(|r| r["outcome"] == "interrupted").count();
            let expect_interrupted = usize::from(said.is_some_and(|s| s.contains("recording") || s.contains("cut")));
            assert_eq!(interrupted, expect_interrupted, "{context}: {records:?}");
        }
    }
}

#[test]
fn a_kill_at_any_step_of_the_save_path_loses_no_mission() {
    kill_at_every_step("perceptron", &[1, 2]);
}

/// The mission learned again from its record gives the RL agent exactly the state it would have
/// saved: its training is deterministic given its state and the outcomes.
#[test]
fn an_rl_agent_is_learned_again_bit_for_bit() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = config(dir.path());
    let (state, cfg_s) = (dir.path().join("state"), cfg.display().to_string());
    let state_s = state.display().to_string();
    let killed = run(&args(&state_s, "dqn", "3", &cfg_s), Some("state.tmp-write#3"));
    assert_eq!(killed.status.signal(), Some(9));
    let restart = run(&args(&state_s, "dqn", "1", &cfg_s), None);
    assert!(String::from_utf8_lossy(&restart.stderr).contains("learned it again from its record"));
    let records = assert_state_is_the_log(&state, "dqn", &cfg, "dqn");
    // Mission 3, the one learned again, was flown calibrated: its rewards weighed the slower retT.
    let scale = &records[2]["scale"];
    assert!(scale["ret"].as_f64().is_some_and(|k| k > 1.1), "mission 3 was not calibrated: {}", records[2]);
    assert!(!records[2]["legs"].as_array().unwrap().is_empty());
}

/// `kill -9` at random instants of a long run, as an operator's power cuts would come.
#[test]
fn kills_at_random_instants_never_lose_a_mission() {
    use rand::{RngExt, SeedableRng};
    let mut rng = rand::rngs::ChaCha8Rng::seed_from_u64(7);
    let dir = tempfile::tempdir().unwrap();
    let cfg = config(dir.path());
    let (state, cfg_s) = (dir.path().join("state"), cfg.display().to_string());
    let state_s = state.display().to_string();
    // Kills land anywhere from the start-up (reconciling, taking the lock) to deep in a run of
    // missions; how many missions a kill lets through depends on the machine, so the check below
    // asks only that each block of kills let some through, not how many.
    let mut before = 0;
    for round in 0..40 {
        let mut child = Command::new(BIN)
            .args(args(&state_s, "perceptron", "0", &cfg_s))
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        std::thread::sleep(Duration::from_micros(rng.random_range(2_000..150_000)));
        child.kill().unwrap();
        child.wait().unwrap();
        if round % 10 == 9 {
            // The check itself needs a clean start: it is what reconciles.
            let out = run(&args(&state_s, "perceptron", "1", &cfg_s), None);
            assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
            let records = assert_state_is_the_log(&state, "perceptron", &cfg, &format!("round {round}"));
            // One record is the check's own: the ten kills before it must have let more through.
            assert!(records.len() > before + 1, "round {round}: no mission recorded by ten kills ({records:?})");
            before = records.len();
        }
    }
}

/// A disk that fills up while a mission is recorded: the mission is not learned from, nothing is
/// left cut short, and the next start says what happened (not "killed"). A file-size limit stands
/// in for the full disk: the write fails the same way, with no privileges needed.
#[test]
fn a_full_disk_while_recording_is_reported_as_such() {
    use std::os::unix::process::CommandExt as _;
    let dir = tempfile::tempdir().unwrap();
    let cfg = config(dir.path());
    let (state, cfg_s) = (dir.path().join("state"), cfg.display().to_string());
    let state_s = state.display().to_string();
    assert!(run(&args(&state_s, "perceptron", "1", &cfg_s), None).status.success());
    let log = common::plan_folder(&state).unwrap().join("perceptron.missions.jsonl");
    let limit = std::fs::metadata(&log).unwrap().len() + 200;
    let mut full = Command::new(BIN);
    full.args(args(&state_s, "perceptron", "1", &cfg_s)).stdout(Stdio::piped()).stderr(Stdio::piped());
    // SAFETY: only async-signal-safe calls between fork and exec.
    unsafe {
        full.pre_exec(move || {
            let lim = libc::rlimit { rlim_cur: limit, rlim_max: limit };
            libc::setrlimit(libc::RLIMIT_FSIZE, &lim);
            libc::signal(libc::SIGXFSZ, libc::SIG_IGN);
            Ok(())
        });
    }
    let out = full.output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{err}");
    assert!(err.contains("mission 2 was flown but could not be recorded"), "{err}");
    assert!(err.contains("nothing was learned from it"), "{err}");
    assert_eq!(std::fs::metadata(&log).unwrap().len(), limit - 200, "a record cut short was left behind");

    let restart = run(&args(&state_s, "perceptron", "1", &cfg_s), None);
    let err = String::from_utf8_lossy(&restart.stderr);
    assert!(restart.status.success(), "{err}");
    assert!(err.contains("flown, but its record could not be written"), "{err}");
    let records = assert_state_is_the_log(&state, "perceptron", &cfg, "full disk");
    let outcomes: Vec<(u64, &str)> =
        records.iter().map(|r| (r["mission"].as_u64().unwrap(), r["outcome"].as_str().unwrap())).collect();
    assert_eq!(outcomes, [(1, "learned"), (2, "interrupted"), (3, "learned")]);
    assert!(records[1]["reason"].as_str().unwrap().contains("File too large"), "{}", records[1]);
}
