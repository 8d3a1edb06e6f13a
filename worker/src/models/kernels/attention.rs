//! The attention core: softmax(q kᵀ / √dh) v per head, with dropout on the probabilities.
//!
//! `qkv [n, l, 3h]` (the packed input projection's output) → `o [n, l, h]`, heads side by
//! side as PyTorch concatenates them. q, k and v are read in place through strided GEMM
//! views, so no head is ever copied out. In training the encoder layer keeps the softmax
//! (`[n, heads, l, l]`, l² floats per head and sequence) for backward, which then skips the
//! scores GEMM and the softmax and hashes each dropout mask once; the standalone op (and a
//! caller that does not keep them) recomputes them from `qkv` instead.

use super::*;
use std::mem::MaybeUninit;

/// Per-thread scratch for one head: the probabilities, their dropped form, their gradient,
/// the scaled mask.
struct Scratch {
    /// Scores, then softmax; written by the scores' GEMM before anything reads it.
    s: Vec<MaybeUninit<f32>>,
    p: Vec<f32>,
    dp: Vec<f32>,
    m: Vec<f32>,
}

impl Scratch {
    fn new(len: usize) -> Scratch {
        Scratch {
            s: vec![MaybeUninit::uninit(); len * len],
            p: vec![0f32; len * len],
            dp: vec![0f32; len * len],
            m: vec![0f32; len * len],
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

/// Softmax of head `hd`'s scores for sequence `b` into `s` (`l × l`, initialised here) and,
/// with dropout, the dropped probabilities into `p`; returns the softmax (`s`, now
/// initialised) and whether `p` is what multiplies v.
#[allow(clippy::too_many_arguments)]
fn probabilities<'s>(
    qkv: &[f32],
    d: Dims,
    b: usize,
    hd: usize,
    mask: Option<Mask>,
    s: &'s mut [MaybeUninit<f32>],
    p: &mut [f32],
) -> (&'s mut [f32], bool) {
    let (q, k, _) = d.qkv(hd);
    let len = d.len;
    let scale = 1.0 / (d.dh() as f32).sqrt();
    let s = &mut s[..len * len];
    gemm_uninit(
        s,
        View::dense(0, len, len, len),
        qkv,
        q,
        qkv,
        k.t(),
        scale,
        gemm::Parallelism::None,
    );
    // SAFETY: the GEMM above wrote all of the dense l × l view, i.e. every element of `s`.
    let s: &'s mut [f32] = unsafe { &mut *(s as *mut [MaybeUninit<f32>] as *mut [f32]) };
    simd(
        #[inline(always)]
        || softmax_rows(s, len),
    );
    let Some(m) = mask else {
        return (s, false);
    };
    let base = mask_base(b, hd, 0, d.heads, len);
    simd(
        #[inline(always)]
        || {
            m.runs(
                base,
                p.len(),
                #[inline(always)]
                |r, run| {
                    let s = &s[r.clone()];
                    for (i, (p, &y)) in p[r].iter_mut().zip(s).enumerate() {
                        *p = y * run.at(i);
                    }
                },
            )
        },
    );
    (s, true)
}

/// `o [n, l, h]` and, when `keep`, the softmax of every head `[n, heads, l, l]` (else empty).
pub(super) fn forward(
    qkv: &[f32],
    d: Dims,
    mask: Option<Mask>,
    keep: bool,
) -> (Vec<f32>, Vec<f32>) {
    let (len, h) = (d.len, d.h);
    let per_seq = d.heads * len * len;
    // Both outputs are written without being zeroed first: each head's GEMM writes its
    // `[l, dh]` columns of the output block, and the heads tile it (heads · dh = h); with
    // `keep`, each head's softmax is its `[l, l]` block of `kept`.
    let mut o = Vec::<f32>::with_capacity(d.n * len * h);
    let mut kept = Vec::<f32>::with_capacity(if keep { d.n * per_seq } else { 0 });
    // One sequence: every head's softmax into `kept` (its `[heads, l, l]` block) or scratch.
    let one = |sc: &mut Scratch,
               b: usize,
               ob: &mut [MaybeUninit<f32>],
               qb: &[f32],
               mut kb: Option<&mut [MaybeUninit<f32>]>| {
        for hd in 0..d.heads {
            let s = match kb.as_deref_mut() {
                Some(k) => &mut k[hd * len * len..(hd + 1) * len * len],
                None => &mut sc.s[..],
            };
            let (s, dropped) = probabilities(qb, d, b, hd, mask, s, &mut sc.p);
            let p = if dropped { &sc.p[..] } else { &*s };
            let (_, _, v) = d.qkv(hd);
            let sq = View::dense(0, len, len, len);
            gemm_uninit(ob, d.out(hd), p, sq, qb, v, 1.0, gemm::Parallelism::None);
        }
    };
    let seqs = o.spare_capacity_mut()[..d.n * len * h]
        .par_chunks_mut(len * h)
        .zip(qkv.par_chunks(len * 3 * h));
    if keep {
        seqs.zip(kept.spare_capacity_mut()[..d.n * per_seq].par_chunks_mut(per_seq))
            .enumerate()
            .for_each_init(
                || Scratch::new(len),
                |sc, (b, ((ob, qb), kb))| one(sc, b, ob, qb, Some(kb)),
            );
    } else {
        seqs.enumerate().for_each_init(
            || Scratch::new(len),
            |sc, (b, (ob, qb))| one(sc, b, ob, qb, None),
        );
    }
    // SAFETY: every block of `o` (and of `kept`, with `keep`) was written in full above.
    unsafe {
        o.set_len(d.n * len * h);
        kept.set_len(if keep { d.n * per_seq } else { 0 });
    }
    (o, kept)
}

/// `d qkv` from `qkv` and `g = dL/do`; `kept` is the softmax forward kept, if it did.
pub(super) fn backward(
    qkv: &[f32],
    g: &[f32],
    d: Dims,
    mask: Option<Mask>,
    kept: Option<&[f32]>,
) -> Vec<f32> {
    let (len, h) = (d.len, d.h);
    let scale = 1.0 / (d.dh() as f32).sqrt();
    // Written without being zeroed first: per head, the three GEMMs below write its q, k and
    // v columns of the sequence's `[l, 3h]` block, and the heads tile it.
    let mut dqkv = Vec::<f32>::with_capacity(d.n * len * 3 * h);
    dqkv.spare_capacity_mut()[..d.n * len * 3 * h]
        .par_chunks_mut(len * 3 * h)
        .zip(qkv.par_chunks(len * 3 * h).zip(g.par_chunks(len * h)))
        .enumerate()
        .for_each_init(
            || Scratch::new(len),
            |sc, (b, (db, (qb, gb)))| {
                for hd in 0..d.heads {
                    let base = mask_base(b, hd, 0, d.heads, len);
                    // The softmax y and the dropped probabilities p: kept ones with the mask
                    // hashed once into `m` (reused for dp below), or recomputed.
                    let (y, dropped): (&[f32], bool) = match kept {
                        Some(k) => {
                            let y = &k[(b * d.heads + hd) * len * len..][..len * len];
                            if let Some(m) = mask {
                                sc.m.fill(1.0);
                                mask_from(&mut sc.m, m, base);
                                simd(
                                    #[inline(always)]
                                    || {
                                        sc.p.iter_mut()
                                            .zip(y)
                                            .zip(&sc.m)
                                            .for_each(|((p, &y), &m)| *p = y * m)
                                    },
                                );
                            }
                            (y, mask.is_some())
                        }
                        None => {
                            let (y, dropped) =
                                probabilities(qb, d, b, hd, mask, &mut sc.s, &mut sc.p);
                            (&*y, dropped)
                        }
                    };
                    let (q, k, v) = d.qkv(hd);
                    let go = d.out(hd);
                    let sq = View::dense(0, len, len, len);
                    let none = gemm::Parallelism::None;
                    // dv = pᵀ g
                    let p = if dropped { &sc.p[..] } else { y };
                    gemm_uninit(db, v, p, sq.t(), gb, go, 1.0, none);
                    // dp = g vᵀ, then through the mask
                    gemm(&mut sc.dp, sq, false, gb, go, qb, v.t(), 1.0, none);
                    match (mask, kept) {
                        (Some(_), Some(_)) => simd(
                            #[inline(always)]
                            || sc.dp.iter_mut().zip(&sc.m).for_each(|(x, &m)| *x *= m),
                        ),
                        (Some(m), None) => mask_from(&mut sc.dp, m, base),
                        (None, _) => {}
                    }
                    // ds = y ⊙ (dy − Σ dy ⊙ y), row by row
                    simd(
                        #[inline(always)]
                        || {
                            for (dr, yr) in sc.dp.chunks_mut(len).zip(y.chunks(len)) {
                                let dot = lane_dot(dr, yr);
                                for (x, &y) in dr.iter_mut().zip(yr) {
                                    *x = y * (*x - dot);
                                }
                            }
                        },
                    );
                    // dq = ds k · scale, dk = dsᵀ q · scale
                    gemm_uninit(db, q, &sc.dp, sq, qb, k, scale, none);
                    gemm_uninit(db, k, &sc.dp, sq.t(), qb, q, scale, none);
                }
            },
        );
    // SAFETY: every sequence's block was written in full above.
    unsafe { dqkv.set_len(d.n * len * 3 * h) };
    dqkv
}

/// The first layer's attention `o [n, l, h]` (as `forward` gives it without dropout) for
/// sequences made of a shared prefix and their pair's tail, grouped by prefix: sequence s
/// is prefix `src[s]` (its `p` rows' projections in `pq [U, p, 3h]`) followed by the `R`
/// tail rows of pair `s / per_pair` (`pt [B, R, 3h]`). UT has one sequence a pair, TFT one
/// per entity, all ending in the pair's tail.
///
/// Per prefix and head, the sequences that share it are taken together, so that what
/// involves the prefix is one GEMM of the whole group instead of small ones per sequence:
/// the prefix rows' scores against every pair's tail keys, the tail rows' scores against the
/// prefix keys, and those rows' weighted prefix values. Only the tail-against-tail scores
/// (R × R) are per sequence. A prefix row's softmax over all keys is assembled from the
/// prefix's own part (its softmax over the prefix keys alone, kept as the weighted values
/// `a` and the log-sum-exp of its scores, once per prefix) and the tail keys' scores, with
/// `m` the largest of them: `(e^(lse − m) · a + Σ e^(s − m) v) / (e^(lse − m) + Σ
/// e^(s − m))`, the same values up to rounding.
pub(super) fn forward_grouped(
    pq: &[f32],
    p: usize,
    pt: &[f32],
    src: &[u32],
    per_pair: usize,
    d: Dims,
) -> Vec<f32> {
    let (len, h, dh, heads) = (d.len, d.h, d.dh(), d.heads);
    let r = len - p;
    let prefixes = pq.len() / (p * 3 * h);
    assert!(
        p < len && src.len() == d.n && pt.len() * per_pair == d.n * r * 3 * h,
        "prefix, tail and sequence shapes agree"
    );
    let scale = 1.0 / (dh as f32).sqrt();
    let none = gemm::Parallelism::None;
    // Each prefix's sequences, in order, and each sequence's place among them.
    let mut groups: Vec<Vec<usize>> = vec![Vec::new(); prefixes];
    let mut place = vec![0usize; d.n];
    for (s, &u) in src.iter().enumerate() {
        place[s] = groups[u as usize].len();
        groups[u as usize].push(s);
    }
    // One task per prefix and head (task u · heads + hd): `[k, l, dh]`, its group's k
    // sequences' rows in that head (empty for a prefix no sequence starts with).
    let parts: Vec<Vec<f32>> = (0..prefixes * heads)
        .into_par_iter()
        .map(|t| {
            let (u, hd) = (t / heads, t % heads);
            let group = &groups[u];
            let k = group.len();
            if k == 0 {
                return Vec::new();
            }
            let kr = k * r;
            // The group's tail rows of this head, gathered: q, k, v `[k·R, dh]` each.
            let mut tq = vec![0f32; 3 * kr * dh];
            for (gi, &s) in group.iter().enumerate() {
                let b = s / per_pair;
                for j in 0..r {
                    let row = &pt[(b * r + j) * 3 * h..][..3 * h];
                    for part in 0..3 {
                        tq[(part * kr + gi * r + j) * dh..][..dh]
                            .copy_from_slice(&row[part * h + hd * dh..][..dh]);
                    }
                }
            }
            let tv = |part: usize| View::dense(part * kr * dh, kr, dh, dh);
            let pv = |part: usize| View {
                off: u * p * 3 * h + part * h + hd * dh,
                rows: p,
                cols: dh,
                rs: 3 * h,
                cs: 1,
            };
            // The prefix rows' softmax over the prefix keys alone, its log-sum-exp, and its
            // weighted values `a [p, dh]`.
            let sq = View::dense(0, p, p, p);
            let mut spp = vec![0f32; p * p];
            gemm(&mut spp, sq, false, pq, pv(0), pq, pv(1).t(), scale, none);
            let mut lse = vec![0f32; p];
            simd(
                #[inline(always)]
                || {
                    for (row, l) in spp.chunks_mut(p).zip(&mut lse) {
                        let (max, sum) = softmax_row(row);
                        *l = max + sum.ln();
                    }
                },
            );
            let mut a = vec![0f32; p * dh];
            gemm(
                &mut a,
                View::dense(0, p, dh, dh),
                false,
                &spp,
                sq,
                pq,
                pv(2),
                1.0,
                none,
            );
            // Prefix rows against every tail key of the group; tail rows against the prefix.
            let mut s1 = vec![0f32; p * kr];
            gemm(
                &mut s1,
                View::dense(0, p, kr, kr),
                false,
                pq,
                pv(0),
                &tq,
                tv(1).t(),
                scale,
                none,
            );
            let mut s2 = vec![0f32; kr * len];
            gemm(
                &mut s2,
                View::dense(0, kr, p, len),
                false,
                &tq,
                tv(0),
                pq,
                pv(1).t(),
                scale,
                none,
            );
            let mut out = vec![0f32; k * len * dh];
            simd(
                #[inline(always)]
                || {
                    // Tail rows: their scores against their own tail keys complete each row
                    // of `s2` (columns P..l), then the softmax over all l keys.
                    for gi in 0..k {
                        for i in 0..r {
                            let ri = gi * r + i;
                            let qi = &tq[ri * dh..][..dh];
                            let row = &mut s2[ri * len..(ri + 1) * len];
                            for j in 0..r {
                                let kj = &tq[(kr + gi * r + j) * dh..][..dh];
                                row[p + j] = scale * lane_dot(qi, kj);
                            }
                        }
                    }
                    softmax_rows(&mut s2, len);
                },
            );
            // Their prefix values by one GEMM of the group, into a dense `[k·R, dh]`.
            let mut os = vec![0f32; kr * dh];
            gemm(
                &mut os,
                View::dense(0, kr, dh, dh),
                false,
                &s2,
                View::dense(0, kr, p, len),
                pq,
                pv(2),
                1.0,
                none,
            );
            simd(
                #[inline(always)]
                || {
                    for gi in 0..k {
                        let ob = &mut out[gi * len * dh..(gi + 1) * len * dh];
                        // The tail rows: plus their own tail values.
                        for i in 0..r {
                            let ri = gi * r + i;
                            let acc = &mut ob[(p + i) * dh..(p + i + 1) * dh];
                            acc.copy_from_slice(&os[ri * dh..(ri + 1) * dh]);
                            for j in 0..r {
                                let e = s2[ri * len + p + j];
                                let vj = &tq[(2 * kr + gi * r + j) * dh..][..dh];
                                for (c, &x) in acc.iter_mut().zip(vj) {
                                    *c += e * x;
                                }
                            }
                        }
                        // The prefix rows: the prefix's own part and this sequence's tail keys.
                        for i in 0..p {
                            let sc = &mut s1[i * kr + gi * r..][..r];
                            let l = lse[i];
                            let m = sc.iter().fold(l, |m, &x| m.max(x));
                            let w = exp(l - m);
                            let mut z = w;
                            for x in sc.iter_mut() {
                                *x = exp(*x - m);
                                z += *x;
                            }
                            let acc = &mut ob[i * dh..(i + 1) * dh];
                            for (c, &x) in acc.iter_mut().zip(&a[i * dh..(i + 1) * dh]) {
                                *c = w * x;
                            }
                            for (j, &e) in sc.iter().enumerate() {
                                let vj = &tq[(2 * kr + gi * r + j) * dh..][..dh];
                                for (c, &x) in acc.iter_mut().zip(vj) {
                                    *c += e * x;
                                }
                            }
                            let inv = 1.0 / z;
                            acc.iter_mut().for_each(|c| *c *= inv);
                        }
                    }
                },
            );
            out
        })
        .collect();
    // Every sequence's rows from its prefix's tasks.
    let mut o = Vec::<f32>::with_capacity(d.n * len * h);
    o.spare_capacity_mut()[..d.n * len * h]
        .par_chunks_mut(len * h)
        .enumerate()
        .for_each(|(s, ob)| {
            let (u, at) = (src[s] as usize, place[s]);
            for hd in 0..heads {
                let part = &parts[u * heads + hd][at * len * dh..(at + 1) * len * dh];
                for (row, from) in ob.chunks_mut(h).zip(part.chunks(dh)) {
                    for (x, &v) in row[hd * dh..(hd + 1) * dh].iter_mut().zip(from) {
                        x.write(v);
                    }
                }
            }
        });
    // SAFETY: every row of every sequence has each head's columns written above, and the
    // heads tile a row.
    unsafe { o.set_len(d.n * len * h) };
    o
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
        let (o, _) = forward(qkv, d, self.mask, false);
        Ok((CpuStorage::F32(o), Shape::from((d.n, d.len, d.h))))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, g: &Tensor) -> Result<Option<Tensor>> {
        let d = self.dims(arg.shape())?;
        let dq = with_data(arg, |qkv| {
            with_data(g, |g| backward(qkv, g, d, self.mask, None))
        })??;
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
