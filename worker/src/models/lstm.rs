//! The two LSTM baselines (docs/spec/MODELS.md §6): `lstm_flat` reads the flat scene (obj0 | obj1 |
//! obj2 | body = 120 values per step) and the words with two LSTMs; `lstm_factored` runs one
//! shared LSTM over each object's trace and the body's, after a linear projection, and a
//! language LSTM over the words. Both read the one-hot rows including trailing zero pads
//! and take the last output; `nn.LSTM` semantics (gates i, f, g, o; two biases; zero state).

use super::nn::{default_bound, sigmoid, Linear, Mlp};
use super::ops;
use candle_core::{Module, Result, Tensor};
use candle_nn::{Init, VarBuilder};
use groundlab_shared::spec::{Arch, ModelConfig};

/// A multi-layer LSTM with PyTorch's parameter names (`weight_ih_l{k}`, …).
#[derive(Clone, Debug)]
pub struct Lstm {
    layers: Vec<(Linear, Linear)>,
}

impl Lstm {
    pub fn new(vb: VarBuilder, d_in: usize, h: usize, layers: usize) -> Result<Lstm> {
        let b = default_bound(h);
        let u = Init::Uniform { lo: -b, up: b };
        let ls = (0..layers)
            .map(|k| {
                let i = if k == 0 { d_in } else { h };
                let ih = Linear {
                    weight: vb.get_with_hints((4 * h, i), &format!("weight_ih_l{k}"), u)?,
                    bias: Some(vb.get_with_hints(4 * h, &format!("bias_ih_l{k}"), u)?),
                };
                let hh = Linear {
                    weight: vb.get_with_hints((4 * h, h), &format!("weight_hh_l{k}"), u)?,
                    bias: Some(vb.get_with_hints(4 * h, &format!("bias_hh_l{k}"), u)?),
                };
                Ok((ih, hh))
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Lstm { layers: ls })
    }

    /// `xs`: `[batch, len, d_in]` → the top layer's output at the last step, `[batch, h]`.
    pub fn last(&self, xs: &Tensor) -> Result<Tensor> {
        let mut seq = xs.clone();
        for (li, (ih, hh)) in self.layers.iter().enumerate() {
            let top = li + 1 == self.layers.len();
            let both = |l: &'_ Linear| -> Result<Tensor> {
                l.bias
                    .clone()
                    .ok_or_else(|| candle_core::Error::Msg("LSTM layers have both biases".into()))
            };
            let (bi, bh) = (both(ih)?, both(hh)?);
            seq = ops::lstm_layer(&seq, (&ih.weight, &bi), (&hh.weight, &bh), top)?;
        }
        Ok(seq)
    }
}

pub enum LstmModel {
    Flat {
        lstm_scene: Lstm,
        lstm: Lstm,
        fc_out: Mlp,
    },
    Factored {
        object_proj: Linear,
        body_proj: Linear,
        lstm_obj: Lstm,
        lstm_lang: Lstm,
        fc_out: Mlp,
    },
}

impl LstmModel {
    pub fn new(cfg: &ModelConfig, vb: VarBuilder) -> Result<LstmModel> {
        let (h, l, v) = (cfg.hidden, cfg.layers, cfg.vocab_size);
        Ok(match cfg.arch {
            Arch::LstmFlat => LstmModel::Flat {
                lstm_scene: Lstm::new(vb.pp("lstm_scene"), 3 * 39 + 3, h, l)?,
                lstm: Lstm::new(vb.pp("lstm"), v, h, l)?,
                fc_out: Mlp::new(vb.pp("fc_out"), 2 * h, h, 1)?,
            },
            Arch::LstmFactored => LstmModel::Factored {
                object_proj: Linear::torch_default(vb.pp("object_proj"), 39, h)?,
                body_proj: Linear::torch_default(vb.pp("body_proj"), 3, h)?,
                lstm_obj: Lstm::new(vb.pp("lstm_obj"), h, h, l)?,
                lstm_lang: Lstm::new(vb.pp("lstm_lang"), v, h, l)?,
                fc_out: Mlp::new(vb.pp("fc_out"), 5 * h, h, 1)?,
            },
            a => candle_core::bail!("{a} is not an LSTM"),
        })
    }

    /// `objs [B,T,N,39]`, `body [B,T,1,3]`, `descr [B,S,V]` → `prob [B,1]`.
    pub fn forward(&self, objs: &Tensor, body: &Tensor, descr: &Tensor) -> Result<Tensor> {
        self.head(&self.scene(objs, body)?, &self.sentence(descr)?)
    }

    /// The scene summary the head reads, from the trace alone: `[B, h]` (flat) or
    /// `[B, 4h]` (factored: obj0, obj1, obj2, body).
    pub fn scene(&self, objs: &Tensor, body: &Tensor) -> Result<Tensor> {
        let (b, t, n, f) = objs.dims4()?;
        match self {
            LstmModel::Flat { lstm_scene, .. } => {
                let scene = Tensor::cat(
                    &[&objs.reshape((b, t, n * f))?, &body.reshape((b, t, 3))?],
                    2,
                )?;
                lstm_scene.last(&scene)
            }
            LstmModel::Factored {
                object_proj,
                body_proj,
                lstm_obj,
                ..
            } => {
                let x = Tensor::cat(&[&object_proj.forward(objs)?, &body_proj.forward(body)?], 2)?; // [B,T,E,h]
                let e = n + 1;
                let h = x.dim(3)?;
                let seqs = x.permute((0, 2, 1, 3))?.reshape((b * e, t, h))?;
                lstm_obj.last(&seqs)?.reshape((b, e * h))
            }
        }
    }

    /// The sentence summary, from the words alone: `[B, h]`.
    pub fn sentence(&self, descr: &Tensor) -> Result<Tensor> {
        match self {
            LstmModel::Flat { lstm, .. } => lstm.last(descr),
            LstmModel::Factored { lstm_lang, .. } => lstm_lang.last(descr),
        }
    }

    /// The probability from paired summaries (row k of each).
    pub fn head(&self, scene: &Tensor, sentence: &Tensor) -> Result<Tensor> {
        let fc_out = match self {
            LstmModel::Flat { fc_out, .. } | LstmModel::Factored { fc_out, .. } => fc_out,
        };
        sigmoid(&fc_out.forward(&Tensor::cat(&[scene, sentence], 1)?)?)
    }
}
