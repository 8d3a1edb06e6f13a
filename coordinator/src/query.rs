//! Read-side commands: `status`, `results` (mean ± sd and n per group of final-evaluation
//! F1s) and `export`. They open the database read-only, so they work while a sweep runs.

use crate::store::{JobStatus, Store, StoreError, Table};
use groundlab_shared::spec::{Arch, DescrCategory, TestSet};
use serde::Serialize;
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::str::FromStr;

/// The keys results can be grouped by.
pub const GROUP_KEYS: [&str; 11] = [
    "arch",
    "hidden",
    "layers",
    "heads",
    "lr",
    "split",
    "test_set",
    "category",
    "seed_slot",
    "condition",
    "status",
];

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Format {
    Table,
    Csv,
    Json,
}

/// What `export` writes: data for other tools, no table.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum ExportFormat {
    Csv,
    Json,
}

pub use crate::store::FinalRow;

impl FinalRow {
    pub fn key(&self, k: &str) -> String {
        match k {
            "arch" => self.arch.clone(),
            "hidden" => self.hidden.to_string(),
            "layers" => self.layers.to_string(),
            "heads" => self.heads.to_string(),
            "lr" => format!("{:e}", self.lr),
            "split" => self.split.clone(),
            "test_set" => self.test_set.clone(),
            "category" => self.category.clone(),
            "seed_slot" => self.seed_slot.to_string(),
            "condition" => self.condition.to_string(),
            "status" => self.status.clone(),
            _ => String::new(),
        }
    }
}

/// Which sweep a query reads: one — named, or by default the most recent — or, only when
/// asked (`--sweep all`), every sweep of the database pooled. Results of different sweeps
/// are never pooled silently.
#[derive(clap::Args, Debug, Clone, Default)]
pub struct SweepArg {
    /// The sweep to read: its name, or `all` to pool every sweep of the database (the
    /// output says so). Default: the most recent sweep.
    #[arg(long, value_name = "NAME|all")]
    pub sweep: Option<String>,
}

/// The sweep a query reads, as [`choose`] resolved it.
#[derive(Clone, Debug, PartialEq)]
pub struct Chosen {
    /// `None`: every sweep, pooled (`--sweep all`).
    pub sweep: Option<String>,
    /// What was read, for the output's first line: `sweep quick`, `sweep quick (the most
    /// recent of 2; …)`, `all 2 sweeps, pooled (--sweep all)`.
    pub line: String,
    /// Whether the line says more than the sweep's name (a default among several, or
    /// pooling): outputs that name their sweep anyway show it only then.
    pub notable: bool,
}

/// Resolves `--sweep` against the sweeps of `store` (most recent first).
pub fn choose_among(names: &[String], arg: Option<&str>) -> anyhow::Result<Chosen> {
    let list = || names.join(", ");
    match arg {
        _ if names.is_empty() => anyhow::bail!("no sweeps in the database yet"),
        Some("all") => Ok(Chosen {
            sweep: None,
            line: if names.len() == 1 {
                format!("all sweeps (--sweep all): the one, {}", names[0])
            } else {
                format!(
                    "all {} sweeps, pooled (--sweep all): {}",
                    names.len(),
                    list()
                )
            },
            notable: true,
        }),
        Some(name) => {
            if !names.iter().any(|n| n == name) {
                anyhow::bail!(
                    "--sweep {name}: no such sweep (the database has: {})",
                    list()
                );
            }
            Ok(Chosen {
                sweep: Some(name.to_string()),
                line: format!("sweep {name}"),
                notable: false,
            })
        }
        None => {
            let latest = &names[0];
            Ok(Chosen {
                sweep: Some(latest.clone()),
                line: if names.len() == 1 {
                    format!("sweep {latest}")
                } else {
                    format!(
                        "sweep {latest} (the most recent of {}: --sweep NAME for another of {}, --sweep all to pool them)",
                        names.len(),
                        list()
                    )
                },
                notable: names.len() > 1,
            })
        }
    }
}

/// [`choose_among`] the sweeps of `store`.
pub async fn choose(store: &Store, arg: Option<&str>) -> anyhow::Result<Chosen> {
    choose_among(&store.sweeps_by_recency().await?, arg)
}

/// Every group F1 of the final evaluations of a sweep's jobs, or of every sweep's. A job
/// that several sweeps list (the same spec and seed slot) is one run: pooled, it counts once.
pub async fn final_rows(store: &Store, sweep: Option<&str>) -> Result<Vec<FinalRow>, StoreError> {
    let mut rows = store.final_rows(sweep).await?;
    if sweep.is_none() {
        let mut seen = std::collections::HashSet::new();
        rows.retain(|r| seen.insert((r.job_id.clone(), r.test_set.clone(), r.category.clone())));
    }
    Ok(rows)
}

/// The `results` table: final-evaluation F1s of a sweep (or all), optionally of one split
/// and test set, grouped by `keys`. `db` names the database in the error where none match.
pub async fn results_text(
    st: &Store,
    db: &std::path::Path,
    sweep: Option<&str>,
    split: Option<&str>,
    test_set: Option<&str>,
    keys: &[String],
    format: Format,
) -> anyhow::Result<String> {
    let mut rows = final_rows(st, sweep).await?;
    rows.retain(|r| split.is_none_or(|s| r.split == s) && test_set.is_none_or(|t| r.test_set == t));
    if rows.is_empty() {
        anyhow::bail!(
            "no results{}{}{} in {}",
            sweep.map(|s| format!(" for sweep {s}")).unwrap_or_default(),
            split.map(|s| format!(", split {s}")).unwrap_or_default(),
            test_set
                .map(|s| format!(", test set {s}"))
                .unwrap_or_default(),
            db.display()
        );
    }
    // Test sets and categories are different measurements: averaging over them means
    // nothing, so a grouping that would is refused.
    for (key, what, flag) in [
        ("test_set", "test sets", "--test-set"),
        ("category", "categories", ""),
    ] {
        if keys.iter().any(|k| k == key) {
            continue;
        }
        let distinct: std::collections::BTreeSet<&str> = rows
            .iter()
            .map(|r| {
                if key == "test_set" {
                    r.test_set.as_str()
                } else {
                    r.category.as_str()
                }
            })
            .collect();
        if distinct.len() > 1 {
            let names: Vec<&str> = distinct.into_iter().collect();
            anyhow::bail!(
                "--group-by {}: these results span {what} ({}); add `{key}` to --group-by{}",
                keys.join(","),
                names.join(", "),
                if flag.is_empty() {
                    String::new()
                } else {
                    format!(", or choose one with {flag}")
                }
            );
        }
    }
    let groups = group(&rows, keys);
    let mut text = render(&groups, keys, format);
    if format == Format::Table {
        text.push_str(&unsuccessful_lines(&rows, keys));
    }
    Ok(text)
}

/// Under a results table: the groups whose runs include collapsed or failed ones (their
/// F1 is in the mean — they are results — but a reader should know). Groups are the
/// table's rows: the keys but `category`, which the table spreads into columns.
fn unsuccessful_lines(rows: &[FinalRow], keys: &[String]) -> String {
    use std::collections::BTreeSet;
    // Row label → (its jobs, those that collapsed or failed).
    let mut per: BTreeMap<Vec<String>, (BTreeSet<&str>, BTreeSet<&str>)> = BTreeMap::new();
    for r in rows {
        let k: Vec<String> = keys
            .iter()
            .filter(|k| *k != "category")
            .map(|k| format!("{k} {}", r.key(k)))
            .collect();
        let (jobs, bad) = per.entry(k).or_default();
        jobs.insert(r.job_id.as_str());
        if r.status == JobStatus::Collapsed.as_str() || r.status == JobStatus::Failed.as_str() {
            bad.insert(r.job_id.as_str());
        }
    }
    let mut out = String::new();
    for (k, (jobs, bad)) in per.iter().filter(|(_, (_, bad))| !bad.is_empty()) {
        let _ = writeln!(
            out,
            "note: {}: {} of its {} runs collapsed or failed (counted in the means: `coordinator status` lists them)",
            if k.is_empty() { "the group".to_string() } else { k.join(", ") },
            bad.len(),
            jobs.len()
        );
    }
    out
}

/// The F1 of the predictor that says "true" to every pair of the final evaluations' test
/// sets: test set → group → mean over the jobs (each job's macro mean over the group's
/// descriptions, NaN counted as 0, as the groups' scores are). A group is a category, or a
/// systematic set as a whole. The chance level a run has to beat: with ~10 % positives
/// per description it is ≈ 0.18, not 0.
pub async fn always_true_f1(
    store: &Store,
    sweep: Option<&str>,
    finals: &[FinalRow],
) -> Result<BTreeMap<String, BTreeMap<String, f64>>, StoreError> {
    let rows = store.final_description_counts(sweep).await?;
    // (job, test set) → the descriptions' (category, F1 of "always true").
    let mut per_set: BTreeMap<(String, String), Vec<(String, f64)>> = BTreeMap::new();
    for r in rows {
        let (n_pos, n_neg) = (r.n_pos, r.n_neg);
        // TP = n_pos, FP = n_neg, FN = 0; no positive: precision 0, recall undefined → 0.
        let f1 = if n_pos > 0 {
            2.0 * n_pos as f64 / (2 * n_pos + n_neg) as f64
        } else {
            0.0
        };
        per_set
            .entry((r.job_id, r.test_set))
            .or_default()
            .push((r.category, f1));
    }
    let mut sums: BTreeMap<String, BTreeMap<String, (f64, usize)>> = BTreeMap::new();
    let mut seen = std::collections::BTreeSet::new();
    for f in finals {
        if !seen.insert((&f.job_id, &f.test_set, &f.category)) {
            continue; // a job listed under two sweeps
        }
        let Some(ds) = per_set.get(&(f.job_id.clone(), f.test_set.clone())) else {
            continue;
        };
        let is_category = DescrCategory::ALL.iter().any(|c| c.name() == f.category);
        let xs: Vec<f64> = ds
            .iter()
            .filter(|(c, _)| !is_category || *c == f.category)
            .map(|(_, x)| *x)
            .collect();
        if xs.is_empty() {
            continue;
        }
        let e = sums
            .entry(f.test_set.clone())
            .or_default()
            .entry(f.category.clone())
            .or_insert((0.0, 0));
        e.0 += xs.iter().sum::<f64>() / xs.len() as f64;
        e.1 += 1;
    }
    Ok(sums
        .into_iter()
        .map(|(set, g)| {
            let g = g.into_iter().map(|(k, (s, n))| (k, s / n as f64)).collect();
            (set, g)
        })
        .collect())
}

/// Why runs collapse, wherever collapsed runs are counted (the sweep's last lines, the
/// report's summary).
pub const COLLAPSE_HINT: &str = "At the paper's 10 % positive pairs a small budget stays on the always-false plateau — the task, not a defect (the authors' code does the same on the same budget); half the pairs positive (`positive_ratio = 0.5` in [fixed]) and lr 1e-3 learn at small budgets, as experiments/quick.toml does.";

/// How the chance level is labelled wherever it is shown (tables, figures, the sweep's end).
pub const ALWAYS_TRUE: &str = "always true (chance level)";

/// The chance level under a sweep's results table: one line per test set, in the table's
/// order (`always_true_f1`'s values).
pub fn chance_lines(chance: &BTreeMap<String, BTreeMap<String, f64>>) -> String {
    let mut sets: Vec<&String> = chance.keys().collect();
    sets.sort_by_key(|s| order_key("test_set", s));
    let mut out = String::new();
    for set in sets {
        let mut groups: Vec<(&String, &f64)> = chance[set].iter().collect();
        groups.sort_by_key(|(g, _)| order_key("category", g));
        let cells: Vec<String> = groups.iter().map(|(g, x)| format!("{g} {x:.3}")).collect();
        let _ = writeln!(out, "{ALWAYS_TRUE} on {set}: {}", cells.join(", "));
    }
    out
}

/// Mean, sample standard deviation (ddof = 1; `None` for n < 2) and n.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Summary {
    pub mean: f64,
    pub sd: Option<f64>,
    pub n: usize,
}

pub fn summarize(xs: &[f64]) -> Summary {
    let n = xs.len();
    let mean = xs.iter().sum::<f64>() / n.max(1) as f64;
    let sd = (n >= 2)
        .then(|| (xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1) as f64).sqrt());
    Summary { mean, sd, n }
}

/// A sort key that puts architectures, categories and test sets in their natural order.
fn order_key(k: &str, v: &str) -> (usize, String) {
    let rank = match k {
        "arch" => Arch::from_str(v)
            .ok()
            .and_then(|a| Arch::ALL.iter().position(|x| *x == a)),
        "category" => DescrCategory::ALL.iter().position(|c| c.name() == v),
        "test_set" => Some(match v.parse::<TestSet>() {
            Ok(TestSet::Random) => 0,
            Ok(TestSet::Obs) => 10,
            Ok(TestSet::Hard(_)) => 20,
            _ => 5,
        }),
        _ => v.parse::<f64>().ok().map(|x| (x * 1e6) as usize),
    };
    (rank.unwrap_or(usize::MAX), v.to_string())
}

#[derive(Clone, Debug, Serialize)]
pub struct Group {
    pub keys: BTreeMap<String, String>,
    #[serde(flatten)]
    pub summary: Summary,
}

/// Groups rows by `keys` (in order) and summarizes each group.
pub fn group(rows: &[FinalRow], keys: &[String]) -> Vec<Group> {
    type Values = (Vec<String>, Vec<f64>);
    let mut map: BTreeMap<Vec<(usize, String)>, Values> = BTreeMap::new();
    for r in rows {
        let vals: Vec<String> = keys.iter().map(|k| r.key(k)).collect();
        let ord: Vec<(usize, String)> = keys
            .iter()
            .zip(&vals)
            .map(|(k, v)| order_key(k, v))
            .collect();
        map.entry(ord)
            .or_insert_with(|| (vals, Vec::new()))
            .1
            .push(r.f1);
    }
    map.into_values()
        .map(|(vals, xs)| Group {
            keys: keys.iter().cloned().zip(vals).collect(),
            summary: summarize(&xs),
        })
        .collect()
}

fn cell(s: &Summary) -> String {
    match s.sd {
        Some(sd) => format!("{:.3} ± {:.3}", s.mean, sd),
        None => format!("{:.3}", s.mean),
    }
}

fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}

/// Renders grouped results. The table pivots categories into columns when grouping by
/// category; CSV and JSON are long (one row per group).
pub fn render(groups: &[Group], keys: &[String], format: Format) -> String {
    let mut out = String::new();
    match format {
        Format::Json => {
            out = serde_json::to_string_pretty(groups).expect("groups serialize");
            out.push('\n');
        }
        Format::Csv => {
            let mut head: Vec<String> = keys.to_vec();
            head.extend(["mean".into(), "sd".into(), "n".into()]);
            let _ = writeln!(out, "{}", head.join(","));
            for g in groups {
                let mut f: Vec<String> = keys.iter().map(|k| csv_field(&g.keys[k])).collect();
                f.push(format!("{}", g.summary.mean));
                f.push(g.summary.sd.map(|x| x.to_string()).unwrap_or_default());
                f.push(g.summary.n.to_string());
                let _ = writeln!(out, "{}", f.join(","));
            }
        }
        Format::Table => {
            let pivot = keys.iter().position(|k| k == "category");
            let (row_keys, cols): (Vec<String>, Vec<String>) = match pivot {
                Some(p) => {
                    let mut cols: Vec<String> = Vec::new();
                    for g in groups {
                        let c = &g.keys["category"];
                        if !cols.contains(c) {
                            cols.push(c.clone());
                        }
                    }
                    cols.sort_by_key(|c| order_key("category", c));
                    let mut rk = keys.to_vec();
                    rk.remove(p);
                    (rk, cols)
                }
                None => (keys.to_vec(), vec!["f1".to_string()]),
            };
            let mut rows: Vec<(Vec<String>, BTreeMap<String, String>, usize)> = Vec::new();
            for g in groups {
                let rv: Vec<String> = row_keys.iter().map(|k| g.keys[k].clone()).collect();
                let col = if pivot.is_some() {
                    g.keys["category"].clone()
                } else {
                    "f1".into()
                };
                match rows.iter_mut().find(|r| r.0 == rv) {
                    Some(r) => {
                        r.1.insert(col, cell(&g.summary));
                        r.2 = r.2.max(g.summary.n);
                    }
                    None => rows.push((rv, BTreeMap::from([(col, cell(&g.summary))]), g.summary.n)),
                }
            }
            let mut header: Vec<String> = row_keys.clone();
            header.extend(cols.iter().cloned());
            header.push("n".into());
            let body: Vec<Vec<String>> = rows
                .iter()
                .map(|(rv, cells, n)| {
                    let mut line = rv.clone();
                    line.extend(
                        cols.iter()
                            .map(|c| cells.get(c).cloned().unwrap_or_else(|| "–".into())),
                    );
                    line.push(n.to_string());
                    line
                })
                .collect();
            let widths: Vec<usize> = (0..header.len())
                .map(|i| {
                    body.iter()
                        .map(|l| l[i].chars().count())
                        .chain([header[i].chars().count()])
                        .max()
                        .unwrap_or(0)
                })
                .collect();
            let line = |l: &[String]| {
                l.iter()
                    .zip(&widths)
                    .map(|(s, w)| format!("{s:<w$}", w = *w))
                    .collect::<Vec<_>>()
                    .join("  ")
                    .trim_end()
                    .to_string()
            };
            let _ = writeln!(out, "{}", line(&header));
            let _ = writeln!(
                out,
                "{}",
                widths
                    .iter()
                    .map(|w| "-".repeat(*w))
                    .collect::<Vec<_>>()
                    .join("  ")
            );
            for l in &body {
                let _ = writeln!(out, "{}", line(l));
            }
        }
    }
    out
}

/// Job counts per status for each sweep.
pub async fn status(store: &Store, sweep: Option<&str>) -> Result<String, StoreError> {
    let mut by: BTreeMap<String, BTreeMap<String, (i64, i64, i64)>> = BTreeMap::new();
    for r in store.status_counts(sweep).await? {
        by.entry(r.sweep)
            .or_default()
            .insert(r.status, (r.jobs, r.attempts, r.crashes));
    }
    let mut out = String::new();
    if by.is_empty() {
        let _ = writeln!(
            out,
            "no sweeps{}",
            sweep.map(|s| format!(" named {s}")).unwrap_or_default()
        );
    }
    for (name, st) in &by {
        let total: i64 = st.values().map(|v| v.0).sum();
        let attempts: i64 = st.values().map(|v| v.1).sum();
        let crashes: i64 = st.values().map(|v| v.2).sum();
        let parts: Vec<String> = [
            JobStatus::Completed,
            JobStatus::Collapsed,
            JobStatus::Failed,
            JobStatus::Running,
            JobStatus::Pending,
            JobStatus::Pruned,
            JobStatus::Error,
        ]
        .iter()
        .filter_map(|s| st.get(s.as_str()).map(|v| format!("{} {s}", v.0)))
        .collect();
        let _ = writeln!(
            out,
            "sweep {name}: {total} jobs: {} ({attempts} attempts, {crashes} worker crashes)",
            parts.join(", ")
        );
        for r in store.open_submissions(name).await? {
            let _ = writeln!(
                out,
                "  slurm submission {} (arrays {}): {} of {} trials out; files in {} (`coordinator sync` collects)",
                r.job_name,
                r.arrays.unwrap_or_default(),
                r.held,
                r.trials,
                r.dir,
            );
        }
        // Local workers die with their coordinator; Slurm tasks run on without it.
        let coordinator_alive = store.writer_alive();
        for r in store.running_jobs(name).await? {
            let line = match (r.array_id, coordinator_alive) {
                (Some(a), _) => format!(
                    "running {} {} on Slurm task {a}_{} (attempt {})",
                    r.id,
                    r.arch,
                    r.task.unwrap_or(0),
                    r.attempts
                ),
                (None, true) => format!(
                    "running {} {} on worker {}{} (attempt {})",
                    r.id,
                    r.arch,
                    r.worker.map(|w| w.to_string()).unwrap_or("?".into()),
                    r.gpu.map(|g| format!(", GPU {g}")).unwrap_or_default(),
                    r.attempts
                ),
                (None, false) => format!(
                    "stopped {} {} (attempt {}): its coordinator is gone; the same sweep command resumes it from its checkpoint",
                    r.id, r.arch, r.attempts
                ),
            };
            let _ = writeln!(out, "  {line}");
        }
        for r in store.unsuccessful_jobs(name).await? {
            let _ = writeln!(
                out,
                "  {} {} {}: {}",
                r.status,
                r.id,
                r.arch,
                r.reason.unwrap_or_default()
            );
        }
        out.push_str(&pruning_status(store, name).await?);
        out.push_str(&seeds_status(store, name).await?);
        out.push_str(&remaining_status(store, name).await?);
    }
    Ok(out)
}

/// A sweep with adaptive seeds for `status`: its rounds replayed from what is stored.
async fn seeds_status(store: &Store, sweep: &str) -> Result<String, StoreError> {
    let Some((design, runs)) = adaptive_state(store, sweep).await? else {
        return Ok(String::new());
    };
    let r = crate::adaptive::replay(&design, &runs);
    Ok(seeds_text(&design, &r)
        .lines()
        .map(|l| format!("  {l}\n"))
        .collect())
}

/// A sweep's adaptive-seeds design (from its stored grid) and what its seed slots hold;
/// `None` for a sweep without one, or whose stored grid no longer parses (said in a warning:
/// its seeds then read as fixed).
pub async fn adaptive_state(
    store: &Store,
    sweep: &str,
) -> Result<Option<(crate::adaptive::Design, crate::adaptive::Runs)>, StoreError> {
    let Some((file, text)) = store.sweep_grid(sweep).await? else {
        return Ok(None);
    };
    let design = match crate::grid::Grid::from_stored(sweep, &file, &text) {
        Ok(g) => g.adaptive,
        Err(e) => {
            tracing::warn!(
                "sweep {sweep}: its stored grid does not parse ({e}); its seeds are read as fixed"
            );
            None
        }
    };
    Ok(match design {
        Some(d) => Some((d, seed_runs(store, sweep).await?)),
        None => None,
    })
}

/// What the sweep's jobs without a result still cost, from this machine's timing probes.
async fn remaining_status(store: &Store, sweep: &str) -> Result<String, StoreError> {
    let Some((file, text)) = store.sweep_grid(sweep).await? else {
        return Ok(String::new());
    };
    let Ok(grid) = crate::grid::Grid::from_stored(sweep, &file, &text) else {
        return Ok(String::new());
    };
    let status: BTreeMap<String, JobStatus> =
        store.job_statuses(sweep).await?.into_iter().collect();
    let done: BTreeMap<String, i64> = store.steps_done(sweep).await?.into_iter().collect();
    let left: Vec<(&crate::grid::Job, usize)> = grid
        .jobs
        .iter()
        .filter(|j| match status.get(&j.id) {
            Some(JobStatus::Pending | JobStatus::Running) => true,
            Some(JobStatus::Pruned) => grid.prune.is_none(),
            _ => false,
        })
        .map(|j| (j, done.get(&j.id).copied().unwrap_or(0).max(0) as usize))
        .collect();
    let probes = store.probes(&crate::estimate::machine()).await?;
    let r = crate::estimate::remaining(&grid, &left, &probes);
    let line = crate::estimate::describe_remaining(r, grid.prune.is_some());
    Ok(if line.is_empty() {
        line
    } else {
        format!("  {line}\n")
    })
}

/// What a decision outside the rule's top was tested against, in words: the bar, and the
/// one-sided Welch p that the configuration's seeds score worse than the bar's with the
/// seeds on each side (from the bar's own decision at that rung, among `all`).
pub fn against(d: &crate::store::DecisionRow, all: &[crate::store::DecisionRow]) -> String {
    let seeds = |x: &crate::store::DecisionRow| {
        serde_json::from_str::<Vec<String>>(&x.jobs).map_or(0, |v| v.len())
    };
    let n_bar = all
        .iter()
        .find(|x| Some(&x.config) == d.bar.as_ref() && x.rung == d.rung && x.sweep == d.sweep)
        .map_or("?".to_string(), |x| seeds(x).to_string());
    let alpha = d.evidence.unwrap_or(0.05);
    let test = match (&d.bar, d.p_worse) {
        (None, _) if d.quota == 0 => {
            return "not tested: no configuration promoted there to test against".into()
        }
        (None, _) => return "not tested (decided before groundlab stored these tests)".into(),
        (Some(b), None) => format!(
            "not testable against {b} (fewer than 2 seeds a side, or no variance): no evidence"
        ),
        (Some(b), Some(p)) => {
            let shown = if p < alpha {
                "worse than"
            } else {
                "not shown worse than"
            };
            format!(
                "{shown} {b}, one-sided Welch p = {}, n = {} / {n_bar} seeds",
                fmt_p_worse(p),
                seeds(d)
            )
        }
    };
    // The bar's own test matters only where it alone kept the configuration from stopping:
    // shown worse than a bar not shown to have learned.
    let worse = d.p_worse.is_some_and(|p| p < alpha);
    if !worse || crate::prune::shown_worse(d.p_worse, d.bar_p_learned, alpha) {
        test
    } else {
        let p = d
            .bar_p_learned
            .map_or("not testable".into(), |p| format!("p = {}", fmt_p_worse(p)));
        format!("{test}, but the bar was not shown to have learned anything (its training loss below the constant predictor's: one-sided t-test {p}), and a rank at chance says nothing")
    }
}

/// A p-value at the precision its use needs (against a level such as 0.05).
fn fmt_p_worse(p: f64) -> String {
    if p < 0.001 {
        "< 0.001".into()
    } else {
        format!("{p:.3}")
    }
}

/// A pruned sweep's decisions for `status`: per rung, how many configurations were
/// compared and promoted; each configuration stopped, with its score and rank; the jobs
/// waiting at a rung.
async fn pruning_status(store: &Store, sweep: &str) -> Result<String, StoreError> {
    let decisions = store.decisions(sweep).await?;
    let pruned = store.pruned_jobs(sweep).await?;
    let mut out = String::new();
    if decisions.is_empty() && pruned.is_empty() {
        return Ok(out);
    }
    if let Some(d) = decisions.first() {
        let evidence = d.evidence.map_or(String::new(), |a| {
            format!(", stopping only on evidence at α = {a}")
        });
        let _ = writeln!(
            out,
            "  pruning ({}, metric {}{evidence}):",
            d.method, d.metric
        );
    }
    let mut rungs: BTreeMap<i64, (usize, usize, usize)> = BTreeMap::new();
    for d in &decisions {
        let e = rungs.entry(d.rung).or_default();
        e.0 += 1;
        e.1 += usize::from(d.decision == "promoted");
        e.2 += usize::from(d.tie());
    }
    for (rung, (n, promoted, ties)) in &rungs {
        let ties = match ties {
            0 => String::new(),
            t => format!(" ({t} as ties: not shown worse than the lowest of the top)"),
        };
        let _ = writeln!(
            out,
            "    rung at step {rung}: {promoted} of {n} configurations decided there promoted{ties}"
        );
    }
    for d in decisions.iter().filter(|d| d.tie()) {
        let _ = writeln!(
            out,
            "    promoted as a tie at step {}: {} (score {:.4}, rank {} of {}; {})",
            d.rung,
            d.config,
            d.score,
            d.rank,
            d.cohort,
            against(d, &decisions)
        );
    }
    // A stopped configuration that scored what a promoted one did lost a tie, which the
    // rule breaks by grid order: said, since such a ranking decides nothing.
    let mut worst_promoted: BTreeMap<i64, f64> = BTreeMap::new();
    for d in decisions.iter().filter(|d| d.decision == "promoted") {
        let w = worst_promoted.entry(d.rung).or_insert(f64::INFINITY);
        *w = w.min(d.score);
    }
    for d in decisions.iter().filter(|d| d.decision == "pruned") {
        let tied = worst_promoted.get(&d.rung).is_some_and(|w| *w == d.score);
        let _ = writeln!(
            out,
            "    stopped at step {}: {} (score {:.4}, rank {} of {}{}; {})",
            d.rung,
            d.config,
            d.score,
            d.rank,
            d.cohort,
            if tied {
                "; tied with a promoted configuration, ranked by grid order"
            } else {
                ""
            },
            against(d, &decisions)
        );
    }
    const LISTED: usize = 20;
    for j in pruned.iter().take(LISTED) {
        let _ = writeln!(
            out,
            "    pruned {} {} at step {} ({})",
            j.id,
            j.arch,
            j.rung.map_or("?".into(), |r| r.to_string()),
            j.rung_metric
                .map_or("no metric".into(), |m| format!("metric {m:.4}")),
        );
    }
    if pruned.len() > LISTED {
        let _ = writeln!(
            out,
            "    … and {} more pruned jobs (`coordinator export --what jobs` lists them all)",
            pruned.len() - LISTED
        );
    }
    Ok(out)
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum ExportWhat {
    /// One row per sweep: the grid file it ran, as it ran it (overrides applied and listed).
    Sweeps,
    /// One row per job: its labels, status, timings and seed.
    Jobs,
    /// Every group F1 of every evaluation.
    Groups,
    /// Every per-description metric of every evaluation.
    Descriptions,
    /// The training curves.
    Curves,
    /// One row per Slurm array: its submission, tasks and state.
    Slurm,
    /// A pruned sweep's rung reports: each job's training loss and rung-evaluation F1 at
    /// each rung it reached.
    Rungs,
    /// A pruned sweep's decisions: per configuration and rung, its score, rank, the cohort
    /// and the quota, promoted or pruned, and outside the top the bar it was tested
    /// against with the one-sided Welch p that it is worse.
    Decisions,
}

/// Exports one table (joined to the sweep's jobs) as CSV or JSON records.
pub async fn export(
    store: &Store,
    sweep: Option<&str>,
    what: ExportWhat,
    format: ExportFormat,
) -> Result<String, StoreError> {
    let table = match what {
        ExportWhat::Sweeps => Table::Sweeps,
        ExportWhat::Jobs => Table::Jobs,
        ExportWhat::Groups => Table::Groups,
        ExportWhat::Descriptions => Table::Descriptions,
        ExportWhat::Curves => Table::Curves,
        ExportWhat::Slurm => Table::Slurm,
        ExportWhat::Rungs => Table::Rungs,
        ExportWhat::Decisions => Table::Decisions,
    };
    let (cols, rows) = store.table(sweep, table).await?;
    let mut out = String::new();
    match format {
        ExportFormat::Json => {
            let recs: Vec<serde_json::Map<String, serde_json::Value>> = rows
                .iter()
                .map(|r| {
                    cols.iter()
                        .zip(r)
                        .map(|(c, v)| (c.to_string(), v.clone()))
                        .collect()
                })
                .collect();
            out = serde_json::to_string_pretty(&recs).expect("records serialize");
            out.push('\n');
        }
        ExportFormat::Csv => {
            let _ = writeln!(out, "{}", cols.join(","));
            for r in &rows {
                let f: Vec<String> = r
                    .iter()
                    .map(|v| match v.clone() {
                        serde_json::Value::Null => String::new(),
                        serde_json::Value::String(s) => csv_field(&s),
                        v => v.to_string(),
                    })
                    .collect();
                let _ = writeln!(out, "{}", f.join(","));
            }
        }
    }
    Ok(out)
}

/// A configuration as tables key it: (arch, hidden, layers, heads, lr's bits).
pub type ConfigKey = (String, i64, i64, i64, u64);

/// The configuration of a run spec.
pub fn config_of(spec: &groundlab_shared::run::RunSpec) -> ConfigKey {
    let m = &spec.model;
    (
        m.arch.name().to_string(),
        m.hidden as i64,
        m.layers as i64,
        m.heads as i64,
        spec.lr.to_bits(),
    )
}

/// Labels configurations as the report does: by architecture where each has one
/// configuration, else `arch hidden/layers/heads lr …`.
pub fn config_labels(keys: impl IntoIterator<Item = ConfigKey>) -> BTreeMap<ConfigKey, String> {
    let keys: std::collections::BTreeSet<ConfigKey> = keys.into_iter().collect();
    let mut per_arch: BTreeMap<&str, usize> = BTreeMap::new();
    for k in &keys {
        *per_arch.entry(k.0.as_str()).or_default() += 1;
    }
    keys.iter()
        .map(|k| {
            let label = if per_arch[k.0.as_str()] == 1 {
                k.0.clone()
            } else {
                format!(
                    "{} {}/{}/{} lr {:e}",
                    k.0,
                    k.1,
                    k.2,
                    k.3,
                    f64::from_bits(k.4)
                )
            };
            (k.clone(), label)
        })
        .collect()
}

/// What the store holds of a sweep with adaptive seeds, for [`crate::adaptive::replay`]:
/// each registered job's slot in its configuration's group, its status and final F1s.
pub async fn seed_runs(store: &Store, sweep: &str) -> Result<crate::adaptive::Runs, StoreError> {
    use crate::adaptive::Slot;
    let jobs = store.seed_jobs(sweep).await?;
    let mut f1s: BTreeMap<String, BTreeMap<(String, String), f64>> = BTreeMap::new();
    for r in final_rows(store, Some(sweep)).await? {
        f1s.entry(r.job_id)
            .or_default()
            .insert((r.test_set, r.category), r.f1);
    }
    let key =
        |j: &crate::store::SeedJob| (j.arch.clone(), j.hidden, j.layers, j.heads, j.lr.to_bits());
    let labels = config_labels(jobs.iter().map(key));
    let mut runs: crate::adaptive::Runs = BTreeMap::new();
    for j in &jobs {
        let slot = if j.status.has_result() {
            Slot::Result(f1s.remove(&j.id).unwrap_or_default())
        } else if j.status == JobStatus::Error {
            Slot::NoResult
        } else {
            Slot::Waiting
        };
        runs.entry(labels[&key(j)].clone())
            .or_default()
            .insert(j.seed_slot as u32, slot);
    }
    Ok(runs)
}

/// Where a sweep with adaptive seeds stands: comparisons decided, each group's seeds and
/// why it stopped (or that its round runs).
pub fn seeds_text(design: &crate::adaptive::Design, r: &crate::adaptive::Replay) -> String {
    let mut out = String::new();
    let decided = r.comparisons.iter().filter(|s| s.decided.is_some()).count();
    let futile = r.comparisons.iter().filter(|s| s.dropped()).count();
    let _ = writeln!(
        out,
        "adaptive seeds after round {}: {decided} of {} comparisons decided at α = {}{}",
        r.rounds,
        r.comparisons.len(),
        design.alpha,
        match design.futility {
            Some(g) => format!(", {futile} dropped as futile (conditional power under {g})"),
            None => String::new(),
        }
    );
    for (g, s) in &r.groups {
        let _ = writeln!(
            out,
            "  {g}: {} seeds{} ({})",
            s.seeds,
            if s.results < s.seeds as usize {
                format!(", {} with a result", s.results)
            } else {
                String::new()
            },
            s.why()
        );
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn summary_uses_the_sample_sd() {
        let s = summarize(&[1.0, 2.0, 3.0, 4.0]);
        assert_eq!(s.n, 4);
        assert!((s.mean - 2.5).abs() < 1e-12);
        assert!((s.sd.unwrap() - 1.2909944487358056).abs() < 1e-12);
        assert_eq!(summarize(&[0.7]).sd, None);
    }

    #[test]
    fn groups_with_collapsed_or_failed_runs_are_noted() {
        let row = |job: &str, arch: &str, category: &str, status: &str| FinalRow {
            job_id: job.into(),
            sweep: "s".into(),
            arch: arch.into(),
            hidden: 8,
            layers: 1,
            heads: 2,
            lr: 1e-3,
            split: "random".into(),
            seed_slot: 0,
            condition: 0,
            status: status.into(),
            test_set: "random".into(),
            category: category.into(),
            f1: 0.0,
        };
        let mut rows = Vec::new();
        for c in ["basic", "spatial"] {
            rows.push(row("u1", "transformer_ut", c, "collapsed"));
            rows.push(row("u2", "transformer_ut", c, "completed"));
            rows.push(row("u3", "transformer_ut", c, "failed"));
            rows.push(row("l1", "lstm_flat", c, "completed"));
        }
        let keys: Vec<String> = ["arch", "category"].map(String::from).into();
        assert_eq!(
            unsuccessful_lines(&rows, &keys),
            "note: arch transformer_ut: 2 of its 3 runs collapsed or failed (counted in the means: `coordinator status` lists them)\n"
        );
        assert_eq!(unsuccessful_lines(&rows[3..4], &keys), "");
    }

    #[test]
    fn csv_fields_are_quoted_when_needed() {
        assert_eq!(csv_field("a,b"), "\"a,b\"");
        assert_eq!(csv_field("say \"x\""), "\"say \"\"x\"\"\"");
        assert_eq!(csv_field("plain"), "plain");
    }
}
