//! The world's random draws: one seeded generator per purpose, so that one
//! seed gives one town, one traffic and one noise schedule, bit for bit.
//!
//! Owns [`Draw`], a PCG generator (`rand_pcg::Pcg64Mcg`, whose output is
//! value-stable by the crate's contract) with the few draws the world
//! makes: uniform reals, integers below a bound, coin flips. Each purpose
//! (a town's buildings, the vehicles, the pedestrians, the noise) takes its
//! own stream from the seed and a fixed stream number, so adding a draw to
//! one purpose never shifts another's. The real draws are written here,
//! not taken from `rand`'s distributions, so that their values depend on
//! nothing but this file. Pure computation; never panics.

use rand_pcg::Pcg64Mcg;
use rand_pcg::rand_core::{Rng, SeedableRng};

/// A seeded stream of random draws.
#[derive(Debug, Clone)]
pub struct Draw(Pcg64Mcg);

/// The streams, one per purpose: never renumber one (it would change every
/// world drawn from it).
pub mod stream {
    /// A town's buildings and trees.
    pub const TOWN: u64 = 1;
    /// The other vehicles.
    pub const VEHICLES: u64 = 2;
    /// The pedestrians.
    pub const PEDESTRIANS: u64 = 3;
    /// The expert's noise injection.
    pub const NOISE: u64 = 4;
    /// Routes and start poses.
    pub const ROUTES: u64 = 5;
    /// Traffic-light phases.
    pub const LIGHTS: u64 = 6;
}

/// SplitMix64's finaliser: a bijection of `u64` that spreads every input
/// bit over the output.
const fn mix(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The seed of child `path` of `seed` (a seed sequence, as NumPy's
/// `SeedSequence.spawn`): each word is absorbed by a SplitMix64 step, so
/// distinct `(seed, path)` give seeds that agree by chance alone
/// (2⁻⁶⁴ a pair), never by construction as `seed ^ (index << 20)` did
/// (seed 1's episode 1 was seed 1048577's episode 0).
pub fn child_seed(seed: u64, path: &[u64]) -> u64 {
    const GOLDEN: u64 = 0x9E37_79B9_7F4A_7C15;
    let mut z = mix(seed.wrapping_add(GOLDEN));
    for &w in path {
        // Absorb the word, then step: never a plain XOR of shifted fields.
        z = mix(z.wrapping_add(GOLDEN) ^ mix(w.wrapping_add(GOLDEN)));
    }
    z
}

impl Draw {
    /// The stream `stream` of `seed`.
    pub fn new(seed: u64, stream: u64) -> Draw {
        // SplitMix64's finaliser spreads (seed, stream) over the state.
        let z = mix(seed ^ stream.wrapping_mul(0x9E37_79B9_7F4A_7C15));
        Draw(Pcg64Mcg::seed_from_u64(z))
    }

    /// A real in `[0, 1)`, 53 random bits.
    pub fn unit(&mut self) -> f64 {
        (self.0.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// A real in `[lo, hi)`.
    pub fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.unit()
    }

    /// An integer in `0..n` (0 when `n` is 0).
    pub fn below(&mut self, n: usize) -> usize {
        if n == 0 {
            return 0;
        }
        ((self.unit() * n as f64) as usize).min(n - 1)
    }

    /// True with probability `p`.
    pub fn chance(&mut self, p: f64) -> bool {
        self.unit() < p
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn child_seeds_of_distinct_paths_differ() {
        // The old scheme's collision: (1, [1]) against (1 << 20 | 1, [0]).
        assert_ne!(child_seed(1, &[1, 0]), child_seed((1 << 20) | 1, &[0, 0]));
        let mut seen = std::collections::HashSet::new();
        for seed in 0..64u64 {
            for index in 0..64u64 {
                for attempt in 0..4u64 {
                    assert!(seen.insert(child_seed(seed, &[index, attempt])));
                }
            }
        }
        // A path is not its own prefix, nor a seed its parent.
        assert_ne!(child_seed(5, &[]), child_seed(5, &[0]));
        assert_ne!(child_seed(5, &[0]), child_seed(5, &[0, 0]));
        assert_eq!(child_seed(5, &[3, 1]), child_seed(5, &[3, 1]));
    }

    #[test]
    fn one_seed_and_stream_give_one_sequence_and_streams_differ() {
        let a: Vec<f64> = (0..5)
            .scan(Draw::new(7, stream::TOWN), |d, _| Some(d.unit()))
            .collect();
        let b: Vec<f64> = (0..5)
            .scan(Draw::new(7, stream::TOWN), |d, _| Some(d.unit()))
            .collect();
        let c: Vec<f64> = (0..5)
            .scan(Draw::new(7, stream::VEHICLES), |d, _| Some(d.unit()))
            .collect();
        assert_eq!(a, b);
        assert_ne!(a, c);
        assert!(a.iter().all(|v| (0.0..1.0).contains(v)));
    }

    #[test]
    fn draws_stay_in_their_ranges() {
        let mut d = Draw::new(1, stream::NOISE);
        for _ in 0..10_000 {
            let u = d.uniform(-2.0, 3.0);
            assert!((-2.0..3.0).contains(&u));
            assert!(d.below(7) < 7);
        }
        assert_eq!(d.below(0), 0);
        let heads = (0..10_000).filter(|_| d.chance(0.25)).count();
        assert!((2_200..2_800).contains(&heads), "{heads}");
    }
}
