//! `rlatte sweep`: a grid of tasks × encoders × seeds (see `grid.rs`), run
//! here or written as a Slurm job array (`--slurm`, see `slurm/`); also the
//! two halves of a Slurm grid: one cell (`--grid FILE --cell I`) and the
//! grid's state (`--status DIR`).

use rlatte_sac::AugmentationKind;
use super::grid::{parse_seeds, run_grid, GridOptions, Job};
use crate::config::{AgentKind, EncoderKind};
use anyhow::{anyhow, bail, Result};
use rlatte_encoder::Variant;
use rlatte_envs::task::Task;
use std::path::PathBuf;

/// Arguments of `rlatte sweep`.
#[derive(Debug, clap::Args)]
pub struct SweepArgs {
    /// Tasks, comma-separated (e.g. cartpole_swingup,walker_walk).
    #[arg(long, value_delimiter = ',', default_value = "cartpole_swingup")]
    tasks: Vec<Task>,
    /// Encoders, comma-separated: rlatte, pixel, state, rlatte-<variant> (e.g.
    /// rlatte-concat), drq (the whole DrQ agent, `--agent drq`) or dreamer
    /// (`--agent dreamer`; its --config overlay is a Dreamer one).
    #[arg(long, default_value = "rlatte")]
    encoders: String,
    /// Seeds: a list and/or inclusive ranges, e.g. 1,2,3 or 1..3.
    #[arg(long, default_value = "1..3")]
    seeds: String,
    /// Options shared by every run of the grid.
    #[command(flatten)]
    grid: GridOptions,
    /// Augmentation of every pixel run: none, crop or shift.
    #[arg(long)]
    aug: Option<AugmentationKind>,
    /// Run one cell of a grid file written by `--slurm` (what each array task runs).
    #[arg(long = "grid", value_name = "FILE", requires = "cell", conflicts_with = "status")]
    grid_file: Option<PathBuf>,
    /// The cell of --grid to run (0-based: $SLURM_ARRAY_TASK_ID).
    #[arg(long, requires = "grid_file")]
    cell: Option<usize>,
    /// List the cells of the Slurm grid in DIR: done, started, not started or failed.
    #[arg(long, value_name = "DIR")]
    status: Option<PathBuf>,
}

/// Parse `rlatte`, `pixel`, `state`, `drq`, `dreamer` or `rlatte-<variant>`.
pub fn parse_encoder(s: &str) -> Result<(AgentKind, EncoderKind, Option<Variant>)> {
    let sac = |(e, v)| (AgentKind::Sac, e, v);
    match s {
        "rlatte" => Ok(sac((EncoderKind::Rlatte, None))),
        "pixel" => Ok(sac((EncoderKind::Pixel, None))),
        "state" => Ok(sac((EncoderKind::State, None))),
        "drq" => Ok((AgentKind::Drq, EncoderKind::Pixel, None)),
        // Dreamer's own networks: the encoder field is not used
        "dreamer" => Ok((AgentKind::Dreamer, EncoderKind::Pixel, None)),
        _ => {
            let v = s.strip_prefix("rlatte-").ok_or_else(|| {
                anyhow!(
                    "unknown encoder `{s}`: use rlatte, pixel, state, drq, dreamer or rlatte-<variant>"
                )
            })?;
            let v: Variant = v.parse().map_err(|e| anyhow!("`{s}`: {e}"))?;
            Ok(sac((EncoderKind::Rlatte, Some(v))))
        }
    }
}

/// Run the command.
pub fn run(args: &SweepArgs) -> Result<()> {
    if let (Some(grid), Some(cell)) = (&args.grid_file, args.cell) {
        return super::slurm::cell::run(grid, cell, args.grid.device.device);
    }
    if let Some(dir) = &args.status {
        return super::slurm::status::run(dir);
    }
    let tasks = &args.tasks;
    let encoders = args
        .encoders
        .split(',')
        .map(str::trim)
        .filter(|t| !t.is_empty())
        .map(parse_encoder)
        .collect::<Result<Vec<_>>>()?;
    let seeds = parse_seeds(&args.seeds)?;
    if tasks.is_empty() || encoders.is_empty() {
        bail!("give at least one task and one encoder");
    }
    let mut jobs = Vec::new();
    for &task in tasks {
        for (agent, encoder, variant) in &encoders {
            for &seed in &seeds {
                jobs.push(Job {
                    agent: *agent,
                    task,
                    encoder: *encoder,
                    variant: *variant,
                    seed,
                });
            }
        }
    }
    run_grid(
        &jobs,
        &GridOptions {
            aug: args.aug,
            ..args.grid.clone()
        },
    )
}
