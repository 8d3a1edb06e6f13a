//! Building blocks with gradients that are really there: linear layers, the MLP, LayerNorm,
//! the multi-head self-attention's parameters, the post-norm encoder stack and the
//! sinusoidal table. What each computes is an op of `ops`, which runs our fused CPU kernel
//! or candle's differentiable primitives.

use super::kernels::{self, EncoderParams, Rows};
use super::ops;
pub use super::ops::{add_positions_dropout, dropout, sigmoid, softmax_last, Mode};
use candle_core::{DType, Device, Module, Result, Tensor};
use candle_nn::{Init, VarBuilder};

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
    /// `act(x Wᵀ + b)` ([`ops::linear`]).
    fn apply(&self, xs: &Tensor, relu: bool) -> Result<Tensor> {
        ops::linear(xs, &self.weight, self.bias.as_ref(), relu)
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

    /// Its two layers as [`ops::tokens`] takes them (weight, bias, ReLU after it).
    pub fn layers(&self) -> Result<[kernels::Layer<'_>; 2]> {
        fn bias(l: &Linear) -> Result<&Tensor> {
            l.bias
                .as_ref()
                .ok_or_else(|| candle_core::Error::Msg("an Mlp's layers have biases".into()))
        }
        Ok([
            (&self.l0.weight, bias(&self.l0)?, true),
            (&self.l1.weight, bias(&self.l1)?, false),
        ])
    }
}

impl Module for Mlp {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        self.l1.forward(&self.l0.forward_relu(xs)?)
    }
}

/// LayerNorm over the last axis (eps 1e-5).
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
        ops::layer_norm(xs, &self.weight, &self.bias, 1e-5)
    }
}

/// Multi-head self-attention's parameters: a packed `[3h, h]` input projection and the
/// output projection (no masks; [`ops::attention`] computes it).
#[derive(Clone, Debug)]
struct SelfAttention {
    in_proj_weight: Tensor,
    in_proj_bias: Tensor,
    out_proj: Linear,
    heads: usize,
}

impl SelfAttention {
    fn new(vb: VarBuilder, h: usize, heads: usize) -> Result<SelfAttention> {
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
        })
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
            // One dropout rate for the attention's probabilities and the layer's three.
            attn: SelfAttention::new(vb.pp("self_attn"), h, heads)?,
            linear1: Linear::torch_default(vb.pp("linear1"), h, h)?,
            linear2: Linear::torch_default(vb.pp("linear2"), h, h)?,
            norm1: LayerNorm::new(vb.pp("norm1"), h)?,
            norm2: LayerNorm::new(vb.pp("norm2"), h)?,
            dropout,
        })
    }

    /// The layer on `xs [n, l, h]` ([`ops::encoder_layer`]); `Rows::Last`: only the last
    /// position's output (`[n, 1, h]`).
    fn forward(&self, xs: &Tensor, mode: &mut Mode, rows: Rows) -> Result<Tensor> {
        let (ob, b1, b2) = self.biases()?;
        let p = self.params(&ob, &b1, &b2);
        ops::encoder_layer(xs, &p, self.attn.heads, self.dropout, mode, rows)
    }

    /// The biases of the three linears (the ops take them by reference).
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

    fn params<'a>(&'a self, ob: &'a Tensor, b1: &'a Tensor, b2: &'a Tensor) -> EncoderParams<'a> {
        EncoderParams {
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

    /// Inference with the input projection given (`qkv = project(xs)`).
    fn projected(&self, xs: &Tensor, qkv: &Tensor, rows: Rows) -> Result<Tensor> {
        let (ob, b1, b2) = self.biases()?;
        let p = self.params(&ob, &b1, &b2);
        ops::encoder_layer_projected(xs, qkv, &p, self.attn.heads, rows)
    }

    /// Inference over sequences of a trace prefix and their pair's tail, given the
    /// projections of both (see [`ops::encoder_layer_grouped`]).
    fn grouped(
        &self,
        xs: &Tensor,
        prefix: &kernels::TracePrefix,
        tail_qkv: &Tensor,
    ) -> Result<Tensor> {
        let (ob, b1, b2) = self.biases()?;
        let p = self.params(&ob, &b1, &b2);
        ops::encoder_layer_grouped(xs, prefix, tail_qkv, &p, self.attn.heads)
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

    /// The output at the last position: `[n_seq, h]`. Only the last position is read, so
    /// the last layer computes it alone (the final LayerNorm is per position, so it can
    /// follow the narrowing).
    pub fn reduce(&self, xs: &Tensor, mode: &mut Mode) -> Result<Tensor> {
        self.reduce_with(xs, None, mode)
    }

    /// [`Stack::reduce`] of the sequences `how` assembles from the objects, the body and the
    /// tail (as [`ops::sequences`]): one op for the assembly and the whole stack
    /// (`ops::encoder_stack_over`).
    pub fn reduce_over(
        &self,
        parts: (&Tensor, &Tensor, &Tensor),
        how: kernels::Assembly,
        mode: &mut Mode,
    ) -> Result<Tensor> {
        if self.layers.is_empty() {
            return self.reduce(&ops::sequences(parts.0, parts.1, parts.2, how)?, mode);
        }
        let x = self.with_params(|ps, heads, p| {
            ops::encoder_stack_over(parts, how, ps, heads, p, mode, Rows::Last)
        })?;
        self.norm.forward(&x)?.squeeze(1)
    }

    /// `f(every layer's parameters, heads, dropout)`, for a stack with layers.
    fn with_params<R>(
        &self,
        f: impl FnOnce(&[EncoderParams], usize, f64) -> Result<R>,
    ) -> Result<R> {
        let biases = self
            .layers
            .iter()
            .map(EncoderLayer::biases)
            .collect::<Result<Vec<_>>>()?;
        let ps: Vec<EncoderParams> = self
            .layers
            .iter()
            .zip(&biases)
            .map(|(l, (ob, b1, b2))| l.params(ob, b1, b2))
            .collect();
        f(&ps, self.layers[0].attn.heads, self.layers[0].dropout)
    }

    /// [`Stack::reduce`], with `first`: what the first layer is given besides its input, if
    /// anything (inference).
    fn reduce_with(&self, xs: &Tensor, first: Option<First>, mode: &mut Mode) -> Result<Tensor> {
        if self.layers.is_empty() {
            let l = xs.dim(1)?;
            return self.norm.forward(&xs.narrow(1, l - 1, 1)?)?.squeeze(1);
        }
        if first.is_none() {
            // One op for the whole stack (`ops::encoder_stack`).
            let x = self.with_params(|ps, heads, p| {
                ops::encoder_stack(xs, ps, heads, p, mode, Rows::Last)
            })?;
            return self.norm.forward(&x)?.squeeze(1);
        }
        let mut x = xs.clone();
        for (k, l) in self.layers.iter().enumerate() {
            let rows = Rows::of_layer(k, self.layers.len(), Rows::Last);
            x = match first {
                Some(First::Projected(qkv)) if k == 0 => l.projected(&x, qkv, rows)?,
                Some(First::Grouped(pre, pt)) if k == 0 => match rows {
                    Rows::All => l.grouped(&x, pre, pt)?,
                    // A one-layer stack: its only layer computes the query row alone.
                    Rows::Last => {
                        candle_core::bail!("a grouped first layer that is also the last")
                    }
                },
                _ => l.forward(&x, mode, rows)?,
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
    /// `xs [n, l, h]` (as [`Stack::first_projection`] gives it).
    pub fn reduce_projected(&self, xs: &Tensor, qkv: &Tensor) -> Result<Tensor> {
        if self.layers.is_empty() {
            candle_core::bail!("a stack without layers");
        }
        self.reduce_with(xs, Some(First::Projected(qkv)), &mut Mode::Eval)
    }

    /// [`Stack::reduce`] in inference for sequences of a trace prefix and their pair's tail
    /// ([`kernels::trace_prefix`]), given the first layer's projection of the prefixes (in
    /// `prefix`) and of each pair's tail rows (`tail_qkv [B, R, 3h]`): the first layer then
    /// attends grouped by trace. `None` for a single layer (it computes the query row
    /// alone): the caller takes another path.
    pub fn reduce_grouped(
        &self,
        xs: &Tensor,
        prefix: &kernels::TracePrefix,
        tail_qkv: &Tensor,
    ) -> Result<Option<Tensor>> {
        if self.layers.len() < 2 {
            return Ok(None);
        }
        let first = First::Grouped(prefix, tail_qkv);
        self.reduce_with(xs, Some(first), &mut Mode::Eval).map(Some)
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
