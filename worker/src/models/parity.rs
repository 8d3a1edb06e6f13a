//! Parity with the PyTorch twin on any device: a fixture (`fixtures/parity/*.safetensors`,
//! format in its README) holds a model's weights, a batch, and PyTorch's eval-mode
//! probabilities, loss and every parameter's gradient. [`compare`] loads the weights on a
//! device, runs the same forward and backward there and measures each difference; the
//! tolerances are [`PROB_TOL`], [`LOSS_TOL`] and [`GRAD_TOL`] × max|g|.
//!
//! The tests run it on the CPU on both paths of the ops; `worker check parity` runs it on a
//! CUDA device (scripts/gpu-check.sh), where only the composite path exists.

use super::{bce_loss, Mode, Model};
use anyhow::{Context, Result};
use candle_core::{Device, Tensor};
use groundlab_shared::spec::{Arch, ModelConfig, SftVariant};
use std::collections::HashMap;
use std::path::Path;

/// Largest allowed |Δ probability|.
pub const PROB_TOL: f32 = 1e-5;
/// Largest allowed |Δ loss|.
pub const LOSS_TOL: f32 = 1e-5;
/// Largest allowed |Δ gradient|, relative to the gradient's largest |g|.
pub const GRAD_TOL: f32 = 1e-4;

/// One fixture's differences.
#[derive(Clone, Debug)]
pub struct Report {
    pub name: String,
    pub prob_diff: f32,
    pub loss_diff: f32,
    /// Per parameter: (key, max |Δg|, max |g| of PyTorch's gradient, max |g| of ours).
    pub grads: Vec<(String, f32, f32, f32)>,
    /// Parameters with a PyTorch gradient that got none here.
    pub missing: Vec<String>,
    /// Parameters of ours that the fixture has no gradient for.
    pub unmatched: Vec<String>,
    /// How many gradients the fixture holds.
    pub expected: usize,
}

impl Report {
    /// The largest gradient difference relative to its scale.
    pub fn worst_grad(&self) -> f32 {
        self.grads
            .iter()
            .map(|(_, d, s, _)| if *s > 0.0 { d / s } else { *d })
            .fold(0.0, f32::max)
    }

    /// `Ok` when every difference is within tolerance and every parameter got a nonzero
    /// gradient; otherwise what is off, by key.
    pub fn check(&self) -> std::result::Result<(), String> {
        let mut bad = Vec::new();
        if self.prob_diff.is_nan() || self.prob_diff > PROB_TOL {
            bad.push(format!("prob differs by {}", self.prob_diff));
        }
        if self.loss_diff.is_nan() || self.loss_diff > LOSS_TOL {
            bad.push(format!("loss differs by {}", self.loss_diff));
        }
        for (key, diff, scale, ours) in &self.grads {
            if diff.is_nan() || *diff > GRAD_TOL * scale {
                bad.push(format!("grad {key} off by {diff} (max |g| {scale})"));
            }
            if *ours <= 0.0 {
                bad.push(format!("zero gradient for {key}"));
            }
        }
        for key in &self.missing {
            bad.push(format!("no gradient for {key}"));
        }
        for key in &self.unmatched {
            bad.push(format!("the fixture has no gradient for {key}"));
        }
        if self.grads.len() + self.missing.len() != self.expected {
            bad.push(format!(
                "{} of the fixture's {} gradients checked",
                self.grads.len(),
                self.expected
            ));
        }
        if bad.is_empty() {
            Ok(())
        } else {
            Err(format!("{}: {}", self.name, bad.join("; ")))
        }
    }
}

/// The model configuration a fixture's metadata names, and its tensors (on the CPU).
pub fn load_fixture(path: &Path) -> Result<(ModelConfig, HashMap<String, Tensor>)> {
    let bytes = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes)
        .with_context(|| format!("{}: not a safetensors file", path.display()))?;
    let meta = meta.metadata().clone().unwrap_or_default();
    let get = |k: &str| -> Result<&String> {
        meta.get(k)
            .with_context(|| format!("{}: no metadata `{k}`", path.display()))
    };
    let arch: Arch = get("arch")?
        .parse()
        .map_err(|e| anyhow::anyhow!("{}: arch: {e}", path.display()))?;
    let num = |k: &str| -> Result<usize> {
        get(k)?
            .parse()
            .with_context(|| format!("{}: metadata `{k}` is not a number", path.display()))
    };
    let mut cfg = ModelConfig::new(arch, num("hidden")?, num("layers")?, num("heads")?);
    cfg.vocab_size = num("voc_size")?;
    cfg.sft_variant = if get("sft_variant").map(String::as_str).unwrap_or("") == "paper" {
        SftVariant::Paper
    } else {
        SftVariant::Coded
    };
    let tensors = candle_core::safetensors::load(path, &Device::Cpu)
        .with_context(|| format!("cannot load {}", path.display()))?;
    Ok((cfg, tensors))
}

fn max_abs(t: &Tensor) -> Result<f32> {
    Ok(t.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?)
}

/// Runs fixture `path` on `dev` (the ops' current backend: see `ops::with_backend`) and
/// measures its differences from PyTorch's numbers.
pub fn compare(path: &Path, dev: &Device) -> Result<Report> {
    let name = path
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    let (cfg, t) = load_fixture(path)?;
    compare_tensors(&name, &cfg, &t, dev)
}

/// [`compare`] of a fixture already loaded (`name` labels the report).
pub fn compare_tensors(
    name: &str,
    cfg: &ModelConfig,
    t: &HashMap<String, Tensor>,
    dev: &Device,
) -> Result<Report> {
    let name = name.to_string();
    let model = Model::new(cfg, 0, dev)?;
    model
        .load_tensors(t)
        .with_context(|| format!("{name}: the fixture's weights"))?;
    let on = |k: &str| -> Result<Tensor> {
        Ok(t.get(k)
            .with_context(|| format!("{name}: no tensor `{k}`"))?
            .to_device(dev)?)
    };
    let prob = model.forward(
        &on("input.objs")?,
        &on("input.body")?,
        &on("input.descr")?,
        &mut Mode::Eval,
    )?;
    let cpu = |x: &Tensor| x.to_device(&Device::Cpu);
    let prob_diff = max_abs(&(cpu(&prob)? - &t["output.prob"])?)?;
    let loss = bce_loss(&prob, &on("input.label")?)?;
    let loss_diff = (cpu(&loss)?.to_scalar::<f32>()? - t["output.loss"].to_scalar::<f32>()?).abs();
    let grads = super::backward(&loss)?;
    let mut report = Report {
        name: name.clone(),
        prob_diff,
        loss_diff,
        grads: Vec::new(),
        missing: Vec::new(),
        unmatched: Vec::new(),
        expected: t.keys().filter(|k| k.starts_with("grad.")).count(),
    };
    for (key, var) in super::params::named(&model.varmap) {
        let Some(want) = t.get(&format!("grad.{key}")) else {
            report.unmatched.push(key);
            continue;
        };
        match grads.get(var.as_tensor()) {
            Some(got) => {
                let got = cpu(got)?;
                let diff = max_abs(&(&got - want)?)?;
                report
                    .grads
                    .push((key, diff, max_abs(want)?, max_abs(&got)?));
            }
            None => report.missing.push(key),
        }
    }
    Ok(report)
}
