//! The replay buffer: each rendered frame stored once as u8, frame stacks and
//! next observations rebuilt at sampling time, and a versioned on-disk format
//! (also the behaviour-cloning dataset).
//!
//! Layout. Frames (pixels and/or state vectors) live in a ring of
//! `frame_capacity = capacity · (1 + frame_headroom)` slots, appended in
//! order: an episode writes its first frame at `start_episode`, then one frame
//! per `push`. Frames of one episode are therefore contiguous, so a transition
//! only records the absolute index of its next-observation frame and of its
//! episode's first frame. The observation stack of a transition whose
//! observation frame is `j` is frames `max(j-k+1, e) ..= j` (oldest first, the
//! episode's first frame `e` repeated at an episode start, as the FrameStack
//! wrapper does), so no stack mixes two episodes. Transitions whose oldest
//! needed frame was overwritten are not valid; validity is monotone in time, so
//! the valid transitions are always the newest contiguous run, and sampling
//! never builds a stack across the overwrite frontier.

use std::fs::File;
use std::io::{BufReader, Read, Write};
use std::path::Path;

use rand::Rng;
use rayon::prelude::*;
use rlatte_envs::{Observation, PixelShape};
use serde::{Deserialize, Serialize};

use crate::config::ConfigIssue;
use crate::error::{Result, SacError};
use crate::fileio::{atomic_write, get_f32s, get_u64, get_u64s, put_f32s, put_u64, put_u64s};

/// Magic bytes at the start of a replay file.
pub const REPLAY_MAGIC: &[u8; 8] = b"RLATREPL";
/// Version of the replay file format written by this crate.
pub const REPLAY_FORMAT_VERSION: u64 = 1;
/// Largest `frame_stack` a buffer accepts (a stack is rebuilt in memory for
/// every sampled transition, so its size must stay a small multiple of a frame).
pub const MAX_FRAME_STACK: usize = 64;
/// Largest replay capacity (transitions) a buffer or a replay file may have.
pub const MAX_CAPACITY: usize = 1 << 32;

const FLAG_TERMINATED: u8 = 1;
const FLAG_TRUNCATED: u8 = 2;

/// Size and stacking of the replay buffer.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ReplayConfig {
    /// Transitions kept (Table 1: 100,000).
    pub capacity: usize,
    /// Frames per stacked pixel observation (Table 1: 3).
    pub frame_stack: usize,
    /// Extra frame slots as a fraction of `capacity`, for the one extra frame
    /// each episode start costs. 0.1 keeps every transition valid while
    /// episodes average at least 10 agent steps.
    pub frame_headroom: f64,
}

impl Default for ReplayConfig {
    fn default() -> Self {
        Self {
            capacity: 100_000,
            frame_stack: 3,
            frame_headroom: 0.1,
        }
    }
}

impl ReplayConfig {
    /// Check ranges; called by [`ReplayBuffer::new`] and by the training
    /// loop's configuration check.
    pub fn validate(&self) -> Result<()> {
        match self.issues().into_iter().next() {
            None => Ok(()),
            Some(i) => Err(SacError::Config(format!("replay {i}"))),
        }
    }

    /// Every impossible value, each with its field (see [`ConfigIssue`]).
    pub fn issues(&self) -> Vec<ConfigIssue> {
        let mut v = Vec::new();
        if !(1..=MAX_CAPACITY).contains(&self.capacity) {
            v.push(ConfigIssue::new(
                "capacity",
                format!("must be in 1..={MAX_CAPACITY}, got {}", self.capacity),
            ));
        }
        if self.frame_stack == 0 || self.frame_stack > MAX_FRAME_STACK {
            v.push(ConfigIssue::new(
                "frame_stack",
                format!("must be in 1..={MAX_FRAME_STACK}, got {}", self.frame_stack),
            ));
        }
        if !(self.frame_headroom.is_finite() && (0.0..=16.0).contains(&self.frame_headroom)) {
            v.push(ConfigIssue::new(
                "frame_headroom",
                format!("must be in [0, 16], got {}", self.frame_headroom),
            ));
        }
        v
    }
}

/// What one stored observation and action look like.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct ReplayLayout {
    /// Shape of ONE frame (not the stack), when pixels are stored.
    pub frame: Option<PixelShape>,
    /// Length of the stored state vector (0: states are not stored).
    pub state_dim: usize,
    /// Action dimensions.
    pub action_dim: usize,
}

impl ReplayLayout {
    fn frame_len(&self) -> usize {
        self.frame.map(|f| f.len()).unwrap_or(0)
    }
}

/// Preallocated host buffers a batch is sampled into (reused across updates).
#[derive(Debug, Clone, Default)]
pub struct SampleBuffers {
    /// Transitions in the batch.
    pub batch: usize,
    /// Stacked observation pixels, `[batch, k·C, H, W]` u8.
    pub obs_pixels: Vec<u8>,
    /// Stacked next-observation pixels, `[batch, k·C, H, W]` u8.
    pub next_pixels: Vec<u8>,
    /// Observation states, `[batch, state_dim]`.
    pub obs_state: Vec<f32>,
    /// Next-observation states, `[batch, state_dim]`.
    pub next_state: Vec<f32>,
    /// Actions, `[batch, action_dim]`.
    pub action: Vec<f32>,
    /// Rewards, `[batch]`.
    pub reward: Vec<f32>,
    /// 1 − terminated, `[batch]` (truncation keeps the bootstrap).
    pub not_terminated: Vec<f32>,
    /// 1 where the episode was truncated at this step, `[batch]` (informative only).
    pub truncated: Vec<f32>,
    /// Positions (in `0..len()`) of the sampled transitions.
    pub positions: Vec<usize>,
}

/// A zeroed vector of `len` elements (`None`: the size overflowed), or an
/// error when the allocator cannot provide it. Zeroed as `calloc` does, so
/// pages not written yet take no memory.
fn zeroed<T: bytemuck::Zeroable>(len: Option<usize>, what: &str) -> Result<Vec<T>> {
    let too_big = || {
        SacError::Config(format!(
            "the replay's {what} ({} elements of {} bytes) do not fit in memory",
            len.map_or_else(|| "more than usize::MAX".to_string(), |n| n.to_string()),
            std::mem::size_of::<T>()
        ))
    };
    bytemuck::allocation::try_zeroed_vec(len.ok_or_else(too_big)?).map_err(|()| too_big())
}

/// Replay buffer of transitions with frames stored once.
#[derive(Debug, Clone)]
pub struct ReplayBuffer {
    config: ReplayConfig,
    layout: ReplayLayout,
    frame_capacity: usize,
    frames: Vec<u8>,
    states: Vec<f32>,
    actions: Vec<f32>,
    rewards: Vec<f32>,
    flags: Vec<u8>,
    next_frame: Vec<u64>,
    episode_first: Vec<u64>,
    total_transitions: u64,
    total_frames: u64,
    valid_start: u64,
    open_episode: Option<u64>,
}

impl ReplayBuffer {
    /// An empty buffer; all storage is allocated up front.
    pub fn new(config: &ReplayConfig, layout: ReplayLayout) -> Result<Self> {
        config.validate()?;
        if layout.frame.is_none() && layout.state_dim == 0 {
            return Err(SacError::Config(
                "replay layout stores neither pixels nor states".into(),
            ));
        }
        if layout.action_dim == 0 {
            return Err(SacError::Config("replay action_dim must be > 0".into()));
        }
        let extra = (config.capacity as f64 * config.frame_headroom).ceil() as usize;
        let frame_capacity = config.capacity + extra.max(config.frame_stack + 1);
        let capacity = config.capacity;
        Self::allocate(
            config.clone(),
            layout,
            frame_capacity,
            frame_capacity,
            capacity,
        )
    }

    /// Storage for `frames` frame slots and `slots` transition slots (the
    /// whole ring for a new buffer, the data present for a loaded one),
    /// zeroed; a size that overflows or that the allocator refuses is an
    /// error (never an abort).
    fn allocate(
        config: ReplayConfig,
        layout: ReplayLayout,
        frame_capacity: usize,
        frames: usize,
        slots: usize,
    ) -> Result<Self> {
        let frame_bytes = frames.checked_mul(layout.frame_len());
        let state_values = frames.checked_mul(layout.state_dim);
        let action_values = slots.checked_mul(layout.action_dim);
        Ok(Self {
            frames: zeroed(frame_bytes, "frames")?,
            states: zeroed(state_values, "states")?,
            actions: zeroed(action_values, "actions")?,
            rewards: zeroed(Some(slots), "rewards")?,
            flags: zeroed(Some(slots), "flags")?,
            next_frame: zeroed(Some(slots), "frame indices")?,
            episode_first: zeroed(Some(slots), "episode starts")?,
            total_transitions: 0,
            total_frames: 0,
            valid_start: 0,
            open_episode: None,
            frame_capacity,
            config,
            layout,
        })
    }

    /// The configuration the buffer was built with.
    pub fn config(&self) -> &ReplayConfig {
        &self.config
    }

    /// The stored layout.
    pub fn layout(&self) -> &ReplayLayout {
        &self.layout
    }

    /// Shape of one stacked pixel observation (`k·C, H, W`), when pixels are stored.
    pub fn stacked_shape(&self) -> Option<PixelShape> {
        self.layout.frame.map(|f| PixelShape {
            channels: f.channels * self.config.frame_stack,
            ..f
        })
    }

    /// Frame slots in the ring.
    pub fn frame_capacity(&self) -> usize {
        self.frame_capacity
    }

    /// Number of valid transitions (sampleable, every stack intact).
    pub fn len(&self) -> usize {
        (self.total_transitions - self.valid_start) as usize
    }

    /// True when no transition can be sampled.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Transitions pushed since the buffer was created (including overwritten ones).
    pub fn total_transitions(&self) -> u64 {
        self.total_transitions
    }

    /// Grow storage that holds less than the whole ring (a loaded buffer holds
    /// only the data its file had) to the whole ring, before a write. The
    /// new storage is zeroed as in [`ReplayBuffer::new`], so pages not
    /// written yet take no memory; a ring the allocator refuses is an error.
    fn ensure_ring(&mut self) -> Result<()> {
        fn grow<T: bytemuck::Zeroable + Copy>(
            v: &mut Vec<T>,
            len: Option<usize>,
            what: &str,
        ) -> Result<()> {
            if len != Some(v.len()) {
                let mut full = zeroed::<T>(len, what)?;
                let have = v.len().min(full.len());
                full[..have].copy_from_slice(&v[..have]);
                *v = full;
            }
            Ok(())
        }
        let (fc, c) = (self.frame_capacity, self.config.capacity);
        grow(
            &mut self.frames,
            fc.checked_mul(self.layout.frame_len()),
            "frames",
        )?;
        grow(
            &mut self.states,
            fc.checked_mul(self.layout.state_dim),
            "states",
        )?;
        grow(
            &mut self.actions,
            c.checked_mul(self.layout.action_dim),
            "actions",
        )?;
        grow(&mut self.rewards, Some(c), "rewards")?;
        grow(&mut self.flags, Some(c), "flags")?;
        grow(&mut self.next_frame, Some(c), "frame indices")?;
        grow(&mut self.episode_first, Some(c), "episode starts")?;
        Ok(())
    }

    /// Bytes held by the buffer's storage (capacity of every array).
    pub fn allocated_bytes(&self) -> usize {
        self.frames.capacity()
            + 4 * self.states.capacity()
            + 4 * self.actions.capacity()
            + 4 * self.rewards.capacity()
            + self.flags.capacity()
            + 8 * self.next_frame.capacity()
            + 8 * self.episode_first.capacity()
    }

    fn check_obs(&self, obs: &Observation) -> Result<()> {
        if let Some(f) = self.layout.frame {
            match &obs.pixels {
                Some(p) if p.len() == f.len() => {}
                Some(p) => {
                    return Err(SacError::Input(format!(
                        "frame has {} bytes, replay expects one {}x{}x{} frame ({} bytes)",
                        p.len(),
                        f.channels,
                        f.height,
                        f.width,
                        f.len()
                    )))
                }
                None => {
                    return Err(SacError::Input(
                        "observation has no pixels but the replay stores pixels".into(),
                    ))
                }
            }
        }
        if self.layout.state_dim > 0 && obs.state.len() != self.layout.state_dim {
            return Err(SacError::Input(format!(
                "state has {} values, replay expects {}",
                obs.state.len(),
                self.layout.state_dim
            )));
        }
        Ok(())
    }

    fn write_frame(&mut self, obs: &Observation) {
        let slot = (self.total_frames % self.frame_capacity as u64) as usize;
        let fl = self.layout.frame_len();
        if let Some(p) = &obs.pixels {
            if fl > 0 {
                self.frames[slot * fl..(slot + 1) * fl].copy_from_slice(p);
            }
        }
        let sd = self.layout.state_dim;
        if sd > 0 {
            self.states[slot * sd..(slot + 1) * sd].copy_from_slice(&obs.state);
        }
        self.total_frames += 1;
    }

    /// Store the first observation of a new episode (abandons any open episode;
    /// its stored transitions stay valid).
    pub fn start_episode(&mut self, first: &Observation) -> Result<()> {
        self.check_obs(first)?;
        self.ensure_ring()?;
        self.open_episode = Some(self.total_frames);
        self.write_frame(first);
        self.advance_valid();
        Ok(())
    }

    /// Store one transition of the open episode: the action taken, its reward,
    /// the next observation and how the step ended. After `terminated` or
    /// `truncated` the next push needs a new `start_episode`.
    pub fn push(
        &mut self,
        action: &[f32],
        reward: f32,
        next: &Observation,
        terminated: bool,
        truncated: bool,
    ) -> Result<()> {
        let first = self.open_episode.ok_or_else(|| {
            SacError::Input("push without an open episode: call start_episode first".into())
        })?;
        if action.len() != self.layout.action_dim {
            return Err(SacError::Input(format!(
                "action has {} values, replay expects {}",
                action.len(),
                self.layout.action_dim
            )));
        }
        self.check_obs(next)?;
        self.ensure_ring()?;
        let slot = (self.total_transitions % self.config.capacity as u64) as usize;
        let ad = self.layout.action_dim;
        self.actions[slot * ad..(slot + 1) * ad].copy_from_slice(action);
        self.rewards[slot] = reward;
        self.flags[slot] =
            ((terminated as u8) * FLAG_TERMINATED) | ((truncated as u8) * FLAG_TRUNCATED);
        self.next_frame[slot] = self.total_frames;
        self.episode_first[slot] = first;
        self.write_frame(next);
        self.total_transitions += 1;
        if terminated || truncated {
            self.open_episode = None;
        }
        self.advance_valid();
        Ok(())
    }

    /// Oldest frame (absolute index) transition `t` needs.
    fn oldest_frame(&self, t: u64) -> u64 {
        let slot = (t % self.config.capacity as u64) as usize;
        let obs_frame = self.next_frame[slot] - 1;
        let back = (self.config.frame_stack - 1) as u64;
        obs_frame.saturating_sub(back).max(self.episode_first[slot])
    }

    fn advance_valid(&mut self) {
        let cap = self.config.capacity as u64;
        self.valid_start = self
            .valid_start
            .max(self.total_transitions.saturating_sub(cap));
        let first_kept = self.total_frames.saturating_sub(self.frame_capacity as u64);
        while self.valid_start < self.total_transitions
            && self.oldest_frame(self.valid_start) < first_kept
        {
            self.valid_start += 1;
        }
    }

    /// Copy the stack ending at absolute frame `j` of the episode starting at `e`.
    fn gather_stack(&self, j: u64, e: u64, dst: &mut [u8]) {
        let fl = self.layout.frame_len();
        let k = self.config.frame_stack as u64;
        for (i, out) in dst.chunks_exact_mut(fl).enumerate() {
            let src = j.saturating_sub(k - 1 - i as u64).max(e);
            let slot = (src % self.frame_capacity as u64) as usize;
            out.copy_from_slice(&self.frames[slot * fl..(slot + 1) * fl]);
        }
    }

    fn gather_state(&self, j: u64, dst: &mut [f32]) {
        let sd = self.layout.state_dim;
        let slot = (j % self.frame_capacity as u64) as usize;
        dst.copy_from_slice(&self.states[slot * sd..(slot + 1) * sd]);
    }

    fn resize(&self, n: usize, out: &mut SampleBuffers) {
        let stack = self.stacked_shape().map(|s| s.len()).unwrap_or(0);
        out.batch = n;
        out.obs_pixels.resize(n * stack, 0);
        out.next_pixels.resize(n * stack, 0);
        out.obs_state.resize(n * self.layout.state_dim, 0.0);
        out.next_state.resize(n * self.layout.state_dim, 0.0);
        out.action.resize(n * self.layout.action_dim, 0.0);
        out.reward.resize(n, 0.0);
        out.not_terminated.resize(n, 0.0);
        out.truncated.resize(n, 0.0);
    }

    /// Sample `batch` valid transitions uniformly (with replacement) into `out`.
    pub fn sample_into(
        &self,
        rng: &mut impl Rng,
        batch: usize,
        out: &mut SampleBuffers,
    ) -> Result<()> {
        let n = self.len();
        if n == 0 || batch == 0 {
            return Err(SacError::NotEnoughData {
                have: n,
                need: batch.max(1),
            });
        }
        out.positions.clear();
        out.positions
            .extend((0..batch).map(|_| rng.gen_range(0..n)));
        let positions = std::mem::take(&mut out.positions);
        let r = self.gather_into(&positions, out);
        out.positions = positions;
        r
    }

    /// Copy the transitions at `positions` (each in `0..len()`, oldest first)
    /// into `out`. This is the reader behaviour cloning iterates with.
    pub fn gather_into(&self, positions: &[usize], out: &mut SampleBuffers) -> Result<()> {
        let n = self.len();
        if let Some(&bad) = positions.iter().find(|&&p| p >= n) {
            return Err(SacError::Input(format!(
                "position {bad} out of range: buffer holds {n} valid transitions"
            )));
        }
        if out.positions.as_ptr() != positions.as_ptr() {
            out.positions.clear();
            out.positions.extend_from_slice(positions);
        }
        let b = positions.len();
        self.resize(b, out);
        let cap = self.config.capacity as u64;
        let abs = |p: usize| self.valid_start + p as u64;
        if let Some(stack) = self.stacked_shape().map(|s| s.len()) {
            let work = |(i, (o, nx)): (usize, (&mut [u8], &mut [u8]))| {
                let t = abs(positions[i]);
                let slot = (t % cap) as usize;
                let j = self.next_frame[slot];
                let e = self.episode_first[slot];
                self.gather_stack(j - 1, e, o);
                self.gather_stack(j, e, nx);
            };
            out.obs_pixels
                .par_chunks_mut(stack)
                .zip(out.next_pixels.par_chunks_mut(stack))
                .enumerate()
                .for_each(work);
        }
        let sd = self.layout.state_dim;
        let ad = self.layout.action_dim;
        for (i, &p) in positions.iter().enumerate() {
            let t = abs(p);
            let slot = (t % cap) as usize;
            if sd > 0 {
                let j = self.next_frame[slot];
                self.gather_state(j - 1, &mut out.obs_state[i * sd..(i + 1) * sd]);
                self.gather_state(j, &mut out.next_state[i * sd..(i + 1) * sd]);
            }
            out.action[i * ad..(i + 1) * ad]
                .copy_from_slice(&self.actions[slot * ad..(slot + 1) * ad]);
            out.reward[i] = self.rewards[slot];
            let f = self.flags[slot];
            out.not_terminated[i] = if f & FLAG_TERMINATED != 0 { 0.0 } else { 1.0 };
            out.truncated[i] = if f & FLAG_TRUNCATED != 0 { 1.0 } else { 0.0 };
        }
        Ok(())
    }

    /// The valid positions, oldest first (what [`ReplayBuffer::gather_into`] accepts).
    pub fn positions(&self) -> std::ops::Range<usize> {
        0..self.len()
    }

    fn slot_of(&self, position: usize) -> Result<usize> {
        if position >= self.len() {
            return Err(SacError::Input(format!(
                "position {position} out of range: buffer holds {} valid transitions",
                self.len()
            )));
        }
        let t = self.valid_start + position as u64;
        Ok((t % self.config.capacity as u64) as usize)
    }

    /// An id of the episode the transition at `position` belongs to: equal
    /// ids mean the same episode, and ids grow with time.
    pub fn episode_id(&self, position: usize) -> Result<u64> {
        Ok(self.episode_first[self.slot_of(position)?])
    }

    /// How the transition at `position` ended: `(terminated, truncated)`.
    pub fn ended(&self, position: usize) -> Result<(bool, bool)> {
        let f = self.flags[self.slot_of(position)?];
        Ok((f & FLAG_TERMINATED != 0, f & FLAG_TRUNCATED != 0))
    }

    /// The action stored at `position`.
    pub fn action(&self, position: usize) -> Result<&[f32]> {
        let slot = self.slot_of(position)?;
        let ad = self.layout.action_dim;
        Ok(&self.actions[slot * ad..(slot + 1) * ad])
    }

    /// Copy the stacked pixel observation (`k·C × H × W`, oldest frame first)
    /// of the transition at `position` into `dst` (length `stacked_shape().len()`).
    pub fn obs_stack_into(&self, position: usize, dst: &mut [u8]) -> Result<()> {
        let slot = self.slot_of(position)?;
        let need = self
            .stacked_shape()
            .map(|s| s.len())
            .ok_or_else(|| SacError::Input("this replay stores no pixels".into()))?;
        if dst.len() != need {
            return Err(SacError::Input(format!(
                "destination has {} bytes, a stack needs {need}",
                dst.len()
            )));
        }
        self.gather_stack(self.next_frame[slot] - 1, self.episode_first[slot], dst);
        Ok(())
    }

    /// Save the buffer to `path` atomically (temporary file, then rename).
    pub fn save(&self, path: &Path) -> Result<()> {
        let slots = (self.total_transitions.min(self.config.capacity as u64)) as usize;
        let frames = (self.total_frames.min(self.frame_capacity as u64)) as usize;
        let fl = self.layout.frame_len();
        let sd = self.layout.state_dim;
        let ad = self.layout.action_dim;
        let (fc, fh, fw) = self
            .layout
            .frame
            .map(|f| (f.channels, f.height, f.width))
            .unwrap_or((0, 0, 0));
        atomic_write(path, |w| {
            w.write_all(REPLAY_MAGIC)?;
            for v in [
                REPLAY_FORMAT_VERSION,
                self.config.capacity as u64,
                self.config.frame_stack as u64,
                self.frame_capacity as u64,
                self.layout.frame.is_some() as u64,
                fc as u64,
                fh as u64,
                fw as u64,
                sd as u64,
                ad as u64,
                self.total_transitions,
                self.total_frames,
                self.valid_start,
                self.open_episode.is_some() as u64,
                self.open_episode.unwrap_or(0),
                self.config.frame_headroom.to_bits(),
            ] {
                put_u64(w, v)?;
            }
            w.write_all(&self.frames[..frames * fl])?;
            put_f32s(w, &self.states[..frames * sd])?;
            put_f32s(w, &self.actions[..slots * ad])?;
            put_f32s(w, &self.rewards[..slots])?;
            w.write_all(&self.flags[..slots])?;
            put_u64s(w, &self.next_frame[..slots])?;
            put_u64s(w, &self.episode_first[..slots])?;
            Ok(())
        })
    }

    /// Load a buffer saved by [`ReplayBuffer::save`]. A foreign, truncated or
    /// inconsistent file is a [`SacError::BadFile`].
    pub fn load(path: &Path) -> Result<Self> {
        let bad = |reason: String| SacError::BadFile {
            path: path.to_path_buf(),
            reason,
        };
        let file = File::open(path).map_err(|e| SacError::io(path, e))?;
        let file_len = file.metadata().map_err(|e| SacError::io(path, e))?.len();
        let mut r = BufReader::with_capacity(1 << 20, file);
        let mut magic = [0u8; 8];
        r.read_exact(&mut magic)
            .map_err(|_| bad("too short to be a replay file".into()))?;
        if &magic != REPLAY_MAGIC {
            return Err(bad("not an rlatte replay file (wrong magic bytes)".into()));
        }
        let mut h = [0u64; 16];
        for v in h.iter_mut() {
            *v = get_u64(&mut r).map_err(|_| bad("header is truncated".into()))?;
        }
        let [version, capacity, frame_stack, frame_capacity, has_frame, fc, fh, fw, sd, ad, total_t, total_f, valid_start, open, open_first, headroom_bits] =
            h;
        if version != REPLAY_FORMAT_VERSION {
            return Err(bad(format!(
                "replay format version {version}; this build reads version {REPLAY_FORMAT_VERSION}"
            )));
        }
        let headroom = f64::from_bits(headroom_bits);
        let fl = fc.checked_mul(fh).and_then(|n| n.checked_mul(fw));
        let sane = capacity > 0
            && capacity <= MAX_CAPACITY as u64
            && frame_stack > 0
            && frame_stack <= MAX_FRAME_STACK as u64
            && frame_capacity > capacity
            && frame_capacity <= 1 << 33
            && has_frame <= 1
            && fl.is_some_and(|fl| (has_frame == 1) == (fl > 0) && fl <= 1 << 26)
            && sd <= 1 << 24
            && (has_frame == 1 || sd > 0)
            && ad > 0
            && ad <= 1 << 16
            && valid_start <= total_t
            // the valid transitions are among the last `capacity` ones
            && total_t - valid_start <= capacity
            && total_t <= total_f
            && open <= 1
            // an open episode started at a frame that was written
            && (open == 0 || open_first < total_f)
            && headroom.is_finite()
            && headroom >= 0.0
            // the ring size follows from the config, as in `new`
            && capacity.checked_add(((capacity as f64 * headroom).ceil() as u64).max(frame_stack + 1))
                == Some(frame_capacity);
        if !sane {
            return Err(bad("header holds inconsistent shapes or counters".into()));
        }
        let layout = ReplayLayout {
            frame: (has_frame == 1).then_some(PixelShape {
                channels: fc as usize,
                height: fh as usize,
                width: fw as usize,
            }),
            state_dim: sd as usize,
            action_dim: ad as usize,
        };
        let config = ReplayConfig {
            capacity: capacity as usize,
            frame_stack: frame_stack as usize,
            frame_headroom: headroom,
        };
        config.validate().map_err(|e| bad(e.to_string()))?;
        let slots = total_t.min(capacity);
        let frames = total_f.min(frame_capacity);
        let fl = fl.unwrap_or(0);
        // every product checked: a hostile header must not wrap around
        let expected = [
            Some(8 + 16 * 8),
            frames.checked_mul(fl),
            frames.checked_mul(sd).and_then(|n| n.checked_mul(4)),
            slots.checked_mul(ad).and_then(|n| n.checked_mul(4)),
            slots.checked_mul(4 + 1 + 16),
        ]
        .into_iter()
        .try_fold(0u64, |acc, n| n.and_then(|n| acc.checked_add(n)));
        if expected != Some(file_len) {
            return Err(bad(format!(
                "file has {file_len} bytes, its header implies {} (truncated or corrupt)",
                expected.map_or_else(|| "more than 2^64".to_string(), |e| e.to_string())
            )));
        }
        // Only the data present is allocated (exactly the file's size less
        // its header); the rest of the ring is allocated, fallibly, by the
        // first write (`ensure_ring`), so a header claiming a huge ring over
        // an empty file costs nothing.
        let (slots, frames) = (slots as usize, frames as usize);
        let mut buf = Self::allocate(config, layout, frame_capacity as usize, frames, slots)
            .map_err(|e| bad(format!("this machine cannot hold its contents: {e}")))?;
        let read = |e: std::io::Error| SacError::io(path, e);
        r.read_exact(&mut buf.frames).map_err(read)?;
        get_f32s(&mut r, &mut buf.states).map_err(read)?;
        get_f32s(&mut r, &mut buf.actions).map_err(read)?;
        get_f32s(&mut r, &mut buf.rewards).map_err(read)?;
        r.read_exact(&mut buf.flags).map_err(read)?;
        get_u64s(&mut r, &mut buf.next_frame).map_err(read)?;
        get_u64s(&mut r, &mut buf.episode_first).map_err(read)?;
        // Non-finite rewards are kept: a failure checkpoint's replay holds
        // the batch that made a loss non-finite.
        buf.total_transitions = total_t;
        buf.total_frames = total_f;
        buf.valid_start = valid_start;
        buf.open_episode = (open == 1).then_some(open_first);
        // Every stored index must point at a frame that exists.
        for t in valid_start..total_t {
            let slot = (t % capacity) as usize;
            let (j, e) = (buf.next_frame[slot], buf.episode_first[slot]);
            if j == 0
                || j >= total_f
                || e > j - 1
                || buf.oldest_frame(t).saturating_add(frame_capacity) < total_f
            {
                return Err(bad(format!("transition {t} points at missing frames")));
            }
        }
        Ok(buf)
    }
}
