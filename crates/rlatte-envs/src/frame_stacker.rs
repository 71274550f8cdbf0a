//! [`FrameStacker`]: the last k frames of an episode as one channels-first
//! buffer, oldest first, the first frame repeated after a reset. The one
//! stacker behind the SAC trainer, the episode runner ([`crate::episode`]) and
//! the [`FrameStack`](crate::wrappers::FrameStack) wrapper, so every consumer
//! sees the same bytes the replay buffer reassembles.

use crate::error::EnvError;

/// The last `k` frames of `frame_len` bytes each, as one `[k · frame_len]`
/// buffer (for RGB frames, `[3k, h, w]`), oldest frame first.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FrameStacker {
    k: usize,
    frame_len: usize,
    data: Vec<u8>,
}

impl FrameStacker {
    /// A stack of `k ≥ 1` frames of `frame_len ≥ 1` bytes, all zero until
    /// the first [`reset`](Self::reset).
    pub fn new(k: usize, frame_len: usize) -> Result<Self, EnvError> {
        if k == 0 || frame_len == 0 {
            return Err(EnvError::InvalidArgument(format!(
                "a frame stack needs k ≥ 1 frames of ≥ 1 byte (got k = {k}, {frame_len} bytes)"
            )));
        }
        let len = k.checked_mul(frame_len).ok_or_else(|| {
            EnvError::InvalidArgument(format!("{k} frames of {frame_len} bytes overflow"))
        })?;
        Ok(Self {
            k,
            frame_len,
            data: vec![0; len],
        })
    }

    /// Frames per stack.
    pub fn k(&self) -> usize {
        self.k
    }

    /// Bytes per frame.
    pub fn frame_len(&self) -> usize {
        self.frame_len
    }

    /// The stack, oldest frame first.
    pub fn as_slice(&self) -> &[u8] {
        &self.data
    }

    /// Fill every slot with `frame` (the first frame of an episode).
    pub fn reset(&mut self, frame: &[u8]) -> Result<(), EnvError> {
        self.check(frame)?;
        for chunk in self.data.chunks_exact_mut(self.frame_len) {
            chunk.copy_from_slice(frame);
        }
        Ok(())
    }

    /// Drop the oldest frame and append `frame`.
    pub fn push(&mut self, frame: &[u8]) -> Result<(), EnvError> {
        self.check(frame)?;
        let fl = self.frame_len;
        self.data.copy_within(fl.., 0);
        self.data[(self.k - 1) * fl..].copy_from_slice(frame);
        Ok(())
    }

    fn check(&self, frame: &[u8]) -> Result<(), EnvError> {
        if frame.len() != self.frame_len {
            return Err(EnvError::InvalidArgument(format!(
                "frame of {} bytes pushed on a stack of {}-byte frames",
                frame.len(),
                self.frame_len
            )));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keeps_the_last_k_frames_oldest_first() {
        let mut s = FrameStacker::new(3, 2).unwrap();
        s.reset(&[1, 1]).unwrap();
        assert_eq!(s.as_slice(), &[1, 1, 1, 1, 1, 1]);
        s.push(&[2, 2]).unwrap();
        assert_eq!(s.as_slice(), &[1, 1, 1, 1, 2, 2]);
        s.push(&[3, 4]).unwrap();
        s.push(&[5, 6]).unwrap();
        assert_eq!(s.as_slice(), &[2, 2, 3, 4, 5, 6]);
        s.reset(&[9, 8]).unwrap();
        assert_eq!(s.as_slice(), &[9, 8, 9, 8, 9, 8]);
    }

    #[test]
    fn one_frame_is_the_frame_itself() {
        let mut s = FrameStacker::new(1, 3).unwrap();
        s.reset(&[1, 2, 3]).unwrap();
        s.push(&[4, 5, 6]).unwrap();
        assert_eq!(s.as_slice(), &[4, 5, 6]);
    }

    #[test]
    fn wrong_sizes_are_errors_and_leave_the_stack_alone() {
        assert!(FrameStacker::new(0, 3).is_err());
        assert!(FrameStacker::new(2, 0).is_err());
        assert!(FrameStacker::new(usize::MAX, 2).is_err());
        let mut s = FrameStacker::new(2, 2).unwrap();
        s.reset(&[1, 2]).unwrap();
        let err = s.push(&[1, 2, 3]).unwrap_err().to_string();
        assert!(err.contains("3 bytes"), "{err}");
        assert!(s.reset(&[7]).is_err());
        assert_eq!(s.as_slice(), &[1, 2, 1, 2]);
    }
}
