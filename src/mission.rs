//! The mission executor: docs/daemon.md#the-mission-loop's control logic (the paper's Algorithm 1), written once.
//!
//! It is generic over the three seams — [`Vehicle`], [`Payload`] and [`DecisionMethod`] — and knows
//! nothing of MAVLink, files or learning. It reads like the pseudo-code it implements.
//!
//! It also times what it flies, for the calibration (docs/calibration.md): each leg whose arrival
//! it waits for as soon as it leaves (after a stay, an action, a failed sensing; not after a go,
//! whose arrival may come while processing is awaited), each fly-back, and each processing.

use std::future::Future;

use serde::{Deserialize, Serialize};

use crate::calibration::{LegKind, LegTime, Prediction, TimeScale};
use crate::decision::{Decision, DecisionError, DecisionMethod, MissionBrief};
use crate::payload::{Payload, PayloadError};
use crate::plan::{Route, Waypoint};
use crate::vehicle::{Vehicle, VehicleError};

/// What happened at one point of interest.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PointRecord {
    pub id: String,
    pub decision: Option<Decision>,
    /// Whether processing found an event; `None` when sensing or processing failed.
    pub event: Option<bool>,
    /// Whether the drone went, then had to fly back.
    pub returned: bool,
    /// Why sensing, processing or the action failed, if it did.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub payload_error: Option<String>,
    /// Seconds after the mission start the drone arrived at the point.
    pub arrived_s: f64,
    /// Seconds after the mission start the drone left the point for good.
    pub left_s: f64,
    /// How long processing took, s; `None` when there was none (sensing failed).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub proc_s: Option<f64>,
}

/// The outcome of one mission, as recorded in the mission log.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MissionReport {
    /// Mission number, counted from 1 across runs.
    pub mission: u64,
    pub method: String,
    /// From arming to disarmed on the ground, seconds of the vehicle's clock.
    pub mission_time_s: f64,
    /// The mission time the calibrated flight model predicts for the decisions taken and the
    /// events found (docs/methods.md#the-mission-and-its-time); `None` if a point had no decision
    /// or no outcome.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub predicted_time_s: Option<f64>,
    /// The calibration the decisions used (docs/calibration.md).
    #[serde(default, skip_serializing_if = "TimeScale::is_identity")]
    pub scale: TimeScale,
    pub points: Vec<PointRecord>,
    /// The legs and fly-backs timed, in the order flown.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub legs: Vec<LegTime>,
}

impl MissionReport {
    pub fn stays(&self) -> usize {
        self.count(|p| p.decision == Some(Decision::Stay))
    }

    pub fn goes(&self) -> usize {
        self.count(|p| p.decision == Some(Decision::Go))
    }

    /// Goes at a slower speed (the third decision).
    pub fn slow_goes(&self) -> usize {
        self.count(|p| matches!(p.decision, Some(Decision::GoSlow(_))))
    }

    pub fn events(&self) -> usize {
        self.count(|p| p.event == Some(true))
    }

    pub fn returns(&self) -> usize {
        self.count(|p| p.returned)
    }

    /// The decision at every point, `None` where none was taken.
    pub fn decisions(&self) -> Vec<Option<Decision>> {
        self.points.iter().map(|p| p.decision).collect()
    }

    /// `S`/`G`/`g` (stay, go, go slowly) per point (`-` where no decision was taken), in route
    /// order: what the summary line prints.
    pub fn decision_string(&self) -> String {
        self.decisions()
            .into_iter()
            .map(|d| match d {
                Some(Decision::Stay) => 'S',
                Some(Decision::Go) => 'G',
                Some(Decision::GoSlow(_)) => 'g',
                None => '-',
            })
            .collect()
    }

    fn count(&self, f: impl Fn(&PointRecord) -> bool) -> usize {
        self.points.iter().filter(|p| f(p)).count()
    }
}

/// Why a mission could not be flown to the end.
#[derive(Debug, thiserror::Error)]
pub enum MissionError {
    #[error(transparent)]
    Vehicle(#[from] VehicleError),
    #[error(transparent)]
    Method(#[from] DecisionError),
    #[error("payload: {0}")]
    Payload(#[from] PayloadError),
    /// A stop was requested (the signal's name).
    #[error("stopped by {0}")]
    Stopped(&'static str),
}

/// Runs payload work `work` while watching the vehicle: if the agent loses control meanwhile, the
/// work is dropped at once (which kills its commands) and the mission fails with the reason.
/// Control is looked at first, so work never starts once control is lost.
async fn watched<V: Vehicle, T>(vehicle: &V, work: impl Future<Output = T>) -> Result<T, MissionError> {
    tokio::select! {
        biased;
        lost = vehicle.control_lost() => Err(MissionError::Vehicle(lost)),
        done = work => Ok(done),
    }
}

/// How a decision is shown to the ground station.
fn decision_word(d: Decision) -> &'static str {
    match d {
        Decision::Stay => "STAY",
        Decision::Go => "GO",
        Decision::GoSlow(_) => "GO slowly",
    }
}

/// A leg being flown whose arrival is to be timed.
struct Flying {
    kind: LegKind,
    to: String,
    distance_m: f64,
    model_s: f64,
    since: f64,
}

impl Flying {
    /// A rest-to-rest leg to `to`, `distance_m` long, started now.
    fn leg(prediction: &Prediction, to: &Waypoint, distance_m: f64, now: f64) -> Self {
        let model_s = prediction.flight.rest_to_rest_t(distance_m);
        Flying { kind: LegKind::Leg, to: to.id.clone(), distance_m, model_s, since: now }
    }

    fn arrived(self, scale: TimeScale, now: f64) -> LegTime {
        let k = scale.of(self.kind);
        LegTime {
            kind: self.kind,
            to: self.to,
            distance_m: self.distance_m,
            model_s: self.model_s,
            predicted_s: k * self.model_s,
            measured_s: now - self.since,
        }
    }
}

/// Flies mission number `mission` over `route` (docs/daemon.md#the-mission-loop), its decisions
/// weighing the flight times `prediction` gives.
pub async fn fly_mission<V, P, M>(
    route: &Route,
    prediction: &Prediction,
    vehicle: &mut V,
    payload: &mut P,
    method: &mut M,
    mission: u64,
) -> Result<MissionReport, MissionError>
where
    V: Vehicle,
    P: Payload,
    M: DecisionMethod + ?Sized,
{
    let scale = prediction.scale;
    payload.begin_mission(mission)?;
    method.mission_begin(&MissionBrief { mission, scale })?;
    let proc_t = route.timing.proc_t;

    vehicle.report(&format!("staygo: mission {mission} start ({})", method.name())).await;
    let start = vehicle.arm_and_takeoff(route.altitude).await?;
    let (home, altitude) = (route.home.id.clone(), route.altitude);
    let take_off = prediction.flight.takeoff_t(altitude);
    let up = Flying { kind: LegKind::TakeOff, to: home.clone(), distance_m: altitude, model_s: take_off, since: start };
    let mut legs = vec![up.arrived(scale, vehicle.now())];
    let first = &route.points[0];
    let mut flying = Some(Flying::leg(prediction, first, route.home.enu.distance(first.enu), vehicle.now()));
    vehicle.goto(first).await?;
    let mut points = Vec::with_capacity(route.points.len());
    for (i, wp) in route.points.iter().enumerate() {
        let next = route.next_after(i);
        vehicle.wait_arrival().await?;
        if let Some(leg) = flying.take() {
            legs.push(leg.arrived(scale, vehicle.now()));
        }
        let mut record = PointRecord {
            id: wp.id.clone(),
            decision: None,
            event: None,
            returned: false,
            payload_error: None,
            arrived_s: vehicle.now() - start,
            left_s: 0.0,
            proc_s: None,
        };
        let capture = match watched(vehicle, payload.sense(i, wp)).await? {
            Ok(capture) => capture,
            Err(e) => {
                tracing::warn!(point = %wp.id, error = %e, "sensing failed; flying on");
                record.payload_error = Some(format!("sense: {e}"));
                record.left_s = vehicle.now() - start;
                flying = Some(Flying::leg(prediction, next, route.leg_after(i), vehicle.now()));
                vehicle.goto(next).await?;
                points.push(record);
                continue;
            }
        };
        let processing_since = vehicle.now();
        let processing = payload.start_processing(i, capture);
        let d = method.decide(i, proc_t);
        record.decision = Some(d);
        let estimate = method.estimate(i).map(|p| format!(" p={p:.2}")).unwrap_or_default();
        vehicle.report(&format!("staygo: {} {}{estimate}", wp.id, decision_word(d))).await;
        if let Decision::GoSlow(speed) = d {
            vehicle.set_speed(Some(speed.m_s())).await?;
        }
        if d.leaves() {
            record.left_s = vehicle.now() - start;
            vehicle.goto(next).await?;
        }
        let processed = watched(vehicle, processing).await?;
        record.proc_s = Some(vehicle.now() - processing_since);
        let event = match processed {
            Ok(e) => {
                method.feedback(i, d, e);
                record.event = Some(e);
                e
            }
            Err(e) => {
                tracing::warn!(point = %wp.id, error = %e, assume_event = e.assume_event(), "processing failed; not learned from");
                record.payload_error = Some(format!("process: {e}"));
                e.assume_event()
            }
        };
        if let Decision::GoSlow(_) = d {
            // Processing is over: back to the cruise speed, on to wp_{i+1} or back to wp_i.
            vehicle.set_speed(None).await?;
        }
        if event {
            if d.leaves() {
                record.returned = true;
                let (leg, away) = (route.leg_after(i), vehicle.now() - start - record.left_s);
                let model_s = match d {
                    Decision::GoSlow(v) => prediction.flight.slow_leg(leg, away, v.m_s()).ret_t,
                    _ => prediction.flight.ret_t(leg, away),
                };
                let back = Flying {
                    kind: LegKind::FlyBack,
                    to: wp.id.clone(),
                    distance_m: leg,
                    model_s,
                    since: vehicle.now(),
                };
                vehicle.report(&format!("staygo: {} event: flying back", wp.id)).await;
                vehicle.goto(wp).await?;
                vehicle.wait_arrival().await?;
                legs.push(back.arrived(scale, vehicle.now()));
            }
            if let Err(e) = watched(vehicle, payload.act(i, wp)).await? {
                tracing::warn!(point = %wp.id, error = %e, "action failed; flying on");
                record.payload_error = Some(format!("act: {e}"));
            }
        }
        if d == Decision::Stay || event {
            record.left_s = vehicle.now() - start;
            flying = Some(Flying::leg(prediction, next, route.leg_after(i), vehicle.now()));
            vehicle.goto(next).await?;
        }
        points.push(record);
    }
    vehicle.wait_arrival().await?;
    if let Some(leg) = flying.take() {
        legs.push(leg.arrived(scale, vehicle.now()));
    }
    let landing = prediction.flight.land_t(altitude);
    let down =
        Flying { kind: LegKind::Landing, to: home, distance_m: altitude, model_s: landing, since: vehicle.now() };
    let end = vehicle.land_and_disarm().await?;
    legs.push(down.arrived(scale, end));
    let mission_time_s = end - start;
    method.mission_end();
    let predicted_time_s = predicted_time(route, prediction, &points);
    let report = MissionReport {
        mission,
        method: method.name().to_string(),
        mission_time_s,
        predicted_time_s,
        scale,
        points,
        legs,
    };
    vehicle
        .report(&format!(
            "staygo: mission {mission} done: {mission_time_s:.0} s, S{} G{}, {} back",
            report.stays(),
            report.goes() + report.slow_goes(),
            report.returns()
        ))
        .await;
    Ok(report)
}

/// The mission time `prediction` gives for what was decided and found at each point, if every point
/// has both.
fn predicted_time(route: &Route, prediction: &Prediction, points: &[PointRecord]) -> Option<f64> {
    let decisions: Option<Vec<Decision>> = points.iter().map(|p| p.decision).collect();
    let events: Option<Vec<bool>> = points.iter().map(|p| p.event).collect();
    Some(crate::time_model::predicted_mission_time(route, prediction, &decisions?, &events?))
}
