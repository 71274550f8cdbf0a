//! Checkpoints: what the training loop hands a [`crate::CheckpointSink`]
//! ([`Checkpoint`]), a folder format written atomically (temporary folder,
//! then rename) and read back ([`write_checkpoint_dir`],
//! [`read_checkpoint_dir`]), and [`DirCheckpointSink`], a sink that keeps
//! numbered checkpoint folders and a `latest` pointer file.
//!
//! A folder holds [`crate::checkpoint_files`]' three files: `agent.safetensors`
//! (every parameter group and optimizer state), `state.ron`
//! ([`CheckpointMeta`]: format version, configs, step counters, generator
//! states, failure report) and optionally `replay.bin` ([`ReplayBuffer`]'s
//! format).

use std::collections::BTreeMap;
use std::fs;
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use rlatte_envs::EnvSpec;
use serde::{Deserialize, Serialize};

use crate::agent::{AgentMeta, SacAgent};
use crate::checkpoint_files::{
    read_checkpoint_state, read_checkpoint_tensors, write_checkpoint_files, REPLAY_FILE, STATE_FILE,
};
use crate::config::{SacConfig, TrainConfig};
use crate::error::{Result, SacError};
use crate::fileio::atomic_write;
use crate::replay::ReplayBuffer;
use crate::train::TrainerState;

/// Version of the checkpoint folder format.
pub const CHECKPOINT_FORMAT_VERSION: u32 = 1;

/// Why a checkpoint was taken.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum CheckpointKind {
    /// Every `checkpoint_every_agent_steps` (at an episode end).
    Periodic,
    /// At the end of the run.
    Final,
    /// The run was asked to stop (a signal) before its budget; stored like a
    /// periodic checkpoint (`step-<agent step>`), possibly mid-episode.
    Interrupted,
    /// A loss became non-finite; the state is the one that produced it.
    Failure(FailureReport),
}

/// What is needed to inspect a non-finite loss.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FailureReport {
    /// The update number.
    pub update: u64,
    /// Which quantity (`critic_loss`, `actor_loss`, `alpha_loss`).
    pub quantity: String,
    /// Its value.
    pub value: f32,
    /// Replay positions (`0..len()` of the saved replay) of the offending batch.
    pub batch_positions: Vec<usize>,
}

/// A checkpoint as the loop hands it over (borrowed, nothing copied).
#[derive(Debug)]
pub struct Checkpoint<'a> {
    /// Agent configuration.
    pub sac: &'a SacConfig,
    /// Loop configuration.
    pub train: &'a TrainConfig,
    /// The env's spec.
    pub spec: &'a EnvSpec,
    /// The agent.
    pub agent: &'a SacAgent,
    /// Loop state.
    pub state: &'a TrainerState,
    /// The replay, when checkpoints include it.
    pub replay: Option<&'a ReplayBuffer>,
}

/// The `state.ron` of a checkpoint folder.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CheckpointMeta {
    /// [`CHECKPOINT_FORMAT_VERSION`] of the writer.
    pub format_version: u32,
    /// Why it was taken.
    pub kind: CheckpointKind,
    /// Agent configuration.
    pub sac: SacConfig,
    /// Loop configuration.
    pub train: TrainConfig,
    /// The env's spec.
    pub spec: EnvSpec,
    /// Agent non-tensor state.
    pub agent: AgentMeta,
    /// Loop state.
    pub trainer: TrainerState,
    /// Whether `replay.bin` is present.
    pub has_replay: bool,
}

/// A checkpoint read back from a folder.
#[derive(Debug)]
pub struct LoadedCheckpoint {
    /// The folder it was read from (for errors that name its files).
    pub dir: PathBuf,
    /// `state.ron`.
    pub meta: CheckpointMeta,
    /// `agent.safetensors`.
    pub tensors: BTreeMap<String, Tensor>,
    /// `replay.bin`, when present.
    pub replay: Option<ReplayBuffer>,
}

/// Write `ckpt` as folder `dir`, atomically: everything goes to a temporary
/// sibling folder which is renamed to `dir` once complete (an existing `dir`
/// is replaced). The files are [`crate::checkpoint_files`]'.
pub fn write_checkpoint_dir(
    ckpt: &Checkpoint<'_>,
    kind: &CheckpointKind,
    dir: &Path,
) -> Result<()> {
    let meta = CheckpointMeta {
        format_version: CHECKPOINT_FORMAT_VERSION,
        kind: kind.clone(),
        sac: ckpt.sac.clone(),
        train: ckpt.train.clone(),
        spec: ckpt.spec.clone(),
        agent: ckpt.agent.meta(),
        trainer: ckpt.state.clone(),
        has_replay: ckpt.replay.is_some(),
    };
    write_checkpoint_files(
        dir,
        ckpt.agent.state_tensors()?,
        &meta,
        ckpt.replay.map(|r| move |path: &Path| r.save(path)),
    )
}

/// Read a folder written by [`write_checkpoint_dir`], tensors onto `device`.
pub fn read_checkpoint_dir(dir: &Path, device: &Device) -> Result<LoadedCheckpoint> {
    read_checkpoint(dir, device, true)
}

/// Read a folder written by [`write_checkpoint_dir`] without its replay (to
/// evaluate or inspect the agent: the replay can be gigabytes); the format
/// version is checked as by [`read_checkpoint_dir`] and `replay` is `None`.
pub fn read_checkpoint_agent(dir: &Path, device: &Device) -> Result<LoadedCheckpoint> {
    read_checkpoint(dir, device, false)
}

fn read_checkpoint(dir: &Path, device: &Device, with_replay: bool) -> Result<LoadedCheckpoint> {
    let meta: CheckpointMeta = read_checkpoint_state(dir, "a checkpoint state")?;
    let bad = |reason: String| SacError::BadFile {
        path: dir.join(STATE_FILE),
        reason,
    };
    if meta.format_version != CHECKPOINT_FORMAT_VERSION {
        return Err(bad(format!(
            "checkpoint format version {}; this build reads {CHECKPOINT_FORMAT_VERSION}",
            meta.format_version
        )));
    }
    // Out-of-range settings (a network or a replay too large to allocate)
    // are this file's fault, reported before anything is built from them.
    meta.sac
        .validate()
        .and_then(|()| meta.train.validate())
        .map_err(|e| bad(e.to_string()))?;
    let tensors = read_checkpoint_tensors(dir, device)?;
    let replay = if meta.has_replay && with_replay {
        Some(ReplayBuffer::load(&dir.join(REPLAY_FILE))?)
    } else {
        None
    };
    Ok(LoadedCheckpoint {
        dir: dir.to_path_buf(),
        meta,
        tensors,
        replay,
    })
}

/// A sink writing `<root>/step-<agent steps>` folders (`final`, and
/// `failure-<update>` for a non-finite loss) and an atomically replaced
/// `<root>/latest` file naming the newest complete one.
#[derive(Debug, Clone)]
pub struct DirCheckpointSink {
    root: PathBuf,
    written: Vec<PathBuf>,
}

impl DirCheckpointSink {
    /// A sink under `root` (created if missing).
    pub fn new(root: impl Into<PathBuf>) -> Result<Self> {
        let root = root.into();
        fs::create_dir_all(&root).map_err(|e| SacError::io(&root, e))?;
        Ok(Self {
            root,
            written: Vec::new(),
        })
    }

    /// Folders written so far, in order.
    pub fn written(&self) -> &[PathBuf] {
        &self.written
    }

    /// The folder `<root>/latest` names, if any. The file must hold one
    /// folder name inside `root` (it is written as `step-<n>` or `final`):
    /// a path, or more than 256 bytes, is a `BadFile`.
    pub fn latest(root: &Path) -> Result<Option<PathBuf>> {
        let p = root.join("latest");
        let bad = |reason: String| SacError::BadFile {
            path: p.clone(),
            reason,
        };
        let file = match fs::File::open(&p) {
            Ok(f) => f,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(e) => return Err(SacError::io(&p, e)),
        };
        // at most one byte past the limit is read: a huge file, or a link to
        // an endless one (/dev/zero), is refused without reading it all
        let mut bytes = Vec::new();
        std::io::Read::read_to_end(&mut std::io::Read::take(file, 257), &mut bytes)
            .map_err(|e| SacError::io(&p, e))?;
        if bytes.len() > 256 {
            return Err(bad(
                "more than 256 bytes; it should hold one checkpoint folder name".into(),
            ));
        }
        let name = String::from_utf8(bytes).map_err(|_| bad("not UTF-8 text".into()))?;
        let name = name.trim();
        let mut parts = Path::new(name).components();
        match (parts.next(), parts.next()) {
            (Some(std::path::Component::Normal(_)), None) => Ok(Some(root.join(name))),
            _ => Err(bad(format!(
                "`{name}` is not the name of a checkpoint folder in {}",
                root.display()
            ))),
        }
    }
}

impl DirCheckpointSink {
    /// The agent step in a periodic or interrupted checkpoint folder's name
    /// (`step-<n>`, as this sink writes them); `None` for `final`, failure
    /// records and any other name.
    pub fn agent_steps_of(dir: &Path) -> Option<u64> {
        let name = dir.file_name()?.to_str()?;
        let digits = name.strip_prefix("step-")?;
        if digits.is_empty() || !digits.bytes().all(|b| b.is_ascii_digit()) {
            return None;
        }
        digits.parse().ok()
    }
}

impl crate::train::CheckpointSink for DirCheckpointSink {
    fn save(&mut self, ckpt: &Checkpoint<'_>, kind: &CheckpointKind) -> Result<()> {
        let name = match kind {
            CheckpointKind::Periodic | CheckpointKind::Interrupted => {
                format!("step-{:010}", ckpt.state.counter.agent_steps())
            }
            CheckpointKind::Final => "final".to_string(),
            CheckpointKind::Failure(r) => format!("failure-{:010}", r.update),
        };
        let dir = self.root.join(&name);
        write_checkpoint_dir(ckpt, kind, &dir)?;
        if !matches!(kind, CheckpointKind::Failure(_)) {
            atomic_write(&self.root.join("latest"), |w| {
                std::io::Write::write_all(w, name.as_bytes())
            })?;
        }
        self.written.push(dir);
        Ok(())
    }
}
