//! Instruction-set copies of the engine's hot loops: the only `unsafe` code of the engine.
//!
//! Owns the [`SimdPath`] token, the [`multiversion!`] dispatcher that runs one `#[inline(always)]`
//! generic function compiled for the token's instruction set, and the two kernels LLVM does not
//! vectorize well on its own: the 4-lane xoshiro256++ step for AVX2 ([`xoshiro_lanes_avx2`]) and
//! the fixed-order 32-accumulator dot product ([`dot32`]). It holds no model arithmetic and no
//! statistics: every copy performs exactly the operations of the portable code, in the same
//! order, so all paths give identical bits (tested in `tests/engine.rs`).
//!
//! # Safety argument
//!
//! A [`SimdPath`] can only be obtained from [`SimdPath::detect`], [`SimdPath::all_available`] or
//! [`SimdPath::portable`], which hand out a path only after run-time feature detection said the
//! CPU has every feature its copies are compiled with. Every `unsafe` block below calls a
//! `#[target_feature]` function selected by such a token, so the features are present.

// Lane loops index several same-length arrays at once; an index is the clearest form.
#![allow(clippy::needless_range_loop)]

/// The instruction set a multiversioned kernel runs with. A value of this type proves that the
/// CPU supports its instruction set: it is only created by feature detection.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct SimdPath(Isa);

/// The instruction sets the copies are compiled for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
enum Isa {
    /// x86-64 with AVX-512 F/DQ/VL/BW (+ AVX2, FMA).
    Avx512,
    /// x86-64 with AVX2 and FMA.
    Avx2,
    /// Whatever the compilation target gives (on x86-64 without FMA, `mul_add` is a library
    /// call: correct and slow).
    Portable,
}

impl Isa {
    fn detected(self) -> bool {
        match self {
            Isa::Portable => true,
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => {
                std::arch::is_x86_feature_detected!("avx512f")
                    && std::arch::is_x86_feature_detected!("avx512dq")
                    && std::arch::is_x86_feature_detected!("avx512vl")
                    && std::arch::is_x86_feature_detected!("avx512bw")
                    && std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
                    && std::arch::is_x86_feature_detected!("bmi1")
                    && std::arch::is_x86_feature_detected!("bmi2")
                    && std::arch::is_x86_feature_detected!("popcnt")
            }
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => {
                std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
                    && std::arch::is_x86_feature_detected!("bmi1")
                    && std::arch::is_x86_feature_detected!("bmi2")
                    && std::arch::is_x86_feature_detected!("popcnt")
            }
            #[cfg(not(target_arch = "x86_64"))]
            _ => false,
        }
    }
}

impl SimdPath {
    /// The fastest path this CPU has.
    pub fn detect() -> Self {
        [Isa::Avx512, Isa::Avx2]
            .into_iter()
            .find(|p| p.detected())
            .map_or(SimdPath(Isa::Portable), SimdPath)
    }

    /// Every path this CPU can run, fastest first (for equivalence tests and benches).
    pub fn all_available() -> Vec<Self> {
        [Isa::Avx512, Isa::Avx2, Isa::Portable]
            .into_iter()
            .filter(|p| p.detected())
            .map(SimdPath)
            .collect()
    }

    /// The portable path (no instruction-set extension; available everywhere).
    pub fn portable() -> Self {
        SimdPath(Isa::Portable)
    }

    /// `avx512`, `avx2` or `portable`.
    pub fn as_str(self) -> &'static str {
        match self.0 {
            Isa::Avx512 => "avx512",
            Isa::Avx2 => "avx2",
            Isa::Portable => "portable",
        }
    }

    /// True for the AVX-512 copy.
    pub(crate) fn is_avx512(self) -> bool {
        self.0 == Isa::Avx512
    }

    /// True for the AVX2 copy.
    pub(crate) fn is_avx2(self) -> bool {
        self.0 == Isa::Avx2
    }
}

/// Defines `$name(path, args…)` that runs the `#[inline(always)]` generic `$body` compiled for
/// the instruction set of `path`. The copies differ only in the instructions LLVM may use.
macro_rules! multiversion {
    ($(#[$m:meta])* $vis:vis fn $name:ident($($arg:ident : $ty:ty),* $(,)?) $(-> $ret:ty)? => $body:path) => {
        $(#[$m])*
        #[allow(clippy::too_many_arguments)]
        $vis fn $name(path: $crate::engine::SimdPath, $($arg: $ty),*) $(-> $ret)? {
            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx512f,avx512dq,avx512vl,avx512bw,avx2,fma,bmi1,bmi2,popcnt")]
            #[allow(clippy::too_many_arguments)]
            fn avx512($($arg: $ty),*) $(-> $ret)? { $body($($arg),*) }
            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx2,fma,bmi1,bmi2,popcnt")]
            #[allow(clippy::too_many_arguments)]
            fn avx2($($arg: $ty),*) $(-> $ret)? { $body($($arg),*) }
            #[cfg(target_arch = "x86_64")]
            if path.is_avx512() {
                // SAFETY: a SimdPath exists only for instruction sets the CPU was detected to
                // have (see the module's safety argument).
                return unsafe { avx512($($arg),*) };
            }
            #[cfg(target_arch = "x86_64")]
            if path.is_avx2() {
                // SAFETY: as above.
                return unsafe { avx2($($arg),*) };
            }
            let _ = path;
            $body($($arg),*)
        }
    };
}
pub(crate) use multiversion;

/// Lanes of one xoshiro256++ vector step (8 u64 = one AVX-512 register).
pub(crate) const XOSHIRO_LANES: usize = 8;

/// The state of [`XOSHIRO_LANES`] xoshiro256++ generators, one word row per state word.
pub(crate) type XoshiroLanes = [[u64; XOSHIRO_LANES]; 4];

/// One xoshiro256++ output per lane with AVX2 (LLVM vectorizes the portable loop for AVX-512,
/// whose 64-bit rotates are native, but keeps it scalar for AVX2). The same integer operations
/// as `seed::xoshiro_next` on every lane.
#[inline(always)]
pub(crate) fn xoshiro_lanes_avx2(path: SimdPath, s: &mut XoshiroLanes) -> [u64; XOSHIRO_LANES] {
    debug_assert!(path.is_avx2());
    #[cfg(target_arch = "x86_64")]
    {
        let _ = path;
        // SAFETY: the caller holds an AVX2 token, so the CPU has AVX2.
        unsafe { xoshiro_avx2(s) }
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = (path, s);
        unreachable!("no AVX2 token off x86-64")
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn xoshiro_avx2(s: &mut XoshiroLanes) -> [u64; XOSHIRO_LANES] {
    use std::arch::x86_64::*;
    let mut out = [0u64; XOSHIRO_LANES];
    for h in 0..XOSHIRO_LANES / 4 {
        // SAFETY: each state row holds 8 u64 = two unaligned 4-lane loads/stores.
        unsafe {
            let ld = |r: &[u64; XOSHIRO_LANES]| _mm256_loadu_si256(r.as_ptr().add(4 * h).cast());
            let (mut s0, mut s1, mut s2, mut s3) = (ld(&s[0]), ld(&s[1]), ld(&s[2]), ld(&s[3]));
            let sum = _mm256_add_epi64(s0, s3);
            let rot = _mm256_or_si256(_mm256_slli_epi64::<23>(sum), _mm256_srli_epi64::<41>(sum));
            let res = _mm256_add_epi64(rot, s0);
            let t = _mm256_slli_epi64::<17>(s1);
            s2 = _mm256_xor_si256(s2, s0);
            s3 = _mm256_xor_si256(s3, s1);
            s1 = _mm256_xor_si256(s1, s2);
            s0 = _mm256_xor_si256(s0, s3);
            s2 = _mm256_xor_si256(s2, t);
            s3 = _mm256_or_si256(_mm256_slli_epi64::<45>(s3), _mm256_srli_epi64::<19>(s3));
            let st = |r: &mut [u64; XOSHIRO_LANES], v| {
                _mm256_storeu_si256(r.as_mut_ptr().add(4 * h).cast(), v)
            };
            st(&mut s[0], s0);
            st(&mut s[1], s1);
            st(&mut s[2], s2);
            st(&mut s[3], s3);
            _mm256_storeu_si256(out.as_mut_ptr().add(4 * h).cast(), res);
        }
    }
    out
}

/// Accumulators of the fixed-order dot product (a multiple of the generator width).
pub(crate) const DOT_LANES: usize = 32;

/// The 32 accumulators of Σ_l a[l]·b[l]: lane l goes to accumulator l mod 32, one fused
/// multiply-add per chunk of 32 lanes, chunks in order. The AVX copies exist because LLVM
/// vectorizes this reduction only 2-wide on its own; all three perform these operations.
#[inline(always)]
pub(crate) fn dot32(path: SimdPath, a: &[f64], b: &[f64]) -> [f64; DOT_LANES] {
    debug_assert!(a.len() == b.len() && a.len().is_multiple_of(DOT_LANES));
    #[cfg(target_arch = "x86_64")]
    if path.is_avx512() {
        // SAFETY: the token proves the CPU has AVX-512F.
        return unsafe { dot32_avx512(a, b) };
    }
    #[cfg(target_arch = "x86_64")]
    if path.is_avx2() {
        // SAFETY: the token proves the CPU has AVX2 and FMA.
        return unsafe { dot32_avx2(a, b) };
    }
    let _ = path;
    dot32_portable(a, b)
}

#[inline(always)]
fn dot32_portable(a: &[f64], b: &[f64]) -> [f64; DOT_LANES] {
    let mut r = [0.0; DOT_LANES];
    for (ac, bc) in a.chunks_exact(DOT_LANES).zip(b.chunks_exact(DOT_LANES)) {
        for l in 0..DOT_LANES {
            r[l] = ac[l].mul_add(bc[l], r[l]);
        }
    }
    r
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn dot32_avx512(a: &[f64], b: &[f64]) -> [f64; DOT_LANES] {
    use std::arch::x86_64::*;
    let mut r = [_mm512_setzero_pd(); 4];
    for (ac, bc) in a.chunks_exact(DOT_LANES).zip(b.chunks_exact(DOT_LANES)) {
        for q in 0..4 {
            // SAFETY: chunks of 32 f64 hold 4 unaligned 8-lane loads.
            unsafe {
                let x = _mm512_loadu_pd(ac.as_ptr().add(8 * q));
                let y = _mm512_loadu_pd(bc.as_ptr().add(8 * q));
                r[q] = _mm512_fmadd_pd(x, y, r[q]);
            }
        }
    }
    let mut out = [0.0; DOT_LANES];
    for q in 0..4 {
        // SAFETY: out has 32 slots.
        unsafe { _mm512_storeu_pd(out.as_mut_ptr().add(8 * q), r[q]) };
    }
    out
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn dot32_avx2(a: &[f64], b: &[f64]) -> [f64; DOT_LANES] {
    use std::arch::x86_64::*;
    let mut r = [_mm256_setzero_pd(); 8];
    for (ac, bc) in a.chunks_exact(DOT_LANES).zip(b.chunks_exact(DOT_LANES)) {
        for q in 0..8 {
            // SAFETY: chunks of 32 f64 hold 8 unaligned 4-lane loads.
            unsafe {
                let x = _mm256_loadu_pd(ac.as_ptr().add(4 * q));
                let y = _mm256_loadu_pd(bc.as_ptr().add(4 * q));
                r[q] = _mm256_fmadd_pd(x, y, r[q]);
            }
        }
    }
    let mut out = [0.0; DOT_LANES];
    for q in 0..8 {
        // SAFETY: out has 32 slots.
        unsafe { _mm256_storeu_pd(out.as_mut_ptr().add(4 * q), r[q]) };
    }
    out
}
