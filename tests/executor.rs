//! The mission executor's control flow (docs/daemon.md#the-mission-loop) against the simulated vehicle: break-off and
//! return after a go, payload failures that are recorded but never learned from.

use std::pin::Pin;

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
    let report = block_on(fly_mission(&route, &mut vehicle, &mut payload, &mut method, 1)).unwrap();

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
    let report = block_on(fly_mission(&route, &mut vehicle, &mut payload, &mut method, 1)).unwrap();
    assert_eq!(method.feedback.len(), 8);
    assert!(method.feedback.iter().all(|&(i, _, e)| i != 4 && e));
    assert_eq!(report.points[4].event, None);
    assert_eq!(report.points[4].payload_error.as_deref(), Some("process: detector crashed"));
    assert!(!report.points[4].returned);
    assert_eq!(report.returns(), 8);
}
