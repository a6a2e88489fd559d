//! Runs every (scenario, run, method) through the real mission loop against the simulated vehicle
//! and payload — no shortcut implementation of the mission — in parallel over a fixed number of
//! threads. Results come back in job order, so they do not depend on the number of threads.

use std::sync::Arc;

use indicatif::{ProgressBar, ProgressStyle};
use rayon::prelude::*;

use crate::clock::VirtualClock;
use crate::decision::{self, Decision, Geometry, MethodParams};
use crate::flight::FlightModel;
use crate::mission;
use crate::payload::sim::{EventSource, SimPayload};
use crate::plan::Route;
use crate::vehicle::sim::SimVehicle;

/// One mission as the evaluation sees it.
#[derive(Debug, Clone, PartialEq)]
pub struct MissionOutcome {
    pub time_s: f64,
    /// Per point: what the method decided (`None` where it could not decide).
    pub decisions: Vec<Option<Decision>>,
}

/// One run of a method through a scenario's missions.
#[derive(Debug, Clone)]
pub struct Job {
    pub scenario: usize,
    pub run: usize,
    pub method: String,
    pub params: MethodParams,
    pub events: Arc<Vec<Vec<bool>>>,
    pub truth: Arc<Vec<Vec<f64>>>,
}

/// Flies every mission of `job` with a fresh method, learning from mission to mission.
pub fn fly(route: &Route, flight: FlightModel, job: &Job) -> Result<Vec<MissionOutcome>, String> {
    let mut method =
        decision::by_name(&job.method, Geometry::from_route(route, flight), &job.params).map_err(|e| e.to_string())?;
    let runtime = tokio::runtime::Builder::new_current_thread().build().map_err(|e| e.to_string())?;
    let missions = job.events.len();
    let mut outcomes = Vec::with_capacity(missions);
    for k in 1..=missions as u64 {
        let clock = VirtualClock::new();
        let mut vehicle = SimVehicle::new(flight, clock.clone());
        let source = EventSource::Replay { events: job.events.clone(), truth: job.truth.clone() };
        let mut payload = SimPayload::new(clock, route.timing, source);
        let report = runtime
            .block_on(mission::fly_mission(route, &mut vehicle, &mut payload, method.as_mut(), k))
            .map_err(|e| format!("{} mission {k}: {e}", job.method))?;
        outcomes.push(MissionOutcome { time_s: report.mission_time_s, decisions: report.decisions() });
    }
    Ok(outcomes)
}

/// Runs `jobs` on `threads` threads with a progress bar on a terminal; results in job order.
pub fn run_all(
    route: &Route,
    flight: FlightModel,
    jobs: &[Job],
    threads: usize,
) -> Result<Vec<Vec<MissionOutcome>>, String> {
    let bar = ProgressBar::new(jobs.len() as u64);
    bar.set_style(
        ProgressStyle::with_template("{elapsed_precise} [{bar:40}] {pos}/{len} runs, {eta} left")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    let pool = rayon::ThreadPoolBuilder::new().num_threads(threads.max(1)).build().map_err(|e| e.to_string())?;
    let results: Vec<Result<Vec<MissionOutcome>, String>> = pool.install(|| {
        jobs.par_iter()
            .map(|job| {
                let r = fly(route, flight, job);
                bar.inc(1);
                r
            })
            .collect()
    });
    bar.finish_and_clear();
    results.into_iter().collect()
}
