//! The mission executor's control flow (docs/daemon.md#the-mission-loop) against the simulated vehicle: break-off and
//! return after a go, payload failures that are recorded but never learned from.

use std::pin::Pin;

use staygo_agent::calibration::Prediction;
use staygo_agent::clock::VirtualClock;
mod common;

use common::Scripted;
use staygo_agent::decision::Decision;
use staygo_agent::flight::FlightModel;
use staygo_agent::mission::fly_mission;
use staygo_agent::payload::sim::{EventSource, SimPayload};
use staygo_agent::payload::{Capture, Payload, PayloadError};
use staygo_agent::plan::{self, Route, Waypoint};
use staygo_agent::trace::EventTrace;
use staygo_agent::vehicle::sim::SimVehicle;

fn demo() -> Route {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/examples/demo3x3.json");
    plan::load(std::path::Path::new(path)).unwrap().route(None).unwrap()
}

fn block_on<F: std::future::Future>(f: F) -> F::Output {
    tokio::runtime::Builder::new_current_thread().build().unwrap().block_on(f)
}

#[test]
fn a_go_followed_by_an_event_breaks_off_flies_back_acts_and_goes_on() {
    use Decision::{Go, Stay};
    let route = demo();
    let clock = VirtualClock::new();
    let mut vehicle = SimVehicle::new(FlightModel::default(), clock.clone());
    let ids = route.points.iter().map(|p| p.id.clone()).collect();
    let events = vec![false, true, false, true, false, false, false, false, false];
    let trace = EventTrace { points: ids, missions: vec![events.clone()] };
    let mut payload = SimPayload::new(clock, route.timing, EventSource::Trace(trace));
    let mut method = Scripted::new(vec![Stay, Go, Go, Stay, Go, Go, Go, Go, Go]);
    let report = block_on(fly_mission(
        &route,
        &Prediction::uncalibrated(FlightModel::default()),
        &mut vehicle,
        &mut payload,
        &mut method,
        1,
    ))
    .unwrap();

    assert!(method.ended);
    assert_eq!(method.feedback.len(), 9);
    assert_eq!((report.stays(), report.goes(), report.events(), report.returns()), (2, 7, 2, 1));
    assert!(report.points[1].returned && !report.points[3].returned);
    // Went at r1c2, had an event: the drone left it, was sent back before reaching r1c3, came back,
    // acted there (actT = 10 s), then left again.
    let p = &report.points[1];
    assert!(p.left_s - p.arrived_s > 1.0 + 10.0 + 13.2 + 10.0 - 1e-6, "{p:?}");
    let track: Vec<(&str, &str)> = vehicle.track().iter().map(|t| (t.what, t.target.as_str())).collect();
    let at = track.iter().position(|&s| s == ("goto", "r1c3")).unwrap();
    assert_eq!(&track[at..at + 4], [("goto", "r1c3"), ("goto", "r1c2"), ("arrive", "r1c2"), ("goto", "r1c3")]);
    assert_eq!(track.last(), Some(&("landed", "land")));
}

/// The simulated payload, but processing at one point fails.
struct FailingAt {
    inner: SimPayload,
    point: usize,
}

impl Payload for FailingAt {
    type Processing = Pin<Box<dyn Future<Output = Result<bool, PayloadError>> + Send>>;
    fn begin_mission(&mut self, mission: u64) -> Result<(), PayloadError> {
        self.inner.begin_mission(mission)
    }
    async fn sense(&mut self, point: usize, at: &Waypoint) -> Result<Capture, PayloadError> {
        self.inner.sense(point, at).await
    }
    fn start_processing(&mut self, point: usize, capture: Capture) -> Self::Processing {
        if point == self.point {
            Box::pin(async { Err(PayloadError::NoEvents("detector crashed".into())) })
        } else {
            self.inner.start_processing(point, capture)
        }
    }
    async fn act(&mut self, point: usize, at: &Waypoint) -> Result<(), PayloadError> {
        self.inner.act(point, at).await
    }
}

#[test]
fn failed_processing_is_recorded_not_learned_from_and_the_mission_goes_on() {
    let route = demo();
    let clock = VirtualClock::new();
    let mut vehicle = SimVehicle::new(FlightModel::default(), clock.clone());
    let source = EventSource::Probabilities { p: vec![1.0; 9], seed: 1 };
    let mut payload = FailingAt { inner: SimPayload::new(clock, route.timing, source), point: 4 };
    let mut method = Scripted::new(vec![Decision::Go; 9]);
    let report = block_on(fly_mission(
        &route,
        &Prediction::uncalibrated(FlightModel::default()),
        &mut vehicle,
        &mut payload,
        &mut method,
        1,
    ))
    .unwrap();
    assert_eq!(method.feedback.len(), 8);
    assert!(method.feedback.iter().all(|&(i, _, e)| i != 4 && e));
    assert_eq!(report.points[4].event, None);
    assert_eq!(report.points[4].payload_error.as_deref(), Some("process: detector crashed"));
    assert!(!report.points[4].returned);
    assert_eq!(report.returns(), 8);
}

/// The executor times each leg whose arrival it waits for right away, and each fly-back, against
/// a vehicle slower than the model; a go without an event is not timed (its arrival may come
/// while processing is awaited).
#[test]
fn legs_and_fly_backs_are_timed_beside_what_the_model_and_the_calibration_predicted() {
    use Decision::{Go, Stay};
    use staygo_agent::calibration::{LegKind, TimeScale};
    use staygo_agent::vehicle::sim::SimFlight;
    let route = demo();
    let model = FlightModel::default();
    let real = FlightModel { cruise_speed: 3.2, acceleration: 1.5, climb_rate: 2.0, descent_rate: 1.0, ..model };
    let sluggish = SimFlight { flight: Some(real), arrival_hold_s: 3.0, battery_s: 0.0 };
    let clock = VirtualClock::new();
    let mut vehicle = SimVehicle::new(model, clock.clone()).flying_as(&sluggish);
    let ids = route.points.iter().map(|p| p.id.clone()).collect();
    let events = vec![false, true, false, false, false, false, false, false, false];
    let trace = EventTrace { points: ids, missions: vec![events] };
    let mut payload = SimPayload::new(clock, route.timing, EventSource::Trace(trace));
    let mut method = Scripted::new(vec![Stay, Go, Go, Stay, Go, Go, Go, Go, Go]);
    let scale = TimeScale { leg: 1.5, ret: 1.3, take_off: 1.2, landing: 1.1 };
    let prediction = Prediction { flight: model, scale };
    let report = block_on(fly_mission(&route, &prediction, &mut vehicle, &mut payload, &mut method, 1)).unwrap();

    let timed: Vec<(LegKind, &str)> = report.legs.iter().map(|l| (l.kind, l.to.as_str())).collect();
    let ids: Vec<&str> = route.points.iter().map(|p| p.id.as_str()).collect();
    assert_eq!(
        timed,
        [
            (LegKind::TakeOff, route.home.id.as_str()),
            (LegKind::Leg, ids[0]),     // from home, after the take-off
            (LegKind::Leg, ids[1]),     // after the stay at the first point
            (LegKind::FlyBack, ids[1]), // the go at the second point found an event
            (LegKind::Leg, ids[2]),     // after the action there
            (LegKind::Leg, ids[4]),     // after the stay at the fourth; the go at the third is not timed
            (LegKind::Landing, route.home.id.as_str()),
        ]
    );
    let (up, down) = (&report.legs[0], &report.legs[6]);
    let alt = route.altitude;
    assert_eq!((up.model_s, up.measured_s), (model.takeoff_t(alt), real.takeoff_t(alt)));
    assert_eq!((down.model_s, down.measured_s), (model.land_t(alt), real.land_t(alt)));
    assert!((up.predicted_s - 1.2 * up.model_s).abs() < 1e-9 && (down.predicted_s - 1.1 * down.model_s).abs() < 1e-9);
    let first_leg = route.home.enu.distance(route.points[0].enu);
    let expected = [first_leg, route.leg_after(0), route.leg_after(1), route.leg_after(1), route.leg_after(3)];
    let proc_t = route.timing.proc_t;
    for (leg, distance) in report.legs[1..6].iter().zip(expected) {
        assert!((leg.distance_m - distance).abs() < 1e-9, "{leg:?}");
        let (model_s, real_s, k) = match leg.kind {
            LegKind::Leg => (model.rest_to_rest_t(distance), real.rest_to_rest_t(distance), scale.leg),
            // Sent back when processing reported, proc_t after it left.
            LegKind::FlyBack => (model.ret_t(distance, proc_t), real.ret_t(distance, proc_t), scale.ret),
            other => panic!("{other:?} between the take-off and the landing"),
        };
        assert!((leg.model_s - model_s).abs() < 1e-9, "{leg:?}");
        assert!((leg.predicted_s - k * model_s).abs() < 1e-9, "{leg:?}");
        assert!((leg.measured_s - (real_s + 3.0)).abs() < 1e-9, "{leg:?}: the real flight and the hold");
        assert!(leg.measured_s > leg.model_s * 1.2, "{leg:?}");
    }
    assert_eq!(report.scale, scale);
    // Processing is timed at every point (the simulated payload takes procT).
    assert!(report.points.iter().all(|p| p.proc_s.is_some_and(|s| (s - proc_t).abs() < 1e-9)), "{:?}", report.points);
    // The mission time predicted for what was decided and found, with the calibration.
    let decisions: Vec<Decision> = report.decisions().into_iter().map(Option::unwrap).collect();
    let found: Vec<bool> = report.points.iter().map(|p| p.event.unwrap()).collect();
    let predicted = staygo_agent::time_model::predicted_mission_time(&route, &prediction, &decisions, &found);
    assert_eq!(report.predicted_time_s, Some(predicted));
    assert!(predicted > staygo_agent::time_model::mission_time(&route, &model, &decisions, &found));
}
