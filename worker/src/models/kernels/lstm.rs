//! The LSTM recurrence and its backward through time.

use super::*;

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
