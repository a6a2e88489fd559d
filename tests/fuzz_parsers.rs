//! Every file parser against mutated inputs (SPEC §9: bad input never panics, and the error is one
//! line). The seeds are the small valid files in `tests/corpus/` and the examples; proptest mutates
//! them byte by byte (replace, insert, delete, truncate) with bytes that matter to the formats, and
//! shrinks any failure to a minimal input.

use std::path::{Path, PathBuf};

use proptest::prelude::*;

use staygo_agent::agent::Agent;
use staygo_agent::config::Config;
use staygo_agent::decision::MethodParams;
use staygo_agent::eval::scenarios::Scenario;
use staygo_agent::flight::FlightModel;
use staygo_agent::mock::Faults;
use staygo_agent::payload::command::parse_process_output;
use staygo_agent::trace::EventTrace;
use staygo_agent::{plan, plan_import};

fn repo(path: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(path)
}

fn seed(path: &str) -> Vec<u8> {
    std::fs::read(repo(path)).unwrap_or_else(|e| panic!("{path}: {e}"))
}

/// Bytes that matter to JSON, TOML, CSV and the planners' formats, and some that never should.
const ALPHABET: &[u8] = b"{}[]\",:;=#.-+eE0123456789 \t\n\r\\/'\0\xff\xc3truefalsnu";

/// One edit: where (any position, taken modulo the length), what, and which byte.
fn edits() -> impl Strategy<Value = Vec<(usize, u8, u8)>> {
    prop::collection::vec((any::<usize>(), 0u8..4, prop::sample::select(ALPHABET)), 1..8)
}

fn mutate(seed: &[u8], edits: &[(usize, u8, u8)]) -> String {
    let mut bytes = seed.to_vec();
    for &(at, kind, b) in edits {
        let at = if bytes.is_empty() { 0 } else { at % bytes.len() };
        match kind {
            0 if !bytes.is_empty() => bytes[at] = b,
            1 => bytes.insert(at, b),
            2 if !bytes.is_empty() => {
                bytes.remove(at);
            }
            _ => bytes.truncate(at),
        }
    }
    String::from_utf8_lossy(&bytes).into_owned()
}

fn one_line(e: impl std::fmt::Display) -> Result<(), TestCaseError> {
    let text = e.to_string();
    prop_assert!(!text.contains('\n'), "a multi-line error: {text}");
    prop_assert!(!text.is_empty());
    Ok(())
}

fn demo_route() -> plan::Route {
    plan::parse(Path::new("demo3x3.json"), &String::from_utf8(seed("examples/demo3x3.json")).unwrap())
        .unwrap()
        .route(None)
        .unwrap()
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 300, failure_persistence: None, ..ProptestConfig::default() })]

    #[test]
    fn plans(e in edits()) {
        let text = mutate(&seed("examples/demo3x3.json"), &e);
        match plan::parse(Path::new("plan.json"), &text) {
            Ok(p) => if let Err((field, problem)) = p.route(None) { one_line(format!("{field}: {problem}"))? },
            Err(err) => one_line(err)?,
        }
    }

    #[test]
    fn planner_imports(e in edits(), waypoints in any::<bool>()) {
        let (file, name) = if waypoints {
            ("examples/qgc/demo.waypoints", "x.waypoints")
        } else {
            ("examples/qgc/demo.plan", "x.plan")
        };
        if let Err(err) = plan_import::import_text(Path::new(name), &mutate(&seed(file), &e), None) {
            one_line(err)?;
        }
    }

    #[test]
    fn configs(e in edits(), documented in any::<bool>()) {
        let file = if documented { "config/staygo.toml" } else { "tests/corpus/config.toml" };
        if let Err(err) = Config::parse(Path::new("staygo.toml"), &mutate(&seed(file), &e)) {
            one_line(err)?;
        }
    }

    #[test]
    fn event_traces(e in edits()) {
        if let Err((line, problem)) = EventTrace::parse(&mutate(&seed("tests/corpus/trace.csv"), &e)) {
            prop_assert!(line >= 1);
            one_line(problem)?;
        }
    }

    #[test]
    fn scenarios_and_faults_files(e in edits()) {
        let dir = tempfile::tempdir().unwrap();
        let scenario = dir.path().join("s.json");
        std::fs::write(&scenario, mutate(&seed("tests/corpus/scenario.json"), &e)).unwrap();
        if let Err(err) = Scenario::load(&scenario, 9) {
            one_line(err)?;
        }
        let faults = dir.path().join("f.toml");
        std::fs::write(&faults, mutate(&seed("tests/corpus/faults.toml"), &e)).unwrap();
        if let Err(err) = Faults::load(&faults) {
            one_line(err)?;
        }
    }

    #[test]
    fn processing_output(e in edits()) {
        if let Err(err) = parse_process_output(&mutate(&seed("tests/corpus/process-output.txt"), &e)) {
            one_line(err)?;
        }
    }

    /// A damaged state file is moved aside or rejected, never half-trusted or a panic; the agent
    /// then starts (fresh or restored).
    #[test]
    fn learned_state_files(e in edits(), which in 0usize..4) {
        let method = ["2bit", "perceptron", "regression", "bayes"][which];
        let route = demo_route();
        let dir = tempfile::tempdir().unwrap();
        let store = staygo_agent::state::StateStore::open(dir.path(), &route, method).unwrap();
        let text = mutate(&seed(&format!("tests/corpus/{method}.state.json")), &e);
        std::fs::write(store.state_file(), text).unwrap();
        let agent = Agent::open(route, FlightModel::default(), method, &MethodParams::default(), dir.path());
        prop_assert!(agent.is_ok(), "{:?}", agent.err().map(|e| e.to_string()));
    }
}

/// The seeds themselves are valid: a mutation test is only as good as the inputs it starts from.
#[test]
fn the_corpus_is_valid() {
    let text = |p: &str| String::from_utf8(seed(p)).unwrap();
    assert!(Config::parse(Path::new("c.toml"), &text("tests/corpus/config.toml")).is_ok());
    assert_eq!(EventTrace::parse(&text("tests/corpus/trace.csv")).map(|_| ()), Ok(()));
    assert!(Scenario::load(&repo("tests/corpus/scenario.json"), 9).is_ok());
    assert!(Faults::load(&repo("tests/corpus/faults.toml")).is_ok());
    assert_eq!(parse_process_output(&text("tests/corpus/process-output.txt")), Ok(true));
    for method in ["2bit", "perceptron", "regression", "bayes"] {
        let dir = tempfile::tempdir().unwrap();
        let store = staygo_agent::state::StateStore::open(dir.path(), &demo_route(), method).unwrap();
        std::fs::copy(repo(&format!("tests/corpus/{method}.state.json")), store.state_file()).unwrap();
        let agent = Agent::open(demo_route(), FlightModel::default(), method, &MethodParams::default(), dir.path());
        assert_eq!(agent.unwrap().next_mission(), 3, "{method}: restored, not moved aside");
    }
}
