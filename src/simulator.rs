//! The simulator (ARCHITECTURE.md): the agent's missions flown against the simulated vehicle and payload,
//! in virtual time, learning and keeping state exactly as on a drone. `staygo-agent --autopilot
//! sim` is this function with the configuration and a printer for the summaries.

use crate::agent::{Agent, AgentError};
use crate::clock::VirtualClock;
use crate::config::Config;
use crate::mission::{Flown, MissionReport};
use crate::payload::sim::{self, EventSource, SimInputError, SimPayload};
use crate::plan::Route;
use crate::shutdown::Shutdown;
use crate::trace::{EventTrace, TraceError};
use crate::vehicle::sim::SimVehicle;

/// Why the simulator could not fly.
#[derive(Debug, thiserror::Error)]
pub enum SimulatorError {
    #[error(transparent)]
    Trace(#[from] TraceError),
    #[error(transparent)]
    Input(#[from] SimInputError),
    #[error(transparent)]
    Agent(#[from] AgentError),
    /// A method that needs the true probabilities, given a trace that has none.
    #[error(
        "--method {0}: needs the true event probabilities, which an event trace does not have (use --event-prob or --prob-map)"
    )]
    NoTruth(&'static str),
    /// A trace shorter than the missions this run would fly.
    #[error(
        "{file}: events for missions 1 to {has}, but this run flies missions {first} to {last} (missions are counted across runs, from the state in {state})"
    )]
    TraceTooShort { file: String, has: usize, first: u64, last: u64, state: String },
}

/// Where the simulated payload's events come from, per the configuration.
pub fn event_source(config: &Config, route: &Route) -> Result<EventSource, SimulatorError> {
    if let Some(path) = &config.sim.events {
        let trace = EventTrace::load(path)?;
        let ids: Vec<String> = route.points.iter().map(|p| p.id.clone()).collect();
        sim::check_trace(path, &trace, &ids)?;
        return Ok(EventSource::Trace(trace));
    }
    let p = match &config.sim.prob_map {
        Some(path) => sim::load_prob_map(path, route.points.len())?,
        None => vec![config.sim.event_prob; route.points.len()],
    };
    Ok(EventSource::Probabilities { p, seed: config.sim.seed })
}

/// Flies `config.agent.missions` missions of `route` (0: until `shutdown` is requested), calling
/// `on_mission` with each mission's report.
pub async fn run(
    config: &Config,
    route: Route,
    shutdown: &mut Shutdown,
    mut on_mission: impl FnMut(&MissionReport),
) -> Result<(), SimulatorError> {
    let source = event_source(config, &route)?;
    let method = config.agent.method;
    if method.needs_truth() && source.truth().is_none() {
        return Err(SimulatorError::NoTruth(method.name()));
    }
    let timing = route.timing;
    let mut agent =
        Agent::open(route, config.flight, method, &config.methods, source.truth(), &config.agent.state_dir)?;
    agent.calibrate_with(config.calibration);
    agent.battery_with(config.battery);
    if let (EventSource::Trace(trace), Some(path)) = (&source, &config.sim.events) {
        // Missions count across runs, so a trace that was long enough last time may not be now.
        let first = agent.next_mission();
        let last = config.agent.mission_count().map_or(first, |n| first + n - 1);
        if trace.missions.len() < last as usize {
            return Err(SimulatorError::TraceTooShort {
                file: path.display().to_string(),
                has: trace.missions.len(),
                first,
                last,
                state: config.agent.state_dir.display().to_string(),
            });
        }
    }
    let mut flown = 0;
    while config.agent.mission_count().is_none_or(|n| flown < n) && shutdown.requested().is_none() {
        // A fresh vehicle on the ground and a clock at zero per mission: a mission's timings do
        // not depend on how many missions this run flew before it.
        let clock = VirtualClock::new();
        let mut vehicle = SimVehicle::new(config.flight, clock.clone()).flying_as(&config.sim.vehicle);
        let mut payload = SimPayload::new(clock, timing, source.clone());
        // A simulated mission takes microseconds: a stop is honoured between missions.
        let flight = agent.fly(&mut vehicle, &mut payload, config.mavlink.abort_action, &mut Shutdown::never()).await?;
        // A flight that landed for the battery is not a mission: the next, on a fresh vehicle
        // (a full battery), continues it.
        let Flown::Done(report) = flight else { continue };
        on_mission(&report);
        flown += 1;
    }
    Ok(())
}
