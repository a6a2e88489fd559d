//! `staygo-agent plan validate` and `plan import`.

use anyhow::Context as _;

use staygo_agent::calibration::{Calibration, Prediction};
use staygo_agent::decision::Decision;
use staygo_agent::mission::{self, BatteryPlan};
use staygo_agent::{plan, plan_import, time_model};

use super::PlanCommand;
use super::run::load_config;

pub fn run(action: PlanCommand) -> anyhow::Result<()> {
    match action {
        PlanCommand::Validate { file, config, state_dir } => {
            let config = load_config(config.as_deref())?;
            let plan = plan::load(&file)?;
            let mut line = format!("{}: ok: plan {:?}, {} points", file.display(), plan.name, plan.points.len());
            match plan.route(None) {
                Ok(route) => {
                    let n = route.points.len();
                    let legs: f64 =
                        (0..n).map(|i| route.leg_after(i)).sum::<f64>() + route.home.enu.distance(route.points[0].enu);
                    let stay =
                        time_model::mission_time(&route, &config.flight, &vec![Decision::Stay; n], &vec![false; n]);
                    let go = time_model::mission_time(&route, &config.flight, &vec![Decision::Go; n], &vec![false; n]);
                    line.push_str(&format!(
                        ", {:.0} m of legs, mission {:.0} s staying everywhere, {:.0} s going everywhere without events, fingerprint {}",
                        legs,
                        stay,
                        go,
                        route.fingerprint_hex()
                    ));
                    line.push_str(&flights(&route, &config, state_dir.as_deref())?);
                    line.push_str(&cost(&route, &config));
                }
                Err(_) => line.push_str(", no home (the vehicle's will be used)"),
            }
            println!("{line}");
            Ok(())
        }
        PlanCommand::Import { file, name, out, force } => {
            let plan_import::Imported { plan, notes } = plan_import::import(&file, name.as_deref())?;
            for note in &notes {
                eprintln!("note: {}: {note}", file.display());
            }
            let text = serde_json::to_string_pretty(&plan).context("cannot serialise the plan")? + "\n";
            match out {
                Some(path) => {
                    if path.exists() && !force {
                        anyhow::bail!("{}: already exists; give --force to replace it", path.display());
                    }
                    std::fs::write(&path, text).with_context(|| format!("{}: cannot write", path.display()))?;
                    eprintln!("{}: {} points imported into {}", file.display(), plan.points.len(), path.display());
                }
                None => print!("{text}"),
            }
            Ok(())
        }
    }
}

/// "; costs …": what the plan costs the agent on the companion computer: each mission's record in
/// the log (about 150 bytes a point) and, for the perceptron, its neighbourhoods.
fn cost(route: &plan::Route, config: &staygo_agent::config::Config) -> String {
    let n = route.points.len();
    let record_mb = 150.0 * n as f64 / 1e6;
    let mut line = format!("; costs {record_mb:.2} MB of mission log a mission");
    let params = &config.methods.perceptron;
    let geometry = staygo_agent::decision::Geometry::from_route(route, config.flight);
    let perceptron = staygo_agent::decision::perceptron::Perceptron::new(geometry, *params);
    let (mean, most) = perceptron.neighbourhood_sizes();
    let mb = 4.0 * mean * n as f64 / 1e6;
    line.push_str(&format!(
        ", and the perceptron {mb:.1} MB for {mean:.1} neighbours a point within {:.0} m (at most {most}{})",
        params.radius_m,
        if most >= params.max_neighbours {
            format!(", capped by methods.perceptron.max_neighbours = {}", params.max_neighbours)
        } else {
            String::new()
        }
    ));
    line
}

/// The calibration a plan is judged with: of an autopilot if the state directory has one (the most
/// recently flown), else the simulator's; its vehicle's key and file.
fn vehicle_calibration(state_dir: &std::path::Path) -> Option<(String, std::path::PathBuf)> {
    let mut found: Vec<(bool, std::time::SystemTime, String, std::path::PathBuf)> = std::fs::read_dir(state_dir)
        .ok()?
        .filter_map(|e| e.ok())
        .filter_map(|e| {
            let name = e.file_name().to_str()?.to_string();
            let key = name.strip_prefix("vehicle-")?.strip_suffix(".calibration.json")?.to_string();
            let modified = e.metadata().ok()?.modified().ok()?;
            Some((key != staygo_agent::state::SIMULATOR, modified, key, e.path()))
        })
        .collect();
    found.sort();
    found.pop().map(|(_, _, key, path)| (key, path))
}

/// ", N flights of …": how many flights the plan takes on full batteries, staying everywhere,
/// with the vehicle's calibration and drain from `state_dir` if it has them (docs/battery.md).
fn flights(
    route: &plan::Route,
    config: &staygo_agent::config::Config,
    state_dir: Option<&std::path::Path>,
) -> anyhow::Result<String> {
    let (calibration, vehicle) = match state_dir.and_then(vehicle_calibration) {
        Some((vehicle, path)) => {
            let text = std::fs::read_to_string(&path).with_context(|| format!("{}: cannot read", path.display()))?;
            let c: Calibration =
                serde_json::from_str(&text).with_context(|| format!("{}: unreadable", path.display()))?;
            c.check().map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
            (c, Some(vehicle))
        }
        None => (Calibration::new(), None),
    };
    let battery = &config.battery;
    let drain = calibration.drains.estimate(battery);
    let prediction = Prediction { flight: config.flight, scale: calibration.scale(&config.calibration) };
    let plan = BatteryPlan { reserve_pct: battery.reserve_pct, drain_pct_s: drain };
    let source = if calibration.drains.0.is_empty() {
        format!("endurance_s {:.0} s", battery.endurance_s)
    } else {
        let n = calibration.drains.0.len();
        let vehicle = vehicle.as_deref().unwrap_or("?");
        format!("the drain of vehicle {vehicle} measured over {n} flight{}", if n == 1 { "" } else { "s" })
    };
    let battery_s = 100.0 / drain;
    Ok(match mission::flights_staying(route, &prediction, plan) {
        None => format!(
            "; a full battery ({battery_s:.0} s of flight, from {source}) cannot fly a point and back above the {:.0} % reserve",
            battery.reserve_pct
        ),
        Some(f) => {
            let each: Vec<String> =
                f.iter().map(|(a, b)| format!("{}–{}", route.points[*a].id, route.points[*b].id)).collect();
            format!(
                "; {} flight{} staying everywhere on a {battery_s:.0} s battery (from {source}) with a {:.0} % reserve: {}",
                f.len(),
                if f.len() == 1 { "" } else { "s" },
                battery.reserve_pct,
                each.join(", ")
            )
        }
    })
}
