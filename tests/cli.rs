//! The `staygo-agent` binary end to end in the simulator: summaries on stdout, learning kept
//! across runs, one-line errors for bad input, a corrupt state file moved aside.

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

const BIN: &str = env!("CARGO_BIN_EXE_staygo-agent");

fn example(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("examples").join(name)
}

/// Runs the agent with `args`, killing it if it takes longer than a minute.
fn agent(args: &[&str]) -> Output {
    let out = common::run_bounded(Command::new(BIN).args(args).env("RUST_LOG", "info"), Duration::from_secs(60));
    if args.windows(2).any(|w| w == ["--log-format", "json"]) {
        common::json_log_lines(&String::from_utf8_lossy(&out.stderr));
    }
    out
}

fn stdout_json(out: &Output) -> Vec<serde_json::Value> {
    assert!(out.status.success(), "failed: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).expect("one JSON object per line"))
        .collect()
}

fn fly(plan: &Path, state: &Path, method: &str, missions: u32) -> Vec<serde_json::Value> {
    fly_with(plan, state, method, missions, &[])
}

/// [`fly`] with more flags.
fn fly_with(plan: &Path, state: &Path, method: &str, missions: u32, more: &[&str]) -> Vec<serde_json::Value> {
    let (plan, state, missions) = (plan.to_str().unwrap(), state.to_str().unwrap(), missions.to_string());
    let mut args = vec![
        "--mission",
        plan,
        "--autopilot",
        "sim",
        "--method",
        method,
        "--missions",
        &missions,
        "--state-dir",
        state,
        "--summary",
        "json",
        "--log-format",
        "json",
    ];
    args.extend_from_slice(more);
    stdout_json(&agent(&args))
}

#[test]
fn perceptron_keeps_learning_across_runs() {
    let dir = tempfile::tempdir().unwrap();
    let plan = example("grid9x9.json");
    let first = fly(&plan, dir.path(), "perceptron", 3);
    assert_eq!(first.len(), 3);
    for (k, m) in first.iter().enumerate() {
        assert_eq!(m["mission"], k as u64 + 1);
        assert_eq!(m["method"], "perceptron");
        assert_eq!(m["stays"].as_u64().unwrap() + m["goes"].as_u64().unwrap(), 81);
        assert!(m["mission_time_s"].as_f64().unwrap() > 1000.0);
        assert!(m["events"].is_u64() && m["returns"].is_u64());
    }
    // Mission 1 knows nothing and stays everywhere; with p = 0.3 < 0.43 it then learns to go.
    assert_eq!(first[0]["goes"], 0);
    assert!(first[2]["goes"].as_u64().unwrap() > 60, "{}", first[2]);

    let second = fly(&plan, dir.path(), "perceptron", 1);
    assert_eq!(second.len(), 1);
    assert_eq!(second[0]["mission"], 4);
    // Continuing from the saved state is the same as flying four missions straight.
    let straight_dir = tempfile::tempdir().unwrap();
    let straight = fly(&plan, straight_dir.path(), "perceptron", 4);
    let learned = |m: &serde_json::Value| {
        let mut m = m.clone();
        for resource in ["peak_rss_mb", "rss_mb", "cpu_s"] {
            m.as_object_mut().unwrap().remove(resource);
        }
        m
    };
    assert_eq!(learned(&second[0]), learned(&straight[3]));
    assert_ne!(second[0]["decisions"], first[0]["decisions"]);

    let log_dir = common::plan_folder(dir.path()).unwrap();
    let log = std::fs::read_to_string(log_dir.join("perceptron.missions.jsonl")).unwrap();
    let missions: Vec<u64> = log
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap()["mission"].as_u64().unwrap())
        .collect();
    assert_eq!(missions, [1, 2, 3, 4]);
}

#[test]
fn two_bit_learns_to_go_and_the_log_has_decisions_events_and_timings() {
    let dir = tempfile::tempdir().unwrap();
    let plan = example("demo3x3.json");
    let out = agent(&[
        "--mission",
        plan.to_str().unwrap(),
        "--method",
        "2bit",
        "--missions",
        "4",
        "--event-prob",
        "0",
        "--state-dir",
        dir.path().to_str().unwrap(),
        "--summary",
        "json",
    ]);
    let m = stdout_json(&out);
    let decisions: Vec<&str> = m.iter().map(|m| m["decisions"].as_str().unwrap()).collect();
    assert_eq!(decisions, ["SSSSSSSSS", "GGGGGGGGG", "GGGGGGGGG", "GGGGGGGGG"]);
    let log_dir = common::plan_folder(dir.path()).unwrap();
    let log = std::fs::read_to_string(log_dir.join("2bit.missions.jsonl")).unwrap();
    let first: serde_json::Value = serde_json::from_str(log.lines().next().unwrap()).unwrap();
    assert_eq!(first["points"].as_array().unwrap().len(), 9);
    assert_eq!(first["points"][0]["decision"], "stay");
    assert_eq!(first["points"][0]["event"], false);
    assert!(first["points"][0]["arrived_s"].as_f64().unwrap() > 0.0);
    assert_eq!(first["plan"], "demo3x3");
    let exact = first["mission_time_s"].as_f64().unwrap();
    assert!(exact > 0.0);
    // The summary line shows the time to the millisecond (no 36.74999999999999); the log, data,
    // keeps it exact.
    let shown = String::from_utf8_lossy(&out.stdout).lines().next().unwrap().to_string();
    let field = shown.split("\"mission_time_s\":").nth(1).unwrap().split([',', '}']).next().unwrap();
    assert!(field.split('.').nth(1).is_none_or(|d| d.len() <= 3), "{field}");
    assert!((field.parse::<f64>().unwrap() - exact).abs() <= 0.0005, "{field} against {exact}");
}

/// Writes `text` as a plan and returns the agent's stderr and whether it failed.
fn plan_error(dir: &Path, text: &str) -> String {
    let path = dir.join("bad.json");
    std::fs::write(&path, text).unwrap();
    let out = agent(&["--mission", path.to_str().unwrap(), "--state-dir", dir.join("s").to_str().unwrap()]);
    assert!(!out.status.success());
    assert!(out.stdout.is_empty());
    let err = String::from_utf8_lossy(&out.stderr).to_string();
    assert_eq!(err.trim_end().lines().count(), 1, "not one line: {err}");
    err
}

#[test]
fn invalid_plans_fail_with_one_line_naming_file_field_and_problem() {
    let dir = tempfile::tempdir().unwrap();
    let good = std::fs::read_to_string(example("demo3x3.json")).unwrap();
    let file = dir.path().join("bad.json").display().to_string();

    let lat = plan_error(dir.path(), &good.replacen("\"lat\": 39.366450359", "\"lat\": 123", 1));
    assert_eq!(lat.trim_end(), format!("error: {file}: points[0].lat: 123 is not a latitude (-90..=90)"));

    let value: serde_json::Value = serde_json::from_str(&good).unwrap();
    let mut no_points = value.clone();
    no_points.as_object_mut().unwrap().remove("points");
    let missing = plan_error(dir.path(), &no_points.to_string());
    assert!(missing.starts_with(&format!("error: {file}: missing field `points`")), "{missing}");

    let mut dup = value.clone();
    dup["points"][4]["id"] = "r1c1".into();
    let dup = plan_error(dir.path(), &dup.to_string());
    assert!(dup.contains(&format!("{file}: points[4].id: duplicate id \"r1c1\"")), "{dup}");

    let nothing = dir.path().join("absent.json");
    let out = agent(&["--mission", nothing.to_str().unwrap()]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("absent.json: cannot read"));
}

/// Under systemd, every log line starts with its syslog priority, which journald takes as the
/// entry's: `journalctl -p warning` shows the warnings. The simulator's line per point shows only
/// when asked for.
#[test]
fn under_journald_each_line_carries_its_priority() {
    let dir = tempfile::tempdir().unwrap();
    let plan = example("demo3x3.json");
    fly(&plan, dir.path(), "2bit", 1);
    let state_file = common::plan_folder(dir.path()).unwrap().join("2bit.state.json");
    std::fs::write(&state_file, "{").unwrap();
    let args = ["--mission", plan.to_str().unwrap(), "--method", "2bit", "--state-dir", dir.path().to_str().unwrap()];
    let run = |env: &[(&str, &str)]| {
        let mut cmd = Command::new(BIN);
        cmd.args(args).env_remove("RUST_LOG").env_remove("JOURNAL_STREAM").envs(env.iter().copied());
        String::from_utf8_lossy(&common::run_bounded(&mut cmd, Duration::from_secs(60)).stderr).to_string()
    };
    let err = run(&[("JOURNAL_STREAM", "8:12345")]);
    let lines: Vec<&str> = err.lines().collect();
    assert!(!lines.is_empty() && lines.iter().all(|l| l.starts_with("<4>") || l.starts_with("<6>")), "{err}");
    assert!(lines.iter().any(|l| l.starts_with("<4>") && l.contains("unusable learned state moved aside")), "{err}");
    assert!(lines.iter().any(|l| l.starts_with("<6>") && l.contains("mission starting")), "{err}");
    assert!(!err.contains("r1c1: "), "no line per point in the simulator: {err}");
    // Elsewhere no prefix; the points when asked for.
    let err = run(&[("RUST_LOG", "info,staygo::point=info")]);
    assert!(err.lines().all(|l| !l.starts_with('<')), "{err}");
    assert!(err.lines().any(|l| l.contains("staygo::point: r1c1: ")), "{err}");
}

#[test]
fn a_truncated_state_file_is_moved_aside_and_the_run_goes_on() {
    let dir = tempfile::tempdir().unwrap();
    let plan = example("demo3x3.json");
    fly(&plan, dir.path(), "2bit", 2);
    let state_dir = common::plan_folder(dir.path()).unwrap();
    let state_file = state_dir.join("2bit.state.json");
    let text = std::fs::read_to_string(&state_file).unwrap();
    std::fs::write(&state_file, &text[..text.len() / 3]).unwrap();

    let out = agent(&[
        "--mission",
        plan.to_str().unwrap(),
        "--method",
        "2bit",
        "--state-dir",
        dir.path().to_str().unwrap(),
        "--summary",
        "json",
    ]);
    let err = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(err.contains("unusable learned state moved aside"), "{err}");
    let m = stdout_json(&out);
    // What was learned is gone, but mission numbers go on from the log, so none repeats (nor do
    // the simulated events, drawn per mission number).
    assert_eq!(m[0]["mission"], 3, "numbering goes on");
    assert_eq!(m[0]["decisions"], "SSSSSSSSS", "a fresh 2bit stays everywhere");
    assert_eq!(std::fs::read_to_string(state_dir.join("2bit.state.json.corrupt-1")).unwrap(), text[..text.len() / 3]);
}

#[test]
fn bad_config_and_flags_fail_with_one_line() {
    let dir = tempfile::tempdir().unwrap();
    let config = dir.path().join("staygo.toml");
    std::fs::write(&config, "[flight]\ncruise_sped = 4.0\n").unwrap();
    let plan = example("demo3x3.json");
    let out = agent(&["--mission", plan.to_str().unwrap(), "--config", config.to_str().unwrap()]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(err.trim_end().lines().count(), 1, "{err}");
    assert!(err.contains("staygo.toml: line 2: flight.cruise_sped: unknown field `cruise_sped`"), "{err}");

    let out = agent(&["--mission", plan.to_str().unwrap(), "--method", "oracle"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--method: unknown method \"oracle\""));

    // A value the file set is blamed on the file and its key, even when a flag made it matter.
    std::fs::write(&config, "[flight]\ncruise_speed = 3.0\n").unwrap();
    let out =
        agent(&["--mission", plan.to_str().unwrap(), "--config", config.to_str().unwrap(), "--method", "bayes-slow"]);
    let err = one_line_error(&out);
    assert!(
        err.contains("staygo.toml: methods.go_slow.speeds: 3 m/s must be at least 0.01 and below the cruise speed 3"),
        "{err}"
    );

    // A missing file: its name and the system's reason, once.
    let out = agent(&["--mission", dir.path().join("nowhere.json").to_str().unwrap()]);
    let err = one_line_error(&out);
    assert!(err.contains("nowhere.json: cannot read: "), "{err}");
    assert_eq!(err.matches("os error").count(), 1, "{err}");
}

/// The one line a failed run printed on stderr.
fn one_line_error(out: &Output) -> String {
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr).trim_end().to_string();
    assert_eq!(err.lines().count(), 1, "{err}");
    err
}

#[test]
fn the_daemon_refuses_what_it_cannot_fly_before_looking_for_an_autopilot() {
    let plan = example("demo3x3.json");
    let plan = plan.to_str().unwrap();
    let out = agent(&["--mission", plan, "--autopilot", "mavlink", "--method", "knowledgeable"]);
    let err = one_line_error(&out);
    assert!(err.contains("--method knowledgeable: only the simulator knows the true event probabilities"), "{err}");
    let out = agent(&["--mission", plan, "--autopilot", "mavlink", "--method", "2bit"]);
    let err = one_line_error(&out);
    assert!(err.contains("payload.process: a processing command is required with --autopilot mavlink"), "{err}");
}

#[test]
fn an_event_trace_is_replayed_and_knowledgeable_needs_probabilities() {
    let dir = tempfile::tempdir().unwrap();
    let plan = example("demo3x3.json");
    let trace = dir.path().join("events.csv");
    let header = "mission,r1c1,r1c2,r1c3,r2c3,r2c2,r2c1,r3c1,r3c2,r3c3\n";
    std::fs::write(&trace, format!("{header}1,1,1,1,1,1,1,1,1,1\n2,0,0,0,0,0,0,0,0,0\n")).unwrap();
    let args = |method: &'static str| {
        vec![
            "--mission".to_string(),
            plan.display().to_string(),
            "--events".into(),
            trace.display().to_string(),
            "--method".into(),
            method.into(),
            "--missions".into(),
            "2".into(),
            "--summary".into(),
            "json".into(),
            "--state-dir".into(),
            dir.path().join(method).display().to_string(),
        ]
    };
    let go: Vec<String> = args("go");
    let m = stdout_json(&agent(&go.iter().map(String::as_str).collect::<Vec<_>>()));
    assert_eq!((m[0]["events"].as_u64(), m[0]["returns"].as_u64()), (Some(9), Some(9)));
    assert_eq!(m[1]["events"], 0);

    let k = args("knowledgeable");
    let out = agent(&k.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("needs the true event probabilities"));

    // The next run flies mission 3 (missions count across runs), which has no row: a clear error.
    std::fs::write(&trace, format!("{header}1,1,0,0,0,0,0,0,0,0\n")).unwrap();
    let out = agent(&go.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("events.csv: events for missions 1 to 1, but this run flies missions 3 to 4"), "{err}");
    assert!(!err.contains("mission starting"), "refused before flying anything: {err}");
}

#[test]
fn the_example_probability_map_and_trace_fit_the_demo_plan() {
    let dir = tempfile::tempdir().unwrap();
    let plan = example("demo3x3.json");
    let fly_demo = |flag: &str, file: &str, state: &str| {
        let file = example(file);
        fly_with(&plan, &dir.path().join(state), "2bit", 5, &[flag, file.to_str().unwrap()])
    };
    assert_eq!(fly_demo("--prob-map", "gradient3x3.json", "p").len(), 5);
    let events: Vec<u64> =
        fly_demo("--events", "demo3x3-events.csv", "e").iter().map(|m| m["events"].as_u64().unwrap()).collect();
    assert_eq!(events, [4, 4, 3, 4, 3], "the trace's rows");
}

/// A flag the chosen vehicle would ignore is refused with one line, and nothing is flown or written
/// (issue 26, item 10: the simulator flew, rc 0, and wrote into the state directory). `--connect`
/// alone means `--autopilot mavlink`.
#[test]
fn flags_the_vehicle_would_ignore_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let plan = example("demo3x3.json");
    let (plan, state) = (plan.to_str().unwrap(), dir.path().join("state"));
    let state = state.to_str().unwrap();
    for (flags, flag) in [
        (vec!["--start", "mission-start"], "--start"),
        (vec!["--abort-action", "land"], "--abort-action"),
        (vec!["--tlog"], "--tlog"),
        (vec!["--autopilot", "sim", "--connect", "udpin:127.0.0.1:14550"], "--connect"),
    ] {
        let mut args = vec!["--mission", plan, "--state-dir", state];
        args.extend(flags);
        let err = one_line_error(&agent(&args));
        assert!(err.contains(&format!("{flag}: applies to --autopilot mavlink only")), "{err}");
    }
    for (flags, flag) in [
        (vec!["--event-prob", "0.3"], "--event-prob"),
        (vec!["--seed", "4"], "--seed"),
        (vec!["--events", "x.csv"], "--events"),
    ] {
        let mut args = vec!["--mission", plan, "--state-dir", state, "--autopilot", "mavlink"];
        args.extend(flags);
        let err = one_line_error(&agent(&args));
        assert!(err.contains(&format!("{flag}: simulates events, for --autopilot sim only")), "{err}");
    }
    assert!(!dir.path().join("state").exists(), "nothing was written");
    // --connect alone is a real autopilot: refused here for want of a processing command, not flown
    // in the simulator.
    let err = one_line_error(&agent(&["--mission", plan, "--state-dir", state, "--connect", "udpin:127.0.0.1:0"]));
    assert!(err.contains("payload.process: a processing command is required with --autopilot mavlink"), "{err}");
}

#[test]
fn plan_import_and_validate() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("imported.json");
    for source in ["qgc/demo.plan", "qgc/demo.waypoints"] {
        let r =
            agent(&["plan", "import", example(source).to_str().unwrap(), "--out", out.to_str().unwrap(), "--force"]);
        assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
        let plan: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
        assert_eq!(plan["points"].as_array().unwrap().len(), 4);
        assert_eq!(plan["home"]["alt"], 85.0);
        let v = agent(&["plan", "validate", out.to_str().unwrap()]);
        assert!(v.status.success());
        let line = String::from_utf8_lossy(&v.stdout);
        assert!(line.contains(": ok: plan \"demo\", 4 points"), "{line}");
    }
    // An existing plan is not replaced without --force.
    let again = agent(&["plan", "import", example("qgc/demo.plan").to_str().unwrap(), "--out", out.to_str().unwrap()]);
    assert!(!again.status.success());
    assert!(
        String::from_utf8_lossy(&again.stderr).contains("imported.json: already exists; give --force to replace it")
    );
    // A planner's file given where a plan is expected points to the import.
    for source in ["qgc/demo.plan", "qgc/demo.waypoints"] {
        let v = agent(&["plan", "validate", example(source).to_str().unwrap()]);
        let err = one_line_error(&v);
        assert!(err.contains("not a staygo plan: convert it with `staygo-agent plan import"), "{err}");
    }
    let bad = dir.path().join("bad.waypoints");
    std::fs::write(&bad, "QGC WPL 110\n0\t1\t0\t16\t0\t0\t0\t0\t39.366\t22.928\t85\t1\n1\t0\t3\t16\t0\t0\n").unwrap();
    let r = agent(&["plan", "import", bad.to_str().unwrap()]);
    assert!(!r.status.success());
    let err = String::from_utf8_lossy(&r.stderr);
    assert_eq!(err.trim_end().lines().count(), 1, "{err}");
    assert!(err.contains("bad.waypoints: line 3:"), "{err}");
    let v = agent(&["plan", "validate", example("demo3x3.json").to_str().unwrap()]);
    assert!(String::from_utf8_lossy(&v.stdout).contains("9 points"));
}

/// `plan validate` says how many flights the plan takes, staying everywhere, with the battery of
/// `[battery]` or the drain the vehicle measured (docs/battery.md).
#[test]
fn plan_validate_says_how_many_flights_the_battery_needs() {
    let dir = tempfile::tempdir().unwrap();
    let grid = example("grid9x9.json");
    let validate = |extra: &[&str]| {
        let mut args = vec!["plan", "validate", grid.to_str().unwrap()];
        args.extend_from_slice(extra);
        let out = agent(&args);
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        String::from_utf8_lossy(&out.stdout).trim_end().to_string()
    };
    let config = |endurance: f64| {
        let path = dir.path().join(format!("battery-{endurance}.toml"));
        std::fs::write(&path, format!("[battery]\nendurance_s = {endurance}\n")).unwrap();
        path.display().to_string()
    };
    // The flights, as "first–last" point ids, must cover the route in order.
    let flights_of = |line: &str| -> Vec<String> {
        let list = line.rsplit_once("reserve: ").unwrap_or_else(|| panic!("{line}")).1;
        list.split(';').next().unwrap().split(", ").map(str::to_string).collect()
    };
    // The default battery, 1200 s of flight with a 25 % reserve: the survey, 2 207 s staying
    // everywhere, takes at least 2 207 / 900 ≈ 2.5 flights.
    let line = validate(&[]);
    assert!(
        line.contains("staying everywhere on a 1200 s battery (from endurance_s 1200 s) with a 25 % reserve"),
        "{line}"
    );
    let flights = flights_of(&line);
    assert!((3..=5).contains(&flights.len()), "{line}");
    // And what it costs the companion computer.
    assert!(
        line.contains("; costs 0.01 MB of mission log a mission, and the perceptron 0.0 MB for 18.8 neighbours"),
        "{line}"
    );
    assert!(flights[0].starts_with("r1c1–") && flights.last().unwrap().ends_with("–r9c9"), "{line}");
    let one = validate(&["--config", &config(7200.0)]);
    assert!(one.contains("; 1 flight staying everywhere on a 7200 s battery"), "{one}");
    let none = validate(&["--config", &config(60.0)]);
    assert!(
        none.contains("a full battery (60 s of flight, from endurance_s 60 s) cannot fly a point and back"),
        "{none}"
    );
    // A vehicle that measured 0.1 %/s (a 1000 s battery) needs more flights than the prior says.
    let state = dir.path().join("state");
    std::fs::create_dir_all(&state).unwrap();
    std::fs::write(
        state.join("vehicle-sim.calibration.json"),
        r#"{"schema": 1, "flights": 1, "legs": [], "fly_backs": [], "drains": [0.1]}"#,
    )
    .unwrap();
    let measured = validate(&["--state-dir", state.to_str().unwrap()]);
    assert!(
        measured.contains("on a 1000 s battery (from the drain of vehicle sim measured over 1 flight)"),
        "{measured}"
    );
    assert!(flights_of(&measured).len() > flights.len(), "{measured}");
}

#[test]
fn bench_train_reports_median_and_max_per_mission() {
    let out = agent(&["bench", "train", "--method", "2bit", "--missions", "3"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let line = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(line.starts_with("2bit: re-training per mission median "), "{line}");
    assert!(line.contains("over 3 missions") && line.contains("(81 points, one core)"), "{line}");
    // The learned state's digest: 16 hex digits, the same on every run of a deterministic method.
    let (figures, digest) = line.trim_end().split_once("; state digest ").expect("a state digest");
    assert!(digest.len() == 16 && digest.chars().all(|c| c.is_ascii_hexdigit()), "{line}");
    let again = agent(&["bench", "train", "--method", "2bit", "--missions", "3"]);
    assert!(String::from_utf8_lossy(&again.stdout).trim_end().ends_with(digest));
    let seconds: Vec<f64> = figures.split_whitespace().filter_map(|w| w.parse::<f64>().ok()).collect();
    // median, max (s), missions, decide() median, max (µs)
    assert_eq!(seconds.len(), 5, "{line}");
    assert_eq!(seconds[2], 3.0);
    assert!(seconds[0] <= seconds[1] && seconds[3] <= seconds[4], "{line}");
    let bad = agent(&["bench", "train", "--method", "oracle"]);
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("unknown method \"oracle\""));
}

#[test]
fn sweep_go_slow_finds_the_window_and_a_fast_sluggish_drone_goes_slowly() {
    let out = agent(&["sweep", "go-slow", "--p-step", "0.001"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(text.contains("| 0.4300 | 10.0000 | 9.9760 | 3.5 m/s: 9.9652 | go at 3.5 m/s | 0.0108 |"), "{text}");
    assert!(text.trim_end().ends_with(
        "A slow go is the cheapest for p in [0.4260, 0.4310]; at most 0.0133 s saved per point (p = 0.4310, 0.133 % of the two-way cost)."
    ));
    let config = example("fast-sluggish.toml");
    let config = config.to_str().unwrap();
    let out = agent(&["sweep", "go-slow", "--config", config, "--leg", "100", "--p-step", "0.05"]);
    let text = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(text.contains("| 0.2500 | 10.0000 | 10.0000 | 6 m/s: 8.9497 | go at 6 m/s | 1.0503 |"), "{text}");
    let bad = agent(&["sweep", "go-slow", "--leg=-1"]);
    assert!(!bad.status.success());
    assert_eq!(String::from_utf8_lossy(&bad.stderr).trim(), "error: --leg: -1 must be a positive number of metres");

    // With p = 0.25 everywhere, right at this drone's stay/go threshold, the three-way reference
    // goes slowly at every point of the 100 m grid and is faster than the two-way one.
    let dir = tempfile::tempdir().unwrap();
    let plan = example("grid9x9-100m.json");
    let run = |method: &str| {
        let out = agent(&[
            "--mission",
            plan.to_str().unwrap(),
            "--config",
            config,
            "--method",
            method,
            "--event-prob",
            "0.25",
            "--state-dir",
            dir.path().to_str().unwrap(),
            "--summary",
            "json",
        ]);
        stdout_json(&out).remove(0)
    };
    let (three, two) = (run("knowledgeable-slow"), run("knowledgeable"));
    assert_eq!(three["slow_goes"], 81, "{three}");
    assert_eq!(two["slow_goes"], 0, "{two}");
    assert!(three["decisions"].as_str().unwrap().chars().all(|c| c == 'g'));
}

#[test]
fn the_summary_reports_the_process_memory_and_cpu() {
    let dir = tempfile::tempdir().unwrap();
    let m = fly(&example("demo3x3.json"), &dir.path().join("state"), "perceptron", 2);
    for s in &m {
        let (peak, now, cpu) = (s["peak_rss_mb"].as_f64(), s["rss_mb"].as_f64(), s["cpu_s"].as_f64());
        if cfg!(target_os = "linux") {
            let (peak, now, cpu) = (peak.unwrap(), now.unwrap(), cpu.unwrap());
            // docs/results.md#memory-and-cpu's budget for the daemon is 20 MB resident.
            assert!(peak > 1.0 && peak < 20.0 && now > 0.0 && now <= peak + 0.5 && cpu >= 0.0, "{s}");
        }
    }
}

/// What is not a regular file is refused at once with one line, not read until memory runs out
/// (`/dev/zero`) or waited on forever (a FIFO nobody writes).
#[test]
fn devices_and_fifos_are_refused_as_input_files() {
    let dir = tempfile::tempdir().unwrap();
    let fifo = dir.path().join("plan.fifo");
    assert!(Command::new("mkfifo").arg(&fifo).status().unwrap().success());
    let plan = example("demo3x3.json");
    let cases: [(Vec<&str>, &str); 5] = [
        (vec!["--mission", "/dev/zero"], "error: /dev/zero: cannot read: a character device, not a regular file"),
        (vec!["--mission", fifo.to_str().unwrap()], "a named pipe (FIFO), not a regular file"),
        (
            vec!["--mission", plan.to_str().unwrap(), "--config", "/dev/zero"],
            "/dev/zero: cannot read: a character device",
        ),
        (vec!["--mission", plan.to_str().unwrap(), "--prob-map", fifo.to_str().unwrap()], "a named pipe (FIFO)"),
        (
            vec!["--mission", plan.to_str().unwrap(), "--events", dir.path().to_str().unwrap()],
            "a directory, not a regular file",
        ),
    ];
    for (args, expected) in cases {
        let mut args = args;
        let state = dir.path().join("state");
        args.extend(["--state-dir", state.to_str().unwrap()]);
        let err = one_line_error(&agent(&args));
        assert!(err.contains(expected), "{args:?}: {err}");
    }
    let out = agent(&["plan", "import", "/dev/zero"]);
    assert!(one_line_error(&out).contains("a character device, not a regular file"));
}

/// A second agent on a state directory in use exits at once with one line naming the directory
/// and the holder's PID; the first goes on undisturbed.
#[test]
fn one_agent_per_state_directory() {
    let dir = tempfile::tempdir().unwrap();
    let state = dir.path().join("state");
    let plan = example("grid9x9.json");
    let args = [
        "--mission",
        plan.to_str().unwrap(),
        "--method",
        "perceptron",
        "--missions",
        "0",
        "--state-dir",
        state.to_str().unwrap(),
    ];
    let mut first = Command::new(BIN).args(args).stdout(Stdio::null()).stderr(Stdio::null()).spawn().unwrap();
    let deadline = Instant::now() + Duration::from_secs(30);
    while common::plan_folder(&state).is_none_or(|f| !f.join("perceptron.missions.jsonl").exists()) {
        assert!(Instant::now() < deadline, "the first agent never flew");
        std::thread::sleep(Duration::from_millis(10));
    }
    let second = agent(&args);
    let err = one_line_error(&second);
    assert_eq!(
        err,
        format!(
            "error: {}: in use by another staygo-agent (PID {}): one agent per state directory (stop it, or give this one another --state-dir)",
            state.display(),
            first.id()
        )
    );
    assert!(first.try_wait().unwrap().is_none(), "the first agent was disturbed");
    first.kill().unwrap();
    first.wait().unwrap();
    // Killed with SIGKILL, it holds nothing: the kernel released the lock.
    let third = agent(&[&args[..5], &["1"], &args[6..]].concat());
    assert!(third.status.success(), "{}", String::from_utf8_lossy(&third.stderr));
}

/// Text logs carry no colour codes when stderr is a file or a pipe (journald, `2> log`).
#[test]
fn text_logs_have_no_colour_codes_off_a_terminal() {
    let dir = tempfile::tempdir().unwrap();
    let plan = example("demo3x3.json");
    let out = agent(&["--mission", plan.to_str().unwrap(), "--state-dir", dir.path().to_str().unwrap()]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("mission complete"), "{err}");
    assert!(!err.contains('\u{1b}'), "colour codes in a piped log: {err:?}");
}

/// No log event names a field `message`: it would collide with the event's own message in JSON.
#[test]
fn no_log_event_has_a_field_named_message() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut files = vec![src];
    let mut offenders = Vec::new();
    while let Some(path) = files.pop() {
        if path.is_dir() {
            files.extend(std::fs::read_dir(&path).unwrap().map(|e| e.unwrap().path()));
            continue;
        }
        let text = std::fs::read_to_string(&path).unwrap();
        for (at, _) in text.match_indices("tracing::") {
            let call = &text[at..];
            let end = call.find(");").unwrap_or(call.len());
            let call = &call[..end];
            let fields = call.split(['(', ',']).map(str::trim);
            if fields.clone().any(|f| f.starts_with("message =") || f.starts_with("message=")) {
                offenders.push(format!("{}: {}", path.display(), call.lines().next().unwrap_or("")));
            }
        }
    }
    assert!(offenders.is_empty(), "{offenders:#?}");
}

/// The shared runner reads a child's output while it runs: more than a pipe holds cannot block it.
#[test]
fn the_bounded_runner_takes_more_output_than_a_pipe_holds() {
    let out = common::run_bounded(
        Command::new("sh").args(["-c", "head -c 300000 /dev/zero; head -c 300000 /dev/zero >&2"]),
        Duration::from_secs(30),
    );
    assert_eq!((out.stdout.len(), out.stderr.len()), (300_000, 300_000));
}

/// `--version` names the commit the binary was built from, for an operator's problem report.
#[test]
fn the_version_names_the_commit() {
    let out = agent(&["--version"]);
    let line = String::from_utf8_lossy(&out.stdout);
    let inside = line.trim().strip_prefix(concat!("staygo-agent ", env!("CARGO_PKG_VERSION"), " (")).expect(&line);
    let commit = inside.strip_suffix(')').expect(&line);
    assert!(commit == "unknown" || (commit.len() == 12 && commit.chars().all(|c| c.is_ascii_hexdigit())), "{line}");
}

/// `report` against a log whose numbers are known by hand: three missions staying everywhere
/// over the example event trace, flown by the simulator (whose vehicle is the model, so staying
/// everywhere saved nothing), then mission 2's flown time edited to 100 s under staying.
#[test]
fn report_says_what_was_learned_and_what_it_saved() {
    let dir = tempfile::tempdir().unwrap();
    let state = dir.path().join("state");
    let plan = example("demo3x3.json");
    let trace = example("demo3x3-events.csv");
    let flown = fly_with(&plan, &state, "stay", 3, &["--events", trace.to_str().unwrap()]);
    assert_eq!(flown.len(), 3);
    let (plan_s, state_s) = (plan.to_str().unwrap(), state.to_str().unwrap());
    let report = |more: &[&str]| {
        let mut args = vec!["report", "--mission", plan_s, "--state-dir", state_s, "--method", "stay"];
        args.extend_from_slice(more);
        agent(&args)
    };
    let json = |out: &Output| -> serde_json::Value {
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        serde_json::from_slice(&out.stdout).unwrap()
    };
    let r = json(&report(&["--json"]));
    // The trace's first three rows, by hand: events per point, and per mission.
    let events_per_point = [0, 1, 1, 1, 0, 0, 2, 3, 3];
    let points = r["points"].as_array().unwrap();
    assert_eq!(points.len(), 9);
    for (p, events) in points.iter().zip(events_per_point) {
        assert_eq!((p["events"].as_u64(), p["of"].as_u64()), (Some(events), Some(3)), "{p}");
        assert_eq!((p["would"].as_str(), p["last"].as_str()), (Some("stay"), Some("stay")), "{p}");
    }
    let missions = r["missions"].as_array().unwrap();
    let per_mission: Vec<(u64, u64, u64)> = missions
        .iter()
        .map(|m| (m["events"].as_u64().unwrap(), m["stays"].as_u64().unwrap(), m["goes"].as_u64().unwrap()))
        .collect();
    assert_eq!(per_mission, [(4, 9, 0), (4, 9, 0), (3, 9, 0)]);
    for m in missions {
        assert!(m["saved_s"].as_f64().unwrap().abs() < 1e-9, "the simulator flies the model: {m}");
    }
    // Mission 3 found one event fewer: one action (actT = 10 s) less to stay for.
    let staying: Vec<f64> = missions.iter().map(|m| m["staying_s"].as_f64().unwrap()).collect();
    assert!((staying[0] - staying[2] - 10.0).abs() < 1e-9, "{staying:?}");

    // Mission 2 flown 100 s faster than staying everywhere would take.
    let folder = common::plan_folder(&state).unwrap();
    let log_path = folder.join("stay.missions.jsonl");
    let edited: Vec<String> = std::fs::read_to_string(&log_path)
        .unwrap()
        .lines()
        .map(|line| {
            let mut record: serde_json::Value = serde_json::from_str(line).unwrap();
            if record["mission"] == 2 {
                record["mission_time_s"] = serde_json::json!(staying[1] - 100.0);
            }
            record.to_string()
        })
        .collect();
    std::fs::write(&log_path, edited.join("\n") + "\n").unwrap();
    let geojson = dir.path().join("learned.geojson");
    let r = json(&report(&["--json", "--geojson", geojson.to_str().unwrap()]));
    assert!((r["missions"][1]["saved_s"].as_f64().unwrap() - 100.0).abs() < 1e-9, "{}", r["missions"][1]);
    assert!((r["saved_s"].as_f64().unwrap() - 100.0).abs() < 1e-9);

    // GeoJSON (RFC 7946): a FeatureCollection of home, the path and the nine points, [lon, lat].
    let g: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&geojson).unwrap()).unwrap();
    assert_eq!(g["type"], "FeatureCollection");
    let features = g["features"].as_array().unwrap();
    assert_eq!(features.len(), 11);
    for f in features {
        assert_eq!(f["type"], "Feature");
        assert!(f["properties"].is_object() && f["geometry"]["type"].is_string(), "{f}");
    }
    assert_eq!(features[0]["geometry"]["coordinates"], serde_json::json!([22.928, 39.366]));
    let path = features[1]["geometry"]["coordinates"].as_array().unwrap();
    assert_eq!((path.len(), &path[0], &path[10]), (11, &path[10], &serde_json::json!([22.928, 39.366])));
    let first = &features[2];
    assert_eq!(first["properties"]["id"], "r1c1");
    assert_eq!(first["geometry"]["coordinates"][0].as_f64(), Some(22.928));
    assert_eq!(first["geometry"]["coordinates"][1].as_f64(), Some(39.366450359));

    // The text: one summary line, the points, the missions, rounded.
    let out = report(&[]);
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        text.starts_with(
            "plan \"demo3x3\", method stay: 3 missions logged, 3 learned from; saved 1 min 40 s over 3 missions"
        ),
        "{text}"
    );
    assert!(text.lines().any(|l| l.starts_with("r3c3 ") && l.contains("3/3")), "{text}");
    // A plan never flown here is named in one line.
    let other = example("grid9x9.json");
    let out = agent(&["report", "--mission", other.to_str().unwrap(), "--state-dir", state_s]);
    let err = one_line_error(&out);
    assert!(err.contains("no state for plan") && err.contains("never flown with this state directory"), "{err}");
}

/// The plan may come from the config (`agent.mission`): a service's unit then names no plan; with
/// neither, one line says what is missing.
#[test]
fn the_plan_may_come_from_the_config() {
    let dir = tempfile::tempdir().unwrap();
    let config = dir.path().join("staygo.toml");
    let plan = example("demo3x3.json");
    std::fs::write(&config, format!("[agent]\nmission = {:?}\n", plan.display().to_string())).unwrap();
    let state = dir.path().join("state");
    let (config_s, state_s) = (config.to_str().unwrap(), state.to_str().unwrap());
    let flown = stdout_json(&agent(&["--config", config_s, "--state-dir", state_s, "--summary", "json"]));
    assert_eq!((flown.len(), flown[0]["decisions"].as_str().map(str::len)), (1, Some(9)));
    let err = one_line_error(&agent(&["--state-dir", state_s]));
    assert_eq!(err, "error: --mission PLAN is required (or agent.mission in the --config file)");
    let err = one_line_error(&agent(&["--mission", "autopilot", "--state-dir", state_s]));
    assert!(
        err.contains("--mission autopilot: reads the mission from the autopilot, for --autopilot mavlink only"),
        "{err}"
    );
}

/// `report --mission autopilot` finds the plan last read from an autopilot by its folder's copy
/// (`autopilot-<fingerprint>/plan.json`); here a plan named as the daemon names such a mission.
#[test]
fn report_finds_the_mission_read_from_an_autopilot_in_the_state() {
    let dir = tempfile::tempdir().unwrap();
    let mut plan: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(example("demo3x3.json")).unwrap()).unwrap();
    plan["name"] = "autopilot".into();
    let file = dir.path().join("read.json");
    std::fs::write(&file, plan.to_string()).unwrap();
    let state = dir.path().join("state");
    fly(&file, &state, "2bit", 2);
    let kept = common::plan_folder(&state).unwrap();
    assert!(kept.file_name().unwrap().to_str().unwrap().starts_with("autopilot-"), "{}", kept.display());
    assert!(kept.join("plan.json").is_file());
    let out = agent(&[
        "report",
        "--mission",
        "autopilot",
        "--state-dir",
        state.to_str().unwrap(),
        "--method",
        "2bit",
        "--json",
    ]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let r: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!((r["plan"].as_str(), r["missions"].as_array().map(Vec::len)), (Some("autopilot"), Some(2)));
    // Another method never flew it: said in one line.
    let out = agent(&["report", "--mission", "autopilot", "--state-dir", state.to_str().unwrap(), "--method", "bayes"]);
    let err = one_line_error(&out);
    assert!(err.contains("no mission read from an autopilot was flown here with bayes"), "{err}");
}
