//! `worker dataset generate` and `worker dataset info`.

use crate::data::{generate, store, Dataset, Progress};
use crate::grammar::descriptions;
use anyhow::{Context, Result};
use clap::{Args, Subcommand, ValueEnum};
use groundlab_shared::spec::{DataConfig, DescrCategory, SplitSpec, SystematicPreset, TraceLayout};
use indicatif::{ProgressBar, ProgressStyle};
use std::io::{IsTerminal, Write};
use std::path::{Path, PathBuf};
use std::time::Instant;

#[derive(Subcommand, Debug)]
pub enum DatasetCommand {
    /// Generate a dataset into `<out>/<config hash>/` (reused if it is already there).
    Generate(GenerateArgs),
    /// Describe a dataset directory.
    Info { dir: PathBuf },
}

#[derive(Clone, Copy, Debug, ValueEnum, PartialEq)]
pub enum SplitKind {
    Random,
    Systematic,
}

#[derive(Clone, Copy, Debug, ValueEnum, PartialEq)]
pub enum PresetArg {
    Code,
    Paper,
}

#[derive(Args, Debug)]
pub struct GenerateArgs {
    /// The dataset cache directory.
    #[arg(long)]
    pub out: PathBuf,
    /// A data config (TOML, the keys of `DataConfig`); flags override it.
    #[arg(long)]
    pub config: Option<PathBuf>,
    #[arg(long)]
    pub seed: Option<u64>,
    #[arg(long)]
    pub min_positives: Option<usize>,
    #[arg(long, value_enum)]
    pub split: Option<SplitKind>,
    /// Systematic-split preset.
    #[arg(long, value_enum)]
    pub preset: Option<PresetArg>,
    /// Random-split seed.
    #[arg(long)]
    pub split_seed: Option<u64>,
    #[arg(long)]
    pub obs_test_traces: Option<usize>,
    #[arg(long)]
    pub max_episodes: Option<usize>,
    #[arg(long)]
    pub episode_length: Option<usize>,
    /// Record observations after steps 1..=T (see `TraceLayout`).
    #[arg(long)]
    pub steps_only: bool,
    /// Worker threads (default: all cores).
    #[arg(long)]
    pub threads: Option<usize>,
}

/// Reads a data config file (TOML); the error names the file and the key.
pub fn read_config(path: &Path) -> Result<DataConfig> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    let de = toml::Deserializer::new(&text);
    let cfg: DataConfig = serde_path_to_error::deserialize(de).map_err(|e| {
        anyhow::anyhow!(
            "{}: key `{}`: {}",
            path.display(),
            e.path(),
            e.inner().message()
        )
    })?;
    cfg.validate()
        .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    Ok(cfg)
}

impl GenerateArgs {
    pub fn config(&self) -> Result<DataConfig> {
        let mut cfg = match &self.config {
            Some(p) => read_config(p)?,
            None => DataConfig::default(),
        };
        if let Some(v) = self.seed {
            cfg.seed = v;
        }
        if let Some(v) = self.min_positives {
            cfg.min_positives = v;
        }
        if let Some(v) = self.obs_test_traces {
            cfg.obs_test_traces = v;
        }
        if let Some(v) = self.max_episodes {
            cfg.max_episodes = v;
        }
        if let Some(v) = self.episode_length {
            cfg.episode_length = v;
        }
        if self.steps_only {
            cfg.layout = TraceLayout::StepsOnly;
        }
        let preset = match self.preset {
            Some(PresetArg::Paper) => SystematicPreset::Paper,
            Some(PresetArg::Code) => SystematicPreset::Code,
            None => match cfg.split {
                SplitSpec::Systematic { preset } => preset,
                _ => SystematicPreset::Code,
            },
        };
        match self.split {
            Some(SplitKind::Systematic) => cfg.split = SplitSpec::Systematic { preset },
            Some(SplitKind::Random) => {
                cfg.split = SplitSpec::Random {
                    seed: self
                        .split_seed
                        .unwrap_or(groundlab_shared::spec::DEFAULT_SPLIT_SEED),
                }
            }
            None => {
                if let (SplitSpec::Random { seed }, Some(s)) = (&mut cfg.split, self.split_seed) {
                    *seed = s;
                }
                if let (SplitSpec::Systematic { preset: p }, Some(_)) =
                    (&mut cfg.split, self.preset)
                {
                    *p = preset;
                }
            }
        }
        cfg.validate()?;
        Ok(cfg)
    }
}

pub fn run(cmd: DatasetCommand, out: &mut impl Write) -> Result<()> {
    match cmd {
        DatasetCommand::Generate(args) => {
            let cfg = args.config()?;
            let hash = store::config_hash(&cfg);
            let dir = args.out.join(&hash);
            if dir.join(store::MANIFEST).exists() {
                Dataset::load(&dir)?;
                writeln!(out, "{}", dir.display())?;
                tracing::info!(dir = %dir.display(), "dataset already generated; reused");
                return Ok(());
            }
            let t0 = Instant::now();
            let bar = progress_bar();
            let mut report = |p: Progress| match p {
                Progress::Coverage {
                    episodes,
                    kept,
                    uncovered,
                } => {
                    bar.set_message(format!(
                        "{episodes} episodes, {kept} kept, {uncovered} descriptions uncovered"
                    ));
                    bar.tick();
                    if bar.is_hidden() {
                        tracing::info!(episodes, kept, uncovered, "coverage");
                    }
                }
                Progress::ObsTest { done, total } => {
                    bar.set_message(format!("new-observation test set {done}/{total}"))
                }
                Progress::HardNegatives { .. } => bar.set_message("hard negatives done"),
            };
            let g = generate(&cfg, args.threads, &mut report)?;
            bar.finish_and_clear();
            let gen_s = t0.elapsed().as_secs_f64();
            let dir = store::save(&args.out, &cfg, &g)?;
            tracing::info!(
                episodes = g.episodes_run,
                traces = g.traces.n,
                seconds = format!("{gen_s:.2}"),
                total_seconds = format!("{:.2}", t0.elapsed().as_secs_f64()),
                "dataset generated"
            );
            eprintln!(
                "generated {} traces from {} episodes in {:.1} s (written in {:.1} s total)",
                g.traces.n,
                g.episodes_run,
                gen_s,
                t0.elapsed().as_secs_f64()
            );
            writeln!(out, "{}", dir.display())?;
        }
        DatasetCommand::Info { dir } => {
            let t0 = Instant::now();
            let ds = Dataset::load(&dir)?;
            let load_s = t0.elapsed().as_secs_f64();
            info(&ds, load_s, out)?;
        }
    }
    Ok(())
}

fn progress_bar() -> ProgressBar {
    let bar = ProgressBar::new_spinner();
    if !std::io::stderr().is_terminal() {
        bar.set_draw_target(indicatif::ProgressDrawTarget::hidden());
    }
    bar.set_style(
        ProgressStyle::with_template("{spinner} [{elapsed_precise}] {msg}").expect("template"),
    );
    bar
}

fn info(ds: &Dataset, load_s: f64, out: &mut impl Write) -> Result<()> {
    let m = &ds.manifest;
    let d = descriptions();
    writeln!(
        out,
        "dataset {} (format {}, generator {})",
        ds.dir.display(),
        m.format_version,
        m.generator_version
    )?;
    writeln!(out, "config: {}", serde_json::to_string(&m.config)?)?;
    writeln!(
        out,
        "traces: {} kept of {} episodes; T = {}; new-observation test traces: {}",
        m.traces, m.episodes_run, m.episode_length, m.obs_test_traces
    )?;
    writeln!(out, "vocabulary size V = {}", m.vocab_size)?;
    let used: Vec<u16> = {
        let mut v = ds.split.train.clone();
        v.extend(ds.split.test_union());
        v.sort_unstable();
        v
    };
    writeln!(
        out,
        "{:<16} {:>6} {:>8} {:>8} {:>8}",
        "category", "descr", "min pos", "median", "max pos"
    )?;
    for c in DescrCategory::ALL {
        let mut n: Vec<usize> = used
            .iter()
            .filter(|&&i| d.get(i).category == c)
            .map(|&i| ds.positives[i as usize].len())
            .collect();
        n.sort_unstable();
        if n.is_empty() {
            continue;
        }
        writeln!(
            out,
            "{:<16} {:>6} {:>8} {:>8} {:>8}",
            c.name(),
            n.len(),
            n[0],
            n[n.len() / 2],
            n[n.len() - 1]
        )?;
    }
    writeln!(out, "split: train {}", ds.split.train.len())?;
    for t in &ds.split.tests {
        writeln!(out, "  test {:<8} {}", t.name, t.ids.len())?;
    }
    writeln!(
        out,
        "hard negatives stored for {} test descriptions",
        ds.hard_negatives.len()
    )?;
    writeln!(out, "bytes on disk: {}", ds.bytes_on_disk())?;
    writeln!(out, "load and verify: {load_s:.2} s")?;
    Ok(())
}
