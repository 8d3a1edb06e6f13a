//! Fused CPU kernels with hand-written backward passes: the linear layer (bias and ReLU
//! around the GEMM), LayerNorm, dropout, the attention core, a whole Transformer encoder
//! layer, the assembly of a Transformer's token sequences, an LSTM layer (input projection
//! and recurrence), and Adam's update in place.
//!
//! Why: candle runs every elementwise op, broadcast and reduction as its own single-threaded
//! pass with a fresh output tensor, and its backward adds up the gradients of a tensor used
//! twice in yet more passes. A Transformer step was two thirds such passes and one third GEMM.
//! Each op here reads its inputs once, works on row blocks in parallel (rayon, the pool candle
//! uses), calls the GEMM of the `gemm` crate (the one candle uses) on strided views instead
//! of copying heads or time steps out, and keeps for backward only what backward needs (the
//! encoder layer 8 h floats per token and, in training, the attention softmax; the LSTM its
//! gates and cells). The composite forms stay in `nn.rs` and `lstm.rs` for
//! other devices; `tests/kernels.rs` checks every op against candle primitives, output and
//! gradients.
//!
//! Dropout masks come from a counter-based hash of (seed, element index) so that backward
//! regenerates them instead of storing them, and so that any chunking gives the same mask.
#![allow(unsafe_code)]

use candle_core::{
    CpuStorage, CustomOp1, CustomOp2, CustomOp3, Layout, Result, Shape, Storage, Tensor,
};
use rayon::prelude::*;
use std::ops::Range;

// ---------------------------------------------------------------------------------------
// GEMM

/// A row-major-or-strided matrix view: `rows × cols`, element `(r, c)` at `off + r·rs + c·cs`.
#[derive(Clone, Copy)]
pub(super) struct View {
    pub off: usize,
    pub rows: usize,
    pub cols: usize,
    pub rs: usize,
    pub cs: usize,
}

impl View {
    pub fn dense(off: usize, rows: usize, cols: usize, rs: usize) -> View {
        View {
            off,
            rows,
            cols,
            rs,
            cs: 1,
        }
    }
    pub fn t(self) -> View {
        View {
            off: self.off,
            rows: self.cols,
            cols: self.rows,
            rs: self.cs,
            cs: self.rs,
        }
    }
    /// One past the last element the view touches (0 for an empty view).
    fn end(&self) -> usize {
        if self.rows == 0 || self.cols == 0 {
            return self.off;
        }
        self.off + (self.rows - 1) * self.rs + (self.cols - 1) * self.cs + 1
    }
}

/// Floating-point operations issued by the kernels' GEMMs since the process started (one
/// relaxed atomic add per call), for the benchmark's FLOP rate.
static GEMM_FLOPS: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);

/// See [`GEMM_FLOPS`].
pub fn gemm_flops() -> u64 {
    GEMM_FLOPS.load(std::sync::atomic::Ordering::Relaxed)
}

/// Multiply-adds from which a GEMM is worth sharing between threads (by gemm's own split or
/// in row blocks); smaller ones run on the calling thread.
const PARALLEL_MACS: usize = 1 << 21;

/// Threads for one GEMM: the pool's size for large products, one for small ones (and always
/// one inside an already parallel loop).
pub(super) fn threads_for(m: usize, n: usize, k: usize) -> gemm::Parallelism {
    let t = candle_core::utils::get_num_threads();
    if t > 1 && m * n * k >= PARALLEL_MACS {
        gemm::Parallelism::Rayon(t)
    } else {
        gemm::Parallelism::None
    }
}

/// `c = [c +] beta · a · b`, bounds-checked against the slices so that the unsafe call
/// below only ever touches memory inside them.
#[allow(clippy::too_many_arguments)]
pub(super) fn gemm(
    c: &mut [f32],
    cv: View,
    accumulate: bool,
    a: &[f32],
    av: View,
    b: &[f32],
    bv: View,
    beta: f32,
    par: gemm::Parallelism,
) {
    // SAFETY: `c` is a borrowed, initialised slice of `c.len()` floats, aliasing neither
    // `a` nor `b`.
    unsafe {
        gemm_at(
            c.as_mut_ptr(),
            c.len(),
            cv,
            accumulate,
            a,
            av,
            b,
            bv,
            beta,
            par,
        )
    }
}

/// A new dense `[rows, cols]` buffer `beta · a · b`, written by the GEMM without being
/// zero-filled first (a fresh output zeroed and then overwritten was written twice).
pub(super) fn gemm_new(
    (rows, cols): (usize, usize),
    a: &[f32],
    av: View,
    b: &[f32],
    bv: View,
    beta: f32,
    par: gemm::Parallelism,
) -> Vec<f32> {
    let n = rows * cols;
    let mut c = Vec::<f32>::with_capacity(n);
    let cv = View::dense(0, rows, cols, cols);
    gemm_uninit(
        &mut c.spare_capacity_mut()[..n],
        cv,
        a,
        av,
        b,
        bv,
        beta,
        par,
    );
    // SAFETY: a dense view of `rows · cols` covers each of the `n` elements, all of which
    // `gemm_uninit` wrote.
    unsafe { c.set_len(n) };
    c
}

/// `c = beta · a · b` into possibly uninitialised memory: writes every element of the view
/// `cv` of `c` and reads none, so a caller whose views tile `c` may then treat it as
/// initialised.
#[allow(clippy::too_many_arguments)]
pub(super) fn gemm_uninit(
    c: &mut [std::mem::MaybeUninit<f32>],
    cv: View,
    a: &[f32],
    av: View,
    b: &[f32],
    bv: View,
    beta: f32,
    par: gemm::Parallelism,
) {
    // SAFETY: `c` is borrowed mutably (valid for writes, aliasing neither `a` nor `b`);
    // without `accumulate` nothing is read from it.
    unsafe {
        gemm_at(
            c.as_mut_ptr().cast(),
            c.len(),
            cv,
            false,
            a,
            av,
            b,
            bv,
            beta,
            par,
        )
    }
}

/// The checked GEMM behind [`gemm`], [`gemm_new`] and [`gemm_uninit`]. Without
/// `accumulate` every element of the view is written and none is read (`gemm`'s
/// `read_dst = false`; zeros for depth 0).
///
/// # Safety
/// `c` must be valid for writes of `c_len` floats (and, with `accumulate`, for reads of
/// initialised ones) and must not overlap `a` or `b`.
#[allow(clippy::too_many_arguments)]
unsafe fn gemm_at(
    c: *mut f32,
    c_len: usize,
    cv: View,
    accumulate: bool,
    a: &[f32],
    av: View,
    b: &[f32],
    bv: View,
    beta: f32,
    par: gemm::Parallelism,
) {
    assert!(
        av.rows == cv.rows && bv.cols == cv.cols && av.cols == bv.rows,
        "gemm shapes"
    );
    assert!(
        cv.end() <= c_len && av.end() <= a.len() && bv.end() <= b.len(),
        "gemm bounds"
    );
    // No two output elements may share memory: the GEMM writes them from several threads.
    assert!(
        cv.rows <= 1
            || cv.cols <= 1
            || (cv.cs >= 1 && cv.rs >= cv.cols * cv.cs)
            || (cv.rs >= 1 && cv.cs >= cv.rows * cv.rs),
        "gemm output view overlaps itself"
    );
    if cv.rows == 0 || cv.cols == 0 {
        return;
    }
    GEMM_FLOPS.fetch_add(
        2 * (cv.rows * cv.cols * av.cols) as u64,
        std::sync::atomic::Ordering::Relaxed,
    );
    if av.cols == 0 {
        if !accumulate {
            for r in 0..cv.rows {
                for k in 0..cv.cols {
                    // SAFETY: inside the view, which `end()` bounds by `c_len`.
                    unsafe { c.add(cv.off + r * cv.rs + k * cv.cs).write(0.0) };
                }
            }
        }
        return;
    }
    if let Some(block) = row_block(cv.rows, cv.cols, av.cols) {
        let c = SendPtr(c);
        let one = |r0: usize| {
            let rows = block.min(cv.rows - r0);
            let cb = View {
                off: cv.off + r0 * cv.rs,
                rows,
                ..cv
            };
            let ab = View {
                off: av.off + r0 * av.rs,
                rows,
                ..av
            };
            let c = c.get();
            // SAFETY: the blocks are disjoint sets of the view's rows (no two elements of
            // the view share memory, asserted above), each inside the checked view, so each
            // call stays within what the caller made valid and no two calls write the same
            // element.
            unsafe {
                gemm_one(
                    c,
                    cb,
                    accumulate,
                    a,
                    ab,
                    b,
                    bv,
                    beta,
                    gemm::Parallelism::None,
                )
            };
        };
        match par {
            gemm::Parallelism::None => (0..cv.rows).step_by(block).for_each(one),
            _ => (0..cv.rows).into_par_iter().step_by(block).for_each(one),
        }
        return;
    }
    // SAFETY: the checks above, passed on.
    unsafe { gemm_one(c, cv, accumulate, a, av, b, bv, beta, par) }
}

/// Rows per block when a GEMM's output is split into row blocks, each one single-threaded
/// GEMM, the blocks shared out by the pool; `None` keeps it whole for gemm to split between
/// the threads itself (small products, and fewer than 1,024 rows: the weight gradients,
/// `[h, B·len] · [B·len, h]`, ran as fast or faster that way). The blocks come in an even
/// number of at most about 512 rows, so that two threads get equal shares. On the models'
/// token-wise products (`[B·len, h] · [h, 3h]` and the like, 2 cores; `cargo run --release
/// -p groundlab-worker --example gemm_row_blocks`, BENCHMARKS.md, seventh round) blocks ran
/// 6–49 % faster than gemm's own split, which shares each of its blocks out between the
/// threads and synchronises them for every one. A function of the shape alone, never of
/// the thread count, so that each element is summed the same way on any pool.
fn row_block(rows: usize, cols: usize, depth: usize) -> Option<usize> {
    if !ROW_BLOCKS.load(std::sync::atomic::Ordering::Relaxed)
        || rows * cols * depth < PARALLEL_MACS
        || rows < 1024
    {
        return None;
    }
    let blocks = 2 * rows.div_ceil(2 * 512);
    Some(rows.div_ceil(blocks).next_multiple_of(16))
}

/// Whether [`row_block`] splits (on unless a benchmark turned it off).
static ROW_BLOCKS: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(true);

/// Turns the row-blocked GEMMs off and on again, for the benchmark to compare both in one
/// process, step by step (this VM's speed drifts by more than the difference between
/// separate runs). Both give the same numbers on any thread count, not the same as each
/// other: only float rounding differs.
pub fn set_row_blocks(on: bool) {
    ROW_BLOCKS.store(on, std::sync::atomic::Ordering::Relaxed);
}

/// A raw output pointer the row blocks share (each writes its own rows).
#[derive(Clone, Copy)]
struct SendPtr(*mut f32);
// SAFETY: only ever used for disjoint writes, one block of rows per task.
unsafe impl Send for SendPtr {}
// SAFETY: as above.
unsafe impl Sync for SendPtr {}

impl SendPtr {
    /// The pointer (a method, so that a closure captures the whole `Sync` wrapper).
    fn get(self) -> *mut f32 {
        self.0
    }
}

/// One call of gemm on checked views.
///
/// # Safety
/// As for [`gemm_at`], with the views already checked against the slices.
#[allow(clippy::too_many_arguments)]
unsafe fn gemm_one(
    c: *mut f32,
    cv: View,
    accumulate: bool,
    a: &[f32],
    av: View,
    b: &[f32],
    bv: View,
    beta: f32,
    par: gemm::Parallelism,
) {
    // SAFETY: every index the GEMM forms is `off + r·rs + k·cs` with r, k inside the view's
    // shape, and `end()` (checked by the caller) bounds the largest of them by each slice's
    // length; the caller guarantees `c` aliases neither `a` nor `b`.
    unsafe {
        gemm::gemm(
            cv.rows,
            cv.cols,
            av.cols,
            c.add(cv.off),
            cv.cs as isize,
            cv.rs as isize,
            accumulate,
            a.as_ptr().add(av.off),
            av.cs as isize,
            av.rs as isize,
            b.as_ptr().add(bv.off),
            bv.cs as isize,
            bv.rs as isize,
            1.0,
            beta,
            false,
            false,
            false,
            par,
        );
    }
}

// ---------------------------------------------------------------------------------------
// Buffers

/// Elements below which a buffer is filled on the calling thread.
const PAR_FILL: usize = 1 << 16;

/// A new buffer of `n` floats whose `chunk`-sized pieces `fill(piece, offset)` initialises
/// in parallel, and what each call returned, in chunk order.
///
/// # Safety
/// `fill` must write every element of the piece it is given.
unsafe fn par_written<R: Send>(
    n: usize,
    chunk: usize,
    fill: impl Fn(&mut [std::mem::MaybeUninit<f32>], usize) -> R + Sync,
) -> (Vec<f32>, Vec<R>) {
    let mut v = Vec::with_capacity(n);
    let out = v.spare_capacity_mut()[..n]
        .par_chunks_mut(chunk.max(1))
        .enumerate()
        .map(|(c, s)| fill(s, c * chunk))
        .collect();
    // SAFETY: the first n elements were each written by `fill` above (the caller's promise).
    unsafe { v.set_len(n) };
    (v, out)
}

/// A new buffer of `n` floats in rows of `width`, written by `fill(rows, first row)` for
/// blocks of whole rows, by the pool (row kernels whose output was zeroed first wrote it
/// twice); with what each call returned, in row order.
///
/// # Safety
/// `fill` must write every element of the rows it is given.
pub(super) unsafe fn rows_written<R: Send>(
    n: usize,
    width: usize,
    fill: impl Fn(&mut [std::mem::MaybeUninit<f32>], usize) -> R + Sync,
) -> (Vec<f32>, Vec<R>) {
    assert!(
        width > 0 && n.is_multiple_of(width),
        "rows_written: {n} floats in rows of {width}"
    );
    let block = rows_per_task(width) * width;
    // SAFETY: the caller's promise, passed on.
    unsafe { par_written(n, block, |s, o| fill(s, o / width)) }
}

/// A zeroed buffer of `n` floats, filled by the pool when it is large: zeroing a fresh
/// output on the calling thread, between two parallel kernels, left the other core idle.
pub(super) fn zeroed(n: usize) -> Vec<f32> {
    if n < PAR_FILL {
        return vec![0f32; n];
    }
    // SAFETY: writes exactly the chunk's elements (all-zero bytes are 0.0).
    unsafe {
        par_written(n, PAR_FILL, |s, _| {
            std::ptr::write_bytes(s.as_mut_ptr(), 0, s.len())
        })
    }
    .0
}

/// A copy of `x`, made by the pool when it is large (as [`zeroed`]).
pub(super) fn copied(x: &[f32]) -> Vec<f32> {
    if x.len() < PAR_FILL {
        return x.to_vec();
    }
    // SAFETY: `src` and the chunk have the same length and do not overlap (the chunk is
    // fresh memory); this writes every element of the chunk.
    unsafe {
        par_written(x.len(), PAR_FILL, |s, o| {
            let src = &x[o..o + s.len()];
            std::ptr::copy_nonoverlapping(src.as_ptr(), s.as_mut_ptr().cast(), s.len())
        })
    }
    .0
}

// ---------------------------------------------------------------------------------------
// Access to tensor data

pub(super) fn cpu_f32<'a>(storage: &'a CpuStorage, layout: &Layout, op: &str) -> Result<&'a [f32]> {
    let CpuStorage::F32(data) = storage else {
        candle_core::bail!("{op}: f32 only");
    };
    let (start, end) = layout
        .contiguous_offsets()
        .ok_or_else(|| candle_core::Error::Msg(format!("{op}: contiguous input only")))?;
    Ok(&data[start..end])
}

/// Runs `f` on the contiguous f32 data of a CPU tensor.
pub(super) fn with_data<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> R) -> Result<R> {
    let t = t.contiguous()?;
    let (storage, layout) = t.storage_and_layout();
    let Storage::Cpu(cpu) = &*storage else {
        candle_core::bail!("fused kernels run on the CPU only");
    };
    Ok(f(cpu_f32(cpu, layout, "kernel")?))
}

pub(super) fn tensor(v: Vec<f32>, like: &Tensor) -> Result<Tensor> {
    Tensor::from_vec(v, like.shape(), like.device())
}

/// Whether the fused kernels apply: f32 on the CPU.
pub fn applies(t: &Tensor) -> bool {
    t.device().is_cpu() && t.dtype() == candle_core::DType::F32
}

/// Rows handed to one rayon task by the row-wise kernels.
pub(super) fn rows_per_task(width: usize) -> usize {
    (16384 / width.max(1)).max(1)
}

// ---------------------------------------------------------------------------------------
// Vectorisable arithmetic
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

// ---------------------------------------------------------------------------------------
// Dropout masks

/// The keep-or-drop decision of element `i` under dropout seed `seed`: murmur3's 32-bit
/// finaliser of the index mixed with the seed (two 32-bit multiplies, which vectorise, where
/// a 64-bit mix costs six times as much per element in the attention's score loops).
#[inline(always)]
pub fn keep(seed: u64, i: u64, threshold: u32) -> bool {
    hash(i as u32, salt(seed, i >> 32), (seed >> 32) as u32) <= threshold
}

/// The part of the hash fixed by the seed and the index's high word.
#[inline(always)]
fn salt(seed: u64, hi: u64) -> u32 {
    (seed as u32) ^ (hi as u32).wrapping_mul(0x27D4_EB2D)
}

/// The hash of an index's low word `lo` (see [`keep`]): 32-bit lanes only.
#[inline(always)]
fn hash(lo: u32, salt: u32, add: u32) -> u32 {
    let mut z = (lo.wrapping_mul(0x9E37_79B9) ^ salt).wrapping_add(add);
    z = (z ^ (z >> 16)).wrapping_mul(0x85EB_CA6B);
    z = (z ^ (z >> 13)).wrapping_mul(0xC2B2_AE35);
    z ^ (z >> 16)
}

/// A dropout draw: the seed and the drop probability.
#[derive(Clone, Copy, Debug)]
pub struct Mask {
    pub seed: u64,
    pub p: f64,
}

impl Mask {
    #[inline(always)]
    pub(super) fn threshold(&self) -> u32 {
        (((1.0 - self.p) * 4294967296.0) as u64)
            .saturating_sub(1)
            .min(u32::MAX as u64) as u32
    }
    #[inline(always)]
    pub(super) fn scale(&self) -> f32 {
        (1.0 / (1.0 - self.p)) as f32
    }
    /// The scaled mask value of element `i` (0 or 1/(1−p)).
    #[inline(always)]
    pub(super) fn at(&self, i: u64, thr: u32, scale: f32) -> f32 {
        if keep(self.seed, i, thr) {
            scale
        } else {
            0.0
        }
    }
    /// The scaled mask over `n` elements, for tests.
    pub fn values(&self, n: usize) -> Vec<f32> {
        let (thr, s) = (self.threshold(), self.scale());
        (0..n as u64).map(|i| self.at(i, thr, s)).collect()
    }
    /// Calls `f(range, run)` over `0..n` for the elements with mask indices `base..base + n`,
    /// in runs whose indices share their high 32 bits (one run unless the indices cross a
    /// multiple of 2³²). Within a run the hash needs only 32-bit lanes: the loops over a
    /// run vectorise eight wide, where 64-bit indices made them four wide with shuffles.
    #[inline(always)]
    pub(super) fn runs(&self, base: u64, n: usize, mut f: impl FnMut(Range<usize>, MaskRun)) {
        let (thr, scale) = (self.threshold(), self.scale());
        let mut k = 0;
        while k < n {
            let i = base + k as u64;
            let len = ((1u64 << 32) - (i & 0xFFFF_FFFF)).min((n - k) as u64) as usize;
            let run = MaskRun {
                lo: i as u32,
                salt: salt(self.seed, i >> 32),
                add: (self.seed >> 32) as u32,
                thr,
                scale,
            };
            f(k..k + len, run);
            k += len;
        }
    }
}

/// Consecutive mask indices with the same high word (see `Mask::runs`).
#[derive(Clone, Copy)]
pub(super) struct MaskRun {
    lo: u32,
    salt: u32,
    add: u32,
    thr: u32,
    scale: f32,
}

impl MaskRun {
    /// The scaled mask value of the run's element `k` (as `Mask::at` of its index; the low
    /// word cannot wrap inside a run).
    #[inline(always)]
    pub(super) fn at(&self, k: usize) -> f32 {
        if hash(self.lo + k as u32, self.salt, self.add) <= self.thr {
            self.scale
        } else {
            0.0
        }
    }
}

struct Dropout(Mask);

impl CustomOp1 for Dropout {
    fn name(&self) -> &'static str {
        "groundlab-dropout"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = cpu_f32(s, l, self.name())?;
        Ok((CpuStorage::F32(masked(x, self.0)), l.shape().clone()))
    }

    fn bwd(&self, _arg: &Tensor, _res: &Tensor, g: &Tensor) -> Result<Option<Tensor>> {
        let d = with_data(g, |g| masked(g, self.0))?;
        Ok(Some(tensor(d, g)?))
    }
}

/// `x ⊙ mask`, in place (element indices from 0, whatever the chunking).
pub(super) fn mask_in_place(x: &mut [f32], m: Mask) {
    const CHUNK: usize = 16384;
    x.par_chunks_mut(CHUNK)
        .enumerate()
        .for_each(|(c, x)| mask_from(x, m, (c * CHUNK) as u64));
}

/// `x ⊙ mask` in place on one thread, for a slice whose element k has mask index `base + k`.
pub(super) fn mask_from(x: &mut [f32], m: Mask, base: u64) {
    simd(
        #[inline(always)]
        || {
            m.runs(
                base,
                x.len(),
                #[inline(always)]
                |r, run| {
                    for (k, v) in x[r].iter_mut().enumerate() {
                        *v *= run.at(k);
                    }
                },
            )
        },
    )
}

/// `a ← x + a ⊙ mask` on one thread (`a + x` without a mask), where element k of the slice
/// has mask index `base + k`: a residual connection after dropout, in one pass.
pub(super) fn add_masked(a: &mut [f32], x: &[f32], m: Option<Mask>, base: u64) {
    match m {
        Some(m) => simd(
            #[inline(always)]
            || {
                m.runs(
                    base,
                    a.len(),
                    #[inline(always)]
                    |r, run| {
                        let x = &x[r.clone()];
                        for (k, (a, &x)) in a[r].iter_mut().zip(x).enumerate() {
                            *a = x + *a * run.at(k);
                        }
                    },
                )
            },
        ),
        None => simd(
            #[inline(always)]
            || a.iter_mut().zip(x).for_each(|(a, &x)| *a += x),
        ),
    }
}

/// `x ⊙ mask` as a new buffer.
pub(super) fn masked(x: &[f32], m: Mask) -> Vec<f32> {
    const CHUNK: usize = 16384;
    // SAFETY: `write_masked` writes every element of the chunk.
    let (out, _) = unsafe {
        par_written(x.len(), CHUNK, |d, o| {
            write_masked(d, &x[o..o + d.len()], m, o as u64)
        })
    };
    out
}

/// `dst = src ⊙ mask` on one thread, where element k has mask index `base + k`; writes
/// every element of `dst` (as long as `src`).
pub(super) fn write_masked(
    dst: &mut [std::mem::MaybeUninit<f32>],
    src: &[f32],
    m: Mask,
    base: u64,
) {
    assert_eq!(dst.len(), src.len(), "write_masked lengths");
    simd(
        #[inline(always)]
        || {
            m.runs(
                base,
                dst.len(),
                #[inline(always)]
                |r, run| {
                    let src = &src[r.clone()];
                    for (k, (d, &x)) in dst[r].iter_mut().zip(src).enumerate() {
                        d.write(x * run.at(k));
                    }
                },
            )
        },
    )
}

/// Inverted dropout with the hashed mask of `m`.
pub fn dropout(x: &Tensor, m: Mask) -> Result<Tensor> {
    x.contiguous()?.apply_op1(Dropout(m))
}

pub(super) fn cpu_f32_mut<'a>(
    storage: &'a mut CpuStorage,
    layout: &Layout,
    op: &str,
) -> Result<&'a mut [f32]> {
    let CpuStorage::F32(data) = storage else {
        candle_core::bail!("{op}: f32 only");
    };
    let (start, end) = layout
        .contiguous_offsets()
        .ok_or_else(|| candle_core::Error::Msg(format!("{op}: contiguous tensors only")))?;
    Ok(&mut data[start..end])
}

mod adam;
mod attention;
mod encoder;
mod linear;
mod lstm;
mod norm;
mod sequences;

pub use adam::adam_update;
pub use attention::{attention, attention_mask_index};
pub use encoder::{
    encoder_layer, encoder_layer_grouped, encoder_layer_projected, keep_softmax, EncoderParams,
    LayerMasks, Rows, KEPT_SOFTMAX_MAX,
};
pub use linear::linear;
pub use lstm::lstm_layer;
pub use norm::layer_norm;
pub use sequences::{
    gathered_sequences, sequences, set_trace_prefix, trace_prefix, Assembly, TracePrefix,
};

#[cfg(test)]
mod tests {
    use super::*;

    /// The 32-bit runs give every element the mask value of its 64-bit index, on both sides of
    /// a multiple of 2³² and from any start.
    #[test]
    fn mask_runs_match_the_mask_of_each_index() {
        let m = Mask {
            seed: 0x1234_5678_9ABC_DEF0,
            p: 0.3,
        };
        let (thr, scale) = (m.threshold(), m.scale());
        for base in [0u64, 17, (1 << 32) - 40, (3 << 32) - 1, 5 << 32] {
            let n = 100;
            let mut got = vec![f32::NAN; n];
            let mut runs = 0;
            m.runs(base, n, |r, run| {
                runs += 1;
                for (k, g) in got[r].iter_mut().enumerate() {
                    *g = run.at(k);
                }
            });
            let want: Vec<f32> = (0..n as u64).map(|k| m.at(base + k, thr, scale)).collect();
            assert_eq!(got, want, "base {base}");
            let crosses = (base >> 32) != ((base + n as u64 - 1) >> 32);
            assert_eq!(runs, 1 + usize::from(crosses), "base {base}");
        }
    }
}
