//! `rlatte config`: print the resolved configuration for the given flags
//! (SAC's, DrQ's, or Dreamer's with `--agent dreamer`).

use super::common::ExperimentFlags;
use crate::config::AgentKind;
use anyhow::{bail, Result};

/// Arguments of `rlatte config`.
#[derive(Debug, clap::Args)]
pub struct ConfigArgs {
    #[command(flatten)]
    flags: ExperimentFlags,
}

/// Compose, validate and print the configuration as RON.
pub fn run(args: &ConfigArgs) -> Result<()> {
    let f = &args.flags;
    if f.agent == Some(AgentKind::Dreamer) {
        if f.encoder.is_some() || f.variant.is_some() || f.aug.is_some() || f.conv_precision.is_some() {
            bail!("--agent dreamer has its own networks: drop --encoder, --variant, --aug and --conv-precision");
        }
        let cfg = crate::config::dreamer::compose(&f.request()?)?;
        println!("{}", cfg.to_ron()?);
        return Ok(());
    }
    let cfg = f.resolve()?;
    println!("{}", cfg.to_ron()?);
    Ok(())
}
