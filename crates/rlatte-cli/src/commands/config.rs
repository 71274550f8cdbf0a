//! `rlatte config`: print the resolved configuration for the given flags.

use super::common::ExperimentFlags;
use anyhow::Result;

/// Arguments of `rlatte config`.
#[derive(Debug, clap::Args)]
pub struct ConfigArgs {
    #[command(flatten)]
    flags: ExperimentFlags,
}

/// Compose, validate and print the configuration as RON.
pub fn run(args: &ConfigArgs) -> Result<()> {
    let cfg = args.flags.resolve()?;
    println!("{}", cfg.to_ron()?);
    Ok(())
}
