//! `mantra dataset import`: a ROS 2 bag (MCAP) to a data set. (Being written.)

use super::ClientOpts;
use super::client::CliError;
use clap::Args;
use std::path::PathBuf;

/// The arguments of `dataset import`.
#[derive(Debug, Args)]
pub struct ImportArgs {
    /// The MCAP file.
    pub bag: PathBuf,
}

pub async fn run(_opts: &ClientOpts, _args: ImportArgs) -> Result<(), CliError> {
    Err(CliError::local("dataset import is not built yet"))
}
