//! `staygo-agent check` (docs/cli.md#check): everything that can be checked before a flight,
//! without arming — the payload programs and folders, the state directory, the autopilot (found,
//! signed as configured), its home against the plan, and the flights the battery needs. It prints
//! what it found, one line each, and is the shipped unit's `ExecStartPre=`.
//!
//! A vehicle that is armed, or that the custody file says may be in the air, is the daemon's to see
//! to before anything else: then the check says so and passes whatever else is wrong, so that it
//! never stops the daemon from bringing a vehicle down.

use std::path::Path;

use crate::calibration::Prediction;
use crate::config::Config;
use crate::custody::{CustodyFile, Found};
use crate::geo::LocalFrame;
use crate::mission::{self, BatteryPlan};
use crate::payload::Payload;
use crate::state::DirLock;
use crate::vehicle::Vehicle;
use crate::vehicle::mavlink::MavlinkVehicle;

/// How far the vehicle's home may be from the plan's before the plan is taken for another site's, m.
pub const HOME_OFFSET_MAX_M: f64 = 100.0;

/// What the check found.
#[derive(Debug, Default)]
pub struct Report {
    /// What is fine, one line each.
    pub ok: Vec<String>,
    /// What would stop a mission, one line each.
    pub problems: Vec<String>,
    /// Why the daemon must start whatever the problems are: a vehicle possibly in the air.
    pub vehicle_first: Option<String>,
}

impl Report {
    fn check<T>(&mut self, result: Result<T, String>) -> Option<T> {
        match result {
            Ok(t) => Some(t),
            Err(problem) => {
                self.problems.push(problem);
                None
            }
        }
    }
}

/// Checks the configuration, the plan in `plan_path`, `payload` and the autopilot of
/// `config.mavlink`, without arming.
pub async fn check<P: Payload>(config: &Config, plan_path: &Path, payload: &P) -> Report {
    let mut report = Report::default();
    let from_autopilot = crate::plan::from_autopilot(plan_path);
    // The autopilot's mission is read once the autopilot is found.
    let mut plan = match from_autopilot {
        true => None,
        false => report.check(crate::plan::load(plan_path).map_err(|e| e.to_string())),
    };
    if let Some(plan) = &plan {
        report.ok.push(format!("plan {}: {:?}, {} points", plan_path.display(), plan.name, plan.points.len()));
    }
    if let Some(found) = report.check(payload.ready(None).map_err(|e| e.to_string())) {
        report.ok.extend(found);
    }
    let state_dir = &config.agent.state_dir;
    // The running daemon holds it; a check beside it would fight it for the link, too.
    let Some(_lock) = report.check(DirLock::acquire(state_dir).map_err(|e| e.to_string())) else { return report };
    report.ok.push(format!("agent.state_dir: {} is this agent's", state_dir.display()));
    let custody = CustodyFile::at(state_dir);
    let custody_said = match custody.read() {
        Found::Nothing => None,
        Found::Custody(c) => Some(c.words()),
        Found::Unreadable(why) => Some(why),
    };
    let Some(mut vehicle) =
        report.check(MavlinkVehicle::connect(config.mavlink.clone(), config.flight).await.map_err(|e| e.to_string()))
    else {
        return report;
    };
    let uid = vehicle.uid().map(|u| format!(", board {u:016x}")).unwrap_or_default();
    report.ok.push(format!(
        "autopilot: {}, system {}{uid}, on {}",
        vehicle.flavour().name(),
        vehicle.system_id(),
        config.mavlink.connect
    ));
    let seen = vehicle.look().await;
    if seen.armed || custody_said.is_some() {
        let custody = custody_said.map(|c| format!(" (its custody file: {c})")).unwrap_or_default();
        report.vehicle_first =
            Some(format!("the vehicle is {}{custody}: the agent sees to it before anything else", seen.words()));
        return report;
    }
    match seen.refusal() {
        Some(why) => report.problems.push(why),
        None => report.ok.push(format!("vehicle: {}", seen.words())),
    }
    if from_autopilot {
        match vehicle.read_plan(crate::plan::FROM_AUTOPILOT).await {
            Ok(imported) => {
                report.ok.push(format!("plan: the autopilot's mission, {} points", imported.plan.points.len()));
                let source = crate::plan_import::AUTOPILOT_SOURCE;
                report.ok.extend(imported.notes.iter().map(|n| format!("{source}: {n}")));
                plan = Some(imported.plan);
            }
            Err(e) => report.problems.push(e.to_string()),
        }
    }
    let Some(plan) = plan else { return report };
    let Ok(home) = vehicle.wait_home().await else {
        report.problems.push(format!(
            "the vehicle reports no home within {:.0} s (mavlink.ready_timeout_s): no position fix yet?",
            config.mavlink.ready_timeout_s
        ));
        return report;
    };
    let route = match plan.route(plan.home.is_none().then_some(home)) {
        Ok(route) => route,
        Err(e) => {
            report.problems.push(format!("{}: {e}", plan_path.display()));
            return report;
        }
    };
    if let Some(plan_home) = plan.home {
        let off = LocalFrame::new(home.lat, home.lon).to_enu(plan_home.lat, plan_home.lon, 0.0).norm();
        if off > HOME_OFFSET_MAX_M {
            report.problems.push(format!(
                "{}: home is {off:.0} m from the vehicle's ({:.6}, {:.6}): the plan of another site? (at most {HOME_OFFSET_MAX_M:.0} m)",
                plan_path.display(),
                home.lat,
                home.lon
            ));
        } else {
            report.ok.push(format!("plan home: {off:.0} m from the vehicle's"));
        }
    }
    let frame = LocalFrame::new(home.lat, home.lon);
    let far = route.points.iter().map(|p| frame.to_enu(p.lat, p.lon, 0.0).norm()).fold(0.0, f64::max);
    report.ok.push(format!("plan: its farthest point is {far:.0} m from the vehicle's home"));
    let key = crate::state::vehicle_key(vehicle.flavour().key(), vehicle.system_id(), vehicle.uid());
    let Some(calibration) = report.check(crate::state::read_calibration(state_dir, &key).map_err(|e| e.to_string()))
    else {
        return report;
    };
    let prediction = Prediction { flight: config.flight, scale: calibration.scale(&config.calibration) };
    if config.battery.enabled {
        let plan = BatteryPlan {
            reserve_pct: config.battery.reserve_pct,
            drain_pct_s: calibration.drains.estimate(&config.battery),
        };
        match mission::flights_staying(&route, &prediction, plan) {
            None => report.problems.push(format!(
                "battery: a full battery ({:.0} s of flight) cannot fly to a point and back above the {:.0} % reserve",
                100.0 / plan.drain_pct_s,
                plan.reserve_pct
            )),
            Some(f) => report.ok.push(format!(
                "battery: {} flight{} staying everywhere, at {:.3} %/s ({})",
                f.len(),
                if f.len() == 1 { "" } else { "s" },
                plan.drain_pct_s,
                if calibration.drains.0.is_empty() { "from battery.endurance_s" } else { "measured" }
            )),
        }
        match (vehicle.battery(), mission::take_off_check(&route, &prediction, Some(plan), vehicle.battery(), 0)) {
            (Some(pct), Ok(())) => report.ok.push(format!("battery: {pct:.0} % now, enough for the first flight")),
            (None, _) => report.ok.push("battery: the vehicle reports none (not checked in flight)".to_string()),
            (Some(_), Err(why)) => report.problems.push(format!("battery: {why}")),
        }
    }
    report
}
