//! `staygo-agent`: the command line. Reads the plan and the configuration, applies the flags, and
//! flies missions one after another, printing one summary per mission on stdout (logs go to stderr).

use std::io::Write as _;
use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, bail};
use clap::{Parser, ValueEnum};
use serde_json::json;

use staygo_agent::agent::Agent;
use staygo_agent::clock::VirtualClock;
use staygo_agent::config::{Config, LogFormat};
use staygo_agent::decision::Decision;
use staygo_agent::mission::MissionReport;
use staygo_agent::payload::sim::{self, EventSource, SimPayload};
use staygo_agent::plan;
use staygo_agent::trace::EventTrace;
use staygo_agent::vehicle::sim::SimVehicle;

#[derive(Debug, Parser)]
#[command(name = "staygo-agent", version, about = "Learns, mission after mission, whether a drone should stay or go")]
struct Cli {
    /// The mission plan (JSON).
    #[arg(long, value_name = "PLAN")]
    mission: PathBuf,
    /// Configuration file (TOML); defaults are those of config/staygo.toml.
    #[arg(long, value_name = "FILE")]
    config: Option<PathBuf>,
    /// Which vehicle to fly.
    #[arg(long, value_enum, default_value_t = Autopilot::Sim)]
    autopilot: Autopilot,
    /// Decision method: stay, go, 2bit, perceptron, knowledgeable.
    #[arg(long, value_name = "NAME")]
    method: Option<String>,
    /// Missions to fly in this run.
    #[arg(long, value_name = "N", value_parser = clap::value_parser!(u64).range(1..))]
    missions: Option<u64>,
    /// Where learned state and mission logs are kept.
    #[arg(long, value_name = "DIR")]
    state_dir: Option<PathBuf>,
    /// Seed of the simulated event draws.
    #[arg(long, value_name = "S")]
    seed: Option<u64>,
    /// Simulated event probability at every point (0..=1).
    #[arg(long, value_name = "P", value_parser = parse_probability, conflicts_with_all = ["prob_map", "events"])]
    event_prob: Option<f64>,
    /// Simulated event probabilities per point: a JSON array in route order.
    #[arg(long, value_name = "FILE", conflicts_with = "events")]
    prob_map: Option<PathBuf>,
    /// Replay an event trace (CSV, one row per mission) instead of drawing events.
    #[arg(long, value_name = "TRACE")]
    events: Option<PathBuf>,
    /// Per-mission summary on stdout.
    #[arg(long, value_enum, default_value_t = Summary::Text)]
    summary: Summary,
    /// Log format on stderr (overrides [log] format).
    #[arg(long, value_enum)]
    log_format: Option<LogFormat>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum Autopilot {
    /// The built-in simulated vehicle and payload, in virtual time.
    Sim,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum Summary {
    /// One human-readable line per mission.
    Text,
    /// One JSON object per mission.
    Json,
}

fn parse_probability(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(p) if (0.0..=1.0).contains(&p) => Ok(p),
        _ => Err(format!("{s:?} is not a probability (0..=1)")),
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

/// The configuration file with the flags applied.
fn configure(cli: &Cli) -> anyhow::Result<Config> {
    let mut config = match &cli.config {
        Some(path) => Config::load(path)?,
        None => Config::default(),
    };
    if let Some(m) = &cli.method {
        config.agent.method = m.clone();
    }
    if let Some(n) = cli.missions {
        config.agent.missions = n;
    }
    if let Some(d) = &cli.state_dir {
        config.agent.state_dir = d.clone();
    }
    if let Some(s) = cli.seed {
        config.sim.seed = s;
    }
    if let Some(p) = cli.event_prob {
        config.sim = staygo_agent::config::SimConfig { event_prob: p, prob_map: None, events: None, ..config.sim };
    }
    if let Some(f) = &cli.prob_map {
        config.sim.prob_map = Some(f.clone());
        config.sim.events = None;
    }
    if let Some(f) = &cli.events {
        config.sim.events = Some(f.clone());
        config.sim.prob_map = None;
    }
    if let Some(f) = cli.log_format {
        config.log.format = f;
    }
    config.validate().map_err(|(field, problem)| anyhow::anyhow!("--{}: {problem}", flag_of(&field)))?;
    Ok(config)
}

/// The flag that sets a config key, for error messages after flags were applied.
fn flag_of(key: &str) -> String {
    key.rsplit('.').next().unwrap_or(key).replace('_', "-")
}

fn init_logs(config: &Config) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .or_else(|_| tracing_subscriber::EnvFilter::try_new(&config.log.level))
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let builder = tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr);
    match config.log.format {
        LogFormat::Text => builder.init(),
        LogFormat::Json => builder.json().init(),
    }
}

fn run(cli: Cli) -> anyhow::Result<()> {
    let config = configure(&cli)?;
    init_logs(&config);
    let plan_file = plan::load(&cli.mission)?;
    let route = plan_file
        .route(None)
        .map_err(|(field, problem)| anyhow::anyhow!("{}: {field}: {problem}", cli.mission.display()))?;
    match cli.autopilot {
        Autopilot::Sim => fly_simulated(&config, route, cli.summary),
    }
}

/// Where the simulated payload's events come from, per the configuration.
fn event_source(config: &Config, route: &plan::Route) -> anyhow::Result<EventSource> {
    let seed = config.sim.seed;
    if let Some(path) = &config.sim.events {
        let trace = EventTrace::load(path)?;
        let ids: Vec<String> = route.points.iter().map(|p| p.id.clone()).collect();
        sim::check_trace(path, &trace, &ids)?;
        return Ok(EventSource::Trace(trace));
    }
    let p = match &config.sim.prob_map {
        Some(path) => sim::load_prob_map(path, route.points.len())?,
        None => vec![config.sim.event_prob; route.points.len()],
    };
    Ok(EventSource::Probabilities { p, seed })
}

fn fly_simulated(config: &Config, route: plan::Route, summary: Summary) -> anyhow::Result<()> {
    let source = event_source(config, &route)?;
    let timing = route.timing;
    let mut agent = Agent::open(route, config.flight, &config.agent.method, &config.methods, &config.agent.state_dir)?;
    if agent.method().needs_true_probabilities() && matches!(source, EventSource::Trace(_)) {
        bail!(
            "--method {}: needs the true event probabilities, which an event trace does not have (use --event-prob or --prob-map)",
            agent.method().name()
        );
    }
    let runtime = tokio::runtime::Builder::new_current_thread().enable_all().build().context("cannot start tokio")?;
    let mut stdout = std::io::stdout().lock();
    for _ in 0..config.agent.missions {
        // A fresh vehicle on the ground and a clock at zero per mission: a mission's timings do not
        // depend on how many missions this run flew before it.
        let clock = VirtualClock::new();
        let mut vehicle = SimVehicle::new(config.flight, clock.clone());
        let mut payload = SimPayload::new(clock, timing, source.clone());
        let report = runtime.block_on(agent.fly(&mut vehicle, &mut payload))?;
        writeln!(stdout, "{}", summary_line(&report, summary)).context("cannot write to stdout")?;
    }
    Ok(())
}

/// `S`/`G` per point (`-` where no decision was taken), in route order.
fn decision_string(report: &MissionReport) -> String {
    report
        .decisions()
        .into_iter()
        .map(|d| match d {
            Some(Decision::Stay) => 'S',
            Some(Decision::Go) => 'G',
            None => '-',
        })
        .collect()
}

fn summary_line(report: &MissionReport, summary: Summary) -> String {
    match summary {
        Summary::Json => json!({
            "mission": report.mission,
            "method": report.method,
            "mission_time_s": report.mission_time_s,
            "stays": report.stays(),
            "goes": report.goes(),
            "events": report.events(),
            "returns": report.returns(),
            "decisions": decision_string(report),
        })
        .to_string(),
        Summary::Text => format!(
            "mission {} ({}): {:.1} s, {} stays, {} goes, {} events, {} returns  {}",
            report.mission,
            report.method,
            report.mission_time_s,
            report.stays(),
            report.goes(),
            report.events(),
            report.returns(),
            decision_string(report)
        ),
    }
}
