//! `rlatte params`.

use anyhow::Result;

/// Arguments of `rlatte params`.
#[derive(Debug, clap::Args)]
pub struct ParamsArgs {}

/// Run the command.
pub fn run(_args: &ParamsArgs) -> Result<()> {
    Err(super::common::not_available("rlatte-encoder's EncoderConfig"))
}
