//! The attention core: softmax(q kᵀ / √dh) v per head, with dropout on the probabilities.
//!
//! `qkv [n, l, 3h]` (the packed input projection's output) → `o [n, l, h]`, heads side by
//! side as PyTorch concatenates them. q, k and v are read in place through strided GEMM
//! views, so no head is ever copied out. Backward recomputes the scores from `qkv` (one
//! small GEMM per head) rather than keeping an `[n, heads, l, l]` tensor per layer.

use super::*;

/// Per-thread scratch for one head: the probabilities, their dropped form, their gradient.
struct Scratch {
    s: Vec<f32>,
    p: Vec<f32>,
    dp: Vec<f32>,
}

impl Scratch {
    fn new(len: usize) -> Scratch {
        Scratch {
            s: vec![0f32; len * len],
            p: vec![0f32; len * len],
            dp: vec![0f32; len * len],
        }
    }
}

#[derive(Clone, Copy)]
pub(super) struct Dims {
    pub n: usize,
    pub len: usize,
    pub h: usize,
    pub heads: usize,
}

impl Dims {
    fn dh(&self) -> usize {
        self.h / self.heads
    }
    /// q, k, v of head `hd` inside one sequence's `[l, 3h]` block.
    fn qkv(&self, hd: usize) -> (View, View, View) {
        let q = View {
            off: hd * self.dh(),
            rows: self.len,
            cols: self.dh(),
            rs: 3 * self.h,
            cs: 1,
        };
        (
            q,
            View {
                off: self.h + q.off,
                ..q
            },
            View {
                off: 2 * self.h + q.off,
                ..q
            },
        )
    }
    /// Head `hd`'s columns of one sequence's `[l, h]` output block.
    fn out(&self, hd: usize) -> View {
        View {
            off: hd * self.dh(),
            rows: self.len,
            cols: self.dh(),
            rs: self.h,
            cs: 1,
        }
    }
}

/// Softmax of head `hd`'s scores for sequence `b` into `sc.s` and, with dropout, the
/// dropped probabilities into `sc.p`; returns whether `sc.p` is what multiplies v.
fn probabilities(
    qkv: &[f32],
    d: Dims,
    b: usize,
    hd: usize,
    mask: Option<Mask>,
    sc: &mut Scratch,
) -> bool {
    let (q, k, _) = d.qkv(hd);
    let len = d.len;
    let scale = 1.0 / (d.dh() as f32).sqrt();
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
    simd(
        #[inline(always)]
        || softmax_rows(&mut sc.s, len),
    );
    let Some(m) = mask else {
        return false;
    };
    let (thr, ms) = (m.threshold(), m.scale());
    let base = mask_base(b, hd, 0, d.heads, len);
    simd(
        #[inline(always)]
        || {
            for (i, (p, &y)) in sc.p.iter_mut().zip(&sc.s).enumerate() {
                *p = y * m.at(base + i as u64, thr, ms);
            }
        },
    );
    true
}

pub(super) fn forward(qkv: &[f32], d: Dims, mask: Option<Mask>) -> Vec<f32> {
    let (len, h) = (d.len, d.h);
    let mut o = zeroed(d.n * len * h);
    o.par_chunks_mut(len * h)
        .zip(qkv.par_chunks(len * 3 * h))
        .enumerate()
        .for_each_init(
            || Scratch::new(len),
            |sc, (b, (ob, qb))| {
                for hd in 0..d.heads {
                    let dropped = probabilities(qb, d, b, hd, mask, sc);
                    let p = if dropped { &sc.p } else { &sc.s };
                    let (_, _, v) = d.qkv(hd);
                    gemm(
                        ob,
                        d.out(hd),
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
    o
}

/// `d qkv` from `qkv` and `g = dL/do`.
pub(super) fn backward(qkv: &[f32], g: &[f32], d: Dims, mask: Option<Mask>) -> Vec<f32> {
    let (len, h) = (d.len, d.h);
    let scale = 1.0 / (d.dh() as f32).sqrt();
    let mut dqkv = zeroed(d.n * len * 3 * h);
    dqkv.par_chunks_mut(len * 3 * h)
        .zip(qkv.par_chunks(len * 3 * h).zip(g.par_chunks(len * h)))
        .enumerate()
        .for_each_init(
            || Scratch::new(len),
            |sc, (b, (db, (qb, gb)))| {
                for hd in 0..d.heads {
                    let dropped = probabilities(qb, d, b, hd, mask, sc);
                    let (q, k, v) = d.qkv(hd);
                    let go = d.out(hd);
                    let sq = View::dense(0, len, len, len);
                    let none = gemm::Parallelism::None;
                    // dv = pᵀ g
                    let p = if dropped { &sc.p } else { &sc.s };
                    gemm(db, v, false, p, sq.t(), gb, go, 1.0, none);
                    // dp = g vᵀ, then through the mask
                    gemm(&mut sc.dp, sq, false, gb, go, qb, v.t(), 1.0, none);
                    if let Some(m) = mask {
                        mask_from(&mut sc.dp, m, mask_base(b, hd, 0, d.heads, len));
                    }
                    // ds = y ⊙ (dy − Σ dy ⊙ y), row by row
                    simd(
                        #[inline(always)]
                        || {
                            for (dr, yr) in sc.dp.chunks_mut(len).zip(sc.s.chunks(len)) {
                                let dot = lane_dot(dr, yr);
                                for (x, &y) in dr.iter_mut().zip(yr) {
                                    *x = y * (*x - dot);
                                }
                            }
                        },
                    );
                    // dq = ds k · scale, dk = dsᵀ q · scale
                    gemm(db, q, false, &sc.dp, sq, qb, k, scale, none);
                    gemm(db, k, false, &sc.dp, sq.t(), qb, q, scale, none);
                }
            },
        );
    dqkv
}

struct Attention {
    heads: usize,
    mask: Option<Mask>,
}

impl Attention {
    fn dims(&self, shape: &Shape) -> Result<Dims> {
        let (n, len, h3) = shape.dims3()?;
        if h3 % 3 != 0 || (h3 / 3) % self.heads != 0 {
            candle_core::bail!("attention: width {h3} is not 3 × heads × dh");
        }
        Ok(Dims {
            n,
            len,
            h: h3 / 3,
            heads: self.heads,
        })
    }
}

impl CustomOp1 for Attention {
    fn name(&self) -> &'static str {
        "groundlab-attention"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let qkv = cpu_f32(s, l, self.name())?;
        let d = self.dims(l.shape())?;
        let o = forward(qkv, d, self.mask);
        Ok((CpuStorage::F32(o), Shape::from((d.n, d.len, d.h))))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, g: &Tensor) -> Result<Option<Tensor>> {
        let d = self.dims(arg.shape())?;
        let dq = with_data(arg, |qkv| with_data(g, |g| backward(qkv, g, d, self.mask)))??;
        Ok(Some(tensor(dq, arg)?))
    }
}

/// Multi-head attention of the packed projections `qkv [n, l, 3h]` → `[n, l, h]`; `mask`
/// drops attention probabilities (train mode).
pub fn attention(qkv: &Tensor, heads: usize, mask: Option<Mask>) -> Result<Tensor> {
    qkv.contiguous()?.apply_op1(Attention { heads, mask })
}

/// The mask index of the first probability of row `row` of head `head` in sequence `seq`.
pub(super) fn mask_base(seq: usize, head: usize, row: usize, heads: usize, l: usize) -> u64 {
    (((seq * heads + head) * l + row) * l) as u64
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
    mask_base(seq, head, row, heads, l) as usize + col
}
