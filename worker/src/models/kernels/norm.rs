//! LayerNorm over the last axis (biased variance, eps inside the square root, as PyTorch).

use super::*;

/// Mean and 1/σ of one row (two passes).
#[inline(always)]
fn moments(row: &[f32], eps: f32) -> (f32, f32) {
    let n = row.len() as f32;
    let mean = lane_sum(row) / n;
    let mut s = [0f32; LANES];
    let c = row.chunks_exact(LANES);
    let tail: f32 = c.remainder().iter().map(|v| (v - mean) * (v - mean)).sum();
    for x in c {
        for k in 0..LANES {
            s[k] += (x[k] - mean) * (x[k] - mean);
        }
    }
    let var = (s.iter().sum::<f32>() + tail) / n;
    (mean, 1.0 / (var + eps).sqrt())
}

/// `y = (x − mean) / σ · w + b`, row by row (`h = w.len()` wide).
pub(super) fn forward(x: &[f32], w: &[f32], b: &[f32], eps: f32) -> Vec<f32> {
    let h = w.len();
    // SAFETY: every row of each block is written in full (the zip runs over all h columns).
    let (y, _) = unsafe {
        rows_written(x.len(), h, |y, r0| {
            let x = &x[r0 * h..][..y.len()];
            simd(
                #[inline(always)]
                || {
                    for (yr, xr) in y.chunks_mut(h).zip(x.chunks(h)) {
                        let (mean, rstd) = moments(xr, eps);
                        for ((y, &x), (&w, &b)) in yr.iter_mut().zip(xr).zip(w.iter().zip(b)) {
                            y.write((x - mean) * rstd * w + b);
                        }
                    }
                },
            )
        })
    };
    y
}

/// `(dx, dw, db)` from the input `x` and `g = dL/dy`.
pub(super) fn backward(
    x: &[f32],
    g: &[f32],
    w: &[f32],
    eps: f32,
) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let h = w.len();
    // SAFETY: every row of each block is written in full (the last loop runs over all h
    // columns of each row).
    let (dx, partials) = unsafe {
        rows_written(x.len(), h, |dx, r0| {
            let (x, g) = (&x[r0 * h..][..dx.len()], &g[r0 * h..][..dx.len()]);
            let (mut dw, mut db) = (vec![0f32; h], vec![0f32; h]);
            let mut xhat = vec![0f32; h];
            simd(
                #[inline(always)]
                || {
                    for ((dxr, xr), gr) in dx.chunks_mut(h).zip(x.chunks(h)).zip(g.chunks(h)) {
                        let (mean, rstd) = moments(xr, eps);
                        let (mut s1, mut s2) = ([0f32; LANES], [0f32; LANES]);
                        // Lane k of the sums takes the elements j ≡ k (mod LANES), in order:
                        // whole LANES-wide blocks (which vectorise), then the remainder.
                        let full = h - h % LANES;
                        let blocks = xhat[..full]
                            .chunks_exact_mut(LANES)
                            .zip(dw[..full].chunks_exact_mut(LANES))
                            .zip(db[..full].chunks_exact_mut(LANES))
                            .zip(xr[..full].chunks_exact(LANES))
                            .zip(gr[..full].chunks_exact(LANES))
                            .zip(w[..full].chunks_exact(LANES));
                        for (((((xh, dw), db), x), g), w) in blocks {
                            for k in 0..LANES {
                                xh[k] = (x[k] - mean) * rstd;
                                let d = g[k] * w[k];
                                s1[k] += d;
                                s2[k] += d * xh[k];
                                dw[k] += g[k] * xh[k];
                                db[k] += g[k];
                            }
                        }
                        for j in full..h {
                            let k = j - full;
                            xhat[j] = (xr[j] - mean) * rstd;
                            let d = gr[j] * w[j];
                            s1[k] += d;
                            s2[k] += d * xhat[j];
                            dw[j] += gr[j] * xhat[j];
                            db[j] += gr[j];
                        }
                        let m1 = s1.iter().sum::<f32>() / h as f32;
                        let m2 = s2.iter().sum::<f32>() / h as f32;
                        let terms = gr.iter().zip(w).zip(&xhat[..]);
                        let d = |((g, w), xh): ((&f32, &f32), &f32)| rstd * (g * w - m1 - xh * m2);
                        dxr.iter_mut().zip(terms).for_each(|(dx, t)| {
                            dx.write(d(t));
                        });
                    }
                },
            );
            (dw, db)
        })
    };
    // Added in block order, not rayon's thread-dependent tree (see `linear::sum_in_order`).
    let (dw, db): (Vec<_>, Vec<_>) = partials.into_iter().unzip();
    (dx, linear::sum_in_order(dw, h), linear::sum_in_order(db, h))
}

struct LayerNorm {
    eps: f32,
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
        if x.len() % w.len().max(1) != 0 || b.len() != w.len() {
            candle_core::bail!(
                "{}: shapes {:?} {:?} {:?}",
                self.name(),
                xl.dims(),
                wl.dims(),
                bl.dims()
            );
        }
        Ok((
            CpuStorage::F32(forward(x, w, b, self.eps)),
            xl.shape().clone(),
        ))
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
        let (dx, dw, db) = with_data(w, |w| {
            with_data(x, |x| with_data(g, |g| backward(x, g, w, self.eps)))
        })???;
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
