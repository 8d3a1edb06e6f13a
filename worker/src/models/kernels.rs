//! Fused CPU kernels with hand-written backward passes: the linear layer (bias and ReLU in
//! the GEMM's epilogue), LayerNorm, dropout, the attention core and the LSTM recurrence.
//!
//! Why: candle runs every elementwise op, broadcast and reduction as its own single-threaded
//! pass with a fresh output tensor, and its backward adds up the gradients of a tensor used
//! twice in yet more passes. A Transformer step was two thirds such passes and one third GEMM.
//! Each op here reads its inputs once, works on row blocks in parallel (rayon, the pool candle
//! uses), calls the GEMM of the `gemm` crate (the one candle uses) on strided views instead
//! of copying heads or time steps out, and keeps for backward no more than its inputs. The
//! composite forms stay in `nn.rs` and `lstm.rs` for other devices; `tests/kernels.rs`
//! checks every op against them, output and gradients.
//!
//! Dropout masks come from a counter-based hash of (seed, element index) so that backward
//! regenerates them instead of storing them, and so that any chunking gives the same mask.
#![allow(unsafe_code)]

use candle_core::{
    CpuStorage, CustomOp1, CustomOp2, CustomOp3, Layout, Result, Shape, Storage, Tensor,
};
use rayon::prelude::*;

// ---------------------------------------------------------------------------------------
// GEMM

/// A row-major-or-strided matrix view: `rows × cols`, element `(r, c)` at `off + r·rs + c·cs`.
#[derive(Clone, Copy)]
struct View {
    off: usize,
    rows: usize,
    cols: usize,
    rs: usize,
    cs: usize,
}

impl View {
    fn dense(off: usize, rows: usize, cols: usize, rs: usize) -> View {
        View {
            off,
            rows,
            cols,
            rs,
            cs: 1,
        }
    }
    fn t(self) -> View {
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

/// Threads for one GEMM: the pool's size for large products, one for small ones (and always
/// one inside an already parallel loop).
fn threads_for(m: usize, n: usize, k: usize) -> gemm::Parallelism {
    let t = candle_core::utils::get_num_threads();
    if t > 1 && m * n * k >= 1 << 21 {
        gemm::Parallelism::Rayon(t)
    } else {
        gemm::Parallelism::None
    }
}

/// `c = [c +] beta · a · b`, bounds-checked against the slices so that the unsafe call
/// below only ever touches memory inside them.
#[allow(clippy::too_many_arguments)]
fn gemm(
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
    assert!(
        av.rows == cv.rows && bv.cols == cv.cols && av.cols == bv.rows,
        "gemm shapes"
    );
    assert!(
        cv.end() <= c.len() && av.end() <= a.len() && bv.end() <= b.len(),
        "gemm bounds"
    );
    if cv.rows == 0 || cv.cols == 0 {
        return;
    }
    if av.cols == 0 {
        if !accumulate {
            for r in 0..cv.rows {
                for k in 0..cv.cols {
                    c[cv.off + r * cv.rs + k * cv.cs] = 0.0;
                }
            }
        }
        return;
    }
    // SAFETY: every index the GEMM forms is `off + r·rs + k·cs` with r, k inside the view's
    // shape, and `end()` (checked above) bounds the largest of them by each slice's length;
    // `c` is borrowed mutably, so it aliases neither `a` nor `b`.
    unsafe {
        gemm::gemm(
            cv.rows,
            cv.cols,
            av.cols,
            c.as_mut_ptr().add(cv.off),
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
// Access to tensor data

fn cpu_f32<'a>(storage: &'a CpuStorage, layout: &Layout, op: &str) -> Result<&'a [f32]> {
    let CpuStorage::F32(data) = storage else {
        candle_core::bail!("{op}: f32 only");
    };
    let (start, end) = layout
        .contiguous_offsets()
        .ok_or_else(|| candle_core::Error::Msg(format!("{op}: contiguous input only")))?;
    Ok(&data[start..end])
}

/// Runs `f` on the contiguous f32 data of a CPU tensor.
fn with_data<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> R) -> Result<R> {
    let t = t.contiguous()?;
    let (storage, layout) = t.storage_and_layout();
    let Storage::Cpu(cpu) = &*storage else {
        candle_core::bail!("fused kernels run on the CPU only");
    };
    Ok(f(cpu_f32(cpu, layout, "kernel")?))
}

fn tensor(v: Vec<f32>, like: &Tensor) -> Result<Tensor> {
    Tensor::from_vec(v, like.shape(), like.device())
}

/// Whether the fused kernels apply: f32 on the CPU.
pub fn applies(t: &Tensor) -> bool {
    t.device().is_cpu() && t.dtype() == candle_core::DType::F32
}

/// Rows handed to one rayon task by the row-wise kernels.
fn rows_per_task(width: usize) -> usize {
    (16384 / width.max(1)).max(1)
}

// ---------------------------------------------------------------------------------------
// Vectorisable arithmetic
//
// The loops below are written so that LLVM can vectorise them (no libm calls, reductions
// over independent lanes) and run under `simd`, which compiles them for AVX-512 or AVX2
// when the CPU has it (pulp's run-time dispatch).

/// Runs `f` with the best instruction set the CPU offers enabled for code inlined into it.
#[inline(always)]
fn simd<R>(f: impl FnOnce() -> R) -> R {
    pulp::Arch::new().dispatch(f)
}

const LANES: usize = 16;

/// `eˣ` to about one ulp (Cody–Waite reduction by ln 2, degree-7 Taylor polynomial on
/// |r| ≤ ln2/2, scaling by 2ⁿ through the exponent bits); flushes below e⁻⁸⁷ to about 1e-38.
#[inline(always)]
pub fn exp(x: f32) -> f32 {
    const LN2_HI: f32 = 0.693_145_75;
    const LN2_LO: f32 = 1.428_606_8e-6;
    let x = x.clamp(-87.0, 88.0);
    // Round to nearest through the 1.5·2²³ trick (vectorises, unlike `round`).
    let n = (x * std::f32::consts::LOG2_E + 12_582_912.0) - 12_582_912.0;
    let r = (x - n * LN2_HI) - n * LN2_LO;
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (1.0 / 6.0
                    + r * (1.0 / 24.0
                        + r * (1.0 / 120.0 + r * (1.0 / 720.0 + r * (1.0 / 5040.0)))))));
    p * f32::from_bits(((n as i32 + 127) as u32) << 23)
}

#[inline(always)]
fn lane_max(xs: &[f32]) -> f32 {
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
fn lane_dot(a: &[f32], b: &[f32]) -> f32 {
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
fn lane_sum(a: &[f32]) -> f32 {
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
fn softmax_rows(s: &mut [f32], len: usize) {
    for row in s.chunks_mut(len) {
        let max = lane_max(row);
        for v in row.iter_mut() {
            *v = exp(*v - max);
        }
        let inv = 1.0 / lane_sum(row);
        for v in row.iter_mut() {
            *v *= inv;
        }
    }
}

// ---------------------------------------------------------------------------------------
// Dropout masks

/// The keep-or-drop decision of element `i` under dropout seed `seed` (splitmix64 finaliser).
#[inline]
pub fn keep(seed: u64, i: u64, threshold: u32) -> bool {
    let mut z = seed ^ i.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    ((z ^ (z >> 31)) >> 32) as u32 <= threshold
}

/// A dropout draw: the seed and the drop probability.
#[derive(Clone, Copy, Debug)]
pub struct Mask {
    pub seed: u64,
    pub p: f64,
}

impl Mask {
    fn threshold(&self) -> u32 {
        (((1.0 - self.p) * 4294967296.0) as u64)
            .saturating_sub(1)
            .min(u32::MAX as u64) as u32
    }
    fn scale(&self) -> f32 {
        (1.0 / (1.0 - self.p)) as f32
    }
    /// The scaled mask value of element `i` (0 or 1/(1−p)).
    #[inline]
    fn at(&self, i: u64, thr: u32, scale: f32) -> f32 {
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
}

struct Dropout(Mask);

impl CustomOp1 for Dropout {
    fn name(&self) -> &'static str {
        "groundlab-dropout"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = cpu_f32(s, l, self.name())?;
        Ok((CpuStorage::F32(apply_mask(x, self.0)), l.shape().clone()))
    }

    fn bwd(&self, _arg: &Tensor, _res: &Tensor, g: &Tensor) -> Result<Option<Tensor>> {
        let d = with_data(g, |g| apply_mask(g, self.0))?;
        Ok(Some(tensor(d, g)?))
    }
}

fn apply_mask(x: &[f32], m: Mask) -> Vec<f32> {
    const CHUNK: usize = 16384;
    let (thr, scale) = (m.threshold(), m.scale());
    let mut out = vec![0f32; x.len()];
    out.par_chunks_mut(CHUNK)
        .zip(x.par_chunks(CHUNK))
        .enumerate()
        .for_each(|(c, (o, x))| {
            let base = (c * CHUNK) as u64;
            for (k, (o, &x)) in o.iter_mut().zip(x).enumerate() {
                *o = x * m.at(base + k as u64, thr, scale);
            }
        });
    out
}

/// Inverted dropout with the hashed mask of `m`.
pub fn dropout(x: &Tensor, m: Mask) -> Result<Tensor> {
    x.contiguous()?.apply_op1(Dropout(m))
}

// ---------------------------------------------------------------------------------------
// Linear: y = act(x Wᵀ + b)

struct Linear {
    relu: bool,
}

impl CustomOp3 for Linear {
    fn name(&self) -> &'static str {
        "groundlab-linear"
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        ws: &CpuStorage,
        wl: &Layout,
        bs: &CpuStorage,
        bl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (x, w, b) = (
            cpu_f32(xs, xl, self.name())?,
            cpu_f32(ws, wl, self.name())?,
            cpu_f32(bs, bl, self.name())?,
        );
        let (m, k) = xl.shape().dims2()?;
        let (n, k2) = wl.shape().dims2()?;
        if k != k2 || b.len() != n {
            candle_core::bail!(
                "{}: shapes {:?} {:?} {:?}",
                self.name(),
                xl.dims(),
                wl.dims(),
                bl.dims()
            );
        }
        let mut y = vec![0f32; m * n];
        for row in y.chunks_mut(n) {
            row.copy_from_slice(b);
        }
        gemm(
            &mut y,
            View::dense(0, m, n, n),
            true,
            x,
            View::dense(0, m, k, k),
            w,
            View::dense(0, n, k, k).t(),
            1.0,
            threads_for(m, n, k),
        );
        if self.relu {
            y.par_chunks_mut(16384)
                .for_each(|c| c.iter_mut().for_each(|v| *v = v.max(0.0)));
        }
        Ok((CpuStorage::F32(y), Shape::from((m, n))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _b: &Tensor,
        res: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (m, k) = x.dims2()?;
        let n = w.dim(0)?;
        let mut g = with_data(g, |g| g.to_vec())?;
        if self.relu {
            with_data(res, |y| {
                g.par_chunks_mut(16384)
                    .zip(y.par_chunks(16384))
                    .for_each(|(g, y)| {
                        for (g, &y) in g.iter_mut().zip(y) {
                            if y <= 0.0 {
                                *g = 0.0;
                            }
                        }
                    })
            })?;
        }
        let mut dx = vec![0f32; m * k];
        let mut dw = vec![0f32; n * k];
        with_data(w, |w| {
            gemm(
                &mut dx,
                View::dense(0, m, k, k),
                false,
                &g,
                View::dense(0, m, n, n),
                w,
                View::dense(0, n, k, k),
                1.0,
                threads_for(m, k, n),
            )
        })?;
        with_data(x, |x| {
            gemm(
                &mut dw,
                View::dense(0, n, k, k),
                false,
                &g,
                View::dense(0, m, n, n).t(),
                x,
                View::dense(0, m, k, k),
                1.0,
                threads_for(n, k, m),
            )
        })?;
        let db = column_sums(&g, n);
        Ok((
            Some(Tensor::from_vec(dx, (m, k), x.device())?),
            Some(Tensor::from_vec(dw, (n, k), x.device())?),
            Some(Tensor::from_vec(db, n, x.device())?),
        ))
    }
}

/// Sums of the columns of a row-major matrix `width` wide, in parallel over row blocks.
fn column_sums(g: &[f32], width: usize) -> Vec<f32> {
    let rows = rows_per_task(width);
    g.par_chunks(rows * width)
        .map(|block| {
            let mut s = vec![0f32; width];
            for row in block.chunks(width) {
                s.iter_mut().zip(row).for_each(|(s, &v)| *s += v);
            }
            s
        })
        .reduce(
            || vec![0f32; width],
            |mut a, b| {
                a.iter_mut().zip(&b).for_each(|(a, b)| *a += b);
                a
            },
        )
}

/// `act(x Wᵀ + b)` for `x` `[m, k]`, `W` `[n, k]`, `b` `[n]`, ReLU when `relu`.
pub fn linear(x: &Tensor, w: &Tensor, b: &Tensor, relu: bool) -> Result<Tensor> {
    x.contiguous()?
        .apply_op3(&w.contiguous()?, &b.contiguous()?, Linear { relu })
}

// ---------------------------------------------------------------------------------------
// LayerNorm over the last axis

struct LayerNorm {
    eps: f32,
}

/// Mean and 1/σ of one row (biased variance, two passes, as PyTorch).
#[inline]
fn moments(row: &[f32], eps: f32) -> (f32, f32) {
    let n = row.len() as f32;
    let mean = row.iter().sum::<f32>() / n;
    let var = row.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / n;
    (mean, 1.0 / (var + eps).sqrt())
}

impl CustomOp3 for LayerNorm {
    fn name(&self) -> &'static str {
        "groundlab-layer-norm"
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        ws: &CpuStorage,
        wl: &Layout,
        bs: &CpuStorage,
        bl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (x, w, b) = (
            cpu_f32(xs, xl, self.name())?,
            cpu_f32(ws, wl, self.name())?,
            cpu_f32(bs, bl, self.name())?,
        );
        let h = w.len();
        let rows = rows_per_task(h);
        let mut y = vec![0f32; x.len()];
        y.par_chunks_mut(rows * h)
            .zip(x.par_chunks(rows * h))
            .for_each(|(y, x)| {
                for (yr, xr) in y.chunks_mut(h).zip(x.chunks(h)) {
                    let (mean, rstd) = moments(xr, self.eps);
                    for j in 0..h {
                        yr[j] = (xr[j] - mean) * rstd * w[j] + b[j];
                    }
                }
            });
        Ok((CpuStorage::F32(y), xl.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _b: &Tensor,
        _res: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let h = w.elem_count();
        let rows = rows_per_task(h);
        let w_v = with_data(w, |w| w.to_vec())?;
        let x_c = x.contiguous()?;
        let g_c = g.contiguous()?;
        let (dx, dw, db) = with_data(&x_c, |x| {
            with_data(&g_c, |g| {
                let mut dx = vec![0f32; x.len()];
                let (dw, db) = dx
                    .par_chunks_mut(rows * h)
                    .zip(x.par_chunks(rows * h).zip(g.par_chunks(rows * h)))
                    .map(|(dx, (x, g))| {
                        let (mut dw, mut db) = (vec![0f32; h], vec![0f32; h]);
                        let mut xhat = vec![0f32; h];
                        for ((dxr, xr), gr) in dx.chunks_mut(h).zip(x.chunks(h)).zip(g.chunks(h)) {
                            let (mean, rstd) = moments(xr, self.eps);
                            let (mut s1, mut s2) = (0f32, 0f32);
                            for j in 0..h {
                                xhat[j] = (xr[j] - mean) * rstd;
                                let d = gr[j] * w_v[j];
                                s1 += d;
                                s2 += d * xhat[j];
                                dw[j] += gr[j] * xhat[j];
                                db[j] += gr[j];
                            }
                            let (m1, m2) = (s1 / h as f32, s2 / h as f32);
                            for j in 0..h {
                                dxr[j] = rstd * (gr[j] * w_v[j] - m1 - xhat[j] * m2);
                            }
                        }
                        (dw, db)
                    })
                    .reduce(
                        || (vec![0f32; h], vec![0f32; h]),
                        |(mut a, mut b), (c, d)| {
                            a.iter_mut().zip(&c).for_each(|(a, c)| *a += c);
                            b.iter_mut().zip(&d).for_each(|(b, d)| *b += d);
                            (a, b)
                        },
                    );
                (dx, dw, db)
            })
        })??;
        Ok((
            Some(tensor(dx, x)?),
            Some(tensor(dw, w)?),
            Some(Tensor::from_vec(db, h, w.device())?),
        ))
    }
}

/// LayerNorm over the last axis with weight and bias.
pub fn layer_norm(x: &Tensor, w: &Tensor, b: &Tensor, eps: f64) -> Result<Tensor> {
    x.contiguous()?.apply_op3(
        &w.contiguous()?,
        &b.contiguous()?,
        LayerNorm { eps: eps as f32 },
    )
}

// ---------------------------------------------------------------------------------------
// The attention core: softmax(q kᵀ / √dh) v per head, with dropout on the probabilities

/// `qkv [n, l, 3h]` (the packed input projection's output) → `o [n, l, h]`, heads side by
/// side as PyTorch concatenates them. Backward recomputes the scores from `qkv` (one small
/// GEMM per head) rather than keeping an `[n, heads, l, l]` tensor per layer.
struct Attention {
    heads: usize,
    mask: Option<Mask>,
}

/// Per-thread scratch for one sequence: the scores and their gradient, `l × l` each.
struct Scratch {
    s: Vec<f32>,
    p: Vec<f32>,
}

impl Attention {
    fn dims(&self, l: &Layout) -> Result<(usize, usize, usize, usize)> {
        let (n, len, h3) = l.shape().dims3()?;
        if h3 % 3 != 0 || (h3 / 3) % self.heads != 0 {
            candle_core::bail!("attention: width {h3} is not 3 × heads × dh");
        }
        Ok((n, len, h3 / 3, h3 / 3 / self.heads))
    }

    /// Scores of head `hd` of sequence `b` into `sc.s` (softmax applied) and, with dropout,
    /// the dropped probabilities into `sc.p`; returns which of the two holds what multiplies v.
    fn probabilities(
        &self,
        qkv: &[f32],
        b: usize,
        hd: usize,
        len: usize,
        h: usize,
        sc: &mut Scratch,
    ) -> bool {
        let dh = h / self.heads;
        let q = View {
            off: hd * dh,
            rows: len,
            cols: dh,
            rs: 3 * h,
            cs: 1,
        };
        let k = View {
            off: h + hd * dh,
            ..q
        };
        let scale = 1.0 / (dh as f32).sqrt();
        gemm(
            &mut sc.s,
            View::dense(0, len, len, len),
            false,
            qkv,
            q,
            qkv,
            k.t(),
            scale,
            gemm::Parallelism::None,
        );
        simd(|| softmax_rows(&mut sc.s, len));
        match self.mask {
            None => false,
            Some(m) => {
                let (thr, scale) = (m.threshold(), m.scale());
                let base = ((b * self.heads + hd) * len * len) as u64;
                simd(|| {
                    for (i, (p, &y)) in sc.p.iter_mut().zip(&sc.s).enumerate() {
                        *p = y * m.at(base + i as u64, thr, scale);
                    }
                });
                true
            }
        }
    }
}

impl CustomOp1 for Attention {
    fn name(&self) -> &'static str {
        "groundlab-attention"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let qkv = cpu_f32(s, l, self.name())?;
        let (n, len, h, dh) = self.dims(l)?;
        let mut o = vec![0f32; n * len * h];
        o.par_chunks_mut(len * h)
            .zip(qkv.par_chunks(len * 3 * h))
            .enumerate()
            .for_each_init(
                || Scratch {
                    s: vec![0f32; len * len],
                    p: vec![0f32; len * len],
                },
                |sc, (b, (ob, qb))| {
                    for hd in 0..self.heads {
                        let dropped = self.probabilities(qb, b, hd, len, h, sc);
                        let p = if dropped { &sc.p } else { &sc.s };
                        let v = View {
                            off: 2 * h + hd * dh,
                            rows: len,
                            cols: dh,
                            rs: 3 * h,
                            cs: 1,
                        };
                        let ov = View {
                            off: hd * dh,
                            rows: len,
                            cols: dh,
                            rs: h,
                            cs: 1,
                        };
                        gemm(
                            ob,
                            ov,
                            false,
                            p,
                            View::dense(0, len, len, len),
                            qb,
                            v,
                            1.0,
                            gemm::Parallelism::None,
                        );
                    }
                },
            );
        Ok((CpuStorage::F32(o), Shape::from((n, len, h))))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, g: &Tensor) -> Result<Option<Tensor>> {
        let (n, len, h3) = arg.dims3()?;
        let (h, heads) = (h3 / 3, self.heads);
        let dh = h / heads;
        let scale = 1.0 / (dh as f32).sqrt();
        let g = g.contiguous()?;
        let d = with_data(arg, |qkv| {
            with_data(&g, |g| {
                let mut d = vec![0f32; n * len * h3];
                d.par_chunks_mut(len * h3)
                    .zip(qkv.par_chunks(len * h3).zip(g.par_chunks(len * h)))
                    .enumerate()
                    .for_each_init(
                        || {
                            (
                                Scratch {
                                    s: vec![0f32; len * len],
                                    p: vec![0f32; len * len],
                                },
                                vec![0f32; len * len],
                            )
                        },
                        |(sc, dp), (b, (db, (qb, gb)))| {
                            for hd in 0..heads {
                                let dropped = self.probabilities(qb, b, hd, len, h, sc);
                                let q = View {
                                    off: hd * dh,
                                    rows: len,
                                    cols: dh,
                                    rs: h3,
                                    cs: 1,
                                };
                                let k = View {
                                    off: h + hd * dh,
                                    ..q
                                };
                                let v = View {
                                    off: 2 * h + hd * dh,
                                    ..q
                                };
                                let go = View {
                                    off: hd * dh,
                                    rows: len,
                                    cols: dh,
                                    rs: h,
                                    cs: 1,
                                };
                                let sq = View::dense(0, len, len, len);
                                // dv = pᵀ g
                                let p = if dropped { &sc.p } else { &sc.s };
                                gemm(
                                    db,
                                    v,
                                    false,
                                    p,
                                    sq.t(),
                                    gb,
                                    go,
                                    1.0,
                                    gemm::Parallelism::None,
                                );
                                // dp = g vᵀ, then through the mask
                                gemm(
                                    dp,
                                    sq,
                                    false,
                                    gb,
                                    go,
                                    qb,
                                    v.t(),
                                    1.0,
                                    gemm::Parallelism::None,
                                );
                                if let Some(m) = self.mask {
                                    let (thr, ms) = (m.threshold(), m.scale());
                                    let base = ((b * heads + hd) * len * len) as u64;
                                    simd(|| {
                                        for (i, x) in dp.iter_mut().enumerate() {
                                            *x *= m.at(base + i as u64, thr, ms);
                                        }
                                    });
                                }
                                // ds = y ⊙ (dy − Σ dy ⊙ y), row by row
                                simd(|| {
                                    for (dr, yr) in dp.chunks_mut(len).zip(sc.s.chunks(len)) {
                                        let dot = lane_dot(dr, yr);
                                        for (x, &y) in dr.iter_mut().zip(yr) {
                                            *x = y * (*x - dot);
                                        }
                                    }
                                });
                                // dq = ds k · scale, dk = dsᵀ q · scale
                                gemm(db, q, false, dp, sq, qb, k, scale, gemm::Parallelism::None);
                                gemm(
                                    db,
                                    k,
                                    false,
                                    dp,
                                    sq.t(),
                                    qb,
                                    q,
                                    scale,
                                    gemm::Parallelism::None,
                                );
                            }
                        },
                    );
                d
            })
        })??;
        Ok(Some(tensor(d, arg)?))
    }
}

/// Multi-head attention of the packed projections `qkv [n, l, 3h]` → `[n, l, h]`; `mask`
/// drops attention probabilities (train mode).
pub fn attention(qkv: &Tensor, heads: usize, mask: Option<Mask>) -> Result<Tensor> {
    qkv.contiguous()?.apply_op1(Attention { heads, mask })
}

/// The mask index of a probability, for tests: `((seq · heads + head) · l + row) · l + col`.
pub fn attention_mask_index(
    seq: usize,
    head: usize,
    row: usize,
    col: usize,
    heads: usize,
    l: usize,
) -> usize {
    ((seq * heads + head) * l + row) * l + col
}

// ---------------------------------------------------------------------------------------
// The LSTM recurrence

/// One LSTM layer's recurrence: `xi [B, len, 4h]` (the input projections with both biases,
/// gates i, f, g, o) and `W_hh [4h, h]` → every step's output `[B, len, h]`, from a zero
/// state. The gate activations and cell states of the forward pass are kept for backward
/// (in the op, which the graph owns and drops with itself).
struct LstmRecurrence {
    saved: std::sync::Mutex<Option<(Vec<f32>, Vec<f32>)>>,
}

#[inline]
fn sigm(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

impl CustomOp2 for LstmRecurrence {
    fn name(&self) -> &'static str {
        "groundlab-lstm"
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        ws: &CpuStorage,
        wl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (xi, whh) = (cpu_f32(xs, xl, self.name())?, cpu_f32(ws, wl, self.name())?);
        let (bsz, len, h4) = xl.shape().dims3()?;
        let h = h4 / 4;
        if wl.shape().dims2()? != (h4, h) {
            candle_core::bail!("{}: W_hh {:?} for gates {h4}", self.name(), wl.dims());
        }
        let mut hs = vec![0f32; bsz * len * h];
        let mut gates = vec![0f32; len * bsz * h4];
        let mut cs = vec![0f32; len * bsz * h];
        let mut hprev = vec![0f32; bsz * h];
        let rows = rows_per_task(h4);
        for t in 0..len {
            let gt = &mut gates[t * bsz * h4..(t + 1) * bsz * h4];
            for b in 0..bsz {
                gt[b * h4..(b + 1) * h4]
                    .copy_from_slice(&xi[(b * len + t) * h4..(b * len + t + 1) * h4]);
            }
            if t > 0 {
                gemm(
                    gt,
                    View::dense(0, bsz, h4, h4),
                    true,
                    &hprev,
                    View::dense(0, bsz, h, h),
                    whh,
                    View::dense(0, h4, h, h).t(),
                    1.0,
                    threads_for(bsz, h4, h),
                );
            }
            let (cprev_all, cnow_all) = cs.split_at_mut(t * bsz * h);
            let cprev = if t > 0 {
                Some(&cprev_all[(t - 1) * bsz * h..])
            } else {
                None
            };
            let cnow = &mut cnow_all[..bsz * h];
            gt.par_chunks_mut(rows * h4)
                .zip(
                    cnow.par_chunks_mut(rows * h)
                        .zip(hprev.par_chunks_mut(rows * h)),
                )
                .enumerate()
                .for_each(|(c, (g, (cn, hn)))| {
                    for (r, ((g, cn), hn)) in g
                        .chunks_mut(h4)
                        .zip(cn.chunks_mut(h))
                        .zip(hn.chunks_mut(h))
                        .enumerate()
                    {
                        let b = c * rows + r;
                        for j in 0..h {
                            let i = sigm(g[j]);
                            let f = sigm(g[h + j]);
                            let gg = g[2 * h + j].tanh();
                            let o = sigm(g[3 * h + j]);
                            let cp = cprev.map_or(0.0, |cp| cp[b * h + j]);
                            let c = f * cp + i * gg;
                            (g[j], g[h + j], g[2 * h + j], g[3 * h + j]) = (i, f, gg, o);
                            cn[j] = c;
                            hn[j] = o * c.tanh();
                        }
                    }
                });
            for b in 0..bsz {
                hs[(b * len + t) * h..(b * len + t + 1) * h]
                    .copy_from_slice(&hprev[b * h..(b + 1) * h]);
            }
        }
        *self.saved.lock().expect("lstm state") = Some((gates, cs));
        Ok((CpuStorage::F32(hs), Shape::from((bsz, len, h))))
    }

    fn bwd(
        &self,
        xi: &Tensor,
        whh: &Tensor,
        res: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (bsz, len, h4) = xi.dims3()?;
        let h = h4 / 4;
        let guard = self.saved.lock().expect("lstm state");
        let Some((gates, cs)) = guard.as_ref() else {
            candle_core::bail!("lstm: backward without a forward pass");
        };
        let g = g.contiguous()?;
        let rows = rows_per_task(h4);
        let (dxi, dw) = with_data(whh, |whh| {
            with_data(&g, |g| {
                with_data(res, |hs| {
                    let mut dxi = vec![0f32; bsz * len * h4];
                    let mut dh = vec![0f32; bsz * h];
                    let mut dc = vec![0f32; bsz * h];
                    let mut dgt = vec![0f32; bsz * h4];
                    for t in (0..len).rev() {
                        let gt = &gates[t * bsz * h4..(t + 1) * bsz * h4];
                        let cnow = &cs[t * bsz * h..(t + 1) * bsz * h];
                        let cprev = if t > 0 {
                            Some(&cs[(t - 1) * bsz * h..t * bsz * h])
                        } else {
                            None
                        };
                        dgt.par_chunks_mut(rows * h4)
                            .zip(dc.par_chunks_mut(rows * h).zip(dh.par_chunks(rows * h)))
                            .enumerate()
                            .for_each(|(c, (dg, (dcc, dhc)))| {
                                for (r, ((dg, dcr), dhr)) in dg
                                    .chunks_mut(h4)
                                    .zip(dcc.chunks_mut(h))
                                    .zip(dhc.chunks(h))
                                    .enumerate()
                                {
                                    let b = c * rows + r;
                                    let gr = &gt[b * h4..(b + 1) * h4];
                                    let go = &g[(b * len + t) * h..(b * len + t + 1) * h];
                                    for j in 0..h {
                                        let (i, f, gg, o) =
                                            (gr[j], gr[h + j], gr[2 * h + j], gr[3 * h + j]);
                                        let tc = cnow[b * h + j].tanh();
                                        let dhv = go[j] + dhr[j];
                                        let dcv = dcr[j] + dhv * o * (1.0 - tc * tc);
                                        let cp = cprev.map_or(0.0, |cp| cp[b * h + j]);
                                        dg[j] = dcv * gg * i * (1.0 - i);
                                        dg[h + j] = dcv * cp * f * (1.0 - f);
                                        dg[2 * h + j] = dcv * i * (1.0 - gg * gg);
                                        dg[3 * h + j] = dhv * tc * o * (1.0 - o);
                                        dcr[j] = dcv * f;
                                    }
                                }
                            });
                        for b in 0..bsz {
                            dxi[(b * len + t) * h4..(b * len + t + 1) * h4]
                                .copy_from_slice(&dgt[b * h4..(b + 1) * h4]);
                        }
                        if t > 0 {
                            gemm(
                                &mut dh,
                                View::dense(0, bsz, h, h),
                                false,
                                &dgt,
                                View::dense(0, bsz, h4, h4),
                                whh,
                                View::dense(0, h4, h, h),
                                1.0,
                                threads_for(bsz, h, h4),
                            );
                        }
                    }
                    // dW_hh = Σ_t dG_tᵀ h_{t−1}: one GEMM over every (sequence, step) pair,
                    // against the outputs shifted by one step (zero before the first).
                    let mut hshift = vec![0f32; bsz * len * h];
                    for b in 0..bsz {
                        for t in 1..len {
                            hshift[(b * len + t) * h..(b * len + t + 1) * h]
                                .copy_from_slice(&hs[(b * len + t - 1) * h..(b * len + t) * h]);
                        }
                    }
                    let mut dw = vec![0f32; h4 * h];
                    let k = bsz * len;
                    gemm(
                        &mut dw,
                        View::dense(0, h4, h, h),
                        false,
                        &dxi,
                        View::dense(0, k, h4, h4).t(),
                        &hshift,
                        View::dense(0, k, h, h),
                        1.0,
                        threads_for(h4, h, k),
                    );
                    (dxi, dw)
                })
            })
        })???;
        Ok((Some(tensor(dxi, xi)?), Some(tensor(dw, whh)?)))
    }
}

/// Every output of one LSTM layer, `[B, len, h]`, from `xi = x W_ihᵀ + b_ih + b_hh` and `W_hh`.
pub fn lstm_layer(xi: &Tensor, whh: &Tensor) -> Result<Tensor> {
    xi.contiguous()?.apply_op2(
        &whh.contiguous()?,
        LstmRecurrence {
            saved: std::sync::Mutex::new(None),
        },
    )
}

// ---------------------------------------------------------------------------------------
// Adam, in place

fn cpu_f32_mut<'a>(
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

/// `m ← β m + (1 − β) g` (or `g²` for the second moment), in place.
struct Moment {
    beta: f32,
    square: bool,
}

impl candle_core::InplaceOp2 for Moment {
    fn name(&self) -> &'static str {
        "groundlab-adam-moment"
    }

    fn cpu_fwd(
        &self,
        s1: &mut CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<()> {
        let m = cpu_f32_mut(s1, l1, self.name())?;
        let g = cpu_f32(s2, l2, self.name())?;
        if m.len() != g.len() {
            candle_core::bail!(
                "{}: {} moments for {} gradients",
                self.name(),
                m.len(),
                g.len()
            );
        }
        let (b, c) = (self.beta, 1.0 - self.beta);
        m.par_chunks_mut(16384)
            .zip(g.par_chunks(16384))
            .for_each(|(m, g)| {
                simd(|| {
                    for (m, &g) in m.iter_mut().zip(g) {
                        let g = if self.square { g * g } else { g };
                        *m = *m * b + g * c;
                    }
                })
            });
        Ok(())
    }
}

/// `p ← p − (lr / bc1) · m / (√v / √bc2 + eps)`, in place (PyTorch's Adam update).
struct AdamStep {
    step_size: f32,
    sqrt_bc2: f32,
    eps: f32,
}

impl candle_core::InplaceOp3 for AdamStep {
    fn name(&self) -> &'static str {
        "groundlab-adam-step"
    }

    fn cpu_fwd(
        &self,
        s1: &mut CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<()> {
        let p = cpu_f32_mut(s1, l1, self.name())?;
        let (m, v) = (cpu_f32(s2, l2, self.name())?, cpu_f32(s3, l3, self.name())?);
        if p.len() != m.len() || p.len() != v.len() {
            candle_core::bail!("{}: parameter and moments differ in size", self.name());
        }
        p.par_chunks_mut(16384)
            .zip(m.par_chunks(16384).zip(v.par_chunks(16384)))
            .for_each(|(p, (m, v))| {
                simd(|| {
                    for ((p, &m), &v) in p.iter_mut().zip(m).zip(v) {
                        *p -= self.step_size * (m / (v.sqrt() / self.sqrt_bc2 + self.eps));
                    }
                })
            });
        Ok(())
    }
}

/// One Adam update of `param` from `grad`, updating the moments `m` and `v` in place; all
/// four must be contiguous f32 CPU tensors of one shape, `m` and `v` not sharing storage.
pub fn adam_update(
    param: &Tensor,
    grad: &Tensor,
    m: &Tensor,
    v: &Tensor,
    (b1, b2, eps): (f64, f64, f64),
    step_size: f64,
    bias_correction2: f64,
) -> Result<()> {
    let g = grad.contiguous()?;
    m.inplace_op2(
        &g,
        &Moment {
            beta: b1 as f32,
            square: false,
        },
    )?;
    v.inplace_op2(
        &g,
        &Moment {
            beta: b2 as f32,
            square: true,
        },
    )?;
    param.inplace_op3(
        m,
        v,
        &AdamStep {
            step_size: step_size as f32,
            sqrt_bc2: bias_correction2.sqrt() as f32,
            eps: eps as f32,
        },
    )
}
