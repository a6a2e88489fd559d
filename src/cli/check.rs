//! `staygo-agent check`: the flags of a run, checked without flying (docs/cli.md#check), around
//! [`staygo_agent::preflight::check`]. One line per thing found on stdout; the first problem is the
//! error.

use staygo_agent::payload::command::CommandPayload;

use super::run::{autopilot, configure, sim_plan};
use super::{Autopilot, RunArgs};

pub fn run(args: RunArgs) -> anyhow::Result<()> {
    let autopilot = autopilot(&args)?;
    let config = configure(&args)?;
    let plan_path = super::run::plan_path(&config)?;
    println!("ok: config {}", args.config.as_ref().map_or("(the defaults)".to_string(), |c| c.display().to_string()));
    if autopilot == Autopilot::Sim {
        let plan = sim_plan(&plan_path)?;
        plan.route(None).map_err(|e| anyhow::anyhow!("{}: {e}", plan_path.display()))?;
        println!("ok: plan {}: {:?}, {} points, for the simulator", plan_path.display(), plan.name, plan.points.len());
        return Ok(());
    }
    if config.agent.method.needs_truth() {
        return Err(staygo_agent::daemon::DaemonError::SimulationOnly(config.agent.method.name()).into());
    }
    if config.payload.process.is_none() {
        anyhow::bail!("payload.process: a processing command is required with --autopilot mavlink");
    }
    let payload = CommandPayload::new(config.payload.clone());
    let runtime = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
    let report = runtime.block_on(staygo_agent::preflight::check(&config, &plan_path, &payload));
    for line in &report.ok {
        println!("ok: {}", staygo_agent::one_line(line));
    }
    for line in &report.problems {
        println!("problem: {}", staygo_agent::one_line(line));
    }
    if let Some(why) = &report.vehicle_first {
        // Never in the way of the daemon that brings the vehicle down.
        println!("note: {}", staygo_agent::one_line(why));
        return Ok(());
    }
    match report.problems.first() {
        None => {
            println!("ready: nothing found that would stop a mission (nothing was armed)");
            Ok(())
        }
        Some(first) if report.problems.len() == 1 => anyhow::bail!("{first}"),
        Some(first) => anyhow::bail!("{first} (and {} more problems above)", report.problems.len() - 1),
    }
}
