//! Vectorisable arithmetic: loops written so that LLVM vectorises them (no libm calls,
//! reductions over independent lanes), run under [`simd`], which compiles them for AVX-512 or
//! AVX2 when the CPU has it (pulp's run-time dispatch); `exp`, lane reductions, softmax rows;
//! the instruction set in use ([`isa`]).

//
// The loops below are written so that LLVM can vectorise them (no libm calls, reductions
// over independent lanes) and run under `simd`, which compiles them for AVX-512 or AVX2
// when the CPU has it (pulp's run-time dispatch).

/// Runs `f` with the best instruction set the CPU offers enabled for code inlined into it.
/// Pass the closure as `#[inline(always)] || …`: a closure that is not inlined into pulp's
/// dispatch is compiled for the baseline target (SSE2) whatever the CPU has.
#[inline(always)]
pub(super) fn simd<R>(f: impl FnOnce() -> R) -> R {
    pulp::Arch::new().dispatch(f)
}

/// The instruction set the GEMM microkernels (and with them [`simd`]'s widest path) run on
/// this CPU in this build: `avx512` where the CPU has AVX-512F and the `avx512` feature is
/// on, `avx2+fma` where it has FMA (gemm's test for its AVX2 kernels), `baseline` otherwise.
/// The two add in different orders, so training follows a different trajectory on each
/// (bit-identity holds per ISA only); tests and benchmarks print it beside their figures.
pub fn isa() -> &'static str {
    #[cfg(target_arch = "x86_64")]
    {
        if cfg!(feature = "avx512") && std::arch::is_x86_feature_detected!("avx512f") {
            return "avx512";
        }
        if std::arch::is_x86_feature_detected!("fma") {
            return "avx2+fma";
        }
    }
    #[cfg(target_arch = "aarch64")]
    {
        return "neon";
    }
    #[allow(unreachable_code)]
    "baseline"
}

pub(super) const LANES: usize = 16;

/// `eˣ` to about one ulp (Cody–Waite reduction by ln 2, degree-7 Taylor polynomial on
/// |r| ≤ ln2/2, scaling by 2ⁿ through the exponent bits); flushes below e⁻⁸⁷ to about 1e-38.
/// The reduction and the polynomial are fused multiply-adds: one instruction each inside
/// [`simd`] on a CPU with FMA (x86-64 since 2013, AArch64), where the attention's softmax
/// ran about 20 % faster than with separate multiplies and adds; a library call each
/// elsewhere (exact, but slow), so call it inside.
#[inline(always)]
pub fn exp(x: f32) -> f32 {
    const LN2_HI: f32 = 0.693_145_75;
    const LN2_LO: f32 = 1.428_606_8e-6;
    let x = x.clamp(-87.0, 88.0);
    // Round to nearest through the 1.5·2²³ trick (vectorises, unlike `round`): t's low
    // mantissa bits then hold n in two's complement.
    let t = x * std::f32::consts::LOG2_E + 12_582_912.0;
    let n = t - 12_582_912.0;
    let r = (-n).mul_add(LN2_LO, (-n).mul_add(LN2_HI, x));
    let mut p = r.mul_add(1.0 / 5040.0, 1.0 / 720.0);
    p = p.mul_add(r, 1.0 / 120.0);
    p = p.mul_add(r, 1.0 / 24.0);
    p = p.mul_add(r, 1.0 / 6.0);
    p = p.mul_add(r, 0.5);
    p = p.mul_add(r, 1.0);
    let p = p.mul_add(r, 1.0);
    // 2ⁿ from those bits (a float-to-int `as` saturates and checks for NaN per lane, which
    // kept this loop scalar).
    p * f32::from_bits(t.to_bits().wrapping_sub(0x4B40_0000).wrapping_add(127) << 23)
}

#[inline(always)]
pub(super) fn lane_max(xs: &[f32]) -> f32 {
    let mut m = [f32::NEG_INFINITY; LANES];
    let chunks = xs.chunks_exact(LANES);
    let tail = chunks.remainder();
    for c in chunks {
        for k in 0..LANES {
            m[k] = if c[k] > m[k] { c[k] } else { m[k] };
        }
    }
    let mut best = tail.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    for v in m {
        best = best.max(v);
    }
    best
}

#[inline(always)]
pub(super) fn lane_dot(a: &[f32], b: &[f32]) -> f32 {
    let mut s = [0f32; LANES];
    let (ca, cb) = (a.chunks_exact(LANES), b.chunks_exact(LANES));
    let tail: f32 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(x, y)| x * y)
        .sum();
    for (x, y) in ca.zip(cb) {
        for k in 0..LANES {
            s[k] += x[k] * y[k];
        }
    }
    s.iter().sum::<f32>() + tail
}

#[inline(always)]
pub(super) fn lane_sum(a: &[f32]) -> f32 {
    let mut s = [0f32; LANES];
    let c = a.chunks_exact(LANES);
    let tail: f32 = c.remainder().iter().sum();
    for x in c {
        for k in 0..LANES {
            s[k] += x[k];
        }
    }
    s.iter().sum::<f32>() + tail
}

/// Softmax of each `len`-wide row of `s`, in place.
#[inline(always)]
pub(super) fn softmax_rows(s: &mut [f32], len: usize) {
    for row in s.chunks_mut(len) {
        softmax_row(row);
    }
}

/// Softmax of `row` in place; returns the row's maximum and the sum of `exp(x − max)` (so
/// its log-sum-exp is `max + ln sum`).
#[inline(always)]
pub(super) fn softmax_row(row: &mut [f32]) -> (f32, f32) {
    let max = lane_max(row);
    // The exponentials and their sum in one pass, summed as `lane_sum` sums.
    let mut sum = [0f32; LANES];
    let mut chunks = row.chunks_exact_mut(LANES);
    for c in &mut chunks {
        for k in 0..LANES {
            c[k] = exp(c[k] - max);
            sum[k] += c[k];
        }
    }
    let mut tail = 0f32;
    for v in chunks.into_remainder() {
        *v = exp(*v - max);
        tail += *v;
    }
    let sum = sum.iter().sum::<f32>() + tail;
    let inv = 1.0 / sum;
    for v in row.iter_mut() {
        *v *= inv;
    }
    (max, sum)
}
