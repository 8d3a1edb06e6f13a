//! The six Transformer truth functions (docs/spec/MODELS.md §2–§5): the unstructured Transformer (UT),
//! the spatial-first (SFT, as coded or as in the paper) and the temporal-first (TFT), each
//! with or without word aggregation (WA).
//!
//! Key characteristics, as the authors coded them: two-layer input encoders; sinusoidal
//! positions along time for traces and along word index for words, each followed by
//! dropout; a 2-d modality flag and one shared `Linear(h+2 → h)`; a single zero-initialised
//! query shared by every reduce and read out at the last position; post-norm encoder layers
//! with a feed-forward of width h and a final LayerNorm; no masks; a sigmoid head.
//!
//! Internally every sequence is batch-first (`[n_seq, len, h]`); the token orders are those
//! of the reference, so results differ from PyTorch only by float rounding.

use super::kernels::Assembly;
use super::nn::{positional_table, sigmoid, Linear, Mlp, Mode, Stack};
use super::ops;
use candle_core::{Module, Result, Tensor};
use candle_nn::{Init, VarBuilder};
use groundlab_shared::spec::{Arch, ModelConfig, SftVariant};

const OBJ: usize = 39;
const BODY: usize = 3;

/// What attends over the assembled sequences, with the stacks each shape has: one stack, or
/// two in sequence. Only these three can be built.
enum Body {
    /// UT: `transformer` over every token of the trace and the tail at once.
    Unstructured { transformer: Stack },
    /// SFT: `spatial_transformer` first — as coded, over time for each token, read at the
    /// last step; as in the paper, across tokens within each step, read at the query — then
    /// `temporal_transformer` over its summaries.
    SpatialFirst {
        variant: SftVariant,
        spatial: Stack,
        temporal: Stack,
    },
    /// TFT: `temporal_transformer` over each entity's steps first, then
    /// `spatial_transformer` over the entities' summaries.
    TemporalFirst { temporal: Stack, spatial: Stack },
}

pub struct Transformer {
    body: Body,
    /// Word aggregation (the `_wa` architectures): `word_transformer` summarises the words
    /// into one token before they join the sequences.
    word: Option<Stack>,
    h: usize,
    dropout: f64,
    fc_cast_obj: Mlp,
    fc_cast_body: Mlp,
    fc_cast_words: Mlp,
    query: Tensor,
    dim_adjust_proj: Linear,
    fc_out: Mlp,
    pe: Tensor,
}

impl Transformer {
    pub fn new(cfg: &ModelConfig, vb: VarBuilder) -> Result<Transformer> {
        let (h, l, heads, p) = (cfg.hidden, cfg.layers, cfg.heads, cfg.dropout);
        let stack = |name: &str| Stack::new(vb.pp(name), h, heads, l, p);
        // The stacks are made in the reference's order (spatial before temporal), whatever
        // order the shape attends them in.
        let body = match cfg.arch {
            Arch::TransformerUt | Arch::TransformerUtWa => Body::Unstructured {
                transformer: stack("transformer")?,
            },
            Arch::TransformerSft | Arch::TransformerSftWa => {
                let spatial = stack("spatial_transformer")?;
                Body::SpatialFirst {
                    variant: cfg.sft_variant,
                    spatial,
                    temporal: stack("temporal_transformer")?,
                }
            }
            Arch::TransformerTft | Arch::TransformerTftWa => {
                let spatial = stack("spatial_transformer")?;
                Body::TemporalFirst {
                    spatial,
                    temporal: stack("temporal_transformer")?,
                }
            }
            a => candle_core::bail!("{a} is not a Transformer"),
        };
        Ok(Transformer {
            body,
            h,
            dropout: p,
            fc_cast_obj: Mlp::new(vb.pp("fc_cast_obj"), OBJ, h, h)?,
            fc_cast_body: Mlp::new(vb.pp("fc_cast_body"), BODY, h, h)?,
            fc_cast_words: Mlp::new(vb.pp("fc_cast_words"), cfg.vocab_size, h, h)?,
            query: vb.get_with_hints(h, "query", Init::Const(0.0))?,
            dim_adjust_proj: Linear::torch_default(vb.pp("dim_adjust_proj"), h + 2, h)?,
            fc_out: Mlp::new(vb.pp("fc_out"), h, h, 1)?,
            word: if cfg.arch.word_aggregation() {
                Some(stack("word_transformer")?)
            } else {
                None
            },
            pe: positional_table(1024, h, vb.device())?,
        })
    }

    /// The positional-encoding buffer as PyTorch saves it (`pe.pe`, `[5000, 1, h]`).
    pub fn pe_buffer(&self) -> Result<Tensor> {
        positional_table(5000, self.h, self.pe.device())?.unsqueeze(1)
    }

    /// `xs` encoded by `fc`, with the positions `pe` and dropout, then the modality flag
    /// (sensory or words) appended and the shared projection (h + 2 → h) applied: one op
    /// where the kernels apply (`ops::tokens`).
    fn tokens(
        &self,
        fc: &Mlp,
        xs: &Tensor,
        pe: &Tensor,
        sensory: bool,
        mode: &mut Mode,
    ) -> Result<Tensor> {
        let proj = &self.dim_adjust_proj;
        let bias = proj
            .bias
            .as_ref()
            .ok_or_else(|| candle_core::Error::Msg("dim_adjust_proj has a bias".into()))?;
        ops::tokens(
            xs,
            &fc.layers()?,
            pe,
            self.dropout,
            mode,
            (&proj.weight, bias),
            usize::from(!sensory),
        )
    }

    /// The query broadcast to `[n, 1, h]`.
    fn q(&self, n: usize) -> Result<Tensor> {
        self.query
            .reshape((1, 1, self.h))?
            .broadcast_as((n, 1, self.h))
    }

    /// Stage 2 of the two-stage models over stage 1's summaries (`[B·k, h]`, `k` per
    /// sample), with the query last.
    fn stage2(
        &self,
        stack: &Stack,
        summaries: Tensor,
        b: usize,
        mode: &mut Mode,
    ) -> Result<Tensor> {
        let st = summaries.reshape((b, (), self.h))?;
        stack.reduce(&Tensor::cat(&[&st, &self.q(b)?], 1)?, mode)
    }

    /// The trace side of every sequence: the objects `[B,T,N,h]` and the body `[B,T,1,h]`,
    /// encoded, with positions along time, dropout and the sensory flag.
    fn encode_trace(
        &self,
        objs: &Tensor,
        body: &Tensor,
        mode: &mut Mode,
    ) -> Result<(Tensor, Tensor)> {
        let t = objs.dim(1)?;
        let h = self.h;
        let pe_t = self.pe.narrow(0, 0, t)?.reshape((1, t, 1, h))?;
        let o = self.tokens(&self.fc_cast_obj, objs, &pe_t, true, mode)?;
        let bd = self.tokens(&self.fc_cast_body, body, &pe_t, true, mode)?;
        Ok((o, bd))
    }

    /// The tail every sequence of a sample ends in (or, for SFT, holds): its words (or, with
    /// word aggregation, their summary) and the query, `[B,R,h]`.
    fn encode_tail(&self, descr: &Tensor, mode: &mut Mode) -> Result<Tensor> {
        let (b, s, _) = descr.dims3()?;
        let pe_s = self.pe.narrow(0, 0, s)?.unsqueeze(0)?;
        let mut w = self.tokens(&self.fc_cast_words, descr, &pe_s, false, mode)?; // [B,S,h]
        if let Some(wt) = &self.word {
            w = wt
                .reduce(&Tensor::cat(&[&w, &self.q(b)?], 1)?, mode)?
                .unsqueeze(1)?; // [B,1,h]
        }
        Tensor::cat(&[&w, &self.q(b)?], 1)
    }

    /// The stack that attends over the assembled sequences, their layout, and the second
    /// stage of the two-stage models.
    fn stages(&self) -> (&Stack, Assembly, Option<&Stack>) {
        match &self.body {
            Body::Unstructured { transformer } => (transformer, Assembly::Joint, None),
            Body::TemporalFirst { temporal, spatial } => {
                (temporal, Assembly::PerEntity, Some(spatial))
            }
            // As coded: the transpose is discarded, so stage 1 attends over time for each
            // token and is read at the last time step.
            Body::SpatialFirst {
                variant: SftVariant::Coded,
                spatial,
                temporal,
            } => (spatial, Assembly::PerToken, Some(temporal)),
            // As in the paper: attend across tokens within each time step, read the query.
            Body::SpatialFirst {
                variant: SftVariant::Paper,
                spatial,
                temporal,
            } => (spatial, Assembly::PerStep, Some(temporal)),
        }
    }

    /// From the first stack's summaries to the probabilities `[B,1]`.
    fn head(
        &self,
        st: Tensor,
        second: Option<&Stack>,
        b: usize,
        mode: &mut Mode,
    ) -> Result<Tensor> {
        let out = match second {
            Some(stack) => self.stage2(stack, st, b, mode)?,
            None => st,
        };
        sigmoid(&self.fc_out.forward(&out)?)
    }

    /// `objs [B,T,N,39]`, `body [B,T,1,3]`, `descr [B,S,V]` → `prob [B,1]`.
    pub fn forward(
        &self,
        objs: &Tensor,
        body: &Tensor,
        descr: &Tensor,
        mode: &mut Mode,
    ) -> Result<Tensor> {
        let b = objs.dim(0)?;
        let (o, bd) = self.encode_trace(objs, body, mode)?;
        let tail = self.encode_tail(descr, mode)?;
        let (first, how, second) = self.stages();
        let st = first.reduce_over((&o, &bd, &tail), how, mode)?;
        self.head(st, second, b, mode)
    }

    /// The eval-mode forward of pairs that share traces: `objs [U,T,N,39]` and
    /// `body [U,T,1,3]` hold each distinct trace once, pair k's is `which[k]`, its sentence
    /// `descr [k]` (`[B,S,V]`) → `prob [B,1]`, as [`Transformer::forward`] gives it for the
    /// pairs one by one. The trace side (the input encoders, the first attention layer's
    /// projection of the trace's tokens, ≈ a fifth of a UT forward's arithmetic, and, in UT
    /// and TFT, that layer's attention among the trace's own tokens) runs once per trace
    /// instead of once per pair; an evaluation pairs each trace with many descriptions.
    pub fn forward_shared(
        &self,
        objs: &Tensor,
        body: &Tensor,
        which: &[u32],
        descr: &Tensor,
    ) -> Result<Tensor> {
        let mode = &mut Mode::Eval;
        let b = which.len();
        if descr.dim(0)? != b {
            candle_core::bail!("{b} pairs, {} sentences", descr.dim(0)?);
        }
        let (o, bd) = self.encode_trace(objs, body, mode)?;
        let tail = self.encode_tail(descr, mode)?;
        let (first, how, second) = self.stages();
        let x = ops::gathered_sequences(&o, &bd, which, &tail, how)?;
        let st = if ops::shares_trace_work(&o) {
            let proj = |x: &Tensor| first.first_projection(x);
            let (po, pb, pt) = (proj(&o)?, proj(&bd)?, proj(&tail)?);
            // UT's and TFT's sequences start with their trace's rows: the first layer then
            // attends grouped by trace, the trace rows' attention among themselves once.
            let grouped = match ops::trace_prefix(&po, &pb, which, how)? {
                Some(prefix) => first.reduce_grouped(&x, &prefix, &pt)?,
                None => None,
            };
            match grouped {
                Some(st) => st,
                None => {
                    let qkv = ops::gathered_sequences(&po, &pb, which, &pt, how)?;
                    first.reduce_projected(&x, &qkv)?
                }
            }
        } else {
            first.reduce(&x, mode)?
        };
        self.head(st, second, b, mode)
    }
}
