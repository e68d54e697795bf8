//! `mantra dataset slice`: a subset of a stored data set as a new data set. (Being written.)

use super::ClientOpts;
use super::client::CliError;
use clap::Args;

/// The arguments of `dataset slice`.
#[derive(Debug, Args)]
pub struct SliceArgs {
    /// The data set to take rows from.
    pub id: String,
}

pub async fn run(_opts: &ClientOpts, _args: SliceArgs) -> Result<(), CliError> {
    Err(CliError::local("dataset slice is not built yet"))
}
