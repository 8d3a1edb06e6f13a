//! Grid files: what a sweep varies and what it fixes (schema: `experiments/README.md`).
//!
//! Parsed in passes. (1) The TOML text into raw structs that reject unknown keys; (2)
//! validation of every value, each error naming the file, the key path and the line; (3) a
//! deterministic expansion into jobs: the paper's order (lr × seed slot × architecture ×
//! condition × split, docs/spec/EXPERIMENTS.md §7.1), per-architecture overrides applied last (§7.2),
//! each job identified by [`groundlab_shared::job::identify`].

use crate::adaptive::{Design, Family};
use crate::prune::{Method, Metric, PruneConfig, PrunedJob, Within};
use crate::sequential::Spending;
use groundlab_shared::job::identify;
use groundlab_shared::run::RunSpec;
use groundlab_shared::spec::{Arch, SplitSpec, SystematicPreset};
use serde::Deserialize;
use std::collections::{BTreeMap, HashSet};
use std::path::{Path, PathBuf};
use std::str::FromStr;
use toml::Spanned;

/// A grid file error: the file, the line (when known), the key path and what is wrong.
#[derive(Debug, thiserror::Error)]
#[error("{file}{}: {}{message}", line.map(|l| format!(":{l}")).unwrap_or_default(), key.as_ref().map(|k| format!("key `{k}`: ")).unwrap_or_default())]
pub struct GridError {
    pub file: String,
    pub line: Option<usize>,
    pub key: Option<String>,
    pub message: String,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct GridDef {
    name: Spanned<String>,
    #[serde(default)]
    description: String,
    grid: AxesDef,
    /// Per-architecture overrides of the condition and the learning rate.
    #[serde(default)]
    arch: BTreeMap<Spanned<String>, OverrideDef>,
    /// Run-spec keys every job shares.
    #[serde(default)]
    fixed: toml::Table,
    /// Raises the limit on the number of jobs ([`MAX_JOBS`]).
    #[serde(default)]
    max_jobs: Option<Spanned<u64>>,
    /// Early stopping at rungs ([`crate::prune`]).
    #[serde(default)]
    prune: Option<PruneDef>,
    /// Seeds in rounds until the comparisons are decided ([`crate::adaptive`]).
    #[serde(default)]
    seeds: Option<SeedsDef>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct SeedsDef {
    adaptive: Spanned<AdaptiveDef>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct AdaptiveDef {
    min: Spanned<i64>,
    max: Spanned<i64>,
    #[serde(default)]
    step: Option<Spanned<i64>>,
    #[serde(default)]
    until: Option<Spanned<String>>,
    #[serde(default)]
    comparisons: Option<Spanned<String>>,
    #[serde(default)]
    spending: Option<Spanned<String>>,
    #[serde(default)]
    alpha: Option<Spanned<f64>>,
    #[serde(default)]
    futility: Option<Spanned<f64>>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct PruneDef {
    method: Spanned<String>,
    rungs: Spanned<Vec<Spanned<i64>>>,
    #[serde(default)]
    keep: Option<Spanned<f64>>,
    #[serde(default)]
    metric: Option<Spanned<String>>,
    #[serde(default)]
    test_size: Option<Spanned<i64>>,
    #[serde(default)]
    within: Option<Spanned<Vec<Spanned<String>>>>,
    #[serde(default)]
    evidence: Option<Spanned<f64>>,
}

/// The rung evaluation's M unless `[prune] test_size` says otherwise (each job's own
/// `eval.test_size` caps it).
pub const RUNG_TEST_SIZE: usize = 1000;

/// The most jobs a grid may expand to unless it says `max_jobs = N`: a grid is counted
/// before it is expanded, so a typo (`seeds = 1000000000`) is refused at once instead of
/// filling the memory. A million jobs is ~2,300 times the paper's first stage.
pub const MAX_JOBS: u64 = 1_000_000;

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct AxesDef {
    archs: Spanned<Vec<Spanned<String>>>,
    lrs: Spanned<Vec<Spanned<f64>>>,
    /// How many seed slots (each job's seed comes from its id); with `[seeds] adaptive`,
    /// its `max`.
    #[serde(default)]
    seeds: Option<Spanned<u32>>,
    #[serde(default = "default_splits")]
    splits: Spanned<Vec<Spanned<SplitDef>>>,
    conditions: Spanned<Vec<Spanned<ConditionDef>>>,
}

fn default_splits() -> Spanned<Vec<Spanned<SplitDef>>> {
    Spanned::new(
        0..0,
        vec![Spanned::new(0..0, SplitDef::Name("random".into()))],
    )
}

#[derive(Debug, Deserialize, Clone)]
#[serde(untagged)]
enum SplitDef {
    Name(String),
    Full(SplitSpec),
}

#[derive(Debug, Deserialize, Clone, Copy)]
#[serde(deny_unknown_fields)]
struct ConditionDef {
    hidden: usize,
    layers: usize,
    #[serde(default)]
    heads: Option<usize>,
}

/// A per-architecture override of the condition and the learning rate (a grid's `[arch.*]`
/// tables, or a pipeline's selection).
#[derive(Debug, Deserialize, Clone, Copy, Default, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct OverrideDef {
    pub hidden: Option<usize>,
    pub layers: Option<usize>,
    pub heads: Option<usize>,
    pub lr: Option<f64>,
}

/// What a pipeline changes in a stage's grid.
#[derive(Clone, Debug, Default)]
pub struct Adjust {
    /// Replaces the grid's name (a pipeline names its stages `<pipeline>.<stage>`).
    pub name: Option<String>,
    /// Replace the grid's `[arch.*]` overrides for these architectures.
    pub overrides: BTreeMap<Arch, OverrideDef>,
    /// `key.path=value` settings from the command line ([`apply_overrides`]).
    pub sets: Vec<String>,
}

/// One job of a sweep.
#[derive(Clone, Debug, PartialEq)]
pub struct Job {
    pub id: String,
    pub seed_slot: u32,
    /// Index of the grid's condition this job came from.
    pub condition: usize,
    /// `random`, `systematic` (or the split's full form).
    pub split: String,
    /// Fully resolved: seed, out_dir and data_cache filled in.
    pub spec: RunSpec,
}

/// A parsed, validated and expanded grid.
#[derive(Clone, Debug)]
pub struct Grid {
    pub name: String,
    pub description: String,
    pub path: PathBuf,
    pub text: String,
    pub jobs: Vec<Job>,
    /// Expansion points that gave an already listed job (counted, not run twice).
    pub duplicates: usize,
    /// The `[prune]` table, validated.
    pub prune: Option<PruneConfig>,
    /// `[seeds] adaptive`, validated: the jobs are its `max` seed slots, run in rounds.
    pub adaptive: Option<Design>,
}

/// Where the grid places files.
#[derive(Clone, Debug)]
pub struct Placement {
    pub runs_dir: PathBuf,
    pub data_cache: PathBuf,
}

/// Keys the grid sets itself; `fixed` may not.
const RESERVED: [&str; 8] = [
    "lr",
    "seed",
    "out_dir",
    "data_cache",
    "model.arch",
    "model.hidden",
    "model.layers",
    "model.heads",
];

/// A grid's text with `key.path=value` overrides applied (Hydra style: `fixed.steps=500`,
/// `grid.seeds=5`, `grid.archs=["lstm_flat"]`; a value that is not TOML is a string), and
/// the overrides listed in a closing comment so that the text stored with the sweep says
/// how it was run. The result is checked as any grid file is, so a misspelt key is an
/// error naming it.
pub fn apply_overrides(file: &str, text: &str, overrides: &[String]) -> Result<String, GridError> {
    let bad = |o: &str, message: String| GridError {
        file: file.to_string(),
        line: None,
        key: None,
        message: format!("override `{o}`: {message}"),
    };
    if overrides.is_empty() {
        return Ok(text.to_string());
    }
    // A file that is not TOML is left to the grid's own parser, which names the line.
    let Ok(mut doc) = text.parse::<toml_edit::DocumentMut>() else {
        return Ok(text.to_string());
    };
    for o in overrides {
        let (k, v) = o
            .split_once('=')
            .ok_or_else(|| bad(o, "expected KEY=VALUE, e.g. fixed.steps=500".into()))?;
        let v = v.trim();
        let value = v
            .parse::<toml_edit::Value>()
            .unwrap_or_else(|_| toml_edit::Value::from(v));
        let parts: Vec<&str> = k.trim().split('.').collect();
        if parts.iter().any(|p| p.is_empty()) {
            return Err(bad(o, format!("`{k}` is not a key path")));
        }
        let (last, path) = parts.split_last().expect("one part at least");
        let mut item = doc.as_item_mut();
        for p in path {
            let t = item
                .as_table_like_mut()
                .ok_or_else(|| bad(o, format!("`{p}` is inside a value, not a table")))?;
            if t.get(p).is_none() {
                let mut new = toml_edit::Table::new();
                new.set_implicit(true);
                t.insert(p, toml_edit::Item::Table(new));
            }
            item = t.get_mut(p).expect("just inserted");
        }
        let t = item
            .as_table_like_mut()
            .ok_or_else(|| bad(o, format!("`{}` is not a table", path.join("."))))?;
        t.insert(last, toml_edit::value(value));
    }
    let mut out = doc.to_string();
    out.push_str(&format!(
        "\n# run with overrides: {}\n",
        overrides.join(" ")
    ));
    Ok(out)
}

/// A grid or pipeline file's name and text.
pub fn read(path: &Path) -> Result<(String, String), GridError> {
    let file = path.display().to_string();
    match std::fs::read_to_string(path) {
        Ok(text) => Ok((file, text)),
        Err(e) => Err(GridError {
            file,
            line: None,
            key: None,
            message: format!("cannot read: {e}"),
        }),
    }
}

/// A key path as the user wrote it: serde's path through `toml::Spanned` values carries a
/// private field name (`grid.seeds.$__serde_spanned_private_value`) that is not theirs.
fn user_key_path(path: &str) -> String {
    path.replace(".$__serde_spanned_private_value", "")
        .replace("$__serde_spanned_private_value.", "")
        .replace("$__serde_spanned_private_value", "")
}

pub fn line_of(text: &str, offset: usize) -> usize {
    text[..offset.min(text.len())].matches('\n').count() + 1
}

/// The line of a dotted key path in the document, if it is there.
fn line_of_key(text: &str, path: &str) -> Option<usize> {
    let doc = toml_edit::ImDocument::parse(text.to_string()).ok()?;
    let mut item = doc.as_item();
    let mut span = None;
    for part in path.split('.') {
        if part.parse::<usize>().is_ok() {
            break; // an array element: the array's line is close enough
        }
        let table = item.as_table_like()?;
        let (key, next) = table.get_key_value(part)?;
        span = key.span().or_else(|| next.span());
        item = next;
    }
    span.map(|s| line_of(text, s.start))
}

impl Grid {
    /// How many of its jobs ask for a CUDA device (`RunSpec::wants_cuda`).
    pub fn cuda_jobs(&self) -> usize {
        self.jobs.iter().filter(|j| j.spec.wants_cuda()).count()
    }

    /// Reads, validates and expands a grid file.
    pub fn load(path: &Path, place: &Placement) -> Result<Grid, GridError> {
        Grid::load_adjusted(path, place, &Adjust::default())
    }

    /// [`Grid::load`] with a pipeline's adjustments.
    pub fn load_adjusted(
        path: &Path,
        place: &Placement,
        adjust: &Adjust,
    ) -> Result<Grid, GridError> {
        let file = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|e| GridError {
            file: file.clone(),
            line: None,
            key: None,
            message: format!("cannot read: {e}"),
        })?;
        Grid::parse_adjusted(&file, &text, path, place, adjust)
    }

    #[cfg(test)]
    pub fn parse(
        file: &str,
        text: &str,
        path: &Path,
        place: &Placement,
    ) -> Result<Grid, GridError> {
        Grid::parse_adjusted(file, text, path, place, &Adjust::default())
    }

    pub fn parse_adjusted(
        file: &str,
        text: &str,
        path: &Path,
        place: &Placement,
        adjust: &Adjust,
    ) -> Result<Grid, GridError> {
        let text = &apply_overrides(file, text, &adjust.sets)?;
        let err = |line: Option<usize>, key: &str, message: String| GridError {
            file: file.to_string(),
            line,
            key: (!key.is_empty()).then(|| key.to_string()),
            message,
        };
        let at = |span: std::ops::Range<usize>| (span.end > 0).then(|| line_of(text, span.start));

        // Pass 1: structure, unknown keys, types.
        let def: GridDef = serde_path_to_error::deserialize(toml::Deserializer::new(text))
            .map_err(|e| {
                let key = user_key_path(&e.path().to_string());
                let inner = e.into_inner();
                let line = inner.span().map(|s| line_of(text, s.start));
                err(
                    line,
                    if key == "." { "" } else { &key },
                    inner.message().to_string(),
                )
            })?;

        // Pass 2: values.
        let name = def.name.get_ref();
        if name.is_empty()
            || name.len() > 64
            || !name
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-' || c == '.')
            || name.starts_with('.')
        {
            return Err(err(
                at(def.name.span()),
                "name",
                format!(
                    "`{name}`: a sweep name is 1–64 of A–Z a–z 0–9 _ - . (not starting with .)"
                ),
            ));
        }
        let g = &def.grid;
        let empty =
            |span, key: &str| err(at(span), key, "must list at least one value".to_string());
        if g.archs.get_ref().is_empty() {
            return Err(empty(g.archs.span(), "grid.archs"));
        }
        let mut archs = Vec::new();
        for (i, a) in g.archs.get_ref().iter().enumerate() {
            let arch = Arch::from_str(a.get_ref())
                .map_err(|m| err(at(a.span()), &format!("grid.archs[{i}]"), m))?;
            if archs.contains(&arch) {
                return Err(err(
                    at(a.span()),
                    &format!("grid.archs[{i}]"),
                    format!("`{}` listed twice", a.get_ref()),
                ));
            }
            archs.push(arch);
        }
        if g.lrs.get_ref().is_empty() {
            return Err(empty(g.lrs.span(), "grid.lrs"));
        }
        for (i, lr) in g.lrs.get_ref().iter().enumerate() {
            let v = *lr.get_ref();
            if !(v.is_finite() && v > 0.0) {
                return Err(err(
                    at(lr.span()),
                    &format!("grid.lrs[{i}]"),
                    format!("{v}: a learning rate must be a positive number"),
                ));
            }
        }
        let adaptive = def
            .seeds
            .as_ref()
            .map(|s| {
                adaptive_design(s.adaptive.get_ref(), &|span, key: &str, m| {
                    err(at(span), key, m)
                })
            })
            .transpose()?;
        let seed_slots = match (&g.seeds, &adaptive) {
            (Some(s), None) if *s.get_ref() == 0 => {
                return Err(err(
                    at(s.span()),
                    "grid.seeds",
                    "0: at least one seed slot".into(),
                ))
            }
            (Some(s), None) => *s.get_ref(),
            (None, Some(d)) => d.max,
            (Some(s), Some(_)) => {
                return Err(err(
                    at(s.span()),
                    "grid.seeds",
                    "set here and by [seeds] adaptive (whose max is the number of seed slots): keep one".into(),
                ))
            }
            (None, None) => {
                return Err(err(
                    line_of_key(text, "grid"),
                    "grid.seeds",
                    "missing: the number of seed slots (or a [seeds] adaptive = { min, max } table)".into(),
                ))
            }
        };
        if let (Some(_), Some(sd)) = (&def.prune, &def.seeds) {
            return Err(err(
                at(sd.adaptive.span()),
                "seeds.adaptive",
                "with [prune]: pruning stops configurations early in a search, adaptive seeds retrain chosen ones; a grid has one or the other".into(),
            ));
        }
        if let (Some(sd), true) = (&def.seeds, g.splits.get_ref().len() > 1) {
            return Err(err(
                at(sd.adaptive.span()),
                "seeds.adaptive",
                format!("with {} splits: adaptive seeds compare configurations on one split; give each split its own grid (as experiments/paper/pipeline.toml does)", g.splits.get_ref().len()),
            ));
        }
        if g.splits.get_ref().is_empty() {
            return Err(empty(g.splits.span(), "grid.splits"));
        }
        let mut splits = Vec::new();
        for (i, s) in g.splits.get_ref().iter().enumerate() {
            let (label, spec) = match s.get_ref() {
                SplitDef::Name(n) if n == "random" => ("random".to_string(), SplitSpec::default()),
                SplitDef::Name(n) if n == "systematic" => (
                    "systematic".to_string(),
                    SplitSpec::Systematic { preset: SystematicPreset::default() },
                ),
                SplitDef::Name(n) => {
                    return Err(err(at(s.span()), &format!("grid.splits[{i}]"), format!("unknown split `{n}` (expected random, systematic, or a table like {{ kind = \"random\", seed = 7 }})")))
                }
                SplitDef::Full(spec @ SplitSpec::Random { .. }) => ("random".to_string(), *spec),
                SplitDef::Full(spec @ SplitSpec::Systematic { .. }) => ("systematic".to_string(), *spec),
            };
            splits.push((label, spec));
        }
        if g.conditions.get_ref().is_empty() {
            return Err(empty(g.conditions.span(), "grid.conditions"));
        }
        let mut overrides = BTreeMap::new();
        for (k, o) in &def.arch {
            let arch = Arch::from_str(k.get_ref())
                .map_err(|m| err(at(k.span()), &format!("arch.{}", k.get_ref()), m))?;
            if !archs.contains(&arch) {
                return Err(err(
                    at(k.span()),
                    &format!("arch.{}", k.get_ref()),
                    "overrides an architecture that grid.archs does not list".into(),
                ));
            }
            if let Some(lr) = o.lr {
                if !(lr.is_finite() && lr > 0.0) {
                    return Err(err(
                        at(k.span()),
                        &format!("arch.{}.lr", k.get_ref()),
                        format!("{lr}: a learning rate must be a positive number"),
                    ));
                }
            }
            overrides.insert(arch, *o);
        }
        for (arch, o) in &adjust.overrides {
            if archs.contains(arch) {
                overrides.insert(*arch, *o);
            }
        }
        let name = adjust.name.as_ref().unwrap_or(name);
        for key in RESERVED {
            let mut t = Some(&def.fixed);
            let parts: Vec<&str> = key.split('.').collect();
            for p in &parts[..parts.len() - 1] {
                t = t.and_then(|t| t.get(*p)).and_then(|v| v.as_table());
            }
            if t.is_some_and(|t| t.contains_key(parts[parts.len() - 1])) {
                let k = format!("fixed.{key}");
                return Err(err(line_of_key(text, &k), &k, "is set by the grid (its axes, overrides, or the job id); remove it from [fixed]".into()));
            }
        }
        if def
            .fixed
            .get("data")
            .and_then(|d| d.as_table())
            .is_some_and(|d| d.contains_key("split"))
        {
            let k = "fixed.data.split";
            return Err(err(
                line_of_key(text, k),
                k,
                "the split is an axis: set grid.splits instead".into(),
            ));
        }

        let prune = def
            .prune
            .as_ref()
            .map(|p| prune_config(p, &|span, key: &str, m| err(at(span), key, m)))
            .transpose()?;

        // The size, counted before anything is expanded.
        let sizes = [
            ("grid.lrs", g.lrs.get_ref().len() as u64),
            ("grid.seeds", u64::from(seed_slots)),
            ("grid.archs", archs.len() as u64),
            ("grid.conditions", g.conditions.get_ref().len() as u64),
            ("grid.splits", splits.len() as u64),
        ];
        let count = sizes.iter().fold(1u64, |n, (_, k)| n.saturating_mul(*k));
        let limit = def
            .max_jobs
            .as_ref()
            .map(|m| *m.get_ref())
            .unwrap_or(MAX_JOBS);
        if count > limit {
            let axes: Vec<String> = sizes.iter().map(|(k, n)| format!("{k} {n}")).collect();
            return Err(err(
                None,
                "",
                format!(
                    "the grid expands to {count} jobs ({}), over the limit of {limit}{}",
                    axes.join(" × "),
                    if def.max_jobs.is_some() {
                        " it sets (max_jobs)".to_string()
                    } else {
                        format!("; a grid meant to be this large says so with a top-level `max_jobs = {count}`")
                    }
                ),
            ));
        }

        // Pass 3: expansion, in the reference's order.
        let mut jobs = Vec::new();
        let mut seen = HashSet::new();
        let mut duplicates = 0;
        for lr in g.lrs.get_ref() {
            for slot in 0..seed_slots {
                for &arch in &archs {
                    for (ci, c) in g.conditions.get_ref().iter().enumerate() {
                        for (split_label, split) in &splits {
                            let c0 = *c.get_ref();
                            let o = overrides.get(&arch).copied().unwrap_or_default();
                            let mut t = def.fixed.clone();
                            let model = t
                                .entry("model")
                                .or_insert_with(|| toml::Value::Table(Default::default()));
                            let Some(model) = model.as_table_mut() else {
                                return Err(err(
                                    line_of_key(text, "fixed.model"),
                                    "fixed.model",
                                    "must be a table".into(),
                                ));
                            };
                            let heads = o.heads.or(c0.heads).unwrap_or(8);
                            model.insert("arch".into(), arch.name().into());
                            model.insert(
                                "hidden".into(),
                                (o.hidden.unwrap_or(c0.hidden) as i64).into(),
                            );
                            model.insert(
                                "layers".into(),
                                (o.layers.unwrap_or(c0.layers) as i64).into(),
                            );
                            model.insert("heads".into(), (heads as i64).into());
                            t.insert("lr".into(), o.lr.unwrap_or(*lr.get_ref()).into());
                            let data = t
                                .entry("data")
                                .or_insert_with(|| toml::Value::Table(Default::default()));
                            let Some(data) = data.as_table_mut() else {
                                return Err(err(
                                    line_of_key(text, "fixed.data"),
                                    "fixed.data",
                                    "must be a table".into(),
                                ));
                            };
                            data.insert(
                                "split".into(),
                                toml::Value::try_from(split).expect("a split serializes"),
                            );
                            let mut spec: RunSpec = serde_path_to_error::deserialize(
                                toml::Value::Table(t),
                            )
                            .map_err(|e| {
                                let k = format!("fixed.{}", e.path());
                                err(
                                    line_of_key(text, &k).or_else(|| line_of_key(text, "fixed")),
                                    &k,
                                    e.into_inner().to_string(),
                                )
                            })?;
                            spec.validate().map_err(|e| {
                                // The key the user wrote: under [fixed] if it is there, else
                                // the condition that set it.
                                let fixed = ["", "data.", "model.", "eval."]
                                    .iter()
                                    .map(|p| format!("fixed.{p}{}", e.key))
                                    .find(|k| line_of_key(text, k).is_some());
                                let (k, line, of) = match fixed {
                                    Some(k) => {
                                        let line = line_of_key(text, &k);
                                        (k, line, String::new())
                                    }
                                    None => (
                                        format!(
                                            "grid.conditions[{ci}].{}",
                                            e.key.trim_start_matches("model.")
                                        ),
                                        line_of_key(text, "grid.conditions"),
                                        format!(" ({arch})"),
                                    ),
                                };
                                err(line, &k, format!("{}{of}: {}", e.value, e.reason))
                            })?;
                            let ident = identify(&spec, slot);
                            if !seen.insert(ident.id.clone()) {
                                duplicates += 1;
                                continue;
                            }
                            spec.seed = ident.seed;
                            spec.out_dir = place.runs_dir.join(name).join(&ident.id);
                            spec.data_cache = place.data_cache.clone();
                            jobs.push(Job {
                                id: ident.id,
                                seed_slot: slot,
                                condition: ci,
                                split: split_label.clone(),
                                spec,
                            });
                        }
                    }
                }
            }
        }
        if let (Some(p), Some(pd)) = (&prune, &def.prune) {
            let last = *p.rungs.last().expect("validated: one rung at least");
            if let Some(j) = jobs.iter().find(|j| j.spec.steps <= last) {
                return Err(err(
                    at(pd.rungs.span()),
                    "prune.rungs",
                    format!(
                        "{last}: every rung must come before a job's last step, and {} trains {} steps",
                        j.spec.model.arch, j.spec.steps
                    ),
                ));
            }
            if let (Some(e), true) = (&pd.evidence, seed_slots < 2) {
                return Err(err(
                    at(e.span()),
                    "prune.evidence",
                    format!("with {seed_slots} seed per configuration: the evidence is a Welch test of a configuration's seeds, which needs at least 2"),
                ));
            }
        }
        Ok(Grid {
            name: name.clone(),
            description: def.description,
            path: path.to_path_buf(),
            text: text.to_string(),
            jobs,
            duplicates,
            prune,
            adaptive,
        })
    }

    /// The same grid with only the jobs `keep` keeps (a round of adaptive seeds).
    pub fn with_jobs(&self, keep: impl Fn(&Job) -> bool) -> Grid {
        Grid {
            jobs: self.jobs.iter().filter(|j| keep(j)).cloned().collect(),
            ..self.clone()
        }
    }

    /// A sweep's grid as the store keeps it (its file name and text, overrides applied),
    /// for the commands that have no grid file (`status`, `sync`). Where files go does not
    /// change a job's id. A pipeline stage's selected configurations are not in its text:
    /// such a grid lists the stage's own conditions.
    pub fn from_stored(sweep: &str, file: &str, text: &str) -> Result<Grid, GridError> {
        let place = Placement {
            runs_dir: PathBuf::new(),
            data_cache: PathBuf::new(),
        };
        let adjust = Adjust {
            name: Some(sweep.to_string()),
            ..Default::default()
        };
        Grid::parse_adjusted(file, text, Path::new(file), &place, &adjust)
    }

    /// The jobs as the pruner groups them: the seeds of a configuration share its key (the
    /// spec without its seed and run directory), configurations that share the `within`
    /// keys a group.
    pub fn pruned_jobs(&self) -> Vec<PrunedJob> {
        let within = self
            .prune
            .as_ref()
            .map(|p| p.within.clone())
            .unwrap_or_default();
        self.jobs
            .iter()
            .map(|j| {
                let mut key = j.spec.clone();
                key.seed = 0;
                key.out_dir = PathBuf::new();
                let m = &j.spec.model;
                let group: Vec<String> = within
                    .iter()
                    .map(|w| match w {
                        Within::Arch => m.arch.name().to_string(),
                        Within::Split => j.split.clone(),
                    })
                    .collect();
                PrunedJob {
                    id: j.id.clone(),
                    config_key: serde_json::to_string(&key).expect("a spec serializes"),
                    config_label: config_label(j),
                    group_key: group.join(" "),
                    chance_loss: crate::prune::chance_loss(j.spec.positive_ratio),
                }
            })
            .collect()
    }
}

/// A configuration as people read it: `transformer_ut h64 L1 k4 lr1e-3 random` (the
/// pruner numbers labels that two configurations would share).
pub fn config_label(j: &Job) -> String {
    let m = &j.spec.model;
    format!(
        "{} h{} L{} k{} lr{:e} {}",
        m.arch.name(),
        m.hidden,
        m.layers,
        m.heads,
        j.spec.lr,
        j.split
    )
}

/// A `[prune]` table checked: `err(span, key, message)` makes the error.
fn prune_config(
    p: &PruneDef,
    err: &dyn Fn(std::ops::Range<usize>, &str, String) -> GridError,
) -> Result<PruneConfig, GridError> {
    let method = match p.method.get_ref().as_str() {
        "asha" => Method::Asha,
        "median" => Method::Median,
        m => {
            return Err(err(
                p.method.span(),
                "prune.method",
                format!("`{m}`: expected asha or median"),
            ))
        }
    };
    let rungs = p.rungs.get_ref();
    if rungs.is_empty() {
        return Err(err(
            p.rungs.span(),
            "prune.rungs",
            "must list at least one step".into(),
        ));
    }
    let mut steps = Vec::new();
    for (i, r) in rungs.iter().enumerate() {
        let v = *r.get_ref();
        if v < 1 || steps.last().is_some_and(|&l| v as usize <= l) {
            return Err(err(
                r.span(),
                &format!("prune.rungs[{i}]"),
                format!("{v}: rungs are steps ≥ 1 in increasing order"),
            ));
        }
        steps.push(v as usize);
    }
    let keep = match (&p.keep, method) {
        (Some(k), Method::Median) => {
            return Err(err(
                k.span(),
                "prune.keep",
                "the median rule keeps what reaches the median; keep is ASHA's".into(),
            ))
        }
        (Some(k), Method::Asha) => {
            let v = *k.get_ref();
            if !(v > 0.0 && v < 1.0) {
                return Err(err(
                    k.span(),
                    "prune.keep",
                    format!("{v}: the fraction promoted at each rung, in (0, 1)"),
                ));
            }
            v
        }
        (None, _) => 1.0 / 3.0,
    };
    let metric = match &p.metric {
        Some(m) => Metric::parse(m.get_ref()).map_err(|e| err(m.span(), "prune.metric", e))?,
        None => Metric::MeanCategoryF1,
    };
    let test_size = match &p.test_size {
        Some(t) if *t.get_ref() < 1 => {
            return Err(err(
                t.span(),
                "prune.test_size",
                format!("{}: must be ≥ 1", t.get_ref()),
            ))
        }
        Some(t) => *t.get_ref() as usize,
        None => RUNG_TEST_SIZE,
    };
    let within = match &p.within {
        None => vec![Within::Arch, Within::Split],
        Some(w) => {
            let mut v = Vec::new();
            for (i, k) in w.get_ref().iter().enumerate() {
                let x = match k.get_ref().as_str() {
                    "arch" => Within::Arch,
                    "split" => Within::Split,
                    o => {
                        return Err(err(
                            k.span(),
                            &format!("prune.within[{i}]"),
                            format!("`{o}`: expected arch or split"),
                        ))
                    }
                };
                if v.contains(&x) {
                    return Err(err(
                        k.span(),
                        &format!("prune.within[{i}]"),
                        format!("`{}` listed twice", k.get_ref()),
                    ));
                }
                v.push(x);
            }
            v
        }
    };
    let evidence = match &p.evidence {
        Some(e) if !(*e.get_ref() > 0.0 && *e.get_ref() < 1.0) => {
            return Err(err(
                e.span(),
                "prune.evidence",
                format!(
                    "{}: the level at which a configuration must test worse than the lowest promoted one to stop, in (0, 1)",
                    e.get_ref()
                ),
            ))
        }
        Some(e) => Some(*e.get_ref()),
        None => None,
    };
    Ok(PruneConfig {
        method,
        rungs: steps,
        keep,
        metric,
        test_size,
        within,
        evidence,
    })
}

/// The most seeds an adaptive design may reach per configuration.
const MAX_ADAPTIVE_SEEDS: i64 = 1000;

fn adaptive_design(
    a: &AdaptiveDef,
    err: &dyn Fn(std::ops::Range<usize>, &str, String) -> GridError,
) -> Result<Design, GridError> {
    let min = *a.min.get_ref();
    if !(2..=MAX_ADAPTIVE_SEEDS).contains(&min) {
        return Err(err(
            a.min.span(),
            "seeds.adaptive.min",
            format!(
                "{min}: at least 2 (a t-test needs two runs a side), at most {MAX_ADAPTIVE_SEEDS}"
            ),
        ));
    }
    let max = *a.max.get_ref();
    if !(min..=MAX_ADAPTIVE_SEEDS).contains(&max) {
        return Err(err(
            a.max.span(),
            "seeds.adaptive.max",
            format!("{max}: from min ({min}) to {MAX_ADAPTIVE_SEEDS}"),
        ));
    }
    let step = match &a.step {
        Some(s) if !(1..=MAX_ADAPTIVE_SEEDS).contains(s.get_ref()) => {
            return Err(err(
                s.span(),
                "seeds.adaptive.step",
                format!("{}: seeds added per round, at least 1", s.get_ref()),
            ))
        }
        Some(s) => *s.get_ref(),
        None => 1,
    };
    if let Some(u) = &a.until {
        if u.get_ref() != "decisive" {
            return Err(err(
                u.span(),
                "seeds.adaptive.until",
                format!(
                    "`{}`: expected decisive (seeds are added while a comparison is undecided)",
                    u.get_ref()
                ),
            ));
        }
    }
    let family = match a.comparisons.as_ref().map(|c| (c.get_ref().as_str(), c.span())) {
        None | Some(("paper", _)) => Family::Paper,
        Some(("all", _)) => Family::All,
        Some((o, span)) => {
            return Err(err(
                span,
                "seeds.adaptive.comparisons",
                format!("`{o}`: expected paper (the paper's comparisons) or all (every pair of configurations)"),
            ))
        }
    };
    let spending = match a
        .spending
        .as_ref()
        .map(|c| (c.get_ref().as_str(), c.span()))
    {
        None | Some(("pocock", _)) => Spending::Pocock,
        Some(("obrien_fleming", _)) => Spending::OBrienFleming,
        Some((o, span)) => {
            return Err(err(
                span,
                "seeds.adaptive.spending",
                format!("`{o}`: expected pocock or obrien_fleming"),
            ))
        }
    };
    let alpha = match &a.alpha {
        Some(x) if !(*x.get_ref() > 0.0 && *x.get_ref() < 1.0) => {
            return Err(err(
                x.span(),
                "seeds.adaptive.alpha",
                format!("{}: must lie strictly between 0 and 1", x.get_ref()),
            ))
        }
        Some(x) => *x.get_ref(),
        None => 0.05,
    };
    let futility = match &a.futility {
        Some(x) if !(*x.get_ref() > 0.0 && *x.get_ref() < 1.0) => {
            return Err(err(
                x.span(),
                "seeds.adaptive.futility",
                format!(
                    "{}: a conditional power, strictly between 0 and 1 (e.g. 0.1: drop a comparison once its chance of being decided by max falls under 10 %)",
                    x.get_ref()
                ),
            ))
        }
        Some(x) => Some(*x.get_ref()),
        None => None,
    };
    Ok(Design {
        min: min as u32,
        max: max as u32,
        step: step as u32,
        family,
        spending,
        alpha,
        futility,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    const GOOD: &str = r#"name = "t"
[grid]
archs = ["lstm_flat", "transformer_ut"]
lrs = [1e-4, 1e-5]
seeds = 2
conditions = [
    { hidden = 16, layers = 1, heads = 2 },
    { hidden = 32, layers = 2, heads = 4 },
]

[arch.transformer_ut]
lr = 3e-4

[fixed]
steps = 10
[fixed.eval]
test_size = 20
"#;

    fn place() -> Placement {
        Placement {
            runs_dir: "runs".into(),
            data_cache: "data".into(),
        }
    }
    fn parse(text: &str) -> Result<Grid, GridError> {
        Grid::parse("g.toml", text, Path::new("g.toml"), &place())
    }

    #[test]
    fn expansion_follows_the_reference_order_and_applies_overrides() {
        let g = parse(GOOD).unwrap();
        assert_eq!(
            g.jobs.len(),
            2 * 2 * 2 * 2 - 4,
            "UT's lr override merges its two lr points"
        );
        assert_eq!(g.duplicates, 4);
        let first: Vec<(String, usize, f64, u32)> = g
            .jobs
            .iter()
            .take(4)
            .map(|j| {
                (
                    j.spec.model.arch.name().to_string(),
                    j.spec.model.hidden,
                    j.spec.lr,
                    j.seed_slot,
                )
            })
            .collect();
        assert_eq!(
            first,
            vec![
                ("lstm_flat".into(), 16, 1e-4, 0),
                ("lstm_flat".into(), 32, 1e-4, 0),
                ("transformer_ut".into(), 16, 3e-4, 0),
                ("transformer_ut".into(), 32, 3e-4, 0),
            ]
        );
        let j = &g.jobs[0];
        assert_eq!(j.spec.steps, 10);
        assert_eq!(j.spec.eval.test_size, 20);
        assert_eq!(j.spec.out_dir, Path::new("runs/t").join(&j.id));
        assert_eq!(j.spec.seed, identify(&j.spec, 0).seed);
        // Deterministic: the same text gives the same ids.
        let again = parse(GOOD).unwrap();
        assert_eq!(g.jobs, again.jobs);
    }

    fn error(text: &str) -> String {
        parse(text).unwrap_err().to_string()
    }

    #[test]
    fn errors_name_the_file_the_line_and_the_key() {
        let e = error(&GOOD.replace("seeds = 2", "seeds = 2\ncolour = 1"));
        assert!(
            e.starts_with("g.toml:6:") && e.contains("unknown field `colour`"),
            "{e}"
        );
        let e = error(&GOOD.replace("steps = 10", "steps = \"ten\""));
        assert!(
            e.starts_with("g.toml:") && e.contains("key `fixed.steps`"),
            "{e}"
        );
        let e = error(&GOOD.replace("lrs = [1e-4, 1e-5]", "lrs = []"));
        assert!(
            e.starts_with("g.toml:4:")
                && e.contains("key `grid.lrs`: must list at least one value"),
            "{e}"
        );
        let e = error(&GOOD.replace("\"transformer_ut\"]", "\"transformer_utt\"]"));
        assert!(
            e.starts_with("g.toml:3:") && e.contains("unknown architecture `transformer_utt`"),
            "{e}"
        );
        let e = error(&GOOD.replace("lrs = [1e-4, 1e-5]", "lrs = [1e-4, -1.0]"));
        assert!(e.contains("grid.lrs[1]") && e.contains("positive"), "{e}");
        let e = error(&GOOD.replace("seeds = 2", "seeds = 0"));
        assert!(
            e.starts_with("g.toml:5:") && e.contains("grid.seeds"),
            "{e}"
        );
        let e = error(&GOOD.replace("[fixed.eval]", "[fixed.eval]\nbogus = 3"));
        assert!(
            e.contains("fixed.eval.bogus") && e.contains("g.toml:17"),
            "{e}"
        );
        let e = error(&GOOD.replace("test_size = 20", "test_size = 0"));
        assert!(
            e.contains("test_size") && e.starts_with("g.toml:17:"),
            "{e}"
        );
        let e = error(&GOOD.replace("heads = 4 }", "heads = 5 }"));
        assert!(
            e.contains("key `grid.conditions[1].heads`: 5 (transformer_ut)"),
            "{e}"
        );
        let e = error(&GOOD.replace("[arch.transformer_ut]", "[arch.transformer_tft]"));
        assert!(
            e.contains("arch.transformer_tft") && e.contains("does not list"),
            "{e}"
        );
        let e = error(&GOOD.replace("steps = 10", "steps = 10\nout_dir = \"x\""));
        assert!(
            e.contains("fixed.out_dir") && e.contains("set by the grid"),
            "{e}"
        );
        let e = error(&GOOD.replace("name = \"t\"", "name = \"a b\""));
        assert!(
            e.starts_with("g.toml:1:") && e.contains("sweep name"),
            "{e}"
        );
        let e = error(&GOOD.replace("seeds = 2", "seeds = 2\nsplits = [\"diagonal\"]"));
        assert!(e.contains("unknown split `diagonal`"), "{e}");
        let e = error("name = \"t\"\n[grid\n");
        assert!(e.starts_with("g.toml:2:"), "{e}");
    }

    #[test]
    fn splits_are_an_axis() {
        let g = parse(&GOOD.replace(
            "seeds = 2",
            "seeds = 1\nsplits = [\"random\", \"systematic\", { kind = \"random\", seed = 7 }]",
        ))
        .unwrap();
        let splits: Vec<SplitSpec> = g.jobs.iter().take(3).map(|j| j.spec.data.split).collect();
        assert_eq!(
            splits,
            vec![
                SplitSpec::default(),
                SplitSpec::Systematic {
                    preset: SystematicPreset::default()
                },
                SplitSpec::Random { seed: 7 }
            ]
        );
        assert_eq!(g.jobs[1].split, "systematic");
    }

    #[test]
    fn a_huge_grid_is_refused_before_it_is_expanded() {
        let huge = GOOD.replace("seeds = 2", "seeds = 1000000000");
        let t0 = std::time::Instant::now();
        let e = parse(&huge).unwrap_err().to_string();
        assert!(t0.elapsed().as_secs() < 5, "refused at once");
        assert!(e.starts_with("g.toml: "), "{e}");
        assert!(
            e.contains("8000000000 jobs (grid.lrs 2 × grid.seeds 1000000000 × grid.archs 2 × grid.conditions 2 × grid.splits 1), over the limit of 1000000")
                && e.contains("max_jobs = 8000000000"),
            "{e}"
        );
        // A grid may raise the limit, and lower it.
        let raised = format!("max_jobs = 16\n{}", GOOD);
        // 16 points; the override of transformer_ut's lr merges 4 of them.
        assert_eq!(parse(&raised).unwrap().jobs.len(), 12);
        let lowered = format!("max_jobs = 15\n{}", GOOD);
        let e = parse(&lowered).unwrap_err().to_string();
        assert!(e.contains("over the limit of 15 it sets"), "{e}");
    }

    #[test]
    fn a_prune_table_is_checked_and_groups_seeds_into_configurations() {
        let pruned = format!("{GOOD}\n[prune]\nmethod = \"asha\"\nrungs = [3, 6]\nkeep = 0.5\n");
        let g = parse(&pruned).unwrap();
        let p = g.prune.as_ref().unwrap();
        assert_eq!(
            (p.method, p.rungs.clone(), p.keep, p.test_size),
            (Method::Asha, vec![3, 6], 0.5, RUNG_TEST_SIZE)
        );
        assert_eq!(p.within, vec![Within::Arch, Within::Split]);
        assert_eq!(p.metric, Metric::MeanCategoryF1);
        let jobs = g.pruned_jobs();
        // 12 jobs: 6 configurations of 2 seeds each, in 2 groups (one per architecture).
        let configs: HashSet<&str> = jobs.iter().map(|j| j.config_key.as_str()).collect();
        let groups: HashSet<&str> = jobs.iter().map(|j| j.group_key.as_str()).collect();
        assert_eq!((jobs.len(), configs.len(), groups.len()), (12, 6, 2));
        assert_eq!(jobs[0].config_label, "lstm_flat h16 L1 k2 lr1e-4 random");
        let seeds: Vec<&PrunedJob> = jobs
            .iter()
            .filter(|j| j.config_key == jobs[0].config_key)
            .collect();
        assert_eq!(seeds.len(), 2);
        assert_ne!(seeds[0].id, seeds[1].id);

        let with = |extra: &str| format!("{GOOD}\n[prune]\n{extra}\n");
        let cases = [
            ("method = \"hyperband\"\nrungs = [3]", "g.toml:20: key `prune.method`: `hyperband`: expected asha or median"),
            ("method = \"asha\"\nrungs = []", "key `prune.rungs`: must list at least one step"),
            ("method = \"asha\"\nrungs = [5, 5]", "key `prune.rungs[1]`: 5: rungs are steps ≥ 1 in increasing order"),
            ("method = \"asha\"\nrungs = [0]", "key `prune.rungs[0]`: 0"),
            ("method = \"asha\"\nrungs = [10]", "key `prune.rungs`: 10: every rung must come before a job's last step, and lstm_flat trains 10 steps"),
            ("method = \"asha\"\nrungs = [3]\nkeep = 1.5", "key `prune.keep`: 1.5: the fraction promoted at each rung, in (0, 1)"),
            ("method = \"median\"\nrungs = [3]\nkeep = 0.5", "key `prune.keep`: the median rule keeps what reaches the median"),
            ("method = \"asha\"\nrungs = [3]\nmetric = \"f1:colour\"", "key `prune.metric`: `f1:colour`: unknown category `colour`"),
            ("method = \"asha\"\nrungs = [3]\nmetric = \"accuracy\"", "expected mean_category_f1, loss or f1:<category>"),
            ("method = \"asha\"\nrungs = [3]\nwithin = [\"lr\"]", "key `prune.within[0]`: `lr`: expected arch or split"),
            ("method = \"asha\"\nrungs = [3]\ntest_size = 0", "key `prune.test_size`: 0: must be ≥ 1"),
            ("method = \"asha\"\nrungs = [3]\neta = 3", "unknown field `eta`"),
            ("method = \"asha\"\nrungs = [3]\nevidence = 0", "key `prune.evidence`: 0: the level at which a configuration must test worse than the lowest promoted one to stop, in (0, 1)"),
            ("method = \"asha\"\nrungs = [3]\nevidence = 1.0", "key `prune.evidence`: 1: the level"),
        ];
        for (extra, want) in cases {
            let e = parse(&with(extra)).unwrap_err().to_string();
            assert!(e.contains(want), "want `{want}` in: {e}");
        }
        let m = parse(&with("method = \"median\"\nrungs = [3]\nmetric = \"f1:basic\"\nwithin = [\"arch\"]\ntest_size = 40")).unwrap();
        let p = m.prune.unwrap();
        assert_eq!(
            (p.method, p.metric, p.within, p.test_size),
            (
                Method::Median,
                Metric::F1("basic".into()),
                vec![Within::Arch],
                40
            )
        );
        assert!(parse(GOOD).unwrap().prune.is_none());
        assert_eq!(p.evidence, None);
        let e = parse(&with("method = \"asha\"\nrungs = [3]\nevidence = 0.05")).unwrap();
        assert_eq!(e.prune.unwrap().evidence, Some(0.05));
        // A Welch test of one seed against one is no evidence: refused, naming the key.
        let one = with("method = \"asha\"\nrungs = [3]\nevidence = 0.05")
            .replace("seeds = 2", "seeds = 1");
        let e = parse(&one).unwrap_err().to_string();
        assert!(
            e.contains("key `prune.evidence`: with 1 seed per configuration"),
            "{e}"
        );
    }

    #[test]
    fn a_seeds_table_is_checked_and_expands_to_its_max_slots() {
        let adaptive = |table: &str| {
            format!("{GOOD}\n[seeds]\nadaptive = {{ {table} }}\n").replace("seeds = 2\n", "")
        };
        let g = parse(&adaptive("min = 3, max = 5")).unwrap();
        let d = g.adaptive.unwrap();
        assert_eq!(
            (d.min, d.max, d.step, d.family, d.spending, d.alpha),
            (3, 5, 1, Family::Paper, Spending::Pocock, 0.05)
        );
        // 5 slots of 6 jobs (UT's lr override merges its two lr points); a fixed grid's
        // slots are the same jobs.
        assert_eq!(g.jobs.len(), 30);
        let fixed = parse(&GOOD.replace("seeds = 2", "seeds = 5")).unwrap();
        assert_eq!(
            g.jobs.iter().map(|j| &j.id).collect::<Vec<_>>(),
            fixed.jobs.iter().map(|j| &j.id).collect::<Vec<_>>()
        );
        let round = g.with_jobs(|j| j.seed_slot < 3);
        assert_eq!(round.jobs.len(), 18);
        let d = parse(&adaptive(
            "min = 2, max = 9, step = 3, until = \"decisive\", comparisons = \"all\", spending = \"obrien_fleming\", alpha = 0.01",
        ))
        .unwrap()
        .adaptive
        .unwrap();
        assert_eq!(
            (d.min, d.max, d.step, d.family, d.spending, d.alpha),
            (2, 9, 3, Family::All, Spending::OBrienFleming, 0.01)
        );
        assert_eq!(d.futility, None);
        let d = parse(&adaptive("min = 3, max = 5, futility = 0.1"))
            .unwrap()
            .adaptive
            .unwrap();
        assert_eq!(d.futility, Some(0.1));
        let cases = [
            (
                "min = 1, max = 5",
                "key `seeds.adaptive.min`: 1: at least 2",
            ),
            (
                "min = 4, max = 3",
                "key `seeds.adaptive.max`: 3: from min (4) to 1000",
            ),
            ("min = 3, max = 5, step = 0", "key `seeds.adaptive.step`: 0"),
            (
                "min = 3, max = 5, until = \"forever\"",
                "key `seeds.adaptive.until`: `forever`: expected decisive",
            ),
            (
                "min = 3, max = 5, comparisons = \"some\"",
                "key `seeds.adaptive.comparisons`: `some`: expected paper",
            ),
            (
                "min = 3, max = 5, spending = \"haybittle\"",
                "key `seeds.adaptive.spending`: `haybittle`: expected pocock or obrien_fleming",
            ),
            (
                "min = 3, max = 5, alpha = 1.5",
                "key `seeds.adaptive.alpha`: 1.5: must lie strictly between 0 and 1",
            ),
            (
                "min = 3, max = 5, futility = 0",
                "key `seeds.adaptive.futility`: 0: a conditional power, strictly between 0 and 1",
            ),
            (
                "min = 3, max = 5, futility = 1.0",
                "key `seeds.adaptive.futility`: 1: a conditional power",
            ),
            ("min = 3, max = 5, rounds = 2", "unknown field `rounds`"),
            ("max = 5", "missing field `min`"),
        ];
        for (table, want) in cases {
            let e = error(&adaptive(table));
            assert!(
                e.starts_with("g.toml:") && e.contains(want),
                "want `{want}` in: {e}"
            );
        }
        let both = format!("{GOOD}\n[seeds]\nadaptive = {{ min = 3, max = 5 }}\n");
        assert!(error(&both).contains("key `grid.seeds`: set here and by [seeds] adaptive"));
        let neither = GOOD.replace("seeds = 2\n", "");
        assert!(
            error(&neither).contains("key `grid.seeds`: missing"),
            "{}",
            error(&neither)
        );
        let pruned = format!(
            "{}\n[prune]\nmethod = \"asha\"\nrungs = [3]\n",
            adaptive("min = 3, max = 5")
        );
        assert!(error(&pruned).contains("key `seeds.adaptive`: with [prune]"));
        let splits = adaptive("min = 3, max = 5")
            .replace("[grid]", "[grid]\nsplits = [\"random\", \"systematic\"]");
        assert!(
            error(&splits).contains("key `seeds.adaptive`: with 2 splits"),
            "{}",
            error(&splits)
        );
    }

    #[test]
    fn errors_name_the_key_path_the_user_wrote() {
        let cases = [
            (
                GOOD.replace("seeds = 2", "seeds = \"5\""),
                "key `grid.seeds`: invalid type: string \"5\"",
            ),
            (
                GOOD.replace("hidden = 16, layers = 1", "hidden = \"16\", layers = 1"),
                "key `grid.conditions[0].hidden`: invalid type: string \"16\"",
            ),
            (
                GOOD.replace("steps = 10", "steps = 0"),
                "key `fixed.steps`: 0: must be ≥ 1",
            ),
            (
                GOOD.replace(
                    "hidden = 32, layers = 2, heads = 4",
                    "hidden = 30, layers = 2, heads = 4",
                ),
                "key `grid.conditions[1].heads`: 4 (transformer_ut): must divide hidden",
            ),
        ];
        for (text, want) in cases {
            let e = parse(&text).unwrap_err().to_string();
            assert!(e.contains(want), "want `{want}` in: {e}");
            assert!(!e.contains("$__"), "{e}");
        }
    }
}
