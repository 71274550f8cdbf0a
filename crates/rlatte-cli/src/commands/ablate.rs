//! `rlatte ablate`: an R-LAtte variant and the full model on the same seeds
//! (or every variant with `--all`), through the grid of `grid.rs`.

use super::grid::{run_grid, GridOptions, Job};
use crate::config::EncoderKind;
use rlatte_encoder::Variant;
use anyhow::{bail, Result};
use rlatte_envs::task::Task;

/// Arguments of `rlatte ablate`.
#[derive(Debug, clap::Args)]
pub struct AblateArgs {
    /// Variant: stack-then-encode, hadamard-before, hadamard-after, add or concat.
    #[arg(long, required_unless_present = "all")]
    variant: Option<Variant>,
    /// Run every variant.
    #[arg(long, conflicts_with = "variant")]
    all: bool,
    /// Task.
    #[arg(long, default_value = "cartpole_swingup")]
    task: Task,
    /// Number of seeds (seeds 1..=N).
    #[arg(long, default_value_t = 3)]
    seeds: u64,
    /// Options shared by every run of the grid.
    #[command(flatten)]
    grid: GridOptions,
}

/// Run the command.
pub fn run(args: &AblateArgs) -> Result<()> {
    let task = args.task;
    if args.seeds == 0 {
        bail!("--seeds must be at least 1");
    }
    let ablations: Vec<Variant> = Variant::ALL
        .into_iter()
        .filter(|v| *v != Variant::Full)
        .collect();
    let variants: Vec<Variant> = match args.variant {
        _ if args.all => ablations,
        Some(v) if v != Variant::Full => vec![v],
        _ => bail!(
            "--variant: `full` is not an ablation; use one of {} (full R-LAtte always runs alongside)",
            ablations.iter().map(|v| v.as_str()).collect::<Vec<_>>().join(", ")
        ),
    };
    let mut jobs = Vec::new();
    for seed in 1..=args.seeds {
        for v in std::iter::once(None).chain(variants.iter().copied().map(Some)) {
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
