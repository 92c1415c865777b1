//! The standard-normal generator: raw xoshiro256++ integers ([`super::seed`]) → N(0,1) doubles.
//!
//! Owns the transformation (Box–Muller with full-precision polynomial `ln`, `sin`, `cos`
//! kernels) and the lane-parallel stream state of a group of runs ([`LaneNormals`]); the
//! instruction-set copies it runs in come from `super::simd`. It must not depend on anything but the
//! stream: the normals of run i are the same whichever block, lane, thread or instruction set
//! computes them. It does no statistics and no model arithmetic.
//!
//! # Algorithm
//!
//! A stream's normals come in pairs. Pair p uses the stream's integers a = u_{2p}, b = u_{2p+1}:
//!
//! ```text
//! u1 = 1 − ⌊a / 2¹²⌋·2⁻⁵²             ∈ (0, 1]     (never 0: no log(0); r ≤ 8.49)
//! θ  = 2π·⌊b / 2¹¹⌋·2⁻⁵³              ∈ [0, 2π)
//! r  = √(−2 ln u1),   (z_{2p}, z_{2p+1}) = (r cos θ, r sin θ)          (Box & Muller, 1958)
//! ```
//!
//! A consumer that asks for an odd number of normals keeps the second of the last pair as a
//! *spare* for its next request, so the normals of a stream form one sequence z_0, z_1, …
//! whatever the request sizes.
//!
//! `ln` reduces x = 2^k·m with m ∈ [√½, √2), g = m − 1, s = g/(2+g) and uses the exact identity
//! ln(1+g) = g − g²/2 + s·(g²/2 + R(s²)), R(z) = Σ_{j≥1} 2zʲ/(2j+1) (the series of
//! 2·atanh(s) − 2s, |s| ≤ 0.1716), plus k·ln2 split in a 32-bit head and a tail (the fdlibm
//! arrangement, Sun Microsystems 1993). sin/cos need no argument reduction in radians: θ is
//! given in quarter turns q + f (q integer, |f| ≤ ½, split exactly from the integer b), and
//! sin(πf/2), cos(πf/2) are polynomials in w = f², with π/2 and the −π²/8 term carried as
//! head + tail (cos's leading product and sum with 1 keep their exact rounding errors); the
//! quadrant q only permutes and negates them. R, and the sin and cos polynomials, are 7-, 6-
//! and 6-term Chebyshev fits computed at 60 digits (mpmath `chebyfit`), each contributing
//! < 2·10⁻¹⁷ relative error — the same accuracy as the Taylor series of degree 10, 8 and 8 in
//! w, with six fewer fused multiply-adds per pair. Every kernel is branch-free scalar code written with `f64::mul_add`, so the
//! portable, AVX2 and AVX-512 copies (the same Rust source compiled with different
//! `#[target_feature]`s, lanes = runs) give identical bits: IEEE-754 fixes the result of every
//! `+ − × ÷ √` and fused multiply-add, and Rust never contracts or reassociates float code.
//!
//! # Correctness
//!
//! Tests compare `ln` with the platform `ln` and sin/cos with a double-double reference over
//! millions of points including the edges (max error ≤ 1 ulp), check that all instruction-set
//! paths agree bit for bit, that the lanes equal the scalar [`NormalStream`], and test the
//! moments, tails (P(|z|>4), P(|z|>5)) and the distribution (Kolmogorov–Smirnov) at stated α.

// Lane loops index several same-length arrays at once; an index is the clearest form.
#![allow(clippy::needless_range_loop)]

use super::seed::{StreamId, Xoshiro256pp, derive_state, xoshiro_next};
use super::simd::{self, SimdPath, multiversion};

/// Lanes of one vector step of the generator (8 doubles = one AVX-512 register).
pub const LANES: usize = simd::XOSHIRO_LANES;

// ln2 split: LN2_HI has 32 significant bits, so k·LN2_HI is exact for |k| < 2²¹.
const LN2_HI: f64 = f64::from_bits(0x3FE6_2E42_FEE0_0000); // 6.93147180369123816490e-01
const LN2_LO: f64 = f64::from_bits(0x3DEA_39EF_3579_3C76); // 1.9082149292705877e-10
/// Bits of √½ (the lower end of the reduced mantissa range).
const SQRT_HALF_BITS: u64 = 0x3FE6_A09E_667F_3BCD;
const EXP_BIAS_BITS: u64 = 0x3FF << 52;
const FRAC_MASK: u64 = (1 << 52) - 1;
/// 2⁵² as the bit pattern whose low 52 bits hold an integer: from_bits(MAGIC | i) = 2⁵² + i.
const MAGIC: u64 = 0x4330_0000_0000_0000;
const TWO52: f64 = 4_503_599_627_370_496.0;

/// p(z) ≈ (2·atanh(√z)/√z − 2)/z = Σ_j 2z^(j−1)/(2j+1) on [0, 0.02944] (7-term Chebyshev fit at
/// 60 digits, max error 3.1e-16 in p, i.e. < 5e-18 relative in ln; ascending powers).
const LOG_P: [f64; 7] = [
    f64::from_bits(0x3FE5_5555_5555_5558), // 0.666666666666667
    f64::from_bits(0x3FD9_9999_9999_52D7), // 0.39999999999899444
    f64::from_bits(0x3FD2_4924_92DF_281A), // 0.2857142862600327
    f64::from_bits(0x3FCC_71C6_2E3F_11E6), // 0.22222211130259878
    f64::from_bits(0x3FC7_462B_51CB_66B1), // 0.18182889455674947
    f64::from_bits(0x3FC3_9FE5_1A7C_18F9), // 0.15331710618210773
    f64::from_bits(0x3FC2_B590_0DE5_3B32), // 0.14616585424888623
];

const PIO2_HI: f64 = f64::from_bits(0x3FF9_21FB_5444_2D18); // 1.5707963267948966
const PIO2_LO: f64 = f64::from_bits(0x3C91_A626_3314_5C07); // 6.123233995736766e-17

/// P(w) ≈ (sin(π√w/2)/√w − π/2)/w on w = f² ∈ [0, ¼] (6-term Chebyshev fit, max error 7.9e-17
/// in P, i.e. < 1.3e-17 relative in sin; ascending powers).
const SIN_P: [f64; 6] = [
    f64::from_bits(0xBFE4_ABBC_E625_BE52), // -0.6459640975062462
    f64::from_bits(0x3FB4_66BC_6775_A473), // 0.07969262624614419
    f64::from_bits(0xBF73_2D2C_CE4F_FBDE), // -0.0046817541342525065
    f64::from_bits(0x3F25_0783_207C_0263), // 0.00016044116659232323
    f64::from_bits(0xBECE_3027_CEE7_5368), // -3.598702839039564e-06
    f64::from_bits(0x3E6E_4A96_917F_6CC2), // 5.6422054750288415e-08
];

/// −π²/8 (the w coefficient of cos(π√w/2)) as head + tail.
const COS_C1: f64 = f64::from_bits(0xBFF3_BD3C_C9BE_45DE); // -1.2337005501361697
const COS_C1_LO: f64 = f64::from_bits(0xBC96_92B7_1366_CC04); // -7.831619385924639e-17

/// P(w) ≈ (cos(π√w/2) − 1 + π²w/8)/w² on [0, ¼] (6-term Chebyshev fit, max error 7.8e-18 in P,
/// i.e. < 5e-19 in cos; ascending powers).
const COS_P: [f64; 6] = [
    f64::from_bits(0x3FD0_3C1F_081B_5AC4), // 0.25366950790104803
    f64::from_bits(0xBF95_5D3C_7E3C_BD73), // -0.020863480763350716
    f64::from_bits(0x3F4E_1F50_6882_FCBF), // 0.0009192602747346775
    f64::from_bits(0xBEFA_6D1F_0AAD_EDDB), // -2.520204058552114e-05
    f64::from_bits(0x3E9F_9CFB_FB11_241E), // 4.7107368589656793e-07
    f64::from_bits(0xBE3B_382E_8EA5_ED1D), // -6.337524486423736e-09
];

/// Horner evaluation of Σ c[j]·x^j with fused multiply-adds.
#[inline(always)]
fn horner<const N: usize>(c: &[f64; N], x: f64) -> f64 {
    let mut p = c[N - 1];
    let mut j = N - 1;
    while j > 0 {
        j -= 1;
        p = p.mul_add(x, c[j]);
    }
    p
}

/// Natural logarithm of a positive, normal, finite `x` (the Box–Muller kernel; ≤ 1 ulp).
///
/// Not defined for 0, subnormals, negatives, ∞ or NaN (the generator never produces them).
#[inline(always)]
pub fn ln_kernel(x: f64) -> f64 {
    // x = 2^k·m, m ∈ [√½, √2); the offset keeps every intermediate non-negative so the
    // exponent comes out with a logical shift (cheap on every instruction set).
    let ix = x
        .to_bits()
        .wrapping_sub(SQRT_HALF_BITS)
        .wrapping_add(EXP_BIAS_BITS);
    let m = f64::from_bits((ix & FRAC_MASK) + SQRT_HALF_BITS);
    let k_biased = ix >> 52; // k + 1023, in [1, 2047]
    let k = f64::from_bits(MAGIC | k_biased) - (TWO52 + 1023.0);
    let g = m - 1.0; // exact (Sterbenz)
    let s = g / (2.0 + g);
    let z = s * s;
    let r = z * horner(&LOG_P, z);
    let hfsq = 0.5 * g * g;
    let t = s.mul_add(hfsq + r, k * LN2_LO);
    k.mul_add(LN2_HI, g - (hfsq - t))
}

/// (sin(πf/2), cos(πf/2)) for |f| ≤ ½ (each ≤ 1 ulp).
#[inline(always)]
pub fn sincos_quarter(f: f64) -> (f64, f64) {
    let w = f * f;
    let ps = horner(&SIN_P, w);
    let pc = horner(&COS_P, w);
    let sin = f.mul_add(PIO2_HI, f * w.mul_add(ps, PIO2_LO));
    // cos = 1 + C1·w + w²·P(w): the leading product and the sum with 1 are carried with their
    // exact rounding errors (FMA and Fast2Sum), so only the final addition rounds at the
    // result's scale (≈ 0.5 ulp instead of ≈ 1.05 ulp near |θ| = π/4).
    let w_lo = f.mul_add(f, -w);
    let t = w * COS_C1;
    let t_err = w.mul_add(COS_C1, -t);
    let head = 1.0 + t;
    let head_err = (1.0 - head) + t;
    let tail = head_err + (t_err + w_lo.mul_add(COS_C1, w.mul_add(COS_C1_LO, w * w * pc)));
    let cos = head + tail;
    (sin, cos)
}

/// (sin θ, cos θ) with θ = 2π·w/2⁵³ for the 53-bit integer w = b >> 11.
#[inline(always)]
pub fn sincos_turns(b: u64) -> (f64, f64) {
    let w = b >> 11; // [0, 2^53)
    let q = (w + (1 << 50)) >> 51; // nearest quarter turn, [0, 4]
    // f = (w − q·2⁵¹)/2⁵¹ ∈ [−½, ½), converted exactly through the 2⁵² magic number.
    let shifted = w.wrapping_sub(q << 51).wrapping_add(1 << 51); // in [2^50, 3·2^50)
    let f = (f64::from_bits(MAGIC | shifted) - (TWO52 + 2_251_799_813_685_248.0))
        * (1.0 / 2_251_799_813_685_248.0);
    let (s, c) = sincos_quarter(f);
    let qm = q & 3;
    // Quadrant qm: sin θ = (s, c, −s, −c)[qm], cos θ = (c, −s, −c, s)[qm].
    let swap = 0u64.wrapping_sub(qm & 1);
    let (sb, cb) = (s.to_bits(), c.to_bits());
    let sin_bits = (sb & !swap) | (cb & swap);
    let cos_bits = (cb & !swap) | (sb & swap);
    let sin_neg = ((qm >> 1) & 1) << 63;
    let cos_neg = (((qm + 1) >> 1) & 1) << 63;
    (
        f64::from_bits(sin_bits ^ sin_neg),
        f64::from_bits(cos_bits ^ cos_neg),
    )
}

/// u1 ∈ (0, 1] from the top 52 bits of `a`.
#[inline(always)]
pub fn uniform_open_closed(a: u64) -> f64 {
    2.0 - f64::from_bits(EXP_BIAS_BITS | (a >> 12))
}

/// One Box–Muller pair (r cos θ, r sin θ) from two raw integers (see the module doc).
#[inline(always)]
pub fn box_muller(a: u64, b: u64) -> (f64, f64) {
    let u1 = uniform_open_closed(a);
    let r = (-2.0 * ln_kernel(u1)).sqrt();
    let (s, c) = sincos_turns(b);
    (r * c, r * s)
}

/// The normals of one stream, scalar: the reference the lane-parallel generator must equal.
#[derive(Debug, Clone)]
pub struct NormalStream {
    rng: Xoshiro256pp,
    spare: Option<f64>,
}

impl NormalStream {
    /// The stream `id` of run `run` under the master `seed`.
    pub fn new(seed: u64, run: u64, id: StreamId) -> Self {
        NormalStream {
            rng: Xoshiro256pp::for_stream(seed, run, id),
            spare: None,
        }
    }
    /// The next normal of the stream.
    pub fn next_normal(&mut self) -> f64 {
        if let Some(z) = self.spare.take() {
            return z;
        }
        let a = self.rng.next_u64();
        let b = self.rng.next_u64();
        let (z0, z1) = box_muller(a, b);
        self.spare = Some(z1);
        z0
    }
}

/// The normal streams of a group of runs, one per lane, structure of arrays.
///
/// Lane l is run `first_run + l` (lanes past the caller's last run are padding: real streams of
/// later run indices whose output the caller ignores). The state of each lane's stream is
/// exactly that of the scalar [`NormalStream`] of the same run after the same requests.
#[derive(Debug, Clone)]
pub struct LaneNormals {
    stride: usize,
    s0: Vec<u64>,
    s1: Vec<u64>,
    s2: Vec<u64>,
    s3: Vec<u64>,
    spare: Vec<f64>,
    has_spare: bool,
}

impl LaneNormals {
    /// Streams `id` of runs `first_run .. first_run + lanes`, padded to a multiple of `quantum`
    /// (itself a multiple of [`LANES`]).
    pub fn new(seed: u64, first_run: u64, lanes: usize, quantum: usize, id: StreamId) -> Self {
        assert!(quantum > 0 && quantum.is_multiple_of(LANES));
        let stride = lanes.max(1).div_ceil(quantum) * quantum;
        let mut st = LaneNormals {
            stride,
            s0: vec![0; stride],
            s1: vec![0; stride],
            s2: vec![0; stride],
            s3: vec![0; stride],
            spare: vec![0.0; stride],
            has_spare: false,
        };
        for l in 0..stride {
            let s = derive_state(seed, first_run + l as u64, id);
            st.s0[l] = s[0];
            st.s1[l] = s[1];
            st.s2[l] = s[2];
            st.s3[l] = s[3];
        }
        st
    }

    /// Lanes including padding (the row length of `fill`'s output).
    pub fn stride(&self) -> usize {
        self.stride
    }

    /// Writes the next `count` normals of every lane: normal r of lane l goes to
    /// `out[r·stride + l]`.
    pub fn fill(&mut self, path: SimdPath, count: usize, out: &mut [f64]) {
        fill_dispatch(path, path, self, count, out);
    }

    /// Advances every lane's stream by `count` normals without producing them.
    pub fn skip(&mut self, path: SimdPath, count: usize) {
        skip_dispatch(path, path, self, count);
    }

    #[inline(always)]
    pub(crate) fn fill_inline(&mut self, path: SimdPath, count: usize, out: &mut [f64]) {
        let stride = self.stride;
        assert!(out.len() >= count * stride);
        if count == 0 {
            return;
        }
        let mut row = 0;
        if self.has_spare {
            out[..stride].copy_from_slice(&self.spare);
            self.has_spare = false;
            row = 1;
        }
        let rest = count - row;
        let pairs = rest / 2;
        let odd = rest % 2 == 1;
        for g in (0..stride).step_by(LANES) {
            let mut st = load_state(self, g);
            for p in 0..pairs {
                let (z0, z1) = pair_lanes(path, &mut st);
                let r0 = (row + 2 * p) * stride + g;
                out[r0..r0 + LANES].copy_from_slice(&z0);
                let r1 = r0 + stride;
                out[r1..r1 + LANES].copy_from_slice(&z1);
            }
            if odd {
                let (z0, z1) = pair_lanes(path, &mut st);
                let r0 = (count - 1) * stride + g;
                out[r0..r0 + LANES].copy_from_slice(&z0);
                self.spare[g..g + LANES].copy_from_slice(&z1);
            }
            store_state(self, g, &st);
        }
        if odd {
            self.has_spare = true;
        }
    }

    #[inline(always)]
    pub(crate) fn skip_inline(&mut self, path: SimdPath, count: usize) {
        if count == 0 {
            return;
        }
        let mut rest = count;
        if self.has_spare {
            self.has_spare = false;
            rest -= 1;
        }
        let pairs = rest / 2;
        let odd = rest % 2 == 1;
        for g in (0..self.stride).step_by(LANES) {
            let mut st = load_state(self, g);
            for _ in 0..pairs {
                raw_lanes(path, &mut st);
                raw_lanes(path, &mut st);
            }
            if odd {
                let (_, z1) = pair_lanes(path, &mut st);
                self.spare[g..g + LANES].copy_from_slice(&z1);
            }
            store_state(self, g, &st);
        }
        if odd {
            self.has_spare = true;
        }
    }
}

type LaneState = simd::XoshiroLanes;

#[inline(always)]
fn load_state(st: &LaneNormals, g: usize) -> LaneState {
    let mut s = [[0u64; LANES]; 4];
    s[0].copy_from_slice(&st.s0[g..g + LANES]);
    s[1].copy_from_slice(&st.s1[g..g + LANES]);
    s[2].copy_from_slice(&st.s2[g..g + LANES]);
    s[3].copy_from_slice(&st.s3[g..g + LANES]);
    s
}

#[inline(always)]
fn store_state(st: &mut LaneNormals, g: usize, s: &LaneState) {
    st.s0[g..g + LANES].copy_from_slice(&s[0]);
    st.s1[g..g + LANES].copy_from_slice(&s[1]);
    st.s2[g..g + LANES].copy_from_slice(&s[2]);
    st.s3[g..g + LANES].copy_from_slice(&s[3]);
}

/// One xoshiro256++ output per lane.
#[inline(always)]
fn raw_lanes(path: SimdPath, s: &mut LaneState) -> [u64; LANES] {
    if path.is_avx2() {
        return simd::xoshiro_lanes_avx2(path, s);
    }
    raw_lanes_portable(s)
}

/// The portable lane loop; LLVM vectorizes it with AVX-512 (native 64-bit rotates) but keeps
/// it scalar for AVX2, hence [`simd::xoshiro_lanes_avx2`], which performs the same integer
/// operations.
#[inline(always)]
fn raw_lanes_portable(s: &mut LaneState) -> [u64; LANES] {
    let mut out = [0u64; LANES];
    for l in 0..LANES {
        let mut w = [s[0][l], s[1][l], s[2][l], s[3][l]];
        out[l] = xoshiro_next(&mut w);
        s[0][l] = w[0];
        s[1][l] = w[1];
        s[2][l] = w[2];
        s[3][l] = w[3];
    }
    out
}

/// One Box–Muller pair per lane.
#[inline(always)]
fn pair_lanes(path: SimdPath, s: &mut LaneState) -> ([f64; LANES], [f64; LANES]) {
    let a = raw_lanes(path, s);
    let b = raw_lanes(path, s);
    let mut z0 = [0.0; LANES];
    let mut z1 = [0.0; LANES];
    for l in 0..LANES {
        let (c, sn) = box_muller(a[l], b[l]);
        z0[l] = c;
        z1[l] = sn;
    }
    (z0, z1)
}

#[inline(always)]
fn fill_generic(path: SimdPath, st: &mut LaneNormals, count: usize, out: &mut [f64]) {
    st.fill_inline(path, count, out)
}

#[inline(always)]
fn skip_generic(path: SimdPath, st: &mut LaneNormals, count: usize) {
    st.skip_inline(path, count)
}

multiversion!(fn fill_dispatch(path_again: SimdPath, st: &mut LaneNormals, count: usize, out: &mut [f64]) => fill_generic);
multiversion!(fn skip_dispatch(path_again: SimdPath, st: &mut LaneNormals, count: usize) => skip_generic);

#[inline(always)]
fn ln_slice_generic(x: &[f64], out: &mut [f64]) {
    for (o, &v) in out.iter_mut().zip(x) {
        *o = ln_kernel(v);
    }
}

#[inline(always)]
fn sincos_slice_generic(b: &[u64], sin: &mut [f64], cos: &mut [f64]) {
    for ((s, c), &v) in sin.iter_mut().zip(cos.iter_mut()).zip(b) {
        (*s, *c) = sincos_turns(v);
    }
}

multiversion!(
    /// `ln_kernel` over a slice, compiled for `path` (kernel tests across paths).
    pub fn ln_slice(x: &[f64], out: &mut [f64]) => ln_slice_generic
);
multiversion!(
    /// `sincos_turns` over a slice, compiled for `path` (kernel tests across paths).
    pub fn sincos_slice(b: &[u64], sin: &mut [f64], cos: &mut [f64]) => sincos_slice_generic
);

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::seed::Purpose;

    fn ulp_diff(a: f64, b: f64) -> u64 {
        let (ia, ib) = (a.to_bits() as i64, b.to_bits() as i64);
        // Map to a monotone integer line (sign-magnitude → two's complement).
        let fa = if ia < 0 { i64::MIN - ia } else { ia };
        let fb = if ib < 0 { i64::MIN - ib } else { ib };
        fa.abs_diff(fb)
    }

    #[test]
    fn ln_of_exact_points() {
        assert_eq!(ln_kernel(1.0), 0.0);
        assert_eq!(ulp_diff(ln_kernel(2.0), std::f64::consts::LN_2), 0);
        assert_eq!(ulp_diff(ln_kernel(0.5), -std::f64::consts::LN_2), 0);
        assert!(ulp_diff(ln_kernel(f64::MIN_POSITIVE), f64::MIN_POSITIVE.ln()) <= 1);
        assert!(ulp_diff(ln_kernel(f64::MAX), f64::MAX.ln()) <= 1);
    }

    #[test]
    fn lanes_equal_scalar_stream() {
        let path = SimdPath::detect();
        let id = StreamId::of(Purpose::ProcessNoise);
        let mut lanes = LaneNormals::new(7, 100, 13, 8, id);
        let stride = lanes.stride();
        assert_eq!(stride, 16);
        let mut scalar: Vec<NormalStream> = (0..stride)
            .map(|l| NormalStream::new(7, 100 + l as u64, id))
            .collect();
        let mut buf = vec![0.0; 8 * stride];
        for count in [1, 2, 3, 0, 5, 1, 1, 4, 7, 2] {
            lanes.fill(path, count, &mut buf);
            for r in 0..count {
                for (l, s) in scalar.iter_mut().enumerate() {
                    assert_eq!(buf[r * stride + l].to_bits(), s.next_normal().to_bits());
                }
            }
        }
        // Skipping keeps the same sequence.
        lanes.skip(path, 3);
        for s in scalar.iter_mut() {
            for _ in 0..3 {
                s.next_normal();
            }
        }
        lanes.fill(path, 3, &mut buf);
        for r in 0..3 {
            for (l, s) in scalar.iter_mut().enumerate() {
                assert_eq!(buf[r * stride + l].to_bits(), s.next_normal().to_bits());
            }
        }
    }
}
