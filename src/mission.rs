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

use crate::battery::Budget;
use crate::calibration::{LegKind, LegTime, Prediction, TimeScale};
use crate::check::FieldError;
use crate::decision::{Decision, DecisionError, DecisionMethod, MissionBrief};
use crate::payload::{Payload, PayloadError};
use crate::plan::{Route, Waypoint};
use crate::vehicle::{Vehicle, VehicleError};

/// The highest mission number a state or a log may hold: a mission a minute for 1 900 years.
pub const MAX_MISSION: u64 = 1_000_000_000;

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
    /// The method said go, but the battery left made this point the flight's last: it stayed, and
    /// the drone flew home after it (docs/battery.md).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub battery_stay: bool,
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
    /// The flights: one, or more when the battery made it (docs/battery.md).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub flights: Vec<FlightRecord>,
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

    /// Points whose sensing, processing or action failed, per step.
    pub fn payload_failures(&self) -> PayloadFailures {
        let failed = |step: &str| self.count(|p| p.payload_error.as_deref().is_some_and(|e| e.starts_with(step)));
        PayloadFailures { sense: failed("sense:"), process: failed("process:"), act: failed("act:") }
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

/// Points whose payload step failed, per step.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct PayloadFailures {
    pub sense: usize,
    pub process: usize,
    pub act: usize,
}

impl PayloadFailures {
    pub fn total(&self) -> usize {
        self.sense + self.process + self.act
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

/// The log target of the one line per point: the companion's own log follows the mission as the
/// ground station does. The simulator leaves it out unless asked (`RUST_LOG=staygo::point=info`):
/// it flies a mission in milliseconds.
pub const POINT_TARGET: &str = "staygo::point";

/// Logs what happened at a point, for people: "r2c3: GO p=0.31: event, flew back".
/// `estimate` is the " p=0.31" the ground station was told, or "".
fn log_point(mission: u64, record: &PointRecord, estimate: &str) {
    let decision = record.decision.map_or("no decision", decision_word);
    let mut outcome = match (record.event, &record.payload_error) {
        (Some(true), _) => "event".to_string(),
        (Some(false), _) => "no event".to_string(),
        (None, Some(e)) => e.clone(),
        (None, None) => "no outcome".to_string(),
    };
    if record.event.is_some()
        && let Some(e) = &record.payload_error
    {
        outcome.push_str(&format!(" ({e})"));
    }
    if record.returned {
        outcome.push_str(", flew back");
    }
    if record.battery_stay {
        outcome.push_str(", battery low: home after it");
    }
    tracing::info!(
        target: POINT_TARGET,
        mission,
        point = %record.id,
        decision,
        event = record.event.map_or("unknown", |e| if e { "yes" } else { "no" }),
        flew_back = record.returned,
        "{}: {decision}{estimate}: {outcome}",
        record.id
    );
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

/// Flies mission number `mission` over `route` (docs/daemon.md#the-mission-loop) in one flight,
/// its decisions weighing the flight times `prediction` gives.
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
    let progress = Progress::new(mission, prediction.scale);
    match fly_flight(route, prediction, None, vehicle, payload, method, progress).await? {
        Flown::Done(report) => Ok(report),
        Flown::Landed(_) => unreachable!("a flight without a battery plan never lands before the end"),
    }
}

/// A mission between two flights (docs/battery.md): the points flown so far, what was timed, and
/// the flights. The method has seen the same points (decide, feedback) and no `mission_end` yet.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Progress {
    pub mission: u64,
    /// The calibration the mission's decisions use, the same in every flight.
    #[serde(default, skip_serializing_if = "TimeScale::is_identity")]
    pub scale: TimeScale,
    pub points: Vec<PointRecord>,
    #[serde(default)]
    pub legs: Vec<LegTime>,
    pub flights: Vec<FlightRecord>,
}

impl Progress {
    /// A mission not flown yet.
    pub fn new(mission: u64, scale: TimeScale) -> Self {
        Progress { mission, scale, points: Vec::new(), legs: Vec::new(), flights: Vec::new() }
    }

    /// Seconds flown in the flights so far.
    pub fn flown_s(&self) -> f64 {
        self.flights.iter().map(|f| f.time_s).sum()
    }

    /// Whether this can be the progress of a mission of `route` between two flights, read from a
    /// file: the route's first points in order, some left, flights that fly them, sane numbers.
    pub fn check(&self, route: &Route) -> Result<(), FieldError> {
        let n = self.points.len();
        if n == 0 || n >= route.points.len() {
            let problem = format!("{n} points done of {}: not a mission between flights", route.points.len());
            return Err(FieldError::new("points", problem));
        }
        if let Some(i) = (0..n).find(|&i| self.points[i].id != route.points[i].id) {
            let problem = format!("{:?}, not the plan's {:?}", self.points[i].id, route.points[i].id);
            return Err(FieldError::new("id", problem).at_index(i).within("points"));
        }
        let k = self.scale;
        if ![k.leg, k.ret, k.take_off, k.landing].iter().all(|f| (0.25..=4.0).contains(f)) {
            return Err(FieldError::new("scale", format!("{k:?} is not a calibration (each factor 0.25..=4)")));
        }
        let flown: f64 = self.flown_s();
        let covered = self.flights.last().map(|f| f.last_point + 1);
        if self.flights.is_empty() || covered != Some(n) || !(0.0..1e7).contains(&flown) {
            return Err(FieldError::new("flights", format!("{:?} do not fly the {n} points done", self.flights)));
        }
        if !(1..=MAX_MISSION).contains(&self.mission) {
            return Err(FieldError::new("mission", format!("{} is out of range 1..={MAX_MISSION}", self.mission)));
        }
        Ok(())
    }
}

/// One flight of a mission: which points it flew, and the battery at take-off and before landing.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FlightRecord {
    /// Index of the first and the last point of interest it flew.
    pub first_point: usize,
    pub last_point: usize,
    /// From arming to disarmed, s of the vehicle's clock.
    pub time_s: f64,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub battery_start_pct: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub battery_end_pct: Option<f64>,
    /// Seconds between the two readings: the flight's, or less when the vehicle said nothing of
    /// its battery before arming.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub battery_span_s: Option<f64>,
}

/// How a flight ended.
#[derive(Debug, Clone, PartialEq)]
pub enum Flown {
    /// The mission is over (the last flight landed at the end of the route).
    Done(MissionReport),
    /// The battery could not cover the next point: the drone landed at home, and the next flight
    /// continues at the next point.
    Landed(Progress),
}

/// What a flight may spend: the reserve and the drain (docs/battery.md).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BatteryPlan {
    pub reserve_pct: f64,
    /// %/s of flight.
    pub drain_pct_s: f64,
}

/// Seconds of flight needed in the worst case from arriving at point `i` to disarmed at home:
/// this point's visit with a fly-back, then (unless it is the last) the next leg and the next
/// point's visit with a fly-back, the way home and the landing.
pub fn worst_case_from(route: &Route, prediction: &Prediction, i: usize) -> f64 {
    let (t, p) = (&route.timing, prediction);
    let visit = |j: usize| t.sense_t + t.proc_t + p.ret_t(route.leg_after(j), t.proc_t) + t.act_t;
    let home_from = |j: usize| p.leg_t(route.points[j].enu.distance(route.home.enu));
    let landing = p.landing_t(route.altitude);
    let onward = if i + 1 < route.points.len() {
        p.leg_t(route.leg_after(i)) + visit(i + 1) + home_from(i + 1)
    } else {
        home_from(i)
    };
    visit(i) + onward + landing
}

/// Seconds of flight a flight starting at point `i` needs at least: take-off, the leg there, the
/// worst case from there.
pub fn worst_case_flight_to(route: &Route, prediction: &Prediction, i: usize) -> f64 {
    up_and_to(route, prediction, i) + worst_case_from(route, prediction, i)
}

/// Seconds from arming to arriving at point `i`: the take-off and the leg from home.
fn up_and_to(route: &Route, prediction: &Prediction, i: usize) -> f64 {
    prediction.take_off_t(route.altitude) + prediction.leg_t(route.home.enu.distance(route.points[i].enu))
}

/// The flights a mission of `route` takes on full batteries if it stays at every point (the check
/// of [`fly_flight`] before each point, the battery drained as a stay drains it): the first and last
/// point of each. `None` if a full battery cannot fly some point and back.
pub fn flights_staying(route: &Route, prediction: &Prediction, plan: BatteryPlan) -> Option<Vec<(usize, usize)>> {
    let t = &route.timing;
    let full = Budget { remaining_pct: 100.0, drain_pct_s: plan.drain_pct_s, reserve_pct: plan.reserve_pct };
    let n = route.points.len();
    let mut flights = Vec::new();
    let mut first = 0;
    while first < n {
        if !full.covers(worst_case_flight_to(route, prediction, first)) {
            return None;
        }
        let mut flown_s = up_and_to(route, prediction, first);
        let mut last = first;
        while last + 1 < n {
            let now = Budget { remaining_pct: full.after(flown_s), ..full };
            if !now.covers(worst_case_from(route, prediction, last)) {
                break;
            }
            flown_s += t.sense_t + t.proc_t + prediction.leg_t(route.leg_after(last));
            last += 1;
        }
        flights.push((first, last));
        first = last + 1;
    }
    Some(flights)
}

/// Whether a flight may take off for point `from` with `battery_pct` left: it must cover the
/// take-off, the leg there and the worst case from there above the reserve. Says why not, in one
/// line. Passes when there is no plan or no reading.
pub fn take_off_check(
    route: &Route,
    prediction: &Prediction,
    battery: Option<BatteryPlan>,
    battery_pct: Option<f64>,
    from: usize,
) -> Result<(), String> {
    let (Some(plan), Some(remaining_pct)) = (battery, battery_pct) else { return Ok(()) };
    let b = Budget { remaining_pct, drain_pct_s: plan.drain_pct_s, reserve_pct: plan.reserve_pct };
    let need = worst_case_flight_to(route, prediction, from);
    if b.covers(need) {
        return Ok(());
    }
    Err(format!(
        "{:.0} % left cannot fly to {} and back with the {:.0} % reserve ({need:.0} s at {:.3} %/s would leave {:.0} %): swap the battery",
        b.remaining_pct,
        route.points[from].id,
        b.reserve_pct,
        b.drain_pct_s,
        b.after(need)
    ))
}

/// Flies the next flight of a mission: from `progress`'s next point on, to the end of the route,
/// or, with a `battery` plan, until the battery left cannot cover the worst case from a point
/// (docs/battery.md): that point is then flown as a stay, and the drone flies home and lands.
/// Whether the flight may take off at all is the caller's to ask first ([`take_off_check`]): a
/// refusal must leave the mission between flights as it was.
pub async fn fly_flight<V, P, M>(
    route: &Route,
    prediction: &Prediction,
    battery: Option<BatteryPlan>,
    vehicle: &mut V,
    payload: &mut P,
    method: &mut M,
    mut progress: Progress,
) -> Result<Flown, MissionError>
where
    V: Vehicle,
    P: Payload,
    M: DecisionMethod + ?Sized,
{
    let mission = progress.mission;
    let scale = progress.scale;
    let from = progress.points.len();
    let n = route.points.len();
    payload.begin_mission(mission)?;
    if from == 0 {
        method.mission_begin(&MissionBrief { mission, scale })?;
    }
    let proc_t = route.timing.proc_t;
    // The first reading: before arming if the vehicle has said already, else at altitude.
    let first_reading = vehicle.battery();

    let flight = progress.flights.len() + 1;
    let what =
        if flight == 1 { "start".to_string() } else { format!("flight {flight} from {}", route.points[from].id) };
    vehicle.report(&format!("staygo: mission {mission} {what} ({})", method.name())).await;
    let start = vehicle.arm_and_takeoff(route.altitude).await?;
    // When the first reading counts from: the arming (what the vehicle drew on the ground before
    // it is no flight's), or the first reading at altitude. A drain is measured over this flight
    // only (issue 26, item 6: a 636 s span for a 158 s flight).
    let first_reading = match first_reading {
        Some(pct) => Some((pct, start)),
        None => vehicle.battery().map(|pct| (pct, vehicle.now())),
    };
    // The drain this flight plans with: the worse of the learned one and what the readings show
    // in flight, once they show enough (docs/battery.md#the-drain).
    // Measured from a reading taken once the climb's current draw has settled: a battery's reading
    // sags at take-off, and PX4 SIH's default battery drops by half in its first minute, then holds.
    let faster_said = std::cell::Cell::new(false);
    let reference: std::cell::Cell<Option<(f64, f64)>> = std::cell::Cell::new(None);
    let budget = |vehicle: &V, plan: BatteryPlan| {
        let remaining_pct = vehicle.battery()?;
        let now = vehicle.now();
        if reference.get().is_none() && now - start >= crate::battery::SETTLE_S {
            reference.set(Some((remaining_pct, now)));
        }
        let seen = reference
            .get()
            .and_then(|(pct, at)| crate::battery::drain_seen(pct, remaining_pct, now - at))
            .unwrap_or(0.0);
        if seen > plan.drain_pct_s && !faster_said.replace(true) {
            tracing::warn!(
                seen_pct_s = crate::logs::round(seen, 4),
                planned_pct_s = crate::logs::round(plan.drain_pct_s, 4),
                "the battery drains faster than planned: planning with what the readings show"
            );
        }
        Some(Budget { remaining_pct, drain_pct_s: plan.drain_pct_s.max(seen), reserve_pct: plan.reserve_pct })
    };
    // Times in the records count from the mission's start: the flights before this one, back to back.
    let since = start - progress.flown_s();
    let (home, altitude) = (route.home.id.clone(), route.altitude);
    let take_off = prediction.flight.takeoff_t(altitude);
    let up = Flying { kind: LegKind::TakeOff, to: home.clone(), distance_m: altitude, model_s: take_off, since: start };
    progress.legs.push(up.arrived(scale, vehicle.now()));
    let first = &route.points[from];
    let mut flying = Some(Flying::leg(prediction, first, route.home.enu.distance(first.enu), vehicle.now()));
    vehicle.goto(first).await?;
    let mut landed_early = false;
    // Points in a row whose sensing or processing failed: a payload that keeps failing flies blind.
    let mut failing = 0usize;
    let allowed = payload.failures_allowed();
    let mut keeps_failing = move |ok: bool, record: &PointRecord| {
        failing = if ok { 0 } else { failing + 1 };
        match allowed {
            Some(n) if failing >= n => Err(MissionError::Payload(PayloadError::KeepsFailing {
                count: failing,
                last: record.payload_error.clone().unwrap_or_default(),
            })),
            _ => Ok(()),
        }
    };
    for (i, wp) in route.points.iter().enumerate().skip(from) {
        vehicle.wait_arrival().await?;
        if let Some(leg) = flying.take() {
            progress.legs.push(leg.arrived(scale, vehicle.now()));
        }
        // The last point of this flight if the battery cannot cover the worst case from here on.
        let last_of_flight = i + 1 < n
            && battery
                .and_then(|plan| budget(vehicle, plan))
                .is_some_and(|b| !b.covers(worst_case_from(route, prediction, i)));
        let next = if last_of_flight { &route.home } else { route.next_after(i) };
        let mut record = PointRecord {
            id: wp.id.clone(),
            decision: None,
            event: None,
            returned: false,
            payload_error: None,
            arrived_s: vehicle.now() - since,
            left_s: 0.0,
            proc_s: None,
            battery_stay: false,
        };
        let capture = match watched(vehicle, payload.sense(i, wp)).await? {
            Ok(capture) => capture,
            Err(e) => {
                tracing::warn!(point = %wp.id, error = %e, "sensing failed; flying on");
                record.payload_error = Some(format!("sense: {e}"));
                keeps_failing(false, &record)?;
                record.left_s = vehicle.now() - since;
                flying = Some(Flying::leg(prediction, next, wp.enu.distance(next.enu), vehicle.now()));
                vehicle.goto(next).await?;
                log_point(progress.mission, &record, "");
                progress.points.push(record);
                if last_of_flight {
                    landed_early = true;
                    break;
                }
                continue;
            }
        };
        let processing_since = vehicle.now();
        let processing = payload.start_processing(i, capture);
        let decided = method.decide(i, proc_t);
        // Whatever the method says, the reserve is not the method's to spend.
        let d = if last_of_flight { Decision::Stay } else { decided };
        record.decision = Some(d);
        record.battery_stay = last_of_flight && decided != Decision::Stay;
        let estimate = method.estimate(i).map(|p| format!(" p={p:.2}")).unwrap_or_default();
        vehicle.report(&format!("staygo: {} {}{estimate}", wp.id, decision_word(d))).await;
        if last_of_flight {
            vehicle.report(&format!("staygo: battery low: home after {}", wp.id)).await;
        }
        if let Decision::GoSlow(speed) = d {
            vehicle.set_speed(Some(speed.m_s())).await?;
        }
        if d.leaves() {
            record.left_s = vehicle.now() - since;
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
        keeps_failing(record.event.is_some(), &record)?;
        if let Decision::GoSlow(_) = d {
            // Processing is over: back to the cruise speed, on to wp_{i+1} or back to wp_i.
            vehicle.set_speed(None).await?;
        }
        if event {
            if d.leaves() {
                record.returned = true;
                let (leg, away) = (route.leg_after(i), vehicle.now() - since - record.left_s);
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
                progress.legs.push(back.arrived(scale, vehicle.now()));
            }
            if let Err(e) = watched(vehicle, payload.act(i, wp)).await? {
                tracing::warn!(point = %wp.id, error = %e, "action failed; flying on");
                record.payload_error = Some(format!("act: {e}"));
            }
        }
        if d == Decision::Stay || event {
            record.left_s = vehicle.now() - since;
            let distance = wp.enu.distance(next.enu);
            flying = Some(Flying::leg(prediction, next, distance, vehicle.now()));
            vehicle.goto(next).await?;
        }
        log_point(progress.mission, &record, &estimate);
        progress.points.push(record);
        if last_of_flight {
            landed_early = true;
            break;
        }
    }
    vehicle.wait_arrival().await?;
    if let Some(leg) = flying.take() {
        progress.legs.push(leg.arrived(scale, vehicle.now()));
    }
    let landing = prediction.flight.land_t(altitude);
    let down =
        Flying { kind: LegKind::Landing, to: home, distance_m: altitude, model_s: landing, since: vehicle.now() };
    // Read before landing: PX4's simulated battery refills on disarm, and the reading after it
    // may already be the new one.
    let last_reading = vehicle.battery().map(|pct| (pct, vehicle.now()));
    let end = vehicle.land_and_disarm().await?;
    progress.legs.push(down.arrived(scale, end));
    progress.flights.push(FlightRecord {
        first_point: from,
        last_point: progress.points.len() - 1,
        time_s: end - start,
        battery_start_pct: first_reading.map(|r| r.0),
        battery_end_pct: last_reading.map(|r| r.0),
        battery_span_s: first_reading.zip(last_reading).map(|(first, last)| last.1 - first.1),
    });
    if landed_early {
        let (done, next) = (progress.points.len(), &route.points[progress.points.len()].id);
        vehicle
            .report(&format!("staygo: mission {mission} flight {flight} landed: {done}/{n} points; next {next}"))
            .await;
        return Ok(Flown::Landed(progress));
    }
    method.mission_end();
    let mission_time_s = progress.flown_s();
    let predicted_time_s =
        if progress.flights.len() == 1 { predicted_time(route, prediction, &progress.points) } else { None };
    let report = MissionReport {
        mission,
        method: method.name().to_string(),
        mission_time_s,
        predicted_time_s,
        scale,
        points: progress.points,
        legs: progress.legs,
        flights: progress.flights,
    };
    vehicle
        .report(&format!(
            "staygo: mission {mission} done: {mission_time_s:.0} s, S{} G{}, {} back",
            report.stays(),
            report.goes() + report.slow_goes(),
            report.returns()
        ))
        .await;
    Ok(Flown::Done(report))
}

/// The mission time `prediction` gives for what was decided and found at each point, if every point
/// has both.
fn predicted_time(route: &Route, prediction: &Prediction, points: &[PointRecord]) -> Option<f64> {
    let decisions: Option<Vec<Decision>> = points.iter().map(|p| p.decision).collect();
    let events: Option<Vec<bool>> = points.iter().map(|p| p.event).collect();
    Some(crate::time_model::predicted_mission_time(route, prediction, &decisions?, &events?))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn demo_route() -> Route {
        let path = std::path::Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/examples/demo3x3.json"));
        crate::plan::load(path).unwrap().route(None).unwrap()
    }

    fn point(id: &str) -> PointRecord {
        PointRecord {
            id: id.into(),
            decision: Some(Decision::Stay),
            event: Some(false),
            returned: false,
            payload_error: None,
            arrived_s: 10.0,
            left_s: 20.0,
            proc_s: Some(10.0),
            battery_stay: true,
        }
    }

    /// A mission between flights read back from a file is checked against the plan, and what does
    /// not fit is named by its field.
    #[test]
    fn progress_between_flights_is_checked_field_by_field() {
        let route = demo_route();
        let mut p = Progress::new(3, TimeScale::default());
        assert_eq!(
            p.check(&route).unwrap_err().to_string(),
            "points: 0 points done of 9: not a mission between flights"
        );
        p.points.push(point(&route.points[0].id));
        p.flights.push(FlightRecord {
            first_point: 0,
            last_point: 0,
            time_s: 60.0,
            battery_start_pct: None,
            battery_end_pct: None,
            battery_span_s: None,
        });
        assert_eq!(p.check(&route), Ok(()));
        let mut other = p.clone();
        other.points[0].id = "elsewhere".into();
        let e = other.check(&route).unwrap_err();
        assert_eq!(e.path(), "points[0].id");
        let mut other = p.clone();
        other.mission = 0;
        assert_eq!(other.check(&route).unwrap_err().to_string(), "mission: 0 is out of range 1..=1000000000");
        let mut other = p.clone();
        other.flights.clear();
        assert_eq!(other.check(&route).unwrap_err().path(), "flights");
    }
}
