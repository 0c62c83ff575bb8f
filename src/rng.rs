//! Seeded random streams. Every random draw in stac-mpc comes from a stream built here
//! from the user's seed; there is no global or unseeded RNG.
//!
//! The environments own one ChaCha8 stream per environment (same key from the seed, the
//! environment index as the ChaCha stream id), so a batch stepped in parallel draws the
//! same numbers whatever the thread count, and environment i of a run with N
//! environments sees the same noise as environment i of a run with M > i environments.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Offset that separates the environment streams from other uses of the same seed.
const ENV_STREAM_BASE: u64 = 1 << 32;

/// One independent stream per environment, owned by the caller of the batched env.
#[derive(Clone, Debug)]
pub struct EnvRng {
    streams: Vec<ChaCha8Rng>,
}

impl EnvRng {
    /// `n_envs` streams derived from `seed`.
    pub fn new(seed: u64, n_envs: usize) -> Self {
        let streams = (0..n_envs as u64)
            .map(|i| {
                let mut r = ChaCha8Rng::seed_from_u64(seed);
                r.set_stream(ENV_STREAM_BASE + i);
                r
            })
            .collect();
        Self { streams }
    }

    /// Number of streams.
    pub fn len(&self) -> usize {
        self.streams.len()
    }

    /// True when there are no streams.
    pub fn is_empty(&self) -> bool {
        self.streams.is_empty()
    }

    /// The streams, one per environment.
    pub fn streams_mut(&mut self) -> &mut [ChaCha8Rng] {
        &mut self.streams
    }

    /// The exact position of every stream (for checkpoints).
    pub fn snapshot(&self) -> Vec<RngState> {
        self.streams.iter().map(RngState::of).collect()
    }

    /// Streams at saved positions.
    pub fn restore(states: &[RngState]) -> Self {
        Self { streams: states.iter().map(RngState::rng).collect() }
    }
}

/// The exact state of one ChaCha8 stream: key, stream id and word position (what
/// `rand_chacha` exposes; restoring them reproduces every later draw).
#[derive(Clone, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct RngState {
    /// The 32-byte key.
    pub seed: [u8; 32],
    /// The stream id.
    pub stream: u64,
    /// The word position (a u128, as a decimal string for JSON).
    pub word_pos: String,
}

impl RngState {
    /// The state of `r`.
    pub fn of(r: &ChaCha8Rng) -> Self {
        Self { seed: r.get_seed(), stream: r.get_stream(), word_pos: r.get_word_pos().to_string() }
    }

    /// A stream at this state (an unparsable position restarts the stream at 0).
    pub fn rng(&self) -> ChaCha8Rng {
        let mut r = ChaCha8Rng::from_seed(self.seed);
        r.set_stream(self.stream);
        r.set_word_pos(self.word_pos.parse().unwrap_or(0));
        r
    }
}

/// A uniform draw in [−b, b] (exactly 0 when b = 0, without consuming less randomness,
/// so the stream position does not depend on the bound).
pub fn symmetric<R: Rng>(rng: &mut R, b: f64) -> f64 {
    let u: f64 = rng.random::<f64>();
    b * (2.0 * u - 1.0)
}

/// A uniform draw in [lo, hi].
pub fn uniform<R: Rng>(rng: &mut R, lo: f64, hi: f64) -> f64 {
    lo + (hi - lo) * rng.random::<f64>()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn streams_are_reproducible_and_distinct() {
        let mut a = EnvRng::new(7, 3);
        let mut b = EnvRng::new(7, 5);
        let xa: Vec<f64> = a.streams_mut().iter_mut().map(|r| r.random()).collect();
        let xb: Vec<f64> = b.streams_mut().iter_mut().take(3).map(|r| r.random()).collect();
        assert_eq!(xa, xb);
        assert_ne!(xa[0], xa[1]);
        let mut c = EnvRng::new(8, 3);
        let xc: Vec<f64> = c.streams_mut().iter_mut().map(|r| r.random()).collect();
        assert_ne!(xa, xc);
    }
}
