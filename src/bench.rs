//! Benchmarks behind `staygo-agent bench`: per-mission re-training time and `decide()` latency of a
//! method, on the study's 81-point plan, one core, through the real mission loop. Speed is shown
//! here, never asserted in tests.

use std::time::Instant;

use crate::clock::VirtualClock;
use crate::decision::{Decision, DecisionError, DecisionMethod, Geometry, Method, MethodParams, MissionBrief};
use crate::flight::FlightModel;
use crate::mission;
use crate::payload::sim::{EventSource, SimPayload};
use crate::plan::Route;
use crate::vehicle::sim::SimVehicle;

/// Wraps a method and times its calls.
struct Timed {
    inner: Box<dyn DecisionMethod>,
    train_s: Vec<f64>,
    decide_s: Vec<f64>,
}

impl DecisionMethod for Timed {
    fn name(&self) -> &'static str {
        self.inner.name()
    }
    fn mission_begin(&mut self, brief: &MissionBrief) -> Result<(), DecisionError> {
        self.inner.mission_begin(brief)
    }
    fn decide(&mut self, point: usize, proc_t: f64) -> Decision {
        let t = Instant::now();
        let d = self.inner.decide(point, proc_t);
        self.decide_s.push(t.elapsed().as_secs_f64());
        d
    }
    fn feedback(&mut self, point: usize, decision: Decision, event: bool) {
        self.inner.feedback(point, decision, event);
    }
    fn mission_end(&mut self) {
        let t = Instant::now();
        self.inner.mission_end();
        self.train_s.push(t.elapsed().as_secs_f64());
    }
    fn save(&self) -> Result<serde_json::Value, DecisionError> {
        self.inner.save()
    }
    fn load(&mut self, state: serde_json::Value) -> Result<(), DecisionError> {
        self.inner.load(state)
    }
}

/// What a benchmark measured, seconds.
#[derive(Debug, Clone)]
pub struct Timings {
    pub train_s: Vec<f64>,
    pub decide_s: Vec<f64>,
    /// FNV-1a of the learned state after the last mission (its JSON): the same on every machine
    /// and build for a deterministic method, so a faster kernel can be checked to change no bit.
    pub state_digest: u64,
}

/// Why a benchmark could not run: each cause says itself.
#[derive(Debug, thiserror::Error)]
pub enum BenchError {
    #[error(transparent)]
    Method(#[from] DecisionError),
    #[error(transparent)]
    Runtime(#[from] std::io::Error),
    #[error(transparent)]
    Mission(#[from] mission::MissionError),
    #[error(transparent)]
    State(#[from] serde_json::Error),
}

/// Flies `missions` missions of `route` with events at probability `p` everywhere, timing `method`.
pub fn run(
    route: &Route,
    flight: FlightModel,
    method: Method,
    params: &MethodParams,
    missions: u64,
    p: f64,
) -> Result<Timings, BenchError> {
    let source = EventSource::Probabilities { p: vec![p; route.points.len()], seed: 1 };
    let geometry = Geometry::from_route(route, flight);
    let inner = match source.truth() {
        Some(truth) => method.build_with_truth(geometry, params, truth),
        None => method.build(geometry, params),
    }?;
    let mut timed = Timed { inner, train_s: Vec::new(), decide_s: Vec::new() };
    let runtime = tokio::runtime::Builder::new_current_thread().build()?;
    for k in 1..=missions {
        let clock = VirtualClock::new();
        let mut vehicle = SimVehicle::new(flight, clock.clone());
        let mut payload = SimPayload::new(clock, route.timing, source.clone());
        let prediction = crate::calibration::Prediction::uncalibrated(flight);
        runtime.block_on(mission::fly_mission(route, &prediction, &mut vehicle, &mut payload, &mut timed, k))?;
    }
    let state = serde_json::to_string(&timed.save()?)?;
    Ok(Timings {
        train_s: timed.train_s,
        decide_s: timed.decide_s,
        state_digest: crate::plan::fnv1a64(state.as_bytes()),
    })
}

/// Median and maximum.
pub fn median_max(xs: &[f64]) -> (f64, f64) {
    (crate::eval::metrics::median(xs), xs.iter().copied().fold(0.0, f64::max))
}
