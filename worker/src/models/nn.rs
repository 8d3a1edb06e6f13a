//! Building blocks with gradients that are really there: linear layers, the MLP, LayerNorm,
//! softmax, dropout with seeded masks, multi-head self-attention, the post-norm encoder
//! stack and the sinusoidal table. On the CPU each block runs as one of our fused kernels
//! with a hand-written backward (`kernels`); elsewhere it is built from candle's
//! differentiable primitives (candle's own fused `softmax_last_dim`, `layer_norm` and `sdpa`
//! have no backward pass, so they are never used).

use super::kernels;
use crate::rng::Seeded;
use candle_core::{DType, Device, Module, Result, Tensor, D};
use candle_nn::{Init, VarBuilder};

/// Train mode carries the generator of the dropout masks; eval mode draws none.
pub enum Mode<'a> {
    Eval,
    Train(&'a mut Seeded),
}

impl Mode<'_> {
    pub fn is_train(&self) -> bool {
        matches!(self, Mode::Train(_))
    }
}

/// Inverted dropout. On the CPU a fused op whose mask is a hash of (a seed drawn from our
/// generator, element index), regenerated in backward; elsewhere a mask drawn element by
/// element from the generator.
pub fn dropout(xs: &Tensor, p: f64, mode: &mut Mode) -> Result<Tensor> {
    let Mode::Train(rng) = mode else {
        return Ok(xs.clone());
    };
    if p <= 0.0 {
        return Ok(xs.clone());
    }
    if kernels::applies(xs) {
        return kernels::dropout(
            xs,
            kernels::Mask {
                seed: rng.next_u64(),
                p,
            },
        );
    }
    let n = xs.elem_count();
    let keep = (1.0 - p) as f32;
    let scale = 1.0 / keep;
    // 32-bit uniforms, two per ChaCha word.
    let threshold = (keep as f64 * 4294967296.0) as u64;
    let mut mask = Vec::with_capacity(n);
    while mask.len() < n {
        let w = rng.next_u64();
        for u in [w & 0xFFFF_FFFF, w >> 32] {
            if mask.len() < n {
                mask.push(if u < threshold { scale } else { 0.0 });
            }
        }
    }
    let mask = Tensor::from_vec(mask, xs.shape(), xs.device())?.to_dtype(xs.dtype())?;
    xs * mask
}

/// `y = x Wᵀ + b` over the last axis, as one GEMM.
#[derive(Clone, Debug)]
pub struct Linear {
    pub weight: Tensor,
    pub bias: Option<Tensor>,
}

/// PyTorch's default `nn.Linear` bound, 1/√fan_in, for weight and bias.
pub fn default_bound(fan_in: usize) -> f64 {
    1.0 / (fan_in as f64).sqrt()
}

fn uniform(b: f64) -> Init {
    Init::Uniform { lo: -b, up: b }
}

impl Linear {
    /// `weight_bound` / `bias` as PyTorch initialises the layer (see docs/spec/MODELS.md §2).
    pub fn new(
        vb: VarBuilder,
        d_in: usize,
        d_out: usize,
        weight_init: Init,
        bias_init: Init,
    ) -> Result<Linear> {
        let weight = vb.get_with_hints((d_out, d_in), "weight", weight_init)?;
        let bias = vb.get_with_hints(d_out, "bias", bias_init)?;
        Ok(Linear {
            weight,
            bias: Some(bias),
        })
    }

    /// `nn.Linear` with PyTorch's default init.
    pub fn torch_default(vb: VarBuilder, d_in: usize, d_out: usize) -> Result<Linear> {
        let b = default_bound(d_in);
        Linear::new(vb, d_in, d_out, uniform(b), uniform(b))
    }
}

impl Linear {
    /// `act(x Wᵀ + b)`: on the CPU one fused op (bias and ReLU applied as the GEMM's rows
    /// are written; backward by two GEMMs and a column sum).
    fn apply(&self, xs: &Tensor, relu: bool) -> Result<Tensor> {
        let dims = xs.dims().to_vec();
        let d_in = *dims.last().expect("rank ≥ 1");
        let m = xs.elem_count() / d_in;
        let x2 = xs.reshape((m, d_in))?;
        let y = match &self.bias {
            Some(b) if kernels::applies(xs) => kernels::linear(&x2, &self.weight, b, relu)?,
            bias => {
                let y = x2.matmul(&self.weight.t()?)?;
                let y = match bias {
                    Some(b) => y.broadcast_add(b)?,
                    None => y,
                };
                if relu {
                    y.relu()?
                } else {
                    y
                }
            }
        };
        let mut out = dims;
        *out.last_mut().expect("rank ≥ 1") = self.weight.dim(0)?;
        y.reshape(out)
    }

    /// `relu(x Wᵀ + b)`.
    pub fn forward_relu(&self, xs: &Tensor) -> Result<Tensor> {
        self.apply(xs, true)
    }
}

impl Module for Linear {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        self.apply(xs, false)
    }
}

/// `Linear → ReLU → Linear` (the code's `Feedforward`), kaiming-uniform weights, zero biases.
#[derive(Clone, Debug)]
pub struct Mlp {
    l0: Linear,
    l1: Linear,
}

impl Mlp {
    pub fn new(vb: VarBuilder, d_in: usize, d_hidden: usize, d_out: usize) -> Result<Mlp> {
        let vb = vb.pp("fc_layers");
        let kaiming = |fan_in: usize| uniform((6.0 / fan_in as f64).sqrt());
        Ok(Mlp {
            l0: Linear::new(vb.pp("0"), d_in, d_hidden, kaiming(d_in), Init::Const(0.0))?,
            l1: Linear::new(
                vb.pp("1"),
                d_hidden,
                d_out,
                kaiming(d_hidden),
                Init::Const(0.0),
            )?,
        })
    }
}

impl Module for Mlp {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        self.l1.forward(&self.l0.forward_relu(xs)?)
    }
}

/// LayerNorm over the last axis (eps 1e-5), from differentiable primitives.
#[derive(Clone, Debug)]
pub struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
}

impl LayerNorm {
    pub fn new(vb: VarBuilder, h: usize) -> Result<LayerNorm> {
        Ok(LayerNorm {
            weight: vb.get_with_hints(h, "weight", Init::Const(1.0))?,
            bias: vb.get_with_hints(h, "bias", Init::Const(0.0))?,
        })
    }
}

impl Module for LayerNorm {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        if kernels::applies(xs) {
            return kernels::layer_norm(xs, &self.weight, &self.bias, 1e-5);
        }
        let mean = xs.mean_keepdim(D::Minus1)?;
        let xc = xs.broadcast_sub(&mean)?;
        let var = xc.sqr()?.mean_keepdim(D::Minus1)?;
        let y = xc.broadcast_div(&(var + 1e-5)?.sqrt()?)?;
        y.broadcast_mul(&self.weight)?.broadcast_add(&self.bias)
    }
}

/// Softmax over the last axis from differentiable primitives (the attention's fallback
/// off the CPU; on the CPU the fused attention kernel computes it).
pub fn softmax_last(xs: &Tensor) -> Result<Tensor> {
    let max = xs.max_keepdim(D::Minus1)?.detach();
    let e = xs.broadcast_sub(&max)?.exp()?;
    let s = e.sum_keepdim(D::Minus1)?;
    e.broadcast_div(&s)
}

pub fn sigmoid(xs: &Tensor) -> Result<Tensor> {
    (xs.neg()?.exp()? + 1.0)?.recip()
}

/// Multi-head self-attention with a packed `[3h, h]` input projection, no masks.
#[derive(Clone, Debug)]
struct SelfAttention {
    in_proj_weight: Tensor,
    in_proj_bias: Tensor,
    out_proj: Linear,
    heads: usize,
    dropout: f64,
}

impl SelfAttention {
    fn new(vb: VarBuilder, h: usize, heads: usize, dropout: f64) -> Result<SelfAttention> {
        let xavier = uniform((6.0 / (h + 3 * h) as f64).sqrt());
        Ok(SelfAttention {
            in_proj_weight: vb.get_with_hints((3 * h, h), "in_proj_weight", xavier)?,
            in_proj_bias: vb.get_with_hints(3 * h, "in_proj_bias", Init::Const(0.0))?,
            out_proj: Linear::new(
                vb.pp("out_proj"),
                h,
                h,
                uniform(default_bound(h)),
                Init::Const(0.0),
            )?,
            heads,
            dropout,
        })
    }

    /// `xs`: `[n_seq, seq_len, h]`.
    fn forward(&self, xs: &Tensor, mode: &mut Mode) -> Result<Tensor> {
        let (n, l, h) = xs.dims3()?;
        let dh = h / self.heads;
        let qkv = Linear {
            weight: self.in_proj_weight.clone(),
            bias: Some(self.in_proj_bias.clone()),
        }
        .forward(xs)?;
        if kernels::applies(xs) {
            let mask = match mode {
                Mode::Train(rng) if self.dropout > 0.0 => Some(kernels::Mask {
                    seed: rng.next_u64(),
                    p: self.dropout,
                }),
                _ => None,
            };
            return self
                .out_proj
                .forward(&kernels::attention(&qkv, self.heads, mask)?);
        }
        let split = |k: usize| -> Result<Tensor> {
            qkv.narrow(2, k * h, h)?
                .reshape((n, l, self.heads, dh))?
                .transpose(1, 2)?
                .contiguous()
        };
        let (q, k, v) = (split(0)?, split(1)?, split(2)?);
        // Scaling q (L × dh) rather than the scores (L × L), as PyTorch does.
        let q = (q * (1.0 / (dh as f64).sqrt()))?;
        let scores = q.matmul(&k.t()?)?;
        let p = dropout(&softmax_last(&scores)?, self.dropout, mode)?;
        let o = p.matmul(&v)?.transpose(1, 2)?.reshape((n, l, h))?;
        self.out_proj.forward(&o)
    }
}

/// Post-norm encoder layer, ReLU feed-forward of width h, four dropouts.
#[derive(Clone, Debug)]
struct EncoderLayer {
    attn: SelfAttention,
    linear1: Linear,
    linear2: Linear,
    norm1: LayerNorm,
    norm2: LayerNorm,
    dropout: f64,
}

impl EncoderLayer {
    fn new(vb: VarBuilder, h: usize, heads: usize, dropout: f64) -> Result<EncoderLayer> {
        Ok(EncoderLayer {
            attn: SelfAttention::new(vb.pp("self_attn"), h, heads, dropout)?,
            linear1: Linear::torch_default(vb.pp("linear1"), h, h)?,
            linear2: Linear::torch_default(vb.pp("linear2"), h, h)?,
            norm1: LayerNorm::new(vb.pp("norm1"), h)?,
            norm2: LayerNorm::new(vb.pp("norm2"), h)?,
            dropout,
        })
    }

    fn forward(&self, xs: &Tensor, mode: &mut Mode) -> Result<Tensor> {
        if kernels::applies(xs) {
            return self.fused(xs, mode, kernels::Rows::All);
        }
        let a = dropout(&self.attn.forward(xs, mode)?, self.dropout, mode)?;
        let x = self.norm1.forward(&(xs + a)?)?;
        let f = dropout(&self.linear1.forward_relu(&x)?, self.dropout, mode)?;
        let f = dropout(&self.linear2.forward(&f)?, self.dropout, mode)?;
        self.norm2.forward(&(x + f)?)
    }
}

impl EncoderLayer {
    /// The whole layer as one CPU op. The dropout seeds are drawn in the order the
    /// composite form above draws them (attention, after attention, inside and after the
    /// feed-forward), so both give the same masks. `Rows::Last` computes only the last
    /// position's output (`[n, 1, h]`).
    fn fused(&self, xs: &Tensor, mode: &mut Mode, rows: kernels::Rows) -> Result<Tensor> {
        let masks = match mode {
            // One rate for all four (`EncoderLayer::new` gives the attention the layer's).
            Mode::Train(rng) if self.dropout > 0.0 => Some([(); 4].map(|_| kernels::Mask {
                seed: rng.next_u64(),
                p: self.dropout,
            })),
            _ => None,
        };
        let (ob, b1, b2) = self.biases()?;
        let p = self.params(&ob, &b1, &b2);
        let (n, len, _) = xs.dims3()?;
        let keep = mode.is_train() && kernels::keep_softmax(n, self.attn.heads, len);
        kernels::encoder_layer(xs, &p, self.attn.heads, masks, rows, keep)
    }

    /// The biases of the three linears (the fused op takes them by reference).
    fn biases(&self) -> Result<(Tensor, Tensor, Tensor)> {
        let bias = |l: &Linear| -> Result<Tensor> {
            l.bias
                .clone()
                .ok_or_else(|| candle_core::Error::Msg("encoder linears have biases".into()))
        };
        Ok((
            bias(&self.attn.out_proj)?,
            bias(&self.linear1)?,
            bias(&self.linear2)?,
        ))
    }

    fn params<'a>(
        &'a self,
        ob: &'a Tensor,
        b1: &'a Tensor,
        b2: &'a Tensor,
    ) -> kernels::EncoderParams<'a> {
        kernels::EncoderParams {
            in_proj_weight: &self.attn.in_proj_weight,
            in_proj_bias: &self.attn.in_proj_bias,
            out_proj_weight: &self.attn.out_proj.weight,
            out_proj_bias: ob,
            linear1_weight: &self.linear1.weight,
            linear1_bias: b1,
            linear2_weight: &self.linear2.weight,
            linear2_bias: b2,
            norm1_weight: &self.norm1.weight,
            norm1_bias: &self.norm1.bias,
            norm2_weight: &self.norm2.weight,
            norm2_bias: &self.norm2.bias,
        }
    }

    /// The attention's input projection of `xs [.., h]`: `[.., 3h]`, each row's queries,
    /// keys and values.
    fn project(&self, xs: &Tensor) -> Result<Tensor> {
        Linear {
            weight: self.attn.in_proj_weight.clone(),
            bias: Some(self.attn.in_proj_bias.clone()),
        }
        .forward(xs)
    }

    /// Inference with the input projection given (`qkv = project(xs)`), on the CPU.
    fn projected(&self, xs: &Tensor, qkv: &Tensor, rows: kernels::Rows) -> Result<Tensor> {
        let (ob, b1, b2) = self.biases()?;
        let p = self.params(&ob, &b1, &b2);
        kernels::encoder_layer_projected(xs, qkv, &p, self.attn.heads, rows)
    }

    /// Inference over sequences of a trace prefix and their pair's tail, given the
    /// projections of both (see [`kernels::encoder_layer_grouped`]), on the CPU.
    fn grouped(
        &self,
        xs: &Tensor,
        prefix: &kernels::TracePrefix,
        tail_qkv: &Tensor,
    ) -> Result<Tensor> {
        let (ob, b1, b2) = self.biases()?;
        let p = self.params(&ob, &b1, &b2);
        kernels::encoder_layer_grouped(xs, prefix, tail_qkv, &p, self.attn.heads)
    }
}

/// `TF(h, H, L)`: L encoder layers and a final LayerNorm, under `<name>.tfm.*`.
#[derive(Clone, Debug)]
pub struct Stack {
    layers: Vec<EncoderLayer>,
    norm: LayerNorm,
}

impl Stack {
    pub fn new(
        vb: VarBuilder,
        h: usize,
        heads: usize,
        layers: usize,
        dropout: f64,
    ) -> Result<Stack> {
        let vb = vb.pp("tfm");
        let ls = (0..layers)
            .map(|k| EncoderLayer::new(vb.pp("layers").pp(k), h, heads, dropout))
            .collect::<Result<Vec<_>>>()?;
        Ok(Stack {
            layers: ls,
            norm: LayerNorm::new(vb.pp("norm"), h)?,
        })
    }

    /// `xs`: `[n_seq, seq_len, h]` → same shape.
    pub fn forward(&self, xs: &Tensor, mode: &mut Mode) -> Result<Tensor> {
        let mut x = xs.clone();
        for l in &self.layers {
            x = l.forward(&x, mode)?;
        }
        self.norm.forward(&x)
    }

    /// The output at the last position: `[n_seq, h]`.
    pub fn reduce(&self, xs: &Tensor, mode: &mut Mode) -> Result<Tensor> {
        if kernels::applies(xs) && !self.layers.is_empty() {
            return self.reduce_fused(xs, None, mode);
        }
        let y = self.forward(xs, mode)?;
        let l = y.dim(1)?;
        y.narrow(1, l - 1, 1)?.squeeze(1)
    }

    /// `reduce` through the fused layers: only the last position is read, so the last layer
    /// computes it alone (the final LayerNorm is per position, so it can follow the
    /// narrowing). `first`: what the first layer is given besides its input, if anything
    /// (inference).
    fn reduce_fused(&self, xs: &Tensor, first: Option<First>, mode: &mut Mode) -> Result<Tensor> {
        let last = self.layers.len().saturating_sub(1);
        let mut x = xs.clone();
        for (k, l) in self.layers.iter().enumerate() {
            let rows = if k == last {
                kernels::Rows::Last
            } else {
                kernels::Rows::All
            };
            x = match first {
                Some(First::Projected(qkv)) if k == 0 => l.projected(&x, qkv, rows)?,
                Some(First::Grouped(pre, pt)) if k == 0 => match rows {
                    kernels::Rows::All => l.grouped(&x, pre, pt)?,
                    // A one-layer stack: its only layer computes the query row alone.
                    kernels::Rows::Last => {
                        candle_core::bail!("a grouped first layer that is also the last")
                    }
                },
                _ => l.fused(&x, mode, rows)?,
            };
        }
        self.norm.forward(&x)?.squeeze(1)
    }

    /// The first layer's input projection of `xs [.., h]` (`[.., 3h]`), for
    /// [`Stack::reduce_projected`]: rows that many sequences share can be projected once.
    pub fn first_projection(&self, xs: &Tensor) -> Result<Tensor> {
        self.layers
            .first()
            .ok_or_else(|| candle_core::Error::Msg("a stack without layers".into()))?
            .project(xs)
    }

    /// [`Stack::reduce`] in inference, with `qkv [n, l, 3h]` the first layer's projection of
    /// `xs [n, l, h]` (as [`Stack::first_projection`] gives it). Off the CPU, `qkv` is not
    /// needed: the plain reduce gives the same.
    pub fn reduce_projected(&self, xs: &Tensor, qkv: &Tensor) -> Result<Tensor> {
        if self.layers.is_empty() {
            candle_core::bail!("a stack without layers");
        }
        if !kernels::applies(xs) {
            return self.reduce(xs, &mut Mode::Eval);
        }
        self.reduce_fused(xs, Some(First::Projected(qkv)), &mut Mode::Eval)
    }

    /// [`Stack::reduce`] in inference for sequences of a trace prefix and their pair's tail
    /// ([`kernels::trace_prefix`]), given the first layer's projection of the prefixes (in
    /// `prefix`) and of each pair's tail rows (`tail_qkv [B, R, 3h]`): the first layer then
    /// attends grouped by trace. `None` when the stack cannot (off the CPU, or a single
    /// layer, which computes the query row alone): the caller takes another path.
    pub fn reduce_grouped(
        &self,
        xs: &Tensor,
        prefix: &kernels::TracePrefix,
        tail_qkv: &Tensor,
    ) -> Result<Option<Tensor>> {
        if self.layers.len() < 2 || !kernels::applies(xs) {
            return Ok(None);
        }
        let first = First::Grouped(prefix, tail_qkv);
        self.reduce_fused(xs, Some(first), &mut Mode::Eval)
            .map(Some)
    }
}

/// What the first layer of an inference reduce is given besides its input.
#[derive(Clone, Copy)]
enum First<'a> {
    /// Its input projection of every sequence.
    Projected(&'a Tensor),
    /// The trace prefixes and the pairs' tail rows, projected.
    Grouped(&'a kernels::TracePrefix, &'a Tensor),
}

/// The sinusoidal table `[len, h]` in f32, as PyTorch computes it.
pub fn positional_table(len: usize, h: usize, device: &Device) -> Result<Tensor> {
    let mut pe = vec![0f32; len * h];
    let c = -(10000f64.ln()) / h as f64;
    for p in 0..len {
        for k in (0..h).step_by(2) {
            let freq = ((k as f32) * c as f32).exp();
            let a = p as f32 * freq;
            pe[p * h + k] = a.sin();
            if k + 1 < h {
                pe[p * h + k + 1] = a.cos();
            }
        }
    }
    Tensor::from_vec(pe, (len, h), device)
}

/// The dtype every model computes in.
pub const DTYPE: DType = DType::F32;
