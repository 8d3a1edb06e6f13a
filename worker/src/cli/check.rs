//! `worker check`: the device checks, runnable where the workspace is not (a GPU machine
//! with no Rust toolchain gets only this binary and the fixtures: scripts/gpu-check.sh).

use crate::models::{device, parity};
use crate::train::timing;
use anyhow::{Context, Result};
use clap::{Args, Subcommand};
use std::io::Write;
use std::path::PathBuf;

#[derive(Subcommand, Debug)]
pub enum CheckCommand {
    /// Every parity fixture on a device: probabilities, loss and gradients against
    /// PyTorch's (prob and loss within 1e-5, gradients within 1e-4 × max|g|). One JSON
    /// line per fixture; exits 1 if any is off.
    Parity(ParityArgs),
    /// Median time of a training step (forward, BCE, backward, Adam) on a device, on the
    /// benchmarks' random batch. One JSON line.
    StepTime(StepTimeArgs),
    /// What a sweep's compute estimate needs of a run spec on this machine (the
    /// coordinator's `--dry-run` runs it once per model shape and keeps it): the median
    /// training step, the evaluation's cost per pair and the pairs of one evaluation. One
    /// JSON line. Generates the run's dataset into its cache if it is missing.
    Probe(ProbeArgs),
}

#[derive(Args, Debug)]
pub struct ProbeArgs {
    /// The run spec (TOML, as `worker train --config` reads it).
    #[arg(long)]
    pub spec: PathBuf,
    /// M of a pruned sweep's rung evaluation: also count its pairs.
    #[arg(long)]
    pub rung_test_size: Option<usize>,
    #[arg(long, default_value_t = 8)]
    pub steps: usize,
    #[arg(long, default_value_t = 2)]
    pub warmup: usize,
}

#[derive(Args, Debug)]
pub struct ParityArgs {
    /// The folder of `*.safetensors` fixtures (fixtures/parity).
    #[arg(long)]
    pub fixtures: PathBuf,
    #[arg(long, default_value = "cpu")]
    pub device: String,
}

#[derive(Args, Debug)]
pub struct StepTimeArgs {
    #[command(flatten)]
    pub model: crate::cli::model::ModelArgs,
    #[arg(long, default_value_t = 512)]
    pub batch: usize,
    #[arg(long, default_value_t = 20)]
    pub steps: usize,
    #[arg(long, default_value_t = 3)]
    pub warmup: usize,
    #[arg(long, default_value = "cpu")]
    pub device: String,
}

pub fn run(cmd: CheckCommand, out: &mut impl Write) -> Result<()> {
    match cmd {
        CheckCommand::Parity(a) => {
            let dev = device(&a.device)?;
            let mut files: Vec<PathBuf> = std::fs::read_dir(&a.fixtures)
                .with_context(|| format!("cannot read {}", a.fixtures.display()))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| p.extension().is_some_and(|x| x == "safetensors"))
                .collect();
            files.sort();
            anyhow::ensure!(
                !files.is_empty(),
                "{}: no .safetensors fixtures",
                a.fixtures.display()
            );
            let compute = crate::models::compute_of(&dev);
            let mut failed = Vec::new();
            for f in &files {
                let r = parity::compare(f, &dev)?;
                let verdict = r.check();
                writeln!(
                    out,
                    "{}",
                    serde_json::json!({
                        "fixture": r.name, "device": a.device,
                        "compute": compute,
                        "prob_diff": r.prob_diff, "loss_diff": r.loss_diff,
                        "worst_grad_relative": r.worst_grad(), "gradients": r.grads.len(),
                        "ok": verdict.is_ok(), "problems": verdict.as_ref().err(),
                    })
                )?;
                if let Err(e) = verdict {
                    failed.push(e);
                }
            }
            out.flush()?;
            if !failed.is_empty() {
                anyhow::bail!(
                    "{} of {} fixtures off on {}: {}",
                    failed.len(),
                    files.len(),
                    a.device,
                    failed.join(" | ")
                );
            }
        }
        CheckCommand::Probe(a) => {
            let spec = crate::cli::train::read_spec(&a.spec, &[])?;
            spec.validate()?;
            let p = timing::probe(&spec, a.rung_test_size, a.steps, a.warmup)?;
            writeln!(out, "{}", serde_json::to_string(&p)?)?;
        }
        CheckCommand::StepTime(a) => {
            let cfg = a.model.config()?;
            let dev = device(&a.device)?;
            let t = timing::train_steps(&cfg, a.batch, a.steps, a.warmup, &dev)?;
            writeln!(
                out,
                "{}",
                serde_json::json!({
                    "impl": "groundlab-candle", "arch": cfg.arch.name(), "hidden": cfg.hidden,
                    "layers": cfg.layers, "heads": cfg.heads, "batch": a.batch,
                    "mode": "train", "steps": a.steps, "device": a.device,
                    "compute": crate::models::compute_of(&dev),
                    "median_ms": t.median(), "min_ms": t.sorted_ms[0],
                    "max_ms": t.sorted_ms[t.sorted_ms.len() - 1], "params": t.params,
                })
            )?;
        }
    }
    Ok(())
}
