//! `staygo-agent report`: what was learned, at a glance ([`staygo_agent::report`]).

use std::path::{Path, PathBuf};

use anyhow::Context as _;
use staygo_agent::decision::Method;
use staygo_agent::plan::{self, Route};
use staygo_agent::report;
use staygo_agent::state::PLAN_FILE;

use super::ReportArgs;
use super::run::load_config;

pub fn run(args: ReportArgs) -> anyhow::Result<()> {
    let mut config = load_config(args.config.as_deref())?;
    if let Some(m) = &args.method {
        config.agent.method = m.parse::<Method>().map_err(|e| anyhow::anyhow!("--method: {e}"))?;
    }
    if let Some(d) = &args.state_dir {
        config.agent.state_dir = d.clone();
    }
    let route = match plan::from_autopilot(&args.mission) {
        true => autopilot_route(&config.agent.state_dir, config.agent.method)?,
        false => {
            let plan = plan::load(&args.mission)?;
            // Placed first around any home (the fingerprint does not depend on it) to find its
            // folder, whose copy of the plan has the home it was flown from.
            let any = plan.home.or(plan.points.first().map(|p| plan::GeoPoint { lat: p.lat, lon: p.lon, alt: None }));
            let placed = plan.route(any).map_err(|e| anyhow::anyhow!("{}: {e}", args.mission.display()))?;
            let kept = report::folder(&config.agent.state_dir, &placed)?.join(PLAN_FILE);
            match (plan.home, kept.is_file()) {
                (None, true) => {
                    let flown = plan::load(&kept)?;
                    flown.route(None).map_err(|e| anyhow::anyhow!("{}: {e}", kept.display()))?
                }
                _ => placed,
            }
        }
    };
    let report = report::build(&config, route)?;
    if let Some(path) = &args.geojson {
        let text = serde_json::to_string_pretty(&report.geojson())? + "\n";
        std::fs::write(path, text).with_context(|| format!("{}: cannot write", path.display()))?;
    }
    if let Some(path) = &args.png {
        staygo_agent::eval::plots::draw_map(path, &report)
            .map_err(|e| anyhow::anyhow!("--png {}: {e}", path.display()))?;
    }
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        print!("{}", report.text());
    }
    Ok(())
}

/// The route of the mission last read from an autopilot and flown with `method`: the plan kept in
/// the newest `autopilot-…` folder of the state directory.
fn autopilot_route(state_dir: &Path, method: Method) -> anyhow::Result<Route> {
    let log = format!("{}.missions.jsonl", staygo_agent::state::file_name_part(method.name()));
    let prefix = format!("{}-", plan::FROM_AUTOPILOT);
    let newest = std::fs::read_dir(state_dir)
        .with_context(|| format!("{}: cannot read", state_dir.display()))?
        .filter_map(Result::ok)
        .filter(|e| e.file_name().to_str().is_some_and(|n| n.starts_with(&prefix)))
        .map(|e| e.path())
        .filter(|p| p.join(PLAN_FILE).is_file() && p.join(&log).is_file())
        .max_by_key(|p| std::fs::metadata(p.join(&log)).and_then(|m| m.modified()).ok());
    let folder: PathBuf = newest.with_context(|| {
        format!(
            "{}: no mission read from an autopilot was flown here with {} (give --mission PLAN for a plan file)",
            state_dir.display(),
            method.name()
        )
    })?;
    let file = folder.join(PLAN_FILE);
    let plan = plan::load(&file)?;
    plan.route(None).map_err(|e| anyhow::anyhow!("{}: {e}", file.display()))
}
