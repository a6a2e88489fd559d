//! `staygo-agent plan validate` and `plan import`.

use anyhow::Context as _;

use staygo_agent::decision::Decision;
use staygo_agent::{plan, plan_import, time_model};

use super::PlanCommand;
use super::run::load_config;

pub fn run(action: PlanCommand) -> anyhow::Result<()> {
    match action {
        PlanCommand::Validate { file, config } => {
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
                }
                Err(_) => line.push_str(", no home (the vehicle's will be used)"),
            }
            println!("{line}");
            Ok(())
        }
        PlanCommand::Import { file, name, out } => {
            let plan = plan_import::import(&file, name.as_deref())?;
            let text = serde_json::to_string_pretty(&plan).context("cannot serialise the plan")? + "\n";
            match out {
                Some(path) => {
                    std::fs::write(&path, text).with_context(|| format!("{}: cannot write", path.display()))?;
                    eprintln!("{}: {} points imported into {}", file.display(), plan.points.len(), path.display());
                }
                None => print!("{text}"),
            }
            Ok(())
        }
    }
}
