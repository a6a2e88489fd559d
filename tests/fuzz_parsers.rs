//! Every file parser against mutated inputs (docs/cli.md#errors: bad input never panics, the error is one
//! line, and what is accepted is sane). The seeds are the small valid files in `tests/corpus/` and
//! the examples; proptest mutates them byte by byte (replace, insert, delete, truncate) with bytes
//! that matter to the formats — invalid UTF-8 included — and shrinks any failure to a minimal
//! input. Each mutant goes through the loader the program uses, from a file, and, where there is
//! one, through the parser of text.

use std::path::{Path, PathBuf};

use proptest::prelude::*;

use staygo_agent::agent::Agent;
use staygo_agent::check::Validate;
use staygo_agent::clock::VirtualClock;
use staygo_agent::config::Config;
use staygo_agent::decision::{Method, MethodParams};
use staygo_agent::eval::scenarios::Scenario;
use staygo_agent::flight::FlightModel;
use staygo_agent::mock::Faults;
use staygo_agent::payload::command::parse_process_output;
use staygo_agent::payload::sim::{self, EventSource, SimPayload};
use staygo_agent::shutdown::Shutdown;
use staygo_agent::trace::EventTrace;
use staygo_agent::vehicle::AbortAction;
use staygo_agent::vehicle::sim::SimVehicle;
use staygo_agent::{plan, plan_import};

fn repo(path: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(path)
}

fn seed(path: &str) -> Vec<u8> {
    std::fs::read(repo(path)).unwrap_or_else(|e| panic!("{path}: {e}"))
}

/// Bytes that matter to JSON, TOML, CSV and the planners' formats, and some that never should
/// (a NUL, bytes that are no UTF-8 on their own).
const ALPHABET: &[u8] = b"{}[]\",:;=#.-+eE0123456789 \t\n\r\\/'\0\xff\xc3\x80truefalsnu";

/// One edit: where (any position, taken modulo the length), what, and which byte.
fn edits() -> impl Strategy<Value = Vec<(usize, u8, u8)>> {
    prop::collection::vec((any::<usize>(), 0u8..4, prop::sample::select(ALPHABET)), 1..8)
}

fn mutate(seed: &[u8], edits: &[(usize, u8, u8)]) -> Vec<u8> {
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
    bytes
}

/// The mutant as a file, for the loaders.
fn file(dir: &Path, name: &str, bytes: &[u8]) -> PathBuf {
    let path = dir.join(name);
    std::fs::write(&path, bytes).unwrap();
    path
}

fn one_line(e: impl std::fmt::Display) -> Result<(), TestCaseError> {
    let text = e.to_string();
    prop_assert!(!text.contains('\n'), "a multi-line error: {text}");
    prop_assert!(!text.is_empty());
    Ok(())
}

fn demo_route() -> plan::Route {
    plan::load(&repo("examples/demo3x3.json")).unwrap().route(None).unwrap()
}

/// A plan that was accepted holds only what validation allows.
fn sane_plan(p: &plan::PlanFile) -> Result<(), TestCaseError> {
    prop_assert!(p.validate().is_ok());
    prop_assert!(!p.points.is_empty() && p.points.len() <= plan::MAX_POINTS);
    for i in 0..p.points.len() {
        prop_assert!(plan::is_safe_id(&p.point_id(i)), "{:?}", p.point_id(i));
        prop_assert!(p.points[i].lat.is_finite() && p.points[i].lon.is_finite());
    }
    prop_assert!(p.altitude.is_finite() && p.timing.proc_t.is_finite());
    Ok(())
}

/// The methods whose learned state the agent keeps, each with its corpus state file, and the
/// parameters the corpus was made with (small RL networks: `tests/corpus/rl-small.toml`).
const METHODS: &[&str] = &["2bit", "perceptron", "regression", "bayes", "dqn", "a2c", "ppo"];

fn corpus_params() -> MethodParams {
    Config::load(&repo("tests/corpus/rl-small.toml")).unwrap().methods
}

/// Opens the agent on a (damaged) state file. If it starts, the state it took is sane: it flies a
/// mission in the simulator and saves a state that reads back the same.
fn open_and_fly(method: &str, bytes: &[u8]) -> Result<(), TestCaseError> {
    let route = demo_route();
    let dir = tempfile::tempdir().unwrap();
    let store =
        staygo_agent::state::StateStore::open(dir.path(), &route, method, staygo_agent::state::SIMULATOR).unwrap();
    std::fs::write(store.state_file(), bytes).unwrap();
    let params = corpus_params();
    let method: Method = method.parse().unwrap();
    let opened = Agent::open(route.clone(), FlightModel::default(), method, &params, None, dir.path());
    let mut agent = match opened {
        Ok(agent) => agent,
        Err(e) => return Err(TestCaseError::fail(format!("a damaged state stopped the agent: {e}"))),
    };
    let before = agent.missions_completed();
    let runtime = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
    let clock = VirtualClock::new();
    let mut vehicle = SimVehicle::new(FlightModel::default(), clock.clone());
    let source = EventSource::Probabilities { p: vec![0.3; route.points.len()], seed: 1 };
    let mut payload = SimPayload::new(clock, route.timing, source);
    let report = runtime
        .block_on(agent.fly(&mut vehicle, &mut payload, AbortAction::Rtl, &mut Shutdown::never()))
        .map_err(|e| TestCaseError::fail(format!("a restored state could not fly: {e}")))?;
    let staygo_agent::mission::Flown::Done(report) = report else {
        return Err(TestCaseError::fail("a vehicle reporting no battery landed for the battery"));
    };
    prop_assert_eq!(report.points.len(), route.points.len());
    prop_assert!(report.points.iter().all(|p| p.decision.is_some()));
    prop_assert_eq!(agent.missions_completed(), before + 1);
    let saved = agent.method().save().unwrap();
    let mut again =
        method.build(staygo_agent::decision::Geometry::from_route(&route, FlightModel::default()), &params).unwrap();
    again.load(saved.clone()).unwrap();
    prop_assert_eq!(again.save().unwrap(), saved);
    Ok(())
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 300, failure_persistence: None, ..ProptestConfig::default() })]

    #[test]
    fn plans(e in edits()) {
        let bytes = mutate(&seed("examples/demo3x3.json"), &e);
        let dir = tempfile::tempdir().unwrap();
        let loaded = plan::load(&file(dir.path(), "plan.json", &bytes));
        // The text parser and the file loader agree (the loader only adds reading the file).
        match std::str::from_utf8(&bytes) {
            Ok(text) => prop_assert_eq!(plan::parse(Path::new("p"), text).is_ok(), loaded.is_ok()),
            Err(_) => prop_assert!(loaded.is_err(), "invalid UTF-8 accepted"),
        }
        match loaded {
            Ok(p) => {
                sane_plan(&p)?;
                if let Err(err) = p.route(None) { one_line(err)? }
            }
            Err(err) => one_line(err)?,
        }
    }

    #[test]
    fn planner_imports(e in edits(), waypoints in any::<bool>()) {
        let (seed_file, name) = if waypoints {
            ("examples/qgc/demo.waypoints", "x.waypoints")
        } else {
            ("examples/qgc/demo.plan", "x.plan")
        };
        let bytes = mutate(&seed(seed_file), &e);
        let dir = tempfile::tempdir().unwrap();
        match plan_import::import(&file(dir.path(), name, &bytes), None) {
            Ok(p) => sane_plan(&p.plan)?,
            Err(err) => one_line(err)?,
        }
    }

    #[test]
    fn configs(e in edits(), documented in any::<bool>()) {
        let seed_file = if documented { "config/staygo.toml" } else { "tests/corpus/config.toml" };
        let dir = tempfile::tempdir().unwrap();
        match Config::load(&file(dir.path(), "staygo.toml", &mutate(&seed(seed_file), &e))) {
            // Accepted: every value in its range, and what it says survives a round trip.
            Ok(c) => {
                prop_assert!(c.validate().is_ok());
                let text = toml::to_string(&c).unwrap();
                prop_assert_eq!(Config::parse(Path::new("again.toml"), &text).unwrap(), c);
            }
            Err(err) => one_line(err)?,
        }
    }

    #[test]
    fn event_traces(e in edits()) {
        let bytes = mutate(&seed("tests/corpus/trace.csv"), &e);
        let dir = tempfile::tempdir().unwrap();
        match EventTrace::load(&file(dir.path(), "trace.csv", &bytes)) {
            Ok(t) => {
                prop_assert!(!t.points.is_empty());
                prop_assert!(t.missions.iter().all(|row| row.len() == t.points.len()));
            }
            Err(err) => one_line(err)?,
        }
    }

    #[test]
    fn probability_maps(e in edits()) {
        let bytes = mutate(&seed("examples/gradient3x3.json"), &e);
        let dir = tempfile::tempdir().unwrap();
        match sim::load_prob_map(&file(dir.path(), "p.json", &bytes), 9) {
            Ok(p) => prop_assert!(p.len() == 9 && p.iter().all(|p| (0.0..=1.0).contains(p))),
            Err(err) => one_line(err)?,
        }
    }

    #[test]
    fn scenarios_and_faults_files(e in edits()) {
        let dir = tempfile::tempdir().unwrap();
        let scenario = file(dir.path(), "s.json", &mutate(&seed("tests/corpus/scenario.json"), &e));
        match Scenario::load(&scenario, 9) {
            Ok(s) => prop_assert!(s.validate_in(9).is_ok()),
            Err(err) => one_line(err)?,
        }
        let faults = file(dir.path(), "f.toml", &mutate(&seed("tests/corpus/faults.toml"), &e));
        match Faults::load(&faults) {
            Ok(f) => prop_assert!(f.validate().is_ok()),
            Err(err) => one_line(err)?,
        }
    }

    #[test]
    fn processing_output(e in edits()) {
        let bytes = mutate(&seed("tests/corpus/process-output.txt"), &e);
        if let Err(err) = parse_process_output(&String::from_utf8_lossy(&bytes)) {
            one_line(err)?;
        }
    }

    /// A damaged state file is moved aside or rejected, never half-trusted or a panic; the agent
    /// then starts (fresh or restored) and flies.
    #[test]
    fn learned_state_files(e in edits(), which in 0usize..4) {
        let method = METHODS[which];
        open_and_fly(method, &mutate(&seed(&format!("tests/corpus/{method}.state.json")), &e))?;
    }
}

proptest! {
    // The RL agents' states are larger and their training slower: fewer cases each.
    #![proptest_config(ProptestConfig { cases: 48, failure_persistence: None, ..ProptestConfig::default() })]

    #[test]
    fn rl_state_files(e in edits(), which in 4usize..7) {
        let method = METHODS[which];
        open_and_fly(method, &mutate(&seed(&format!("tests/corpus/{method}.state.json")), &e))?;
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 96, failure_persistence: None, ..ProptestConfig::default() })]

    /// A damaged calibration or progress file (docs/calibration.md, docs/battery.md) is used or
    /// moved aside, never a panic nor a stop; the agent then flies its mission to the end.
    #[test]
    fn calibration_and_progress_files(e in edits(), progress in any::<bool>()) {
        let route = demo_route();
        let dir = tempfile::tempdir().unwrap();
        let store = staygo_agent::state::StateStore::open(dir.path(), &route, "2bit", staygo_agent::state::SIMULATOR).unwrap();
        let (path, seed_file) = if progress {
            (store.progress_file().to_path_buf(), "tests/corpus/2bit.progress.json")
        } else {
            (store.calibration_file().to_path_buf(), "tests/corpus/vehicle.calibration.json")
        };
        std::fs::write(&path, mutate(&seed(seed_file), &e)).unwrap();
        let mut agent = Agent::open(route.clone(), FlightModel::default(), Method::TwoBit, &MethodParams::default(), None, dir.path())
            .map_err(|e| TestCaseError::fail(format!("a damaged file stopped the agent: {e}")))?;
        let s = agent.prediction().scale;
        prop_assert!([s.leg, s.ret, s.take_off, s.landing].iter().all(|f| (0.25..=4.0).contains(f)), "{s:?}");
        let runtime = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
        let clock = VirtualClock::new();
        let mut vehicle = SimVehicle::new(FlightModel::default(), clock.clone());
        let mut payload = SimPayload::new(clock, route.timing, EventSource::Probabilities { p: vec![0.3; 9], seed: 1 });
        let flown = runtime
            .block_on(agent.fly(&mut vehicle, &mut payload, AbortAction::Rtl, &mut Shutdown::never()))
            .map_err(|e| TestCaseError::fail(format!("could not fly: {e}")))?;
        let staygo_agent::mission::Flown::Done(report) = flown else {
            return Err(TestCaseError::fail("a vehicle reporting no battery landed for the battery"));
        };
        let ids: Vec<&str> = report.points.iter().map(|p| p.id.as_str()).collect();
        prop_assert_eq!(ids, route.points.iter().map(|p| p.id.as_str()).collect::<Vec<_>>());
        prop_assert!(report.mission_time_s.is_finite() && report.mission_time_s > 0.0);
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
    // The progress and calibration seeds are taken up as they are.
    let dir = tempfile::tempdir().unwrap();
    let store =
        staygo_agent::state::StateStore::open(dir.path(), &demo_route(), "2bit", staygo_agent::state::SIMULATOR)
            .unwrap();
    std::fs::copy(repo("tests/corpus/2bit.progress.json"), store.progress_file()).unwrap();
    std::fs::copy(repo("tests/corpus/vehicle.calibration.json"), store.calibration_file()).unwrap();
    let agent =
        Agent::open(demo_route(), FlightModel::default(), Method::TwoBit, &MethodParams::default(), None, dir.path())
            .unwrap();
    assert_eq!(agent.progress().map(|p| (p.mission, p.points.len())), Some((3, 3)), "the progress seed is taken up");
    assert_eq!(agent.calibration().legs.len(), 3, "the calibration seed is read");
    drop(agent);
    for method in METHODS {
        let dir = tempfile::tempdir().unwrap();
        let store =
            staygo_agent::state::StateStore::open(dir.path(), &demo_route(), method, staygo_agent::state::SIMULATOR)
                .unwrap();
        std::fs::copy(repo(&format!("tests/corpus/{method}.state.json")), store.state_file()).unwrap();
        let m: Method = method.parse().unwrap();
        let agent = Agent::open(demo_route(), FlightModel::default(), m, &corpus_params(), None, dir.path()).unwrap();
        assert_eq!(agent.next_mission(), 3, "{method}: restored, not moved aside");
        assert!(!agent.store().state_file().with_extension("json.corrupt-1").exists(), "{method}");
    }
}

/// A state file that names a network of another shape, or holds NaN, is moved aside, not flown.
#[test]
fn an_rl_state_of_another_shape_or_with_nan_is_moved_aside() {
    let original: serde_json::Value = serde_json::from_slice(&seed("tests/corpus/dqn.state.json")).unwrap();
    let mut other_shape = original.clone();
    other_shape["learner"]["agent"]["q"]["layers"][0]["stride"] = 9999.into();
    let mut nan = original.clone();
    nan["learner"]["agent"]["params"][0] = serde_json::Value::Null;
    for (what, state) in [("shape", other_shape), ("NaN", nan)] {
        let dir = tempfile::tempdir().unwrap();
        let store =
            staygo_agent::state::StateStore::open(dir.path(), &demo_route(), "dqn", staygo_agent::state::SIMULATOR)
                .unwrap();
        std::fs::write(store.state_file(), state.to_string()).unwrap();
        let agent =
            Agent::open(demo_route(), FlightModel::default(), Method::Dqn, &corpus_params(), None, dir.path()).unwrap();
        assert!(store.state_file().with_extension("json.corrupt-1").exists(), "{what}: not moved aside");
        assert_eq!(agent.missions_completed(), 0, "{what}");
    }
}
