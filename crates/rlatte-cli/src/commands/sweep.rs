//! `rlatte sweep`.

use anyhow::Result;

/// Arguments of `rlatte sweep`.
#[derive(Debug, clap::Args)]
pub struct SweepArgs {}

/// Run the command.
pub fn run(_args: &SweepArgs) -> Result<()> {
    Err(super::common::not_available(""))
}
