//! The last position's attention, for a Transformer layer whose output is read at its last
//! position only (the UT's and TFT's last layer): the position's queries against every row,
//! with no key or value projected (the projection is carried through the queries and the
//! weighted rows instead), and its hand-written backward.

use super::*;

/// What the last position's attention computes and its backward reads: its queries
/// `q [n, h]` and, per sequence b and head, `qk [n, heads, h]` (the head's query carried through its key projection, so that a
/// score is one dot product with an input row), the softmax `probs [n, heads, l]` before
/// dropout, `xbar [n, heads, h]` (the input rows weighted by the dropped probabilities) and
/// `psum [n, heads]` (those probabilities' sum: 1 without dropout).
pub(super) struct LastAttention {
    q: Vec<f32>,
    qk: Vec<f32>,
    probs: Vec<f32>,
    xbar: Vec<f32>,
    psum: Vec<f32>,
}

/// Views of head `hd`'s `dh` columns in `[n, h]` rows, of its `h` columns in `[n, heads, h]`
/// rows, and of its `dh` rows of the key (`part` 1) or value (`part` 2) projection in
/// `W_in [3h, h]`.
fn head_cols(d: attention::Dims, hd: usize) -> View {
    View::dense(hd * (d.h / d.heads), d.n, d.h / d.heads, d.h)
}
fn head_rows(d: attention::Dims, hd: usize) -> View {
    View::dense(hd * d.h, d.n, d.h, d.heads * d.h)
}
fn head_weight(d: attention::Dims, part: usize, hd: usize) -> View {
    let dh = d.h / d.heads;
    View::dense((part * d.h + hd * dh) * d.h, dh, d.h, d.h)
}

/// Attention of the last position only, from its queries `q [n, h]`, the layer's input
/// `x [n·l, h]` and the packed input projection `in_w [3h, h]`, `in_b [3h]` → the output
/// `o [n, h]` and what backward needs. No key or value is projected: with `W_k`, `W_v` the
/// head's rows of the projection,
///
/// ```text
/// q · k_j = (W_kᵀ q) · x_j + q · b_k        Σ_j p_j v_j = W_v (Σ_j p_j x_j) + (Σ_j p_j) b_v
/// ```
///
/// and `q · b_k` is the same for every j, which the softmax ignores. Per sequence that is two
/// `h`-wide passes over its rows per head and two `[dh × h]` products, instead of projecting
/// every row's keys and values (`l · 2h²` multiply-adds).
pub(super) fn last_attention(
    q: Vec<f32>,
    x: &[f32],
    (in_w, in_b): (&[f32], &[f32]),
    d: attention::Dims,
    mask: Option<Mask>,
) -> (Vec<f32>, LastAttention) {
    let mask = mask.map(|m| (m, m.threshold(), m.scale()));
    let (n, len, h, heads) = (d.n, d.len, d.h, d.heads);
    let dh = h / heads;
    let scale = 1.0 / (dh as f32).sqrt();
    let par = threads_for(n, h, dh);
    let mut qk = zeroed(n * heads * h);
    for hd in 0..heads {
        gemm(
            &mut qk,
            head_rows(d, hd),
            false,
            &q,
            head_cols(d, hd),
            in_w,
            head_weight(d, 1, hd),
            1.0,
            par,
        );
    }
    let mut probs = zeroed(n * heads * len);
    let mut xbar = zeroed(n * heads * h);
    let mut psum = zeroed(n * heads);
    probs
        .par_chunks_mut(heads * len)
        .zip(xbar.par_chunks_mut(heads * h))
        .zip(psum.par_chunks_mut(heads))
        .enumerate()
        .for_each(|(b, ((pb, xb), sb))| {
            let xs = &x[b * len * h..(b + 1) * len * h];
            simd(
                #[inline(always)]
                || {
                    for hd in 0..heads {
                        let y = &mut pb[hd * len..(hd + 1) * len];
                        let qkh = &qk[(b * heads + hd) * h..][..h];
                        for (j, yj) in y.iter_mut().enumerate() {
                            *yj = scale * lane_dot(qkh, &xs[j * h..(j + 1) * h]);
                        }
                        softmax_rows(y, len);
                        let base = attention::mask_base(b, hd, len - 1, heads, len);
                        let acc = &mut xb[hd * h..(hd + 1) * h];
                        for (j, &yj) in y.iter().enumerate() {
                            let pj = match mask {
                                Some((m, thr, ms)) => yj * m.at(base + j as u64, thr, ms),
                                None => yj,
                            };
                            sb[hd] += pj;
                            let xj = &xs[j * h..(j + 1) * h];
                            acc.iter_mut().zip(xj).for_each(|(a, &v)| *a += pj * v);
                        }
                    }
                },
            )
        });
    // o = W_v xbar + psum · b_v, per head.
    let mut o = zeroed(n * h);
    for hd in 0..heads {
        gemm(
            &mut o,
            head_cols(d, hd),
            false,
            &xbar,
            head_rows(d, hd),
            in_w,
            head_weight(d, 2, hd).t(),
            1.0,
            par,
        );
    }
    let bv = &in_b[2 * h..];
    o.par_chunks_mut(h)
        .zip(psum.par_chunks(heads))
        .for_each(|(ob, sb)| {
            for (hd, &s) in sb.iter().enumerate() {
                let cols = hd * dh..(hd + 1) * dh;
                ob[cols.clone()]
                    .iter_mut()
                    .zip(&bv[cols])
                    .for_each(|(o, &b)| *o += s * b);
            }
        });
    let saved = LastAttention {
        q,
        qk,
        probs,
        xbar,
        psum,
    };
    (o, saved)
}

/// Backward of `last_attention` from `g = dL/do [n, h]`: `(d q [n, h], d x [n·l, h], d in_w's
/// key and value rows [2h, h], d in_b's [2h])`. The key bias gets no gradient: it shifts every
/// score of a row alike.
pub(super) fn last_attention_backward(
    x: &[f32],
    (in_w, in_b): (&[f32], &[f32]),
    s: &LastAttention,
    g: &[f32],
    d: attention::Dims,
    mask: Option<Mask>,
) -> [Vec<f32>; 4] {
    let mask = mask.map(|m| (m, m.threshold(), m.scale()));
    let (n, len, h, heads) = (d.n, d.len, d.h, d.heads);
    let dh = h / heads;
    let scale = 1.0 / (dh as f32).sqrt();
    let par = threads_for(n, h, dh);
    // [d W_k; d W_v] and [d b_k; d b_v], head by head.
    let mut dw = zeroed(2 * h * h);
    let mut db = zeroed(2 * h);
    let kv_rows = |part: usize, hd: usize| {
        let w = head_weight(d, part, hd);
        View {
            off: w.off - h * h,
            ..w
        }
    };
    // o = W_v xbar + psum b_v: d W_v = gᵀ xbar, d b_v = Σ psum g, d xbar = W_vᵀ g,
    // d psum = g · b_v (the bias term's share of each probability's gradient, below).
    let mut dxbar = zeroed(n * heads * h);
    for hd in 0..heads {
        gemm(
            &mut dw,
            kv_rows(2, hd),
            false,
            g,
            head_cols(d, hd).t(),
            &s.xbar,
            head_rows(d, hd),
            1.0,
            par,
        );
        gemm(
            &mut dxbar,
            head_rows(d, hd),
            false,
            g,
            head_cols(d, hd),
            in_w,
            head_weight(d, 2, hd),
            1.0,
            par,
        );
    }
    for (gb, sb) in g.chunks(h).zip(s.psum.chunks(heads)) {
        for (hd, &ps) in sb.iter().enumerate() {
            let cols = hd * dh..(hd + 1) * dh;
            db[h + cols.start..h + cols.end]
                .iter_mut()
                .zip(&gb[cols])
                .for_each(|(d, &g)| *d += ps * g);
        }
    }
    let bv = &in_b[2 * h..];
    let dpsum: Vec<f32> = g
        .chunks(h)
        .flat_map(|gb| {
            (0..heads).map(move |hd| lane_dot(&gb[hd * dh..][..dh], &bv[hd * dh..][..dh]))
        })
        .collect();
    let mut dqk = zeroed(n * heads * h);
    let mut dx = zeroed(n * len * h);
    dx.par_chunks_mut(len * h)
        .zip(dqk.par_chunks_mut(heads * h))
        .enumerate()
        .for_each_init(
            || vec![0f32; len],
            |dy, (b, (dxs, dqkb))| {
                let xs = &x[b * len * h..(b + 1) * len * h];
                simd(
                    #[inline(always)]
                    || {
                        for hd in 0..heads {
                            let y = &s.probs[(b * heads + hd) * len..][..len];
                            let dxb = &dxbar[(b * heads + hd) * h..][..h];
                            let qkh = &s.qk[(b * heads + hd) * h..][..h];
                            let dps = dpsum[b * heads + hd];
                            let base = attention::mask_base(b, hd, len - 1, heads, len);
                            // xbar = Σ p_j x_j: d p_j = d xbar · x_j (+ d psum), d x_j += p_j d xbar;
                            // p_j = y_j m_j: d y_j = d p_j m_j.
                            for j in 0..len {
                                let mj = match mask {
                                    Some((m, thr, ms)) => m.at(base + j as u64, thr, ms),
                                    None => 1.0,
                                };
                                let xj = &xs[j * h..(j + 1) * h];
                                dy[j] = (lane_dot(dxb, xj) + dps) * mj;
                                let pj = y[j] * mj;
                                dxs[j * h..(j + 1) * h]
                                    .iter_mut()
                                    .zip(dxb)
                                    .for_each(|(d, &v)| *d += pj * v);
                            }
                            // ds = y ⊙ (dy − Σ dy ⊙ y); s_j = scale qk · x_j:
                            // d qk = scale Σ ds_j x_j, d x_j += scale ds_j qk.
                            let dot = lane_dot(dy, y);
                            let dq = &mut dqkb[hd * h..(hd + 1) * h];
                            for j in 0..len {
                                let ds = scale * y[j] * (dy[j] - dot);
                                let xj = &xs[j * h..(j + 1) * h];
                                dq.iter_mut().zip(xj).for_each(|(d, &v)| *d += ds * v);
                                dxs[j * h..(j + 1) * h]
                                    .iter_mut()
                                    .zip(qkh)
                                    .for_each(|(d, &v)| *d += ds * v);
                            }
                        }
                    },
                )
            },
        );
    // qk = W_kᵀ q: d q = W_k d qk, d W_k = qᵀ d qk.
    let mut dq = zeroed(n * h);
    for hd in 0..heads {
        gemm(
            &mut dq,
            head_cols(d, hd),
            false,
            &dqk,
            head_rows(d, hd),
            in_w,
            head_weight(d, 1, hd).t(),
            1.0,
            par,
        );
        gemm(
            &mut dw,
            kv_rows(1, hd),
            false,
            &s.q,
            head_cols(d, hd).t(),
            &dqk,
            head_rows(d, hd),
            1.0,
            par,
        );
    }
    [dq, dx, dw, db]
}
