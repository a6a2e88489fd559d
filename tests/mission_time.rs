//! The simulated mission, flown by the real mission executor, takes exactly docs/methods.md#the-mission-and-its-time's closed-form
//! mission time, for any geometry, timing, decisions and events.

use proptest::prelude::*;

use staygo_agent::calibration::Prediction;
use staygo_agent::check::Validate;
use staygo_agent::clock::VirtualClock;
mod common;

use common::Scripted;
use staygo_agent::decision::Decision;
use staygo_agent::decision::go_slow::SlowSpeed;
use staygo_agent::flight::FlightModel;
use staygo_agent::geo::{Enu, LocalFrame};
use staygo_agent::mission::fly_mission;
use staygo_agent::payload::sim::{EventSource, SimPayload};
use staygo_agent::plan::{GeoPoint, PlanFile, PlanPoint, Route, Timing};
use staygo_agent::time_model;
use staygo_agent::trace::EventTrace;
use staygo_agent::vehicle::sim::SimVehicle;

fn route(offsets: &[(f64, f64)], altitude: f64, timing: Timing) -> Route {
    let frame = LocalFrame::new(47.4, 8.5);
    let points = offsets
        .iter()
        .map(|&(e, n)| {
            let (lat, lon) = frame.to_lat_lon(Enu::new(e, n, 0.0));
            PlanPoint { id: None, lat, lon, alt: None }
        })
        .collect();
    let plan = PlanFile {
        name: "prop".into(),
        home: Some(GeoPoint { lat: 47.4, lon: 8.5, alt: None }),
        altitude,
        timing,
        points,
    };
    plan.validate().expect("generated plan is valid");
    plan.route(None).expect("has a home")
}

fn fly(route: &Route, flight: FlightModel, decisions: Vec<Decision>, events: Vec<bool>) -> f64 {
    let clock = VirtualClock::new();
    let mut vehicle = SimVehicle::new(flight, clock.clone());
    let ids = route.points.iter().map(|p| p.id.clone()).collect();
    let trace = EventTrace { points: ids, missions: vec![events] };
    let mut payload = SimPayload::new(clock, route.timing, EventSource::Trace(trace));
    let mut method = Scripted::new(decisions);
    let rt = tokio::runtime::Builder::new_current_thread().build().expect("runtime");
    let report = rt
        .block_on(fly_mission(route, &Prediction::uncalibrated(flight), &mut vehicle, &mut payload, &mut method, 1))
        .expect("mission flies");
    report.mission_time_s
}

/// Stay, go, or go slowly at a fraction of the cruise speed (resolved once the speed is drawn).
fn decision() -> impl Strategy<Value = (Decision, f64)> {
    prop_oneof![Just((Decision::Stay, 0.0)), Just((Decision::Go, 0.0)), (0.05..0.95f64).prop_map(|f| (Decision::Go, f))]
}

fn resolve((d, fraction): (Decision, f64), cruise_speed: f64) -> Decision {
    match SlowSpeed::from_m_s(fraction * cruise_speed) {
        Some(v) if fraction > 0.0 => Decision::GoSlow(v),
        _ => d,
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(300))]

    #[test]
    fn simulated_time_equals_the_closed_form(
        offsets in prop::collection::vec((-400.0..400.0f64, -400.0..400.0f64), 1..12),
        outcome in prop::collection::vec((decision(), any::<bool>()), 12),
        altitude in 5.0..60.0f64,
        sense_t in 0.0..5.0f64,
        proc_t in 0.5..60.0f64,
        act_t in 0.0..20.0f64,
        cruise_speed in 1.0..12.0f64,
        acceleration in 0.5..5.0f64,
    ) {
        let timing = Timing { sense_t, proc_t, act_t };
        let flight = FlightModel { cruise_speed, acceleration, ..FlightModel::default() };
        let r = route(&offsets, altitude, timing);
        let n = offsets.len();
        let decisions: Vec<Decision> = outcome[..n].iter().map(|o| resolve(o.0, cruise_speed)).collect();
        let events: Vec<bool> = outcome[..n].iter().map(|o| o.1).collect();
        let expected = time_model::mission_time(&r, &flight, &decisions, &events);
        let simulated = fly(&r, flight, decisions, events);
        prop_assert!(
            ((simulated - expected) / expected).abs() < 1e-6,
            "simulated {simulated} s, closed form {expected} s"
        );
    }
}

#[test]
fn the_study_leg_hand_computed() {
    // Home, one point 50 m north, back: take-off 8 s, 14.1 s out, sense 1 s, go with an event:
    // procT 10 + retT 13.2 + actT 10, then 14.1 s home and 40/3 s landing.
    let r = route(&[(0.0, 50.0)], 20.0, Timing::default());
    let t = fly(&r, FlightModel::default(), vec![Decision::Go], vec![true]);
    let expected = 8.0 + 14.1 + 1.0 + 10.0 + 13.2 + 10.0 + 14.1 + 40.0 / 3.0;
    assert!((t - expected).abs() < 1e-6, "{t} vs {expected}");
    // The same point, stay without an event: sense 1 + procT 10.
    let t = fly(&r, FlightModel::default(), vec![Decision::Stay], vec![false]);
    assert!((t - (8.0 + 14.1 + 11.0 + 14.1 + 40.0 / 3.0)).abs() < 1e-6);
}

#[test]
fn a_go_whose_processing_outlasts_the_leg_waits_at_the_next_point() {
    // Points 10 m apart: the 10 m leg takes 4.1 s, procT 10 s, so the drone hovers 5.9 s there.
    let r = route(&[(0.0, 50.0), (0.0, 60.0)], 20.0, Timing::default());
    let flight = FlightModel::default();
    let go = fly(&r, flight, vec![Decision::Go, Decision::Stay], vec![false, false]);
    let stay = fly(&r, flight, vec![Decision::Stay, Decision::Stay], vec![false, false]);
    // Staying costs procT, then the leg; going costs max(leg, procT) = procT: it saves only the leg.
    assert!((stay - go - 4.1).abs() < 1e-6, "go {go} s, stay {stay} s");
}

#[test]
fn a_slow_go_hand_computed() {
    // The study leg gone at 2 m/s: without an event at home 4.6 s later than at 4 m/s (18.7 s for the
    // 50 m); with one, back after 7.4 s instead of 13.2 (see flight.rs).
    let r = route(&[(0.0, 50.0)], 20.0, Timing::default());
    let slow = Decision::GoSlow(SlowSpeed::from_m_s(2.0).unwrap());
    let t = fly(&r, FlightModel::default(), vec![slow], vec![false]);
    let expected = 8.0 + 14.1 + 1.0 + 18.7 + 40.0 / 3.0;
    assert!((t - expected).abs() < 1e-6, "{t} vs {expected}");
    let t = fly(&r, FlightModel::default(), vec![slow], vec![true]);
    let expected = 8.0 + 14.1 + 1.0 + 10.0 + 7.4 + 10.0 + 14.1 + 40.0 / 3.0;
    assert!((t - expected).abs() < 1e-6, "{t} vs {expected}");
}
