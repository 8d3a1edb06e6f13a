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

struct Saved {
    qkv: Vec<f32>,
    o: Vec<f32>,
    z1: Vec<f32>,
    x1: Vec<f32>,
    f: Vec<f32>,
    z2: Vec<f32>,
}

struct EncoderLayer {
    heads: usize,
    masks: Option<LayerMasks>,
    saved: Mutex<Option<Saved>>,
}

const EPS: f32 = 1e-5;

/// `x + a ⊙ mask` (or `x + a`).
fn residual(x: &[f32], a: &[f32], m: Option<Mask>) -> Vec<f32> {
    let mut z = a.to_vec();
    if let Some(m) = m {
        mask_in_place(&mut z, m);
    }
    z.par_chunks_mut(16384)
        .zip(x.par_chunks(16384))
        .for_each(|(z, x)| simd(|| z.iter_mut().zip(x).for_each(|(z, x)| *z += x)));
    z
}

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

impl EncoderLayer {
    fn mask(&self, k: usize) -> Option<Mask> {
        self.masks.map(|m| m[k])
    }
}

impl CustomOp2 for EncoderLayer {
    fn name(&self) -> &'static str {
        "groundlab-encoder-layer"
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        ps: &CpuStorage,
        pl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (x, p) = (cpu_f32(xs, xl, self.name())?, cpu_f32(ps, pl, self.name())?);
        let (n, len, h) = xl.shape().dims3()?;
        if p.len() != sizes(h).iter().sum::<usize>() || h % self.heads != 0 {
            candle_core::bail!(
                "{}: {} packed parameters for h = {h}, {} heads",
                self.name(),
                p.len(),
                self.heads
            );
        }
        let [in_w, in_b, out_w, out_b, l1_w, l1_b, l2_w, l2_b, n1_w, n1_b, n2_w, n2_b] =
            unpack(p, h);
        let m = n * len;
        let qkv = linear::forward(x, in_w, in_b, (m, h, 3 * h), false);
        let o = attention::forward(
            &qkv,
            attention::Dims {
                n,
                len,
                h,
                heads: self.heads,
            },
            self.mask(0),
        );
        let a = linear::forward(&o, out_w, out_b, (m, h, h), false);
        let z1 = residual(x, &a, self.mask(1));
        drop(a);
        let x1 = norm::forward(&z1, n1_w, n1_b, EPS);
        let f = linear::forward(&x1, l1_w, l1_b, (m, h, h), true);
        let mut fd = f.clone();
        if let Some(mk) = self.mask(2) {
            mask_in_place(&mut fd, mk);
        }
        let f2 = linear::forward(&fd, l2_w, l2_b, (m, h, h), false);
        drop(fd);
        let z2 = residual(&x1, &f2, self.mask(3));
        drop(f2);
        let y = norm::forward(&z2, n2_w, n2_b, EPS);
        *self.saved.lock().expect("encoder state") = Some(Saved {
            qkv,
            o,
            z1,
            x1,
            f,
            z2,
        });
        Ok((CpuStorage::F32(y), xl.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        packed: &Tensor,
        _res: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (n, len, h) = x.dims3()?;
        let m = n * len;
        let guard = self.saved.lock().expect("encoder state");
        let Some(s) = guard.as_ref() else {
            candle_core::bail!("{}: backward without a forward pass", self.name());
        };
        let (dx, dp) = with_data(x, |x| {
            with_data(packed, |p| {
                with_data(g, |g| {
                    let [in_w, _, out_w, _, l1_w, _, l2_w, _, n1_w, _, n2_w, _] = unpack(p, h);
                    // y = LN₂(z2)
                    let mut dz2 = vec![0f32; m * h];
                    let (dn2_w, dn2_b) = norm::backward(&s.z2, g, n2_w, EPS, &mut dz2, false);
                    // z2 = x1 + drop₃(f2): dx1 starts as dz2, df2 = dz2 ⊙ mask₃.
                    let mut dx1 = dz2.clone();
                    let mut df2 = dz2;
                    if let Some(mk) = self.mask(3) {
                        mask_in_place(&mut df2, mk);
                    }
                    // f2 = W₂ fd + b₂, fd = drop₂(f)
                    let mut fd = s.f.clone();
                    if let Some(mk) = self.mask(2) {
                        mask_in_place(&mut fd, mk);
                    }
                    let mut df = vec![0f32; m * h];
                    let (dl2_w, dl2_b) =
                        linear::backward(&df2, &fd, l2_w, (m, h, h), Some((&mut df, false)));
                    drop((fd, df2));
                    if let Some(mk) = self.mask(2) {
                        mask_in_place(&mut df, mk);
                    }
                    // f = relu(W₁ x1 + b₁)
                    linear::relu_backward(&mut df, &s.f);
                    let (dl1_w, dl1_b) =
                        linear::backward(&df, &s.x1, l1_w, (m, h, h), Some((&mut dx1, true)));
                    drop(df);
                    // x1 = LN₁(z1)
                    let mut dz1 = vec![0f32; m * h];
                    let (dn1_w, dn1_b) = norm::backward(&s.z1, &dx1, n1_w, EPS, &mut dz1, false);
                    drop(dx1);
                    // z1 = x + drop₁(a): dx starts as dz1, da = dz1 ⊙ mask₁.
                    let mut dx = dz1.clone();
                    let mut da = dz1;
                    if let Some(mk) = self.mask(1) {
                        mask_in_place(&mut da, mk);
                    }
                    // a = W_out o + b_out
                    let mut d_o = vec![0f32; m * h];
                    let (dout_w, dout_b) =
                        linear::backward(&da, &s.o, out_w, (m, h, h), Some((&mut d_o, false)));
                    drop(da);
                    let dqkv = attention::backward(
                        &s.qkv,
                        &d_o,
                        attention::Dims {
                            n,
                            len,
                            h,
                            heads: self.heads,
                        },
                        self.mask(0),
                    );
                    drop(d_o);
                    let (din_w, din_b) =
                        linear::backward(&dqkv, x, in_w, (m, h, 3 * h), Some((&mut dx, true)));
                    let mut dp = Vec::with_capacity(p.len());
                    for part in [
                        din_w, din_b, dout_w, dout_b, dl1_w, dl1_b, dl2_w, dl2_b, dn1_w, dn1_b,
                        dn2_w, dn2_b,
                    ] {
                        dp.extend_from_slice(&part);
                    }
                    (dx, dp)
                })
            })
        })???;
        Ok((Some(tensor(dx, x)?), Some(tensor(dp, packed)?)))
    }
}

/// One encoder layer on `x [n, l, h]`; `masks` in train mode.
pub fn encoder_layer(
    x: &Tensor,
    p: &EncoderParams,
    heads: usize,
    masks: Option<LayerMasks>,
) -> Result<Tensor> {
    let flat = p
        .all()
        .into_iter()
        .map(|t| t.flatten_all())
        .collect::<Result<Vec<_>>>()?;
    let packed = Tensor::cat(&flat, 0)?;
    x.contiguous()?.apply_op2(
        &packed,
        EncoderLayer {
            heads,
            masks,
            saved: Mutex::new(None),
        },
    )
}
