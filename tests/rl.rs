//! The RL agents as decision methods: their whole state survives a save/load between missions
//! (a daemon restarted between missions continues exactly where it was), training is deterministic
//! for a seed, and they learn the stationary cases.

use std::path::Path;

use staygo_agent::calibration::Prediction;
use staygo_agent::clock::VirtualClock;
use staygo_agent::decision::{self, Decision, DecisionMethod, Geometry, MethodParams};
use staygo_agent::flight::FlightModel;
use staygo_agent::mission::fly_mission;
use staygo_agent::payload::sim::{EventSource, SimPayload};
use staygo_agent::plan::{self, Route};
use staygo_agent::vehicle::sim::SimVehicle;

fn study() -> Route {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/grid9x9.json");
    plan::load(&path).unwrap().route(None).unwrap()
}

/// Real hyper-parameters, fewer timesteps (the experiment uses the real counts).
fn params(scale: u64) -> MethodParams {
    let mut p = MethodParams { seed: 11, ..MethodParams::default() };
    p.dqn.timesteps = 2_000 * scale;
    p.dqn.target_update_interval = 1_000;
    p.a2c.timesteps = 1_000 * scale;
    p.ppo.timesteps = 1_024 * scale;
    p.ppo.n_steps = 256;
    p
}

/// Flies missions `from..=to` with events at probability `p`, returning each mission's decisions.
fn fly(route: &Route, method: &mut dyn DecisionMethod, from: u64, to: u64, p: f64) -> Vec<Vec<Decision>> {
    let rt = tokio::runtime::Builder::new_current_thread().build().unwrap();
    let source = EventSource::Probabilities { p: vec![p; route.points.len()], seed: 5 };
    (from..=to)
        .map(|k| {
            let clock = VirtualClock::new();
            let mut vehicle = SimVehicle::new(FlightModel::default(), clock.clone());
            let mut payload = SimPayload::new(clock, route.timing, source.clone());
            let report = rt
                .block_on(fly_mission(
                    route,
                    &Prediction::uncalibrated(FlightModel::default()),
                    &mut vehicle,
                    &mut payload,
                    method,
                    k,
                ))
                .unwrap();
            report.decisions().into_iter().map(|d| d.unwrap()).collect()
        })
        .collect()
}

#[test]
fn a_restart_between_missions_continues_exactly() {
    let route = study();
    let geometry = Geometry::from_route(&route, FlightModel::default());
    for name in ["dqn", "a2c", "ppo", "dqn-fresh", "a2c-fresh", "ppo-fresh", "dqn-reload"] {
        let p = params(1);
        let mut straight = decision::Method::build(name.parse().unwrap(), geometry.clone(), &p).unwrap();
        let all = fly(&route, straight.as_mut(), 1, 3, 0.3);

        let mut first = decision::Method::build(name.parse().unwrap(), geometry.clone(), &p).unwrap();
        let mut split = fly(&route, first.as_mut(), 1, 1, 0.3);
        let saved = serde_json::to_string(&first.save().unwrap()).unwrap();
        drop(first);
        let mut restarted = decision::Method::build(name.parse().unwrap(), geometry.clone(), &p).unwrap();
        restarted.load(serde_json::from_str(&saved).unwrap()).unwrap();
        split.extend(fly(&route, restarted.as_mut(), 2, 3, 0.3));
        assert_eq!(all, split, "{name}: decisions differ after a save/load");
        assert_eq!(straight.save().unwrap(), restarted.save().unwrap(), "{name}: states differ");
        assert!(all[0].iter().all(|&d| d == Decision::Stay), "{name}: untrained agents stay");
    }
}

#[test]
fn training_is_deterministic_for_a_seed_and_differs_between_seeds() {
    let route = study();
    let geometry = Geometry::from_route(&route, FlightModel::default());
    for name in ["dqn", "a2c", "ppo"] {
        let run = |seed: u64| {
            let p = MethodParams { seed, ..params(1) };
            let mut m = decision::Method::build(name.parse().unwrap(), geometry.clone(), &p).unwrap();
            fly(&route, m.as_mut(), 1, 2, 0.5);
            m.save().unwrap()
        };
        assert_eq!(run(1), run(1), "{name}");
        assert_ne!(run(1), run(2), "{name}");
    }
}

#[test]
fn the_agents_learn_to_go_when_events_are_rare_and_to_stay_when_frequent() {
    let route = study();
    let geometry = Geometry::from_route(&route, FlightModel::default());
    for name in ["dqn", "a2c", "ppo"] {
        for (p_event, expected) in [(0.2, Decision::Go), (0.8, Decision::Stay)] {
            let mut m = decision::Method::build(name.parse().unwrap(), geometry.clone(), &params(10)).unwrap();
            let decisions = fly(&route, m.as_mut(), 1, 4, p_event);
            let last = decisions.last().unwrap();
            let agree = last.iter().filter(|&&d| d == expected).count();
            // Trained on the last outcomes, an agent disagrees where the coin fell the other way;
            // the majority must follow the probability.
            assert!(agree >= 50, "{name} at p = {p_event}: {agree}/81 {expected:?}");
        }
    }
}
