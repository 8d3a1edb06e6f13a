//! Seeded randomness. Every random choice in the worker flows through [`Source`], so the
//! environment can run on a portable seeded generator (ChaCha8) or on draws recorded from
//! the authors' code (golden-trace replay), and so the same seed gives the same numbers on
//! every platform and thread count.

use rand_chacha::rand_core::{RngCore, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// A stream of uniform draws in `[0, 1)`; everything else is derived from it.
pub trait Source {
    fn uniform(&mut self) -> f64;

    /// Uniform in `[lo, hi)`.
    fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.uniform()
    }

    /// Uniform index in `0..n` (`n > 0`).
    fn index(&mut self, n: usize) -> usize {
        debug_assert!(n > 0);
        ((self.uniform() * n as f64) as usize).min(n - 1)
    }

    /// True with probability `p`.
    fn bernoulli(&mut self, p: f64) -> bool {
        self.uniform() < p
    }
}

/// ChaCha8 with a 64-bit seed and a stream id, so that independent consumers (episode `i` of a
/// dataset, the split, ...) get non-overlapping streams from one configured seed.
#[derive(Clone, Debug)]
pub struct Seeded(ChaCha8Rng);

/// The exact position of a [`Seeded`] generator, for checkpoints.
#[derive(Clone, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct RngState {
    pub seed: [u8; 32],
    pub stream: u64,
    /// The word position (a u128), in decimal.
    pub word_pos: String,
}

impl Seeded {
    pub fn state(&self) -> RngState {
        RngState {
            seed: self.0.get_seed(),
            stream: self.0.get_stream(),
            word_pos: self.0.get_word_pos().to_string(),
        }
    }

    pub fn from_state(s: &RngState) -> Option<Self> {
        let mut rng = ChaCha8Rng::from_seed(s.seed);
        rng.set_stream(s.stream);
        rng.set_word_pos(s.word_pos.parse().ok()?);
        Some(Seeded(rng))
    }

    pub fn new(seed: u64, stream: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(stream);
        Seeded(rng)
    }

    pub fn next_u64(&mut self) -> u64 {
        self.0.next_u64()
    }
}

impl Source for Seeded {
    fn uniform(&mut self) -> f64 {
        // 53 random mantissa bits: exact, portable, independent of `rand`'s conversions.
        (self.0.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }
}

/// Replays recorded draws in order. Running out is recorded (and yields NaN, which makes
/// every comparison false) so the caller can report a mismatched recording instead of
/// panicking mid-step.
#[derive(Debug, Default)]
pub struct Replay {
    draws: Vec<f64>,
    next: usize,
    underflow: bool,
}

impl Replay {
    pub fn new(draws: Vec<f64>) -> Self {
        Replay {
            draws,
            next: 0,
            underflow: false,
        }
    }

    /// Draws left unused, and whether more were asked for than recorded.
    pub fn finish(&self) -> (usize, bool) {
        (self.draws.len().saturating_sub(self.next), self.underflow)
    }
}

impl Source for Replay {
    fn uniform(&mut self) -> f64 {
        match self.draws.get(self.next) {
            Some(&u) => {
                self.next += 1;
                u
            }
            None => {
                self.underflow = true;
                f64::NAN
            }
        }
    }
}

/// SplitMix64 finaliser: derives independent 64-bit seeds from (seed, label) pairs.
pub fn mix_seed(seed: u64, label: u64) -> u64 {
    let mut z = seed ^ label.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn seeded_is_reproducible_and_streams_differ() {
        let a: Vec<f64> = (0..8)
            .map({
                let mut s = Seeded::new(7, 0);
                move |_| s.uniform()
            })
            .collect();
        let mut s = Seeded::new(7, 0);
        let b: Vec<f64> = (0..8).map(|_| s.uniform()).collect();
        assert_eq!(a, b);
        let mut t = Seeded::new(7, 1);
        assert_ne!(a[0], t.uniform());
        assert!(a.iter().all(|&u| (0.0..1.0).contains(&u)));
    }

    #[test]
    fn state_round_trips_mid_stream() {
        let mut a = Seeded::new(3, 4);
        for _ in 0..13 {
            a.uniform();
        }
        let mut b = Seeded::from_state(&a.state()).unwrap();
        for _ in 0..50 {
            assert_eq!(a.uniform(), b.uniform());
        }
    }

    #[test]
    fn replay_reports_underflow() {
        let mut r = Replay::new(vec![0.25]);
        assert_eq!(r.uniform(), 0.25);
        assert!(r.uniform().is_nan());
        assert_eq!(r.finish(), (0, true));
    }
}
