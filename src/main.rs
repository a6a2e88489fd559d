//! `staygo-agent`: the command line. Flies missions with the simulated vehicle or a real autopilot
//! over MAVLink, printing one summary per mission on stdout (logs go to stderr), and offers the
//! plan tools, the evaluation, the benchmarks and the sweeps. It parses the arguments and hands
//! over: the work is in the library ([`staygo_agent::daemon`], [`staygo_agent::simulator`],
//! [`staygo_agent::eval`]).

mod cli;

use std::process::ExitCode;

use clap::Parser as _;

use cli::{Cli, Command};

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Some(Command::Check(args)) => cli::check::run(args),
        Some(Command::Report(args)) => cli::report::run(args),
        Some(Command::Plan { action }) => cli::plan::run(action),
        Some(Command::Experiment(args)) => cli::research::experiment(args),
        Some(Command::Bench { what }) => cli::research::bench(what),
        Some(Command::Sweep { what }) => cli::research::sweep(what),
        None => cli::run::run(cli.run),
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
    staygo_agent::one_line(&line)
}
