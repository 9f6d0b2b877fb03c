//! The `occ` command line: simulate, inspect, benchmark (and, in later issues,
//! supervise the process graph). Subcommands and JSON keys follow the command-line
//! contract of DESIGN.md.

mod bank;
mod bench;
mod calibrate;
mod chart;
mod cli;
mod critic_table;
mod dp;
mod eval;
mod export;
mod graph_run;
mod metrics;
mod output;
mod plan_rows;
mod recover;
mod render;
mod sensor;
mod sim;
mod train;

pub use cli::{Cli, Command, parse_duration_s};

use std::process::ExitCode;

use clap::Parser;

/// Parses the command line, sets up logging, runs the command, and turns an error
/// into a message on stderr and a non-zero exit code.
pub fn main_entry() -> ExitCode {
    let cli = Cli::parse();
    init_tracing(cli.verbose);
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            output::error(&e);
            if is_config_error(&e) {
                ExitCode::from(EXIT_CONFIG)
            } else {
                ExitCode::FAILURE
            }
        }
    }
}

/// The exit code of a configuration error (sysexits' EX_CONFIG), as the stages use it.
pub const EXIT_CONFIG: u8 = 78;

/// A graph file or a setting that is wrong: `occ` exits with [`EXIT_CONFIG`].
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct ConfigError(pub String);

/// Whether `e` is, or was caused by, a configuration error: a [`ConfigError`], or a stage
/// that exited with its configuration-error code.
fn is_config_error(e: &anyhow::Error) -> bool {
    e.chain().any(|cause| {
        cause.downcast_ref::<ConfigError>().is_some()
            || matches!(
                cause.downcast_ref::<occ_supervise::SuperviseError>(),
                Some(occ_supervise::SuperviseError::Config { .. })
            )
    })
}

/// Whether `e` is, or was caused by, a stage that failed (crashed, was killed, or hung)
/// and was not restarted: a run that may be tried again, unlike a configuration error.
fn is_stage_failure(e: &anyhow::Error) -> bool {
    e.chain().any(|cause| {
        matches!(
            cause.downcast_ref::<occ_supervise::SuperviseError>(),
            Some(
                occ_supervise::SuperviseError::Failed { .. }
                    | occ_supervise::SuperviseError::RestartBudget { .. }
            )
        )
    })
}

/// The verbosity of `-v` flags, for the stages too.
static VERBOSITY: std::sync::atomic::AtomicU8 = std::sync::atomic::AtomicU8::new(0);

fn level(verbose: u8) -> &'static str {
    match verbose {
        0 => "warn",
        1 => "info",
        2 => "debug",
        _ => "trace",
    }
}

/// The `RUST_LOG` filter of the stage processes: `OCC_LOG` when set, else the level of `-v`.
pub(crate) fn stage_log_filter() -> String {
    std::env::var("OCC_LOG")
        .unwrap_or_else(|_| level(VERBOSITY.load(std::sync::atomic::Ordering::Relaxed)).to_string())
}

fn init_tracing(verbose: u8) {
    VERBOSITY.store(verbose, std::sync::atomic::Ordering::Relaxed);
    let default = level(verbose);
    let filter = tracing_subscriber::EnvFilter::try_from_env("OCC_LOG")
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(default));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .try_init();
}

/// `occ check`: prints the report; a graph with errors fails the command.
fn check(args: &cli::CheckArgs) -> anyhow::Result<()> {
    let report = occ_graph::check(&args.graph);
    output::line(&report.to_string());
    if !report.is_ok() {
        return Err(ConfigError(format!(
            "{}: {} error(s) in the graph file",
            args.graph.display(),
            report.errors.len()
        ))
        .into());
    }
    Ok(())
}

/// Runs one parsed command.
pub fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Sim(args) => sim::run_sim(&args),
        Command::Inspect(args) => sim::run_inspect(&args),
        Command::Demo(args) => sim::run_demo(&args),
        Command::Check(args) => check(&args),
        Command::Run(args) => graph_run::run_mode(occ_graph::Mode::Run, &args),
        Command::Replay(args) => graph_run::run_mode(occ_graph::Mode::Replay, &args),
        Command::Profile(args) => graph_run::run_mode(occ_graph::Mode::Profile, &args),
        Command::Train(args) => train::run_train(&args),
        Command::Eval(args) => eval::run_eval(&args),
        Command::Export(args) => export::run(&args),
        Command::Calibrate(args) => calibrate::run(&args),
        Command::Recover(args) => recover::run(&args),
        Command::Bank(args) => bank::run(&args),
        Command::Chart(args) => chart::run(&args),
        Command::Bench(args) => bench::run(&args),
        Command::Sensor(args) => match &args.command {
            cli::SensorCommand::Replay(a) => sensor::run_replay(a),
        },
    }
}
