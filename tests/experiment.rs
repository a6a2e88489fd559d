//! The evaluation end to end: the real mission loop for every (scenario, run, method), the metrics
//! against knowledgeable, and the files it writes.

use std::path::Path;
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

use staygo_agent::decision::{Geometry, MethodParams};
use staygo_agent::eval::{Experiment, REFERENCE, metrics, scenarios};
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
        params: MethodParams::default(),
        methods: methods.iter().map(|s| s.to_string()).collect(),
        runs,
        seed: 1,
        threads: 2,
        traces: None,
    }
}

fn figures(exp: &Experiment, method: &str) -> metrics::Figures {
    let inputs = exp.inputs(None).unwrap();
    let names = [method.to_string(), REFERENCE.to_string()];
    let flown = exp.fly(&inputs, &names, &exp.params).unwrap();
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
    let mut child = Command::new(BIN).args(args).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
    let deadline = Instant::now() + Duration::from_secs(120);
    while child.try_wait().unwrap().is_none() {
        if Instant::now() > deadline {
            let _ = child.kill();
            panic!("experiment did not finish in 120 s");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let out = child.wait_with_output().unwrap();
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
fn bad_experiment_input_is_one_line() {
    let bad = Command::new(BIN).args(["experiment", "--scenarios", "C-fast"]).output().unwrap();
    assert!(!bad.status.success());
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(err.contains("--scenarios: unknown scenario \"C-fast\""), "{err}");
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
