//! The research commands: `experiment` (the study's evaluation), `bench train`, `sweep regression`
//! and `sweep go-slow`, around [`staygo_agent::eval`] and [`staygo_agent::bench`].

use anyhow::{Context as _, bail};

use staygo_agent::calibration::CalibrationParams;
use staygo_agent::eval::{self, Experiment};

use super::run::load_config;
use super::{BenchCommand, ExperimentArgs, SweepCommand};

/// `--jobs`: threads, every core by default.
fn threads(jobs: Option<usize>) -> anyhow::Result<usize> {
    match jobs {
        Some(0) => bail!("--jobs: must be at least 1"),
        // A build without the `research` feature has no thread pool.
        _ if !cfg!(feature = "research") => Ok(1),
        Some(n) => Ok(n),
        None => Ok(std::thread::available_parallelism().map_or(1, |n| n.get())),
    }
}

/// `n` and `what`, plural unless one: "1 scenario", "4 scenarios".
fn count(n: usize, what: &str) -> String {
    if n == 1 { format!("1 {what}") } else { format!("{n} {what}s") }
}

/// Warnings and errors only: the research commands print their results on stdout.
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

pub fn experiment(args: ExperimentArgs) -> anyhow::Result<()> {
    init_plain_logs();
    let config = load_config(args.config.as_deref())?;
    let route = eval::experiment_route(args.mission.as_deref())?;
    let scenarios = eval::select_scenarios(&args.scenarios, &args.scenario_file, &route, config.flight, args.seed)?;
    let methods = eval::select_methods(&args.methods)?;
    if args.runs == 0 {
        bail!("--runs: must be at least 1");
    }
    let exp = Experiment {
        route,
        flight: config.flight,
        vehicle: config.sim.vehicle,
        calibration: args.calibrate.then_some(CalibrationParams { enabled: true, ..config.calibration }),
        params: config.methods.clone(),
        scenarios,
        methods,
        runs: args.runs,
        seed: args.seed,
        threads: threads(args.jobs)?,
        traces: args.traces.clone(),
        resume: args.resume,
        merge: args.merge,
    };
    let started = std::time::Instant::now();
    if let Some(shard) = args.shard {
        let done = exp.run_shard(&args.out, shard)?;
        eprintln!(
            "shard {shard}: {} of {} runs ({:.1} % of the expected cost) in {:.1} s; kept in {}. \
             When every shard is done, the same command with --merge in place of --shard writes the summary.",
            done.runs,
            done.of,
            100.0 * done.cost_share,
            started.elapsed().as_secs_f64(),
            done.kept.display()
        );
        return Ok(());
    }
    let summary = exp.run(&args.out)?;
    print!("{}", eval::report::table(&summary));
    eprintln!(
        "{} × {} × {} in {:.1} s on {}; outputs in {}",
        count(exp.scenarios.len(), "scenario"),
        count(exp.runs, "run"),
        count(exp.methods.len(), "method"),
        started.elapsed().as_secs_f64(),
        count(exp.threads, "thread"),
        args.out.display()
    );
    Ok(())
}

pub fn bench(what: BenchCommand) -> anyhow::Result<()> {
    let BenchCommand::Train { method, missions, event_prob, config } = what;
    let config = load_config(config.as_deref())?;
    let method = method.parse::<staygo_agent::decision::Method>().map_err(|e| anyhow::anyhow!("--method: {e}"))?;
    if !(0.0..=1.0).contains(&event_prob) {
        bail!("--event-prob: {event_prob} is not a probability (0..=1)");
    }
    let route = eval::study_route();
    let t = staygo_agent::bench::run(&route, config.flight, method, &config.methods, missions, event_prob)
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

pub fn sweep(what: SweepCommand) -> anyhow::Result<()> {
    match what {
        SweepCommand::Regression { runs, seed, jobs, out } => {
            init_plain_logs();
            let table = eval::sweep::regression(runs, seed, threads(jobs)?)?;
            std::fs::write(&out, &table).with_context(|| format!("{}: cannot write", out.display()))?;
            print!("{table}");
        }
        SweepCommand::GoSlow { leg, proc_t, speed_step, p_step, config } => {
            let config = load_config(config.as_deref())?;
            if !(leg.is_finite() && leg > 0.0) {
                bail!("--leg: {leg} must be a positive number of metres");
            }
            if !(proc_t.is_finite() && proc_t > 0.0) {
                bail!("--proc-t: {proc_t} must be a positive number of seconds");
            }
            if !((1e-4..=0.5).contains(&p_step)) {
                bail!("--p-step: {p_step} must be between 0.0001 and 0.5");
            }
            let speeds = eval::sweep::slow_speeds(config.flight, &config.methods.go_slow, speed_step)
                .map_err(|e| anyhow::anyhow!("--speed-step: {e}"))?;
            print!("{}", eval::sweep::go_slow(config.flight, leg, proc_t, &speeds, p_step));
        }
    }
    Ok(())
}
