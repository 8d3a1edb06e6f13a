//! The ops the models are built from, each choosing its own path, as candle-nn's ops do: the
//! fused CPU kernel of [`kernels`] where it applies (f32 on the CPU), candle's
//! differentiable primitives otherwise — the composite path, which CUDA runs. Model files
//! call these and never ask which path runs.
//!
//! One switch for the whole worker: `GROUNDLAB_KERNELS=composite` (default `fused`) forces
//! the composite path on the CPU too — to check it against the fused one (the parity
//! fixtures pass on both) and to time the two — and the run's result records it (`compute`).
//! candle's own fused `softmax_last_dim`, `layer_norm` and `sdpa` have no backward pass, so
//! the composite path never uses them.

use super::kernels::{self, Assembly, EncoderParams, Mask, Rows, TracePrefix};
use crate::rng::Seeded;
use candle_core::{Result, Tensor, Var, D};
use std::cell::Cell;
use std::sync::OnceLock;

/// Which implementation the ops run where both exist.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Backend {
    /// Our fused CPU kernels (the default; off the CPU the composite path runs anyway).
    Fused,
    /// candle's differentiable primitives everywhere.
    Composite,
}

/// The environment variable that chooses the [`Backend`].
pub const ENV: &str = "GROUNDLAB_KERNELS";

impl Backend {
    pub fn name(self) -> &'static str {
        match self {
            Backend::Fused => "fused",
            Backend::Composite => "composite",
        }
    }

    /// The backend `GROUNDLAB_KERNELS` asks for; an unknown value is an error naming it.
    pub fn from_env() -> std::result::Result<Backend, String> {
        match std::env::var(ENV) {
            Err(_) => Ok(Backend::Fused),
            Ok(v) => match v.trim() {
                "" | "fused" => Ok(Backend::Fused),
                "composite" => Ok(Backend::Composite),
                other => Err(format!("{ENV}={other}: expected `fused` or `composite`")),
            },
        }
    }
}

thread_local! {
    static OVERRIDE: Cell<Option<Backend>> = const { Cell::new(None) };
}

/// The backend the ops of this thread run: [`with_backend`]'s if inside one, else the
/// environment's (read once; the worker refuses a bad value at start).
pub fn backend() -> Backend {
    static GLOBAL: OnceLock<Backend> = OnceLock::new();
    OVERRIDE
        .with(|o| o.get())
        .unwrap_or_else(|| *GLOBAL.get_or_init(|| Backend::from_env().unwrap_or(Backend::Fused)))
}

/// Runs `f` with the ops of the calling thread on `b` (tests compare the two paths in one
/// process; the model code runs on the calling thread, the kernels' own threads decide
/// nothing).
pub fn with_backend<R>(b: Backend, f: impl FnOnce() -> R) -> R {
    let before = OVERRIDE.with(|o| o.replace(Some(b)));
    let r = f();
    OVERRIDE.with(|o| o.set(before));
    r
}

/// Whether the fused kernel runs on `t`.
fn fused(t: &Tensor) -> bool {
    backend() == Backend::Fused && kernels::applies(t)
}

/// Whether the evaluation's shortcuts for pairs that share a trace (the first layer's
/// projection computed once per trace, and that layer attending grouped by trace) exist for
/// `t`: they are fused kernels only, and on the composite path their inputs would be work
/// thrown away.
pub fn shares_trace_work(t: &Tensor) -> bool {
    fused(t)
}

/// Train mode carries the generator of the dropout masks; eval mode draws none.
pub enum Mode<'a> {
    Eval,
    Train(&'a mut Seeded),
}

impl Mode<'_> {
    pub fn is_train(&self) -> bool {
        matches!(self, Mode::Train(_))
    }

    /// A dropout mask's seed from the generator, in train mode with `p > 0`.
    fn mask(&mut self, p: f64) -> Option<Mask> {
        match self {
            Mode::Train(rng) if p > 0.0 => Some(Mask {
                seed: rng.next_u64(),
                p,
            }),
            _ => None,
        }
    }
}

/// Inverted dropout with the mask of a seed drawn from the generator: element `i` is kept
/// when a hash of (seed, i) says so (`kernels::dropout`). Fused: the mask is hashed inside
/// the kernel and again in backward. Composite: the same mask is hashed here, on the host,
/// and uploaded, so a CUDA run (and `GROUNDLAB_KERNELS=composite`) drops exactly the
/// elements the fused CPU run drops: the randomness never depends on the device.
pub fn dropout(xs: &Tensor, p: f64, mode: &mut Mode) -> Result<Tensor> {
    let Some(mask) = mode.mask(p) else {
        return Ok(xs.clone());
    };
    if fused(xs) {
        return kernels::dropout(xs, mask);
    }
    let values = mask.values(xs.elem_count());
    let mask = Tensor::from_vec(values, xs.shape(), xs.device())?.to_dtype(xs.dtype())?;
    xs * mask
}

/// `dropout(xs + pe, p)` for a positional table `pe` that broadcasts to `xs` along one axis
/// (`[1, T, 1, h]` to `[B, T, N, h]`, `[1, S, h]` to `[B, S, h]`). Fused: one op, the add
/// inside dropout's pass and no gradient for the table (`kernels::add_positions`); the same
/// numbers as the two ops, which the composite path runs.
pub fn add_positions_dropout(xs: &Tensor, pe: &Tensor, p: f64, mode: &mut Mode) -> Result<Tensor> {
    if fused(xs) && kernels::fused_positions() && !pe.track_op() {
        if let Some((period, inner)) = table_axis(xs.dims(), pe.dims()) {
            let h = *xs.dims().last().expect("rank ≥ 1");
            let table = pe.reshape((period, h))?;
            return kernels::add_positions(xs, &table, inner, mode.mask(p));
        }
    }
    dropout(&xs.broadcast_add(pe)?, p, mode)
}

/// For a table of `pe` dimensions broadcast to `x`'s: its positions and the rows of x to each
/// (the product of x's dimensions between the table's axis and the last), when the table
/// varies along at most one axis besides the last and matches x there.
fn table_axis(x: &[usize], pe: &[usize]) -> Option<(usize, usize)> {
    let r = x.len();
    if r < 2 || pe.len() != r || pe[r - 1] != x[r - 1] {
        return None;
    }
    let axes: Vec<usize> = (0..r - 1).filter(|&a| pe[a] != 1).collect();
    match axes[..] {
        [] => Some((1, 1)),
        [a] if pe[a] == x[a] => Some((x[a], x[a + 1..r - 1].iter().product())),
        _ => None,
    }
}

/// `act(x Wᵀ + b)` over the last axis of `xs`. Fused (with a bias): one op, the bias and
/// ReLU applied as the GEMM's rows are written, backward by two GEMMs and a column sum.
pub fn linear(xs: &Tensor, weight: &Tensor, bias: Option<&Tensor>, relu: bool) -> Result<Tensor> {
    let dims = xs.dims().to_vec();
    let d_in = *dims.last().expect("rank ≥ 1");
    let m = xs.elem_count() / d_in;
    let x2 = xs.reshape((m, d_in))?;
    let y = match bias {
        Some(b) if fused(xs) => kernels::linear(&x2, weight, b, relu)?,
        bias => {
            let y = x2.matmul(&weight.t()?)?;
            let y = match bias {
                Some(b) => y.broadcast_add(b)?,
                None => y,
            };
            if relu {
                relu_torch(&y)?
            } else {
                y
            }
        }
    };
    let mut out = dims;
    *out.last_mut().expect("rank ≥ 1") = weight.dim(0)?;
    y.reshape(out)
}

/// `[x, e_hot] Wᵀ + b` for the one-hot flag `e_hot` of width `W.cols − x.cols` (the
/// Transformers' modality flag). Fused: the flag's column folded into the bias — no
/// concatenated copy of every row, and a GEMM of depth h instead of h + 2.
pub fn linear_flagged(xs: &Tensor, weight: &Tensor, bias: &Tensor, hot: usize) -> Result<Tensor> {
    let h = *xs.dims().last().expect("rank ≥ 1");
    let flags = weight.dim(1)? - h;
    if fused(xs) {
        let (folded, bias) = flag_folded(weight, bias, h, hot)?;
        return linear(xs, &folded, Some(&bias), false);
    }
    let mut shape = xs.dims().to_vec();
    *shape.last_mut().expect("rank") = flags;
    let one_hot: Vec<f32> = (0..flags).map(|k| f32::from(u8::from(k == hot))).collect();
    let flag = Tensor::from_vec(one_hot, flags, xs.device())?
        .to_dtype(xs.dtype())?
        .broadcast_as(shape)?;
    linear(
        &Tensor::cat(&[xs, &flag], xs.rank() - 1)?,
        weight,
        Some(bias),
        false,
    )
}

/// The weight `[n, h]` and bias of a flagged projection `[x, e_hot] Wᵀ + b` (W `[n, h +
/// flags]`) with the flag's column folded into the bias.
fn flag_folded(weight: &Tensor, bias: &Tensor, h: usize, hot: usize) -> Result<(Tensor, Tensor)> {
    let col = weight.narrow(1, h + hot, 1)?.squeeze(1)?;
    let folded = weight.narrow(1, 0, h)?.contiguous()?;
    Ok((folded, (bias + col)?))
}

/// A Transformer's input tokens: `linear_flagged(add_positions_dropout(f(xs), pe, p), fw,
/// fb, hot)`, the input encoder `f` of `xs [.., k]` (`fc`, linear layers each with or
/// without a ReLU), the positional table `pe` (broadcast along one axis, as
/// [`add_positions_dropout`] takes it) and dropout, then the flagged projection. Fused: one
/// op (`kernels::tokens`), whose intermediates' gradients never pass through candle's
/// store; the same numbers as the separate ops, which run where it does not apply.
pub fn tokens(
    xs: &Tensor,
    fc: &[kernels::Layer],
    pe: &Tensor,
    p: f64,
    mode: &mut Mode,
    (fw, fb): (&Tensor, &Tensor),
    hot: usize,
) -> Result<Tensor> {
    let mut dims = xs.dims().to_vec();
    let k = dims.pop().expect("rank ≥ 1");
    let m = dims.iter().product::<usize>();
    let h = match fc.last() {
        Some((w, _, _)) => w.dim(0)?,
        None => k,
    };
    dims.push(h);
    if fused(xs) && kernels::fused_positions() && !pe.track_op() && fw.dim(1)? > h {
        if let Some((period, inner)) = table_axis(&dims, pe.dims()) {
            let table = pe.reshape((period, h))?;
            let pe = kernels::Positions {
                table: &table,
                inner,
            };
            let (folded, bias) = flag_folded(fw, fb, h, hot)?;
            let x2 = xs.reshape((m, k))?;
            let y = kernels::tokens(&x2, fc, pe, mode.mask(p), (&folded, &bias))?;
            *dims.last_mut().expect("rank ≥ 1") = fw.dim(0)?;
            return y.reshape(dims);
        }
    }
    let mut y = xs.clone();
    for (w, b, relu) in fc {
        y = linear(&y, w, Some(b), *relu)?;
    }
    linear_flagged(&add_positions_dropout(&y, pe, p, mode)?, fw, fb, hot)
}

/// ReLU with PyTorch's derivative, 0 where the input is 0 (as the fused kernels have it).
/// candle's `relu` passes the gradient through at 0, and exact zeros are common: a layer
/// whose bias starts at 0 maps a padding word's zero vector to exactly 0, so the composite
/// path's first gradients (and, through Adam, its whole run) would differ from PyTorch's.
pub fn relu_torch(xs: &Tensor) -> Result<Tensor> {
    let positive = xs.gt(0.0)?.to_dtype(xs.dtype())?.detach();
    xs * positive
}

/// LayerNorm over the last axis.
pub fn layer_norm(xs: &Tensor, weight: &Tensor, bias: &Tensor, eps: f64) -> Result<Tensor> {
    if fused(xs) {
        return kernels::layer_norm(xs, weight, bias, eps);
    }
    let mean = xs.mean_keepdim(D::Minus1)?;
    let xc = xs.broadcast_sub(&mean)?;
    let var = xc.sqr()?.mean_keepdim(D::Minus1)?;
    let y = xc.broadcast_div(&(var + eps)?.sqrt()?)?;
    y.broadcast_mul(weight)?.broadcast_add(bias)
}

/// Softmax over the last axis from differentiable primitives.
pub fn softmax_last(xs: &Tensor) -> Result<Tensor> {
    let max = xs.max_keepdim(D::Minus1)?.detach();
    let e = xs.broadcast_sub(&max)?.exp()?;
    let s = e.sum_keepdim(D::Minus1)?;
    e.broadcast_div(&s)
}

pub fn sigmoid(xs: &Tensor) -> Result<Tensor> {
    (xs.neg()?.exp()? + 1.0)?.recip()
}

/// Multi-head attention without masks from the packed projection `qkv [n, l, 3h]` (each
/// row's queries, keys and values) → `[n, l, h]`, before the output projection; dropout `p`
/// on the probabilities.
pub fn attention(qkv: &Tensor, heads: usize, p: f64, mode: &mut Mode) -> Result<Tensor> {
    if fused(qkv) {
        return kernels::attention(qkv, heads, mode.mask(p));
    }
    let (n, l, h3) = qkv.dims3()?;
    let h = h3 / 3;
    let dh = h / heads;
    let split = |k: usize| -> Result<Tensor> {
        qkv.narrow(2, k * h, h)?
            .reshape((n, l, heads, dh))?
            .transpose(1, 2)?
            .contiguous()
    };
    let (q, k, v) = (split(0)?, split(1)?, split(2)?);
    // Scaling q (L × dh) rather than the scores (L × L), as PyTorch does.
    let q = (q * (1.0 / (dh as f64).sqrt()))?;
    let scores = q.matmul(&k.t()?)?;
    let pr = dropout(&softmax_last(&scores)?, p, mode)?;
    pr.matmul(&v)?.transpose(1, 2)?.reshape((n, l, h))
}

const LN_EPS: f64 = 1e-5;

/// A fused layer's four dropout masks in train mode (attention, after attention, inside
/// and after the feed-forward: the order the composite form draws them in).
fn layer_masks(p: f64, mode: &mut Mode) -> Option<kernels::LayerMasks> {
    match mode {
        Mode::Train(_) if p > 0.0 => Some([(); 4].map(|_| mode.mask(p).expect("train"))),
        _ => None,
    }
}

/// Whether fused layers on `n` sequences of `len` keep their attention softmax for a
/// backward.
fn keeps_softmax((n, len): (usize, usize), heads: usize, mode: &Mode) -> bool {
    mode.is_train() && kernels::keep_softmax(n, heads, len)
}

/// [`keeps_softmax`] for layers on `xs [n, l, h]`.
fn keeps_softmax_on(xs: &Tensor, heads: usize, mode: &Mode) -> Result<bool> {
    let (n, len, _) = xs.dims3()?;
    Ok(keeps_softmax((n, len), heads, mode))
}

/// The masks of a stack of `layers` fused layers, drawn in layer order.
fn stack_masks(layers: usize, p: f64, mode: &mut Mode) -> Vec<Option<kernels::LayerMasks>> {
    (0..layers).map(|_| layer_masks(p, mode)).collect()
}

/// Post-norm encoder layers one after another (each as [`encoder_layer`]) on `xs [n, l, h]`,
/// all but the last computing every row, the last `last` rows. Fused: one op for the whole
/// stack, the layers' dropout seeds drawn in layer order, as the layers one by one draw them.
pub fn encoder_stack(
    xs: &Tensor,
    ws: &[EncoderParams],
    heads: usize,
    p: f64,
    mode: &mut Mode,
    last: Rows,
) -> Result<Tensor> {
    if fused(xs) {
        let masks = stack_masks(ws.len(), p, mode);
        let keep = keeps_softmax_on(xs, heads, mode)?;
        return kernels::encoder_stack(xs, ws, heads, masks, last, keep);
    }
    let mut x = xs.clone();
    for (k, w) in ws.iter().enumerate() {
        x = encoder_layer(&x, w, heads, p, mode, Rows::of_layer(k, ws.len(), last))?;
    }
    Ok(x)
}

/// [`encoder_stack`] over [`sequences`]`(o, bd, tail, how)`. Fused: one op that assembles
/// the sequences itself (`kernels::encoder_stack_over`), so that their gradient goes to the
/// parts without passing through candle's store; the same numbers.
pub fn encoder_stack_over(
    parts: (&Tensor, &Tensor, &Tensor),
    how: Assembly,
    ws: &[EncoderParams],
    heads: usize,
    p: f64,
    mode: &mut Mode,
    last: Rows,
) -> Result<Tensor> {
    let (o, bd, tail) = parts;
    if fused(o) {
        if let Some(shape) = kernels::sequence_shape(o.dims(), bd.dims(), tail.dims(), how) {
            let masks = stack_masks(ws.len(), p, mode);
            let keep = keeps_softmax(shape, heads, mode);
            return kernels::encoder_stack_over(parts, how, ws, heads, masks, last, keep);
        }
    }
    encoder_stack(&sequences(o, bd, tail, how)?, ws, heads, p, mode, last)
}

/// One post-norm encoder layer (ReLU feed-forward of width h, dropout `p` in four places) of
/// `xs [n, l, h]`; `Rows::Last`: only the last position's output, `[n, 1, h]`. Fused: the
/// whole layer as one op, its four dropout seeds drawn in the order the composite form
/// draws its masks (attention, after attention, inside and after the feed-forward).
pub fn encoder_layer(
    xs: &Tensor,
    w: &EncoderParams,
    heads: usize,
    p: f64,
    mode: &mut Mode,
    rows: Rows,
) -> Result<Tensor> {
    if fused(xs) {
        let masks = layer_masks(p, mode);
        let keep = keeps_softmax_on(xs, heads, mode)?;
        return kernels::encoder_layer(xs, w, heads, masks, rows, keep);
    }
    let qkv = linear(xs, w.in_proj_weight, Some(w.in_proj_bias), false)?;
    let o = attention(&qkv, heads, p, mode)?;
    let a = linear(&o, w.out_proj_weight, Some(w.out_proj_bias), false)?;
    let a = dropout(&a, p, mode)?;
    let x = layer_norm(&(xs + a)?, w.norm1_weight, w.norm1_bias, LN_EPS)?;
    let f = dropout(
        &linear(&x, w.linear1_weight, Some(w.linear1_bias), true)?,
        p,
        mode,
    )?;
    let f = dropout(
        &linear(&f, w.linear2_weight, Some(w.linear2_bias), false)?,
        p,
        mode,
    )?;
    let y = layer_norm(&(x + f)?, w.norm2_weight, w.norm2_bias, LN_EPS)?;
    match rows {
        Rows::All => Ok(y),
        Rows::Last => {
            let l = y.dim(1)?;
            y.narrow(1, l - 1, 1)
        }
    }
}

/// [`encoder_layer`] in inference with the input projection given (`qkv`, as `linear` of
/// the layer's input projection gives it; rows that many sequences share projected once).
/// The composite path does not need it.
pub fn encoder_layer_projected(
    xs: &Tensor,
    qkv: &Tensor,
    w: &EncoderParams,
    heads: usize,
    rows: Rows,
) -> Result<Tensor> {
    if fused(xs) {
        return kernels::encoder_layer_projected(xs, qkv, w, heads, rows);
    }
    encoder_layer(xs, w, heads, 0.0, &mut Mode::Eval, rows)
}

/// [`encoder_layer`] in inference over sequences of a trace prefix and their pair's tail,
/// attending grouped by trace (see [`kernels::encoder_layer_grouped`]); the composite path
/// runs the plain layer.
pub fn encoder_layer_grouped(
    xs: &Tensor,
    prefix: &TracePrefix,
    tail_qkv: &Tensor,
    w: &EncoderParams,
    heads: usize,
) -> Result<Tensor> {
    if fused(xs) {
        return kernels::encoder_layer_grouped(xs, prefix, tail_qkv, w, heads);
    }
    encoder_layer(xs, w, heads, 0.0, &mut Mode::Eval, Rows::All)
}

/// One LSTM layer (PyTorch's gate order i, f, g, o; zero initial state) over
/// `seq [B, len, d_in]`: every step's output `[B, len, h]`, or with `last_only` the last
/// step's `[B, h]`. Fused: all input projections in one GEMM with both biases folded in, the
/// recurrence and its backward through time in one op.
pub fn lstm_layer(
    seq: &Tensor,
    (w_ih, b_ih): (&Tensor, &Tensor),
    (w_hh, b_hh): (&Tensor, &Tensor),
    last_only: bool,
) -> Result<Tensor> {
    let (b, len, _) = seq.dims3()?;
    if fused(seq) {
        let out = kernels::lstm_layer(seq, w_ih, &(b_ih + b_hh)?, w_hh)?;
        return if last_only {
            out.narrow(1, len - 1, 1)?.squeeze(1)
        } else {
            Ok(out)
        };
    }
    let h = w_hh.dim(1)?;
    // All input projections of the layer in one GEMM.
    let xi = linear(seq, w_ih, Some(b_ih), false)?; // [B, len, 4h]
    let mut hs = Tensor::zeros((b, h), seq.dtype(), seq.device())?;
    let mut cs = hs.clone();
    let mut outs = Vec::with_capacity(if last_only { 0 } else { len });
    for t in 0..len {
        let g = (xi.narrow(1, t, 1)?.squeeze(1)? + linear(&hs, w_hh, Some(b_hh), false)?)?;
        let i = sigmoid(&g.narrow(1, 0, h)?)?;
        let f = sigmoid(&g.narrow(1, h, h)?)?;
        let gg = g.narrow(1, 2 * h, h)?.tanh()?;
        let o = sigmoid(&g.narrow(1, 3 * h, h)?)?;
        cs = ((f * &cs)? + (i * gg)?)?;
        hs = (o * cs.tanh()?)?;
        if !last_only {
            outs.push(hs.clone());
        }
    }
    if last_only {
        Ok(hs)
    } else {
        Tensor::stack(&outs, 1)
    }
}

/// The attended sequences (see [`Assembly`]) from the objects `[B, T, N, h]`, the body
/// `[B, T, 1, h]` and the tail `[B, R, h]`. Fused: one op; composite: candle's
/// concatenations, permutations and broadcasts.
pub fn sequences(o: &Tensor, bd: &Tensor, tail: &Tensor, how: Assembly) -> Result<Tensor> {
    if fused(o) {
        return kernels::sequences(o, bd, tail, how);
    }
    sequences_composite(o, bd, tail, how)
}

/// [`sequences`] of pair k's trace `which[k]` (`o`, `bd` hold each distinct trace once) and
/// its tail `tail [B, R, h]`.
pub fn gathered_sequences(
    o: &Tensor,
    bd: &Tensor,
    which: &[u32],
    tail: &Tensor,
    how: Assembly,
) -> Result<Tensor> {
    if fused(o) {
        return kernels::gathered_sequences(o, bd, which, tail, how);
    }
    let idx = Tensor::from_slice(which, which.len(), o.device())?;
    let (o, bd) = (o.index_select(&idx, 0)?, bd.index_select(&idx, 0)?);
    sequences_composite(&o, &bd, tail, how)
}

/// The trace prefixes of the gathered sequences, where the layout starts each sequence
/// with its trace's rows (see [`kernels::trace_prefix`]); `None` on the composite path,
/// which has no grouped layer.
pub fn trace_prefix(
    po: &Tensor,
    pb: &Tensor,
    which: &[u32],
    how: Assembly,
) -> Result<Option<TracePrefix>> {
    if fused(po) {
        return kernels::trace_prefix(po, pb, which, how);
    }
    Ok(None)
}

fn sequences_composite(o: &Tensor, bd: &Tensor, tail: &Tensor, how: Assembly) -> Result<Tensor> {
    let (b, t, n, h) = o.dims4()?;
    let (e, r) = (n + 1, tail.dim(1)?);
    // [B, T, E + R, h]: every tail row repeated at each step.
    let per_step = || -> Result<Tensor> {
        let tb = tail.unsqueeze(1)?.broadcast_as((b, t, r, h))?;
        Tensor::cat(&[o, bd, &tb], 2)
    };
    match how {
        Assembly::Joint => Tensor::cat(
            &[&o.reshape((b, t * n, h))?, &bd.reshape((b, t, h))?, tail],
            1,
        ),
        Assembly::PerEntity => {
            let x = Tensor::cat(&[o, bd], 2)?
                .permute((0, 2, 1, 3))?
                .reshape((b * e, t, h))?;
            let tb = tail
                .unsqueeze(1)?
                .broadcast_as((b, e, r, h))?
                .reshape((b * e, r, h))?;
            Tensor::cat(&[&x, &tb], 1)
        }
        Assembly::PerToken => per_step()?
            .permute((0, 2, 1, 3))?
            .reshape((b * (e + r), t, h)),
        Assembly::PerStep => per_step()?.reshape((b * t, e + r, h)),
    }
}

/// Adam's moments and a parameter, updated by one step with gradient `g` (`lr_t`: the
/// learning rate over the first moment's bias correction; `bc2`: the second's). Fused: one
/// pass in place; composite: new tensors for the moments, the parameter set.
#[allow(clippy::too_many_arguments)]
pub fn adam_update(
    var: &Var,
    g: &Tensor,
    m: &mut Tensor,
    v: &mut Tensor,
    (b1, b2, eps): (f64, f64, f64),
    lr_t: f64,
    bc2: f64,
) -> Result<()> {
    let t = var.as_tensor();
    if fused(t) && t.is_contiguous() {
        return kernels::adam_update(t, g, m, v, (b1, b2, eps), lr_t, bc2);
    }
    let m2 = ((&*m * b1)? + (g * (1.0 - b1))?)?;
    let v2 = ((&*v * b2)? + (g.sqr()? * (1.0 - b2))?)?;
    let denom = ((v2.sqrt()? / bc2.sqrt())? + eps)?;
    let update = ((&m2 / denom)? * lr_t)?;
    var.set(&(t - update)?)?;
    *m = m2;
    *v = v2;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    /// The fused positional add takes a table that varies along one axis besides the last and
    /// matches x there (or along none); anything else goes to the two ops.
    #[test]
    fn the_table_axis_of_each_layout() {
        // Objects and body: a table along time, N rows of x to each position.
        assert_eq!(
            table_axis(&[64, 30, 3, 256], &[1, 30, 1, 256]),
            Some((30, 3))
        );
        assert_eq!(
            table_axis(&[64, 30, 1, 256], &[1, 30, 1, 256]),
            Some((30, 1))
        );
        // Words: a table along the words.
        assert_eq!(table_axis(&[64, 9, 256], &[1, 9, 256]), Some((9, 1)));
        // One position: the same row for every row of x.
        assert_eq!(table_axis(&[64, 1, 3, 256], &[1, 1, 1, 256]), Some((1, 1)));
        // A table that varies along two axes, is shorter than x, has another width or rank.
        assert_eq!(table_axis(&[64, 30, 3, 256], &[1, 30, 3, 256]), None);
        assert_eq!(table_axis(&[64, 30, 3, 256], &[1, 29, 1, 256]), None);
        assert_eq!(table_axis(&[64, 30, 3, 256], &[1, 30, 1, 128]), None);
        assert_eq!(table_axis(&[64, 30, 256], &[30, 256]), None);
        assert_eq!(table_axis(&[256], &[256]), None);
    }

    /// The composite assembly gives the fused op's sequences, value for value, in every
    /// layout (the fused op's gradients are checked in `worker/tests/kernels.rs`).
    #[test]
    fn the_composite_assembly_equals_the_fused_one() {
        let dev = Device::Cpu;
        let (b, t, n, r, h) = (2, 3, 3, 2, 5);
        let ramp = |dims: &[usize], at: f32| {
            let len: usize = dims.iter().product();
            let v: Vec<f32> = (0..len).map(|i| at + i as f32).collect();
            Tensor::from_vec(v, dims, &dev).unwrap()
        };
        let o = ramp(&[b, t, n, h], 0.0);
        let bd = ramp(&[b, t, 1, h], 1000.0);
        let tail = ramp(&[b, r, h], 2000.0);
        for how in [
            Assembly::Joint,
            Assembly::PerEntity,
            Assembly::PerToken,
            Assembly::PerStep,
        ] {
            let fused = sequences(&o, &bd, &tail, how).unwrap();
            let composite =
                with_backend(Backend::Composite, || sequences(&o, &bd, &tail, how)).unwrap();
            assert_eq!(fused.dims(), composite.dims(), "{how:?}");
            let (f, c): (Vec<f32>, Vec<f32>) = (
                fused.flatten_all().unwrap().to_vec1().unwrap(),
                composite.flatten_all().unwrap().to_vec1().unwrap(),
            );
            assert_eq!(f, c, "{how:?}");
        }
    }

    #[test]
    fn the_composite_relu_has_pytorchs_derivative_at_zero() {
        let dev = Device::Cpu;
        let x = candle_core::Var::new(&[-1.0f32, 0.0, 2.0], &dev).unwrap();
        let y = relu_torch(x.as_tensor()).unwrap();
        assert_eq!(y.to_vec1::<f32>().unwrap(), [0.0, 0.0, 2.0]);
        let g = y.sum_all().unwrap().backward().unwrap();
        let g = g.get(x.as_tensor()).unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(g, [0.0, 0.0, 1.0], "0 at 0, as torch.relu");
        // candle's own relu passes it at 0: the reason for relu_torch.
        let g = x
            .as_tensor()
            .relu()
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        assert_eq!(
            g.get(x.as_tensor()).unwrap().to_vec1::<f32>().unwrap()[1],
            1.0
        );
    }

    #[test]
    fn the_switch_reads_fused_or_composite_and_refuses_the_rest() {
        assert_eq!(backend(), Backend::Fused, "the default");
        assert_eq!(
            with_backend(Backend::Composite, backend),
            Backend::Composite
        );
        assert_eq!(backend(), Backend::Fused, "restored");
    }
}
