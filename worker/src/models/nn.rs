//! Building blocks with gradients that are really there: linear layers, the MLP, LayerNorm,
//! softmax, dropout with seeded masks, multi-head self-attention, the post-norm encoder
//! stack and the sinusoidal table. Only differentiable candle ops are used (candle's fused
//! `softmax_last_dim`, `layer_norm` and `sdpa` have no backward pass).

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

/// Inverted dropout with a mask drawn from our generator.
pub fn dropout(xs: &Tensor, p: f64, mode: &mut Mode) -> Result<Tensor> {
    let Mode::Train(rng) = mode else {
        return Ok(xs.clone());
    };
    if p <= 0.0 {
        return Ok(xs.clone());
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
    /// `weight_bound` / `bias` as PyTorch initialises the layer (see MODELS.md §2).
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

impl Module for Linear {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        let dims = xs.dims().to_vec();
        let d_in = *dims.last().expect("rank ≥ 1");
        let m = xs.elem_count() / d_in;
        let y = xs.reshape((m, d_in))?.matmul(&self.weight.t()?)?;
        let y = match &self.bias {
            Some(b) => y.broadcast_add(b)?,
            None => y,
        };
        let mut out = dims;
        *out.last_mut().expect("rank ≥ 1") = self.weight.dim(0)?;
        y.reshape(out)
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
        self.l1.forward(&self.l0.forward(xs)?.relu()?)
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
        let mean = xs.mean_keepdim(D::Minus1)?;
        let xc = xs.broadcast_sub(&mean)?;
        let var = xc.sqr()?.mean_keepdim(D::Minus1)?;
        let y = xc.broadcast_div(&(var + 1e-5)?.sqrt()?)?;
        y.broadcast_mul(&self.weight)?.broadcast_add(&self.bias)
    }
}

/// Softmax over the last axis. On the CPU a fused op that keeps only its output (one
/// tensor instead of four for backprop) and whose backward, `dx = y ⊙ (dy − Σ dy ⊙ y)`, is
/// written with differentiable tensor ops; elsewhere the same function from primitives.
pub fn softmax_last(xs: &Tensor) -> Result<Tensor> {
    if xs.device().is_cpu() && xs.dtype() == DType::F32 {
        return xs.contiguous()?.apply_op1(SoftmaxLast);
    }
    let max = xs.max_keepdim(D::Minus1)?.detach();
    let e = xs.broadcast_sub(&max)?.exp()?;
    let s = e.sum_keepdim(D::Minus1)?;
    e.broadcast_div(&s)
}

struct SoftmaxLast;

/// The keep-or-drop decision of element `i` under dropout seed `seed`: a counter-based hash,
/// so the mask can be regenerated in backward instead of stored, in any chunk order.
#[inline]
fn keep(seed: u64, i: u64, threshold: u32) -> bool {
    let mut z = seed ^ i.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    ((z ^ (z >> 31)) >> 32) as u32 <= threshold
}

/// Fused `dropout(softmax(x))` over the last axis for training on the CPU. It keeps only
/// its input and output for backprop: the backward recomputes the softmax from the input
/// and regenerates the mask from the seed, where the composite form stores four
/// score-sized tensors.
struct SoftmaxDropout {
    seed: u64,
    p: f64,
}

impl SoftmaxDropout {
    fn threshold(&self) -> u32 {
        (((1.0 - self.p) * 4294967296.0) as u64)
            .saturating_sub(1)
            .min(u32::MAX as u64) as u32
    }
}

fn softmax_rows(x: &[f32], n: usize, out: &mut [f32]) {
    for (orow, xrow) in out.chunks_mut(n).zip(x.chunks(n)) {
        let max = xrow.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        let mut sum = 0f32;
        for (y, &v) in orow.iter_mut().zip(xrow) {
            *y = (v - max).exp();
            sum += *y;
        }
        let inv = 1.0 / sum;
        orow.iter_mut().for_each(|y| *y *= inv);
    }
}

/// Rows of the last axis handed to one rayon task.
const ROWS_PER_TASK: usize = 64;

/// The contiguous f32 data of a custom op's input and the length of its last axis.
fn contiguous_rows<'a>(
    storage: &'a candle_core::CpuStorage,
    layout: &candle_core::Layout,
    op: &str,
) -> Result<(&'a [f32], usize)> {
    let candle_core::CpuStorage::F32(data) = storage else {
        candle_core::bail!("{op}: f32 only");
    };
    let (start, end) = layout
        .contiguous_offsets()
        .ok_or_else(|| candle_core::Error::Msg(format!("{op}: contiguous input only")))?;
    Ok((&data[start..end], *layout.dims().last().expect("rank ≥ 1")))
}

impl candle_core::CustomOp1 for SoftmaxDropout {
    fn name(&self) -> &'static str {
        "groundlab-softmax-dropout"
    }

    fn cpu_fwd(
        &self,
        storage: &candle_core::CpuStorage,
        layout: &candle_core::Layout,
    ) -> Result<(candle_core::CpuStorage, candle_core::Shape)> {
        use rayon::prelude::*;
        let (src, n) = contiguous_rows(storage, layout, self.name())?;
        let (thr, scale) = (self.threshold(), (1.0 / (1.0 - self.p)) as f32);
        let mut out = vec![0f32; src.len()];
        let chunk = n * ROWS_PER_TASK;
        out.par_chunks_mut(chunk)
            .zip(src.par_chunks(chunk))
            .enumerate()
            .for_each(|(c, (o, x))| {
                softmax_rows(x, n, o);
                let base = (c * chunk) as u64;
                for (k, y) in o.iter_mut().enumerate() {
                    *y = if keep(self.seed, base + k as u64, thr) {
                        *y * scale
                    } else {
                        0.0
                    };
                }
            });
        Ok((candle_core::CpuStorage::F32(out), layout.shape().clone()))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad_res: &Tensor) -> Result<Option<Tensor>> {
        use rayon::prelude::*;
        let x = arg.contiguous()?.flatten_all()?.to_vec1::<f32>()?;
        let g = grad_res.contiguous()?.flatten_all()?.to_vec1::<f32>()?;
        let n = *arg.dims().last().expect("rank ≥ 1");
        let (thr, scale) = (self.threshold(), (1.0 / (1.0 - self.p)) as f32);
        let mut dx = vec![0f32; x.len()];
        let chunk = n * ROWS_PER_TASK;
        dx.par_chunks_mut(chunk)
            .zip(x.par_chunks(chunk))
            .zip(g.par_chunks(chunk))
            .enumerate()
            .for_each(|(c, ((d, xc), gc))| {
                let mut y = vec![0f32; xc.len()];
                softmax_rows(xc, n, &mut y);
                let base = (c * chunk) as u64;
                // dy = g ⊙ mask / keep; dx = y ⊙ (dy − Σ dy ⊙ y), row by row.
                for (r, (drow, yrow)) in d.chunks_mut(n).zip(y.chunks(n)).enumerate() {
                    let off = r * n;
                    let mut dot = 0f32;
                    for j in 0..n {
                        let dy = if keep(self.seed, base + (off + j) as u64, thr) {
                            gc[off + j] * scale
                        } else {
                            0.0
                        };
                        drow[j] = dy;
                        dot += dy * yrow[j];
                    }
                    for j in 0..n {
                        drow[j] = yrow[j] * (drow[j] - dot);
                    }
                }
            });
        Ok(Some(Tensor::from_vec(dx, arg.shape(), arg.device())?))
    }
}

/// `dropout(softmax(x))` over the last axis: fused on the CPU in train mode.
pub fn softmax_dropout(xs: &Tensor, p: f64, mode: &mut Mode) -> Result<Tensor> {
    match mode {
        Mode::Train(rng) if p > 0.0 && xs.device().is_cpu() && xs.dtype() == DType::F32 => {
            let seed = rng.next_u64();
            xs.contiguous()?.apply_op1(SoftmaxDropout { seed, p })
        }
        _ => dropout(&softmax_last(xs)?, p, mode),
    }
}

/// The mask [`softmax_dropout`] applies for `seed` (scaled keep values), for tests.
pub fn softmax_dropout_mask(seed: u64, p: f64, n: usize) -> Vec<f32> {
    let op = SoftmaxDropout { seed, p };
    let (thr, scale) = (op.threshold(), (1.0 / (1.0 - p)) as f32);
    (0..n as u64)
        .map(|i| if keep(seed, i, thr) { scale } else { 0.0 })
        .collect()
}

impl candle_core::CustomOp1 for SoftmaxLast {
    fn name(&self) -> &'static str {
        "groundlab-softmax-last"
    }

    fn cpu_fwd(
        &self,
        storage: &candle_core::CpuStorage,
        layout: &candle_core::Layout,
    ) -> Result<(candle_core::CpuStorage, candle_core::Shape)> {
        use rayon::prelude::*;
        let (src, n) = contiguous_rows(storage, layout, self.name())?;
        let mut out = vec![0f32; src.len()];
        out.par_chunks_mut(n * ROWS_PER_TASK)
            .zip(src.par_chunks(n * ROWS_PER_TASK))
            .for_each(|(o, x)| softmax_rows(x, n, o));
        Ok((candle_core::CpuStorage::F32(out), layout.shape().clone()))
    }

    fn bwd(&self, _arg: &Tensor, res: &Tensor, grad_res: &Tensor) -> Result<Option<Tensor>> {
        let dot = (grad_res * res)?.sum_keepdim(D::Minus1)?;
        Ok(Some(res.mul(&grad_res.broadcast_sub(&dot)?)?))
    }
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
        let p = softmax_dropout(&scores, self.dropout, mode)?;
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
        let a = dropout(&self.attn.forward(xs, mode)?, self.dropout, mode)?;
        let x = self.norm1.forward(&(xs + a)?)?;
        let f = dropout(&self.linear1.forward(&x)?.relu()?, self.dropout, mode)?;
        let f = dropout(&self.linear2.forward(&f)?, self.dropout, mode)?;
        self.norm2.forward(&(x + f)?)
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
        let y = self.forward(xs, mode)?;
        let l = y.dim(1)?;
        y.narrow(1, l - 1, 1)?.squeeze(1)
    }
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
