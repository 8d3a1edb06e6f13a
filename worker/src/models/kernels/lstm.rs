//! The LSTM recurrence and its backward through time.
//!
//! The state is kept feature-major (`[h][B]`, gates `[h][4][B]`): each step's GEMM then
//! produces a tall `4h × B` block rather than a wide `B × 4h` one, which the GEMM runs
//! about twice as fast at small batch sizes, and the four gates of one unit sit together.
//! The rows of `W_hh` are permuted to that gate order once per call.
//!
//! The batch is cut into groups of [`seqs`] sequences that run forward and backward through
//! time as independent single-threaded tasks: sequences never interact in the recurrence,
//! so this needs no synchronisation per time step (a fork and join per step and phase had
//! left one of two cores idle for about a sixth of an LSTM training step).

use super::*;
use std::sync::Mutex;

/// One LSTM layer: `x [B, len, d_in]`, `W_ih`, `[W_hh | b]` (or, with `whh`, the bias `b`
/// alone) → every step's output `[B, len, h]`, from a zero state (gates i, f, g, o). The
/// gate activations and cell states of the forward pass are kept for backward (in the op,
/// which the graph owns and drops with itself).
struct LstmRecurrence {
    /// Sequences per group ([`seqs`]).
    seqs: usize,
    /// `W_hh`, a variable read outside candle's graph, its gradient handed to the store
    /// (`grads`); `None`: it comes packed with the bias as the third input.
    whh: Option<Tensor>,
    saved: Mutex<Option<Saved>>,
}

struct Saved {
    /// One per group of [`seqs`] sequences, in batch order.
    chunks: Vec<Chunk>,
    /// `W_hh` with rows in unit-major gate order (`[h][4]` × h).
    wp: Vec<f32>,
}

/// What one group of `bsz` sequences keeps for backward.
struct Chunk {
    /// `[len][h][4][bsz]`: i, f, g, o after their activations.
    gates: Vec<f32>,
    /// `[len][h][bsz]`: cell states.
    cs: Vec<f32>,
}

/// Sequences per independent group of the recurrence, for a batch of `bsz` on a pool of
/// `threads`: the size whose groups, shared out between the threads, run the recurrence's
/// products fastest. gemm turns each step's `[4h × bsz]` product to `bsz` rows; on AVX-512
/// (16 lanes) a group of 16 is one vector of rows with 6 accumulators, fewer than the 8
/// FMAs two pipes with a 4-cycle latency keep in flight, and larger groups fill the
/// microkernel better. Measured on the LSTM-flat 512 recurrence, one thread (Zen 5 EPYC,
/// `examples/gemm_shapes.rs`, docs/perf-history.md), in GFLOP/s for 16 / 32 / 64
/// sequences: AVX-512 99 / 165 / 184, AVX2 (8 lanes, two vectors already at 16) 102 / 94 /
/// 96. But a group is one task: at B = 64 on two threads one group of 64 would leave a
/// thread idle, so each size's rate is weighed by the share of the threads its groups keep
/// busy, `G / (threads · ⌈G / threads⌉)` for G groups. Results do not depend on the group
/// size (`the_group_size_changes_no_bit_of_outputs_or_gradients`: gemm sums each element
/// over the depth in blocks set by the depth and the microkernel, never by the row count),
/// so neither the ISA nor the thread count moves a trajectory through this choice.
fn seqs(bsz: usize, threads: usize) -> usize {
    let rates: &[(usize, f64)] = if isa() == "avx512" {
        &[(16, 99.0), (32, 165.0), (64, 184.0)]
    } else {
        &[(16, 102.0), (32, 94.0), (64, 96.0)]
    };
    let threads = threads.max(1);
    let speed = |&(size, rate): &(usize, f64)| {
        let groups = bsz.div_ceil(size).max(1);
        rate * groups as f64 / (threads * groups.div_ceil(threads)) as f64
    };
    rates
        .iter()
        .max_by(|a, b| speed(a).total_cmp(&speed(b)))
        .map_or(16, |&(size, _)| size)
}

#[inline(always)]
fn sigm(x: f32) -> f32 {
    1.0 / (1.0 + exp(-x))
}

#[inline(always)]
fn tanh(x: f32) -> f32 {
    // 2σ(2x) − 1, through the vectorisable exp (|error| ~1e-7, as `f32::tanh`).
    let e = exp(-2.0 * x.abs());
    let t = (1.0 - e) / (1.0 + e);
    if x < 0.0 {
        -t
    } else {
        t
    }
}

/// One unit's `[4][bsz]` block of gate values as its four rows (i, f, g, o).
#[inline(always)]
fn gate_rows(g: &mut [f32], bsz: usize) -> [&mut [f32]; 4] {
    let (i, rest) = g.split_at_mut(bsz);
    let (f, rest) = rest.split_at_mut(bsz);
    let (gg, o) = rest.split_at_mut(bsz);
    [i, f, gg, o]
}

/// Calls `f` on the lane blocks of a batch of `bsz`: eight sequences at a time, then the rest.
/// (A plain loop over a 16-sequence group fell entirely into the scalar remainder of LLVM's
/// vectorised loop.)
#[inline(always)]
fn by_lanes(bsz: usize, mut f: impl FnMut(std::ops::Range<usize>)) {
    for b0 in (0..bsz).step_by(LANES8) {
        f(b0..bsz.min(b0 + LANES8));
    }
}

/// Lanes per block of the cell loops: the loops below run on local arrays of this width, so
/// they vectorise without the run-time alias checks LLVM will not pay for a short loop over
/// the caller's slices.
const LANES8: usize = 8;

/// `dst[..n] ← src[..n]` into a zero-padded block.
#[inline(always)]
fn block(src: &[f32]) -> [f32; LANES8] {
    let mut x = [0f32; LANES8];
    x[..src.len()].copy_from_slice(src);
    x
}

/// One step of the cell for at most eight sequences: the pre-activations `g` (i, f, g, o)
/// become the activations, `cn = f ⊙ cp + i ⊙ g`, `hn = o ⊙ tanh(cn)`.
#[inline(always)]
fn cell_forward(g: [&mut [f32]; 4], cp: &[f32], cn: &mut [f32], hn: &mut [f32]) {
    let n = cn.len();
    let (mut i, mut f) = (block(&g[0][..n]), block(&g[1][..n]));
    let (mut gg, mut o) = (block(&g[2][..n]), block(&g[3][..n]));
    let cp = block(&cp[..n]);
    let (mut c, mut hv) = ([0f32; LANES8], [0f32; LANES8]);
    for b in 0..LANES8 {
        (i[b], f[b], gg[b], o[b]) = (sigm(i[b]), sigm(f[b]), tanh(gg[b]), sigm(o[b]));
        c[b] = f[b] * cp[b] + i[b] * gg[b];
        hv[b] = o[b] * tanh(c[b]);
    }
    for (dst, src) in g.into_iter().zip([i, f, gg, o]) {
        dst[..n].copy_from_slice(&src[..n]);
    }
    cn.copy_from_slice(&c[..n]);
    hn.copy_from_slice(&hv[..n]);
}

/// Backward through one step of the cell for at most eight sequences: from the activations
/// `a` (i, f, g, o), `[c, c_prev, dL/dh from the output, dL/dh from the next step]` and `dc`
/// (dL/dc from the next step, replaced by dL/dc_prev), the pre-activation gradients `dg`.
#[inline(always)]
fn cell_backward(a: [&[f32]; 4], s: [&[f32]; 4], dc: &mut [f32], dg: [&mut [f32]; 4]) {
    let n = dc.len();
    let (i, f, g, o) = (
        block(&a[0][..n]),
        block(&a[1][..n]),
        block(&a[2][..n]),
        block(&a[3][..n]),
    );
    let (cn, cp) = (block(&s[0][..n]), block(&s[1][..n]));
    let (gor, dhr) = (block(&s[2][..n]), block(&s[3][..n]));
    let mut d = block(dc);
    let mut out = [[0f32; LANES8]; 4];
    for b in 0..LANES8 {
        let tc = tanh(cn[b]);
        let dhv = gor[b] + dhr[b];
        let dcv = d[b] + dhv * o[b] * (1.0 - tc * tc);
        out[0][b] = dcv * g[b] * i[b] * (1.0 - i[b]);
        out[1][b] = dcv * cp[b] * f[b] * (1.0 - f[b]);
        out[2][b] = dcv * i[b] * (1.0 - g[b] * g[b]);
        out[3][b] = dhv * tc * o[b] * (1.0 - o[b]);
        d[b] = dcv * f[b];
    }
    for (dst, src) in dg.into_iter().zip(out) {
        dst[..n].copy_from_slice(&src[..n]);
    }
    dc.copy_from_slice(&d[..n]);
}

/// Which way [`relayout`] moves a step.
#[derive(Clone, Copy, PartialEq)]
enum Way {
    /// From the caller's rows into the step's gate block.
    ToGates,
    /// From the step's gate block back into the caller's rows.
    ToRows,
}

/// Moves step `t` of a group between the caller's layout, where gate `q` of unit `j` of
/// sequence `b` is `rows[(b·len + t)·4h + q·h + j]`, and the step's gate block, where it is
/// `gates[(j·4 + q)·bsz + b]`. By 8 × 8 register transposes (8 sequences × 8 units of one
/// gate; element by element this took 4–5 % of an LSTM forward, and the backward's writes
/// went one float per page); for other shapes 64 units at a time, so that the gate block
/// stays in L1 while each sequence's row is read or written along.
fn relayout(
    src: &[f32],
    dst: &mut [f32],
    t: usize,
    (len, h, bsz): (usize, usize, usize),
    way: Way,
) {
    let h4 = 4 * h;
    let row = |b: usize, q: usize, j: usize| (b * len + t) * h4 + q * h + j;
    let gate = |b: usize, q: usize, j: usize| (j * 4 + q) * bsz + b;
    if h.is_multiple_of(8) && bsz.is_multiple_of(8) {
        for q in 0..4 {
            for j in (0..h).step_by(8) {
                for b in (0..bsz).step_by(8) {
                    let (r, g) = (row(b, q, j), gate(b, q, j));
                    match way {
                        Way::ToGates => transpose8(&src[r..], len * h4, &mut dst[g..], 4 * bsz),
                        Way::ToRows => transpose8(&src[g..], 4 * bsz, &mut dst[r..], len * h4),
                    }
                }
            }
        }
        return;
    }
    for j0 in (0..h).step_by(64) {
        for b in 0..bsz {
            for q in 0..4 {
                for j in j0..h.min(j0 + 64) {
                    match way {
                        Way::ToGates => dst[gate(b, q, j)] = src[row(b, q, j)],
                        Way::ToRows => dst[row(b, q, j)] = src[gate(b, q, j)],
                    }
                }
            }
        }
    }
}

/// `W_hh` (the first h columns of each row of `wb`, `stride` apart: `h + 1` in `[W_hh | b]`,
/// `h` in `W_hh` alone) with its rows reordered from gate-major (`q·h + j`) to unit-major
/// (`j·4 + q`).
fn permute_rows(wb: &[f32], h: usize, stride: usize) -> Vec<f32> {
    let mut wp = vec![0f32; 4 * h * h];
    for j in 0..h {
        for q in 0..4 {
            let r = (q * h + j) * stride;
            wp[(j * 4 + q) * h..(j * 4 + q + 1) * h].copy_from_slice(&wb[r..r + h]);
        }
    }
    wp
}

/// The forward recurrence of one group of sequences, single-threaded: `xi [bsz, len, 4h]`
/// → `hs [bsz, len, h]` (written in place) and the gates and cells backward needs.
fn forward_chunk(xi: &[f32], wp: &[f32], hs: &mut [f32], (len, h): (usize, usize)) -> Chunk {
    let h4 = 4 * h;
    let bsz = hs.len() / (len * h);
    let step = h4 * bsz;
    let mut gates = vec![0f32; len * step];
    let mut cs = vec![0f32; len * h * bsz];
    let mut ht = vec![0f32; h * bsz];
    let zeros = vec![0f32; bsz];
    for t in 0..len {
        let gt = &mut gates[t * step..(t + 1) * step];
        // The input projections of step t, into the gate layout.
        relayout(xi, gt, t, (len, h, bsz), Way::ToGates);
        if t > 0 {
            gemm(
                gt,
                View::dense(0, h4, bsz, bsz),
                true,
                wp,
                View::dense(0, h4, h, h),
                &ht,
                View::dense(0, h, bsz, bsz),
                1.0,
                gemm::Parallelism::None,
            );
        }
        let (before, now) = cs.split_at_mut(t * h * bsz);
        let cprev = (t > 0).then(|| &before[(t - 1) * h * bsz..]);
        let cnow = &mut now[..h * bsz];
        simd(
            #[inline(always)]
            || {
                for (j, ((g, cn), hn)) in gt
                    .chunks_mut(4 * bsz)
                    .zip(cnow.chunks_mut(bsz))
                    .zip(ht.chunks_mut(bsz))
                    .enumerate()
                {
                    let [gi, gf, gg, go] = gate_rows(g, bsz);
                    let cp = cprev.map_or(&zeros[..], |cp| &cp[j * bsz..(j + 1) * bsz]);
                    by_lanes(
                        bsz,
                        #[inline(always)]
                        |r| {
                            let rr = || r.clone();
                            cell_forward(
                                [&mut gi[rr()], &mut gf[rr()], &mut gg[rr()], &mut go[rr()]],
                                &cp[rr()],
                                &mut cn[rr()],
                                &mut hn[rr()],
                            )
                        },
                    );
                }
            },
        );
        for b in 0..bsz {
            let row = &mut hs[(b * len + t) * h..(b * len + t + 1) * h];
            for (j, v) in row.iter_mut().enumerate() {
                *v = ht[j * bsz + b];
            }
        }
    }
    Chunk { gates, cs }
}

/// Backward through time for one group of `bsz` sequences, single-threaded: `g [bsz, len,
/// h]` (dL/d outputs) → `dxi [bsz, len, 4h]`, written in place.
fn backward_chunk(c: &Chunk, wpt: &[f32], g: &[f32], dxi: &mut [f32], (len, h): (usize, usize)) {
    let h4 = 4 * h;
    let bsz = g.len() / (len * h);
    let step = h4 * bsz;
    let zeros = vec![0f32; bsz];
    // This step's output gradients, [h][bsz].
    let mut go = vec![0f32; h * bsz];
    let mut dht = vec![0f32; h * bsz];
    let mut dct = vec![0f32; h * bsz];
    let mut dgt = vec![0f32; step];
    for t in (0..len).rev() {
        let gt = &c.gates[t * step..(t + 1) * step];
        let cnow = &c.cs[t * h * bsz..(t + 1) * h * bsz];
        let cprev = (t > 0).then(|| &c.cs[(t - 1) * h * bsz..t * h * bsz]);
        for b in 0..bsz {
            let row = &g[(b * len + t) * h..][..h];
            for (j, &v) in row.iter().enumerate() {
                go[j * bsz + b] = v;
            }
        }
        simd(
            #[inline(always)]
            || {
                for (j, ((dg, dcr), dhr)) in dgt
                    .chunks_mut(4 * bsz)
                    .zip(dct.chunks_mut(bsz))
                    .zip(dht.chunks(bsz))
                    .enumerate()
                {
                    let gr = &gt[j * 4 * bsz..(j + 1) * 4 * bsz];
                    let (gi, gf) = (&gr[..bsz], &gr[bsz..2 * bsz]);
                    let (gg, gout) = (&gr[2 * bsz..3 * bsz], &gr[3 * bsz..]);
                    let cn = &cnow[j * bsz..(j + 1) * bsz];
                    let cp = cprev.map_or(&zeros[..], |cp| &cp[j * bsz..(j + 1) * bsz]);
                    let gor = &go[j * bsz..(j + 1) * bsz];
                    let [dgi, dgf, dgg, dgo] = gate_rows(dg, bsz);
                    by_lanes(
                        bsz,
                        #[inline(always)]
                        |r| {
                            let rr = || r.clone();
                            cell_backward(
                                [&gi[rr()], &gf[rr()], &gg[rr()], &gout[rr()]],
                                [&cn[rr()], &cp[rr()], &gor[rr()], &dhr[rr()]],
                                &mut dcr[rr()],
                                [
                                    &mut dgi[rr()],
                                    &mut dgf[rr()],
                                    &mut dgg[rr()],
                                    &mut dgo[rr()],
                                ],
                            )
                        },
                    );
                }
            },
        );
        // Back to the caller's layout.
        relayout(&dgt, dxi, t, (len, h, bsz), Way::ToRows);
        if t > 0 {
            // dh_{t−1} = W_hhᵀ dG_t, in the permuted row order of both.
            gemm(
                &mut dht,
                View::dense(0, h, bsz, bsz),
                false,
                wpt,
                View::dense(0, h, h4, h4),
                &dgt,
                View::dense(0, h4, bsz, bsz),
                1.0,
                gemm::Parallelism::None,
            );
        }
    }
}

impl CustomOp3 for LstmRecurrence {
    fn name(&self) -> &'static str {
        "groundlab-lstm"
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        ws: &CpuStorage,
        wl: &Layout,
        rs: &CpuStorage,
        rl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let name = self.name();
        let (x, wih, wb) = (
            cpu_f32(xs, xl, name)?,
            cpu_f32(ws, wl, name)?,
            cpu_f32(rs, rl, name)?,
        );
        let (bsz, len, d_in) = xl.shape().dims3()?;
        let h4 = rl.dims().first().copied().unwrap_or(0);
        let h = h4 / 4;
        let want = match &self.whh {
            Some(whh) => whh.dims() == [h4, h] && rl.dims() == [h4],
            None => rl.dims() == [h4, h + 1],
        };
        if !h4.is_multiple_of(4) || !want || wl.shape().dims2()? != (h4, d_in) {
            candle_core::bail!(
                "{name}: W_ih {:?}, W_hh {:?} and [W_hh | b] or b {:?} for input width {d_in}",
                wl.dims(),
                self.whh.as_ref().map(|w| w.dims()),
                rl.dims()
            );
        }
        let (bias, wp) = match &self.whh {
            Some(whh) => (wb.to_vec(), with_data(whh, |w| permute_rows(w, h, h))?),
            None => (
                wb.chunks(h + 1).map(|r| r[h]).collect(),
                permute_rows(wb, h, h + 1),
            ),
        };
        // The input projections of every step at once (one large GEMM); they live only
        // inside this op, so their gradient never passes through candle's graph.
        let xi = linear::forward(x, wih, &bias, (bsz * len, d_in, h4), false);
        let mut hs = zeroed(bsz * len * h);
        // Groups of sequences run their whole recurrence as independent tasks: no fork and
        // join per time step, one single-threaded GEMM per step and group. The group size is
        // fixed (not the thread count's share), so results do not depend on the thread count.
        let seqs = self.seqs;
        let chunks: Vec<Chunk> = hs
            .par_chunks_mut(seqs * len * h)
            .zip(xi.par_chunks(seqs * len * h4))
            .map(|(hs, xi)| forward_chunk(xi, &wp, hs, (len, h)))
            .collect();
        *self.saved.lock().expect("lstm state") = Some(Saved { chunks, wp });
        Ok((CpuStorage::F32(hs), Shape::from((bsz, len, h))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        wih: &Tensor,
        wb: &Tensor,
        res: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (bsz, len, d_in) = x.dims3()?;
        let h4 = wb.dim(0)?;
        let h = h4 / 4;
        let guard = self.saved.lock().expect("lstm state");
        let Some(s) = guard.as_ref() else {
            candle_core::bail!("lstm: backward without a forward pass");
        };
        // The permuted W_hh transposed once, so each step's GEMM reads it row-major.
        let wpt = transposed(&s.wp, h4, h);
        let m = bsz * len;
        let want_dx = x.track_op();
        let (dx, dwih, db, dwhh) = with_data(g, |g| {
            with_data(res, |hs| {
                with_data(x, |x| {
                    with_data(wih, |wih| {
                        let mut dxi = zeroed(m * h4);
                        // Each group of sequences back through time on its own, as in forward.
                        let seqs = self.seqs;
                        dxi.par_chunks_mut(seqs * len * h4)
                            .zip(g.par_chunks(seqs * len * h))
                            .zip(s.chunks.par_iter())
                            .for_each(|((dxi, g), c)| backward_chunk(c, &wpt, g, dxi, (len, h)));
                        // dW_hh = Σ_t dG_tᵀ h_{t−1}: one GEMM over every (sequence, step) pair,
                        // against the outputs shifted by one step (zero before the first).
                        let mut hshift = zeroed(m * h);
                        hshift
                            .par_chunks_mut(len * h)
                            .zip(hs.par_chunks(len * h))
                            .for_each(|(d, s)| d[h..].copy_from_slice(&s[..(len - 1) * h]));
                        let dwhh = gemm_new(
                            (h4, h),
                            &dxi,
                            View::dense(0, m, h4, h4).t(),
                            &hshift,
                            View::dense(0, m, h, h),
                            1.0,
                            threads_for(h4, h, m),
                        );
                        drop(hshift);
                        // Through the input projection: dx, dW_ih and the bias (both biases
                        // receive the same gradient, dL/dxi summed over rows). No dx for an
                        // input no parameter reaches (the first layer's: the data).
                        let (dx, dwih, db) =
                            linear::backward_wanted(&dxi, x, wih, (m, d_in, h4), want_dx);
                        (dx, dwih, db, dwhh)
                    })
                })
            })
        })????;
        // The third input's gradient: the bias's, with W_hh's handed to the store, or
        // `[dW_hh | db]`.
        let third = match &self.whh {
            Some(whh) => {
                grads::give_read(self.name(), whh, tensor(dwhh, whh)?)?;
                db
            }
            None => {
                let mut dwb = zeroed(h4 * (h + 1));
                dwb.par_chunks_mut(h + 1)
                    .zip(dwhh.par_chunks(h))
                    .zip(&db)
                    .for_each(|((row, w), &b)| {
                        row[..h].copy_from_slice(w);
                        row[h] = b;
                    });
                dwb
            }
        };
        Ok((
            dx.map(|dx| tensor(dx, x)).transpose()?,
            grads::give(wih, tensor(dwih, wih)?),
            Some(tensor(third, wb)?),
        ))
    }
}

/// Every output of one LSTM layer, `[B, len, h]`, from its input `x [B, len, d_in]`, `W_ih
/// [4h, d_in]`, the summed biases `b = b_ih + b_hh [4h]` and `W_hh [4h, h]`, from a zero
/// state. One op: the input projections are computed inside it (and their gradient stays
/// inside it), so no `[B, len, 4h]` tensor passes through candle's graph, whose backward
/// would zero and add one on the calling thread.
pub fn lstm_layer(x: &Tensor, wih: &Tensor, bias: &Tensor, whh: &Tensor) -> Result<Tensor> {
    let bsz = x.dim(0)?;
    lstm_layer_grouped(x, wih, bias, whh, seqs(bsz, rayon::current_num_threads()))
}

/// [`lstm_layer`] with `seqs` sequences per group.
fn lstm_layer_grouped(
    x: &Tensor,
    wih: &Tensor,
    bias: &Tensor,
    whh: &Tensor,
    seqs: usize,
) -> Result<Tensor> {
    // W_hh read directly, its gradient handed to the store, saves the concatenation and
    // candle's passes through it; the bias (a sum of two) stays in candle's graph.
    let (third, whh) = if grads::reads_directly(&[whh]) {
        (bias.contiguous()?, Some(whh.clone()))
    } else {
        (Tensor::cat(&[whh, &bias.unsqueeze(1)?], 1)?, None)
    };
    x.contiguous()?.apply_op3(
        &wih.contiguous()?,
        &third,
        LstmRecurrence {
            seqs,
            whh,
            saved: Mutex::new(None),
        },
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::{Seeded, Source};
    use candle_core::{Device, Var};

    /// A tensor of uniform draws in `[-a, a)` from the seeded stream.
    fn uniform(r: &mut Seeded, shape: &[usize], a: f64) -> Result<Tensor> {
        let v = (0..shape.iter().product())
            .map(|_| r.range(-a, a) as f32)
            .collect();
        Tensor::from_vec(v, shape, &Device::Cpu)
    }

    /// The group size only decides which sequences share a task: every output and every
    /// gradient is the same to the bit for groups of 16, 32 and 64 (batches that leave a
    /// partial group, and one group of the whole batch), so the size can follow the ISA
    /// and the thread count without moving a trajectory. h = 160
    /// makes the backward recurrence's products 640 deep, past the 512 at which gemm splits
    /// the depth into blocks.
    #[test]
    fn the_group_size_changes_no_bit_of_outputs_or_gradients() -> Result<()> {
        let (b, len, d_in, h) = (40, 7, 24, 160);
        let mut r = Seeded::new(11, 0);
        let x = Var::from_tensor(&uniform(&mut r, &[b, len, d_in], 1.0)?)?;
        let wih = Var::from_tensor(&uniform(&mut r, &[4 * h, d_in], 0.2)?)?;
        let bias = Var::from_tensor(&uniform(&mut r, &[4 * h], 0.2)?)?;
        let whh = Var::from_tensor(&uniform(&mut r, &[4 * h, h], 0.2)?)?;
        let weights = uniform(&mut r, &[b, len, h], 1.0)?;
        let run = |seqs: usize| -> Result<Vec<Vec<f32>>> {
            let y = lstm_layer_grouped(&x, &wih, &bias, &whh, seqs)?;
            let grads = crate::models::backward(&(&y * &weights)?.sum_all()?)?;
            let mut out = vec![y.flatten_all()?.to_vec1::<f32>()?];
            for v in [&x, &wih, &bias, &whh] {
                let g = grads
                    .get(v.as_tensor())
                    .expect("every input gets a gradient");
                out.push(g.flatten_all()?.to_vec1::<f32>()?);
            }
            Ok(out)
        };
        let a = run(16)?;
        for seqs in [32, 64] {
            let c = run(seqs)?;
            for (k, (a, c)) in a.iter().zip(&c).enumerate() {
                let same = a.iter().zip(c).all(|(p, q)| p.to_bits() == q.to_bits());
                assert!(
                    same,
                    "groups of {seqs}: part {k} (output, then dx, dW_ih, db, dW_hh) differs"
                );
            }
        }
        Ok(())
    }

    /// The group size keeps every thread busy before it fills the microkernel: one group a
    /// thread at B = 64 on two threads, the largest groups when there are many per thread,
    /// the smallest when there are more threads than sequences to share.
    #[test]
    fn groups_fill_the_threads_first() {
        let avx512 = isa() == "avx512";
        assert_eq!(seqs(64, 2), if avx512 { 32 } else { 16 });
        assert_eq!(seqs(512, 2), if avx512 { 64 } else { 16 });
        assert_eq!(seqs(512, 16), if avx512 { 32 } else { 16 });
        assert_eq!(seqs(64, 16), 16);
        assert_eq!(seqs(1, 1), if avx512 { 64 } else { 16 });
        assert_eq!(seqs(40, 0), if avx512 { 64 } else { 16 });
    }
}
