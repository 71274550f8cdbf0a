//! `rlatte ablate`.

use anyhow::Result;

/// Arguments of `rlatte ablate`.
#[derive(Debug, clap::Args)]
pub struct AblateArgs {}

/// Run the command.
pub fn run(_args: &AblateArgs) -> Result<()> {
    Err(super::common::not_available(""))
}
