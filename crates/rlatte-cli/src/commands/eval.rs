//! `rlatte eval`.

use anyhow::Result;

/// Arguments of `rlatte eval`.
#[derive(Debug, clap::Args)]
pub struct EvalArgs {}

/// Run the command.
pub fn run(_args: &EvalArgs) -> Result<()> {
    Err(super::common::not_available("rlatte-sac's agent and checkpoint loading"))
}
