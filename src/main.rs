//! The `mantra` binary: parse the command line, set up logging, run, report failures.

use mantra::cli::{Command, parse, run};
use mantra::observe::logging::{self, LogFormat};
use std::process::ExitCode;

#[tokio::main]
async fn main() -> ExitCode {
    let cli = parse();
    let (format, default_level) = match &cli.command {
        Command::Serve(args) => (args.log_format, "info"),
        _ => (LogFormat::Text, "warn"),
    };
    logging::init(format, default_level);
    match run(cli).await {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}
