//! `coordinator`: runs sweeps of training jobs on local workers or Slurm and answers
//! questions about their results. Everything is in the library; this parses the command
//! line, runs it and maps errors to exit codes: 0 success (every job of a sweep has a
//! result), 1 an error (bad input, a failed command), 3 a sweep that ended with jobs in
//! `error`, 130 interrupted (Ctrl-C).

use clap::Parser;
use groundlab_coordinator::{cli, dispatch, sweep};
use std::process::ExitCode;

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_env("GROUNDLAB_LOG")
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn")),
        )
        .with_writer(std::io::stderr)
        // Colour codes only for a terminal: Slurm task logs and redirected output stay text.
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
    let cli = cli::Cli::parse();
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .expect("a tokio runtime");
    match rt.block_on(cli::run(cli)) {
        Ok(()) => ExitCode::SUCCESS,
        // `coordinator export | head`: the reader has what it wanted.
        Err(e) if cli::is_broken_pipe(&e) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}", cli::message(&e));
            if e.is::<dispatch::Interrupted>() {
                ExitCode::from(130)
            } else if e.is::<sweep::JobsFailed>() {
                ExitCode::from(sweep::JobsFailed::EXIT_CODE)
            } else {
                ExitCode::FAILURE
            }
        }
    }
}
