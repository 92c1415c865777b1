//! The seed contract (docs/reproducibility.md): every random number is a function of
//! (master seed, run index, stream id) and of nothing else.
//!
//! Owns the derivation of a generator state from that tuple and the raw generator
//! (xoshiro256++). It does not turn integers into normals (that is [`crate::engine::normal`]) and knows
//! nothing about threads, blocks or scheduling: a stream is the same whichever thread or batch
//! asks for it.
//!
//! # Algorithm
//!
//! A stream is identified by a [`StreamId`]: a [`Purpose`] (initial state, process noise,
//! measurement noise) and a `source` number reserved for per-noise-source streams (0 today: one
//! stream per purpose drives all sources of that purpose). Each of the four 64-bit words of the
//! xoshiro256++ state is
//!
//! ```text
//! word_i = f(f(f(K_i ⊕ seed) ⊕ run) ⊕ tag),   f(x) = mix64(x + γ),   tag = purpose·2³² + source
//! ```
//!
//! where `mix64` is the SplitMix64 output finalizer (a bijection of u64 with full avalanche),
//! γ = 0x9E3779B97F4A7C15 (the SplitMix64 increment, ⌊2⁶⁴/φ⌋ made odd) and `K_i = γ·(2i+1)`
//! separates the four words. Every stage is a bijection of its running value for a fixed input,
//! so for a fixed seed and stream id two different runs never share a state word (no collisions
//! between runs at all), and the three purposes of one run get unrelated states. The all-zero
//! state (a fixed point of xoshiro) is replaced by a fixed nonzero one; it has probability 2⁻²⁵⁶.
//!
//! The generator is xoshiro256++ (Blackman & Vigna, "Scrambled linear pseudorandom number
//! generators", ACM TOMS 47(4), 2021): period 2²⁵⁶ − 1, passes BigCrush and PractRand. Streams
//! start at pseudo-random points of that period; for 10⁹ streams of 10¹² draws each the chance
//! that two overlap is below 10⁻⁵⁰.
//!
//! # Correctness
//!
//! [`Xoshiro256pp`] is pinned against `rand_xoshiro::Xoshiro256PlusPlus` (the reference
//! translation of the authors' C code) and the derived streams by golden raw `u64` values
//! (tests below and in `tests/engine.rs`); integers are platform independent, so the goldens
//! hold on every machine.

/// The SplitMix64 increment γ (odd; ⌊2⁶⁴/φ⌋ rounded to odd).
const GAMMA: u64 = 0x9E37_79B9_7F4A_7C15;

/// A fixed nonzero state used in place of the (probability 2⁻²⁵⁶) all-zero derived state.
const ZERO_STATE_REPLACEMENT: [u64; 4] = [GAMMA, 0, 0, 0];

/// A short description of the generator and derivation, recorded in logs (`rng` metadata).
/// Change it whenever the bits a seed produces change.
pub const RNG_DESCRIPTION: &str = "xoshiro256++ per (seed, run, stream) via splitmix64-finalizer derivation v1; \
     normals: Box-Muller with truthsim polynomial log/sincos v1";

/// What a stream is used for. Changing one purpose's consumer (e.g. P0 or the measurement
/// model) never changes the numbers another purpose sees.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u32)]
pub enum Purpose {
    /// x(0) ~ N(μ0, P0).
    InitialState = 1,
    /// The process noise L_k z_k of every step.
    ProcessNoise = 2,
    /// The measurement noise v_k of every measurement epoch.
    MeasurementNoise = 3,
}

/// One stream of a run: a purpose and a source number.
///
/// `source` is reserved for per-noise-source streams (common random numbers when one source is
/// added or removed); the engine uses source 0, one stream per purpose.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct StreamId {
    /// What the stream's normals are for.
    pub purpose: Purpose,
    /// Which source of that purpose (0 for the engine's own streams).
    pub source: u32,
}

impl StreamId {
    /// The stream of `purpose` with source 0.
    pub const fn of(purpose: Purpose) -> Self {
        StreamId { purpose, source: 0 }
    }

    /// The 64-bit tag that enters the derivation: purpose·2³² + source.
    pub const fn tag(&self) -> u64 {
        ((self.purpose as u32 as u64) << 32) | self.source as u64
    }
}

/// SplitMix64's output finalizer: a bijection of u64 with full avalanche.
#[inline(always)]
pub const fn mix64(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

#[inline(always)]
const fn stage(x: u64) -> u64 {
    mix64(x.wrapping_add(GAMMA))
}

/// The xoshiro256++ state words of stream `id` of run `run` under master seed `seed`.
pub const fn derive_state(seed: u64, run: u64, id: StreamId) -> [u64; 4] {
    let tag = id.tag();
    let mut s = [0u64; 4];
    let mut i = 0;
    while i < 4 {
        let k = GAMMA.wrapping_mul(2 * i as u64 + 1);
        s[i] = stage(stage(stage(k ^ seed) ^ run) ^ tag);
        i += 1;
    }
    if s[0] == 0 && s[1] == 0 && s[2] == 0 && s[3] == 0 {
        ZERO_STATE_REPLACEMENT
    } else {
        s
    }
}

/// One step of xoshiro256++ on state words `s`, returning the output.
///
/// This is the scalar kernel the lane-parallel generator applies lane by lane; it is `inline`
/// so that the vectorized copies are the same code.
#[inline(always)]
pub fn xoshiro_next(s: &mut [u64; 4]) -> u64 {
    let out = s[0].wrapping_add(s[3]).rotate_left(23).wrapping_add(s[0]);
    let t = s[1] << 17;
    s[2] ^= s[0];
    s[3] ^= s[1];
    s[1] ^= s[2];
    s[0] ^= s[3];
    s[2] ^= t;
    s[3] = s[3].rotate_left(45);
    out
}

/// A scalar xoshiro256++ generator on a derived stream (replays, tests, small uses).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Xoshiro256pp {
    s: [u64; 4],
}

impl Xoshiro256pp {
    /// The generator of stream `id` of run `run` under `seed`.
    pub const fn for_stream(seed: u64, run: u64, id: StreamId) -> Self {
        Xoshiro256pp {
            s: derive_state(seed, run, id),
        }
    }
    /// From raw state words (must not be all zero).
    pub fn from_state(s: [u64; 4]) -> Self {
        assert!(s != [0; 4], "xoshiro256++ state must not be all zero");
        Xoshiro256pp { s }
    }
    /// The generator's 256-bit state.
    pub fn state(&self) -> [u64; 4] {
        self.s
    }
    /// The next 64 random bits (xoshiro256++ output, then the state advances).
    #[inline]
    pub fn next_u64(&mut self) -> u64 {
        xoshiro_next(&mut self.s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand_core::{Rng, SeedableRng};

    fn reference(s: [u64; 4]) -> rand_xoshiro::Xoshiro256PlusPlus {
        let mut bytes = [0u8; 32];
        for (i, w) in s.iter().enumerate() {
            bytes[8 * i..8 * i + 8].copy_from_slice(&w.to_le_bytes());
        }
        rand_xoshiro::Xoshiro256PlusPlus::from_seed(bytes)
    }

    #[test]
    fn scalar_generator_matches_rand_xoshiro() {
        for (seed, run) in [(0u64, 0u64), (1, 2), (u64::MAX, 12345), (42, 1 << 40)] {
            for p in [
                Purpose::InitialState,
                Purpose::ProcessNoise,
                Purpose::MeasurementNoise,
            ] {
                let s = derive_state(seed, run, StreamId::of(p));
                let mut ours = Xoshiro256pp::from_state(s);
                let mut theirs = reference(s);
                for _ in 0..1000 {
                    assert_eq!(ours.next_u64(), theirs.next_u64());
                }
            }
        }
    }

    #[test]
    fn derivation_separates_runs_purposes_and_sources() {
        let mut seen = std::collections::HashSet::new();
        for seed in 0..4u64 {
            for run in 0..2000u64 {
                for p in [
                    Purpose::InitialState,
                    Purpose::ProcessNoise,
                    Purpose::MeasurementNoise,
                ] {
                    for source in 0..2 {
                        let s = derive_state(seed, run, StreamId { purpose: p, source });
                        for w in s {
                            assert!(seen.insert(w), "state word collision");
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn mix64_is_not_trivially_linear() {
        // Flipping one input bit flips about half of the output bits.
        let mut total = 0u32;
        for i in 0..64 {
            total += (mix64(12345) ^ mix64(12345 ^ (1 << i))).count_ones();
        }
        let mean = total as f64 / 64.0;
        assert!((28.0..36.0).contains(&mean), "mean flipped bits {mean}");
    }
}
