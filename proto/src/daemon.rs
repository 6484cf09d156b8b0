//! How the coordinator and worker processes start and end: logging to stderr filtered by
//! `RUST_LOG` (default `info`), and an exit code with the whole error chain on failure.

use std::fmt::Display;
use std::io::IsTerminal;
use std::process::ExitCode;

use tracing_subscriber::EnvFilter;

/// Logs to stderr, coloured only on a terminal, at `RUST_LOG`'s levels or `info`.
pub fn init_logging() {
    tracing_subscriber::fmt()
        .with_env_filter(
            EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal())
        .init();
}

/// Success, or `error: ` and the error with its causes (`{:#}`, as anyhow prints a chain)
/// on stderr and a failing exit code.
pub fn exit_code<E: Display>(outcome: Result<(), E>) -> ExitCode {
    match outcome {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
