//! The evaluation (docs/results.md#reproducing-the-study): reproduces the study. Every (scenario, run, method) flies the mission
//! loop against the simulated vehicle and payload with events drawn once per run and replayed to
//! every method; the metrics compare each method with the knowledgeable reference.
//!
//! Output under `--out`: `scenarios/<name>.json` (the probability maps), `traces/<name>/run-NN.csv`
//! (the events), `<name>.csv` (per-mission averages), `plots/<name>.png`, `table.md` and
//! `summary.json`.

pub mod metrics;
// Without the `research` feature (a companion-computer build), no plotting library: `draw` says so.
#[cfg_attr(not(feature = "research"), path = "plots_off.rs")]
pub mod plots;
pub mod report;
pub mod runner;
pub mod scenarios;
pub mod sweep;
pub mod traces;

use std::path::{Path, PathBuf};
use std::sync::Arc;

use crate::calibration::CalibrationParams;
use crate::check::Validate;
use crate::decision::{Method, MethodParams};
use crate::flight::FlightModel;
use crate::plan::Route;
use crate::vehicle::sim::SimFlight;
use report::{ScenarioResult, Summary};
use runner::{Job, Kept, MissionOutcome};
use scenarios::Scenario;

/// What to evaluate.
#[derive(Debug, Clone)]
pub struct Experiment {
    pub route: Route,
    pub flight: FlightModel,
    /// How the simulated vehicle flies, if not as `flight` (`[sim.vehicle]`).
    pub vehicle: SimFlight,
    /// Whether (and how) the decisions use the flight model calibrated by flying (`--calibrate`).
    pub calibration: Option<CalibrationParams>,
    pub params: MethodParams,
    pub scenarios: Vec<Scenario>,
    pub methods: Vec<Method>,
    pub runs: usize,
    pub seed: u64,
    pub threads: usize,
    /// Replay traces from here instead of drawing them.
    pub traces: Option<PathBuf>,
    /// Reuse the runs an earlier, stopped invocation finished under the same output folder.
    pub resume: bool,
    /// Fly nothing: every run must be kept already (`--merge`, after the shards).
    /// (`--shard K/N` is [`Experiment::run_shard`].)
    pub merge: bool,
}

/// Part `k` (1-based) of `n` of an experiment's runs: `--shard K/N`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Shard {
    pub k: usize,
    pub n: usize,
}

impl std::str::FromStr for Shard {
    type Err = String;

    fn from_str(s: &str) -> Result<Shard, String> {
        let bad = || format!("{s:?} must be K/N with 1 ≤ K ≤ N ≤ 10000, e.g. 2/4");
        let (k, n) = s.split_once('/').ok_or_else(bad)?;
        let (k, n): (usize, usize) = (k.trim().parse().map_err(|_| bad())?, n.trim().parse().map_err(|_| bad())?);
        if !(1..=n).contains(&k) || n > 10_000 {
            return Err(bad());
        }
        Ok(Shard { k, n })
    }
}

impl std::fmt::Display for Shard {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}/{}", self.k, self.n)
    }
}

/// What one shard flew.
#[derive(Debug, Clone, PartialEq)]
pub struct ShardDone {
    /// Runs of this shard, and of the whole experiment.
    pub runs: usize,
    pub of: usize,
    /// This shard's share of the whole experiment's expected cost.
    pub cost_share: f64,
    /// Where its runs are kept.
    pub kept: PathBuf,
}

/// Deals jobs of the given costs to `n` shards, balanced by cost: the most expensive first, each to
/// the shard with the least cost so far (the lowest-numbered on a tie). The deal depends only on the
/// costs in their order, so every shard of one experiment computes the same one. Returns each job's
/// shard, 0-based.
pub fn deal(costs: &[f64], n: usize) -> Vec<usize> {
    let mut order: Vec<usize> = (0..costs.len()).collect();
    order.sort_by(|&a, &b| costs[b].total_cmp(&costs[a]).then(a.cmp(&b)));
    let mut load = vec![0.0f64; n.max(1)];
    let mut shard = vec![0; costs.len()];
    for i in order {
        let least = (0..load.len()).min_by(|&a, &b| load[a].total_cmp(&load[b]).then(a.cmp(&b))).unwrap_or(0);
        load[least] += costs[i];
        shard[i] = least;
    }
    shard
}

/// The study's plan (`examples/grid9x9.json`), built in so the evaluation runs from any folder.
const STUDY_PLAN: &str = include_str!("../../examples/grid9x9.json");

/// The study's plan, placed around its home.
pub fn study_route() -> Route {
    // Checked by the tests: the built-in plan is valid and has its home.
    let plan = crate::plan::parse(Path::new("examples/grid9x9.json"), STUDY_PLAN).expect("the study's plan is valid");
    plan.route(None).expect("the study's plan has a home")
}

/// The plan an experiment flies: the study's, or the one in `path`.
pub fn experiment_route(path: Option<&Path>) -> Result<Route, EvalError> {
    let Some(path) = path else { return Ok(study_route()) };
    let plan = crate::plan::load(path).map_err(|e| EvalError::Input(e.to_string()))?;
    plan.route(None).map_err(|e| EvalError::Input(format!("{}: {e}", path.display())))
}

/// The scenarios `spec` names — `all`, `study` (the four of the study), `none` (only files), or a
/// comma-separated list of built-in ones — then those of `files`, for `route`'s points.
pub fn select_scenarios(
    spec: &str,
    files: &[PathBuf],
    route: &Route,
    flight: FlightModel,
    seed: u64,
) -> Result<Vec<Scenario>, EvalError> {
    let rings = scenarios::rings(&crate::decision::Geometry::from_route(route, flight).positions);
    let all: Vec<&str> = scenarios::STUDY.iter().chain(scenarios::EXTRA).copied().collect();
    let names: Vec<&str> = match spec {
        "all" => all.clone(),
        "study" => scenarios::STUDY.to_vec(),
        "none" => Vec::new(),
        list => list.split(',').map(str::trim).filter(|s| !s.is_empty()).collect(),
    };
    // Every output (trace, CSV, plot, kept runs) is named after its scenario: two of one name would
    // overwrite each other.
    let mut chosen: Vec<Scenario> = Vec::new();
    for name in names {
        if name.ends_with(".json") || Path::new(name).is_file() {
            return Err(EvalError::Input(format!(
                "--scenarios: {name:?} is a file; give a scenario file with --scenario-file {name}"
            )));
        }
        let s = scenarios::builtin(name, &rings, seed).ok_or_else(|| {
            let hint = crate::check::did_you_mean(name, all.iter().copied());
            EvalError::Input(format!("--scenarios: unknown scenario {name:?}{hint}; choose from {}", all.join(", ")))
        })?;
        if chosen.iter().any(|c| c.name == s.name) {
            return Err(EvalError::Input(format!("--scenarios: {name} is named twice")));
        }
        chosen.push(s);
    }
    for file in files {
        let s = Scenario::load(file, route.points.len()).map_err(|e| EvalError::Input(e.to_string()))?;
        if chosen.iter().any(|c| c.name == s.name) {
            return Err(EvalError::Input(format!(
                "--scenario-file {}: name: {:?} is already taken by another chosen scenario (its outputs would overwrite the other's); rename it",
                file.display(),
                s.name
            )));
        }
        chosen.push(s);
    }
    if chosen.is_empty() {
        return Err(EvalError::Input("--scenarios: nothing to evaluate".into()));
    }
    Ok(chosen)
}

/// The methods `spec` names: `classic` (every method without an RL agent: seconds), `rl` (the
/// RL agents: hours), `all`, or a comma-separated list.
pub fn select_methods(spec: &str) -> Result<Vec<Method>, EvalError> {
    match spec {
        "all" => return Ok(Method::ALL.to_vec()),
        "classic" => return Ok(Method::ALL.into_iter().filter(|m| m.rl().is_none()).collect()),
        "rl" => return Ok(Method::ALL.into_iter().filter(|m| m.rl().is_some()).collect()),
        _ => {}
    }
    let mut chosen: Vec<Method> = Vec::new();
    for name in spec.split(',').map(str::trim).filter(|s| !s.is_empty()) {
        let method = name.parse::<Method>().map_err(|_| {
            let hint = crate::check::did_you_mean(name, Method::ALL.iter().map(|m| m.name()));
            EvalError::Input(format!("--methods: unknown method {name:?}{hint}; choose from {}", Method::names()))
        })?;
        if chosen.contains(&method) {
            return Err(EvalError::Input(format!("--methods: {name} is named twice")));
        }
        chosen.push(method);
    }
    Ok(chosen)
}

/// Why the evaluation could not finish.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{0}")]
    Input(String),
    #[error("{0}")]
    Run(String),
}

fn write(path: &Path, text: &str) -> Result<(), EvalError> {
    if let Some(parent) = path.parent() {
        std::fs::create_dir_all(parent).map_err(|source| EvalError::Io { path: parent.into(), source })?;
    }
    std::fs::write(path, text).map_err(|source| EvalError::Io { path: path.into(), source })
}

/// Per scenario, per run: the events and the true probabilities.
pub struct Inputs {
    pub events: Vec<Vec<Arc<Vec<Vec<bool>>>>>,
    pub truth: Vec<Arc<Vec<Vec<f64>>>>,
}

impl Experiment {
    /// How every run is flown.
    pub fn setup(&self) -> runner::Setup {
        runner::Setup { flight: self.flight, vehicle: self.vehicle, calibration: self.calibration }
    }

    fn ids(&self) -> Vec<String> {
        self.route.points.iter().map(|p| p.id.clone()).collect()
    }

    /// Draws (or loads) every run's events and writes the scenarios and traces under `out`.
    pub fn inputs(&self, out: Option<&Path>) -> Result<Inputs, EvalError> {
        let ids = self.ids();
        let mut events = Vec::new();
        for s in &self.scenarios {
            s.validate_in(ids.len()).map_err(|e| EvalError::Input(format!("scenario {}: {e}", s.name)))?;
            let mut runs = Vec::with_capacity(self.runs);
            for r in 0..self.runs {
                let e = match &self.traces {
                    Some(dir) => traces::load(dir, s, r, &ids).map_err(EvalError::Input)?,
                    None => traces::draw(s, self.seed, r),
                };
                if let Some(out) = out {
                    let dir = out.join("traces");
                    traces::write(&dir, &s.name, r, &ids, &e)
                        .map_err(|source| EvalError::Io { path: traces::path(&dir, &s.name, r), source })?;
                }
                runs.push(Arc::new(e));
            }
            if let Some(out) = out {
                write(&out.join("scenarios").join(format!("{}.json", s.name)), &s.to_json())?;
            }
            events.push(runs);
        }
        let truth = self.scenarios.iter().map(|s| Arc::new(s.missions.clone())).collect();
        Ok(Inputs { events, truth })
    }

    /// Flies `methods` (with `params`) through every scenario and run; `out[s][m][r]`. Finished
    /// runs are kept under `saved/<scenario>/<method>/` when `saved` is given.
    pub fn fly(
        &self,
        inputs: &Inputs,
        methods: &[Method],
        params: &MethodParams,
        saved: Option<&Path>,
    ) -> Result<Vec<Vec<Vec<Vec<MissionOutcome>>>>, EvalError> {
        let jobs = self.jobs(inputs, methods, params, saved);
        let kept = match saved {
            Some(dir) if self.merge => Kept::Require(dir),
            Some(dir) if self.resume => Kept::Reuse(dir),
            _ => Kept::Ignore,
        };
        let flown = runner::run_all(&self.route, &self.setup(), &jobs, self.threads, kept).map_err(|e| match kept {
            // Nothing is flown in a merge: the error is a run missing.
            Kept::Require(_) => EvalError::Input(format!(
                "--merge: {e}; finish the shards that fly them, or leave out --merge to fly them here"
            )),
            _ => EvalError::Run(e),
        })?;
        let mut out: Vec<Vec<Vec<Vec<MissionOutcome>>>> =
            inputs.events.iter().map(|runs| methods.iter().map(|_| Vec::with_capacity(runs.len())).collect()).collect();
        for (job, outcome) in jobs.iter().zip(flown) {
            let m = methods.iter().position(|x| *x == job.method).unwrap_or(0);
            out[job.scenario][m].push(outcome);
        }
        Ok(out)
    }

    /// Every (scenario, method, run) to fly, in that order, kept under `saved` when given.
    fn jobs(&self, inputs: &Inputs, methods: &[Method], params: &MethodParams, saved: Option<&Path>) -> Vec<Job> {
        let mut jobs = Vec::new();
        for (s, runs) in inputs.events.iter().enumerate() {
            for m in methods {
                for (r, events) in runs.iter().enumerate() {
                    // Each run's agents are seeded from the run, whatever else runs beside them.
                    let mut params = params.clone();
                    params.seed = crate::seed::mission_seed(self.seed ^ 0xa6e7_5eed, r as u64 + 1);
                    let mut job = Job {
                        scenario: s,
                        run: r,
                        method: *m,
                        params,
                        events: events.clone(),
                        truth: inputs.truth[s].clone(),
                        saved: None,
                    };
                    if let Some(dir) = saved {
                        let path =
                            dir.join(&self.scenarios[s].name).join(m.name()).join(format!("run-{:02}.json", r + 1));
                        job.saved = Some((path, job.key(self.seed, &self.route, &self.setup())));
                    }
                    jobs.push(job);
                }
            }
        }
        jobs
    }

    /// The methods flown: the chosen ones and the reference.
    fn with_reference(&self) -> Vec<Method> {
        let mut methods = self.methods.clone();
        if !methods.contains(&Method::REFERENCE) {
            methods.push(Method::REFERENCE);
        }
        methods
    }

    /// Flies this shard's part of the runs into `<out>/runs` (reusing the kept ones with
    /// `resume`) and writes nothing else: the summary is the merge's (`--merge`), once every shard
    /// is done. The parts are dealt by expected cost ([`deal`]), so the shards take about as long.
    pub fn run_shard(&self, out: &Path, shard: Shard) -> Result<ShardDone, EvalError> {
        let inputs = self.inputs(None)?;
        let kept = out.join("runs");
        let jobs = self.jobs(&inputs, &self.with_reference(), &self.params, Some(&kept));
        let costs: Vec<f64> = jobs.iter().map(Job::expected_cost).collect();
        let dealt = deal(&costs, shard.n);
        let total: f64 = costs.iter().sum();
        let mine: Vec<Job> =
            jobs.iter().zip(&dealt).filter(|(_, s)| **s + 1 == shard.k).map(|(j, _)| j.clone()).collect();
        // A fold from +0: an empty shard's share is 0 %, not the -0 of an empty `sum`.
        let share = mine.iter().map(Job::expected_cost).fold(0.0, |a, c| a + c) / total.max(f64::MIN_POSITIVE);
        let reuse = if self.resume { Kept::Reuse(&kept) } else { Kept::Ignore };
        runner::run_all(&self.route, &self.setup(), &mine, self.threads, reuse).map_err(EvalError::Run)?;
        Ok(ShardDone { runs: mine.len(), of: jobs.len(), cost_share: share, kept })
    }

    /// Runs the whole evaluation and writes every output under `out`.
    pub fn run(&self, out: &Path) -> Result<Summary, EvalError> {
        let inputs = self.inputs(Some(out))?;
        let methods = self.with_reference();
        let flown = self.fly(&inputs, &methods, &self.params, Some(&out.join("runs")))?;
        let k = methods.iter().position(|m| *m == Method::REFERENCE).unwrap_or(0);
        let mut results = Vec::new();
        for (s, scenario) in self.scenarios.iter().enumerate() {
            let reference: Vec<&[MissionOutcome]> = flown[s][k].iter().map(Vec::as_slice).collect();
            let series: Vec<metrics::Series> = self
                .methods
                .iter()
                .map(|name| {
                    let m = methods.iter().position(|x| x == name).unwrap_or(0);
                    let runs: Vec<&[MissionOutcome]> = flown[s][m].iter().map(Vec::as_slice).collect();
                    metrics::series(name.name(), &runs, &reference)
                })
                .collect();
            let figures = series.iter().map(|x| (x.method.clone(), metrics::figures(x))).collect();
            results.push(ScenarioResult {
                scenario: scenario.name.clone(),
                description: scenario.description.clone(),
                missions: scenario.missions.len(),
                series,
                figures,
            });
        }
        let names: Vec<String> = self.methods.iter().map(|m| m.name().to_string()).collect();
        let mut summary = report::summary(self.seed, self.runs, &self.route.name, &names, &results);
        summary.replayed = self.traces.as_ref().map(|dir| dir.display().to_string());
        summary.vehicle = self.vehicle;
        summary.calibration = self.calibration;
        for r in &results {
            write(&out.join(format!("{}.csv", r.scenario)), &report::csv(r))?;
            let png = out.join("plots").join(format!("{}.png", r.scenario));
            if let Some(parent) = png.parent() {
                std::fs::create_dir_all(parent).map_err(|source| EvalError::Io { path: parent.into(), source })?;
            }
            if let Err(e) = plots::draw(&png, r) {
                tracing::warn!(scenario = %r.scenario, error = %e, "plot not drawn");
            }
        }
        write(&out.join("table.md"), &report::table(&summary))?;
        let json = serde_json::to_string_pretty(&summary).map_err(|e| EvalError::Run(e.to_string()))?;
        write(&out.join("summary.json"), &(json + "\n"))?;
        self.replace_manifest(out)?;
        Ok(summary)
    }

    /// What this run wrote under `out`, relative to it (the kept runs under `runs/` aside: a cache).
    fn outputs(&self) -> Vec<PathBuf> {
        let mut files: Vec<PathBuf> = ["table.md", "summary.json", MANIFEST].iter().map(PathBuf::from).collect();
        for s in &self.scenarios {
            files.push(format!("{}.csv", s.name).into());
            files.push(Path::new("plots").join(format!("{}.png", s.name)));
            files.push(Path::new("scenarios").join(format!("{}.json", s.name)));
            files.extend((0..self.runs).map(|r| traces::path(Path::new("traces"), &s.name, r)));
        }
        files
    }

    /// Writes `manifest.json` (what this run produced) and removes what the previous run's manifest
    /// listed and this run did not produce: a smaller run into the same `--out` would otherwise
    /// leave old CSVs, plots and traces beside the new summary. Files no manifest names are left
    /// alone.
    fn replace_manifest(&self, out: &Path) -> Result<(), EvalError> {
        let path = out.join(MANIFEST);
        let old: Vec<PathBuf> = std::fs::read_to_string(&path)
            .ok()
            .and_then(|text| serde_json::from_str::<Manifest>(&text).ok())
            .map(|m| m.produced)
            .unwrap_or_default();
        let produced = self.outputs();
        let text = serde_json::to_string_pretty(&Manifest { produced: produced.clone() })
            .map_err(|e| EvalError::Run(e.to_string()))?;
        write(&path, &(text + "\n"))?;
        for stale in old.iter().filter(|p| !produced.contains(p)) {
            // Only plain relative paths inside `out`, never the kept runs.
            let inside = stale.components().all(|c| matches!(c, std::path::Component::Normal(_)));
            if !inside || stale.starts_with("runs") {
                continue;
            }
            let file = out.join(stale);
            match std::fs::remove_file(&file) {
                Ok(()) => {
                    tracing::info!(file = %file.display(), "stale output of an earlier run removed");
                    if let Some(parent) = file.parent().filter(|p| *p != out) {
                        // An emptied trace folder goes too; a non-empty one stays.
                        let _ = std::fs::remove_dir(parent);
                    }
                }
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
                Err(source) => return Err(EvalError::Io { path: file, source }),
            }
        }
        Ok(())
    }
}

/// The list of outputs a run wrote under its `--out`.
const MANIFEST: &str = "manifest.json";

#[derive(serde::Serialize, serde::Deserialize)]
struct Manifest {
    produced: Vec<PathBuf>,
}

#[cfg(test)]
mod tests {
    use super::*;

    fn err<T: std::fmt::Debug>(r: Result<T, EvalError>) -> String {
        r.unwrap_err().to_string()
    }

    /// The deal balances cost, not count: one shard takes the two DQN runs' worth of cost while
    /// the others share the cheap runs, and each run is dealt once, the same way every time.
    #[test]
    fn shards_are_dealt_by_cost() {
        let mut costs = vec![100.0, 100.0, 100.0];
        costs.extend(std::iter::repeat_n(1.0, 300));
        let dealt = deal(&costs, 4);
        assert_eq!(dealt, deal(&costs, 4), "deterministic");
        let mut load = [0.0; 4];
        for (c, s) in costs.iter().zip(&dealt) {
            load[*s] += c;
        }
        // 600 of cost over 4 shards: 150 each, and no shard above the mean plus the largest run.
        assert_eq!(load.iter().sum::<f64>(), 600.0);
        assert!(load.iter().all(|&l| (149.0..=151.0).contains(&l)), "{load:?}");
        // Dealt in turn by count, three shards would take a heavy run each and the fourth none:
        // 175 against 75.
        let by_count = |k: usize| (0..costs.len()).filter(|i| i % 4 == k).map(|i| costs[i]).sum::<f64>();
        assert_eq!((by_count(0), by_count(3)), (175.0, 75.0));
        // More shards than runs: the extra ones get nothing.
        assert_eq!(deal(&[5.0, 1.0], 3), [0, 1]);
    }

    #[test]
    fn a_shard_is_k_of_n() {
        assert_eq!("2/4".parse::<Shard>(), Ok(Shard { k: 2, n: 4 }));
        assert_eq!(Shard { k: 2, n: 4 }.to_string(), "2/4");
        for bad in ["0/4", "5/4", "4", "a/b", "1/0", "1/10001", "-1/4"] {
            assert!(bad.parse::<Shard>().unwrap_err().contains("must be K/N"), "{bad}");
        }
    }

    #[test]
    fn a_method_named_twice_is_refused() {
        assert_eq!(err(select_methods("2bit, go,2bit")), "--methods: 2bit is named twice");
        assert_eq!(select_methods("2bit,go").unwrap(), [Method::TwoBit, Method::Go]);
        // The named sets: classic and rl split all between them.
        let (classic, rl) = (select_methods("classic").unwrap(), select_methods("rl").unwrap());
        assert!(classic.iter().all(|m| m.rl().is_none()) && rl.iter().all(|m| m.rl().is_some()));
        assert_eq!(classic.len() + rl.len(), Method::ALL.len());
        assert!(classic.contains(&Method::Bayes) && rl.contains(&Method::PpoFreshIndex));
    }

    #[test]
    fn two_scenarios_of_one_name_are_refused() {
        let (route, flight) = (study_route(), FlightModel::default());
        assert_eq!(
            err(select_scenarios("A-fast,A-fast", &[], &route, flight, 1)),
            "--scenarios: A-fast is named twice"
        );
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("mine.json");
        let builtin = select_scenarios("A-fast", &[], &route, flight, 1).unwrap().remove(0);
        std::fs::write(&file, builtin.to_json()).unwrap();
        let e = err(select_scenarios("study", std::slice::from_ref(&file), &route, flight, 1));
        assert!(
            e.starts_with(&format!("--scenario-file {}: name: \"A-fast\" is already taken", file.display())),
            "{e}"
        );
        let e = err(select_scenarios("none", &[file.clone(), file.clone()], &route, flight, 1));
        assert!(e.contains("is already taken"), "the same file twice: {e}");
        assert_eq!(select_scenarios("none", std::slice::from_ref(&file), &route, flight, 1).unwrap().len(), 1);
    }

    #[test]
    fn a_file_given_as_a_scenario_name_points_to_the_flag_for_files() {
        let (route, flight) = (study_route(), FlightModel::default());
        let e = err(select_scenarios("A-fast,mine.json", &[], &route, flight, 1));
        assert_eq!(e, "--scenarios: \"mine.json\" is a file; give a scenario file with --scenario-file mine.json");
    }
}
