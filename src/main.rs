//! `staygo-agent`: the command line. Flies missions with the simulated vehicle or a real autopilot
//! over MAVLink, printing one summary per mission on stdout (logs go to stderr), and offers the
//! plan tools (`plan validate`, `plan import`).

use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{Context, bail};
use clap::{Parser, Subcommand, ValueEnum};
use serde_json::json;

use staygo_agent::agent::{Agent, AgentError};
use staygo_agent::clock::VirtualClock;
use staygo_agent::config::{Config, LogFormat, SimConfig};
use staygo_agent::decision::{self, Decision};
use staygo_agent::eval::scenarios;
use staygo_agent::mission::{MissionError, MissionReport};
use staygo_agent::payload::command::CommandPayload;
use staygo_agent::payload::sim::{self, EventSource, SimPayload};
use staygo_agent::plan::{self, PlanFile, Route};
use staygo_agent::shutdown::Shutdown;
use staygo_agent::trace::EventTrace;
use staygo_agent::vehicle::mavlink::{MavlinkVehicle, StartTrigger};
use staygo_agent::vehicle::sim::SimVehicle;
use staygo_agent::vehicle::{AbortAction, VehicleError};
use staygo_agent::{plan_import, time_model};

#[derive(Debug, Parser)]
#[command(
    name = "staygo-agent",
    version,
    about = "Learns, mission after mission, whether a drone should stay or go",
    args_conflicts_with_subcommands = true,
    subcommand_negates_reqs = true
)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
    #[command(flatten)]
    run: RunArgs,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Check or convert mission plans.
    Plan {
        #[command(subcommand)]
        action: PlanCommand,
    },
    /// Reproduce the study's evaluation: scenarios × runs × methods, table and plots.
    Experiment(ExperimentArgs),
    /// Benchmarks: per-mission re-training time and decide() latency, one core.
    Bench {
        #[command(subcommand)]
        what: BenchCommand,
    },
    /// Parameter sweeps behind documented defaults.
    Sweep {
        #[command(subcommand)]
        what: SweepCommand,
    },
}

#[derive(Debug, clap::Args)]
struct ExperimentArgs {
    /// all, study (A-fast,A-slow,B-fast,B-slow), none (only --scenario-file), or a comma-separated list of built-in scenarios.
    #[arg(long, default_value = "all")]
    scenarios: String,
    /// A scenario from a file (JSON: name, description, missions); may be repeated.
    #[arg(long, value_name = "FILE")]
    scenario_file: Vec<PathBuf>,
    /// all (the RL agents too: hours), or a comma-separated list of methods.
    #[arg(long, default_value = "all")]
    methods: String,
    /// Runs per scenario (each with its own events).
    #[arg(long, default_value_t = 20)]
    runs: usize,
    /// Seed of the event draws.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Where the outputs go.
    #[arg(long, default_value = "results")]
    out: PathBuf,
    /// Threads (default: every core).
    #[arg(long)]
    jobs: Option<usize>,
    /// Replay the traces stored under this folder (an earlier run's <out>/traces).
    #[arg(long, value_name = "DIR")]
    traces: Option<PathBuf>,
    /// The plan (default: the study's 9×9 grid, examples/grid9x9.json).
    #[arg(long, value_name = "PLAN")]
    mission: Option<PathBuf>,
    /// Configuration: flight model and method parameters.
    #[arg(long, value_name = "FILE")]
    config: Option<PathBuf>,
    /// Continue a stopped experiment: reuse the runs it finished under <out>/runs (only those
    /// flown with the same version, seed, parameters, plan and events), fly the rest.
    #[arg(long)]
    resume: bool,
}

#[derive(Debug, Subcommand)]
enum BenchCommand {
    /// Re-training time per mission (median and max) on the study's 81-point plan.
    Train {
        #[arg(long)]
        method: String,
        #[arg(long, default_value_t = 10)]
        missions: u64,
        /// Event probability at every point.
        #[arg(long, default_value_t = 0.3)]
        event_prob: f64,
        #[arg(long, value_name = "FILE")]
        config: Option<PathBuf>,
    },
}

#[derive(Debug, Subcommand)]
enum SweepCommand {
    /// The regression baseline's window, tree depth and anomaly threshold over the study's scenarios.
    Regression {
        #[arg(long, default_value_t = 20)]
        runs: usize,
        /// Seed of the sweep's events: not the evaluation's default (1), so the defaults are not
        /// tuned on the very events they are then judged on.
        #[arg(long, default_value_t = 2)]
        seed: u64,
        #[arg(long)]
        jobs: Option<usize>,
        /// Where the sweep's table goes (also printed).
        #[arg(long, default_value = "sweep-regression.md")]
        out: PathBuf,
    },
    /// What the third decision, go slowly, saves over the better of stay and go, by event
    /// probability, under the configured flight model.
    GoSlow {
        /// Length of the leg after the point, m (the study's grid: 50).
        #[arg(long, default_value_t = 50.0)]
        leg: f64,
        /// Processing time, s (the study: 10).
        #[arg(long, default_value_t = 10.0)]
        proc_t: f64,
        /// Try every multiple of this speed (m/s) below the cruise speed, instead of
        /// `methods.go_slow.speeds`.
        #[arg(long, value_name = "M_S")]
        speed_step: Option<f64>,
        /// Step of the event probability in the table.
        #[arg(long, default_value_t = 0.01)]
        p_step: f64,
        #[arg(long, value_name = "FILE")]
        config: Option<PathBuf>,
    },
}

#[derive(Debug, Subcommand)]
enum PlanCommand {
    /// Check a plan file; prints a one-line summary, or the first error.
    Validate {
        file: PathBuf,
        /// Configuration whose flight model estimates the mission time.
        #[arg(long, value_name = "FILE")]
        config: Option<PathBuf>,
    },
    /// Convert a QGroundControl .plan or Mission Planner .waypoints file into a plan.
    Import {
        file: PathBuf,
        /// The plan's name (default: the file's stem).
        #[arg(long)]
        name: Option<String>,
        /// Write the plan here instead of stdout.
        #[arg(long, value_name = "FILE")]
        out: Option<PathBuf>,
    },
}

#[derive(Debug, clap::Args)]
struct RunArgs {
    /// The mission plan (JSON).
    #[arg(long, value_name = "PLAN", required = true)]
    mission: Option<PathBuf>,
    /// Configuration file (TOML); defaults are those of config/staygo.toml.
    #[arg(long, value_name = "FILE")]
    config: Option<PathBuf>,
    /// Which vehicle to fly.
    #[arg(long, value_enum, default_value_t = Autopilot::Sim)]
    autopilot: Autopilot,
    /// MAVLink connection: udpin:HOST:PORT, udpout:HOST:PORT, tcpout:HOST:PORT, tcpin:HOST:PORT, serial:DEVICE:BAUD.
    #[arg(long, value_name = "URL")]
    connect: Option<String>,
    /// What starts each mission with --autopilot mavlink.
    #[arg(long, value_enum)]
    start: Option<StartTrigger>,
    /// What the vehicle does when a mission is given up.
    #[arg(long, value_enum)]
    abort_action: Option<AbortAction>,
    /// Decision method: stay, go, 2bit, regression, perceptron, bayes, dqn, a2c, ppo (and their -fresh forms), knowledgeable (simulator only); go slowly too: go-slow, bayes-slow, knowledgeable-slow (simulator only).
    #[arg(long, value_name = "NAME")]
    method: Option<String>,
    /// Missions to fly in this run; 0 = until stopped.
    #[arg(long, value_name = "N")]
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
    /// A PX4 or ArduPilot autopilot over MAVLink, with the configured payload commands.
    Mavlink,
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
    let result = match cli.command {
        Some(Command::Plan { action }) => plan_command(action),
        Some(Command::Experiment(args)) => experiment(args),
        Some(Command::Bench { what: BenchCommand::Train { method, missions, event_prob, config } }) => {
            bench_train(&method, missions, event_prob, config.as_deref())
        }
        Some(Command::Sweep { what: SweepCommand::Regression { runs, seed, jobs, out } }) => {
            sweep_regression(runs, seed, jobs, &out)
        }
        Some(Command::Sweep { what: SweepCommand::GoSlow { leg, proc_t, speed_step, p_step, config } }) => {
            sweep_go_slow(leg, proc_t, speed_step, p_step, config.as_deref())
        }
        None => run(cli.run),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}", error_line(&e));
            ExitCode::FAILURE
        }
    }
}

/// The error and its causes on one line, each cause once: our errors mostly embed their cause's
/// message already (`file: cannot read: No such file…`), so a cause whose text is already shown
/// is not repeated.
fn error_line(e: &anyhow::Error) -> String {
    let mut line = e.to_string();
    for cause in e.chain().skip(1) {
        let text = cause.to_string();
        if !line.contains(&text) {
            line = format!("{line}: {text}");
        }
    }
    line
}

fn load_config(path: Option<&Path>) -> anyhow::Result<Config> {
    Ok(match path {
        Some(path) => Config::load(path)?,
        None => Config::default(),
    })
}

/// The configuration file with the flags applied.
fn configure(args: &RunArgs) -> anyhow::Result<Config> {
    let mut config = load_config(args.config.as_deref())?;
    // The keys a flag set: a bad value is blamed on the flag if one set it, on the file otherwise.
    let mut by_flag: Vec<&str> = Vec::new();
    if let Some(m) = &args.method {
        config.agent.method = m.clone();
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
    if let Some(f) = args.log_format {
        config.log.format = f;
        by_flag.push("log.format");
    }
    config.validate().map_err(|(field, problem)| match (by_flag.contains(&field.as_str()), &args.config) {
        (true, _) => anyhow::anyhow!("--{}: {problem}", flag_of(&field)),
        (false, Some(file)) => anyhow::anyhow!("{}: {field}: {problem}", file.display()),
        (false, None) => anyhow::anyhow!("{field}: {problem} (the default; set it with --config)"),
    })?;
    Ok(config)
}

/// The flag that sets a config key.
fn flag_of(key: &str) -> String {
    key.rsplit('.').next().unwrap_or(key).replace('_', "-")
}

fn init_logs(config: &Config) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .or_else(|_| tracing_subscriber::EnvFilter::try_new(&config.log.level))
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    // Colours only for a person at a terminal: not in files, pipes or journald.
    let ansi = std::io::IsTerminal::is_terminal(&std::io::stderr());
    let builder = tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr).with_ansi(ansi);
    match config.log.format {
        LogFormat::Text => builder.init(),
        LogFormat::Json => builder.json().init(),
    }
}

fn run(args: RunArgs) -> anyhow::Result<()> {
    let config = configure(&args)?;
    init_logs(&config);
    let plan_path = args.mission.clone().context("--mission PLAN is required")?;
    let plan_file = plan::load(&plan_path)?;
    match args.autopilot {
        Autopilot::Sim => {
            for (flag, given) in [("--connect", args.connect.is_some()), ("--start", args.start.is_some())] {
                if given {
                    tracing::warn!("{flag} applies to --autopilot mavlink only: ignored in the simulator");
                }
            }
            let route = plan_file
                .route(None)
                .map_err(|(field, problem)| anyhow::anyhow!("{}: {field}: {problem}", plan_path.display()))?;
            fly_simulated(&config, route, args.summary)
        }
        Autopilot::Mavlink => fly_mavlink(&config, &plan_path, &plan_file, args.summary),
    }
}

/// Where the simulated payload's events come from, per the configuration.
fn event_source(config: &Config, route: &Route) -> anyhow::Result<EventSource> {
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

/// Missions to fly: `Some(n)`, or `None` for "until stopped".
fn mission_count(config: &Config) -> Option<u64> {
    (config.agent.missions > 0).then_some(config.agent.missions)
}

fn fly_simulated(config: &Config, route: Route, summary: Summary) -> anyhow::Result<()> {
    let source = event_source(config, &route)?;
    let timing = route.timing;
    let mut agent = Agent::open(route, config.flight, &config.agent.method, &config.methods, &config.agent.state_dir)?;
    if agent.method().needs_true_probabilities() && matches!(source, EventSource::Trace(_)) {
        bail!(
            "--method {}: needs the true event probabilities, which an event trace does not have (use --event-prob or --prob-map)",
            agent.method().name()
        );
    }
    if let (EventSource::Trace(trace), Some(path)) = (&source, &config.sim.events) {
        // Missions count across runs, so a trace that was long enough last time may not be now.
        let first = agent.next_mission();
        let last = mission_count(config).map_or(first, |n| first + n - 1);
        if trace.missions.len() < last as usize {
            bail!(
                "{}: events for missions 1 to {}, but this run flies missions {first} to {last} \
                 (missions are counted across runs, from the state in {})",
                path.display(),
                trace.missions.len(),
                config.agent.state_dir.display()
            );
        }
    }
    let runtime = tokio::runtime::Builder::new_current_thread().enable_all().build().context("cannot start tokio")?;
    let mut stdout = std::io::stdout().lock();
    let mut shutdown = Shutdown::never();
    let mut flown = 0;
    while mission_count(config).is_none_or(|n| flown < n) {
        // A fresh vehicle on the ground and a clock at zero per mission: a mission's timings do not
        // depend on how many missions this run flew before it.
        let clock = VirtualClock::new();
        let mut vehicle = SimVehicle::new(config.flight, clock.clone());
        let mut payload = SimPayload::new(clock, timing, source.clone());
        let report =
            runtime.block_on(agent.fly(&mut vehicle, &mut payload, config.mavlink.abort_action, &mut shutdown))?;
        writeln!(stdout, "{}", summary_line(&report, summary)).context("cannot write to stdout")?;
        flown += 1;
    }
    Ok(())
}

/// The daemon: flies missions through a real (or mock) autopilot until done or stopped.
fn fly_mavlink(config: &Config, plan_path: &Path, plan_file: &PlanFile, summary: Summary) -> anyhow::Result<()> {
    if decision::SIMULATION_ONLY.contains(&config.agent.method.as_str()) {
        bail!("--method {}: only the simulator knows the true event probabilities", config.agent.method);
    }
    if config.payload.process.is_none() {
        bail!(
            "payload.process: a processing command is required with --autopilot mavlink (set it in the --config file)"
        );
    }
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .context("cannot start tokio")?;
    runtime.block_on(async {
        let mut shutdown = Shutdown::on_signals();
        let mavlink = config.mavlink.clone();
        let mut vehicle = tokio::select! {
            v = MavlinkVehicle::connect(mavlink.clone(), config.flight) => v?,
            signal = shutdown.wait() => bail!("stopped by {signal} before the autopilot was found"),
        };
        let home = match plan_file.home {
            Some(_) => None,
            None => Some(wait_home(&vehicle, mavlink.ready_timeout_s, &mut shutdown).await?),
        };
        let route = plan_file
            .route(home)
            .map_err(|(field, problem)| anyhow::anyhow!("{}: {field}: {problem}", plan_path.display()))?;
        let mut agent =
            Agent::open(route, config.flight, &config.agent.method, &config.methods, &config.agent.state_dir)?;
        if let Some(mission) = agent.interrupted() {
            // The last run stopped mid-mission: its vehicle may still be in the air, with nobody
            // flying it.
            let recovered = tokio::select! {
                r = vehicle.recover_abandoned(mavlink.abort_action) => r?,
                signal = shutdown.wait() => bail!("stopped by {signal} while recovering the vehicle of mission {mission}"),
            };
            if let Some(what) = recovered {
                tracing::warn!(mission, "{what}");
                if mavlink.start == StartTrigger::Now {
                    bail!(
                        "the last run stopped during mission {mission} and {what}; not starting a new mission by itself \
                         (start again once the vehicle is checked, or use --start mission-start)"
                    );
                }
            }
        }
        let mut payload = CommandPayload::new(config.payload.clone());
        let mut flown = 0;
        while mission_count(config).is_none_or(|n| flown < n) {
            if mavlink.start == StartTrigger::Now
                && let Some(why) = vehicle.not_ready()
            {
                bail!("not starting mission {}: {why}", agent.next_mission());
            }
            if mavlink.start == StartTrigger::MissionStart {
                tokio::select! {
                    started = vehicle.wait_mission_start() => started?,
                    signal = shutdown.wait() => {
                        tracing::info!(signal, "stopping between missions");
                        return Ok(());
                    }
                }
            }
            match agent.fly(&mut vehicle, &mut payload, mavlink.abort_action, &mut shutdown).await {
                Ok(report) => {
                    println!("{}", summary_line(&report, summary));
                    let _ = std::io::stdout().flush();
                }
                Err(AgentError::Aborted { mission, source }) => {
                    if let Some(signal) = shutdown.requested() {
                        tracing::info!(mission, signal, "mission given up on request; exiting");
                        return Ok(());
                    }
                    let mut reason = source.to_string();
                    if matches!(source, MissionError::Vehicle(VehicleError::LinkLost { .. })) {
                        let back = tokio::select! {
                            back = vehicle.wait_link_back() => back,
                            signal = shutdown.wait() => bail!("mission {mission} aborted: {reason}; stopped by {signal} while waiting for the link"),
                        };
                        let news = back.unwrap_or_else(|| format!("the link is still down after {:.0} s", mavlink.link_wait_s));
                        tracing::warn!(mission, "{news}; the mission is not resumed");
                        reason = format!("{reason}; {news}; not resumed");
                    }
                    // Never resume blindly: without a ground station to say "go", stop here.
                    let last = mission_count(config).is_some_and(|n| flown + 1 >= n);
                    if mavlink.start == StartTrigger::Now || last {
                        bail!("mission {mission} aborted: {reason}");
                    }
                    tracing::warn!(mission, %reason, "waiting for the next mission start");
                }
                Err(e) => return Err(e.into()),
            }
            flown += 1;
        }
        Ok(())
    })
}

/// Waits for the vehicle to report its home (a plan without `home` takes the vehicle's).
async fn wait_home(
    vehicle: &MavlinkVehicle,
    timeout_s: f64,
    shutdown: &mut Shutdown,
) -> anyhow::Result<plan::GeoPoint> {
    let deadline = tokio::time::Instant::now() + std::time::Duration::from_secs_f64(timeout_s);
    loop {
        if let Some(home) = vehicle.home() {
            return Ok(home);
        }
        if tokio::time::Instant::now() > deadline {
            bail!(
                "the vehicle reported no home position within {timeout_s:.0} s (mavlink.ready_timeout_s), and the plan has no home"
            );
        }
        tokio::select! {
            _ = tokio::time::sleep(std::time::Duration::from_millis(200)) => {}
            signal = shutdown.wait() => bail!("stopped by {signal}"),
        }
    }
}

/// The study's plan, built in so the evaluation runs from any folder.
const STUDY_PLAN: &str = include_str!("../examples/grid9x9.json");

fn experiment_plan(path: Option<&Path>) -> anyhow::Result<Route> {
    let (name, plan) = match path {
        Some(p) => (p.to_path_buf(), plan::load(p)?),
        None => (PathBuf::from("examples/grid9x9.json"), plan::parse(Path::new("examples/grid9x9.json"), STUDY_PLAN)?),
    };
    plan.route(None).map_err(|(field, problem)| anyhow::anyhow!("{}: {field}: {problem}", name.display()))
}

fn threads(jobs: Option<usize>) -> anyhow::Result<usize> {
    match jobs {
        Some(0) => bail!("--jobs: must be at least 1"),
        Some(n) => Ok(n),
        None => Ok(std::thread::available_parallelism().map_or(1, |n| n.get())),
    }
}

fn init_plain_logs() {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn")),
        )
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
}

fn experiment(args: ExperimentArgs) -> anyhow::Result<()> {
    init_plain_logs();
    let config = load_config(args.config.as_deref())?;
    let route = experiment_plan(args.mission.as_deref())?;
    let geometry = staygo_agent::decision::Geometry::from_route(&route, config.flight);
    let rings = scenarios::rings(&geometry.positions);
    let names: Vec<&str> = match args.scenarios.as_str() {
        "all" => scenarios::STUDY.iter().chain(scenarios::EXTRA).copied().collect(),
        "study" => scenarios::STUDY.to_vec(),
        "none" => Vec::new(),
        list => list.split(',').map(str::trim).filter(|s| !s.is_empty()).collect(),
    };
    let mut chosen = Vec::new();
    for name in names {
        let s = scenarios::builtin(name, &rings, args.seed).with_context(|| {
            let all: Vec<&str> = scenarios::STUDY.iter().chain(scenarios::EXTRA).copied().collect();
            format!("--scenarios: unknown scenario {name:?}; choose from {}", all.join(", "))
        })?;
        chosen.push(s);
    }
    for file in &args.scenario_file {
        chosen.push(scenarios::Scenario::load(file, route.points.len())?);
    }
    if chosen.is_empty() {
        bail!("--scenarios: nothing to evaluate");
    }
    let methods: Vec<String> = match args.methods.as_str() {
        "all" => staygo_agent::decision::METHODS.iter().map(|s| s.to_string()).collect(),
        list => list.split(',').map(|s| s.trim().to_string()).filter(|s| !s.is_empty()).collect(),
    };
    for m in &methods {
        if !staygo_agent::decision::METHODS.contains(&m.as_str()) {
            bail!("--methods: unknown method {m:?}; choose from {}", staygo_agent::decision::METHODS.join(", "));
        }
    }
    if args.runs == 0 {
        bail!("--runs: must be at least 1");
    }
    let exp = staygo_agent::eval::Experiment {
        route,
        flight: config.flight,
        params: config.methods.clone(),
        scenarios: chosen,
        methods,
        runs: args.runs,
        seed: args.seed,
        threads: threads(args.jobs)?,
        traces: args.traces.clone(),
        resume: args.resume,
    };
    let started = std::time::Instant::now();
    let summary = exp.run(&args.out)?;
    print!("{}", staygo_agent::eval::report::table(&summary));
    eprintln!(
        "{} scenarios × {} runs × {} methods in {:.1} s on {} threads; outputs in {}",
        exp.scenarios.len(),
        exp.runs,
        exp.methods.len(),
        started.elapsed().as_secs_f64(),
        exp.threads,
        args.out.display()
    );
    Ok(())
}

fn bench_train(method: &str, missions: u64, p: f64, config: Option<&Path>) -> anyhow::Result<()> {
    let config = load_config(config)?;
    let route = experiment_plan(None)?;
    if !(0.0..=1.0).contains(&p) {
        bail!("--event-prob: {p} is not a probability (0..=1)");
    }
    let t = staygo_agent::bench::run(&route, config.flight, method, &config.methods, missions, p)
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let (train_med, train_max) = staygo_agent::bench::median_max(&t.train_s);
    let (dec_med, dec_max) = staygo_agent::bench::median_max(&t.decide_s);
    println!(
        "{method}: re-training per mission median {:.3} s, max {:.3} s over {missions} missions; decide() median {:.2} µs, max {:.2} µs (81 points, one core); state digest {:016x}",
        train_med,
        train_max,
        dec_med * 1e6,
        dec_max * 1e6,
        t.state_digest
    );
    Ok(())
}

/// Prints, by event probability, the expected cost of stay, go and the best slow go, and what the
/// three-way choice saves over the two-way one (docs/go-slow.md).
fn sweep_go_slow(
    leg: f64,
    proc_t: f64,
    speed_step: Option<f64>,
    p_step: f64,
    config: Option<&Path>,
) -> anyhow::Result<()> {
    use staygo_agent::decision::go_slow::{self, GoSlowParams, SlowSpeed};
    let config = load_config(config)?;
    let flight = config.flight;
    if !(leg.is_finite() && leg > 0.0) {
        bail!("--leg: {leg} must be a positive number of metres");
    }
    if !(proc_t.is_finite() && proc_t > 0.0) {
        bail!("--proc-t: {proc_t} must be a positive number of seconds");
    }
    if !((1e-4..=0.5).contains(&p_step)) {
        bail!("--p-step: {p_step} must be between 0.0001 and 0.5");
    }
    let speeds: Vec<SlowSpeed> = match speed_step {
        Some(step) if step.is_finite() && step >= 0.01 && step < flight.cruise_speed => {
            let n = (flight.cruise_speed / step).ceil() as usize;
            GoSlowParams { speeds: (1..n).map(|k| k as f64 * step).collect() }.slow_speeds(flight.cruise_speed)
        }
        Some(step) => {
            bail!("--speed-step: {step} must be at least 0.01 and below the cruise speed {}", flight.cruise_speed)
        }
        None => config.methods.go_slow.slow_speeds(flight.cruise_speed),
    };
    let steps = (1.0 / p_step).round() as usize;
    let ps: Vec<f64> = (0..=steps).map(|k| (k as f64 * p_step).min(1.0)).collect();
    let rows = go_slow::sweep(flight, leg, proc_t, &speeds, &ps);
    println!(
        "# Go slowly: expected cost per point, {leg} m leg, procT {proc_t} s, cruise {} m/s, a = {} m/s², {} slow speeds\n",
        flight.cruise_speed,
        flight.acceleration,
        speeds.len()
    );
    println!("| p | stay s | go s | best slow go | three-way | saves s |\n|---|---|---|---|---|---|");
    for r in &rows {
        let best = match r.best {
            Decision::Stay => "stay".to_string(),
            Decision::Go => "go".to_string(),
            Decision::GoSlow(v) => format!("go at {} m/s", v.m_s()),
        };
        println!(
            "| {:.4} | {:.4} | {:.4} | {} m/s: {:.4} | {best} | {:.4} |",
            r.p,
            r.stay,
            r.go,
            r.slow.0.m_s(),
            r.slow.1,
            r.gain
        );
    }
    let wins: Vec<_> = rows.iter().filter(|r| r.gain > 0.0).collect();
    match (wins.first(), wins.last(), wins.iter().max_by(|a, b| a.gain.total_cmp(&b.gain))) {
        (Some(lo), Some(hi), Some(top)) => println!(
            "\nA slow go is the cheapest for p in [{:.4}, {:.4}]; at most {:.4} s saved per point (p = {:.4}, {:.3} % of the two-way cost).",
            lo.p,
            hi.p,
            top.gain,
            top.p,
            100.0 * top.gain / top.stay.min(top.go)
        ),
        _ => println!("\nA slow go is never the cheapest at these probabilities."),
    }
    Ok(())
}

/// Sweeps the regression baseline's parameters over the study's four scenarios and ranks them by
/// the mean, over the scenarios, of (max + median) increase.
fn sweep_regression(runs: usize, seed: u64, jobs: Option<usize>, out: &Path) -> anyhow::Result<()> {
    use staygo_agent::decision::{MethodParams, RegressionParams};
    use staygo_agent::eval::{REFERENCE, metrics};
    init_plain_logs();
    let route = experiment_plan(None)?;
    let flight = staygo_agent::flight::FlightModel::default();
    let geometry = staygo_agent::decision::Geometry::from_route(&route, flight);
    let rings = scenarios::rings(&geometry.positions);
    let chosen: Vec<_> = scenarios::STUDY.iter().filter_map(|n| scenarios::builtin(n, &rings, seed)).collect();
    let exp = staygo_agent::eval::Experiment {
        route,
        flight,
        params: MethodParams::default(),
        scenarios: chosen,
        methods: vec!["regression".into()],
        runs,
        seed,
        threads: threads(jobs)?,
        traces: None,
        resume: false,
    };
    let inputs = exp.inputs(None)?;
    let reference = exp.fly(&inputs, &[REFERENCE.to_string()], &MethodParams::default(), None)?;
    let mut rows = Vec::new();
    for window in [5, 10, 20, 40] {
        for max_depth in [1, 2, 3, 5] {
            for anomaly_threshold in [0.4, 0.5, 0.6, 2.0] {
                let params = MethodParams {
                    regression: RegressionParams { window, max_depth, anomaly_threshold },
                    ..MethodParams::default()
                };
                let flown = exp.fly(&inputs, &["regression".to_string()], &params, None)?;
                let figs: Vec<metrics::Figures> = (0..exp.scenarios.len())
                    .map(|s| {
                        let runs: Vec<&[_]> = flown[s][0].iter().map(Vec::as_slice).collect();
                        let refr: Vec<&[_]> = reference[s][0].iter().map(Vec::as_slice).collect();
                        metrics::figures(&metrics::series("regression", &runs, &refr))
                    })
                    .collect();
                let score =
                    figs.iter().map(|f| (f.max_increase + f.median_increase) / 2.0).sum::<f64>() / figs.len() as f64;
                rows.push((score, window, max_depth, anomaly_threshold, figs));
            }
        }
    }
    rows.sort_by(|a, b| a.0.total_cmp(&b.0));
    let mut table = format!(
        "# Regression baseline sweep: {runs} runs, seed {seed}, study scenarios\n\n\
         Score: mean over the scenarios of (max + median) / 2 mission-time increase vs knowledgeable.\n\
         Threshold 2.0 = the anomaly detector never fires.\n\n\
         | rank | window | max_depth | anomaly_threshold | score | {} |\n|---|---|---|---|---|{}\n",
        exp.scenarios.iter().map(|s| format!("{} max / median", s.name)).collect::<Vec<_>>().join(" | "),
        "---|".repeat(exp.scenarios.len())
    );
    for (rank, (score, w, d, t, figs)) in rows.iter().enumerate() {
        let cells: Vec<String> = figs
            .iter()
            .map(|f| format!("{:.1} % / {:.1} %", 100.0 * f.max_increase, 100.0 * f.median_increase))
            .collect();
        table.push_str(&format!(
            "| {} | {w} | {d} | {t} | {:.2} % | {} |\n",
            rank + 1,
            100.0 * score,
            cells.join(" | ")
        ));
    }
    std::fs::write(out, &table).with_context(|| format!("{}: cannot write", out.display()))?;
    print!("{table}");
    Ok(())
}

fn plan_command(action: PlanCommand) -> anyhow::Result<()> {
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

/// `S`/`G`/`g` (stay, go, go slowly) per point (`-` where no decision was taken), in route order.
fn decision_string(report: &MissionReport) -> String {
    report
        .decisions()
        .into_iter()
        .map(|d| match d {
            Some(Decision::Stay) => 'S',
            Some(Decision::Go) => 'G',
            Some(Decision::GoSlow(_)) => 'g',
            None => '-',
        })
        .collect()
}

fn summary_line(report: &MissionReport, summary: Summary) -> String {
    let usage = staygo_agent::resources::usage().map(|u| u.reported());
    match summary {
        Summary::Json => json!({
            "mission": report.mission,
            "method": report.method,
            "mission_time_s": report.mission_time_s,
            "stays": report.stays(),
            "goes": report.goes(),
            "slow_goes": report.slow_goes(),
            "events": report.events(),
            "returns": report.returns(),
            "decisions": decision_string(report),
            // Of the whole process so far (SPEC §10: under 20 MB resident while flying).
            "peak_rss_mb": usage.map(|u| u.0),
            "rss_mb": usage.and_then(|u| u.1),
            "cpu_s": usage.map(|u| u.2),
        })
        .to_string(),
        Summary::Text => format!(
            "mission {} ({}): {:.1} s, {} stays, {} goes{}, {} events, {} returns  {}",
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
            decision_string(report)
        ),
    }
}
