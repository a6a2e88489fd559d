//! The command line's grammar: every subcommand and flag, with its help. The modules beside it
//! carry the commands out: [`run`] flies missions (the simulator or the daemon), [`plan`] checks and
//! imports plans, [`research`] runs the evaluation, the benchmarks and the sweeps.

pub mod check;
pub mod plan;
pub mod report;
pub mod research;
pub mod run;

use std::path::PathBuf;

use clap::{Parser, Subcommand, ValueEnum};

use staygo_agent::config::LogFormat;
use staygo_agent::vehicle::AbortAction;
use staygo_agent::vehicle::mavlink::StartTrigger;

/// `--version`: the crate's version and the commit it was built from (build.rs).
const VERSION: &str = concat!(env!("CARGO_PKG_VERSION"), " (", env!("STAYGO_GIT"), ")");

#[derive(Debug, Parser)]
#[command(
    name = "staygo-agent",
    version = VERSION,
    about = "Learns, mission after mission, whether a drone should stay or go",
    args_conflicts_with_subcommands = true,
    subcommand_negates_reqs = true
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Option<Command>,
    #[command(flatten)]
    pub run: RunArgs,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Check everything that can be checked before a flight, without arming: the config, the plan,
    /// the payload programs and folder, the state directory, the autopilot and its home, the
    /// battery (the shipped unit's ExecStartPre=). Takes the same flags as a run.
    Check(RunArgs),
    /// What was learned, at a glance: per point and per mission, from the state and the mission
    /// log, without flying (docs/cli.md#report).
    Report(ReportArgs),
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
pub struct ReportArgs {
    /// The plan flown: its file, or autopilot (the mission last read from the autopilot, as kept in the state directory).
    #[arg(long, value_name = "PLAN")]
    pub mission: PathBuf,
    /// Where learned state and mission logs are kept [default: staygo-state, or agent.state_dir of --config].
    #[arg(long, value_name = "DIR")]
    pub state_dir: Option<PathBuf>,
    /// The decision method whose state and log to read [default: perceptron, or agent.method of --config].
    #[arg(long, value_name = "NAME")]
    pub method: Option<String>,
    /// Configuration file (TOML): the flight model and the methods' parameters.
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Print the report as one JSON object instead of text.
    #[arg(long)]
    pub json: bool,
    /// Also write the points, home and the path as GeoJSON (for QGIS, geojson.io, any web map).
    #[arg(long, value_name = "FILE")]
    pub geojson: Option<PathBuf>,
    /// Also draw the map of what was learned and the time saved per mission, as a PNG.
    #[arg(long, value_name = "FILE")]
    pub png: Option<PathBuf>,
}

#[derive(Debug, clap::Args)]
pub struct ExperimentArgs {
    /// all, study (A-fast,A-slow,B-fast,B-slow), none (only --scenario-file), or a comma-separated list of built-in scenarios.
    #[arg(long, default_value = "all")]
    pub scenarios: String,
    /// A scenario from a file (JSON: name, description, missions); may be repeated.
    #[arg(long, value_name = "FILE")]
    pub scenario_file: Vec<PathBuf>,
    /// classic (every method but the RL agents: seconds), rl (the RL agents: hours), all, or a
    /// comma-separated list of methods. The time it will take is said before it starts.
    #[arg(long, default_value = "classic")]
    pub methods: String,
    /// Runs per scenario (each with its own events).
    #[arg(long, default_value_t = 20)]
    pub runs: usize,
    /// Seed of the event draws.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Where the outputs go.
    #[arg(long, default_value = "results")]
    pub out: PathBuf,
    /// Threads (default: every core).
    #[arg(long)]
    pub jobs: Option<usize>,
    /// Replay the traces stored under this folder (an earlier run's <out>/traces).
    #[arg(long, value_name = "DIR")]
    pub traces: Option<PathBuf>,
    /// The plan (default: the study's 9×9 grid, examples/grid9x9.json).
    #[arg(long, value_name = "PLAN")]
    pub mission: Option<PathBuf>,
    /// Configuration: flight model and method parameters.
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Continue a stopped experiment: reuse the runs it finished under <out>/runs (only those
    /// flown with the same version, seed, parameters, plan and events), fly the rest.
    #[arg(long)]
    pub resume: bool,
    /// Fly only part K of N of the runs into <out>/runs, balanced by expected cost, and write no
    /// summary: for a batch scheduler's array of tasks (docs/cluster.md). Then --merge.
    #[arg(long, value_name = "K/N", conflicts_with = "merge")]
    pub shard: Option<staygo_agent::eval::Shard>,
    /// Assemble the summary from the runs every shard kept under <out>/runs, flying nothing: an
    /// error says how many runs are missing and names the first.
    #[arg(long)]
    pub merge: bool,
    /// Decide with the flight model calibrated by flying, as the daemon does (docs/calibration.md),
    /// with `[calibration]`'s window and minimum; the study's evaluation is uncalibrated. Matters
    /// when the simulated vehicle flies otherwise than the model (`[sim.vehicle]`).
    #[arg(long)]
    pub calibrate: bool,
}

#[derive(Debug, Subcommand)]
pub enum BenchCommand {
    /// Re-training time per mission (median and max) on the study's 81-point plan.
    Train {
        /// The method to train (any name --method takes; the RL agents are the ones that train).
        #[arg(long)]
        method: String,
        /// Missions flown, each followed by the training it measures.
        #[arg(long, default_value_t = 10)]
        missions: u64,
        /// Event probability at every point.
        #[arg(long, default_value_t = 0.3)]
        event_prob: f64,
        /// Configuration whose [methods.*] parameters are trained with.
        #[arg(long, value_name = "FILE")]
        config: Option<PathBuf>,
    },
}

#[derive(Debug, Subcommand)]
pub enum SweepCommand {
    /// The regression baseline's window, tree depth and anomaly threshold over the study's scenarios.
    Regression {
        /// Runs per scenario, each with its own events.
        #[arg(long, default_value_t = 20)]
        runs: usize,
        /// Seed of the sweep's events: not the evaluation's default (1), so the defaults are not
        /// tuned on the very events they are then judged on.
        #[arg(long, default_value_t = 2)]
        seed: u64,
        /// Threads (default: every core).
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
        /// Configuration whose flight model and [methods.go_slow] are used.
        #[arg(long, value_name = "FILE")]
        config: Option<PathBuf>,
    },
}

#[derive(Debug, Subcommand)]
pub enum PlanCommand {
    /// Check a plan file; prints a one-line summary, or the first error.
    Validate {
        /// The plan (JSON) to check.
        file: PathBuf,
        /// Configuration whose flight model estimates the mission time, and whose [battery] the
        /// flights needed.
        #[arg(long, value_name = "FILE")]
        config: Option<PathBuf>,
        /// The agent's state directory: its vehicle's calibration and measured drain are used.
        #[arg(long, value_name = "DIR")]
        state_dir: Option<PathBuf>,
    },
    /// Convert a QGroundControl .plan or Mission Planner .waypoints file into a plan.
    Import {
        /// The QGroundControl .plan or Mission Planner .waypoints file.
        file: PathBuf,
        /// The plan's name (default: the file's stem).
        #[arg(long)]
        name: Option<String>,
        /// Write the plan here instead of stdout (an existing file only with --force).
        #[arg(long, value_name = "FILE")]
        out: Option<PathBuf>,
        /// Replace the --out file if it exists.
        #[arg(long, requires = "out")]
        force: bool,
    },
}

#[derive(Debug, clap::Args)]
pub struct RunArgs {
    /// The mission plan (JSON), or autopilot: the mission uploaded to the vehicle, read before every mission [default: agent.mission of --config].
    #[arg(long, value_name = "PLAN")]
    pub mission: Option<PathBuf>,
    /// Configuration file (TOML); defaults are those of config/staygo.toml.
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Which vehicle to fly [default: sim, or mavlink when --connect is given].
    #[arg(long, value_enum)]
    pub autopilot: Option<Autopilot>,
    /// MAVLink connection, as MAVProxy or MAVSDK write it: udpin:HOST:PORT (listen), udpout:HOST:PORT (send), tcp:HOST:PORT, tcpin:HOST:PORT, /dev/ttyACM0,57600, udpin://:14540, serial:///dev/ttyACM0:57600 [default: udpin:127.0.0.1:14540]
    #[arg(long, value_name = "URL")]
    pub connect: Option<String>,
    /// What starts each mission with --autopilot mavlink [default: now, or mavlink.start of --config].
    #[arg(long, value_enum)]
    pub start: Option<StartTrigger>,
    /// What the vehicle does when a mission is given up [default: rtl, or mavlink.abort_action of --config].
    #[arg(long, value_enum)]
    pub abort_action: Option<AbortAction>,
    /// Write every MAVLink frame sent and heard to STATE_DIR/tlog/, as QGC and MAVProxy write .tlog files [default: off, or mavlink.tlog of --config].
    #[arg(long)]
    pub tlog: bool,
    /// Decision method (docs/methods.md): stay, go, go-slow, 2bit, regression, regression-tuned, regression-pooled, perceptron, bayes, bayes-slow, dqn, a2c, ppo, their -fresh forms, dqn-reload, each RL name with -index (dqn-index, ppo-fresh-index, …); knowledgeable and knowledgeable-slow in the simulator only [default: perceptron, or agent.method of --config].
    #[arg(long, value_name = "NAME")]
    pub method: Option<String>,
    /// Missions to fly in this run; 0 = until stopped [default: 1, or agent.missions of --config].
    #[arg(long, value_name = "N")]
    pub missions: Option<u64>,
    /// Where learned state and mission logs are kept [default: staygo-state, or agent.state_dir of --config].
    #[arg(long, value_name = "DIR")]
    pub state_dir: Option<PathBuf>,
    /// Seed of the simulated event draws [default: 1, or sim.seed of --config].
    #[arg(long, value_name = "S")]
    pub seed: Option<u64>,
    /// Simulated event probability at every point, 0..=1 [default: 0.3, or sim.event_prob of --config].
    #[arg(long, value_name = "P", value_parser = parse_probability, conflicts_with_all = ["prob_map", "events"])]
    pub event_prob: Option<f64>,
    /// Simulated event probabilities per point: a JSON array in route order.
    #[arg(long, value_name = "FILE", conflicts_with = "events")]
    pub prob_map: Option<PathBuf>,
    /// Replay an event trace (CSV, one row per mission) instead of drawing events.
    #[arg(long, value_name = "TRACE")]
    pub events: Option<PathBuf>,
    /// Per-mission summary on stdout.
    #[arg(long, value_enum, default_value_t = Summary::Text)]
    pub summary: Summary,
    /// Log format on stderr (overrides [log] format).
    #[arg(long, value_enum)]
    pub log_format: Option<LogFormat>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Autopilot {
    /// The built-in simulated vehicle and payload, in virtual time.
    Sim,
    /// A PX4 or ArduPilot autopilot over MAVLink, with the configured payload commands.
    Mavlink,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Summary {
    /// One human-readable line per mission.
    Text,
    /// One JSON object per mission.
    Json,
}

pub fn parse_probability(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(p) if (0.0..=1.0).contains(&p) => Ok(p),
        _ => Err(format!("{s:?} is not a probability (0..=1)")),
    }
}

#[cfg(test)]
mod tests {
    use clap::CommandFactory;

    use super::Cli;
    use staygo_agent::config::Config;

    /// Every flag of every command, with its path (`sweep regression --runs`).
    fn flags(cmd: &clap::Command, path: &str, out: &mut Vec<(String, clap::Arg)>) {
        for arg in cmd.get_arguments() {
            if !matches!(arg.get_id().as_str(), "help" | "version") {
                out.push((format!("{path} --{}", arg.get_long().unwrap_or(arg.get_id().as_str())), arg.clone()));
            }
        }
        for sub in cmd.get_subcommands() {
            flags(sub, &format!("{path} {}", sub.get_name()), out);
        }
    }

    #[test]
    fn every_flag_says_what_it_does() {
        let mut all = Vec::new();
        flags(&Cli::command(), "staygo-agent", &mut all);
        let silent: Vec<&String> = all.iter().filter(|(_, a)| a.get_help().is_none()).map(|(p, _)| p).collect();
        assert!(silent.is_empty(), "flags without help: {silent:?}");
    }

    /// The defaults a run's flags fall back to live in the config, so the help says them in words:
    /// they must be the config's.
    #[test]
    fn the_run_flags_say_the_configs_defaults() {
        let d = Config::default();
        let help = |long: &str| {
            let cmd = Cli::command();
            let arg = cmd.get_arguments().find(|a| a.get_long() == Some(long)).unwrap().clone();
            arg.get_help().unwrap().to_string()
        };
        let expect = [
            ("connect", d.mavlink.connect.clone()),
            ("method", d.agent.method.name().to_string()),
            ("missions", d.agent.missions.to_string()),
            ("state-dir", d.agent.state_dir.display().to_string()),
            ("seed", d.sim.seed.to_string()),
            ("event-prob", d.sim.event_prob.to_string()),
            ("start", "now".to_string()),
            ("abort-action", "rtl".to_string()),
        ];
        for (long, value) in expect {
            let text = help(long);
            assert!(text.contains(&format!("[default: {value}")), "--{long}: {text:?} does not say {value}");
        }
        assert_eq!(d.mavlink.start, staygo_agent::vehicle::mavlink::StartTrigger::Now);
        assert_eq!(d.mavlink.abort_action, staygo_agent::vehicle::AbortAction::Rtl);
        assert!(!d.mavlink.tlog && help("tlog").contains("[default: off"));
    }
}
