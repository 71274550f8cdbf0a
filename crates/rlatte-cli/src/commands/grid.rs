//! A grid of training runs, shared by `sweep` and `ablate`: each job is one
//! (task, agent, encoder, variant, seed); finished runs are skipped, unfinished ones
//! resumed from their latest checkpoint, missing ones started. Jobs run as
//! child `rlatte train` processes, as many at once as asked. A Dreamer job
//! (`--agent dreamer`) has its own configuration ([`JobConfig::Dreamer`]);
//! the grid's `--config` overlay must then be a Dreamer overlay, and
//! `--conv-precision` and `--aug` (SAC's) are errors for it.

use super::common::ExperimentFlags;
use super::slurm::SlurmArgs;
use crate::config::dreamer::DreamerExperiment;
use crate::config::{AgentKind, EncoderKind, ExperimentConfig};
use crate::device::{DeviceArg, DeviceChoice};
use crate::run_dir::{files, find_runs, run_prefix};
use anyhow::{bail, Context, Result};
use rlatte_encoder::Variant;
use rlatte_envs::task::Task;
use rlatte_nn::kernels::ConvPrecision;
use rlatte_sac::AugmentationKind;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

/// One run of a grid.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Job {
    /// Task.
    pub task: Task,
    /// The whole agent (SAC with `encoder`, DrQ, or Dreamer).
    pub agent: AgentKind,
    /// Encoder kind (SAC's; DrQ's is [`EncoderKind::Pixel`]; not used by
    /// Dreamer, which has its own networks).
    pub encoder: EncoderKind,
    /// R-LAtte variant (`None`: the configuration's, the full model by default).
    pub variant: Option<Variant>,
    /// Seed.
    pub seed: u64,
}

/// A job's resolved configuration: SAC's (also DrQ's) or Dreamer's; a
/// Slurm grid file holds one per cell.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum JobConfig {
    /// A SAC or DrQ run.
    Sac(Box<ExperimentConfig>),
    /// A Dreamer run.
    Dreamer(Box<DreamerExperiment>),
}

impl JobConfig {
    /// The run label (as in the run folder's name).
    pub fn label(&self) -> String {
        match self {
            JobConfig::Sac(c) => c.label(),
            JobConfig::Dreamer(c) => c.label().to_string(),
        }
    }

    /// Every value checked (for configurations read back from a file).
    pub fn validate_or_bail(&self) -> Result<()> {
        match self {
            JobConfig::Sac(c) => c.validate_or_bail(),
            JobConfig::Dreamer(c) => c.validate_or_bail(),
        }
    }
}

impl Job {
    /// The flags `rlatte train` gets for this job.
    fn flags(&self, opts: &GridOptions) -> ExperimentFlags {
        if self.agent == AgentKind::Dreamer {
            return ExperimentFlags {
                agent: Some(AgentKind::Dreamer),
                task: Some(self.task),
                seed: Some(self.seed),
                env_steps: opts.env_steps,
                config: opts.config.clone(),
                ..ExperimentFlags::default()
            };
        }
        ExperimentFlags {
            agent: (self.agent != AgentKind::Sac).then_some(self.agent),
            task: Some(self.task),
            encoder: Some(self.encoder),
            variant: self.variant,
            aug: opts.aug.filter(|_| self.encoder != EncoderKind::State),
            seed: Some(self.seed),
            env_steps: opts.env_steps,
            conv_precision: opts.conv_precision,
            config: opts.config.clone(),
        }
    }

    /// This job's resolved configuration.
    pub fn resolve(&self, opts: &GridOptions) -> Result<JobConfig> {
        let what = || format!("configuration of {} seed {}", self.task, self.seed);
        if self.agent != AgentKind::Dreamer {
            let cfg = self.flags(opts).resolve().with_context(what)?;
            return Ok(JobConfig::Sac(Box::new(cfg)));
        }
        if opts.conv_precision.is_some() || opts.aug.is_some() {
            bail!(
                "Dreamer has its own networks: --conv-precision and --aug do not apply to it; \
                 sweep Dreamer without them (its precision is `dreamer.compute` in a --config overlay)"
            );
        }
        let req = self.flags(opts).request().with_context(what)?;
        let cfg = crate::config::dreamer::compose(&req).with_context(what)?;
        Ok(JobConfig::Dreamer(Box::new(cfg)))
    }

    /// The run label of this job's resolved configuration (as in its folder name).
    fn label(&self, opts: &GridOptions) -> Result<String> {
        Ok(self.resolve(opts)?.label())
    }
}

/// Options every job of a grid shares; `sweep` and `ablate` take them as flags.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct GridOptions {
    /// Folder of the run folders.
    #[arg(long, value_name = "DIR", default_value = "runs")]
    pub runs_root: PathBuf,
    /// Runs at once (each is a child `rlatte train`; with more than 1, logs go to <runs-root>/logs/).
    #[arg(long, default_value_t = 1)]
    pub jobs: usize,
    /// Budget of every run in env steps [default: the configuration's].
    #[arg(long)]
    pub env_steps: Option<u64>,
    /// A RON overlay for every run.
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Convolution precision of every run, f32 or bf16 [default: the configuration's];
    /// bf16 runs are labelled `-bf16` and so form runs of their own.
    #[arg(long)]
    pub conv_precision: Option<ConvPrecision>,
    /// `--aug` for every pixel run (a flag of `sweep` only, set by it).
    #[arg(skip)]
    pub aug: Option<AugmentationKind>,
    /// Run the grid on a Slurm cluster instead.
    #[command(flatten)]
    pub slurm: SlurmArgs,
    /// The device of every run (passed to each child and Slurm cell).
    #[command(flatten)]
    pub device: DeviceArg,
}

/// What to do with one job.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Plan {
    /// A finished run exists.
    Skip(PathBuf),
    /// An unfinished run with a checkpoint exists.
    Resume(PathBuf),
    /// No usable run: start one (in this folder when an empty attempt is reused).
    Start(Option<PathBuf>),
}

/// Decide what to do with a job given its run folders under `root`: those
/// whose names start with `prefix` (`<task>__<label>__s<seed>__`).
pub fn plan(root: &Path, prefix: &str) -> Plan {
    let runs = find_runs(root, prefix);
    if let Some(done) = runs.iter().find(|r| r.join(files::DONE).is_file()) {
        return Plan::Skip(done.clone());
    }
    if let Some(r) = runs
        .iter()
        .rev()
        .find(|r| r.join(files::CHECKPOINTS).join("latest").is_file())
    {
        return Plan::Resume(r.clone());
    }
    Plan::Start(runs.last().cloned())
}

fn command(job: &Job, plan: &Plan, opts: &GridOptions) -> Result<Command> {
    let exe = std::env::current_exe().context("cannot find the rlatte binary")?;
    let mut cmd = Command::new(exe);
    cmd.arg("train");
    if opts.device.device != DeviceChoice::Cpu {
        cmd.arg("--device").arg(opts.device.device.to_string());
    }
    match plan {
        Plan::Skip(_) => unreachable!("skipped jobs are not run"),
        Plan::Resume(dir) => {
            cmd.arg("--resume").arg(dir);
            if let Some(n) = opts.env_steps {
                cmd.arg("--env-steps").arg(n.to_string());
            }
            return Ok(cmd);
        }
        Plan::Start(reuse) => {
            if let Some(dir) = reuse {
                // An attempt that died before its first checkpoint: the child
                // clears it under the folder's lock and starts again.
                cmd.arg("--run-dir").arg(dir).arg("--restart-attempt");
            } else {
                cmd.arg("--runs-root").arg(&opts.runs_root);
            }
        }
    }
    let f = job.flags(opts);
    cmd.arg("--task").arg(job.task.name());
    if let Some(a) = f.agent {
        cmd.arg("--agent").arg(a.name());
    }
    if job.agent != AgentKind::Dreamer {
        cmd.arg("--encoder").arg(job.encoder.name());
    }
    if let Some(v) = f.variant {
        cmd.arg("--variant").arg(v.to_string());
    }
    cmd.arg("--seed").arg(job.seed.to_string());
    if let Some(n) = f.env_steps {
        cmd.arg("--env-steps").arg(n.to_string());
    }
    if let Some(c) = &f.config {
        cmd.arg("--config").arg(c);
    }
    if let Some(p) = f.conv_precision {
        cmd.arg("--conv-precision").arg(p.as_str());
    }
    if let Some(a) = f.aug {
        cmd.arg("--aug").arg(a.as_str());
    }
    Ok(cmd)
}

/// Run the grid; an error lists the jobs that failed. A signal to this process,
/// or one to a running child (which then exits with
/// [`INTERRUPTED_EXIT`](crate::signals::INTERRUPTED_EXIT)), stops the grid:
/// nothing new starts and the error is [`Interrupted`](crate::signals::Interrupted).
pub fn run_grid(jobs: &[Job], opts: &GridOptions) -> Result<()> {
    if opts.slurm.slurm {
        return super::slurm::write_grid(jobs, opts);
    }
    // a device this build or machine cannot open fails here, not in every child
    opts.device.device.open()?;
    if opts.jobs == 0 {
        bail!("--jobs must be at least 1");
    }
    let logs = opts.runs_root.join("logs");
    // Resolve every configuration first: a bad one fails before anything
    // runs (or any folder is made).
    let mut queue: Vec<(String, Job, Plan)> = Vec::new();
    for job in jobs {
        let label = job.label(opts)?;
        let name = format!("{}__{label}__s{}", job.task, job.seed);
        let p = plan(
            &opts.runs_root,
            &run_prefix(job.task.name(), &label, job.seed),
        );
        match &p {
            Plan::Skip(dir) => tracing::info!("skip   {name} (finished: {})", dir.display()),
            Plan::Resume(dir) => tracing::info!("resume {name} ({})", dir.display()),
            Plan::Start(_) => tracing::info!("start  {name}"),
        }
        if !matches!(p, Plan::Skip(_)) {
            queue.push((name, job.clone(), p));
        }
    }
    queue.reverse();
    std::fs::create_dir_all(&opts.runs_root)
        .with_context(|| format!("cannot create {}", opts.runs_root.display()))?;
    let mut running: Vec<(String, Child)> = Vec::new();
    let mut failed: Vec<String> = Vec::new();
    let mut stopped: Vec<String> = Vec::new();
    let total = queue.len();
    let stop = crate::signals::stop_on_signals()?;
    let mut forwarded = false;
    while !queue.is_empty() || !running.is_empty() {
        if stop.is_raised() && !forwarded {
            // no new runs; each running one checkpoints and exits
            forwarded = true;
            queue.clear();
            for (name, child) in &running {
                tracing::info!("stopping {name} (signal)");
                crate::signals::terminate(child);
            }
        }
        if !stopped.is_empty() && !queue.is_empty() {
            // a run stopped by a signal of its own (the machine going down, or
            // someone stopping it by hand): start nothing more; the runs still
            // going finish, and the sweep exits as interrupted
            tracing::info!(
                "{} stopped by a signal: starting none of the {} runs left",
                stopped.join(", "),
                queue.len()
            );
            queue.clear();
        }
        while running.len() < opts.jobs && !stop.is_raised() {
            let Some((name, job, p)) = queue.pop() else {
                break;
            };
            let mut cmd = command(&job, &p, opts)?;
            if opts.jobs > 1 {
                std::fs::create_dir_all(&logs)?;
                let log = logs.join(format!("{name}.log"));
                let f = std::fs::File::create(&log)
                    .with_context(|| format!("cannot create {}", log.display()))?;
                cmd.stdout(Stdio::null()).stderr(f);
            }
            let child = cmd.spawn().context("cannot start `rlatte train`")?;
            running.push((name, child));
        }
        let mut i = 0;
        while i < running.len() {
            match running[i].1.try_wait()? {
                Some(status) => {
                    let (name, _) = running.swap_remove(i);
                    if status.success() {
                        tracing::info!("finished {name}");
                    } else if status.code() == Some(i32::from(crate::signals::INTERRUPTED_EXIT)) {
                        tracing::info!("stopped {name} at its checkpoint");
                        stopped.push(name);
                    } else {
                        tracing::error!("failed {name} ({status})");
                        failed.push(name);
                    }
                }
                None => i += 1,
            }
        }
        if !running.is_empty() {
            std::thread::sleep(Duration::from_millis(100));
        }
    }
    if (stop.is_raised() || !stopped.is_empty()) && failed.is_empty() {
        // interrupted, not done: a `sweep && next` chain must not go on
        return Err(crate::signals::Interrupted(format!(
            "{}; {} runs stopped at their checkpoints ({}); rerun the same command to resume them",
            if stop.is_raised() {
                "signal received"
            } else {
                "a run was stopped by a signal"
            },
            stopped.len(),
            stopped.join(", ")
        ))
        .into());
    }
    if !failed.is_empty() {
        bail!(
            "{} of {total} runs failed: {}{}; rerun the same command to resume them",
            failed.len(),
            failed.join(", "),
            if opts.jobs > 1 {
                format!(" (logs in {})", logs.display())
            } else {
                String::new()
            }
        );
    }
    tracing::info!("{} runs done, {} skipped", total, jobs.len() - total);
    Ok(())
}

/// Parse a comma-separated list of seeds, allowing ranges `a..b` (inclusive).
pub fn parse_seeds(s: &str) -> Result<Vec<u64>> {
    let mut out = Vec::new();
    for part in s.split(',').map(str::trim).filter(|p| !p.is_empty()) {
        if let Some((a, b)) = part.split_once("..") {
            let a: u64 = a
                .parse()
                .with_context(|| format!("bad seed range `{part}`"))?;
            let b: u64 = b
                .trim_start_matches('=')
                .parse()
                .with_context(|| format!("bad seed range `{part}`"))?;
            if b < a {
                bail!("empty seed range `{part}`");
            }
            out.extend(a..=b);
        } else {
            out.push(
                part.parse()
                    .with_context(|| format!("bad seed `{part}`: use e.g. 1,2,3 or 1..3"))?,
            );
        }
    }
    if out.is_empty() {
        bail!("no seeds given: use e.g. --seeds 1,2,3");
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn children_get_the_grid_device_on_start_and_resume() {
        let job = Job {
            task: Task::CartpoleSwingup,
            agent: AgentKind::Sac,
            encoder: EncoderKind::State,
            variant: None,
            seed: 1,
        };
        let args = |opts: &GridOptions, plan: &Plan| -> Vec<String> {
            command(&job, plan, opts)
                .unwrap()
                .get_args()
                .map(|a| a.to_string_lossy().into_owned())
                .collect()
        };
        let cpu = GridOptions::default();
        let gpu = GridOptions {
            device: DeviceArg {
                device: DeviceChoice::Cuda(1),
            },
            ..GridOptions::default()
        };
        for plan in [Plan::Start(None), Plan::Resume(PathBuf::from("runs/x"))] {
            let a = args(&gpu, &plan);
            let i = a
                .iter()
                .position(|x| x == "--device")
                .expect("--device passed");
            assert_eq!(a[i + 1], "cuda:1", "{a:?}");
            assert!(!args(&cpu, &plan).contains(&"--device".to_string()));
        }
    }

    #[test]
    fn seeds_parse_lists_and_ranges() {
        assert_eq!(parse_seeds("1,2, 5").unwrap(), vec![1, 2, 5]);
        assert_eq!(parse_seeds("1..3,7").unwrap(), vec![1, 2, 3, 7]);
        assert!(parse_seeds("x").is_err());
        assert!(parse_seeds("").is_err());
    }

    #[test]
    fn plans_follow_the_run_folders() {
        let root = tempfile::tempdir().unwrap();
        let job = Job {
            agent: AgentKind::Sac,
            task: Task::CartpoleSwingup,
            encoder: EncoderKind::Rlatte,
            variant: Some(Variant::Concat),
            seed: 2,
        };
        let label = job.label(&GridOptions::default()).unwrap();
        assert_eq!(label, "rlatte-concat");
        assert_eq!(
            plan(root.path(), &run_prefix(job.task.name(), &label, job.seed)),
            Plan::Start(None)
        );
        let d = root
            .path()
            .join("cartpole_swingup__rlatte-concat__s2__20260101-000000");
        std::fs::create_dir_all(d.join("checkpoints")).unwrap();
        std::fs::write(d.join("config.ron"), "()").unwrap();
        assert_eq!(
            plan(root.path(), &run_prefix(job.task.name(), &label, job.seed)),
            Plan::Start(Some(d.clone()))
        );
        std::fs::write(d.join("checkpoints/latest"), "step-1").unwrap();
        assert_eq!(
            plan(root.path(), &run_prefix(job.task.name(), &label, job.seed)),
            Plan::Resume(d.clone())
        );
        std::fs::write(d.join("DONE"), "1").unwrap();
        assert_eq!(
            plan(root.path(), &run_prefix(job.task.name(), &label, job.seed)),
            Plan::Skip(d)
        );
        let crop = GridOptions {
            aug: Some(AugmentationKind::Crop),
            ..GridOptions::default()
        };
        assert_eq!(job.label(&crop).unwrap(), "rlatte-concat-crop");
    }
}
