//! A Transformer's input tokens as one op: the input encoder (`fc_cast_*`, linear layers
//! with ReLU between them), the positional table and dropout, and the projection with the
//! modality flag folded in (`dim_adjust_proj`): `y = dropout(f(x) + pe) W₂ᵀ + b₂`.
//!
//! Why: as separate ops, backward handed the gradient of each token-sized intermediate to
//! candle, which zeroed a buffer of its size and added the gradient into it on one thread
//! while the other slept: three such passes per token stream (the objects', the body's,
//! the words'), 50 MB each for a UT 256 step's objects at B = 512. Here the intermediates
//! stay inside the op, the positions and the mask are applied in place, and the encoder's
//! parameters (variables, read outside candle's graph) give their gradients to the store
//! (`grads`). Each piece is the same computation as its op (the same GEMM calls, the same
//! f32 add, the same mask), so the numbers are those of the separate ops.
#![allow(unsafe_code)]

use super::positions::AddPositions;
use super::*;
use std::sync::Mutex;

static FUSED_TOKENS: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(true);

/// Turns this op off (the three ops run instead) and on again, for the benchmark to compare
/// both in one process. Both give the same numbers, bit for bit.
pub fn set_fused_tokens(on: bool) {
    FUSED_TOKENS.store(on, std::sync::atomic::Ordering::Relaxed);
}

/// The positional table, laid out as [`add_positions`](super::add_positions) takes it.
#[derive(Clone, Copy)]
pub struct Positions<'a> {
    /// The table's rows, `[period, h]`.
    pub table: &'a Tensor,
    /// Rows of the projected input to a position: row r has position `(r / inner) % period`.
    pub inner: usize,
}

/// One linear layer of the input encoder: weight `[out, in]`, bias, ReLU after it.
pub type Layer<'a> = (&'a Tensor, &'a Tensor, bool);

struct Tokens {
    /// The input encoder's layers (weight, bias, ReLU), variables read directly.
    layers: Vec<(Tensor, Tensor, bool)>,
    /// The positions and the mask applied to the encoder's output.
    positions: AddPositions,
    /// The input of each encoder layer after the first and the last projection's input
    /// (after the positions and dropout), for backward.
    saved: Mutex<Vec<Vec<f32>>>,
}

impl CustomOp3 for Tokens {
    fn name(&self) -> &'static str {
        "groundlab-tokens"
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
        let (x, w2, b2) = (
            cpu_f32(xs, xl, self.name())?,
            cpu_f32(ws, wl, self.name())?,
            cpu_f32(bs, bl, self.name())?,
        );
        let (m, k) = xl.shape().dims2()?;
        let (n, h) = wl.shape().dims2()?;
        let shapes = self
            .layers
            .iter()
            .map(|(w, _, _)| w.dims2())
            .collect::<Result<Vec<_>>>()?;
        let chained = shapes
            .iter()
            .try_fold(k, |d, &(o, i)| (i == d).then_some(o));
        if chained != Some(h) || b2.len() != n {
            candle_core::bail!(
                "{}: x {:?}, encoder {shapes:?}, W₂ {:?}, b₂ {:?}",
                self.name(),
                xl.dims(),
                wl.dims(),
                bl.dims()
            );
        }
        let mut saved: Vec<Vec<f32>> = Vec::with_capacity(self.layers.len());
        for (w, b, relu) in &self.layers {
            let input = saved.last().map_or(x, Vec::as_slice);
            let (o, i) = w.dims2()?;
            let y = with_all_data([w, b], |[w, b]| {
                linear::forward(input, w, b, (m, i, o), *relu)
            })?;
            saved.push(y);
        }
        let mid = saved.last_mut().expect("the encoder has layers");
        self.positions.add_in_place(mid);
        let y = linear::forward(mid, w2, b2, (m, h, n), false);
        *self.saved.lock().expect("tokens state") = saved;
        Ok((CpuStorage::F32(y), Shape::from((m, n))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w2: &Tensor,
        b2: &Tensor,
        _res: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let saved = self.saved.lock().expect("tokens state");
        let (m, _) = x.dims2()?;
        let (n, h) = w2.dims2()?;
        let mid = saved.last().expect("the encoder has layers");
        // `with_data` makes the incoming gradient contiguous if a consumer's backward left
        // it strided.
        let (mut g_above, dw2, db2) = with_data(g, |g| {
            with_data(w2, |w2| linear::backward_new(g, mid, w2, (m, h, n)))
        })??;
        if let Some(mask) = self.positions.mask {
            mask_in_place(&mut g_above, mask);
        }
        for (k, (w, b, _)) in self.layers.iter().enumerate().rev() {
            let (o, i) = w.dims2()?;
            let (dw, db) = if k == 0 {
                // The input is the data: it needs no gradient (`linear::backward_wanted`).
                with_all_data([x, w], |[x, w]| {
                    linear::backward(&g_above, x, w, (m, i, o), None)
                })?
            } else {
                let input = &saved[k - 1];
                let (mut dx, dw, db) =
                    with_data(w, |w| linear::backward_new(&g_above, input, w, (m, i, o)))?;
                if self.layers[k - 1].2 {
                    linear::relu_backward(&mut dx, input);
                }
                g_above = dx;
                (dw, db)
            };
            grads::give_read(self.name(), w, tensor(dw, w)?)?;
            grads::give_read(self.name(), b, tensor(db, b)?)?;
        }
        Ok((
            None,
            grads::give(w2, Tensor::from_vec(dw2, (n, h), x.device())?),
            grads::give(b2, Tensor::from_vec(db2, n, x.device())?),
        ))
    }
}

/// `dropout(f(x) + pe) W₂ᵀ + b₂` for the data `x [m, k]` (no gradient), the input encoder
/// `f` (`layers`, each `act(· Wᵀ + b)`), the positions `pe`, `W₂ [n, h]`, `b₂ [n]`: one op
/// where the encoder's parameters are variables it can read directly ([`Tokens`]), else
/// the separate ops ([`linear`](super::linear), [`add_positions`](super::add_positions)),
/// which give the same numbers.
pub fn tokens(
    x: &Tensor,
    layers: &[Layer],
    pe: Positions,
    mask: Option<Mask>,
    (w2, b2): (&Tensor, &Tensor),
) -> Result<Tensor> {
    let params: Vec<&Tensor> = layers.iter().flat_map(|(w, b, _)| [*w, *b]).collect();
    let one_op = FUSED_TOKENS.load(std::sync::atomic::Ordering::Relaxed)
        && !layers.is_empty()
        && !x.track_op()
        && grads::reads_directly(&params)
        && (w2.track_op() || b2.track_op());
    if !one_op {
        let mut y = x.clone();
        for (w, b, relu) in layers {
            y = super::linear(&y, w, b, *relu)?;
        }
        let y = super::add_positions(&y, pe.table, pe.inner, mask)?;
        return super::linear(&y, w2, b2, false);
    }
    let h = w2.dim(1)?;
    let positions = AddPositions::new(
        pe.table,
        pe.inner,
        mask,
        &[x.dim(0)?, h],
        "groundlab-tokens",
    )?;
    x.contiguous()?.apply_op3(
        &w2.contiguous()?,
        &b2.contiguous()?,
        Tokens {
            layers: layers
                .iter()
                .map(|(w, b, relu)| ((*w).clone(), (*b).clone(), *relu))
                .collect(),
            positions,
            saved: Mutex::new(Vec::new()),
        },
    )
}
