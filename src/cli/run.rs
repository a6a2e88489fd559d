//! Flying missions from the command line: the configuration file with the flags applied (a bad
//! value blamed on the flag or on the file, whichever set it), the logs, and one summary line per
//! mission on stdout, around [`staygo_agent::simulator::run`] and [`staygo_agent::daemon::run`].

use std::io::Write as _;
use std::path::Path;

use anyhow::Context as _;
use serde_json::json;

use staygo_agent::check::Validate;
use staygo_agent::config::{Config, LogFormat, SimConfig};
use staygo_agent::decision::Method;
use staygo_agent::mission::MissionReport;
use staygo_agent::payload::command::CommandPayload;
use staygo_agent::plan;
use staygo_agent::shutdown::Shutdown;

use super::{Autopilot, RunArgs, Summary};

/// The configuration file, or the defaults.
pub fn load_config(path: Option<&Path>) -> anyhow::Result<Config> {
    Ok(match path {
        Some(path) => Config::load(path)?,
        None => Config::default(),
    })
}

/// The configuration file with the flags applied.
pub fn configure(args: &RunArgs) -> anyhow::Result<Config> {
    let mut config = load_config(args.config.as_deref())?;
    // The keys a flag set: a bad value is blamed on the flag if one set it, on the file otherwise.
    let mut by_flag: Vec<&str> = Vec::new();
    if let Some(m) = &args.method {
        config.agent.method = m.parse::<Method>().map_err(|e| anyhow::anyhow!("--method: {e}"))?;
        by_flag.push("agent.method");
    }
    if let Some(n) = args.missions {
        config.agent.missions = n;
        by_flag.push("agent.missions");
    }
    if let Some(d) = &args.state_dir {
        config.agent.state_dir = d.clone();
        by_flag.push("agent.state_dir");
    }
    if let Some(m) = &args.mission {
        config.agent.mission = Some(m.clone());
    }
    if let Some(s) = args.seed {
        config.sim.seed = s;
        by_flag.push("sim.seed");
    }
    if let Some(p) = args.event_prob {
        config.sim = SimConfig { event_prob: p, prob_map: None, events: None, ..config.sim };
        by_flag.push("sim.event_prob");
    }
    if let Some(f) = &args.prob_map {
        config.sim.prob_map = Some(f.clone());
        config.sim.events = None;
        by_flag.push("sim.prob_map");
    }
    if let Some(f) = &args.events {
        config.sim.events = Some(f.clone());
        config.sim.prob_map = None;
        by_flag.push("sim.events");
    }
    if let Some(c) = &args.connect {
        config.mavlink.connect = c.clone();
        by_flag.push("mavlink.connect");
    }
    if let Some(s) = args.start {
        config.mavlink.start = s;
        by_flag.push("mavlink.start");
    }
    if let Some(a) = args.abort_action {
        config.mavlink.abort_action = a;
        by_flag.push("mavlink.abort_action");
    }
    if args.tlog {
        config.mavlink.tlog = true;
    }
    if let Some(f) = args.log_format {
        config.log.format = f;
        by_flag.push("log.format");
    }
    config.validate().map_err(|e| match (by_flag.contains(&e.path().as_str()), &args.config) {
        (true, _) => anyhow::anyhow!("--{}: {}", flag_of(&e.path()), e.problem()),
        (false, Some(file)) => anyhow::anyhow!("{}: {e}", file.display()),
        (false, None) => anyhow::anyhow!("{e} (the default; set it with --config)"),
    })?;
    Ok(config)
}

/// The flag that sets a config key.
fn flag_of(key: &str) -> String {
    key.rsplit('.').next().unwrap_or(key).replace('_', "-")
}

/// Logs on stderr as the configuration says: text (colours only on a terminal) or JSON.
fn init_logs(config: &Config, autopilot: Autopilot) {
    let mut directives = std::env::var("RUST_LOG").ok().filter(|d| !d.is_empty()).unwrap_or(config.log.level.clone());
    // The simulator flies a mission in milliseconds: its line per point only when asked for.
    let points = staygo_agent::mission::POINT_TARGET;
    if autopilot == Autopilot::Sim && !directives.contains(points) {
        directives.push_str(&format!(",{points}=warn"));
    }
    let filter = tracing_subscriber::EnvFilter::try_new(&directives)
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    // Colours only for a person at a terminal: not in files, pipes or journald.
    let ansi = std::io::IsTerminal::is_terminal(&std::io::stderr());
    let builder = tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr).with_ansi(ansi);
    // Under systemd every line carries its priority for journald (staygo_agent::logs).
    let journal = staygo_agent::logs::to_journal();
    match (config.log.format, journal) {
        (LogFormat::Text, false) => builder.init(),
        (LogFormat::Json, false) => builder.json().init(),
        (LogFormat::Text, true) => builder.map_event_format(staygo_agent::logs::Prioritised).init(),
        (LogFormat::Json, true) => builder.json().map_event_format(staygo_agent::logs::Prioritised).init(),
    }
}

/// Which vehicle the flags ask for: `--autopilot`, or MAVLink when `--connect` is given. A flag
/// the other one would ignore is refused, so nothing is flown that the command line did not mean.
pub fn autopilot(args: &RunArgs) -> anyhow::Result<Autopilot> {
    let autopilot = args.autopilot.unwrap_or(if args.connect.is_some() { Autopilot::Mavlink } else { Autopilot::Sim });
    let given = |flag: &'static str, set: bool| set.then_some(flag);
    match autopilot {
        Autopilot::Sim => {
            let mavlink_only = [
                given("--connect", args.connect.is_some()),
                given("--start", args.start.is_some()),
                given("--abort-action", args.abort_action.is_some()),
                given("--tlog", args.tlog),
            ];
            if let Some(flag) = mavlink_only.into_iter().flatten().next() {
                anyhow::bail!("{flag}: applies to --autopilot mavlink only; the simulator flies its own vehicle");
            }
        }
        Autopilot::Mavlink => {
            let sim_only = [
                given("--event-prob", args.event_prob.is_some()),
                given("--prob-map", args.prob_map.is_some()),
                given("--events", args.events.is_some()),
                given("--seed", args.seed.is_some()),
            ];
            if let Some(flag) = sim_only.into_iter().flatten().next() {
                anyhow::bail!(
                    "{flag}: simulates events, for --autopilot sim only; with a real autopilot the payload's processing finds them"
                );
            }
        }
    }
    Ok(autopilot)
}

/// What `--mission` (or `agent.mission`) names.
pub fn plan_path(config: &Config) -> anyhow::Result<std::path::PathBuf> {
    config.agent.mission.clone().context("--mission PLAN is required (or agent.mission in the --config file)")
}

/// The plan file the simulator flies: `--mission autopilot` is for a real autopilot only.
pub fn sim_plan(plan_path: &std::path::Path) -> anyhow::Result<plan::PlanFile> {
    if plan::from_autopilot(plan_path) {
        anyhow::bail!(
            "--mission autopilot: reads the mission from the autopilot, for --autopilot mavlink only (a file named autopilot: ./autopilot)"
        );
    }
    Ok(plan::load(plan_path)?)
}

/// `staygo-agent --mission PLAN …`: flies the missions and prints a summary of each.
pub fn run(args: RunArgs) -> anyhow::Result<()> {
    let autopilot = autopilot(&args)?;
    let config = configure(&args)?;
    init_logs(&config, autopilot);
    let plan_path = plan_path(&config)?;
    let summary = args.summary;
    let print = move |report: &MissionReport| {
        let mut stdout = std::io::stdout().lock();
        // A closed stdout must not stop a mission: the line is only news.
        let _ = writeln!(stdout, "{}", summary_line(report, summary)).and_then(|()| stdout.flush());
    };
    match autopilot {
        Autopilot::Sim => {
            let plan_file = sim_plan(&plan_path)?;
            let route = plan_file.route(None).map_err(|e| anyhow::anyhow!("{}: {e}", plan_path.display()))?;
            let runtime = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
            runtime.block_on(async {
                let mut shutdown = Shutdown::on_signals();
                staygo_agent::simulator::run(&config, route, &mut shutdown, print).await
            })?;
        }
        Autopilot::Mavlink => {
            // What cannot fly is refused before an autopilot is looked for. The plan is read by the
            // daemon once it has seen to the vehicle: a vehicle left in the air comes first.
            let method = config.agent.method;
            if method.needs_truth() {
                return Err(staygo_agent::daemon::DaemonError::SimulationOnly(method.name()).into());
            }
            if config.payload.process.is_none() {
                anyhow::bail!(
                    "payload.process: a processing command is required with --autopilot mavlink (set it in the --config file)"
                );
            }
            let runtime = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
            runtime.block_on(async {
                let mut shutdown = Shutdown::on_signals();
                let payload = CommandPayload::new(config.payload.clone());
                staygo_agent::daemon::run(&config, &plan_path, payload, &mut shutdown, print).await
            })?;
        }
    }
    Ok(())
}

/// The summary of a mission, as a line of text or one JSON object.
fn summary_line(report: &MissionReport, summary: Summary) -> String {
    let usage = staygo_agent::resources::usage().map(|u| u.reported());
    match summary {
        Summary::Json => json!({
            "mission": report.mission,
            "method": report.method,
            // A display of the mission, to the millisecond; the mission log keeps the exact value.
            "mission_time_s": (report.mission_time_s * 1000.0).round() / 1000.0,
            "stays": report.stays(),
            "goes": report.goes(),
            "slow_goes": report.slow_goes(),
            "events": report.events(),
            "returns": report.returns(),
            "payload_failures": report.payload_failures(),
            "decisions": report.decision_string(),
            // Of the whole process so far (docs/results.md#memory-and-cpu: under 20 MB resident while flying).
            "peak_rss_mb": usage.map(|u| u.0),
            "rss_mb": usage.and_then(|u| u.1),
            "cpu_s": usage.map(|u| u.2),
        })
        .to_string(),
        Summary::Text => format!(
            "mission {} ({}): {:.1} s, {} stays, {} goes{}, {} events, {} returns{}  {}",
            report.mission,
            report.method,
            report.mission_time_s,
            report.stays(),
            report.goes(),
            match report.slow_goes() {
                0 => String::new(),
                n => format!(" ({n} more slowly)"),
            },
            report.events(),
            report.returns(),
            match report.payload_failures() {
                f if f.total() == 0 => String::new(),
                f => format!(
                    ", payload failed at {} points (sense {}, process {}, act {})",
                    f.total(),
                    f.sense,
                    f.process,
                    f.act
                ),
            },
            report.decision_string()
        ),
    }
}
