//! `rlatte attention`.

use anyhow::Result;

/// Arguments of `rlatte attention`.
#[derive(Debug, clap::Args)]
pub struct AttentionArgs {}

/// Run the command.
pub fn run(_args: &AttentionArgs) -> Result<()> {
    Err(super::common::not_available("rlatte-encoder's forward_maps"))
}
