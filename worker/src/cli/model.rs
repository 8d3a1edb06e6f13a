//! `worker forward` and `worker models`.

use crate::models::{device, Mode, Model};
use anyhow::{bail, Context, Result};
use candle_core::{Device, Tensor};
use clap::{Args, ValueEnum};
use groundlab_shared::spec::{Arch, ModelConfig, SftVariant};
use std::collections::HashMap;
use std::io::Write;
use std::path::PathBuf;

#[derive(Clone, Copy, Debug, ValueEnum, PartialEq)]
pub enum SftArg {
    Coded,
    Paper,
}

#[derive(Args, Debug)]
pub struct ModelArgs {
    /// One of transformer_ut, transformer_ut_wa, transformer_sft, transformer_sft_wa,
    /// transformer_tft, transformer_tft_wa, lstm_flat, lstm_factored.
    #[arg(long)]
    pub arch: Arch,
    #[arg(long)]
    pub hidden: usize,
    #[arg(long)]
    pub layers: usize,
    #[arg(long, default_value_t = 8)]
    pub heads: usize,
    #[arg(long = "vocab", default_value_t = 54)]
    pub vocab_size: usize,
    #[arg(long, value_enum, default_value_t = SftArg::Coded)]
    pub sft_variant: SftArg,
}

impl ModelArgs {
    pub fn config(&self) -> Result<ModelConfig> {
        let cfg = ModelConfig {
            vocab_size: self.vocab_size,
            sft_variant: if self.sft_variant == SftArg::Paper {
                SftVariant::Paper
            } else {
                SftVariant::Coded
            },
            ..ModelConfig::new(self.arch, self.hidden, self.layers, self.heads)
        };
        cfg.validate()?;
        Ok(cfg)
    }
}

#[derive(Args, Debug)]
pub struct ForwardArgs {
    #[command(flatten)]
    pub model: ModelArgs,
    /// Weights with PyTorch state_dict names (safetensors).
    #[arg(long)]
    pub weights: PathBuf,
    /// `input.objs [B,T,3,39]`, `input.body [B,T,1,3]`, `input.descr [B,8,V]` (safetensors).
    #[arg(long)]
    pub inputs: PathBuf,
    /// Where to write `output.prob [B,1]` (safetensors).
    #[arg(long)]
    pub out: PathBuf,
    #[arg(long, default_value = "cpu")]
    pub device: String,
}

fn input<'a>(
    t: &'a HashMap<String, Tensor>,
    file: &std::path::Path,
    key: &str,
) -> Result<&'a Tensor> {
    t.get(key)
        .with_context(|| format!("{}: no tensor `{key}`", file.display()))
}

pub fn forward(a: ForwardArgs, out: &mut impl Write) -> Result<()> {
    let cfg = a.model.config()?;
    let dev = device(&a.device)?;
    let model = Model::new(&cfg, 0, &dev)?;
    model.load_file(&a.weights)?;
    let inputs = candle_core::safetensors::load(&a.inputs, &dev)
        .map_err(|e| anyhow::anyhow!("{}: {e}", a.inputs.display()))?;
    let objs = input(&inputs, &a.inputs, "input.objs")?;
    let body = input(&inputs, &a.inputs, "input.body")?;
    let descr = input(&inputs, &a.inputs, "input.descr")?;
    let b = objs.dim(0)?;
    let check = |name: &str, t: &Tensor, want: &[usize]| -> Result<()> {
        if t.dims() != want {
            bail!(
                "{}: `{name}` has shape {:?}, expected {want:?}",
                a.inputs.display(),
                t.dims()
            );
        }
        Ok(())
    };
    let steps = objs.dim(1)?;
    check("input.objs", objs, &[b, steps, 3, 39])?;
    check("input.body", body, &[b, steps, 1, 3])?;
    check("input.descr", descr, &[b, 8, cfg.vocab_size])?;
    let prob = model
        .forward(objs, body, descr, &mut Mode::Eval)?
        .to_device(&Device::Cpu)?;
    let mut m = HashMap::new();
    m.insert("output.prob".to_string(), prob);
    let tmp = a.out.with_extension("safetensors.tmp");
    candle_core::safetensors::save(&m, &tmp)
        .with_context(|| format!("cannot write {}", tmp.display()))?;
    std::fs::rename(&tmp, &a.out).with_context(|| format!("cannot write {}", a.out.display()))?;
    writeln!(out, "wrote output.prob [{b}, 1] to {}", a.out.display())?;
    Ok(())
}

#[derive(Args, Debug)]
pub struct ModelsArgs {
    #[arg(long, default_value_t = 256)]
    pub hidden: usize,
    #[arg(long, default_value_t = 4)]
    pub layers: usize,
    #[arg(long, default_value_t = 8)]
    pub heads: usize,
    #[arg(long = "vocab", default_value_t = 54)]
    pub vocab_size: usize,
}

pub fn models(a: ModelsArgs, out: &mut impl Write) -> Result<()> {
    writeln!(
        out,
        "{:<20} {:>12}   (h = {}, L = {}, H = {}, V = {})",
        "architecture", "parameters", a.hidden, a.layers, a.heads, a.vocab_size
    )?;
    for arch in Arch::ALL {
        let cfg = ModelConfig {
            vocab_size: a.vocab_size,
            ..ModelConfig::new(arch, a.hidden, a.layers, a.heads)
        };
        cfg.validate()?;
        let n = Model::new(&cfg, 0, &Device::Cpu)?.parameter_count();
        writeln!(out, "{:<20} {:>12}", arch.name(), n)?;
    }
    Ok(())
}
