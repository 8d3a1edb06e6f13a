//! One post-norm Transformer encoder layer (PyTorch's `TransformerEncoderLayer` with a ReLU
//! feed-forward of width h) as a single op with a hand-written backward:
//!
//! ```text
//! z1 = x + drop₁(attn(x)),  x1 = LN₁(z1),  z2 = x1 + drop₃(W₂ drop₂(relu(W₁ x1))),  y = LN₂(z2)
//! ```
//!
//! As separate candle ops, every intermediate's gradient would be created as zeros and
//! then added to, and every residual would be its own pass; here backward writes each
//! gradient once, straight into the buffer the residual shares. The op keeps the
//! intermediates that backward needs (8 h floats per token) and nothing else.

use super::last_attention::{last_attention, last_attention_backward, LastAttention};
use super::*;
use std::sync::Mutex;

/// The twelve parameters of one layer, in PyTorch's names.
pub struct EncoderParams<'a> {
    pub in_proj_weight: &'a Tensor,
    pub in_proj_bias: &'a Tensor,
    pub out_proj_weight: &'a Tensor,
    pub out_proj_bias: &'a Tensor,
    pub linear1_weight: &'a Tensor,
    pub linear1_bias: &'a Tensor,
    pub linear2_weight: &'a Tensor,
    pub linear2_bias: &'a Tensor,
    pub norm1_weight: &'a Tensor,
    pub norm1_bias: &'a Tensor,
    pub norm2_weight: &'a Tensor,
    pub norm2_bias: &'a Tensor,
}

impl EncoderParams<'_> {
    /// The twelve flattened into one tensor, in `all` order (what the layer op takes).
    fn packed(&self) -> Result<Tensor> {
        let flat = self
            .all()
            .into_iter()
            .map(|t| t.flatten_all())
            .collect::<Result<Vec<_>>>()?;
        Tensor::cat(&flat, 0)
    }

    fn all(&self) -> [&Tensor; 12] {
        [
            self.in_proj_weight,
            self.in_proj_bias,
            self.out_proj_weight,
            self.out_proj_bias,
            self.linear1_weight,
            self.linear1_bias,
            self.linear2_weight,
            self.linear2_bias,
            self.norm1_weight,
            self.norm1_bias,
            self.norm2_weight,
            self.norm2_bias,
        ]
    }
}

/// Element counts of the packed parameters, in `EncoderParams::all` order.
fn sizes(h: usize) -> [usize; 12] {
    [3 * h * h, 3 * h, h * h, h, h * h, h, h * h, h, h, h, h, h]
}

/// The dropout draws of one layer: attention probabilities, after attention, inside the
/// feed-forward, after the feed-forward (the order the composite layer draws them in).
pub type LayerMasks = [Mask; 4];

/// Which positions a layer computes. `reduce` reads only the last position of its stack, and
/// in the last layer everything after the attention is per position: with `Last` that layer
/// projects the last position's queries, attends from it alone without projecting any key or
/// value (see `last_attention`), and normalises and feeds forward that position alone: a
/// small fraction of the full layer's work. Its dropout masks are indexed as in the full
/// layer, so both give the same values at that position.
#[derive(Clone, Copy, PartialEq, Eq)]
pub enum Rows {
    All,
    Last,
}

impl Rows {
    /// The rows layer `k` of a stack of `n` computes: all but in the last layer, `last`
    /// there.
    pub fn of_layer(k: usize, n: usize, last: Rows) -> Rows {
        if k + 1 == n {
            last
        } else {
            Rows::All
        }
    }
}

struct Saved {
    /// `All`: the packed projection `[m, 3h]`.
    proj: Vec<f32>,
    /// `All`: the softmax `[n, heads, l, l]` when the layer keeps it (training).
    probs: Vec<f32>,
    /// `Last`: the last position's attention.
    last: Option<LastAttention>,
    o: Vec<f32>,
    z1: Vec<f32>,
    x1: Vec<f32>,
    f: Vec<f32>,
    z2: Vec<f32>,
}

struct EncoderLayer {
    heads: usize,
    masks: Option<LayerMasks>,
    rows: Rows,
    /// Keep the attention softmax for backward (`All`): l² floats per head and sequence.
    keep: bool,
    saved: Mutex<Option<Saved>>,
}

const EPS: f32 = 1e-5;

/// Splits the packed parameters into their twelve slices.
fn unpack(p: &[f32], h: usize) -> [&[f32]; 12] {
    let mut out: [&[f32]; 12] = [&[]; 12];
    let mut rest = p;
    for (k, n) in sizes(h).into_iter().enumerate() {
        let (a, b) = rest.split_at(n);
        out[k] = a;
        rest = b;
    }
    out
}

/// The last position's rows of `x [n, l, h]`: `[n, h]`.
fn last_rows(x: &[f32], len: usize, h: usize) -> Vec<f32> {
    x.chunks(len * h)
        .flat_map(|s| &s[(len - 1) * h..])
        .copied()
        .collect()
}

impl EncoderLayer {
    /// The layer's forward on `x [n, len, h]` with its parameters `p`: the output, what
    /// backward needs, the output's shape. `qkv`: the input projection `[n·len, 3h]` when the
    /// caller has it already (inference only, where positions shared between sequences are
    /// projected once; what is saved then is not enough for a backward).
    fn run(
        &self,
        x: &[f32],
        qkv: Option<&[f32]>,
        p: &[&[f32]; 12],
        (n, len, h): (usize, usize, usize),
    ) -> (Vec<f32>, Saved, Shape) {
        let (in_w, in_b) = (p[0], p[1]);
        let m = n * len;
        let dims = attention::Dims {
            n,
            len,
            h,
            heads: self.heads,
        };
        match self.rows {
            Rows::All => {
                // A given projection stays the caller's (inference: no backward reads it).
                let own = match qkv {
                    Some(_) => Vec::new(),
                    None => linear::forward(x, in_w, in_b, (m, h, 3 * h), false),
                };
                let proj = qkv.unwrap_or(&own);
                let (o, probs) = attention::forward(proj, dims, self.mask(0), self.keep);
                let (y, [z1, x1, f, z2]) = self.tail_forward(&o, x, p, (len, h));
                let s = Saved {
                    proj: own,
                    probs,
                    last: None,
                    o,
                    z1,
                    x1,
                    f,
                    z2,
                };
                (y, s, Shape::from((n, len, h)))
            }
            Rows::Last => {
                // W_in's rows are [W_q; W_k; W_v]: the last position's queries; the keys and
                // values enter through `last_attention`'s algebra, never projected.
                let xr = last_rows(x, len, h);
                let q = match qkv {
                    Some(qkv) => last_rows(qkv, len, 3 * h)
                        .chunks(3 * h)
                        .flat_map(|r| &r[..h])
                        .copied()
                        .collect(),
                    None => linear::forward(&xr, &in_w[..h * h], &in_b[..h], (n, h, h), false),
                };
                let (o, last) = last_attention(q, x, (in_w, in_b), dims, self.mask(0));
                let (y, [z1, x1, f, z2]) = self.tail_forward(&o, &xr, p, (len, h));
                let s = Saved {
                    proj: Vec::new(),
                    probs: Vec::new(),
                    last: Some(last),
                    o,
                    z1,
                    x1,
                    f,
                    z2,
                };
                (y, s, Shape::from((n, 1, h)))
            }
        }
    }

    fn mask(&self, k: usize) -> Option<Mask> {
        self.masks.map(|m| m[k])
    }

    /// `x ⊙ mask k` in place for an `[rows, h]` buffer of the positions `self.rows` computes
    /// (row r of a `Last` buffer is position `l − 1` of sequence r).
    fn apply_mask(&self, x: &mut [f32], k: usize, len: usize, h: usize) {
        let Some(m) = self.mask(k) else { return };
        match self.rows {
            Rows::All => mask_in_place(x, m),
            Rows::Last => x
                .par_chunks_mut(h)
                .enumerate()
                .for_each(|(r, row)| mask_from(row, m, ((r * len + len - 1) * h) as u64)),
        }
    }

    /// `x ⊙ mask k` as a new buffer, in one pass (a copy without the mask); rows as in
    /// `apply_mask`.
    fn masked_copy(&self, x: &[f32], k: usize, len: usize, h: usize) -> Vec<f32> {
        let Some(m) = self.mask(k) else {
            return copied(x);
        };
        match self.rows {
            Rows::All => masked(x, m),
            // SAFETY: each row of the block is written in full by `write_masked`.
            Rows::Last => {
                unsafe {
                    rows_written(x.len(), h, |block, r0| {
                        for (i, row) in block.chunks_mut(h).enumerate() {
                            let r = r0 + i;
                            let base = ((r * len + len - 1) * h) as u64;
                            write_masked(row, &x[r * h..(r + 1) * h], m, base);
                        }
                    })
                }
                .0
            }
        }
    }

    /// `x + a ⊙ mask k`, in `a`'s buffer, in one pass.
    fn residual(&self, x: &[f32], mut a: Vec<f32>, k: usize, len: usize, h: usize) -> Vec<f32> {
        const CHUNK: usize = 16384;
        let m = self.mask(k);
        match self.rows {
            Rows::All => a
                .par_chunks_mut(CHUNK)
                .zip(x.par_chunks(CHUNK))
                .enumerate()
                .for_each(|(c, (a, x))| add_masked(a, x, m, (c * CHUNK) as u64)),
            Rows::Last => a
                .par_chunks_mut(h)
                .zip(x.par_chunks(h))
                .enumerate()
                .for_each(|(r, (a, x))| add_masked(a, x, m, ((r * len + len - 1) * h) as u64)),
        }
        a
    }

    /// Everything after the attention core, for `rows` positions: the output projection,
    /// both residuals and LayerNorms, the feed-forward. `xr` is the layer input at those
    /// positions. Returns `y` and the intermediates backward needs.
    #[allow(clippy::type_complexity)]
    fn tail_forward(
        &self,
        o: &[f32],
        xr: &[f32],
        p: &[&[f32]; 12],
        (len, h): (usize, usize),
    ) -> (Vec<f32>, [Vec<f32>; 4]) {
        let [_, _, out_w, out_b, l1_w, l1_b, l2_w, l2_b, n1_w, n1_b, n2_w, n2_b] = *p;
        let rows = xr.len() / h;
        let a = linear::forward(o, out_w, out_b, (rows, h, h), false);
        let z1 = self.residual(xr, a, 1, len, h);
        let x1 = norm::forward(&z1, n1_w, n1_b, EPS);
        let f = linear::forward(&x1, l1_w, l1_b, (rows, h, h), true);
        // The feed-forward's dropout on a copy (f is kept for backward), none in eval.
        let f2 = match self.mask(2) {
            Some(_) => {
                let fd = self.masked_copy(&f, 2, len, h);
                linear::forward(&fd, l2_w, l2_b, (rows, h, h), false)
            }
            None => linear::forward(&f, l2_w, l2_b, (rows, h, h), false),
        };
        let z2 = self.residual(&x1, f2, 3, len, h);
        let y = norm::forward(&z2, n2_w, n2_b, EPS);
        (y, [z1, x1, f, z2])
    }

    /// Backward through `tail_forward`: `(d o, d xr, [d out_w, d out_b, d l1_w, d l1_b,
    /// d l2_w, d l2_b, d n1_w, d n1_b, d n2_w, d n2_b])`.
    fn tail_backward(
        &self,
        s: &Saved,
        g: &[f32],
        p: &[&[f32]; 12],
        (len, h): (usize, usize),
    ) -> (Vec<f32>, Vec<f32>, [Vec<f32>; 10]) {
        let [_, _, out_w, _, l1_w, _, l2_w, _, n1_w, _, n2_w, _] = *p;
        let rows = g.len() / h;
        // y = LN₂(z2)
        let (dz2, dn2_w, dn2_b) = norm::backward(&s.z2, g, n2_w, EPS);
        // z2 = x1 + drop₃(f2): dx1 starts as dz2, df2 = dz2 ⊙ mask₃.
        let df2 = self.masked_copy(&dz2, 3, len, h);
        let mut dx1 = dz2;
        // f2 = W₂ fd + b₂, fd = drop₂(f)
        let fd = self.masked_copy(&s.f, 2, len, h);
        let (mut df, dl2_w, dl2_b) = linear::backward_new(&df2, &fd, l2_w, (rows, h, h));
        drop((fd, df2));
        self.apply_mask(&mut df, 2, len, h);
        // f = relu(W₁ x1 + b₁)
        linear::relu_backward(&mut df, &s.f);
        let (dl1_w, dl1_b) = linear::backward(&df, &s.x1, l1_w, (rows, h, h), Some(&mut dx1));
        drop(df);
        // x1 = LN₁(z1)
        let (dz1, dn1_w, dn1_b) = norm::backward(&s.z1, &dx1, n1_w, EPS);
        drop(dx1);
        // z1 = xr + drop₁(a): d xr = dz1, da = dz1 ⊙ mask₁.
        let da = self.masked_copy(&dz1, 1, len, h);
        let dxr = dz1;
        // a = W_out o + b_out
        let (d_o, dout_w, dout_b) = linear::backward_new(&da, &s.o, out_w, (rows, h, h));
        (
            d_o,
            dxr,
            [
                dout_w, dout_b, dl1_w, dl1_b, dl2_w, dl2_b, dn1_w, dn1_b, dn2_w, dn2_b,
            ],
        )
    }
}

impl EncoderLayer {
    /// Checks `x [n, l, h]` (its data and dims) and the parameters' sizes, then runs the
    /// layer, keeping what backward needs.
    fn forward_on(
        &self,
        x: &[f32],
        (n, len, h): (usize, usize, usize),
        p: &[&[f32]; 12],
    ) -> Result<(Vec<f32>, Shape)> {
        let sizes_ok = p.iter().zip(sizes(h)).all(|(p, n)| p.len() == n);
        if !sizes_ok || h % self.heads != 0 || len == 0 {
            candle_core::bail!(
                "{}: parameters of {:?} floats for h = {h}, {} heads, length {len}",
                self.name(),
                p.map(|p| p.len()),
                self.heads
            );
        }
        if x.len() != n * len * h {
            candle_core::bail!("{}: {} floats for [{n}, {len}, {h}]", self.name(), x.len());
        }
        let (y, saved, shape) = self.run(x, None, p, (n, len, h));
        *self.saved.lock().expect("encoder state") = Some(saved);
        Ok((y, shape))
    }

    /// `(dL/dx, dL/d each parameter in `EncoderParams::all` order)` from `g = dL/dy`, with
    /// `x [n, l, h]` and `g` given as their data.
    fn gradients_on(
        &self,
        x: &[f32],
        (n, len, h): (usize, usize, usize),
        p: &[&[f32]; 12],
        g: &[f32],
    ) -> Result<(Vec<f32>, [Vec<f32>; 12])> {
        let m = n * len;
        let guard = self.saved.lock().expect("encoder state");
        let Some(s) = guard.as_ref() else {
            candle_core::bail!("{}: backward without a forward pass", self.name());
        };
        let dims = attention::Dims {
            n,
            len,
            h,
            heads: self.heads,
        };
        if self.rows == Rows::Last && s.last.is_none() {
            candle_core::bail!("{}: no saved attention for backward", self.name());
        }
        Ok({
            let in_w = p[0];
            let (d_o, dxr, tail) = self.tail_backward(s, g, p, (len, h));
            let (dx, din_w, din_b) = match self.rows {
                Rows::All => {
                    let kept = self.keep.then_some(&s.probs[..]);
                    let dqkv = attention::backward(&s.proj, &d_o, dims, self.mask(0), kept);
                    drop(d_o);
                    let mut dx = dxr;
                    let (dw, db) = linear::backward(&dqkv, x, in_w, (m, h, 3 * h), Some(&mut dx));
                    (dx, dw, db)
                }
                Rows::Last => {
                    let last = s.last.as_ref().expect("checked before");
                    let [dq, mut dx, dw_kv, db_kv] =
                        last_attention_backward(x, (in_w, p[1]), last, &d_o, dims, self.mask(0));
                    drop(d_o);
                    let xr = last_rows(x, len, h);
                    let mut dxr = dxr;
                    let (dw_q, db_q) =
                        linear::backward(&dq, &xr, &in_w[..h * h], (n, h, h), Some(&mut dxr));
                    for (s, d) in dx.chunks_mut(len * h).zip(dxr.chunks(h)) {
                        s[(len - 1) * h..]
                            .iter_mut()
                            .zip(d)
                            .for_each(|(s, &d)| *s += d);
                    }
                    (dx, [dw_q, dw_kv].concat(), [db_q, db_kv].concat())
                }
            };
            let [dout_w, dout_b, dl1_w, dl1_b, dl2_w, dl2_b, dn1_w, dn1_b, dn2_w, dn2_b] = tail;
            (
                dx,
                [
                    din_w, din_b, dout_w, dout_b, dl1_w, dl1_b, dl2_w, dl2_b, dn1_w, dn1_b, dn2_w,
                    dn2_b,
                ],
            )
        })
    }

    fn name(&self) -> &'static str {
        "groundlab-encoder-layer"
    }
}

/// The parameters packed as the second input.
impl CustomOp2 for EncoderLayer {
    fn name(&self) -> &'static str {
        EncoderLayer::name(self)
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        ps: &CpuStorage,
        pl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (x, p) = (cpu_f32(xs, xl, self.name())?, cpu_f32(ps, pl, self.name())?);
        let h = xl.dims().last().copied().unwrap_or(0);
        if p.len() != sizes(h).iter().sum::<usize>() {
            candle_core::bail!("{}: {} packed parameters for h = {h}", self.name(), p.len());
        }
        let (y, shape) = self.forward_on(x, xl.shape().dims3()?, &unpack(p, h))?;
        Ok((CpuStorage::F32(y), shape))
    }

    fn bwd(
        &self,
        x: &Tensor,
        packed: &Tensor,
        _res: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let dims = x.dims3()?;
        let (dx, dp) = with_data(x, |xd| {
            with_data(g, |g| {
                with_data(packed, |p| {
                    self.gradients_on(xd, dims, &unpack(p, dims.2), g)
                })
            })
        })????;
        Ok((Some(tensor(dx, x)?), Some(tensor(dp.concat(), packed)?)))
    }
}

/// Floats of attention softmax a layer keeps for backward at most (1 GiB); above it the
/// layer recomputes the softmax in backward instead, so memory stays bounded at any batch.
pub const KEPT_SOFTMAX_MAX: usize = 1 << 28;

/// Whether a training layer over `n` sequences of `len` keeps its softmax for backward.
pub fn keep_softmax(n: usize, heads: usize, len: usize) -> bool {
    n.saturating_mul(heads)
        .saturating_mul(len)
        .saturating_mul(len)
        <= KEPT_SOFTMAX_MAX
}

/// One encoder layer on `x [n, l, h]` → `[n, l, h]` (`Rows::All`) or `[n, 1, h]` (`Rows::Last`);
/// `masks` in train mode. `keep`: hold the attention softmax for backward (`heads · l²`
/// floats per sequence) instead of recomputing it there; pass it when a backward will follow.
pub fn encoder_layer(
    x: &Tensor,
    p: &EncoderParams,
    heads: usize,
    masks: Option<LayerMasks>,
    rows: Rows,
    keep: bool,
) -> Result<Tensor> {
    let x = x.contiguous()?;
    // Variables read directly, their gradients handed to the store, save the packing and
    // candle's passes through it: a stack of one.
    if reads_directly(&[&x], std::slice::from_ref(p)) {
        return encoder_stack(&x, std::slice::from_ref(p), heads, vec![masks], rows, keep);
    }
    x.apply_op2(
        &p.packed()?,
        EncoderLayer {
            heads,
            masks,
            rows,
            keep,
            saved: Mutex::new(None),
        },
    )
}

/// Whether layers on `inputs` may read their parameters directly (`grads`): each a
/// variable, and an input in the graph (layers on inputs that track no gradient must take
/// their parameters as an input: the op is in candle's graph only through its inputs).
fn reads_directly(inputs: &[&Tensor], layers: &[EncoderParams]) -> bool {
    inputs.iter().any(|x| x.track_op()) && layers.iter().all(|p| grads::reads_directly(&p.all()))
}

/// Encoder layers (one or more) one after another, as one op: no gradient between two of them passes
/// through candle's graph, whose backward would zero a buffer of the layer's output and
/// add the gradient into it on the calling thread (a third of a megabyte per sequence of a
/// UT 256 step, every layer). Each layer reads its parameters directly (`grads`) and runs
/// as [`encoder_layer`] does; the op keeps the inputs of all but the first for backward,
/// as the graph of separate layers keeps their outputs.
struct EncoderStack {
    /// Each layer with its twelve parameters, variables read outside candle's graph.
    layers: Vec<(EncoderLayer, [Tensor; 12])>,
    /// The input of each layer after the first.
    inputs: Mutex<Vec<Vec<f32>>>,
}

impl EncoderStack {
    /// The stack's output for the input `x` (`dims` = `[n, l, h]`), keeping what backward
    /// needs.
    fn run(&self, x: &[f32], dims: (usize, usize, usize)) -> Result<(Vec<f32>, Shape)> {
        // Every layer but the last computes every row: each input has x's dims.
        let mut inputs: Vec<Vec<f32>> = Vec::with_capacity(self.layers.len());
        let mut out = None;
        for (k, (layer, params)) in self.layers.iter().enumerate() {
            let input = inputs.last().map_or(x, Vec::as_slice);
            let (y, shape) =
                with_all_data(params.each_ref(), |p| layer.forward_on(input, dims, &p))??;
            if k + 1 < self.layers.len() {
                inputs.push(y);
            } else {
                out = Some((y, shape));
            }
        }
        let Some(out) = out else {
            candle_core::bail!("groundlab-encoder-stack: no layers");
        };
        *self.inputs.lock().expect("stack state") = inputs;
        Ok(out)
    }

    /// The gradient of the input `x` from the output's, `out`; the layers' parameters get
    /// theirs (`grads`).
    fn gradient(&self, x: &[f32], dims: (usize, usize, usize), out: &[f32]) -> Result<Vec<f32>> {
        let inputs = self.inputs.lock().expect("stack state");
        // The gradient of the layer above: the op's output gradient for the last.
        let mut above: Option<Vec<f32>> = None;
        for (k, (layer, params)) in self.layers.iter().enumerate().rev() {
            let input = if k == 0 { x } else { &inputs[k - 1][..] };
            let g = above.as_deref().unwrap_or(out);
            let (dx, dp) = with_all_data(params.each_ref(), |p| {
                layer.gradients_on(input, dims, &p, g)
            })??;
            for (var, d) in params.iter().zip(dp) {
                grads::give_read("groundlab-encoder-stack", var, tensor(d, var)?)?;
            }
            above = Some(dx);
        }
        above.ok_or_else(|| candle_core::Error::Msg("groundlab-encoder-stack: no layers".into()))
    }
}

impl CustomOp1 for EncoderStack {
    fn name(&self) -> &'static str {
        "groundlab-encoder-stack"
    }

    fn cpu_fwd(&self, xs: &CpuStorage, xl: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = cpu_f32(xs, xl, self.name())?;
        let (y, shape) = self.run(x, xl.shape().dims3()?)?;
        Ok((CpuStorage::F32(y), shape))
    }

    fn bwd(&self, x: &Tensor, _res: &Tensor, g: &Tensor) -> Result<Option<Tensor>> {
        let dims = x.dims3()?;
        let dx = with_data(x, |x| with_data(g, |out| self.gradient(x, dims, out)))???;
        Ok(Some(tensor(dx, x)?))
    }
}

/// An [`EncoderStack`] over the sequences it assembles itself from their parts (as
/// [`sequences`](super::sequences) does): the objects, the body and the tail. The
/// sequences' gradient then goes from the stack's first layer to the parts' without passing
/// through candle's store, which zeroed a buffer of the sequences' size and added it in on
/// one thread (68 MB at a UT 256 step of B = 512).
struct StackOverSequences {
    stack: EncoderStack,
    how: Assembly,
    /// The assembled sequences, the first layer's input, for backward.
    x: Mutex<Vec<f32>>,
}

impl CustomOp3 for StackOverSequences {
    fn name(&self) -> &'static str {
        "groundlab-encoder-stack-over-sequences"
    }

    fn cpu_fwd(
        &self,
        os: &CpuStorage,
        ol: &Layout,
        bs: &CpuStorage,
        bl: &Layout,
        ts: &CpuStorage,
        tl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (x, d) = sequences::assembled([(os, ol), (bs, bl), (ts, tl)], self.how, self.name())?;
        let (n, len) = d.out(self.how);
        let (y, shape) = self.stack.run(&x, (n, len, d.h))?;
        *self.x.lock().expect("stack state") = x;
        Ok((CpuStorage::F32(y), shape))
    }

    fn bwd(
        &self,
        o: &Tensor,
        bd: &Tensor,
        tail: &Tensor,
        _res: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let d = sequences::Dims::of(o.dims(), bd.dims(), tail.dims(), self.name())?;
        let (n, len) = d.out(self.how);
        let x = self.x.lock().expect("stack state");
        let dx = with_data(g, |out| self.stack.gradient(&x, (n, len, d.h), out))??;
        let (dobj, dbody, dtail) = sequences::backward(&dx, d, self.how);
        Ok((
            Some(tensor(dobj, o)?),
            Some(tensor(dbody, bd)?),
            Some(tensor(dtail, tail)?),
        ))
    }
}

static OVER_SEQUENCES: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(true);

/// Turns [`encoder_stack_over`]'s one op off (the assembly and the stack run as two ops)
/// and on again, for the benchmark to compare both in one process. Both give the same
/// numbers, bit for bit.
pub fn set_stack_over_sequences(on: bool) {
    OVER_SEQUENCES.store(on, std::sync::atomic::Ordering::Relaxed);
}

/// The stack's layers, each with its masks and its parameters read directly.
fn stack_layers(
    layers: &[EncoderParams],
    heads: usize,
    masks: Vec<Option<LayerMasks>>,
    last: Rows,
    keep: bool,
) -> Vec<(EncoderLayer, [Tensor; 12])> {
    let n = layers.len();
    layers
        .iter()
        .zip(masks)
        .enumerate()
        .map(|(k, (p, masks))| {
            let layer = EncoderLayer {
                heads,
                masks,
                rows: Rows::of_layer(k, n, last),
                keep,
                saved: Mutex::new(None),
            };
            (layer, p.all().map(Tensor::clone))
        })
        .collect()
}

/// [`encoder_stack`] over the sequences assembled from `o [B, T, N, h]`, `bd [B, T, 1, h]`
/// and `tail [B, R, h]` as `how` lays them out: one op where the stack's parameters can be
/// read directly ([`StackOverSequences`]), else the assembly and the stack, which give the
/// same numbers.
#[allow(clippy::too_many_arguments)]
pub fn encoder_stack_over(
    (o, bd, tail): (&Tensor, &Tensor, &Tensor),
    how: Assembly,
    layers: &[EncoderParams],
    heads: usize,
    masks: Vec<Option<LayerMasks>>,
    last: Rows,
    keep: bool,
) -> Result<Tensor> {
    let direct = OVER_SEQUENCES.load(std::sync::atomic::Ordering::Relaxed)
        && !layers.is_empty()
        && masks.len() == layers.len()
        && reads_directly(&[o, bd, tail], layers);
    if !direct {
        let x = super::sequences(o, bd, tail, how)?;
        return encoder_stack(&x, layers, heads, masks, last, keep);
    }
    let layers = stack_layers(layers, heads, masks, last, keep);
    o.contiguous()?.apply_op3(
        &bd.contiguous()?,
        &tail.contiguous()?,
        StackOverSequences {
            stack: EncoderStack {
                layers,
                inputs: Mutex::new(Vec::new()),
            },
            how,
            x: Mutex::new(Vec::new()),
        },
    )
}

/// `layers` one after another on `x [n, l, h]`, all but the last computing every row, the
/// last `last` rows; `masks` (one per layer) in train mode, `keep` as [`encoder_layer`]'s.
/// One op where the parameters can be read directly ([`EncoderStack`]), else layer by layer.
pub fn encoder_stack(
    x: &Tensor,
    layers: &[EncoderParams],
    heads: usize,
    masks: Vec<Option<LayerMasks>>,
    last: Rows,
    keep: bool,
) -> Result<Tensor> {
    if masks.len() != layers.len() {
        candle_core::bail!(
            "encoder stack: {} masks for {} layers",
            masks.len(),
            layers.len()
        );
    }
    let x = x.contiguous()?;
    let n = layers.len();
    if n == 0 || !reads_directly(&[&x], layers) {
        // Layer by layer: each reads its parameters directly where it can (a stack of
        // one), else takes them packed.
        let mut y = x;
        for (k, (p, m)) in layers.iter().zip(masks).enumerate() {
            y = encoder_layer(&y, p, heads, m, Rows::of_layer(k, n, last), keep)?;
        }
        return Ok(y);
    }
    let layers = stack_layers(layers, heads, masks, last, keep);
    x.apply_op1(EncoderStack {
        layers,
        inputs: Mutex::new(Vec::new()),
    })
}

/// One encoder layer for inference whose input projection is given: `qkv [n, l, 3h]` is
/// `x [n, l, h]` projected by the layer's `in_proj` (each row's queries, keys, values).
/// Positions that many sequences share (a trace's tokens, evaluated against many
/// descriptions) are then projected once, not once per sequence. No dropout, no graph.
pub fn encoder_layer_projected(
    x: &Tensor,
    qkv: &Tensor,
    p: &EncoderParams,
    heads: usize,
    rows: Rows,
) -> Result<Tensor> {
    const NAME: &str = "groundlab-encoder-layer-projected";
    let (n, len, h) = x.dims3()?;
    if qkv.dims() != [n, len, 3 * h] || h % heads != 0 || len == 0 {
        candle_core::bail!(
            "{NAME}: x {:?}, qkv {:?}, {heads} heads (want [n, l, h], [n, l, 3h])",
            x.dims(),
            qkv.dims()
        );
    }
    let packed = p.packed()?;
    let layer = EncoderLayer {
        heads,
        masks: None,
        rows,
        keep: false,
        saved: Mutex::new(None),
    };
    let (y, shape) = with_data(x, |x| {
        with_data(qkv, |qkv| {
            with_data(&packed, |pk| {
                if pk.len() != sizes(h).iter().sum::<usize>() {
                    candle_core::bail!("{NAME}: {} packed parameters for h = {h}", pk.len());
                }
                let (y, _, shape) = layer.run(x, Some(qkv), &unpack(pk, h), (n, len, h));
                Ok((y, shape))
            })
        })
    })????;
    Tensor::from_vec(y, shape, x.device())
}

/// The first encoder layer for inference over sequences that start with a trace prefix and
/// end in their pair's tail, as [`trace_prefix`] describes them: `x [n, l, h]` the
/// sequences, `tail_qkv [B, R, 3h]` the layer's input projection of each pair's tail rows
/// (`prefix` holds the trace rows' projections). The attention runs grouped by trace (see
/// `attention::forward_grouped`), so the projection of every sequence is never assembled,
/// and the prefix's attention among its own rows is computed once per trace. Equal to
/// [`encoder_layer_projected`] on the assembled projection up to rounding.
pub fn encoder_layer_grouped(
    x: &Tensor,
    prefix: &TracePrefix,
    tail_qkv: &Tensor,
    p: &EncoderParams,
    heads: usize,
) -> Result<Tensor> {
    const NAME: &str = "groundlab-encoder-layer-grouped";
    let (n, len, h) = x.dims3()?;
    let (b, r, w) = tail_qkv.dims3()?;
    let prefixes = prefix.rows.len() / (prefix.len * prefix.width).max(1);
    if h % heads != 0
        || w != 3 * h
        || prefix.width != w
        || prefix.len + r != len
        || b * prefix.per_pair != n
        || prefix.src.len() != n
        || prefix.src.iter().any(|&u| u as usize >= prefixes)
    {
        candle_core::bail!(
            "{NAME}: x {:?}, tail {:?}, {prefixes} prefixes of {} rows of {} for {} sequences ({} a pair), {heads} heads",
            x.dims(),
            tail_qkv.dims(),
            prefix.len,
            prefix.width,
            prefix.src.len(),
            prefix.per_pair
        );
    }
    let packed = p.packed()?;
    let layer = EncoderLayer {
        heads,
        masks: None,
        rows: Rows::All,
        keep: false,
        saved: Mutex::new(None),
    };
    let dims = attention::Dims { n, len, h, heads };
    let y = with_data(x, |x| {
        with_data(tail_qkv, |pt| {
            with_data(&packed, |pk| {
                if pk.len() != sizes(h).iter().sum::<usize>() {
                    candle_core::bail!("{NAME}: {} packed parameters for h = {h}", pk.len());
                }
                let o = attention::forward_grouped(
                    &prefix.rows,
                    prefix.len,
                    pt,
                    &prefix.src,
                    prefix.per_pair,
                    dims,
                );
                Ok(layer.tail_forward(&o, x, &unpack(pk, h), (len, h)).0)
            })
        })
    })????;
    Tensor::from_vec(y, (n, len, h), x.device())
}
