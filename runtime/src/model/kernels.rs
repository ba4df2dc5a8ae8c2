//! Row kernels for the two ops tract runs slowly on this model: softmax over
//! the last axis (rows of 73 attention scores) and ELU (after every conv).
//!
//! Owns the arithmetic only: an `exp` by Cody–Waite range reduction and a
//! degree-5 polynomial (the Cephes `expf` coefficients tract's own SIMD
//! kernels use, so every path agrees with tract's to a few ulp), written
//! three times — AVX2+FMA for x86_64 (chosen at run time by CPUID, as tract
//! chooses its kernels), NEON for aarch64 (baseline there), and scalar for
//! the tails and every other machine. The scalar path runs the same
//! polynomial, so a row's last elements are computed as its first.
//!
//! Why by hand: tract 0.23's softmax runs three passes per row through its
//! generic reduce frame, which pads each 73-long row into a scratch buffer
//! three times; its ELU is expanded into `LT`, `Exp`, `Sub`, `Iff` over a
//! boolean tensor. No crate offers a fused row softmax or ELU on plain
//! slices with both x86 and NEON paths.
//!
//! Never allocates, never panics (no indexing that can fail: slices are
//! walked by `chunks_exact`), reads no clock, does no I/O. Non-finite inputs
//! give non-finite or meaningless outputs, never a panic; the runtime
//! refuses non-finite model outputs downstream.

#![allow(unsafe_code)]

/// The instruction set a kernel runs on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Isa {
    /// Plain Rust, the same polynomial: every machine.
    Scalar,
    /// x86_64 with AVX2 and FMA, 8 lanes.
    Avx2Fma,
    /// aarch64 NEON, 4 lanes.
    Neon,
}

impl Isa {
    /// The fastest this machine runs.
    pub fn detect() -> Isa {
        #[cfg(target_arch = "x86_64")]
        {
            if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
                return Isa::Avx2Fma;
            }
        }
        #[cfg(all(target_arch = "aarch64", target_feature = "neon"))]
        {
            return Isa::Neon;
        }
        #[allow(unreachable_code)]
        Isa::Scalar
    }

    /// Every ISA this machine can run (for tests: each is checked).
    pub fn available() -> Vec<Isa> {
        let mut v = vec![Isa::Scalar];
        let best = Isa::detect();
        if best != Isa::Scalar {
            v.push(best);
        }
        v
    }

    /// Its name, as the profile and the kernel report print it.
    pub fn name(self) -> &'static str {
        match self {
            Isa::Scalar => "scalar",
            Isa::Avx2Fma => "avx2+fma",
            Isa::Neon => "neon",
        }
    }
}

const LOG2E: f32 = std::f32::consts::LOG2_E;
#[allow(clippy::excessive_precision)] // Cephes' digits, as published
const LN2_HI: f32 = 0.693_145_75;
#[allow(clippy::excessive_precision)] // Cephes' digits, as published
const LN2_LO: f32 = 1.428_606_8e-6;
#[allow(clippy::excessive_precision)] // Cephes' digits, as published
const P5: f32 = 8.297_653_5e-3;
#[allow(clippy::excessive_precision)] // Cephes' digits, as published
const P4: f32 = 4.191_538_2e-2;
#[allow(clippy::excessive_precision)] // Cephes' digits, as published
const P3: f32 = 1.666_757_5e-1;
#[allow(clippy::excessive_precision)] // Cephes' digits, as published
const P2: f32 = 4.999_889_5e-1;
#[allow(clippy::excessive_precision)] // Cephes' digits, as published
const P1: f32 = 9.999_997e-1;
#[allow(clippy::excessive_precision)] // Cephes' digits, as published
const P0: f32 = 1.000_000_1;
/// Below this, e^x is under f32's smallest normal: clamped there (the
/// result is then ~1e-38, zero for every use here).
const EXP_LO: f32 = -87.0;
/// Above this e^x overflows f32.
const EXP_HI: f32 = 88.0;

/// e^x, the same arithmetic as the SIMD paths.
#[inline(always)]
pub(crate) fn exp_scalar(x: f32) -> f32 {
    let x = x.clamp(EXP_LO, EXP_HI);
    let k = (x * LOG2E).round();
    let r = (-k).mul_add(LN2_LO, (-k).mul_add(LN2_HI, x));
    let mut q = P5;
    q = q.mul_add(r, P4);
    q = q.mul_add(r, P3);
    q = q.mul_add(r, P2);
    q = q.mul_add(r, P1);
    q = q.mul_add(r, P0);
    // k is in [-126, 127] after the clamp: a valid biased exponent.
    let scale = f32::from_bits(((k as i32 + 127) as u32) << 23);
    q * scale
}

/// `isa` if this machine runs it, else scalar: a caller cannot reach the
/// unsafe SIMD paths on a machine without them.
pub(crate) fn runnable(isa: Isa) -> Isa {
    match isa {
        Isa::Scalar => Isa::Scalar,
        _ if isa == Isa::detect() => isa,
        _ => Isa::Scalar,
    }
}

/// Independent chains [`fma_rounds`] keeps in flight: two FMA pipes × a
/// latency of 4 cycles need 8; 12 leaves a margin.
pub const FMA_CHAINS: usize = 12;

/// `rounds` rounds of [`FMA_CHAINS`] independent fused multiply-adds of
/// `isa`'s width (8 lanes for AVX2, 4 for NEON, 1 for scalar): the core's
/// multiply-add throughput, for `statedrive bench --peak` to time. Returns
/// the sum of the chains (so none is optimised away) and the FLOPs done.
pub fn fma_rounds(isa: Isa, rounds: usize) -> (f32, u64) {
    match runnable(isa) {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: `runnable` gave Avx2Fma, so CPUID reports AVX2 and FMA.
        Isa::Avx2Fma => (
            unsafe { x86::fma_rounds(rounds) },
            (rounds * FMA_CHAINS * 8 * 2) as u64,
        ),
        #[cfg(all(target_arch = "aarch64", target_feature = "neon"))]
        // SAFETY: NEON is baseline on this target.
        Isa::Neon => (
            unsafe { neon::fma_rounds(rounds) },
            (rounds * FMA_CHAINS * 4 * 2) as u64,
        ),
        _ => {
            let mut acc = [1.0f32; FMA_CHAINS];
            for _ in 0..rounds {
                for a in &mut acc {
                    *a = std::hint::black_box(*a).mul_add(0.999_999, 1e-7);
                }
            }
            (acc.iter().sum(), (rounds * FMA_CHAINS * 2) as u64)
        }
    }
}

/// `n` dependent fused multiply-adds (one chain, each waiting for the
/// last): their latency, for `statedrive bench --peak` to time and derive
/// the clock from (4 cycles each on the x86 cores of Zen 2 to 4 and
/// Skylake on, and on Cortex-A72's NEON).
pub fn fma_chain(isa: Isa, n: usize) -> f32 {
    match runnable(isa) {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: `runnable` gave Avx2Fma, so CPUID reports AVX2 and FMA.
        Isa::Avx2Fma => unsafe { x86::fma_chain(n) },
        _ => {
            let mut x = 1.0f32;
            for _ in 0..n {
                x = std::hint::black_box(x).mul_add(0.999_999, 1e-7);
            }
            x
        }
    }
}

/// Softmax over each `row_len`-long row of `buf`, in place. A trailing
/// part shorter than a row is left as it is (callers pass whole rows).
pub fn softmax_rows(isa: Isa, buf: &mut [f32], row_len: usize) {
    if row_len == 0 {
        return;
    }
    let rows = buf.chunks_exact_mut(row_len);
    match runnable(isa) {
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2Fma => {
            for row in rows {
                // SAFETY: `runnable` gave Avx2Fma, so CPUID reports AVX2 and FMA.
                unsafe { x86::softmax_row(row) }
            }
        }
        #[cfg(all(target_arch = "aarch64", target_feature = "neon"))]
        Isa::Neon => {
            for row in rows {
                // SAFETY: NEON is baseline on this target.
                unsafe { neon::softmax_row(row) }
            }
        }
        _ => rows.for_each(softmax_row_scalar),
    }
}

/// ELU in place: x for x > 0, alpha·(e^x − 1) otherwise.
pub fn elu(isa: Isa, buf: &mut [f32], alpha: f32) {
    match runnable(isa) {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: `runnable` gave Avx2Fma, so CPUID reports AVX2 and FMA.
        Isa::Avx2Fma => unsafe { x86::elu(buf, alpha) },
        #[cfg(all(target_arch = "aarch64", target_feature = "neon"))]
        // SAFETY: NEON is baseline on this target.
        Isa::Neon => unsafe { neon::elu(buf, alpha) },
        _ => elu_scalar(buf, alpha),
    }
}

#[inline(always)]
pub(crate) fn elu_one(x: f32, alpha: f32) -> f32 {
    if x > 0.0 {
        x
    } else {
        alpha * (exp_scalar(x) - 1.0)
    }
}

fn elu_scalar(buf: &mut [f32], alpha: f32) {
    for x in buf {
        *x = elu_one(*x, alpha);
    }
}

fn softmax_row_scalar(row: &mut [f32]) {
    let max = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let mut sum = 0.0;
    for x in row.iter_mut() {
        *x = exp_scalar(*x - max);
        sum += *x;
    }
    let inv = 1.0 / sum;
    for x in row {
        *x *= inv;
    }
}

#[cfg(target_arch = "x86_64")]
pub(crate) mod x86 {
    use super::*;
    use std::arch::x86_64::*;

    #[inline(always)]
    pub(crate) unsafe fn exp8(x: __m256) -> __m256 {
        unsafe {
            let x = _mm256_min_ps(
                _mm256_max_ps(x, _mm256_set1_ps(EXP_LO)),
                _mm256_set1_ps(EXP_HI),
            );
            let kf = _mm256_round_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(
                _mm256_mul_ps(x, _mm256_set1_ps(LOG2E)),
            );
            let mut r = _mm256_fnmadd_ps(kf, _mm256_set1_ps(LN2_HI), x);
            r = _mm256_fnmadd_ps(kf, _mm256_set1_ps(LN2_LO), r);
            let mut q = _mm256_set1_ps(P5);
            q = _mm256_fmadd_ps(q, r, _mm256_set1_ps(P4));
            q = _mm256_fmadd_ps(q, r, _mm256_set1_ps(P3));
            q = _mm256_fmadd_ps(q, r, _mm256_set1_ps(P2));
            q = _mm256_fmadd_ps(q, r, _mm256_set1_ps(P1));
            q = _mm256_fmadd_ps(q, r, _mm256_set1_ps(P0));
            let k = _mm256_cvtps_epi32(kf);
            let scale = _mm256_castsi256_ps(_mm256_slli_epi32::<23>(_mm256_add_epi32(
                k,
                _mm256_set1_epi32(127),
            )));
            _mm256_mul_ps(q, scale)
        }
    }

    #[inline(always)]
    unsafe fn hsum(v: __m256) -> f32 {
        unsafe {
            let s = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps::<1>(v));
            let s = _mm_add_ps(s, _mm_movehl_ps(s, s));
            let s = _mm_add_ss(s, _mm_shuffle_ps::<0b01>(s, s));
            _mm_cvtss_f32(s)
        }
    }

    #[inline(always)]
    unsafe fn hmax(v: __m256) -> f32 {
        unsafe {
            let s = _mm_max_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps::<1>(v));
            let s = _mm_max_ps(s, _mm_movehl_ps(s, s));
            let s = _mm_max_ss(s, _mm_shuffle_ps::<0b01>(s, s));
            _mm_cvtss_f32(s)
        }
    }

    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn softmax_row(row: &mut [f32]) {
        unsafe {
            let mut vmax = _mm256_set1_ps(f32::NEG_INFINITY);
            let mut chunks = row.chunks_exact(8);
            for c in &mut chunks {
                vmax = _mm256_max_ps(vmax, _mm256_loadu_ps(c.as_ptr()));
            }
            let max = chunks
                .remainder()
                .iter()
                .copied()
                .fold(hmax(vmax), f32::max);
            let vm = _mm256_set1_ps(max);
            let mut vsum = _mm256_setzero_ps();
            let mut chunks = row.chunks_exact_mut(8);
            for c in &mut chunks {
                let e = exp8(_mm256_sub_ps(_mm256_loadu_ps(c.as_ptr()), vm));
                _mm256_storeu_ps(c.as_mut_ptr(), e);
                vsum = _mm256_add_ps(vsum, e);
            }
            let mut sum = hsum(vsum);
            for x in chunks.into_remainder() {
                *x = exp_scalar(*x - max);
                sum += *x;
            }
            let inv = 1.0 / sum;
            let vinv = _mm256_set1_ps(inv);
            let mut chunks = row.chunks_exact_mut(8);
            for c in &mut chunks {
                let v = _mm256_mul_ps(_mm256_loadu_ps(c.as_ptr()), vinv);
                _mm256_storeu_ps(c.as_mut_ptr(), v);
            }
            for x in chunks.into_remainder() {
                *x *= inv;
            }
        }
    }

    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn fma_rounds(rounds: usize) -> f32 {
        let (a, b) = (_mm256_set1_ps(0.999_999), _mm256_set1_ps(1e-7));
        let mut acc = [_mm256_set1_ps(1.0); FMA_CHAINS];
        for _ in 0..rounds {
            for x in &mut acc {
                *x = _mm256_fmadd_ps(*x, a, b);
            }
        }
        let mut lanes = [0.0f32; 8];
        let mut sum = _mm256_setzero_ps();
        for x in acc {
            sum = _mm256_add_ps(sum, x);
        }
        // SAFETY: `lanes` holds 8 floats.
        unsafe { _mm256_storeu_ps(lanes.as_mut_ptr(), sum) };
        lanes.iter().sum()
    }

    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn fma_chain(n: usize) -> f32 {
        let (a, b) = (_mm256_set1_ps(0.999_999), _mm256_set1_ps(1e-7));
        let mut x = _mm256_set1_ps(1.0);
        for _ in 0..n {
            x = _mm256_fmadd_ps(x, a, b);
        }
        _mm256_cvtss_f32(x)
    }

    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn elu(buf: &mut [f32], alpha: f32) {
        unsafe {
            let va = _mm256_set1_ps(alpha);
            let zero = _mm256_setzero_ps();
            let one = _mm256_set1_ps(1.0);
            let mut chunks = buf.chunks_exact_mut(8);
            for c in &mut chunks {
                let x = _mm256_loadu_ps(c.as_ptr());
                let neg = _mm256_mul_ps(va, _mm256_sub_ps(exp8(_mm256_min_ps(x, zero)), one));
                let pos = _mm256_cmp_ps::<_CMP_GT_OQ>(x, zero);
                _mm256_storeu_ps(c.as_mut_ptr(), _mm256_blendv_ps(neg, x, pos));
            }
            for x in chunks.into_remainder() {
                *x = elu_one(*x, alpha);
            }
        }
    }
}

#[cfg(all(target_arch = "aarch64", target_feature = "neon"))]
pub(crate) mod neon {
    use super::*;
    use std::arch::aarch64::*;

    #[inline(always)]
    pub(crate) unsafe fn exp4(x: float32x4_t) -> float32x4_t {
        unsafe {
            let x = vminq_f32(vmaxq_f32(x, vdupq_n_f32(EXP_LO)), vdupq_n_f32(EXP_HI));
            let kf = vrndnq_f32(vmulq_f32(x, vdupq_n_f32(LOG2E)));
            // vfmsq(a, b, c) = a - b*c
            let mut r = vfmsq_f32(x, kf, vdupq_n_f32(LN2_HI));
            r = vfmsq_f32(r, kf, vdupq_n_f32(LN2_LO));
            let mut q = vdupq_n_f32(P5);
            q = vfmaq_f32(vdupq_n_f32(P4), q, r);
            q = vfmaq_f32(vdupq_n_f32(P3), q, r);
            q = vfmaq_f32(vdupq_n_f32(P2), q, r);
            q = vfmaq_f32(vdupq_n_f32(P1), q, r);
            q = vfmaq_f32(vdupq_n_f32(P0), q, r);
            let k = vcvtq_s32_f32(kf);
            let scale = vreinterpretq_f32_s32(vshlq_n_s32::<23>(vaddq_s32(k, vdupq_n_s32(127))));
            vmulq_f32(q, scale)
        }
    }

    pub(super) unsafe fn softmax_row(row: &mut [f32]) {
        unsafe {
            let mut vmax = vdupq_n_f32(f32::NEG_INFINITY);
            let mut chunks = row.chunks_exact(4);
            for c in &mut chunks {
                vmax = vmaxq_f32(vmax, vld1q_f32(c.as_ptr()));
            }
            let max = chunks
                .remainder()
                .iter()
                .copied()
                .fold(vmaxvq_f32(vmax), f32::max);
            let vm = vdupq_n_f32(max);
            let mut vsum = vdupq_n_f32(0.0);
            let mut chunks = row.chunks_exact_mut(4);
            for c in &mut chunks {
                let e = exp4(vsubq_f32(vld1q_f32(c.as_ptr()), vm));
                vst1q_f32(c.as_mut_ptr(), e);
                vsum = vaddq_f32(vsum, e);
            }
            let mut sum = vaddvq_f32(vsum);
            for x in chunks.into_remainder() {
                *x = exp_scalar(*x - max);
                sum += *x;
            }
            let inv = 1.0 / sum;
            let mut chunks = row.chunks_exact_mut(4);
            for c in &mut chunks {
                vst1q_f32(c.as_mut_ptr(), vmulq_n_f32(vld1q_f32(c.as_ptr()), inv));
            }
            for x in chunks.into_remainder() {
                *x *= inv;
            }
        }
    }

    pub(super) unsafe fn fma_rounds(rounds: usize) -> f32 {
        unsafe {
            let (a, b) = (vdupq_n_f32(0.999_999), vdupq_n_f32(1e-7));
            let mut acc = [vdupq_n_f32(1.0); FMA_CHAINS];
            for _ in 0..rounds {
                for x in &mut acc {
                    *x = vfmaq_f32(b, *x, a);
                }
            }
            acc.iter().map(|x| vaddvq_f32(*x)).sum()
        }
    }

    pub(super) unsafe fn elu(buf: &mut [f32], alpha: f32) {
        unsafe {
            let va = vdupq_n_f32(alpha);
            let zero = vdupq_n_f32(0.0);
            let one = vdupq_n_f32(1.0);
            let mut chunks = buf.chunks_exact_mut(4);
            for c in &mut chunks {
                let x = vld1q_f32(c.as_ptr());
                let neg = vmulq_f32(va, vsubq_f32(exp4(vminq_f32(x, zero)), one));
                let pos = vcgtq_f32(x, zero);
                vst1q_f32(c.as_mut_ptr(), vbslq_f32(pos, x, neg));
            }
            for x in chunks.into_remainder() {
                *x = elu_one(*x, alpha);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn softmax_ref(row: &[f32]) -> Vec<f32> {
        let max = row.iter().copied().fold(f32::NEG_INFINITY, f32::max) as f64;
        let e: Vec<f64> = row.iter().map(|&x| (x as f64 - max).exp()).collect();
        let s: f64 = e.iter().sum();
        e.iter().map(|v| (v / s) as f32).collect()
    }

    fn elu_ref(x: f32, alpha: f32) -> f32 {
        if x > 0.0 {
            x
        } else {
            (alpha as f64 * ((x as f64).exp_m1())) as f32
        }
    }

    #[test]
    fn exp_is_within_a_few_ulp_over_its_range() {
        let mut worst = 0.0f64;
        let mut x = -87.0f32;
        while x < 88.0 {
            let got = exp_scalar(x) as f64;
            let want = (x as f64).exp();
            worst = worst.max(((got - want) / want).abs());
            x += 0.001_37;
        }
        assert!(worst < 4e-7, "worst relative error {worst}");
        assert!((exp_scalar(0.0) - 1.0).abs() <= 2e-7);
        assert!(exp_scalar(-1000.0) < 1e-37);
        assert!(exp_scalar(1000.0).is_finite());
    }

    #[test]
    fn odd_lengths_on_every_isa() {
        for isa in Isa::available() {
            for len in [
                1usize, 2, 3, 4, 5, 7, 8, 9, 15, 16, 17, 31, 33, 73, 100, 257,
            ] {
                let data: Vec<f32> = (0..3 * len)
                    .map(|i| ((i * 7919 % 113) as f32 - 56.0) * 0.37)
                    .collect();
                let mut sm = data.clone();
                softmax_rows(isa, &mut sm, len);
                for (got, row) in sm.chunks(len).zip(data.chunks(len)) {
                    let want = softmax_ref(row);
                    let sum: f32 = got.iter().sum();
                    assert!((sum - 1.0).abs() < 1e-5, "{isa:?} len {len}: sum {sum}");
                    for (g, w) in got.iter().zip(&want) {
                        assert!(
                            (g - w).abs() <= 1e-6 + 1e-5 * w,
                            "{isa:?} len {len}: {g} vs {w}"
                        );
                    }
                }
                let mut e = data.clone();
                elu(isa, &mut e, 1.0);
                for (g, &x) in e.iter().zip(&data) {
                    let w = elu_ref(x, 1.0);
                    assert!(
                        (g - w).abs() <= 1e-6 + 1e-6 * w.abs(),
                        "{isa:?} elu({x}): {g} vs {w}"
                    );
                }
            }
        }
    }

    #[test]
    fn a_partial_row_is_left_alone_and_zero_rows_do_nothing() {
        let mut v = vec![1.0f32, 2.0, 3.0, 4.0, 5.0];
        softmax_rows(Isa::detect(), &mut v, 2);
        assert_eq!(v[4], 5.0);
        softmax_rows(Isa::detect(), &mut v, 0);
        let mut empty: Vec<f32> = Vec::new();
        softmax_rows(Isa::detect(), &mut empty, 73);
        elu(Isa::detect(), &mut empty, 1.0);
    }

    #[test]
    fn non_finite_inputs_do_not_panic() {
        for isa in Isa::available() {
            let mut v = vec![
                f32::NAN,
                f32::INFINITY,
                f32::NEG_INFINITY,
                1.0,
                0.0,
                -3.0,
                2.0,
                9.0,
                1.0,
            ];
            softmax_rows(isa, &mut v.clone(), 9);
            softmax_rows(isa, &mut v.clone(), 3);
            elu(isa, &mut v, 0.5);
            assert_eq!(v[2], -0.5);
            assert_eq!(v[1], f32::INFINITY);
        }
    }

    proptest! {
        #[test]
        fn simd_equals_scalar_and_reference(
            row in proptest::collection::vec(-30.0f32..30.0, 1..200),
            alpha in 0.1f32..3.0,
        ) {
            let len = row.len();
            for isa in Isa::available() {
                let mut sm = row.clone();
                softmax_rows(isa, &mut sm, len);
                let want = softmax_ref(&row);
                for (g, w) in sm.iter().zip(&want) {
                    prop_assert!((g - w).abs() <= 1e-6 + 2e-6 * w, "{:?}: {} vs {}", isa, g, w);
                }
                let mut e = row.clone();
                elu(isa, &mut e, alpha);
                for (g, &x) in e.iter().zip(&row) {
                    let w = elu_ref(x, alpha);
                    prop_assert!((g - w).abs() <= 1e-6 + 1e-6 * w.abs(), "{:?} elu({}): {} vs {}", isa, x, g, w);
                }
            }
        }
    }
}
