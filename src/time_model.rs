//! docs/methods.md#the-mission-and-its-time's closed-form mission time, for given decisions and events.
//!
//! `missionT = Σ flyT(i, i+1) + Σ visitT_i`, with
//! `visitT_i = senseT + procT + e·actT` for a stay and `senseT + e·(procT + retT + actT)` for a go.
//! A go without an event waits at the next waypoint when processing outlasts the cruise there, so it
//! gains `max(0, procT − cruiseT(i, i+1))` (the cruise only: landing comes after the loop).
//! A slow go (the third decision) costs `lost` without an event and `procT + retT(v') + actT` with
//! one, from [`FlightModel::slow_leg`].

use crate::calibration::Prediction;
use crate::decision::Decision;
use crate::flight::FlightModel;
use crate::plan::Route;

/// Mission time in seconds of `route` flown with `decisions` meeting `events` (one per point).
pub fn mission_time(route: &Route, flight: &FlightModel, decisions: &[Decision], events: &[bool]) -> f64 {
    predicted_mission_time(route, &Prediction::uncalibrated(*flight), decisions, events)
}

/// [`mission_time`] with the take-off, the legs, the fly-backs and the landing calibrated
/// (docs/calibration.md).
pub fn predicted_mission_time(route: &Route, prediction: &Prediction, decisions: &[Decision], events: &[bool]) -> f64 {
    let t = &route.timing;
    let (p, flight, k) = (prediction, &prediction.flight, prediction.scale);
    let mut total = p.take_off_t(route.altitude)
        + p.leg_t(route.home.enu.distance(route.points[0].enu))
        + p.landing_t(route.altitude);
    for (i, (&d, &e)) in decisions.iter().zip(events).enumerate() {
        let leg = route.leg_after(i);
        let cruise_t = p.leg_t(leg);
        let visit_t = match (d, e) {
            (Decision::Stay, e) => t.sense_t + t.proc_t + if e { t.act_t } else { 0.0 },
            (Decision::Go, true) => t.sense_t + t.proc_t + p.ret_t(leg, t.proc_t) + t.act_t,
            (Decision::Go, false) => t.sense_t + (t.proc_t - cruise_t).max(0.0),
            (Decision::GoSlow(v), true) => {
                t.sense_t + t.proc_t + k.ret * flight.slow_leg(leg, t.proc_t, v.m_s()).ret_t + t.act_t
            }
            (Decision::GoSlow(v), false) => t.sense_t + k.leg * flight.slow_leg(leg, t.proc_t, v.m_s()).lost,
        };
        total += visit_t + cruise_t;
    }
    total
}
