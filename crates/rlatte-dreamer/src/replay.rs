//! [`EpisodeReplay`]: Dreamer's replay of whole episodes, the
//! [`SequenceBatch`]es cut from it, and its versioned file format.
//!
//! An episode of `T` agent steps holds `T + 1` observations: frame `t`, the
//! action that led to it (zeros for the first) and the reward received on
//! arriving there (0 for the first), the alignment Dreamer's world model
//! trains on. Only finished episodes are stored (an episode cut by an
//! interruption is dropped, as in the reference implementation).
//!
//! Sampling picks an episode uniformly among those with at least
//! `length` observations, then a uniform start inside it. Shorter episodes
//! are skipped, never padded; when none is long enough, sampling is
//! [`DreamerError::NotEnoughData`].
//!
//! File (little-endian): magic `RLDREPLY`, version `u32` = 1, `frame_len`
//! `u64`, `action_dim` `u64`, episode count `u64`, then per episode its
//! observation count `u64`, the frames (`u8`), the actions and the rewards
//! (`f32`). Every count is checked against the bytes the file still holds
//! before anything is allocated.

use std::fs::File;
use std::io::{BufReader, Read, Write};
use std::path::Path;

use rand::Rng;

use crate::error::{DreamerError, Result};

const MAGIC: &[u8; 8] = b"RLDREPLY";
/// Version of the replay file format.
pub const REPLAY_FORMAT_VERSION: u32 = 1;

/// One finished episode.
#[derive(Debug, Clone, PartialEq)]
pub struct Episode {
    /// `T + 1` frames, `frame_len` bytes each.
    pub frames: Vec<u8>,
    /// `T + 1` actions, `action_dim` each (the first is zeros).
    pub actions: Vec<f32>,
    /// `T + 1` rewards (the first is 0).
    pub rewards: Vec<f32>,
}

impl Episode {
    /// Observations in the episode (`T + 1`).
    pub fn len(&self) -> usize {
        self.rewards.len()
    }

    /// True when it holds no observation.
    pub fn is_empty(&self) -> bool {
        self.rewards.is_empty()
    }
}

/// `batch` sequences of `length` consecutive observations, batch-major:
/// frames `[B, L, frame_len]`, actions `[B, L, A]`, rewards `[B, L]`.
#[derive(Debug, Clone, PartialEq)]
pub struct SequenceBatch {
    /// Sequences.
    pub batch: usize,
    /// Observations per sequence.
    pub length: usize,
    /// Action dimensions.
    pub action_dim: usize,
    /// Frames, `u8`.
    pub frames: Vec<u8>,
    /// Actions.
    pub actions: Vec<f32>,
    /// Rewards.
    pub rewards: Vec<f32>,
}

/// A replay of whole episodes.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeReplay {
    frame_len: usize,
    action_dim: usize,
    episodes: Vec<Episode>,
}

impl EpisodeReplay {
    /// An empty replay for frames of `frame_len` bytes and `action_dim` actions.
    pub fn new(frame_len: usize, action_dim: usize) -> Result<Self> {
        if frame_len == 0 || action_dim == 0 {
            return Err(DreamerError::Input(format!(
                "replay of {frame_len}-byte frames and {action_dim} actions"
            )));
        }
        Ok(Self {
            frame_len,
            action_dim,
            episodes: Vec::new(),
        })
    }

    /// Bytes per frame.
    pub fn frame_len(&self) -> usize {
        self.frame_len
    }

    /// Action dimensions.
    pub fn action_dim(&self) -> usize {
        self.action_dim
    }

    /// Episodes stored.
    pub fn episodes(&self) -> &[Episode] {
        &self.episodes
    }

    /// Observations stored over all episodes.
    pub fn observations(&self) -> usize {
        self.episodes.iter().map(Episode::len).sum()
    }

    /// Store a finished episode; its arrays must agree with each other and
    /// with the replay's sizes, and every value must be finite.
    pub fn add(&mut self, episode: Episode) -> Result<()> {
        let n = episode.len();
        if n == 0
            || episode.frames.len() != n * self.frame_len
            || episode.actions.len() != n * self.action_dim
        {
            return Err(DreamerError::Input(format!(
                "episode of {n} rewards, {} frame bytes and {} action values (frames of {} bytes, \
                 {} actions)",
                episode.frames.len(),
                episode.actions.len(),
                self.frame_len,
                self.action_dim
            )));
        }
        if episode
            .actions
            .iter()
            .chain(&episode.rewards)
            .any(|v| !v.is_finite())
        {
            return Err(DreamerError::Input(
                "episode holds a non-finite action or reward".into(),
            ));
        }
        self.episodes.push(episode);
        Ok(())
    }

    /// Whether [`Self::sample`] can cut sequences of `length` observations:
    /// some stored episode is at least that long.
    pub fn can_sample(&self, length: usize) -> bool {
        length > 0 && self.episodes.iter().any(|e| e.len() >= length)
    }

    /// Cut `batch` sequences of `length` observations (see the module docs).
    pub fn sample(&self, batch: usize, length: usize, rng: &mut impl Rng) -> Result<SequenceBatch> {
        let long: Vec<&Episode> = self.episodes.iter().filter(|e| e.len() >= length).collect();
        if long.is_empty() || length == 0 {
            return Err(DreamerError::NotEnoughData {
                need: length,
                episodes: self.episodes.len(),
                longest: self.episodes.iter().map(Episode::len).max().unwrap_or(0),
            });
        }
        let (fl, a) = (self.frame_len, self.action_dim);
        let mut out = SequenceBatch {
            batch,
            length,
            action_dim: a,
            frames: Vec::with_capacity(batch * length * fl),
            actions: Vec::with_capacity(batch * length * a),
            rewards: Vec::with_capacity(batch * length),
        };
        for _ in 0..batch {
            let ep = long[rng.gen_range(0..long.len())];
            let start = rng.gen_range(0..=ep.len() - length);
            out.frames
                .extend_from_slice(&ep.frames[start * fl..(start + length) * fl]);
            out.actions
                .extend_from_slice(&ep.actions[start * a..(start + length) * a]);
            out.rewards
                .extend_from_slice(&ep.rewards[start..start + length]);
        }
        Ok(out)
    }

    /// Write the replay to `path` atomically.
    pub fn save(&self, path: &Path) -> Result<()> {
        rlatte_sac::fileio::atomic_write(path, |w| {
            w.write_all(MAGIC)?;
            w.write_all(&REPLAY_FORMAT_VERSION.to_le_bytes())?;
            for v in [self.frame_len, self.action_dim, self.episodes.len()] {
                w.write_all(&(v as u64).to_le_bytes())?;
            }
            for e in &self.episodes {
                w.write_all(&(e.len() as u64).to_le_bytes())?;
                w.write_all(&e.frames)?;
                for v in e.actions.iter().chain(&e.rewards) {
                    w.write_all(&v.to_le_bytes())?;
                }
            }
            Ok(())
        })?;
        Ok(())
    }

    /// Read a replay written by [`Self::save`]. A file that is truncated,
    /// of another format or version, or whose counts imply more bytes than
    /// it holds is an error naming the file; nothing is allocated beyond
    /// what the file holds.
    pub fn load(path: &Path) -> Result<Self> {
        let file = File::open(path).map_err(|e| DreamerError::io(path, e))?;
        let size = file
            .metadata()
            .map_err(|e| DreamerError::io(path, e))?
            .len();
        let mut r = Reader {
            inner: BufReader::with_capacity(1 << 20, file),
            left: size,
            path,
        };
        let bad = |reason: String| DreamerError::BadFile {
            path: path.to_path_buf(),
            reason,
        };
        let magic = r.bytes(8, "the magic")?;
        if magic != MAGIC {
            return Err(bad("not a Dreamer replay file (wrong magic)".into()));
        }
        let version = u32::from_le_bytes(r.array::<4>("the version")?);
        if version != REPLAY_FORMAT_VERSION {
            return Err(bad(format!(
                "replay format version {version}, this build reads {REPLAY_FORMAT_VERSION}"
            )));
        }
        let frame_len = r.count("frame_len")?;
        let action_dim = r.count("action_dim")?;
        let episodes = r.count("the episode count")?;
        let mut replay =
            Self::new(frame_len, action_dim).map_err(|e| bad(format!("header: {e}")))?;
        // Each episode needs at least its count and one observation.
        let per_obs = (frame_len as u64)
            .checked_add(4 * action_dim as u64 + 4)
            .ok_or_else(|| bad("frame and action sizes overflow".into()))?;
        if (episodes as u64).saturating_mul(8 + per_obs) > r.left {
            return Err(bad(format!(
                "{episodes} episodes claimed, the file holds {} more bytes",
                r.left
            )));
        }
        for i in 0..episodes {
            let n = r.count("an episode length")?;
            let need = (n as u64).checked_mul(per_obs);
            if n == 0 || need.is_none_or(|b| b > r.left) {
                return Err(bad(format!(
                    "episode {i} claims {n} observations, the file holds {} more bytes",
                    r.left
                )));
            }
            let frames = r.bytes(n * frame_len, "frames")?;
            let actions = r.f32s(n * action_dim, "actions")?;
            let rewards = r.f32s(n, "rewards")?;
            replay
                .add(Episode {
                    frames,
                    actions,
                    rewards,
                })
                .map_err(|e| bad(format!("episode {i}: {e}")))?;
        }
        if r.left != 0 {
            return Err(bad(format!("{} bytes after the last episode", r.left)));
        }
        Ok(replay)
    }
}

/// Reads counted, checked pieces of a file.
struct Reader<'a> {
    inner: BufReader<File>,
    left: u64,
    path: &'a Path,
}

impl Reader<'_> {
    fn bytes(&mut self, n: usize, what: &str) -> Result<Vec<u8>> {
        if n as u64 > self.left {
            return Err(DreamerError::BadFile {
                path: self.path.to_path_buf(),
                reason: format!("truncated in {what}: {n} bytes needed, {} left", self.left),
            });
        }
        let mut v = vec![0u8; n];
        self.inner
            .read_exact(&mut v)
            .map_err(|e| DreamerError::io(self.path, e))?;
        self.left -= n as u64;
        Ok(v)
    }

    fn array<const N: usize>(&mut self, what: &str) -> Result<[u8; N]> {
        let v = self.bytes(N, what)?;
        let mut a = [0u8; N];
        a.copy_from_slice(&v);
        Ok(a)
    }

    /// A u64 count that must fit in memory-addressable sizes.
    fn count(&mut self, what: &str) -> Result<usize> {
        let v = u64::from_le_bytes(self.array::<8>(what)?);
        usize::try_from(v)
            .ok()
            .filter(|&n| (n as u64) <= self.left.max(1 << 20))
            .ok_or_else(|| DreamerError::BadFile {
                path: self.path.to_path_buf(),
                reason: format!("{what} {v} is larger than the file"),
            })
    }

    fn f32s(&mut self, n: usize, what: &str) -> Result<Vec<f32>> {
        let bytes = self.bytes(n.saturating_mul(4), what)?;
        Ok(bytes
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect())
    }
}
