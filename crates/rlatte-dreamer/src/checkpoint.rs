//! Dreamer checkpoints: what the loop hands a sink ([`DreamerCheckpoint`]),
//! a folder written atomically ([`write_dreamer_checkpoint`]: temporary
//! folder, then rename) and read back with its checks
//! ([`read_dreamer_checkpoint`]).
//!
//! A folder holds `rlatte_sac::checkpoint_files`' three files:
//! `agent.safetensors` (the three parameter groups and their Adam states),
//! `state.ron` ([`DreamerCheckpointMeta`]: format version,
//! kind, configurations, env spec, loop state with every generator) and,
//! when checkpoints include it, `replay.bin` ([`crate::replay`]'s format).

use std::collections::BTreeMap;
use std::path::Path;

use candle_core::{Device, Tensor};
use rlatte_envs::EnvSpec;
use rlatte_sac::checkpoint_files::{
    read_checkpoint_state, read_checkpoint_tensors, write_checkpoint_files, REPLAY_FILE, STATE_FILE,
};
use serde::{Deserialize, Serialize};

use crate::agent::DreamerAgent;
use crate::config::{DreamerConfig, DreamerTrainConfig};
use crate::error::{DreamerError, Result};
use crate::replay::EpisodeReplay;
use crate::train::{DreamerCheckpointKind, DreamerTrainerState};

/// Version of the Dreamer checkpoint folder format.
pub const DREAMER_CHECKPOINT_VERSION: u32 = 1;

/// A checkpoint as the loop hands it over (borrowed, nothing copied).
#[derive(Debug)]
pub struct DreamerCheckpoint<'a> {
    /// Agent configuration.
    pub dreamer: &'a DreamerConfig,
    /// Loop configuration.
    pub train: &'a DreamerTrainConfig,
    /// The env's spec.
    pub spec: &'a EnvSpec,
    /// The agent.
    pub agent: &'a DreamerAgent,
    /// Loop state (generators included).
    pub state: &'a DreamerTrainerState,
    /// The replay, when checkpoints include it.
    pub replay: Option<&'a EpisodeReplay>,
}

/// The `state.ron` of a Dreamer checkpoint folder.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DreamerCheckpointMeta {
    /// [`DREAMER_CHECKPOINT_VERSION`] of the writer.
    pub format_version: u32,
    /// Why it was taken.
    pub kind: DreamerCheckpointKind,
    /// Agent configuration.
    pub dreamer: DreamerConfig,
    /// Loop configuration.
    pub train: DreamerTrainConfig,
    /// The env's spec.
    pub spec: EnvSpec,
    /// Loop state.
    pub state: DreamerTrainerState,
    /// Whether `replay.bin` is present.
    pub has_replay: bool,
}

/// A checkpoint read back from a folder.
#[derive(Debug)]
pub struct LoadedDreamerCheckpoint {
    /// `state.ron`.
    pub meta: DreamerCheckpointMeta,
    /// `agent.safetensors`.
    pub agent_state: BTreeMap<String, Tensor>,
    /// `replay.bin`, when present and asked for.
    pub replay: Option<EpisodeReplay>,
}

/// Write `ckpt` as folder `dir`, atomically (an existing `dir` is replaced);
/// the files are `rlatte_sac::checkpoint_files`'.
pub fn write_dreamer_checkpoint(
    ckpt: &DreamerCheckpoint<'_>,
    kind: DreamerCheckpointKind,
    dir: &Path,
) -> Result<()> {
    let meta = DreamerCheckpointMeta {
        format_version: DREAMER_CHECKPOINT_VERSION,
        kind,
        dreamer: ckpt.dreamer.clone(),
        train: ckpt.train.clone(),
        spec: ckpt.spec.clone(),
        state: ckpt.state.clone(),
        has_replay: ckpt.replay.is_some(),
    };
    write_checkpoint_files(
        dir,
        ckpt.agent.state_tensors()?,
        &meta,
        ckpt.replay.map(|r| move |path: &Path| r.save(path)),
    )
}

/// Read a folder written by [`write_dreamer_checkpoint`], tensors onto
/// `device`; `with_replay: false` skips `replay.bin` (to evaluate an agent).
/// A wrong version, unknown fields, or a missing or corrupt file is an error
/// naming the file.
pub fn read_dreamer_checkpoint(
    dir: &Path,
    device: &Device,
    with_replay: bool,
) -> Result<LoadedDreamerCheckpoint> {
    let meta: DreamerCheckpointMeta = read_checkpoint_state(dir, "a Dreamer checkpoint state")?;
    let bad = |reason: String| DreamerError::BadFile {
        path: dir.join(STATE_FILE),
        reason,
    };
    // Out-of-range settings are this file's fault, reported before anything
    // is built from them.
    meta.dreamer
        .validate()
        .and_then(|()| meta.train.validate())
        .map_err(|e| bad(format!("holds a configuration that does not validate: {e}")))?;
    if meta.format_version != DREAMER_CHECKPOINT_VERSION {
        return Err(bad(format!(
            "Dreamer checkpoint format version {}; this build reads {DREAMER_CHECKPOINT_VERSION}",
            meta.format_version
        )));
    }
    let agent_state = read_checkpoint_tensors(dir, device)?;
    let replay = if with_replay && meta.has_replay {
        Some(EpisodeReplay::load(&dir.join(REPLAY_FILE))?)
    } else {
        None
    };
    Ok(LoadedDreamerCheckpoint {
        meta,
        agent_state,
        replay,
    })
}
