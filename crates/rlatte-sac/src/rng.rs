//! [`RngState`]: a serialisable snapshot of a ChaCha8 generator (seed, stream,
//! word position), so checkpoints resume every random stream exactly.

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
