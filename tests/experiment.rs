//! The evaluation end to end: the real mission loop for every (scenario, run, method), the metrics
//! against knowledgeable, and the files it writes.

mod common;

use std::path::Path;
use std::process::{Command, Output};
use std::time::Duration;

use staygo_agent::decision::{Geometry, Method, MethodParams};
use staygo_agent::eval::{Experiment, metrics, scenarios};

const REFERENCE: &str = "knowledgeable";
use staygo_agent::flight::FlightModel;
use staygo_agent::plan;

const BIN: &str = env!("CARGO_BIN_EXE_staygo-agent");

fn study(methods: &[&str], scenario: &str, runs: usize) -> Experiment {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/grid9x9.json");
    let route = plan::load(&path).unwrap().route(None).unwrap();
    let flight = FlightModel::default();
    let rings = scenarios::rings(&Geometry::from_route(&route, flight).positions);
    Experiment {
        scenarios: vec![scenarios::builtin(scenario, &rings, 1).unwrap()],
        route,
        flight,
        vehicle: Default::default(),
        calibration: None,
        params: MethodParams::default(),
        methods: methods.iter().map(|s| s.parse::<Method>().unwrap()).collect(),
        runs,
        seed: 1,
        threads: 2,
        traces: None,
        resume: false,
        merge: false,
    }
}

fn figures(exp: &Experiment, method: &str) -> metrics::Figures {
    let inputs = exp.inputs(None).unwrap();
    let names = [method.parse::<Method>().unwrap(), Method::REFERENCE];
    let flown = exp.fly(&inputs, &names, &exp.params, None).unwrap();
    let runs: Vec<&[_]> = flown[0][0].iter().map(Vec::as_slice).collect();
    let refr: Vec<&[_]> = flown[0][1].iter().map(Vec::as_slice).collect();
    metrics::figures(&metrics::series(method, &runs, &refr))
}

#[test]
fn knowledgeable_against_itself_is_zero() {
    let exp = study(&[REFERENCE], "A-fast", 3);
    let f = figures(&exp, REFERENCE);
    assert_eq!((f.max_increase, f.median_increase, f.mean_opposite), (0.0, 0.0, 0.0));
}

#[test]
fn two_bit_and_perceptron_learn_to_go_when_events_are_rare() {
    let exp = study(&["2bit", "perceptron"], "stationary-low", 5);
    for method in ["2bit", "perceptron"] {
        let f = figures(&exp, method);
        // Knowledgeable goes everywhere at p = 0.2 (< 0.43); the learners agree on most points.
        assert!(f.mean_opposite < 0.15 * 81.0, "{method}: {} opposite decisions a mission", f.mean_opposite);
        assert!(f.median_increase < 0.03, "{method}: median increase {}", f.median_increase);
    }
    // And the static stay, for contrast, is wrong everywhere.
    assert!(figures(&exp, "stay").mean_opposite > 80.0);
}

fn run(args: &[&str]) -> Output {
    let out = common::run_bounded(Command::new(BIN).args(args), Duration::from_secs(120));
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    out
}

#[test]
fn the_same_seed_gives_the_same_summary_whatever_the_threads_and_traces_replay() {
    let dir = tempfile::tempdir().unwrap();
    let out = |name: &str| dir.path().join(name).display().to_string();
    let common =
        ["experiment", "--scenarios", "A-fast,B-fast", "--methods", "2bit,regression,perceptron", "--runs", "3"];
    let one = out("one");
    let two = out("two");
    let replay = out("replay");
    run(&[&common[..], &["--jobs", "1", "--out", &one]].concat());
    let printed = run(&[&common[..], &["--jobs", "2", "--out", &two]].concat());
    let traces = format!("{one}/traces");
    run(&[&common[..], &["--jobs", "2", "--out", &replay, "--traces", &traces, "--seed", "99"]].concat());
    let read = |d: &str, f: &str| std::fs::read(Path::new(d).join(f)).unwrap();
    assert_eq!(read(&one, "summary.json"), read(&two, "summary.json"));
    assert_eq!(read(&one, "A-fast.csv"), read(&two, "A-fast.csv"));
    // Replayed traces give the same results even with another seed (only the label differs).
    assert_eq!(read(&one, "A-fast.csv"), read(&replay, "A-fast.csv"));
    for f in ["table.md", "B-fast.csv", "scenarios/A-fast.json", "traces/B-fast/run-03.csv", "plots/A-fast.png"] {
        assert!(Path::new(&two).join(f).is_file(), "{f} written");
    }
    let table = String::from_utf8_lossy(&printed.stdout);
    assert!(table.contains("| method | A-fast | B-fast |") && table.contains("| perceptron |"), "{table}");
    let summary: serde_json::Value = serde_json::from_slice(&read(&two, "summary.json")).unwrap();
    assert_eq!(summary["scenarios"][0]["results"].as_array().unwrap().len(), 3);
    assert!(summary["scenarios"][1]["results"][2]["max_increase"].as_f64().unwrap() > 0.0);
}

#[test]
fn a_stopped_experiment_resumes_from_the_runs_it_finished() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out").display().to_string();
    let args = ["experiment", "--scenarios", "stationary-low", "--methods", "2bit,bayes", "--runs", "2", "--jobs", "1"];
    let first = run(&[&args[..], &["--out", &out]].concat());
    let runs = Path::new(&out).join("runs/stationary-low");
    let saved = |method: &str, run: usize| runs.join(method).join(format!("run-{run:02}.json"));
    for method in ["2bit", "bayes", REFERENCE] {
        assert!(saved(method, 1).is_file() && saved(method, 2).is_file(), "{method}'s runs saved");
    }
    // Resumed with nothing lost, every run is reused and the results are byte for byte the same.
    let summary = std::fs::read(Path::new(&out).join("summary.json")).unwrap();
    let all = run(&[&args[..], &["--out", &out, "--resume"]].concat());
    assert!(String::from_utf8_lossy(&all.stderr).contains("resuming: 6 of 6 runs reused"));
    assert_eq!(std::fs::read(Path::new(&out).join("summary.json")).unwrap(), summary);
    // Doctor one saved run (every mission ten times as long) and lose another, as a kill would:
    // resuming reuses the doctored one as it is and flies the lost one again.
    let path = saved("2bit", 1);
    let mut run1: serde_json::Value = serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap();
    for m in run1["missions"].as_array_mut().unwrap() {
        m["time_s"] = serde_json::json!(m["time_s"].as_f64().unwrap() * 10.0);
    }
    std::fs::write(&path, run1.to_string()).unwrap();
    std::fs::remove_file(saved("bayes", 2)).unwrap();
    let resumed = run(&[&args[..], &["--out", &out, "--resume"]].concat());
    let note = String::from_utf8_lossy(&resumed.stderr);
    assert!(note.contains("resuming: 5 of 6 runs reused"), "{note}");
    let row = |o: &Output, method: &str| {
        let table = String::from_utf8_lossy(&o.stdout).to_string();
        table.lines().find(|l| l.starts_with(&format!("| {method} |"))).unwrap_or_default().to_string()
    };
    assert_ne!(row(&resumed, "2bit"), row(&first, "2bit"), "the doctored run was reused");
    assert_eq!(row(&resumed, "bayes"), row(&first, "bayes"), "the lost run was flown again, the same");
    assert!(saved("bayes", 2).is_file());
    // Another seed draws other events: no saved run matches, all six are flown.
    let other = run(&[&args[..], &["--out", &out, "--resume", "--seed", "2"]].concat());
    assert!(String::from_utf8_lossy(&other.stderr).contains("resuming: 0 of 6 runs reused"));
    // Without --resume nothing is reused: the first table again.
    let again = run(&[&args[..], &["--out", &out]].concat());
    assert_eq!(row(&again, "2bit"), row(&first, "2bit"));
    // More runs: a kept run's key does not depend on how many runs there are.
    let more: Vec<&str> = args.iter().map(|a| if *a == "2" { "3" } else { a }).collect();
    let grown = run(&[&more[..], &["--out", &out, "--resume"]].concat());
    let note = String::from_utf8_lossy(&grown.stderr);
    assert!(note.contains("resuming: 6 of 9 runs reused"), "{note}");
}

/// A bare `experiment` is the classic set, seconds long; it says how long before it starts.
#[test]
fn a_bare_experiment_flies_the_classic_methods() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out").display().to_string();
    let done = run(&["experiment", "--scenarios", "stationary-low", "--runs", "1", "--out", &out]);
    let table = String::from_utf8_lossy(&done.stdout);
    for method in ["stay", "2bit", "regression", "perceptron", "bayes", "bayes-slow"] {
        assert!(table.contains(&format!("| {method} |")), "{method}: {table}");
    }
    let rl = ["| dqn", "| a2c", "| ppo"];
    assert!(!table.lines().any(|l| rl.iter().any(|r| l.starts_with(r))), "{table}");
    let note = String::from_utf8_lossy(&done.stderr);
    assert!(note.contains("(from samples timed here)"), "{note}");
}

/// A kept run's key is data: every part of it must match for the run to be reused. A key of the
/// old format (a string: a digest of `Debug` output) is not trusted; that run is flown again.
#[test]
fn a_kept_run_is_reused_only_under_its_whole_key() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out").display().to_string();
    let args = ["experiment", "--scenarios", "stationary-low", "--methods", "2bit,bayes", "--runs", "2", "--jobs", "1"];
    run(&[&args[..], &["--out", &out]].concat());
    let runs = Path::new(&out).join("runs/stationary-low");
    let edit = |method: &str, change: &dyn Fn(&mut serde_json::Value)| {
        let path = runs.join(method).join("run-01.json");
        let mut saved: serde_json::Value = serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap();
        change(&mut saved["key"]);
        std::fs::write(&path, saved.to_string()).unwrap();
    };
    let key: serde_json::Value =
        serde_json::from_slice(&std::fs::read(runs.join("bayes/run-01.json")).unwrap()).unwrap();
    let key = &key["key"];
    assert_eq!(key["method"], "bayes");
    assert_eq!(key["parameters"]["shift_sd"], 2.0, "the method's own parameters, as data");
    assert_eq!(key["events_sha256"].as_str().unwrap().len(), 64);
    edit("2bit", &|k| *k = serde_json::json!("staygo-agent 0.1.0 seed 1 run 0 method 2bit inputs 000977e4e11dd21c"));
    edit("bayes", &|k| k["parameters"]["shift_sd"] = serde_json::json!(3.0));
    let resumed = run(&[&args[..], &["--out", &out, "--resume"]].concat());
    let note = String::from_utf8_lossy(&resumed.stderr);
    assert!(note.contains("resuming: 4 of 6 runs reused"), "{note}");
}

#[test]
fn bad_experiment_input_is_one_line() {
    let bad = Command::new(BIN).args(["experiment", "--scenarios", "C-fast"]).output().unwrap();
    assert!(!bad.status.success());
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(err.contains("--scenarios: unknown scenario \"C-fast\" (did you mean \"A-fast\"?)"), "{err}");
    let bad = Command::new(BIN).args(["experiment", "--methods", "perceptorn"]).output().unwrap();
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(err.contains("--methods: unknown method \"perceptorn\" (did you mean \"perceptron\"?)"), "{err}");
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("s.json");
    std::fs::write(&file, r#"{"name": "x", "missions": [[0.5, 0.5]]}"#).unwrap();
    let bad = Command::new(BIN)
        .args(["experiment", "--scenarios", "none", "--scenario-file", file.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(!bad.status.success());
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(err.contains("s.json: missions[0]: 2 probabilities for 81 points"), "{err}");
}

/// A font named on purpose and missing is said, not silently replaced by another.
#[test]
fn a_missing_staygo_font_is_said() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let ran = Command::new(BIN)
        .args(["experiment", "--scenarios", "stationary-low", "--methods", "go", "--runs", "1", "--out"])
        .arg(&out)
        .env("STAYGO_FONT", dir.path().join("no-such-font.ttf"))
        .output()
        .unwrap();
    assert!(ran.status.success(), "plots are skipped, the rest is written");
    let err = String::from_utf8_lossy(&ran.stderr);
    assert!(err.contains("no-such-font.ttf: no such file (STAYGO_FONT)"), "{err}");
    assert!(out.join("table.md").is_file() && !out.join("plots/stationary-low.png").exists());
}

/// Replayed events say so: `summary.json` and `table.md` name the traces, not a seed that drew
/// nothing.
#[test]
fn a_replay_says_what_was_replayed() {
    let dir = tempfile::tempdir().unwrap();
    let (one, replay) = (dir.path().join("one"), dir.path().join("replay"));
    let common = ["experiment", "--scenarios", "A-fast", "--methods", "2bit", "--runs", "2"];
    run(&[&common[..], &["--out", one.to_str().unwrap()]].concat());
    let traces = one.join("traces");
    run(&[&common[..], &["--out", replay.to_str().unwrap(), "--traces", traces.to_str().unwrap()]].concat());
    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(replay.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["replayed"], traces.display().to_string());
    let table = std::fs::read_to_string(replay.join("table.md")).unwrap();
    assert!(table.contains(&format!("events replayed from {}", traces.display())), "{table}");
    let drawn: serde_json::Value = serde_json::from_slice(&std::fs::read(one.join("summary.json")).unwrap()).unwrap();
    assert!(drawn.get("replayed").is_none(), "a run that drew its events says its seed only");
}

/// A smaller run into the same `--out` removes what the bigger one wrote and it did not (the
/// manifest says what each run produced), and leaves the kept runs and anybody else's files alone.
#[test]
fn a_smaller_run_into_the_same_folder_leaves_no_stale_outputs() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("results");
    let at = |f: &str| out.join(f);
    let out_s = out.to_str().unwrap();
    run(&["experiment", "--scenarios", "A-fast,B-fast", "--methods", "2bit", "--runs", "3", "--out", out_s]);
    assert!(at("B-fast.csv").is_file() && at("traces/A-fast/run-03.csv").is_file());
    std::fs::write(at("notes.txt"), "mine").unwrap();
    let kept: Vec<_> = std::fs::read_dir(at("runs/B-fast")).unwrap().collect();
    run(&["experiment", "--scenarios", "A-fast", "--methods", "2bit", "--runs", "2", "--out", out_s]);
    for stale in
        ["B-fast.csv", "plots/B-fast.png", "scenarios/B-fast.json", "traces/B-fast", "traces/A-fast/run-03.csv"]
    {
        assert!(!at(stale).exists(), "{stale} left beside the new summary");
    }
    for fresh in ["A-fast.csv", "traces/A-fast/run-02.csv", "table.md", "manifest.json"] {
        assert!(at(fresh).exists(), "{fresh} written");
    }
    assert_eq!(std::fs::read_to_string(at("notes.txt")).unwrap(), "mine", "a file no manifest names stays");
    assert_eq!(std::fs::read_dir(at("runs/B-fast")).unwrap().count(), kept.len(), "the kept runs stay");
}

/// Every file of `dir` under its path relative to `dir`, with its bytes.
fn tree(dir: &Path) -> std::collections::BTreeMap<String, Vec<u8>> {
    let mut files = std::collections::BTreeMap::new();
    let mut todo = vec![dir.to_path_buf()];
    while let Some(d) = todo.pop() {
        for entry in std::fs::read_dir(&d).unwrap() {
            let path = entry.unwrap().path();
            if path.is_dir() {
                todo.push(path);
            } else {
                let name = path.strip_prefix(dir).unwrap().display().to_string();
                files.insert(name, std::fs::read(&path).unwrap());
            }
        }
    }
    files
}

/// `--shard K/N` flies a part of the runs on each of several machines; `--merge` over the union of
/// their kept runs writes what one process writes, byte for byte, and refuses while a run is
/// missing. Here the three shards write to separate folders, as on machines without a shared
/// file system, and the union is copied together.
#[test]
fn shards_merged_give_one_process_outputs_byte_for_byte() {
    let dir = tempfile::tempdir().unwrap();
    let at = |name: &str| dir.path().join(name);
    let args = [
        "experiment",
        "--scenarios",
        "A-fast,stationary-low",
        "--methods",
        "2bit,regression,perceptron,bayes",
        "--runs",
        "3",
        "--seed",
        "4",
        "--jobs",
        "1",
    ];
    let out = |name: &str| at(name).display().to_string();
    run(&[&args[..], &["--out", &out("one")]].concat());
    let (mut dealt, mut shares) = (0, 0.0);
    for k in 1..=3 {
        let shard = format!("{k}/3");
        let done = run(&[&args[..], &["--out", &out(&format!("shard{k}")), "--shard", &shard]].concat());
        let note = String::from_utf8_lossy(&done.stderr).to_string();
        let line = note.split(&format!("shard {shard}: ")).nth(1).unwrap();
        let ran: usize = line.split(' ').next().unwrap().parse().unwrap();
        let share: f64 = line.split(" runs (").nth(1).unwrap().split(" %").next().unwrap().parse().unwrap();
        dealt += ran;
        shares += share;
        // Cheap runs of nearly equal cost: each shard has about a third of it.
        assert!((30.0..=37.0).contains(&share), "{note}");
        let written = tree(&at(&format!("shard{k}")));
        assert!(written.keys().all(|f| f.starts_with("runs/")), "a shard writes only kept runs: {:?}", written.keys());
        assert_eq!(written.len(), ran, "{note}");
        for (name, bytes) in written {
            let to = at("merged").join(name);
            std::fs::create_dir_all(to.parent().unwrap()).unwrap();
            assert!(!to.exists(), "{} flown by two shards", to.display());
            std::fs::write(to, bytes).unwrap();
        }
    }
    // 2 scenarios × 5 methods (the reference too) × 3 runs, each flown once, and the shares of
    // the expected cost add up (each printed to 0.1 %).
    assert_eq!(dealt, 30);
    assert!((shares - 100.0).abs() <= 0.15, "{shares}");
    // One run missing: the merge names it and writes nothing.
    let lost = at("merged/runs/A-fast/bayes/run-02.json");
    let kept = std::fs::read(&lost).unwrap();
    std::fs::remove_file(&lost).unwrap();
    let refused = common::run_bounded(
        Command::new(BIN).args([&args[..], &["--out", &out("merged"), "--merge"]].concat()),
        Duration::from_secs(120),
    );
    let err = String::from_utf8_lossy(&refused.stderr);
    assert!(!refused.status.success());
    assert!(err.contains("--merge: 1 of 30 runs are not kept") && err.contains("A-fast/bayes/run-02.json"), "{err}");
    assert!(!at("merged/summary.json").exists());
    std::fs::write(&lost, kept).unwrap();
    run(&[&args[..], &["--out", &out("merged"), "--merge"]].concat());
    let (one, merged) = (tree(&at("one")), tree(&at("merged")));
    assert_eq!(one.keys().collect::<Vec<_>>(), merged.keys().collect::<Vec<_>>());
    for (name, bytes) in &one {
        assert!(merged[name] == *bytes, "{name} differs between one process and the merged shards");
    }
}

/// On a vehicle slower than the model (examples/sluggish.toml), the stay threshold `p*` falls
/// from 0.43 to about 0.37. At p = 0.40 (examples/near-threshold.json) the reference on the bare
/// model goes everywhere; calibrated by flying, it stays, as it should, and saves the difference.
/// On a vehicle that flies the model, calibrating changes nothing.
#[test]
fn the_calibrated_reference_stays_where_a_slower_vehicle_should() {
    use staygo_agent::calibration::CalibrationParams;
    use staygo_agent::decision::Decision;
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let sluggish = staygo_agent::config::Config::load(&root.join("examples/sluggish.toml")).unwrap().sim.vehicle;
    assert!(!sluggish.is_model());
    let flown = |vehicle, calibration: Option<CalibrationParams>| {
        let mut exp = study(&[], "A-fast", 2);
        exp.scenarios = staygo_agent::eval::select_scenarios(
            "none",
            &[root.join("examples/near-threshold.json")],
            &exp.route,
            exp.flight,
            1,
        )
        .unwrap();
        (exp.vehicle, exp.calibration) = (vehicle, calibration);
        let inputs = exp.inputs(None).unwrap();
        let flown = exp.fly(&inputs, &[Method::Knowledgeable, Method::Stay], &exp.params, None).unwrap();
        flown.into_iter().next().unwrap()
    };
    let mean_time = |runs: &[Vec<staygo_agent::eval::runner::MissionOutcome>]| {
        let later: Vec<f64> = runs.iter().flat_map(|r| r[1..].iter().map(|m| m.time_s)).collect();
        later.iter().sum::<f64>() / later.len() as f64
    };
    let later_decisions = |runs: &[Vec<staygo_agent::eval::runner::MissionOutcome>]| {
        runs.iter().flat_map(|r| r[1..].iter().flat_map(|m| m.decisions.clone())).collect::<Vec<_>>()
    };
    let bare = flown(sluggish, None);
    let calibrated = flown(sluggish, Some(CalibrationParams::default()));
    assert!(later_decisions(&bare[0]).iter().all(|d| *d == Some(Decision::Go)));
    assert!(later_decisions(&calibrated[0]).iter().all(|d| *d == Some(Decision::Stay)));
    let (stay, bare_t, calibrated_t) = (mean_time(&bare[1]), mean_time(&bare[0]), mean_time(&calibrated[0]));
    assert_eq!(calibrated_t, stay);
    assert!(bare_t > stay + 30.0, "going costs {bare_t:.1} s against staying {stay:.1} s");

    let model = staygo_agent::vehicle::sim::SimFlight::default();
    let (off, on) = (flown(model, None), flown(model, Some(CalibrationParams::default())));
    for (a, b) in off.iter().zip(&on) {
        assert_eq!(a, b, "calibrating a vehicle that flies the model changed an outcome");
    }
}
