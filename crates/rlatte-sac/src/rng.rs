//! [`RngState`]: a serialisable snapshot of a ChaCha8 generator (seed, stream,
//! word position), so checkpoints resume every random stream exactly; and
//! [`mix_seed`], how training loops derive one stream's seed from the run's.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// Snapshot of a [`ChaCha8Rng`].
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct RngState {
    /// The 32-byte seed.
    pub seed: [u8; 32],
    /// Stream number.
    pub stream: u64,
    /// Word position, high and low 64 bits.
    pub word_pos: [u64; 2],
}

impl RngState {
    /// Snapshot `rng`.
    pub fn of(rng: &ChaCha8Rng) -> Self {
        let pos = rng.get_word_pos();
        Self {
            seed: rng.get_seed(),
            stream: rng.get_stream(),
            word_pos: [(pos >> 64) as u64, pos as u64],
        }
    }

    /// A generator in exactly the saved state.
    pub fn restore(&self) -> ChaCha8Rng {
        let mut r = ChaCha8Rng::from_seed(self.seed);
        r.set_stream(self.stream);
        r.set_word_pos(((self.word_pos[0] as u128) << 64) | self.word_pos[1] as u128);
        r
    }
}

/// A stable mix of a run's `seed`, a stream `tag` and an index `i` (the
/// SplitMix64 finaliser): the seed of, say, episode `i`'s environment reset,
/// so each stream is independent of the others and of how many draws they
/// made. The SAC and Dreamer training loops both derive their seeds here.
pub fn mix_seed(seed: u64, tag: u64, i: u64) -> u64 {
    let mut z = seed ^ tag.rotate_left(17) ^ i.wrapping_mul(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

#[cfg(test)]
mod tests {
    use super::mix_seed;

    #[test]
    fn mixed_seeds_differ_by_tag_and_index_and_are_stable() {
        let a = mix_seed(1, 4, 0);
        assert_eq!(a, mix_seed(1, 4, 0));
        let others = [mix_seed(1, 4, 1), mix_seed(1, 5, 0), mix_seed(2, 4, 0)];
        assert!(others.iter().all(|&o| o != a));
        // tag and index do not commute
        assert_ne!(mix_seed(1, 2, 3), mix_seed(1, 3, 2));
    }
}
