//! The GEMM calls of every kernel: strided matrix views, the `gemm` crate (the one candle
//! uses) called on them without copying heads or time steps out, row-blocked where that is
//! faster, the thread count per product, the FLOP counter the benchmarks read, and the
//! record of one step's calls that `train_step --gemm-bound` replays one by one.
#![allow(unsafe_code)]

use super::*;

/// A row-major-or-strided matrix view: `rows × cols`, element `(r, c)` at `off + r·rs + c·cs`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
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

/// Whether [`gemm_at`] records its calls (see [`record_gemms`]).
static RECORDING: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

/// Each distinct call made while recording, and how many times it was made.
static RECORDED: std::sync::Mutex<Option<std::collections::HashMap<GemmCall, usize>>> =
    std::sync::Mutex::new(None);

/// One GEMM call as a kernel made it, for a benchmark to replay alone: the output, left and
/// right operand views (each moved to the start of its own buffer, keeping its offset's
/// alignment to 64 bytes, so that the attention's one call per sequence and head, the same
/// shape at another offset, is one call made many times), whether it added to its output,
/// and the threads it was given.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct GemmCall {
    c: View,
    a: View,
    b: View,
    accumulate: bool,
    /// 0 for a call on the calling thread (`Parallelism::None`), else the pool's threads.
    threads: usize,
}

impl GemmCall {
    fn new(c: View, accumulate: bool, a: View, b: View, par: gemm::Parallelism) -> GemmCall {
        let rebase = |v: View| View {
            off: v.off % 16,
            ..v
        };
        GemmCall {
            c: rebase(c),
            a: rebase(a),
            b: rebase(b),
            accumulate,
            threads: match par {
                gemm::Parallelism::None => 0,
                gemm::Parallelism::Rayon(t) => t.max(1),
            },
        }
    }

    /// `(m, n, k)`: `[m × k] · [k × n]`.
    pub fn shape(&self) -> (usize, usize, usize) {
        (self.c.rows, self.c.cols, self.a.cols)
    }

    pub fn flop(&self) -> f64 {
        let (m, n, k) = self.shape();
        2.0 * (m * n * k) as f64
    }

    /// Whether the call ran on the calling thread alone (inside a loop the pool shares out,
    /// or too small to share).
    pub fn single_threaded(&self) -> bool {
        self.threads == 0
    }

    /// The shape, the operands' strides (row, column) and the threads, for a table.
    pub fn describe(&self) -> String {
        let (m, n, k) = self.shape();
        format!(
            "[{m} x {k}] · [{k} x {n}], a ({}, {}), b ({}, {}){}, {}",
            self.a.rs,
            self.a.cs,
            self.b.rs,
            self.b.cs,
            if self.accumulate { ", added" } else { "" },
            match self.threads {
                0 => "one thread".to_string(),
                t => format!("{t} threads"),
            }
        )
    }

    /// Buffers to replay this call on: `copies` sets of its own (operands of 0.5 and 0.25),
    /// for as many copies of it side by side.
    pub fn replay(&self, copies: usize) -> Replay {
        Replay {
            call: *self,
            bufs: (0..copies.max(1))
                .map(|_| {
                    (
                        vec![0.5f32; self.a.end()],
                        vec![0.25f32; self.b.end()],
                        vec![0f32; self.c.end()],
                    )
                })
                .collect(),
        }
    }
}

/// A [`GemmCall`] with buffers to run it on (see [`GemmCall::replay`]).
pub struct Replay {
    call: GemmCall,
    bufs: Vec<(Vec<f32>, Vec<f32>, Vec<f32>)>,
}

impl Replay {
    /// Runs the call `reps` times on each set of buffers, the sets side by side on the pool
    /// (the copies of a one-thread call as the pool runs such calls in a step; a call given
    /// the pool's threads through the same split into row blocks as in the step), and gives
    /// the seconds it all took. Adds to [`gemm_flops`] like any call.
    pub fn run(&mut self, reps: usize) -> f64 {
        let call = self.call;
        let par = match call.threads {
            0 => gemm::Parallelism::None,
            t => gemm::Parallelism::Rayon(t),
        };
        let t = std::time::Instant::now();
        self.bufs.par_iter_mut().for_each(|(a, b, c)| {
            for _ in 0..reps {
                // SAFETY: `c` is a buffer of its own, spanning the view (`end()`), aliasing
                // neither `a` nor `b`, initialised (an adding call reads zeros or its own
                // sums).
                unsafe {
                    gemm_at(
                        c.as_mut_ptr(),
                        c.len(),
                        call.c,
                        call.accumulate,
                        a,
                        call.a,
                        b,
                        call.b,
                        1.0,
                        par,
                    )
                };
            }
        });
        t.elapsed().as_secs_f64()
    }

    /// The copies side by side.
    pub fn copies(&self) -> usize {
        self.bufs.len()
    }
}

/// Starts (clearing what was recorded) or stops recording the kernels' GEMM calls. A step
/// with it on takes one lock per call; the benchmark records one step, not the timed ones.
pub fn record_gemms(on: bool) {
    let mut r = RECORDED.lock().unwrap_or_else(|e| e.into_inner());
    if on {
        *r = Some(Default::default());
    }
    RECORDING.store(on, std::sync::atomic::Ordering::SeqCst);
}

/// The calls recorded since [`record_gemms`] turned it on, each distinct one with how many
/// times it was made, the most FLOPs first.
pub fn recorded_gemms() -> Vec<(GemmCall, usize)> {
    let r = RECORDED.lock().unwrap_or_else(|e| e.into_inner()).take();
    let mut calls: Vec<(GemmCall, usize)> = r.into_iter().flatten().collect();
    calls.sort_by(|x, y| (y.0.flop() * y.1 as f64).total_cmp(&(x.0.flop() * x.1 as f64)));
    calls
}

/// Rows from which a product `x · Wᵀ` (W row-major `[n, k]`, the layout PyTorch's weights
/// have) runs on a dense copy of `Wᵀ` instead of the strided view. gemm turns a row-major
/// product around and packs W as its left operand, so the view is packed by gathering
/// one float per row of W, again for every row block; the copy is packed by contiguous
/// reads. On the token-wise products of 8,256–79,872 rows (AVX-512, 2 cores, both layouts
/// alternating in one run) the copy made them 9–26 % faster, and it costs one pass over W
/// (`examples/gemm_shapes.rs` times one row block both ways; `train_step --ab-dense-weights`
/// whole steps).
/// A gemm result does not depend on how its operands were laid out (the same products
/// summed in the same order), so this changes no bit.
const DENSE_WEIGHT_ROWS: usize = 1024;

/// Whether `x · Wᵀ` with `m` rows reads a dense copy of `Wᵀ` (see [`DENSE_WEIGHT_ROWS`]).
pub(super) fn dense_weight(m: usize) -> bool {
    m >= DENSE_WEIGHT_ROWS && DENSE_WEIGHTS.load(std::sync::atomic::Ordering::Relaxed)
}

/// Whether [`dense_weight`] copies (on unless a benchmark turned it off).
static DENSE_WEIGHTS: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(true);

/// Turns the dense `Wᵀ` copies off and on again, for the benchmark to compare both in one
/// process, step by step. Both give the same numbers, bit for bit.
pub fn set_dense_weights(on: bool) {
    DENSE_WEIGHTS.store(on, std::sync::atomic::Ordering::Relaxed);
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
    if RECORDING.load(std::sync::atomic::Ordering::Relaxed) {
        let call = GemmCall::new(cv, accumulate, av, bv, par);
        let mut r = RECORDED.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(r) = r.as_mut() {
            *r.entry(call).or_default() += 1;
        }
    }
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
    // Row blocks only for a product the caller shares out: one that runs on a single thread
    // (inside a parallel loop, like the LSTM recurrence's per-group products) ran 3–9 %
    // slower in 4 blocks of 512 rows in sequence than whole (`[2048 × 512] · [512 × 16..64]`
    // on AVX-512), each block packing the right operand again.
    let (rows, cols, depth) = (cv.rows, cv.cols, av.cols);
    let block = match par {
        gemm::Parallelism::None => None,
        gemm::Parallelism::Rayon(t) => {
            row_block(rows, cols, depth).or_else(|| thread_block(rows, cols, depth, t))
        }
    };
    if let Some(block) = block {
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
        (0..cv.rows).into_par_iter().step_by(block).for_each(one);
        return;
    }
    // SAFETY: the checks above, passed on.
    unsafe { gemm_one(c, cv, accumulate, a, av, b, bv, beta, par) }
}

/// Rows per block when a GEMM's output is split into row blocks, each one single-threaded
/// GEMM, the blocks shared out by the pool; `None` keeps it whole for gemm to split between
/// the threads itself. gemm shares each of its depth blocks out between the threads and
/// synchronises them for every one; a row block runs on one thread from start to end.
///
/// From 1,024 rows (the token-wise products, `[B·len, h] · [h, 3h]` and the like): an even
/// number of blocks of at most about 512 rows, so that two threads get equal shares; on 2
/// cores they ran 6–49 % faster than gemm's own split (`cargo run --release -p
/// groundlab-worker --example gemm_row_blocks`, docs/perf-history.md, seventh round). Fewer
/// rows: see [`thread_block`].
///
/// Row blocks change no bit, so the split may follow the pool's size: gemm sums each
/// element over the depth in blocks whose length depends on the depth and the cache sizes
/// alone, not on how many rows it is given — except for a product of at most 64 × 64
/// outputs, whose depth block is 512 (see [`keeps_gemms_depth_blocks`]).
pub(super) fn row_block(rows: usize, cols: usize, depth: usize) -> Option<usize> {
    if !ROW_BLOCKS.load(std::sync::atomic::Ordering::Relaxed)
        || rows * cols * depth < PARALLEL_MACS
        || rows < 1024
    {
        return None;
    }
    let blocks = 2 * rows.div_ceil(2 * 512);
    let block = rows.div_ceil(blocks).next_multiple_of(16);
    keeps_gemms_depth_blocks(rows, cols, depth, block).then_some(block)
}

/// Rows per block for a product of 256 to 1,023 rows and a depth of at least
/// [`THREAD_BLOCK_DEPTH`] that the caller shares between `threads` of the pool (the weight
/// gradients, `[h, B·len] · [B·len, h]`), on AVX-512: two blocks a thread where each keeps
/// [`MIN_THREAD_BLOCK`] rows, else one; `None` (gemm's own split) otherwise, and with more
/// threads than such blocks, where gemm's split keeps every thread busy.
///
/// On 2 cores (Zen 5) these products alone ran 7–33 % faster in halves than in gemm's
/// split and 3–55 % faster in quarters (`examples/gemm_shapes.rs`). In whole steps, every
/// other one in gemm's split (`train_step --ab-thread-blocks`), quarters gave 0.91–0.97 ×
/// at B = 64 and 0.97–1.04 × at B = 512; halves 0.95–1.10 ×, as a vCPU held up elsewhere
/// leaves its half waiting with nothing left to steal. With the AVX2 kernels halves were
/// within a few per cent of gemm's split, and on the AVX2 EPYC gemm's split was as fast or
/// faster: AVX2 keeps it. Never for a product inside an already parallel loop (it runs on
/// one thread; splitting it there only packs its right operand again per block, as it
/// did the LSTM recurrence's backward before this rule).
pub(super) fn thread_block(
    rows: usize,
    cols: usize,
    depth: usize,
    threads: usize,
) -> Option<usize> {
    let on = ROW_BLOCKS.load(std::sync::atomic::Ordering::Relaxed)
        && THREAD_BLOCKS.load(std::sync::atomic::Ordering::Relaxed)
        && super::isa() == "avx512";
    on.then(|| split_by_threads(rows, cols, depth, threads))
        .flatten()
}

/// [`thread_block`]'s rule for a pool of `t` threads, the shape alone.
fn split_by_threads(rows: usize, cols: usize, depth: usize, t: usize) -> Option<usize> {
    if t < 2
        || !(t * MIN_THREAD_BLOCK..1024).contains(&rows)
        || depth < THREAD_BLOCK_DEPTH
        || rows * cols * depth < PARALLEL_MACS
    {
        return None;
    }
    let per = if rows >= 2 * t * MIN_THREAD_BLOCK {
        2 * t
    } else {
        t
    };
    // Equal blocks (to a row): rounded up to a multiple of 16, as `row_block`'s are, 769
    // rows on 3 threads came out as five blocks of 144 and a last of 49.
    let block = rows.div_ceil(per);
    keeps_gemms_depth_blocks(rows, cols, depth, block).then_some(block)
}

/// Whether [`thread_block`] splits (on unless a benchmark turned it off).
static THREAD_BLOCKS: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(true);

/// Turns the split of products under 1,024 rows by the pool's size off and on again (gemm
/// then splits them itself), for the benchmark to compare both in one process. Both give
/// the same numbers, bit for bit.
pub fn set_thread_blocks(on: bool) {
    THREAD_BLOCKS.store(on, std::sync::atomic::Ordering::Relaxed);
}

/// The least depth of a product [`thread_block`] splits: gemm
/// synchronises its threads once per depth block (512 or so), so deep sums (the weight
/// gradients, whose depth is the batch's tokens) pay for its split most. Shallow products
/// of few rows stay with it (a 320-row token-wise product of depth 256 ran 5 % slower in
/// halves).
const THREAD_BLOCK_DEPTH: usize = 1024;

/// The fewest rows a block of [`thread_block`]'s gets.
const MIN_THREAD_BLOCK: usize = 128;

/// Whether splitting `rows` into blocks of `block` rows leaves gemm's depth blocks as they
/// are for the whole product. gemm computes at most 64 × 64 outputs with depth blocks of 512
/// and larger products with blocks of its cache model's length, so for a depth over 512 a
/// last block that small (with 64 columns or fewer) would add up its depth in other pieces.
pub(super) fn keeps_gemms_depth_blocks(
    rows: usize,
    cols: usize,
    depth: usize,
    block: usize,
) -> bool {
    let last = rows - (rows.div_ceil(block) - 1) * block;
    depth <= 512 || cols > 64 || last > 64
}

/// Whether [`row_block`] splits (on unless a benchmark turned it off).
static ROW_BLOCKS: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(true);

/// Turns the row-blocked GEMMs off and on again, for the benchmark to compare both in one
/// process, step by step (this VM's speed drifts by more than the difference between
/// separate runs). Both give the same numbers, bit for bit (see [`row_block`]).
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::{Seeded, Source};

    /// `c = a · b` (`a [m, k]` through `av`, `b [k, n]` row-major) by gemm, whole (its own
    /// split between 2 threads) or in row blocks of `block` rows, each on one thread.
    fn product(a: &[f32], av: View, b: &[f32], n: usize, block: Option<usize>) -> Vec<f32> {
        let (m, k) = (av.rows, av.cols);
        let bv = View::dense(0, k, n, n);
        let mut c = vec![0f32; m * n];
        let mut at = |r0: usize, rows: usize, par| {
            let cv = View::dense(r0 * n, rows, n, n);
            let ab = View {
                off: av.off + r0 * av.rs,
                rows,
                ..av
            };
            // SAFETY: `c` is a dense `[m, n]` buffer, the views lie inside the operands.
            unsafe { gemm_one(c.as_mut_ptr(), cv, false, a, ab, b, bv, 1.0, par) };
        };
        match block {
            None => at(0, m, gemm::Parallelism::Rayon(2)),
            Some(block) => (0..m)
                .step_by(block)
                .for_each(|r0| at(r0, block.min(m - r0), gemm::Parallelism::None)),
        }
        c
    }

    /// Row blocks give gemm's own bits: the weight gradients' shape (`a` a transposed view,
    /// few rows, a deep sum) split as the pool would split it on 2 to 8 threads, token-wise
    /// shapes in the blocks of 1,024 rows or more, and a depth over 512 with few columns,
    /// where only blocks of more than 64 rows keep gemm's depth blocks (which
    /// `keeps_gemms_depth_blocks` says, and the last case shows is needed).
    #[test]
    fn row_blocks_change_no_bit() {
        let mut r = Seeded::new(3, 0);
        let mut next = || r.range(-1.0, 1.0) as f32;
        let differ = |x: &[f32], y: &[f32]| {
            x.iter()
                .zip(y)
                .filter(|(a, b)| a.to_bits() != b.to_bits())
                .count()
        };
        // (m, k, n, a transposed, blocks)
        let cases: [(usize, usize, usize, bool, &[usize]); 5] = [
            (768, 3000, 256, true, &[384, 256, 192, 144, 128, 112]),
            (256, 3000, 256, true, &[128]),
            (320, 700, 96, false, &[160, 128]),
            (2100, 600, 48, false, &[528, 272]),
            (300, 1100, 40, false, &[160, 112]),
        ];
        for (m, k, n, at, blocks) in cases {
            let a: Vec<f32> = (0..m * k).map(|_| next()).collect();
            let b: Vec<f32> = (0..k * n).map(|_| next()).collect();
            let av = if at {
                View::dense(0, k, m, m).t()
            } else {
                View::dense(0, m, k, k)
            };
            let whole = product(&a, av, &b, n, None);
            for &block in blocks {
                assert!(
                    keeps_gemms_depth_blocks(m, n, k, block),
                    "{m} rows in blocks of {block}"
                );
                let d = differ(&whole, &product(&a, av, &b, n, Some(block)));
                assert_eq!(
                    d, 0,
                    "[{m} x {k}] · [{k} x {n}] in blocks of {block} rows: {d} floats differ"
                );
            }
        }
        // 300 rows in blocks of 96 leave a last block of 12 rows by 40 columns at depth
        // 1,100: gemm sums it in depth blocks of 512 instead of 367.
        assert!(!keeps_gemms_depth_blocks(300, 40, 1100, 96));
        let a: Vec<f32> = (0..300 * 1100).map(|_| next()).collect();
        let b: Vec<f32> = (0..1100 * 40).map(|_| next()).collect();
        let av = View::dense(0, 300, 1100, 1100);
        let whole = product(&a, av, &b, 40, None);
        assert!(
            differ(&whole, &product(&a, av, &b, 40, Some(96))) > 0,
            "the guard is needed"
        );
    }

    /// The splits the two rules make: the weight gradients in two blocks a thread on 2 and 4
    /// threads, in one a thread where two would leave fewer than 128 rows, gemm's own split
    /// for more threads than such blocks, shallow products, a single thread or 1,024 rows
    /// and more (`row_block`'s), which the guard declines only where a last block of at
    /// most 64 rows and 64 columns would meet a depth over 512.
    #[test]
    fn the_row_splits_of_each_shape() {
        assert_eq!(split_by_threads(768, 256, 8256, 2), Some(192));
        assert_eq!(split_by_threads(256, 256, 9984, 2), Some(128));
        assert_eq!(split_by_threads(768, 256, 8256, 4), Some(192));
        assert_eq!(split_by_threads(768, 256, 8256, 8), None);
        assert_eq!(split_by_threads(768, 256, 8256, 1), None);
        assert_eq!(split_by_threads(768, 256, 512, 2), None);
        assert_eq!(split_by_threads(200, 256, 8256, 2), None);
        assert_eq!(split_by_threads(1024, 256, 8256, 2), None);
        assert_eq!(row_block(79872, 768, 256), Some(512));
        assert_eq!(row_block(8256, 768, 256), Some(464));
        assert_eq!(row_block(1000, 768, 256), None);
        // 79,370 rows in blocks of 512 leave 10 in the last.
        assert_eq!(row_block(79370, 256, 1100), Some(512));
        assert_eq!(row_block(79370, 40, 512), Some(512));
        assert_eq!(row_block(79370, 40, 1100), None);
        // Every block of a split by the pool's size, the last one too, keeps more than 64
        // rows, and the blocks share the rows out evenly enough that no thread gets more
        // than two.
        for t in 2..=8 {
            for rows in 256..1024 {
                if let Some(block) = split_by_threads(rows, 256, 8256, t) {
                    let blocks = rows.div_ceil(block);
                    let last = rows - (blocks - 1) * block;
                    assert!(
                        block >= MIN_THREAD_BLOCK && last > 64,
                        "{rows} rows on {t}: {block}, last {last}"
                    );
                    assert!(blocks <= 2 * t, "{rows} rows on {t}: {blocks} blocks");
                }
            }
        }
    }

    /// The record of a step's GEMM calls: the same call at another offset (the attention's
    /// one per sequence and head) is one entry made twice, a call's views keep their offsets'
    /// alignment, nothing is recorded once it is off, and a replay runs the call and times
    /// it. Other tests' GEMMs may run while
    /// this one records, so it looks for its own calls among whatever else was recorded.
    #[test]
    fn a_recorded_call_is_grouped_by_shape_and_replays() {
        let (m, k, n) = (24, 40, 7);
        let a = vec![0.5f32; 3 * m * k + 5];
        let b = vec![0.25f32; k * n];
        let mut c = vec![0f32; 3 * m * n];
        let bv = View::dense(0, k, n, n);
        record_gemms(true);
        for (i, off) in [5, 5 + 2 * m * k].into_iter().enumerate() {
            let cv = View::dense(i * 2 * m * n, m, n, n);
            gemm(
                &mut c,
                cv,
                false,
                &a,
                View::dense(off, m, k, k),
                &b,
                bv,
                1.0,
                gemm::Parallelism::None,
            );
        }
        record_gemms(false);
        // Off: a call of another shape made now is not recorded.
        gemm(
            &mut c,
            View::dense(0, m - 1, n, n),
            false,
            &a,
            View::dense(5, m - 1, k, k),
            &b,
            bv,
            1.0,
            gemm::Parallelism::None,
        );
        let calls = recorded_gemms();
        assert!(
            !calls.iter().any(|(call, _)| call.shape() == (m - 1, n, k)),
            "{calls:?}"
        );
        let mine: Vec<&(GemmCall, usize)> = calls
            .iter()
            .filter(|(call, _)| call.shape() == (m, n, k) && call.a.rs == k)
            .collect();
        assert_eq!(mine.len(), 1, "{calls:?}");
        let (call, count) = mine[0];
        assert!(*count >= 2, "{count}");
        // 5 and 5 + 2·24·40 are both 5 modulo 16 (and 0 and 2·24·7 both 0): one offset,
        // kept to the alignment.
        assert_eq!((call.a.off, call.c.off), (5, 0));
        assert!(call.single_threaded() && !call.accumulate);
        assert_eq!(call.flop(), (2 * m * n * k) as f64);
        let mut replay = call.replay(2);
        let s = replay.run(3);
        assert!(s.is_finite() && s > 0.0 && replay.copies() == 2, "{s}");
        let sum = 0.5 * 0.25 * k as f32;
        assert!(c[..m * n].iter().chain(&c[2 * m * n..]).all(|&x| x == sum));
    }
}
