//! `rlatte ablate`: an R-LAtte variant and the full model on the same seeds
//! (or every variant with `--all`), through the grid of `grid.rs`.

use super::grid::{run_grid, GridOptions, Job};
use crate::config::{EncoderKind, ABLATIONS};
use anyhow::{anyhow, bail, Result};
use rlatte_envs::task::Task;

/// Arguments of `rlatte ablate`.
#[derive(Debug, clap::Args)]
pub struct AblateArgs {
    /// Variant: stack-then-encode, hadamard-before, hadamard-after, add or concat.
    #[arg(long, required_unless_present = "all")]
    variant: Option<String>,
    /// Run every variant.
    #[arg(long, conflicts_with = "variant")]
    all: bool,
    /// Task.
    #[arg(long, default_value = "cartpole_swingup")]
    task: String,
    /// Number of seeds (seeds 1..=N).
    #[arg(long, default_value_t = 3)]
    seeds: u64,
    /// Options shared by every run of the grid.
    #[command(flatten)]
    grid: GridOptions,
}

/// Run the command.
pub fn run(args: &AblateArgs) -> Result<()> {
    let task: Task = args.task.parse().map_err(|e| anyhow!("--task: {e}"))?;
    if args.seeds == 0 {
        bail!("--seeds must be at least 1");
    }
    let variants: Vec<String> = if args.all {
        ABLATIONS.iter().map(|a| a.0.to_string()).collect()
    } else {
        let v = args.variant.clone().unwrap_or_default();
        if v == "full" || crate::config::ablation_ron(&v).is_none() {
            bail!(
                "--variant: `{v}` is not an ablation; use one of {} (full R-LAtte always runs alongside)",
                ABLATIONS.iter().map(|a| a.0).collect::<Vec<_>>().join(", ")
            );
        }
        vec![v]
    };
    let mut jobs = Vec::new();
    for seed in 1..=args.seeds {
        for v in std::iter::once(None).chain(variants.iter().cloned().map(Some)) {
            jobs.push(Job {
                agent: crate::config::AgentKind::Sac,
                task,
                encoder: EncoderKind::Rlatte,
                variant: v,
                seed,
            });
        }
    }
    run_grid(
        &jobs,
        &args.grid,
    )
}
