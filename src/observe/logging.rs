//! The process's one tracing subscriber: human-readable text or one JSON object per line, on
//! stderr, filtered by `RUST_LOG` (else a default level).
//!
//! Text is coloured only when stderr is a terminal: logs redirected to a file, or collected
//! from a container's output, would otherwise be full of ANSI escape codes.

use std::io::IsTerminal;
use tracing_subscriber::EnvFilter;

/// How log lines are written.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum LogFormat {
    /// One human-readable line per event; colour only on a terminal.
    Text,
    /// One JSON object per line, the event's fields at the top level next to `timestamp`,
    /// `level`, `target` and `message` (what log collectors index without parsing text).
    Json,
}

/// Installs the global subscriber. The filter comes from `RUST_LOG` when it is set and
/// valid, else from `default_level` (e.g. `info`). A second call leaves the first subscriber
/// in place.
pub fn init(format: LogFormat, default_level: &str) {
    let filter =
        EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new(default_level));
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr);
    let installed = match format {
        LogFormat::Text => builder
            .with_ansi(std::io::stderr().is_terminal())
            .try_init(),
        LogFormat::Json => builder
            .json()
            .flatten_event(true)
            .with_ansi(false)
            .try_init(),
    };
    // Only fails when a subscriber is already installed, which then stays.
    drop(installed);
}
