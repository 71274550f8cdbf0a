//! Dreamer checkpoints: what the loop hands a sink ([`DreamerCheckpoint`]),
//! a folder written atomically ([`write_dreamer_checkpoint`]: temporary
//! folder, then rename) and read back with its checks
//! ([`read_dreamer_checkpoint`]).
//!
//! A folder holds `agent.safetensors` (the three parameter groups and their
//! Adam states), `state.ron` ([`DreamerCheckpointMeta`]: format version,
//! kind, configurations, env spec, loop state with every generator) and,
//! when checkpoints include it, `replay.bin` ([`crate::replay`]'s format).

use std::collections::{BTreeMap, HashMap};
use std::fs;
use std::path::Path;

use candle_core::{Device, Tensor};
use rlatte_envs::EnvSpec;
use rlatte_sac::fileio::{atomic_dir, atomic_write};
use serde::{Deserialize, Serialize};

use crate::agent::DreamerAgent;
use crate::config::{DreamerConfig, DreamerTrainConfig};
use crate::error::{DreamerError, Result};
use crate::replay::EpisodeReplay;
use crate::train::{DreamerCheckpointKind, DreamerTrainerState};

/// Version of the Dreamer checkpoint folder format.
pub const DREAMER_CHECKPOINT_VERSION: u32 = 1;

const AGENT_FILE: &str = "agent.safetensors";
const STATE_FILE: &str = "state.ron";
const REPLAY_FILE: &str = "replay.bin";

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

/// Write `ckpt` as folder `dir`, atomically (an existing `dir` is replaced).
pub fn write_dreamer_checkpoint(
    ckpt: &DreamerCheckpoint<'_>,
    kind: DreamerCheckpointKind,
    dir: &Path,
) -> Result<()> {
    atomic_dir(dir, |tmp| -> Result<()> {
        let tensors: HashMap<String, Tensor> = ckpt.agent.state_tensors()?.into_iter().collect();
        let agent_path = tmp.join(AGENT_FILE);
        candle_core::safetensors::save(&tensors, &agent_path)?;
        fs::File::open(&agent_path)
            .and_then(|f| f.sync_all())
            .map_err(|e| DreamerError::io(&agent_path, e))?;
        let meta = DreamerCheckpointMeta {
            format_version: DREAMER_CHECKPOINT_VERSION,
            kind,
            dreamer: ckpt.dreamer.clone(),
            train: ckpt.train.clone(),
            spec: ckpt.spec.clone(),
            state: ckpt.state.clone(),
            has_replay: ckpt.replay.is_some(),
        };
        let text = ron::ser::to_string_pretty(&meta, ron::ser::PrettyConfig::default())
            .map_err(|e| DreamerError::Input(format!("cannot serialise checkpoint state: {e}")))?;
        atomic_write(&tmp.join(STATE_FILE), |w| {
            std::io::Write::write_all(w, text.as_bytes())
        })?;
        if let Some(r) = ckpt.replay {
            r.save(&tmp.join(REPLAY_FILE))?;
        }
        Ok(())
    })
}

/// Largest `state.ron` read (configs and counters take kilobytes); anything
/// larger is refused before it is read.
const MAX_STATE_BYTES: u64 = 16 << 20;

/// Read a folder written by [`write_dreamer_checkpoint`], tensors onto
/// `device`; `with_replay: false` skips `replay.bin` (to evaluate an agent).
/// A wrong version, unknown fields, or a missing or corrupt file is an error
/// naming the file.
pub fn read_dreamer_checkpoint(
    dir: &Path,
    device: &Device,
    with_replay: bool,
) -> Result<LoadedDreamerCheckpoint> {
    let state_path = dir.join(STATE_FILE);
    let bad = |reason: String| DreamerError::BadFile {
        path: state_path.clone(),
        reason,
    };
    let len = fs::metadata(&state_path)
        .map_err(|e| DreamerError::io(&state_path, e))?
        .len();
    if len > MAX_STATE_BYTES {
        return Err(bad(format!(
            "{len} bytes, more than any checkpoint state ({MAX_STATE_BYTES} at most)"
        )));
    }
    let text = fs::read_to_string(&state_path).map_err(|e| match e.kind() {
        std::io::ErrorKind::InvalidData => bad("not UTF-8 text".into()),
        _ => DreamerError::io(&state_path, e),
    })?;
    let meta: DreamerCheckpointMeta = ron::from_str(&text).map_err(|e| {
        bad(format!(
            "not a Dreamer checkpoint state of this version: {e}"
        ))
    })?;
    // Out-of-range settings are this file's fault, reported before anything
    // is built from them.
    meta.dreamer
        .validate()
        .and_then(|()| meta.train.validate())
        .map_err(|e| bad(format!("holds a configuration that does not validate: {e}")))?;
    if meta.format_version != DREAMER_CHECKPOINT_VERSION {
        return Err(DreamerError::BadFile {
            path: state_path,
            reason: format!(
                "Dreamer checkpoint format version {}; this build reads {DREAMER_CHECKPOINT_VERSION}",
                meta.format_version
            ),
        });
    }
    let agent_path = dir.join(AGENT_FILE);
    let agent_state: BTreeMap<String, Tensor> = candle_core::safetensors::load(&agent_path, device)
        .map_err(|e| DreamerError::BadFile {
            path: agent_path.clone(),
            reason: format!("not a readable safetensors file: {e}"),
        })?
        .into_iter()
        .collect();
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
