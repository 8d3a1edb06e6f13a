//! The linear layer `act(x Wᵀ + b)`: bias written before the GEMM accumulates onto it,
//! ReLU applied in place; backward by two GEMMs and a column sum.

use super::*;

/// `y [m, n] = act(x [m, k] · W [n, k]ᵀ + b [n])`.
pub(super) fn forward(
    x: &[f32],
    w: &[f32],
    b: &[f32],
    (m, k, n): (usize, usize, usize),
    relu: bool,
) -> Vec<f32> {
    forward_reading(x, w, b, (m, k, n), relu, dense_weight(m))
}

/// [`forward`], the GEMM reading a dense copy of `Wᵀ` when `dense`, else W through a
/// transposed view.
fn forward_reading(
    x: &[f32],
    w: &[f32],
    b: &[f32],
    (m, k, n): (usize, usize, usize),
    relu: bool,
    dense: bool,
) -> Vec<f32> {
    assert_eq!(b.len(), n, "linear: bias width");
    // A tall product reads a dense copy of Wᵀ (see `dense_weight`).
    let wt;
    let (wb, wv) = if dense {
        wt = transposed(w, n, k);
        (&wt[..], View::dense(0, k, n, n))
    } else {
        (w, View::dense(0, n, k, k).t())
    };
    let relu_rows = |c: &mut [f32]| {
        simd(
            #[inline(always)]
            || c.iter_mut().for_each(|v| *v = v.max(0.0)),
        )
    };
    // Every row of `rows` a copy of the n-wide bias.
    let bias_rows = |rows: &mut [std::mem::MaybeUninit<f32>]| {
        for row in rows.chunks_mut(n) {
            // SAFETY: `row` is n floats wide and `b` (an input, not the output) holds n.
            unsafe { std::ptr::copy_nonoverlapping(b.as_ptr(), row.as_mut_ptr().cast(), n) };
        }
    };
    if let Some(block) = row_block(m, n, k) {
        // One task per row block writes the block's bias rows, runs its GEMM onto them and
        // applies the ReLU, while the rows are in cache: written for the whole output
        // first, as below, they went out to memory and came back for the GEMM (3 % of a
        // UT B = 512 step). The blocks and the calls are those of `gemm`'s own row blocks,
        // so the numbers are the same to the bit.
        // SAFETY: each task writes every element of its rows (the bias copies) before it
        // reads any of them; `x` and the weight are inputs, not the output.
        let (y, _) = unsafe {
            par_written(m * n, block * n, |piece, off| {
                bias_rows(piece);
                let piece = &mut *(piece as *mut [std::mem::MaybeUninit<f32>] as *mut [f32]);
                let rows = piece.len() / n;
                gemm(
                    piece,
                    View::dense(0, rows, n, n),
                    true,
                    x,
                    View::dense(off / n * k, rows, k, k),
                    wb,
                    wv,
                    1.0,
                    gemm::Parallelism::None,
                );
                if relu {
                    relu_rows(piece);
                }
            })
        };
        return y;
    }
    // SAFETY: every row is written in full, a copy of the bias.
    let (mut y, _) = unsafe { rows_written(m * n, n, |rows, _| bias_rows(rows)) };
    gemm(
        &mut y,
        View::dense(0, m, n, n),
        true,
        x,
        View::dense(0, m, k, k),
        wb,
        wv,
        1.0,
        threads_for(m, n, k),
    );
    if relu {
        y.par_chunks_mut(16384).for_each(relu_rows);
    }
    y
}

/// Zeroes `g` where the ReLU's output `y` is not positive.
pub(super) fn relu_backward(g: &mut [f32], y: &[f32]) {
    g.par_chunks_mut(16384)
        .zip(y.par_chunks(16384))
        .for_each(|(g, y)| {
            simd(
                #[inline(always)]
                || {
                    for (g, &y) in g.iter_mut().zip(y) {
                        if y <= 0.0 {
                            *g = 0.0;
                        }
                    }
                },
            )
        });
}

/// From `g = dL/dy` (already through the activation): `dL/dx` added to `dx` when given,
/// and `(dW, db)` returned ([`backward_new`] gives `dL/dx` as a new buffer).
pub(super) fn backward(
    g: &[f32],
    x: &[f32],
    w: &[f32],
    (m, k, n): (usize, usize, usize),
    dx: Option<&mut [f32]>,
) -> (Vec<f32>, Vec<f32>) {
    if let Some(dx) = dx {
        gemm(
            dx,
            View::dense(0, m, k, k),
            true,
            g,
            View::dense(0, m, n, n),
            w,
            View::dense(0, n, k, k),
            1.0,
            threads_for(m, k, n),
        );
    }
    let dw = gemm_new(
        (n, k),
        g,
        View::dense(0, m, n, n).t(),
        x,
        View::dense(0, m, k, k),
        1.0,
        threads_for(n, k, m),
    );
    (dw, column_sums(g, n))
}

/// As [`backward`], with `dx` a new buffer: `(dx, dW, db)`.
pub(super) fn backward_new(
    g: &[f32],
    x: &[f32],
    w: &[f32],
    (m, k, n): (usize, usize, usize),
) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let dx = gemm_new(
        (m, k),
        g,
        View::dense(0, m, n, n),
        w,
        View::dense(0, n, k, k),
        1.0,
        threads_for(m, k, n),
    );
    let (dw, db) = backward(g, x, w, (m, k, n), None);
    (dx, dw, db)
}

/// [`backward_new`] when `want_dx`, else only `(dW, db)` ([`backward`] without `dL/dx`): an
/// input no parameter reaches (a first layer's, the data) needs no gradient, and candle
/// would only zero a buffer for it and add the product to it.
pub(super) fn backward_wanted(
    g: &[f32],
    x: &[f32],
    w: &[f32],
    dims: (usize, usize, usize),
    want_dx: bool,
) -> (Option<Vec<f32>>, Vec<f32>, Vec<f32>) {
    if want_dx {
        let (dx, dw, db) = backward_new(g, x, w, dims);
        (Some(dx), dw, db)
    } else {
        let (dw, db) = backward(g, x, w, dims, None);
        (None, dw, db)
    }
}

/// Sums of the columns of a row-major matrix `width` wide, in parallel over row blocks.
pub(super) fn column_sums(g: &[f32], width: usize) -> Vec<f32> {
    let rows = rows_per_task(width);
    let partials: Vec<Vec<f32>> = g
        .par_chunks(rows * width)
        .map(|block| {
            let mut s = vec![0f32; width];
            simd(
                #[inline(always)]
                || {
                    for row in block.chunks(width) {
                        s.iter_mut().zip(row).for_each(|(s, &v)| *s += v);
                    }
                },
            );
            s
        })
        .collect();
    sum_in_order(partials, width)
}

/// The sum of per-block partial vectors, added in block order. Rayon's `reduce` would add
/// them in a tree whose shape depends on the thread count and on work stealing, and float
/// addition is not associative: the same step would differ in its last bits from run to
/// run. Blocks have a fixed size, so this order is the same whatever the threads.
pub(super) fn sum_in_order(partials: Vec<Vec<f32>>, width: usize) -> Vec<f32> {
    let mut total = vec![0f32; width];
    for p in partials {
        total.iter_mut().zip(&p).for_each(|(a, b)| *a += b);
    }
    total
}

struct Linear {
    relu: bool,
}

/// `(dL/dx when wanted, dL/dW, dL/db)`.
type Grads = (Option<Vec<f32>>, Vec<f32>, Vec<f32>);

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
        let y = forward(x, w, b, (m, k, n), self.relu);
        Ok((CpuStorage::F32(y), Shape::from((m, n))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        res: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (m, k) = x.dims2()?;
        let n = w.dim(0)?;
        let want_dx = x.track_op();
        // The incoming gradient is copied only to pass it back through the ReLU.
        let through = |g: &[f32]| -> Result<Grads> {
            with_data(w, |w| {
                with_data(x, |x| backward_wanted(g, x, w, (m, k, n), want_dx))
            })?
        };
        let (dx, dw, db) = if self.relu {
            let mut g = with_data(g, copied)?;
            with_data(res, |y| relu_backward(&mut g, y))?;
            through(&g)?
        } else {
            with_data(g, through)??
        };
        Ok((
            dx.map(|dx| Tensor::from_vec(dx, (m, k), x.device()))
                .transpose()?,
            grads::give(w, Tensor::from_vec(dw, (n, k), x.device())?),
            grads::give(b, Tensor::from_vec(db, n, x.device())?),
        ))
    }
}

/// `act(x Wᵀ + b)` for `x` `[m, k]`, `W` `[n, k]`, `b` `[n]`, ReLU when `relu`.
pub fn linear(x: &Tensor, w: &Tensor, b: &Tensor, relu: bool) -> Result<Tensor> {
    x.contiguous()?
        .apply_op3(&w.contiguous()?, &b.contiguous()?, Linear { relu })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::{Seeded, Source};

    /// The dense `Wᵀ` copy changes how gemm packs W, not what it sums: the same bits either
    /// way, in row blocks and in one product (a UT input projection's shape, and odd ones).
    #[test]
    fn a_dense_copy_of_the_weight_changes_no_bit() {
        let mut r = Seeded::new(5, 0);
        let mut next = || r.range(-0.5, 0.5) as f32;
        for (m, k, n) in [(2100, 48, 40), (1030, 256, 768), (333, 37, 29)] {
            let x: Vec<f32> = (0..m * k).map(|_| next()).collect();
            let w: Vec<f32> = (0..n * k).map(|_| next()).collect();
            let b: Vec<f32> = (0..n).map(|_| next()).collect();
            let dense = forward_reading(&x, &w, &b, (m, k, n), true, true);
            let view = forward_reading(&x, &w, &b, (m, k, n), true, false);
            let differ = dense
                .iter()
                .zip(&view)
                .filter(|(a, b)| a.to_bits() != b.to_bits())
                .count();
            assert_eq!(
                differ, 0,
                "[{m} x {k}] · [{k} x {n}]: {differ} elements differ"
            );
            assert!(dense.iter().any(|&v| v > 0.0), "ReLU left nothing");
        }
    }
}
