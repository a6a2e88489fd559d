//! Missions longer than one battery (docs/battery.md): the reserve check before each point, and a
//! mission flown in several flights — the same points, none twice, learned from once, across a
//! restart between the flights.

mod common;

use std::path::Path;

use common::Scripted;
use staygo_agent::agent::Agent;
use staygo_agent::battery::BatteryParams;
use staygo_agent::calibration::Prediction;
use staygo_agent::clock::VirtualClock;
use staygo_agent::decision::{Decision, Method, MethodParams};
use staygo_agent::flight::FlightModel;
use staygo_agent::mission::{
    BatteryPlan, Flown, Progress, fly_flight, take_off_check, worst_case_flight_to, worst_case_from,
};
use staygo_agent::payload::sim::{EventSource, SimPayload};
use staygo_agent::plan::{self, Route};
use staygo_agent::shutdown::Shutdown;
use staygo_agent::vehicle::AbortAction;
use staygo_agent::vehicle::sim::{SimFlight, SimVehicle};

fn demo() -> Route {
    plan::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/demo3x3.json")).unwrap().route(None).unwrap()
}

/// A battery of `battery_s` seconds of flight, and what the drone does with it.
fn vehicle(clock: &VirtualClock, battery_s: f64) -> SimVehicle {
    SimVehicle::new(FlightModel::default(), clock.clone()).flying_as(&SimFlight { battery_s, ..SimFlight::default() })
}

/// One flight of `route` from `progress`, every point a go with an event at the third.
fn flight(route: &Route, battery_s: f64, reserve_pct: f64, progress: Progress) -> (Flown, Scripted) {
    let clock = VirtualClock::new();
    let mut v = vehicle(&clock, battery_s);
    let events: Vec<bool> = (0..route.points.len()).map(|i| i == 2).collect();
    let ids = route.points.iter().map(|p| p.id.clone()).collect();
    let trace = staygo_agent::trace::EventTrace { points: ids, missions: vec![events] };
    let mut payload = SimPayload::new(clock, route.timing, EventSource::Trace(trace));
    let mut method = Scripted::new(vec![Decision::Go; route.points.len()]);
    let plan = BatteryPlan { reserve_pct, drain_pct_s: 100.0 / battery_s };
    let prediction = Prediction::uncalibrated(FlightModel::default());
    let rt = tokio::runtime::Builder::new_current_thread().build().unwrap();
    let flown =
        rt.block_on(fly_flight(route, &prediction, Some(plan), &mut v, &mut payload, &mut method, progress)).unwrap();
    (flown, method)
}

/// At each point the loop asks whether the battery covers the worst case from there and leaves
/// the reserve. Exactly at the boundary it flies on; a hair beyond it, that point is the flight's
/// last: a stay, though the method said go, then home.
#[test]
fn a_point_is_the_flights_last_exactly_when_the_worst_case_would_eat_into_the_reserve() {
    let route = demo();
    let battery_s = 2000.0;
    // With no reserve, the whole route in one flight: the arrival times give the battery at each point.
    let (Flown::Done(whole), _) = flight(&route, battery_s, 0.0, Progress::new(1, Default::default())) else {
        panic!("a 2000 s battery flies the demo plan at once")
    };
    assert_eq!(whole.flights.len(), 1);
    let prediction = Prediction::uncalibrated(FlightModel::default());
    // What would be left after the worst case from each point checked (all but the last).
    let slack: Vec<f64> = (0..route.points.len() - 1)
        .map(|i| {
            let left = 100.0 * (1.0 - whole.points[i].arrived_s / battery_s);
            left - 100.0 / battery_s * worst_case_from(&route, &prediction, i)
        })
        .collect();
    let (tight, &boundary) = slack.iter().enumerate().min_by(|a, b| a.1.total_cmp(b.1)).unwrap();
    assert!(tight > 0 && slack[..tight].iter().all(|&s| s > boundary + 1e-6), "{slack:?}");

    let (Flown::Done(at), _) = flight(&route, battery_s, boundary - 1e-9, Progress::new(1, Default::default())) else {
        panic!("at the boundary the flight goes on")
    };
    assert!(at.points.iter().all(|p| p.decision == Some(Decision::Go) && !p.battery_stay));

    let (Flown::Landed(beyond), method) =
        flight(&route, battery_s, boundary + 1e-9, Progress::new(1, Default::default()))
    else {
        panic!("a hair beyond the boundary the flight ends")
    };
    assert_eq!(beyond.points.len(), tight + 1, "the points up to the tight one flown");
    let last = &beyond.points[tight];
    assert_eq!((last.decision, last.battery_stay), (Some(Decision::Stay), true));
    assert_eq!(method.feedback.last().map(|f| (f.0, f.1)), Some((tight, Decision::Stay)), "learned as flown: a stay");
    assert!(!method.ended, "the mission is not over");
    let f = &beyond.flights[0];
    assert_eq!((f.first_point, f.last_point), (0, tight));
    let (start, end) = (f.battery_start_pct.unwrap(), f.battery_end_pct.unwrap());
    assert_eq!(start, 100.0);
    assert!(end > boundary, "landed above the reserve: {end:.2} % against {boundary:.2} %");
    // The last leg flown is the tight point → home, and then the landing.
    let legs: Vec<&str> = beyond.legs.iter().rev().take(2).map(|l| l.to.as_str()).collect();
    assert_eq!(legs, [route.home.id.as_str(), route.home.id.as_str()]);

    // The next flight takes off again and flies the rest, never a point flown before.
    let (Flown::Done(rest), method) = flight(&route, battery_s, boundary + 1e-9, beyond) else {
        panic!("a full battery finishes the mission")
    };
    assert!(method.ended);
    assert_eq!(method.feedback.iter().map(|f| f.0).collect::<Vec<_>>(), (tight + 1..9).collect::<Vec<_>>());
    assert_eq!(rest.points.len(), 9);
    assert_eq!(rest.flights.len(), 2);
    assert_eq!((rest.flights[1].first_point, rest.flights[1].last_point), (tight + 1, 8));
    let flown: f64 = rest.flights.iter().map(|f| f.time_s).sum();
    assert!((rest.mission_time_s - flown).abs() < 1e-9);
    assert!(rest.mission_time_s > whole.mission_time_s, "two flights cost a landing and a take-off");
    // Times count from the mission's start, the flights back to back.
    assert!(rest.points.windows(2).all(|w| w[0].arrived_s < w[1].arrived_s));
}

/// A flight may take off only if the battery covers the take-off, the leg to its first point and
/// the worst case from there above the reserve: exactly at that boundary it may, a hair beyond
/// it not; with no plan or no reading there is nothing to check.
#[test]
fn a_battery_that_cannot_fly_the_first_point_and_back_is_refused_before_take_off() {
    let route = demo();
    let prediction = Prediction::uncalibrated(FlightModel::default());
    let need = worst_case_flight_to(&route, &prediction, 2);
    let drain_pct_s = 0.2;
    let boundary = 100.0 - drain_pct_s * need;
    let check = |reserve_pct: f64, pct: Option<f64>| {
        take_off_check(&route, &prediction, Some(BatteryPlan { reserve_pct, drain_pct_s }), pct, 2)
    };
    assert_eq!(check(boundary, Some(100.0)), Ok(()));
    let e = check(boundary + 1e-9, Some(100.0)).unwrap_err();
    let expected = format!("100 % left cannot fly to {} and back with the", route.points[2].id);
    assert!(e.starts_with(&expected) && e.ends_with("swap the battery"), "{e}");
    assert_eq!(check(99.0, None), Ok(()), "no reading, no check");
    assert_eq!(take_off_check(&route, &prediction, None, Some(1.0), 2), Ok(()), "no plan, no check");
}

/// The agent flies a mission in as many flights as the battery needs, learning once; a restart
/// between two flights continues it, and the learned state is the one an agent that never stopped
/// would have.
#[test]
fn a_mission_in_several_flights_is_learned_once_and_survives_a_restart_between_them() {
    let route = demo();
    let sim = SimFlight { battery_s: 300.0, ..SimFlight::default() };
    let battery = BatteryParams { endurance_s: 300.0, reserve_pct: 20.0, ..BatteryParams::default() };
    let source = EventSource::Probabilities { p: vec![0.5; 9], seed: 3 };
    let open = |dir: &Path| {
        let mut agent =
            Agent::open(route.clone(), FlightModel::default(), Method::Perceptron, &MethodParams::default(), None, dir)
                .unwrap();
        agent.battery_with(battery);
        agent
    };
    let fly = |agent: &mut Agent| {
        let clock = VirtualClock::new();
        let mut v = SimVehicle::new(FlightModel::default(), clock.clone()).flying_as(&sim);
        let mut payload = SimPayload::new(clock, route.timing, source.clone());
        let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
        rt.block_on(agent.fly(&mut v, &mut payload, AbortAction::Rtl, &mut Shutdown::never())).unwrap()
    };

    // Straight through: flights until two missions are done.
    let straight = tempfile::tempdir().unwrap();
    let mut agent = open(straight.path());
    let mut outcomes = Vec::new();
    while outcomes.iter().filter(|f| matches!(f, Flown::Done(_))).count() < 2 {
        outcomes.push(fly(&mut agent));
        assert!(outcomes.len() < 20, "no progress");
    }
    let Flown::Done(first) = outcomes.iter().find(|f| matches!(f, Flown::Done(_))).unwrap() else { unreachable!() };
    assert!(first.flights.len() >= 2, "a 300 s battery cannot fly the 9 points at once: {:?}", first.flights);
    assert_eq!(first.mission, 1);
    let ids: Vec<&str> = first.points.iter().map(|p| p.id.as_str()).collect();
    assert_eq!(ids, route.points.iter().map(|p| p.id.as_str()).collect::<Vec<_>>(), "every point once, in order");
    for pair in first.flights.windows(2) {
        assert_eq!(pair[1].first_point, pair[0].last_point + 1, "the next flight starts at the next point");
    }
    assert_eq!(agent.missions_completed(), 2);
    let log = std::fs::read_to_string(agent.store().log_file()).unwrap();
    assert_eq!(log.lines().count(), 2, "one record per mission, not per flight");
    let record: serde_json::Value = serde_json::from_str(log.lines().next().unwrap()).unwrap();
    assert_eq!(record["flights"].as_array().map(Vec::len), Some(first.flights.len()), "the log records the flights");
    assert!(agent.calibration().drains.0.len() >= 2, "each flight measured the drain");
    let drain = agent.calibration().drains.estimate(&battery);
    assert!((drain - 1.0 / 3.0).abs() < 1e-9, "100 % in 300 s: {drain}");
    let straight_state = std::fs::read_to_string(agent.store().state_file()).unwrap();
    drop(agent);

    // The same, stopping the agent after every flight that landed for the battery.
    let restarted = tempfile::tempdir().unwrap();
    let mut done = 0;
    let mut flights = 0;
    while done < 2 {
        let mut agent = open(restarted.path());
        if flights > 0 && done == 0 {
            assert!(agent.progress().is_some(), "the mission between flights was kept");
            assert_eq!(agent.next_mission(), 2, "its number is taken");
        }
        match fly(&mut agent) {
            Flown::Done(_) => done += 1,
            Flown::Landed(_) => assert!(agent.store().progress_file().exists()),
        }
        flights += 1;
        assert!(flights < 20, "no progress");
    }
    assert_eq!(flights, outcomes.len());
    let agent = open(restarted.path());
    assert!(agent.progress().is_none() && !agent.store().progress_file().exists());
    assert_eq!(std::fs::read_to_string(agent.store().state_file()).unwrap(), straight_state);
    let replayed_log = std::fs::read_to_string(agent.store().log_file()).unwrap();
    let strip = |l: &str| {
        let mut v: serde_json::Value = serde_json::from_str(l).unwrap();
        v.as_object_mut().unwrap().remove("finished_unix_s");
        v
    };
    let (a, b): (Vec<_>, Vec<_>) = (log.lines().map(strip).collect(), replayed_log.lines().map(strip).collect());
    assert_eq!(a, b, "the same records, flights and all");
}

/// A battery that cannot fly the next point and back is refused before take-off, and the mission
/// waits as it was: nothing logged, nothing lost, the same number; a better battery continues it.
#[test]
fn a_refused_take_off_keeps_the_mission_between_flights() {
    let route = demo();
    let dir = tempfile::tempdir().unwrap();
    let mut agent =
        Agent::open(route.clone(), FlightModel::default(), Method::TwoBit, &MethodParams::default(), None, dir.path())
            .unwrap();
    let battery = BatteryParams { endurance_s: 300.0, reserve_pct: 20.0, ..BatteryParams::default() };
    agent.battery_with(battery);
    let sim = SimFlight { battery_s: 300.0, ..SimFlight::default() };
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
    let fly = |agent: &mut Agent| {
        let clock = VirtualClock::new();
        let mut v = SimVehicle::new(FlightModel::default(), clock.clone()).flying_as(&sim);
        let source = EventSource::Probabilities { p: vec![0.5; 9], seed: 3 };
        let mut payload = SimPayload::new(clock, route.timing, source);
        let flown = rt.block_on(agent.fly(&mut v, &mut payload, AbortAction::Rtl, &mut Shutdown::never()));
        (flown, v.track().len())
    };
    let (Ok(Flown::Landed(landed)), _) = fly(&mut agent) else { panic!("a 300 s battery lands before the end") };
    // A reserve no battery can keep: refused, before arming.
    agent.battery_with(BatteryParams { reserve_pct: 90.0, ..battery });
    let (refused, track) = fly(&mut agent);
    let e = refused.unwrap_err().to_string();
    assert!(e.starts_with("mission 1 not flown: battery: 100 % left cannot fly to"), "{e}");
    assert_eq!(track, 0, "the vehicle was never commanded");
    assert_eq!(agent.progress(), Some(&landed), "the mission waits as it was");
    assert!(!agent.store().in_flight_file().exists());
    assert_eq!(std::fs::read_to_string(agent.store().log_file()).unwrap_or_default(), "", "nothing logged");
    agent.battery_with(battery);
    for flight in 2.. {
        assert!(flight < 10, "no progress");
        match fly(&mut agent).0.unwrap() {
            Flown::Landed(_) => continue,
            Flown::Done(report) => {
                assert_eq!(report.mission, 1);
                assert_eq!(report.points.len(), 9);
                break;
            }
        }
    }
}
