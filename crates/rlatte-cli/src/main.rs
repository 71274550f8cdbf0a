//! The `rlatte` binary: the experiment runner behind `cargo xtask`.
//!
//! Each subcommand lives in its own file under `src/commands/`; `commands/mod.rs`
//! lists them in one macro call. Configuration is in `config/`, run folders in
//! `run_dir.rs`, whole-file writes in `atomic_file.rs`, CSV files in `csv.rs`, figures in `plot.rs`, the progress bar
//! and log routing in `progress.rs`.

mod atomic_file;
mod bc_files;
mod commands;
mod config;
mod csv;
mod device;
mod envs;
#[cfg(test)]
mod mutation;
mod plot;
mod plot_bc;
mod progress;
mod run_dir;
mod run_lock;
mod run_log;
mod signals;
mod tensorboard;
mod text_file;

use clap::Parser;
use std::process::ExitCode;

/// Reinforcement learning from pixels with the R-LAtte attention encoder.
///
/// Logs go to stderr through `tracing` (set RUST_LOG, default `info`).
#[derive(Debug, Parser)]
#[command(name = "rlatte", version, propagate_version = true)]
struct Cli {
    #[command(subcommand)]
    command: commands::Command,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    progress::init_logging();
    // tensors of 5–33 MB are allocated and freed every update: reuse them
    // rather than re-fault fresh pages (see rlatte_nn::allocator)
    rlatte_nn::allocator::keep_freed_memory();
    // a misspelt cap would otherwise be ignored by the kernels: refuse it
    // before any work starts
    if let Err(e) = rlatte_nn::kernels::cpu_isa_env_cap() {
        progress::clear();
        eprintln!("error: {e}");
        return ExitCode::FAILURE;
    }
    match cli.command.run() {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            progress::clear();
            if let Some(i) = e.downcast_ref::<signals::Interrupted>() {
                eprintln!("stopped: {i}");
                return ExitCode::from(signals::INTERRUPTED_EXIT);
            }
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
