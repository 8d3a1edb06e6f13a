//! The `worker` command line: tools for users and for checking the port.

pub mod check;
pub mod data;
pub mod model;
pub mod serve;
pub mod shard;
pub mod train;

use crate::episode::bot::{self, BotConfig, Episode};
use crate::episode::replay;
use crate::grammar::descriptions;
use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand, ValueEnum};
use groundlab_shared::spec::{Scenario, TraceLayout};
use serde_json::json;
use std::io::{BufRead, BufReader, BufWriter, Write};
use std::path::PathBuf;

#[derive(Parser, Debug)]
#[command(
    name = "worker",
    version,
    about = "groundlab worker: the Temporal Playground, its language and its models"
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Subcommand, Debug)]
pub enum Command {
    /// Print the description set D (2,672 sentences), sorted.
    Descriptions {
        #[arg(long, value_enum, default_value_t = Format::Tsv)]
        format: Format,
    },
    /// Replay golden-trace episodes (JSONL) with their recorded draws; one JSON line each.
    Replay {
        /// Input file, or `-` for standard input.
        #[arg(default_value = "-")]
        file: String,
    },
    /// Play one scripted-bot episode and show it.
    Episode {
        #[arg(long)]
        seed: u64,
        #[arg(long, value_enum, default_value_t = ScenarioArg::Random)]
        scenario: ScenarioArg,
        /// Print the whole episode as JSON instead of a summary.
        #[arg(long)]
        json: bool,
        /// Also draw the episode as an SVG picture.
        #[arg(long)]
        svg: Option<PathBuf>,
        /// Record observations after steps 1..=T instead of the reset plus T − 1 steps.
        #[arg(long)]
        steps_only: bool,
    },
    /// Run a model's eval-mode forward on inputs from a safetensors file.
    Forward(crate::cli::model::ForwardArgs),
    /// List each architecture with its parameter count.
    Models(crate::cli::model::ModelsArgs),
    /// Train one model (one run of a sweep).
    Train(crate::cli::train::TrainArgs),
    /// Serve a coordinator's jobs over iceoryx2 (started by `coordinator sweep`).
    Serve(crate::cli::serve::ServeArgs),
    /// Run one Slurm array task's share of a submission's trials (started by the batch
    /// scripts of `coordinator sweep --backend slurm`).
    RunShard(crate::cli::shard::RunShardArgs),
    /// Device checks: parity with PyTorch and step times on a device (scripts/gpu-check.sh).
    Check {
        #[command(subcommand)]
        command: crate::cli::check::CheckCommand,
    },
    /// Generate or inspect datasets.
    Dataset {
        #[command(subcommand)]
        command: crate::cli::data::DatasetCommand,
    },
}

#[derive(Clone, Copy, Debug, ValueEnum, PartialEq)]
pub enum Format {
    Tsv,
    Json,
}

#[derive(Clone, Copy, Debug, ValueEnum, PartialEq)]
pub enum ScenarioArg {
    Grasp,
    Grow,
    Shake,
    Random,
}

impl ScenarioArg {
    fn scenario(self) -> Option<Scenario> {
        match self {
            ScenarioArg::Grasp => Some(Scenario::Grasp),
            ScenarioArg::Grow => Some(Scenario::Grow),
            ScenarioArg::Shake => Some(Scenario::Shake),
            ScenarioArg::Random => None,
        }
    }
}

pub fn run(cli: Cli) -> Result<()> {
    let stdout = std::io::stdout();
    let mut out = BufWriter::new(stdout.lock());
    match cli.command {
        Command::Descriptions { format } => {
            let d = descriptions();
            match format {
                Format::Tsv => {
                    for desc in d.all() {
                        writeln!(out, "{}\t{}", desc.category, desc.text)?;
                    }
                }
                Format::Json => {
                    let list: Vec<_> = d
                        .all()
                        .iter()
                        .enumerate()
                        .map(|(id, x)| json!({"id": id, "category": x.category.name(), "text": x.text}))
                        .collect();
                    serde_json::to_writer_pretty(&mut out, &list)?;
                    writeln!(out)?;
                }
            }
        }
        Command::Replay { file } => {
            let input: Box<dyn BufRead> = if file == "-" {
                Box::new(BufReader::new(std::io::stdin()))
            } else {
                let f =
                    std::fs::File::open(&file).with_context(|| format!("cannot open {file}"))?;
                Box::new(BufReader::new(f))
            };
            let name = if file == "-" {
                "<stdin>".to_string()
            } else {
                file.clone()
            };
            let n = replay::replay_all(input, |ep| {
                serde_json::to_writer(&mut out, &ep)?;
                writeln!(out)
            })
            .map_err(|e| anyhow::anyhow!("{name}: {e}"))?;
            tracing::info!(episodes = n, "replayed");
        }
        Command::Dataset { command } => crate::cli::data::run(command, &mut out)?,
        Command::Check { command } => crate::cli::check::run(command, &mut out)?,
        Command::Forward(args) => crate::cli::model::forward(args, &mut out)?,
        Command::Train(args) => crate::cli::train::run(args, &mut out)?,
        Command::Serve(args) => crate::cli::serve::run(args)?,
        Command::RunShard(args) => crate::cli::shard::run(args)?,
        Command::Models(args) => crate::cli::model::models(args, &mut out)?,
        Command::Episode {
            seed,
            scenario,
            json,
            svg,
            steps_only,
        } => {
            let layout = if steps_only {
                TraceLayout::StepsOnly
            } else {
                TraceLayout::ResetPlusSteps
            };
            let cfg = BotConfig {
                length: bot::T,
                layout,
            };
            let e = bot::play(seed, 0, scenario.scenario(), &cfg);
            if json {
                serde_json::to_writer_pretty(&mut out, &episode_json(&e, seed))?;
                writeln!(out)?;
            } else {
                write_summary(&mut out, &e, seed)?;
            }
            if let Some(path) = svg {
                let title = format!(
                    "seed {seed}: {} ({})",
                    e.scenario.name(),
                    if e.present { "present" } else { "past" }
                );
                groundlab_shared::atomic::write_atomic(
                    &path,
                    crate::episode::svg::render(&e, &title).as_bytes(),
                )?;
            }
        }
    }
    out.flush()?;
    Ok(())
}

fn episode_json(e: &Episode, seed: u64) -> serde_json::Value {
    let d = descriptions();
    let objects: Vec<_> = e
        .objects
        .iter()
        .map(|o| json!({"type": o.kind.name(), "color": o.colour.name(), "rgb": o.rgb, "x": o.pos[0], "y": o.pos[1], "size": o.size, "direction": o.direction}))
        .collect();
    let offset = (e.layout == TraceLayout::StepsOnly) as usize;
    let frames: Vec<_> = e
        .recorded()
        .iter()
        .enumerate()
        .map(|(k, f)| {
            json!({
                "t": k + offset,
                "agent": f.agent,
                "gripper": f.gripper,
                "objects": f.objects.iter().map(|o| json!({"x": o.pos[0], "y": o.pos[1], "size": o.size, "grasped": o.grasped, "grow": o.grow, "shake": o.shake})).collect::<Vec<_>>(),
            })
        })
        .collect();
    json!({
        "seed": seed,
        "scenario": e.scenario.name(),
        "tense": if e.present { "present" } else { "past" },
        "target": e.target,
        "layout": e.layout,
        "initial": {"objects": objects},
        "actions": e.actions,
        "frames": frames,
        "true_D": d.texts(&e.labels).collect::<Vec<_>>(),
    })
}

fn write_summary(out: &mut impl Write, e: &Episode, seed: u64) -> Result<()> {
    let d = descriptions();
    writeln!(
        out,
        "episode seed {seed}: scenario {} ({}), target object {}",
        e.scenario.name(),
        if e.present { "present" } else { "past" },
        e.target
    )?;
    for (i, o) in e.objects.iter().enumerate() {
        writeln!(
            out,
            "  object {i}: {} {} at ({:+.3}, {:+.3}), size {:.4}",
            o.colour, o.kind, o.pos[0], o.pos[1], o.size
        )?;
    }
    writeln!(
        out,
        "   t   action                 agent            grip  held  grow  shake"
    )?;
    let offset = (e.layout == TraceLayout::StepsOnly) as usize;
    for (k, f) in e.recorded().iter().enumerate() {
        let t = k + offset;
        let act = if t == 0 {
            "(reset)".to_string()
        } else {
            let a = e.actions[t - 1];
            format!("({:+.2}, {:+.2}, {:+.0})", a[0], a[1], a[2])
        };
        let who = |p: fn(&bot::ObjFrame) -> bool| -> String {
            let v: Vec<String> = f
                .objects
                .iter()
                .enumerate()
                .filter(|(_, o)| p(o))
                .map(|(i, _)| i.to_string())
                .collect();
            if v.is_empty() {
                "-".into()
            } else {
                v.join(",")
            }
        };
        writeln!(
            out,
            "  {t:2}   {act:21}  ({:+.3}, {:+.3})  {:+.0}    {:4}  {:4}  {:5}",
            f.agent[0],
            f.agent[1],
            f.gripper,
            who(|o| o.grasped),
            who(|o| o.grow),
            who(|o| o.shake)
        )?;
    }
    let labels: Vec<&str> = d.texts(&e.labels).collect();
    writeln!(out, "{} true descriptions at the last step:", labels.len())?;
    for l in labels {
        writeln!(out, "  {l}")?;
    }
    if e.recorded().is_empty() {
        bail!("empty episode");
    }
    Ok(())
}
