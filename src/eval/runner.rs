//! Runs every (scenario, run, method) through the real mission loop against the simulated vehicle
//! and payload — no shortcut implementation of the mission — in parallel over a fixed number of
//! threads. Results come back in job order, so they do not depend on the number of threads.
//!
//! Each finished run is also written to `<out>/runs/<scenario>/<method>/run-NN.json` with a key
//! naming everything it was flown from (version, seed, run, method, and a digest of the parameters,
//! flight model, plan, events and probabilities). With `--resume` an experiment that was stopped
//! reuses the runs whose key matches and flies only the rest.

use std::io::{IsTerminal, Write};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

#[cfg(feature = "research")]
use indicatif::{ProgressBar, ProgressStyle};
#[cfg(feature = "research")]
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::calibration::{Calibration, CalibrationParams, Prediction};
use crate::clock::VirtualClock;
use crate::decision::go_slow::SlowSpeed;
use crate::decision::{Decision, Geometry, Method, MethodParams};
use crate::flight::FlightModel;
use crate::mission;
use crate::payload::sim::{EventSource, SimPayload};
use crate::plan::Route;
use crate::vehicle::sim::{SimFlight, SimVehicle};

/// One mission as the evaluation sees it.
#[derive(Debug, Clone, PartialEq)]
pub struct MissionOutcome {
    pub time_s: f64,
    /// Per point: what the method decided (`None` where it could not decide).
    pub decisions: Vec<Option<Decision>>,
}

/// How every run is flown: the flight model the methods assume, how the simulated vehicle really
/// flies, and whether the decisions use the calibration of that model by flying
/// (docs/calibration.md).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Setup {
    pub flight: FlightModel,
    pub vehicle: SimFlight,
    pub calibration: Option<CalibrationParams>,
}

impl Setup {
    /// The study's: the vehicle flies the model, and nothing is calibrated.
    pub fn study(flight: FlightModel) -> Setup {
        Setup { flight, vehicle: SimFlight::default(), calibration: None }
    }
}

/// One run of a method through a scenario's missions.
#[derive(Debug, Clone)]
pub struct Job {
    pub scenario: usize,
    pub run: usize,
    pub method: Method,
    pub params: MethodParams,
    pub events: Arc<Vec<Vec<bool>>>,
    pub truth: Arc<Vec<Vec<f64>>>,
    /// Where the finished run is kept, and what it must have been flown from to be reused.
    pub saved: Option<(PathBuf, RunKey)>,
}

/// Everything a kept run's outcomes depend on, as data: a run is reused only if its file holds
/// exactly this key. The inputs too large to keep (the events, the probabilities) are in it as the
/// SHA-256 of their canonical JSON. The key does not cover the code: after changing a method,
/// delete its kept runs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunKey {
    /// The key's own format, raised when its fields change.
    pub format: u32,
    pub version: String,
    pub seed: u64,
    pub run: usize,
    pub method: Method,
    /// The flown method's own parameters ([`Method::parameters`]).
    pub parameters: serde_json::Value,
    pub flight: FlightModel,
    /// How the simulated vehicle flew, when not as `flight` (absent from the study's keys).
    #[serde(default, skip_serializing_if = "SimFlight::is_model")]
    pub vehicle: SimFlight,
    /// The calibration, when the decisions used one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub calibration: Option<CalibrationParams>,
    /// The plan: its points' fingerprint, home, altitude and timing.
    pub plan: serde_json::Value,
    pub events_sha256: String,
    pub truth_sha256: String,
}

/// The SHA-256 of a value's canonical JSON (serde_json writes struct fields in order and map
/// keys sorted), in hex.
pub fn sha256_of<T: Serialize + ?Sized>(value: &T) -> String {
    use sha2::Digest as _;
    let bytes = serde_json::to_vec(value).unwrap_or_default();
    sha2::Sha256::digest(&bytes).iter().map(|b| format!("{b:02x}")).collect()
}

impl Job {
    /// A rough cost of flying this run, in seconds of one core of this machine, for the progress
    /// line's estimate of the time left.
    pub fn expected_cost(&self) -> f64 {
        self.method.cost_per_mission(&self.params) * self.events.len() as f64
    }

    /// The key of this run's kept file.
    pub fn key(&self, seed: u64, route: &Route, setup: &Setup) -> RunKey {
        RunKey {
            format: 2,
            version: env!("CARGO_PKG_VERSION").to_string(),
            seed,
            run: self.run,
            method: self.method,
            parameters: self.method.parameters(&self.params),
            flight: setup.flight,
            vehicle: setup.vehicle,
            calibration: setup.calibration,
            plan: serde_json::json!({
                "fingerprint": route.fingerprint_hex(),
                "home": [route.home.lat, route.home.lon],
                "altitude": route.altitude,
                "timing": route.timing,
            }),
            events_sha256: sha256_of(&*self.events),
            truth_sha256: sha256_of(&*self.truth),
        }
    }
}

/// A finished run on disk.
#[derive(Serialize, Deserialize)]
struct SavedRun {
    key: RunKey,
    missions: Vec<SavedMission>,
}

/// A mission with its decisions as one letter a point: `S` stay, `G` go, `-` none, and a slow go as
/// `g` with its speed in m/s and a `;` (`g2.5;`).
#[derive(Serialize, Deserialize)]
struct SavedMission {
    time_s: f64,
    decisions: String,
}

impl SavedMission {
    fn new(m: &MissionOutcome) -> SavedMission {
        let mut decisions = String::with_capacity(m.decisions.len());
        for d in &m.decisions {
            match d {
                Some(Decision::Stay) => decisions.push('S'),
                Some(Decision::Go) => decisions.push('G'),
                Some(Decision::GoSlow(v)) => decisions.push_str(&format!("g{};", v.m_s())),
                None => decisions.push('-'),
            }
        }
        SavedMission { time_s: m.time_s, decisions }
    }

    fn outcome(&self) -> Option<MissionOutcome> {
        let mut decisions = Vec::new();
        let mut rest = self.decisions.as_str();
        while let Some(c) = rest.chars().next() {
            rest = &rest[1..];
            decisions.push(match c {
                'S' => Some(Decision::Stay),
                'G' => Some(Decision::Go),
                '-' => None,
                'g' => {
                    let (speed, after) = rest.split_once(';')?;
                    rest = after;
                    Some(Decision::GoSlow(SlowSpeed::from_m_s(speed.parse().ok()?)?))
                }
                _ => return None,
            });
        }
        Some(MissionOutcome { time_s: self.time_s, decisions })
    }
}

/// The run saved at `path` if its key is `key`; anything else (another key, a key of an older
/// format, an unreadable file) is flown again.
fn load_saved(path: &Path, key: &RunKey) -> Option<Vec<MissionOutcome>> {
    let text = crate::files::read_text(path, crate::files::limit::STATE).ok()?;
    let saved: SavedRun = serde_json::from_str(&text).ok()?;
    if saved.key != *key {
        return None;
    }
    saved.missions.iter().map(SavedMission::outcome).collect()
}

/// Writes a finished run through a temporary file and a rename, so that a kill never leaves half a
/// run that looks whole.
fn save(path: &Path, key: &RunKey, missions: &[MissionOutcome]) -> Result<(), String> {
    let fail = |e: std::io::Error| format!("{}: {e}", path.display());
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(fail)?;
    }
    let json = serde_json::to_string(&SavedRun {
        key: key.clone(),
        missions: missions.iter().map(SavedMission::new).collect(),
    })
    .map_err(|e| format!("{}: {e}", path.display()))?;
    let tmp = path.with_extension("json.tmp");
    std::fs::write(&tmp, json + "\n").map_err(fail)?;
    std::fs::rename(&tmp, path).map_err(fail)
}

/// Flies every mission of `job` with a fresh method, learning from mission to mission (and, if the
/// setup says so, calibrating the flight model from mission to mission).
pub fn fly(route: &Route, setup: &Setup, job: &Job) -> Result<Vec<MissionOutcome>, String> {
    let flight = setup.flight;
    let truth = EventSource::Replay { events: job.events.clone(), truth: job.truth.clone() }.truth();
    let geometry = Geometry::from_route(route, flight);
    let mut method = match truth {
        Some(truth) => job.method.build_with_truth(geometry, &job.params, truth),
        None => job.method.build(geometry, &job.params),
    }
    .map_err(|e| e.to_string())?;
    let runtime = tokio::runtime::Builder::new_current_thread().build().map_err(|e| e.to_string())?;
    let missions = job.events.len();
    let mut outcomes = Vec::with_capacity(missions);
    let mut calibration = Calibration::new();
    for k in 1..=missions as u64 {
        let clock = VirtualClock::new();
        let mut vehicle = SimVehicle::new(flight, clock.clone()).flying_as(&setup.vehicle);
        let source = EventSource::Replay { events: job.events.clone(), truth: job.truth.clone() };
        let mut payload = SimPayload::new(clock, route.timing, source);
        let scale = setup.calibration.map(|params| calibration.scale(&params)).unwrap_or_default();
        let prediction = Prediction { flight, scale };
        let report = runtime
            .block_on(mission::fly_mission(route, &prediction, &mut vehicle, &mut payload, method.as_mut(), k))
            .map_err(|e| format!("{} mission {k}: {e}", job.method))?;
        if let Some(params) = &setup.calibration {
            calibration.add(&report.legs, params);
        }
        outcomes.push(MissionOutcome { time_s: report.mission_time_s, decisions: report.decisions() });
    }
    Ok(outcomes)
}

/// Seconds of one core per mission, per method and scenario, timed here on samples
/// ([`sample_costs`]): what the estimate and the time left are weighed with.
#[derive(Debug, Clone, Default)]
pub struct Costs {
    per_mission: std::collections::HashMap<(Method, usize), f64>,
}

impl Costs {
    /// The cost of flying `job`: its method's timed cost per mission in its scenario (or in
    /// another scenario, or the method's rough constant) times its missions.
    pub fn of(&self, job: &Job) -> f64 {
        let timed = self
            .per_mission
            .get(&(job.method, job.scenario))
            .or_else(|| self.per_mission.iter().find(|((m, _), _)| *m == job.method).map(|(_, c)| c));
        match timed {
            Some(c) => c * job.events.len() as f64,
            None => job.expected_cost(),
        }
    }
}

/// Missions of an RL sample: each is one short re-training.
const RL_SAMPLE_MISSIONS: usize = 3;

/// One run's missions.
type Run = Vec<MissionOutcome>;

/// What [`sample_costs`] found: the costs, and the runs it flew whole (a classic method's
/// sample is its first run in a scenario), by their index in the jobs, so they are not flown again.
pub struct Sampled {
    pub costs: Costs,
    pub flown: Vec<(usize, Vec<MissionOutcome>)>,
}

/// Times a sample of every method among `jobs[i]` for `i` in `todo` on `threads` threads, so that
/// the samples run as the runs will, with every core busy. A method without an RL agent flies its
/// first run in each scenario whole (its cost may grow with the missions it has seen); an RL agent
/// flies its first missions once with a short re-training ([`Method::timing_sample`]), scaled up
/// to the real one.
pub fn sample_costs(route: &Route, setup: &Setup, jobs: &[Job], todo: &[usize], threads: usize) -> Sampled {
    // (index of the job, the sample to fly when it is not the job itself, missions, factor)
    let mut samples: Vec<(usize, Option<Job>, usize, f64)> = Vec::new();
    for &i in todo {
        let job = &jobs[i];
        let rl = job.method.rl().is_some();
        let known =
            samples.iter().any(|&(s, ..)| jobs[s].method == job.method && (rl || jobs[s].scenario == job.scenario));
        if known {
            continue;
        }
        if rl {
            let (params, factor) = job.method.timing_sample(&job.params);
            let missions = RL_SAMPLE_MISSIONS.min(job.events.len());
            let events = Arc::new(job.events[..missions].to_vec());
            samples.push((i, Some(Job { params, events, saved: None, ..job.clone() }), missions, factor));
        } else {
            samples.push((i, None, job.events.len(), 1.0));
        }
    }
    let time = |(i, sample, missions, factor): &(usize, Option<Job>, usize, f64)| {
        let job = sample.as_ref().unwrap_or(&jobs[*i]);
        let started = Instant::now();
        // A sample that fails costs its rough constant: the run itself will say why.
        let flown = fly(route, setup, job).ok()?;
        let per = started.elapsed().as_secs_f64() / (*missions).max(1) as f64 * factor;
        Some(((job.method, job.scenario), per, sample.is_none().then_some((*i, flown))))
    };
    #[cfg(feature = "research")]
    let timed: Vec<_> = match rayon::ThreadPoolBuilder::new().num_threads(threads.max(1)).build() {
        Ok(pool) => pool.install(|| samples.par_iter().map(time).collect()),
        Err(_) => samples.iter().map(time).collect(),
    };
    #[cfg(not(feature = "research"))]
    let timed: Vec<_> = {
        let _ = threads;
        samples.iter().map(time).collect()
    };
    let mut sampled = Sampled { costs: Costs::default(), flown: Vec::new() };
    for (key, per, whole) in timed.into_iter().flatten() {
        sampled.costs.per_mission.insert(key, per);
        sampled.flown.extend(whole);
    }
    sampled
}

/// What [`run_all`] does with the runs kept in a folder.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kept<'a> {
    /// Fly every run (and keep it).
    Ignore,
    /// Reuse the runs kept here with a matching key, fly the rest (`--resume`).
    Reuse(&'a Path),
    /// Every run must be kept here: fly nothing (`--merge`).
    Require(&'a Path),
}

/// Runs `jobs` on `threads` threads; results in job order. Progress goes to standard error: a bar
/// on a terminal, otherwise (under `nohup`, a service, CI) a line at most once a minute and at the
/// end, so a multi-hour run does not stay silent. With [`Kept::Reuse`], jobs whose run is saved with
/// a matching key are not flown again, and it says how many at the start; with [`Kept::Require`],
/// a run not kept is an error that says how many and names the first.
pub fn run_all(
    route: &Route,
    setup: &Setup,
    jobs: &[Job],
    threads: usize,
    kept: Kept<'_>,
) -> Result<Vec<Vec<MissionOutcome>>, String> {
    let reused: Vec<Option<Vec<MissionOutcome>>> = jobs
        .iter()
        .map(|job| match &job.saved {
            Some((path, key)) if kept != Kept::Ignore => load_saved(path, key),
            _ => None,
        })
        .collect();
    let count = reused.iter().flatten().count();
    let to_fly = jobs.len() - count;
    if let Kept::Require(dir) = kept
        && let Some(first) = jobs.iter().zip(&reused).find(|(_, r)| r.is_none()).map(|(job, _)| job)
    {
        let path = first.saved.as_ref().map(|(p, _)| p.display().to_string()).unwrap_or_default();
        return Err(format!(
            "{to_fly} of {} runs are not kept in {} for these arguments (first: {path})",
            jobs.len(),
            dir.display()
        ));
    }
    if let Kept::Reuse(dir) | Kept::Require(dir) = kept {
        let line = format!("resuming: {count} of {} runs reused from {}, {to_fly} to fly", jobs.len(), dir.display());
        let _ = writeln!(std::io::stderr().lock(), "{line}");
    }
    let todo: Vec<usize> = (0..jobs.len()).filter(|&i| reused[i].is_none()).collect();
    let Sampled { costs, flown: sampled } = if todo.is_empty() {
        Sampled { costs: Costs::default(), flown: Vec::new() }
    } else {
        sample_costs(route, setup, jobs, &todo, threads)
    };
    let cost: f64 = todo.iter().map(|&i| costs.of(&jobs[i])).sum();
    // The runs the samples flew whole are flown: kept and counted below like the others.
    let mut presampled: Vec<Option<Vec<MissionOutcome>>> = vec![None; jobs.len()];
    for (i, missions) in sampled {
        presampled[i] = Some(missions);
    }
    let lines = Progress::new(to_fly, cost, !std::io::stderr().is_terminal());
    if to_fly > 0 {
        let _ = writeln!(std::io::stderr().lock(), "{}", estimate_line(to_fly, cost, threads));
    }
    // The bar counts expected cost (milliseconds of one core), not runs: its time left is then
    // weighted as the line's is, where one DQN run costs as much as thousands of 2bit runs.
    #[cfg(feature = "research")]
    let (bar, flown) = {
        let bar = ProgressBar::new((cost * 1000.0).ceil() as u64);
        bar.set_style(
            ProgressStyle::with_template("{elapsed_precise} [{bar:40}] {msg}, {eta} left")
                .unwrap_or_else(|_| ProgressStyle::default_bar())
                .progress_chars("=> "),
        );
        bar.set_message(format!("0/{to_fly} runs"));
        (bar, std::sync::atomic::AtomicUsize::new(0))
    };
    let each = |((job, reused), sampled): ((&Job, Option<Run>), Option<Run>)| {
        if let Some(missions) = reused {
            return Ok(missions);
        }
        let missions = match sampled {
            Some(missions) => missions,
            None => fly(route, setup, job)?,
        };
        if let Some((path, key)) = &job.saved {
            save(path, key, &missions)?;
        }
        #[cfg(feature = "research")]
        {
            let n = flown.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
            bar.set_message(format!("{n}/{to_fly} runs"));
            bar.inc((costs.of(job) * 1000.0) as u64);
        }
        lines.one_more(costs.of(job));
        Ok(missions)
    };
    #[cfg(feature = "research")]
    let results: Vec<Result<Vec<MissionOutcome>, String>> = {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads.max(1)).build().map_err(|e| e.to_string())?;
        let results = pool.install(|| jobs.par_iter().zip(reused).zip(presampled).map(each).collect());
        bar.finish_and_clear();
        results
    };
    // Without `research` (no rayon): one job after another, whatever `threads` says.
    #[cfg(not(feature = "research"))]
    let results: Vec<Result<Vec<MissionOutcome>, String>> = {
        let _ = threads;
        jobs.iter().zip(reused).zip(presampled).map(each).collect()
    };
    results.into_iter().collect()
}

/// Progress as plain lines, for a standard error that is not a terminal (where the bar draws
/// nothing).
struct Progress {
    on: bool,
    total: usize,
    /// The runs' summed [`Job::expected_cost`]: the time left is estimated from the share of it
    /// done, since one DQN run costs as much as thousands of 2bit runs.
    cost: f64,
    started: Instant,
    /// Runs flown, their summed cost, and when the last line was written.
    state: Mutex<(usize, f64, Instant)>,
}

impl Progress {
    /// How often a line is written at most.
    const EVERY: Duration = Duration::from_secs(60);

    fn new(total: usize, cost: f64, on: bool) -> Progress {
        let now = Instant::now();
        Progress { on, total, cost, started: now, state: Mutex::new((0, 0.0, now)) }
    }

    /// One more run flown, of `cost`.
    fn one_more(&self, cost: f64) {
        if !self.on {
            return;
        }
        let Ok(mut state) = self.state.lock() else { return };
        state.0 += 1;
        state.1 += cost;
        let (done, now) = (state.0, Instant::now());
        if done < self.total && now.duration_since(state.2) < Self::EVERY {
            return;
        }
        state.2 = now;
        let elapsed = now.duration_since(self.started).as_secs_f64();
        let left = time_left(elapsed, state.1, self.cost);
        // A full disk or a closed pipe must not stop the experiment: the line is only news.
        let _ = writeln!(std::io::stderr().lock(), "{}", progress_line(done, self.total, elapsed, left));
    }
}

/// The time left when `done` of `total` expected cost took `elapsed_s`.
fn time_left(elapsed_s: f64, done: f64, total: f64) -> f64 {
    if done > 0.0 { elapsed_s / done * (total - done).max(0.0) } else { 0.0 }
}

fn hms(s: f64) -> String {
    let s = s.round() as u64;
    format!("{}:{:02}:{:02}", s / 3600, s / 60 % 60, s % 60)
}

/// Before flying: `to fly: 480 runs, about 1:02:10 on 2 threads (from samples timed here)`.
fn estimate_line(runs: usize, cost_s: f64, threads: usize) -> String {
    let threads = threads.max(1);
    let per = if threads == 1 { "1 thread".to_string() } else { format!("{threads} threads") };
    let what = if runs == 1 { "1 run".to_string() } else { format!("{runs} runs") };
    format!("to fly: {what}, about {} on {per} (from samples timed here)", hms(cost_s / threads as f64))
}

/// `runs: 12/480 flown (2.5 %), 0:10:03 elapsed, about 6:31:58 left`.
fn progress_line(done: usize, total: usize, elapsed_s: f64, left_s: f64) -> String {
    let pct = 100.0 * done as f64 / total.max(1) as f64;
    format!("runs: {done}/{total} flown ({pct:.1} %), {} elapsed, about {} left", hms(elapsed_s), hms(left_s))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_estimate_before_flying_shares_the_cost_among_the_threads() {
        assert_eq!(
            estimate_line(480, 7460.0, 2),
            "to fly: 480 runs, about 1:02:10 on 2 threads (from samples timed here)"
        );
        assert_eq!(estimate_line(1, 5.0, 1), "to fly: 1 run, about 0:00:05 on 1 thread (from samples timed here)");
    }

    #[test]
    fn the_time_left_follows_the_expected_cost_not_the_run_count() {
        let job = |method: &str, missions: usize| Job {
            scenario: 0,
            run: 0,
            method: method.parse().unwrap(),
            params: MethodParams::default(),
            events: Arc::new(vec![vec![false]; missions]),
            truth: Arc::new(vec![vec![0.5]; missions]),
            saved: None,
        };
        let (dqn, fresh, ppo, two_bit) = (job("dqn", 40), job("dqn-fresh", 40), job("ppo", 40), job("2bit", 40));
        assert_eq!(dqn.expected_cost(), fresh.expected_cost());
        assert!((dqn.expected_cost() - 100.0).abs() < 1e-9, "2.5 s per mission");
        assert!((ppo.expected_cost() - 5.8).abs() < 1e-9, "0.145 s per mission");
        assert!(two_bit.expected_cost() * 1000.0 < ppo.expected_cost());
        // A DQN run took 100 s and a PPO run is left: about 6 s, not another 100.
        let total = dqn.expected_cost() + ppo.expected_cost();
        assert!((time_left(100.0, dqn.expected_cost(), total) - 5.8).abs() < 1e-9);
        assert_eq!(time_left(0.0, 0.0, total), 0.0);
    }

    #[test]
    fn a_progress_line_gives_the_count_the_share_and_the_times() {
        assert_eq!(
            progress_line(12, 480, 603.0, 23_518.4),
            "runs: 12/480 flown (2.5 %), 0:10:03 elapsed, about 6:31:58 left"
        );
        assert_eq!(progress_line(3, 3, 59.6, 0.0), "runs: 3/3 flown (100.0 %), 0:01:00 elapsed, about 0:00:00 left");
    }

    #[test]
    fn saved_missions_read_back_exactly() {
        let slow = |v: f64| Some(Decision::GoSlow(SlowSpeed::from_m_s(v).unwrap()));
        let m = MissionOutcome {
            time_s: 1234.5678901234,
            decisions: vec![Some(Decision::Stay), slow(2.5), None, Some(Decision::Go), slow(0.01), slow(3.33)],
        };
        let saved = SavedMission::new(&m);
        assert_eq!(saved.decisions, "Sg2.5;-Gg0.01;g3.33;");
        assert_eq!(saved.outcome(), Some(m));
        for bad in ["SX", "g2.5", "gfast;", "g0;"] {
            assert_eq!(SavedMission { time_s: 1.0, decisions: bad.into() }.outcome(), None, "{bad}");
        }
    }
}
