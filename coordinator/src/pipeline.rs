//! Pipelines: a file of `[[stage]]`s, each a grid file run as the sweep
//! `<pipeline>.<stage>`, one after the other. A stage with `select_from` takes, for every
//! architecture, the best configuration of an earlier stage (docs/spec/EXPERIMENTS.md §7.4) in place
//! of its grid's `[arch.*]` table; the rule is named in the file, stored with the choice,
//! and printed in the report. `experiments/paper/pipeline.toml` is the whole paper: the
//! search, then the retraining on 10 seeds on the random and the systematic split, whose
//! runs carry the new-observation test and the hard-negative control.

use crate::grid::{Adjust, Grid, GridError, OverrideDef};
use crate::store::{SelectionRow, Store};
use crate::sweep::{self, AfterSweep, SweepOptions};
use anyhow::{bail, Context, Result};
use groundlab_shared::run::RunResult;
use groundlab_shared::spec::{Arch, TestSet};
use serde::Deserialize;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::str::FromStr;

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct PipelineDef {
    name: String,
    #[serde(default)]
    description: String,
    stage: Vec<StageDef>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct StageDef {
    name: String,
    /// A grid file, relative to the pipeline file.
    grid: PathBuf,
    /// An earlier stage whose best configuration per architecture this stage trains.
    select_from: Option<String>,
    #[serde(default)]
    rule: Rule,
}

/// How the best configuration of an architecture is chosen: the highest mean over seeds of
/// a per-run score on the random split's held-out descriptions (final evaluation).
#[derive(Debug, Deserialize, Clone, Copy, Default, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum Rule {
    /// The mean of the four category F1s (`f1_test_by_type.csv`'s last row) [INFER].
    #[default]
    MeanCategoryF1,
    /// The mean F1 over descriptions, NaN ignored (`f1_test.csv`'s `f1_mean`).
    F1Mean,
}

impl Rule {
    pub fn describe(self) -> &'static str {
        match self {
            Rule::MeanCategoryF1 => "highest mean over seeds of the mean of the four category F1s on the random split's held-out descriptions (final evaluation); ties go to the first in grid order",
            Rule::F1Mean => "highest mean over seeds of f1_mean (mean F1 over held-out descriptions, NaN ignored) on the random split (final evaluation); ties go to the first in grid order",
        }
    }
    fn name(self) -> &'static str {
        match self {
            Rule::MeanCategoryF1 => "mean_category_f1",
            Rule::F1Mean => "f1_mean",
        }
    }
}

pub fn is_pipeline(path: &Path) -> bool {
    std::fs::read_to_string(path)
        .ok()
        .and_then(|t| t.parse::<toml::Table>().ok())
        .is_some_and(|t| t.contains_key("stage"))
}

fn load(path: &Path) -> Result<PipelineDef, GridError> {
    let (file, text) = crate::grid::read(path)?;
    let def: PipelineDef = serde_path_to_error::deserialize(toml::Deserializer::new(&text))
        .map_err(|e| {
            let key = e.path().to_string();
            let inner = e.into_inner();
            let line = inner
                .span()
                .map(|s| text[..s.start].matches('\n').count() + 1);
            GridError {
                file: file.clone(),
                line,
                key: (key != ".").then_some(key),
                message: inner.message().to_string(),
            }
        })?;
    let bad = |i: usize, key: &str, message: String| GridError {
        file: file.clone(),
        line: None,
        key: Some(format!("stage[{i}].{key}")),
        message,
    };
    if def.stage.is_empty() {
        return Err(GridError {
            file,
            line: None,
            key: Some("stage".into()),
            message: "a pipeline needs at least one [[stage]]".into(),
        });
    }
    let mut seen: Vec<&str> = Vec::new();
    for (i, s) in def.stage.iter().enumerate() {
        if s.name.is_empty()
            || !s
                .name
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-')
        {
            return Err(bad(
                i,
                "name",
                format!("`{}`: a stage name is A–Z a–z 0–9 _ -", s.name),
            ));
        }
        if seen.contains(&s.name.as_str()) {
            return Err(bad(i, "name", format!("`{}` used twice", s.name)));
        }
        if let Some(src) = &s.select_from {
            if !seen.contains(&src.as_str()) {
                return Err(bad(
                    i,
                    "select_from",
                    format!("`{src}` is not an earlier stage"),
                ));
            }
        }
        seen.push(&s.name);
    }
    Ok(def)
}

/// The best configuration per architecture of sweep `source`.
async fn select(
    store: &Store,
    source: &str,
    rule: Rule,
) -> Result<BTreeMap<Arch, (OverrideDef, f64, usize)>> {
    let rows = store.configured_results(source).await?;
    if rows.is_empty() {
        bail!("stage {source} has no jobs");
    }
    // (arch, config) in grid order → scores.
    /// (arch, (hidden, layers, heads, lr bits))
    type Config = (String, (i64, i64, i64, u64));
    let mut order: Vec<Config> = Vec::new();
    let mut scores: BTreeMap<Config, Vec<f64>> = BTreeMap::new();
    let mut missing = 0;
    for r in &rows {
        let key = (
            r.arch.clone(),
            (r.hidden, r.layers, r.heads, r.lr.to_bits()),
        );
        let (status, result) = (r.status, r.result.clone());
        let score = match (status.has_result(), result) {
            (true, Some(text)) => {
                let res: RunResult = serde_json::from_str(&text).context("a stored result")?;
                let set = res.final_eval().and_then(|e| {
                    e.test_sets
                        .iter()
                        .find(|t| t.name == TestSet::Random.name())
                        .cloned()
                });
                match (rule, set) {
                    (_, None) => 0.0, // failed before any evaluation: scores as nothing learnt
                    (Rule::MeanCategoryF1, Some(t)) => {
                        t.by_group.values().sum::<f64>() / t.by_group.len().max(1) as f64
                    }
                    (Rule::F1Mean, Some(t)) => t.f1_mean.unwrap_or(0.0),
                }
            }
            _ => {
                missing += 1;
                continue;
            }
        };
        if !scores.contains_key(&key) {
            order.push(key.clone());
        }
        scores.entry(key).or_default().push(score);
    }
    if missing > 0 {
        bail!("stage {source}: {missing} of {} jobs have no result yet; the selection waits for all of them", rows.len());
    }
    let mut best: BTreeMap<Arch, (OverrideDef, f64, usize)> = BTreeMap::new();
    for key in &order {
        let xs = &scores[key];
        let mean = xs.iter().sum::<f64>() / xs.len() as f64;
        let arch = Arch::from_str(&key.0).map_err(anyhow::Error::msg)?;
        let (h, l, hd, lr) = key.1;
        let o = OverrideDef {
            hidden: Some(h as usize),
            layers: Some(l as usize),
            heads: Some(hd as usize),
            lr: Some(f64::from_bits(lr)),
        };
        if best.get(&arch).is_none_or(|b| mean > b.1) {
            best.insert(arch, (o, mean, xs.len()));
        }
    }
    Ok(best)
}

async fn record_selection(
    store: &Store,
    sweep: &str,
    source: &str,
    rule: Rule,
    sel: &BTreeMap<Arch, (OverrideDef, f64, usize)>,
) -> Result<()> {
    let rows: Vec<SelectionRow> = sel
        .iter()
        .map(|(arch, (o, score, n))| SelectionRow {
            sweep: sweep.to_string(),
            arch: arch.name().to_string(),
            hidden: o.hidden.unwrap_or(0) as i64,
            layers: o.layers.unwrap_or(0) as i64,
            heads: o.heads.unwrap_or(0) as i64,
            lr: o.lr.unwrap_or(0.0),
            score: *score,
            n: *n as i64,
            rule: rule.name().to_string(),
            source: source.to_string(),
        })
        .collect();
    Ok(store.record_selections(sweep, &rows).await?)
}

/// Runs a pipeline file's stages as sweeps, in order; `after` sees each stage that finishes.
pub async fn run(a: &SweepOptions, file: &Path, after: &mut impl AfterSweep) -> Result<()> {
    let place = &a.place;
    if !a.sets.is_empty() {
        anyhow::bail!(
            "{}: KEY=VALUE settings apply to a grid file; a pipeline's stages are grid files of their own (set them there)",
            file.display()
        );
    }
    let def = load(file)?;
    let base = file.parent().unwrap_or(Path::new("."));
    let stage_name = |s: &StageDef| format!("{}.{}", def.name, s.name);
    if a.dry_run {
        println!(
            "pipeline {}: {} stages{}",
            def.name,
            def.stage.len(),
            if def.description.is_empty() {
                String::new()
            } else {
                format!(" ({})", def.description)
            }
        );
        let mut total = 0;
        let mut grids = Vec::new();
        for s in &def.stage {
            let adjust = Adjust {
                name: Some(stage_name(s)),
                ..Default::default()
            };
            let grid = Grid::load_adjusted(&base.join(&s.grid), place, &adjust)?;
            total += grid.jobs.len();
            let sel = match &s.select_from {
                Some(src) => format!(
                    "; configuration per architecture selected from stage {src}: {}",
                    s.rule.describe()
                ),
                None => String::new(),
            };
            println!(
                "stage {} ({}): {} jobs{sel}",
                s.name,
                s.grid.display(),
                grid.jobs.len()
            );
            grids.push(grid);
        }
        println!("total: {total} jobs in {} stages", def.stage.len());
        let refs: Vec<&Grid> = grids.iter().collect();
        for l in sweep::estimate_grids(a, &refs).await? {
            println!("{l}");
        }
        if def.stage.iter().any(|s| s.select_from.is_some()) {
            println!("(a stage that retrains a selection is estimated at its own grid's conditions: the selected ones are known only when the stage before it ends)");
        }
        return Ok(());
    }
    if a.slurm.no_wait {
        anyhow::bail!(
            "{}: --no-wait: a pipeline's later stages are chosen from the earlier stages' results; run it without --no-wait (on a login node, under tmux or screen)",
            file.display()
        );
    }
    let (store, worker_bin) = sweep::open_for_sweep(a).await?;
    let r = stages(a, &def, base, &store, &worker_bin, after).await;
    sweep::closing(store, r).await?.into_result()
}

/// Runs the stages in order; how their jobs ended, all stages together.
async fn stages(
    a: &SweepOptions,
    def: &PipelineDef,
    base: &Path,
    store: &Store,
    worker_bin: &Path,
    after: &mut impl AfterSweep,
) -> Result<sweep::Outcome> {
    let place = &a.place;
    let stage_name = |s: &StageDef| format!("{}.{}", def.name, s.name);
    let mut outcome = sweep::Outcome::default();
    for s in &def.stage {
        let name = stage_name(s);
        let mut adjust = Adjust {
            name: Some(name.clone()),
            ..Default::default()
        };
        if let Some(src) = &s.select_from {
            let source = format!("{}.{src}", def.name);
            let sel = select(store, &source, s.rule).await?;
            eprintln!(
                "stage {}: configurations selected from {source} ({})",
                s.name,
                s.rule.describe()
            );
            for (arch, (o, score, n)) in &sel {
                eprintln!(
                    "  {:<20} h {} L {} H {} lr {:e}: score {score:.4} (n = {n})",
                    arch.name(),
                    o.hidden.unwrap_or(0),
                    o.layers.unwrap_or(0),
                    o.heads.unwrap_or(0),
                    o.lr.unwrap_or(0.0)
                );
            }
            adjust.overrides = sel.iter().map(|(a, (o, _, _))| (*a, *o)).collect();
            let grid = Grid::load_adjusted(&base.join(&s.grid), place, &adjust)?;
            store.register(&grid).await?;
            record_selection(store, &name, &source, s.rule, &sel).await?;
            outcome.add(sweep::execute(a, store, &grid, worker_bin, after).await?);
        } else {
            let grid = Grid::load_adjusted(&base.join(&s.grid), place, &adjust)?;
            outcome.add(sweep::execute(a, store, &grid, worker_bin, after).await?);
        }
    }
    Ok(outcome)
}

/// A configuration a pipeline chose for a stage, as the report shows it.
pub struct Selection {
    pub sweep: String,
    pub arch: String,
    pub config: String,
    pub score: f64,
    pub n: i64,
    pub rule: String,
    pub source: String,
}

/// The selections recorded for a sweep (or all), for the report.
pub async fn selections(store: &Store, sweep: Option<&str>) -> Result<Vec<Selection>> {
    Ok(store
        .selections(sweep)
        .await?
        .into_iter()
        .map(|r| Selection {
            config: format!("h {} L {} H {} lr {:e}", r.hidden, r.layers, r.heads, r.lr),
            rule: match r.rule.as_str() {
                "f1_mean" => Rule::F1Mean.describe(),
                _ => Rule::MeanCategoryF1.describe(),
            }
            .to_string(),
            sweep: r.sweep,
            arch: r.arch,
            score: r.score,
            n: r.n,
            source: r.source,
        })
        .collect())
}
