//! `worker train --config run.toml [--set key=value]... [--resume]`.

use crate::train::{train, Observer};
use anyhow::{Context, Result};
use clap::Args;
use groundlab_shared::run::{RunResult, RunSpec};
use indicatif::{ProgressBar, ProgressStyle};
use std::io::{IsTerminal, Write};
use std::path::{Path, PathBuf};

#[derive(Args, Debug)]
pub struct TrainArgs {
    /// The run spec (TOML, the keys of `RunSpec`).
    #[arg(long)]
    pub config: PathBuf,
    /// Override a key, e.g. `--set steps=1000 --set model.hidden=64` (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// Continue from the run directory's last checkpoint.
    #[arg(long)]
    pub resume: bool,
}

/// Parses a TOML value, falling back to a plain string (`--set device=cpu`).
fn parse_value(text: &str) -> toml::Value {
    toml::from_str::<toml::Table>(&format!("v = {text}"))
        .ok()
        .and_then(|mut t| t.remove("v"))
        .unwrap_or_else(|| toml::Value::String(text.to_string()))
}

/// Applies `key.path=value` overrides to a TOML table.
pub fn apply_sets(table: &mut toml::Table, sets: &[String]) -> Result<()> {
    for s in sets {
        let (key, value) = s
            .split_once('=')
            .with_context(|| format!("--set {s}: expected KEY=VALUE"))?;
        let path: Vec<&str> = key.trim().split('.').collect();
        let mut t = &mut *table;
        for part in &path[..path.len() - 1] {
            let entry = t
                .entry(part.to_string())
                .or_insert_with(|| toml::Value::Table(toml::Table::new()));
            t = entry
                .as_table_mut()
                .with_context(|| format!("--set {s}: `{part}` is not a table"))?;
        }
        t.insert(path[path.len() - 1].to_string(), parse_value(value.trim()));
    }
    Ok(())
}

/// Reads a run spec file with overrides; errors name the file and the key path.
pub fn read_spec(path: &Path, sets: &[String]) -> Result<RunSpec> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    let mut table: toml::Table = text
        .parse()
        .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    apply_sets(&mut table, sets)?;
    let spec: RunSpec = serde_path_to_error::deserialize(toml::Value::Table(table))
        .map_err(|e| anyhow::anyhow!("{}: key `{}`: {}", path.display(), e.path(), e.inner()))?;
    spec.validate()
        .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    Ok(spec)
}

struct Bar(ProgressBar);

impl Observer for Bar {
    fn step(&mut self, step: usize, total: usize, loss: f64) -> std::ops::ControlFlow<()> {
        self.0.set_length(total as u64);
        self.0.set_position(step as u64);
        self.0.set_message(format!("loss {loss:.4}"));
        std::ops::ControlFlow::Continue(())
    }
    fn evaluated(&mut self, step: usize, seconds: f64) {
        self.0
            .println(format!("evaluated at step {step} in {seconds:.1} s"));
    }
}

pub fn run(a: TrainArgs, out: &mut impl Write) -> Result<()> {
    let spec = read_spec(&a.config, &a.set)?;
    let bar = ProgressBar::new(spec.steps as u64);
    if std::io::stderr().is_terminal() {
        bar.set_style(
            ProgressStyle::with_template(
                "{bar:40} {pos}/{len} steps [{elapsed_precise}, eta {eta}] {msg}",
            )
            .expect("template"),
        );
    } else {
        bar.set_draw_target(indicatif::ProgressDrawTarget::hidden());
    }
    let result = train(&spec, a.resume, &mut Bar(bar.clone()))?;
    bar.finish_and_clear();
    summary(&result, &spec, out)?;
    Ok(())
}

fn summary(r: &RunResult, spec: &RunSpec, out: &mut impl Write) -> Result<()> {
    writeln!(
        out,
        "run {}: {:?} after {} steps ({} parameters)",
        spec.out_dir.display(),
        r.status,
        r.steps_done,
        r.parameters
    )?;
    if let Some(reason) = &r.reason {
        writeln!(out, "  reason: {reason}")?;
    }
    if let Some(e) = r.final_eval() {
        for s in &e.test_sets {
            let groups: Vec<String> = s
                .by_group
                .iter()
                .map(|(k, v)| format!("{k} {v:.3}"))
                .collect();
            writeln!(out, "  {:<10} {}", s.name, groups.join("  "))?;
        }
    }
    writeln!(
        out,
        "  train {:.1} s, eval {:.1} s; outputs in {}",
        r.train_seconds,
        r.eval_seconds,
        spec.out_dir.display()
    )?;
    Ok(())
}
