//! The files of a checkpoint folder, one home for every agent that
//! checkpoints (SAC here, Dreamer in rlatte-dreamer): `agent.safetensors`
//! (the agent's parameter groups and optimizer states), `state.ron` (the
//! agent's own metadata type as RON: versions, configurations, counters,
//! generator states) and, optionally, `replay.bin` (the agent's replay in its
//! own format). [`write_checkpoint_files`] writes the folder atomically
//! ([`crate::fileio::atomic_dir`]); [`read_checkpoint_state`] and
//! [`read_checkpoint_tensors`] read it back, bounding what they read and
//! naming the file in every error. What a state must hold (its format version,
//! its configurations validating) stays with the agent that wrote it.

use std::collections::{BTreeMap, HashMap};
use std::fs;
use std::path::Path;

use candle_core::{Device, Tensor};
use serde::de::DeserializeOwned;
use serde::Serialize;

use crate::error::{Result, SacError};
use crate::fileio::{atomic_dir, atomic_write};

/// The parameters and optimizer states, a safetensors file.
pub const AGENT_FILE: &str = "agent.safetensors";
/// The agent's metadata, RON.
pub const STATE_FILE: &str = "state.ron";
/// The replay, in the agent's replay format.
pub const REPLAY_FILE: &str = "replay.bin";
/// Largest `state.ron` read: configurations, counters and a failure report
/// take kilobytes; anything larger is refused before it is read.
pub const MAX_STATE_BYTES: u64 = 16 << 20;

/// Write checkpoint folder `dir` atomically (an existing `dir` is replaced
/// only once the new one is complete): `tensors` as [`AGENT_FILE`] (synced),
/// `meta` as [`STATE_FILE`], and, when given, `replay` called with the path
/// of [`REPLAY_FILE`] to write it. On any error `dir` is left as it was.
pub fn write_checkpoint_files<E, M, R>(
    dir: &Path,
    tensors: BTreeMap<String, Tensor>,
    meta: &M,
    replay: Option<R>,
) -> std::result::Result<(), E>
where
    E: From<SacError>,
    M: Serialize,
    R: FnOnce(&Path) -> std::result::Result<(), E>,
{
    atomic_dir(dir, |tmp| -> std::result::Result<(), E> {
        let tensors: HashMap<String, Tensor> = tensors.into_iter().collect();
        let agent_path = tmp.join(AGENT_FILE);
        candle_core::safetensors::save(&tensors, &agent_path).map_err(SacError::from)?;
        fs::File::open(&agent_path)
            .and_then(|f| f.sync_all())
            .map_err(|e| SacError::io(&agent_path, e))?;
        let text = ron::ser::to_string_pretty(meta, ron::ser::PrettyConfig::default())
            .map_err(|e| SacError::Input(format!("cannot serialise checkpoint state: {e}")))?;
        atomic_write(&tmp.join(STATE_FILE), |w| {
            std::io::Write::write_all(w, text.as_bytes())
        })?;
        if let Some(write_replay) = replay {
            write_replay(&tmp.join(REPLAY_FILE))?;
        }
        Ok(())
    })
}

/// Read the [`STATE_FILE`] of checkpoint folder `dir` as an `M`. More than
/// [`MAX_STATE_BYTES`], bytes that are not UTF-8, or text that does not
/// parse as an `M` (`what` names the format in that message, e.g. "a
/// checkpoint state") is a [`SacError::BadFile`] naming the file; a missing
/// file is [`SacError::Io`].
pub fn read_checkpoint_state<M: DeserializeOwned>(dir: &Path, what: &str) -> Result<M> {
    let path = dir.join(STATE_FILE);
    let bad = |reason: String| SacError::BadFile {
        path: path.clone(),
        reason,
    };
    let len = fs::metadata(&path)
        .map_err(|e| SacError::io(&path, e))?
        .len();
    if len > MAX_STATE_BYTES {
        return Err(bad(format!(
            "{len} bytes, more than any checkpoint state ({MAX_STATE_BYTES} at most)"
        )));
    }
    let text = fs::read_to_string(&path).map_err(|e| match e.kind() {
        std::io::ErrorKind::InvalidData => bad("not UTF-8 text".into()),
        _ => SacError::io(&path, e),
    })?;
    ron::from_str(&text).map_err(|e| bad(format!("not {what} of this version: {e}")))
}

/// Read the [`AGENT_FILE`] of checkpoint folder `dir`, tensors onto `device`;
/// a missing or unreadable file is a [`SacError::BadFile`] naming it.
pub fn read_checkpoint_tensors(dir: &Path, device: &Device) -> Result<BTreeMap<String, Tensor>> {
    let path = dir.join(AGENT_FILE);
    Ok(candle_core::safetensors::load(&path, device)
        .map_err(|e| SacError::BadFile {
            path: path.clone(),
            reason: format!("not a readable safetensors file: {e}"),
        })?
        .into_iter()
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde::Deserialize;

    #[derive(Debug, PartialEq, Serialize, Deserialize)]
    struct Meta {
        version: u32,
        name: String,
    }

    fn meta() -> Meta {
        Meta {
            version: 3,
            name: "x".into(),
        }
    }

    #[test]
    fn folder_round_trips_and_replay_is_written_by_the_callback() {
        let root = tempfile::tempdir().unwrap();
        let dir = root.path().join("ck");
        let t = Tensor::new(&[1f32, 2., 3.], &Device::Cpu).unwrap();
        write_checkpoint_files::<SacError, _, _>(
            &dir,
            BTreeMap::from([("w".to_string(), t)]),
            &meta(),
            Some(|p: &Path| fs::write(p, b"replay").map_err(|e| SacError::io(p, e))),
        )
        .unwrap();
        let back: Meta = read_checkpoint_state(&dir, "a test state").unwrap();
        assert_eq!(back, meta());
        let tensors = read_checkpoint_tensors(&dir, &Device::Cpu).unwrap();
        assert_eq!(tensors["w"].to_vec1::<f32>().unwrap(), vec![1., 2., 3.]);
        assert_eq!(fs::read(dir.join(REPLAY_FILE)).unwrap(), b"replay");
        // no temporary folder is left beside it
        assert_eq!(fs::read_dir(root.path()).unwrap().count(), 1);
    }

    #[test]
    fn failing_replay_write_leaves_the_old_folder() {
        let root = tempfile::tempdir().unwrap();
        let dir = root.path().join("ck");
        let none: Option<fn(&Path) -> Result<()>> = None;
        write_checkpoint_files(&dir, BTreeMap::new(), &meta(), none).unwrap();
        assert!(!dir.join(REPLAY_FILE).exists());
        let e = write_checkpoint_files(
            &dir,
            BTreeMap::new(),
            &Meta {
                version: 4,
                name: "new".into(),
            },
            Some(|_: &Path| Err(SacError::Input("replay refused".into()))),
        )
        .unwrap_err();
        assert!(e.to_string().contains("replay refused"), "{e}");
        let back: Meta = read_checkpoint_state(&dir, "a test state").unwrap();
        assert_eq!(back, meta());
        assert_eq!(fs::read_dir(root.path()).unwrap().count(), 1);
    }

    #[test]
    fn bad_states_and_tensors_are_errors_naming_the_file() {
        let root = tempfile::tempdir().unwrap();
        let dir = root.path();
        let state = dir.join(STATE_FILE);
        let is_bad = |e: &SacError, file: &Path, words: &str| matches!(e, SacError::BadFile { path, reason } if path == file && reason.contains(words));
        let e = read_checkpoint_state::<Meta>(dir, "a test state").unwrap_err();
        assert!(
            matches!(&e, SacError::Io { path, .. } if path == &state),
            "{e}"
        );
        fs::write(&state, "(version: \"three\", name: \"x\")").unwrap();
        let e = read_checkpoint_state::<Meta>(dir, "a test state").unwrap_err();
        assert!(
            is_bad(&e, &state, "not a test state of this version"),
            "{e}"
        );
        fs::write(&state, [0xffu8, 0xfe, 0x00]).unwrap();
        let e = read_checkpoint_state::<Meta>(dir, "a test state").unwrap_err();
        assert!(is_bad(&e, &state, "not UTF-8"), "{e}");
        fs::File::create(&state)
            .unwrap()
            .set_len(MAX_STATE_BYTES + 1)
            .unwrap();
        let e = read_checkpoint_state::<Meta>(dir, "a test state").unwrap_err();
        assert!(is_bad(&e, &state, "bytes, more than"), "{e}");
        let agent = dir.join(AGENT_FILE);
        let e = read_checkpoint_tensors(dir, &Device::Cpu).unwrap_err();
        assert!(is_bad(&e, &agent, "safetensors"), "{e}");
        fs::write(&agent, b"garbage").unwrap();
        let e = read_checkpoint_tensors(dir, &Device::Cpu).unwrap_err();
        assert!(is_bad(&e, &agent, "safetensors"), "{e}");
    }
}
