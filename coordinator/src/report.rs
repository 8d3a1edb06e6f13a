//! `coordinator report --out DIR`: `report.md` and a self-contained `report.html` (inline
//! SVG figures drawn with plotters, inline CSS, every text escaped) from the final
//! evaluations of a sweep: F1 per category for every configuration with sd error bars and
//! the chance level as a dashed line (the paper's random-split figure), the five
//! systematic sets, new observations, hard negatives; tables of mean ± sd (n), each closed
//! by the chance level (the F1 of answering true to every pair of the same test sets); per
//! group a matrix of pairwise Welch tests with Holm-adjusted p-values (one family: every
//! pairwise test of the report); the paper's own comparisons;
//! the paper's numbers (EXPERIMENTS.md §8) beside ours; warnings where n < 5 or runs
//! collapsed.

use crate::query::{self, FinalRow, ALWAYS_TRUE};
use crate::stats::{self, Welch};
use crate::store::Store;
use crate::DbArg;
use anyhow::{bail, Context, Result};
use groundlab_shared::spec::{Arch, DescrCategory};
use plotters::prelude::*;
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::str::FromStr;

#[derive(clap::Args, Debug)]
pub struct ReportArgs {
    #[command(flatten)]
    pub db: DbArg,
    /// The sweep to report on (default: every sweep in the database).
    #[arg(long)]
    pub sweep: Option<String>,
    /// Where report.md and report.html go (created if missing).
    #[arg(long)]
    pub out: PathBuf,
}

/// Test set → configuration → group → the final F1 of each run.
type Data = BTreeMap<String, BTreeMap<String, BTreeMap<String, Vec<f64>>>>;

fn escape(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
        .replace('\'', "&#39;")
}

fn arch_rank(label: &str) -> usize {
    let arch = label.split(' ').next().unwrap_or(label);
    Arch::from_str(arch)
        .ok()
        .and_then(|a| Arch::ALL.iter().position(|x| *x == a))
        .unwrap_or(usize::MAX)
}

fn group_rank(g: &str) -> (usize, String) {
    match DescrCategory::ALL.iter().position(|c| c.name() == g) {
        Some(i) => (i, String::new()),
        None => (10, g.to_string()),
    }
}

fn set_rank(s: &str) -> (usize, String) {
    let base = s.trim_start_matches("hard_");
    let r = match base {
        "random" => 0,
        "obs" => 20,
        _ => 10,
    };
    (
        r + if s.starts_with("hard_") { 100 } else { 0 },
        s.to_string(),
    )
}

fn set_title(s: &str) -> String {
    match s {
        "random" => "Random split: held-out descriptions".into(),
        "obs" => "New observations (training descriptions, fresh traces)".into(),
        x if x.starts_with("hard_") => format!("Hard negatives on test set {}", &x[5..]),
        x => format!("Systematic split, test set {x}"),
    }
}

/// Labels configurations by architecture when each has one, else by arch and condition.
fn label_rows(rows: &[FinalRow]) -> BTreeMap<String, String> {
    let mut configs: BTreeMap<String, std::collections::BTreeSet<String>> = BTreeMap::new();
    let cfg = |r: &FinalRow| format!("{}/{}/{} lr {:e}", r.hidden, r.layers, r.heads, r.lr);
    for r in rows {
        configs.entry(r.arch.clone()).or_default().insert(cfg(r));
    }
    rows.iter()
        .map(|r| {
            let label = if configs[&r.arch].len() == 1 {
                r.arch.clone()
            } else {
                format!("{} {}", r.arch, cfg(r))
            };
            (r.job_id.clone(), label)
        })
        .collect()
}

struct Test {
    set: String,
    group: String,
    a: String,
    b: String,
    result: Result<Welch, stats::Undefined>,
    p_holm: Option<f64>,
}

/// Bars of mean F1 with sd error bars per group and configuration, and the chance level
/// (`chance`, group → F1) as a dashed line across each group.
fn svg_bars(
    title: &str,
    data: &BTreeMap<String, BTreeMap<String, Vec<f64>>>,
    chance: Option<&BTreeMap<String, f64>>,
) -> Result<String> {
    let mut configs: Vec<&String> = data.keys().collect();
    configs.sort_by_key(|c| (arch_rank(c), c.to_string()));
    let mut groups: Vec<String> = data.values().flat_map(|g| g.keys().cloned()).collect();
    groups.sort_by_key(|g| group_rank(g));
    groups.dedup();
    let palette = [
        RGBColor(31, 119, 180),
        RGBColor(255, 127, 14),
        RGBColor(44, 160, 44),
        RGBColor(214, 39, 40),
        RGBColor(148, 103, 189),
        RGBColor(140, 86, 75),
        RGBColor(227, 119, 194),
        RGBColor(127, 127, 127),
        RGBColor(188, 189, 34),
        RGBColor(23, 190, 207),
    ];
    let mut svg = String::new();
    {
        let width = 160 + 120 * groups.len() as u32;
        let root = SVGBackend::with_string(&mut svg, (width.max(520), 360)).into_drawing_area();
        root.fill(&WHITE)?;
        let nb = configs.len().max(1) as f64;
        let mut chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 16))
            .margin(10)
            .x_label_area_size(40)
            .y_label_area_size(50)
            .right_y_label_area_size(0)
            .build_cartesian_2d(0f64..groups.len() as f64, 0f64..1.3f64)?;
        let gl = groups.clone();
        chart
            .configure_mesh()
            .disable_x_mesh()
            .x_labels(groups.len() * 4)
            .x_label_formatter(&|x| {
                let i = (*x - 0.5).round();
                if (x - 0.5 - i).abs() < 1e-6 && i >= 0.0 && (i as usize) < gl.len() {
                    gl[i as usize].clone()
                } else {
                    String::new()
                }
            })
            .y_desc("F1 (final evaluation)")
            .draw()?;
        for (ci, c) in configs.iter().enumerate() {
            let color = palette[ci % palette.len()];
            let w = 0.8 / nb;
            let mut bars = Vec::new();
            let mut errs = Vec::new();
            for (gi, g) in groups.iter().enumerate() {
                let Some(xs) = data[*c].get(g) else { continue };
                let s = query::summarize(xs);
                let x0 = gi as f64 + 0.1 + ci as f64 * w;
                bars.push(Rectangle::new(
                    [(x0, 0.0), (x0 + w * 0.9, s.mean)],
                    color.filled(),
                ));
                if let Some(sd) = s.sd {
                    let xm = x0 + w * 0.45;
                    errs.push(ErrorBar::new_vertical(
                        xm,
                        (s.mean - sd).max(0.0),
                        s.mean,
                        (s.mean + sd).min(1.05),
                        BLACK.filled(),
                        6,
                    ));
                }
            }
            chart
                .draw_series(bars)?
                .label(c.to_string())
                .legend(move |(x, y)| {
                    Rectangle::new([(x, y - 5), (x + 10, y + 5)], color.filled())
                });
            chart.draw_series(errs)?;
        }
        if let Some(chance) = chance {
            let lines: Vec<_> = groups
                .iter()
                .enumerate()
                .filter_map(|(gi, g)| {
                    let y = *chance.get(g)?;
                    let x = gi as f64;
                    Some(plotters::element::DashedPathElement::new(
                        vec![(x + 0.05, y), (x + 0.95, y)],
                        6,
                        4,
                        BLACK.stroke_width(2),
                    ))
                })
                .collect();
            if !lines.is_empty() {
                chart
                    .draw_series(lines)?
                    .label(ALWAYS_TRUE)
                    .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 10, y)], BLACK));
            }
        }
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .position(SeriesLabelPosition::UpperRight)
            .draw()?;
        root.present()?;
    }
    Ok(svg)
}

/// The paper's comparisons that this data can answer: (set, group, a, b, why).
fn paper_comparisons(data: &Data) -> Vec<(String, String, String, String, &'static str)> {
    let has = |set: &str, c: &str| data.get(set).is_some_and(|m| m.contains_key(c));
    let mut out = Vec::new();
    let st = "spatio-temporal".to_string();
    let mut push = |set: &str, group: String, a: &str, b: &str, why: &'static str| {
        if has(set, a) && has(set, b) {
            out.push((set.to_string(), group, a.to_string(), b.to_string(), why));
        }
    };
    push(
        "random",
        st.clone(),
        "transformer_ut",
        "transformer_ut_wa",
        "paper: UT-WA is worse than UT on spatio-temporal (p = 2.38e-10)",
    );
    for s in ["3", "4", "5"] {
        for (x, y) in [
            ("transformer_ut_wa", "transformer_ut"),
            ("transformer_sft_wa", "transformer_sft"),
            ("transformer_tft_wa", "transformer_tft"),
        ] {
            push(
                s,
                s.to_string(),
                x,
                y,
                "paper: WA vs non-WA on systematic splits 3–5 (p < 1e-4)",
            );
        }
    }
    for x in ["transformer_ut", "transformer_tft"] {
        push(
            "random",
            st.clone(),
            x,
            "transformer_sft",
            "paper: UT/TFT beat SFT on spatio-temporal",
        );
    }
    for x in ["transformer_ut", "transformer_tft"] {
        for y in ["lstm_flat", "lstm_factored"] {
            push(
                "random",
                st.clone(),
                x,
                y,
                "paper: Transformers beat LSTMs on spatio-temporal",
            );
        }
    }
    out
}

fn fmt_p(p: Option<f64>) -> String {
    match p {
        Some(p) if p < 1e-3 => format!("{p:.2e}"),
        Some(p) => format!("{p:.3}"),
        None => "undefined".into(),
    }
}

pub async fn run(a: &ReportArgs) -> Result<String> {
    let st = Store::open_reader(&a.db.db).await?;
    let rows = query::final_rows(&st, a.sweep.as_deref()).await?;
    if rows.is_empty() {
        bail!(
            "no results{} in {}",
            a.sweep
                .as_ref()
                .map(|s| format!(" for sweep {s}"))
                .unwrap_or_default(),
            a.db.db.display()
        );
    }
    let chance = query::always_true_f1(&st, a.sweep.as_deref(), &rows).await?;
    let labels = label_rows(&rows);
    let mut data: Data = BTreeMap::new();
    let mut collapsed: BTreeMap<String, std::collections::BTreeSet<String>> = BTreeMap::new();
    for r in &rows {
        let l = labels[&r.job_id].clone();
        data.entry(r.test_set.clone())
            .or_default()
            .entry(l.clone())
            .or_default()
            .entry(r.category.clone())
            .or_default()
            .push(r.f1);
        if r.status == crate::store::JobStatus::Collapsed.as_str() {
            collapsed.entry(l).or_default().insert(r.job_id.clone());
        }
    }
    let mut sets: Vec<String> = data.keys().cloned().collect();
    sets.sort_by_key(|s| set_rank(s));

    // Pairwise tests, one Holm family.
    let mut tests = Vec::new();
    for set in &sets {
        let m = &data[set];
        let mut configs: Vec<&String> = m.keys().collect();
        configs.sort_by_key(|c| (arch_rank(c), c.to_string()));
        let mut groups: Vec<String> = m.values().flat_map(|g| g.keys().cloned()).collect();
        groups.sort_by_key(|g| group_rank(g));
        groups.dedup();
        for g in &groups {
            for i in 0..configs.len() {
                for j in i + 1..configs.len() {
                    let (Some(x), Some(y)) = (m[configs[i]].get(g), m[configs[j]].get(g)) else {
                        continue;
                    };
                    tests.push(Test {
                        set: set.clone(),
                        group: g.clone(),
                        a: configs[i].clone(),
                        b: configs[j].clone(),
                        result: stats::welch(x, y),
                        p_holm: None,
                    });
                }
            }
        }
    }
    let adj = stats::holm(
        &tests
            .iter()
            .map(|t| t.result.as_ref().ok().map(|w| w.p))
            .collect::<Vec<_>>(),
    );
    for (t, p) in tests.iter_mut().zip(adj) {
        t.p_holm = p;
    }
    let find = |set: &str, g: &str, x: &str, y: &str| {
        tests.iter().find(|t| {
            t.set == set && t.group == g && ((t.a == x && t.b == y) || (t.a == y && t.b == x))
        })
    };

    let mut md = String::new();
    let mut html = String::new();
    let title = format!(
        "groundlab report: {}",
        a.sweep.as_deref().unwrap_or("all sweeps")
    );
    let _ = writeln!(md, "# {title}\n");
    let _ = writeln!(html, "<!DOCTYPE html><html lang=\"en\"><head><meta charset=\"utf-8\"><title>{}</title><style>{CSS}</style></head><body><h1>{}</h1>", escape(&title), escape(&title));
    let n_jobs: std::collections::BTreeSet<&String> = rows.iter().map(|r| &r.job_id).collect();
    let intro = format!("{} runs from {}; F1 of each run's final evaluation. Groups are macro F1 per category (NaN counted as 0), or per systematic set. Tests: two-sided Welch t-tests, Holm–Bonferroni adjusted across all {} pairwise comparisons of this report; effect size Hedges' g. The last row of each table, \"{ALWAYS_TRUE}\", is the F1 of answering true to every pair of the same test sets: the level a run must beat (a run that always answers false scores 0).", n_jobs.len(), a.db.db.display(), tests.len());
    let _ = writeln!(md, "{intro}\n");
    let _ = writeln!(html, "<p>{}</p>", escape(&intro));

    // Warnings.
    let mut warnings = Vec::new();
    for set in &sets {
        for (c, groups) in &data[set] {
            let n = groups.values().map(Vec::len).max().unwrap_or(0);
            if n < 5 {
                warnings.push(format!(
                    "{c} on {set}: n = {n} < 5 runs; tests have little power"
                ));
            }
        }
    }
    warnings.sort();
    warnings.dedup();
    for (c, jobs) in &collapsed {
        warnings.push(format!("{c}: {} run(s) collapsed (predict no positive on any test description; counted as F1 0)", jobs.len()));
    }
    if !warnings.is_empty() {
        let _ = writeln!(md, "## Warnings\n");
        let _ = writeln!(html, "<h2>Warnings</h2><ul class=\"warn\">");
        for w in &warnings {
            let _ = writeln!(md, "- {w}");
            let _ = writeln!(html, "<li>{}</li>", escape(w));
        }
        let _ = writeln!(md);
        let _ = writeln!(html, "</ul>");
    }

    // A pipeline's choice of configurations, with its rule.
    let sel = crate::pipeline::selections(&st, a.sweep.as_deref()).await?;
    if !sel.is_empty() {
        let _ = writeln!(md, "## Selected configurations\n");
        let _ = writeln!(html, "<h2>Selected configurations</h2>");
        let mut rules: Vec<(&str, &str, &str)> = sel
            .iter()
            .map(|s| (s.sweep.as_str(), s.source.as_str(), s.rule.as_str()))
            .collect();
        rules.dedup();
        for (sw, src, rule) in rules {
            let line = format!("{sw}: chosen from {src} by the rule: {rule}.");
            let _ = writeln!(md, "{line}\n");
            let _ = writeln!(html, "<p>{}</p>", escape(&line));
        }
        let _ = writeln!(
            md,
            "| sweep | architecture | configuration | score | n |\n|---|---|---|---|---|"
        );
        let _ = writeln!(html, "<table><tr><th>sweep</th><th>architecture</th><th>configuration</th><th>score</th><th>n</th></tr>");
        for s in &sel {
            let cells = [
                s.sweep.clone(),
                s.arch.clone(),
                s.config.clone(),
                format!("{:.4}", s.score),
                s.n.to_string(),
            ];
            row(&mut md, &mut html, &cells);
        }
        let _ = writeln!(md);
        let _ = writeln!(html, "</table>");
    }

    // Figures and tables per test set; systematic sets share one figure.
    let systematic: Vec<&String> = sets
        .iter()
        .filter(|s| s.chars().all(|c| c.is_ascii_digit()))
        .collect();
    let mut figures = 0;
    let mut figure = |md: &mut String,
                      html: &mut String,
                      name: &str,
                      title: &str,
                      d: &BTreeMap<String, BTreeMap<String, Vec<f64>>>,
                      chance: Option<&BTreeMap<String, f64>>|
     -> Result<()> {
        figures += 1;
        let svg = svg_bars(title, d, chance)?;
        let file = format!("figure_{figures}_{name}.svg");
        write_atomic(&a.out.join(&file), svg.as_bytes())?;
        let _ = writeln!(md, "![{title}]({file})\n");
        let body = svg.trim_start_matches(|c| c != '<');
        let body = if body.starts_with("<?xml") {
            &body[body.find("?>").map_or(0, |i| i + 2)..]
        } else {
            body
        };
        let _ = writeln!(
            html,
            "<figure>{}<figcaption>{}</figcaption></figure>",
            body.trim(),
            escape(title)
        );
        Ok(())
    };
    std::fs::create_dir_all(&a.out)
        .with_context(|| format!("cannot create {}", a.out.display()))?;
    for set in &sets {
        if systematic.contains(&set) {
            continue;
        }
        let t = set_title(set);
        let _ = writeln!(md, "## {t}\n");
        let _ = writeln!(html, "<h2>{}</h2>", escape(&t));
        figure(
            &mut md,
            &mut html,
            set,
            &t,
            &data[set],
            chance.get(set.as_str()),
        )?;
        table(&mut md, &mut html, &data[set], chance.get(set.as_str()));
    }
    if !systematic.is_empty() {
        let t = "Systematic split: the five test sets".to_string();
        let mut merged: BTreeMap<String, BTreeMap<String, Vec<f64>>> = BTreeMap::new();
        let mut merged_chance: BTreeMap<String, f64> = BTreeMap::new();
        for s in &systematic {
            if let Some(c) = chance.get(s.as_str()) {
                merged_chance.extend(c.iter().map(|(k, v)| (k.clone(), *v)));
            }
            for (c, g) in &data[*s] {
                for (k, v) in g {
                    merged
                        .entry(c.clone())
                        .or_default()
                        .insert(k.clone(), v.clone());
                }
            }
        }
        let _ = writeln!(md, "## {t}\n");
        let _ = writeln!(html, "<h2>{}</h2>", escape(&t));
        figure(
            &mut md,
            &mut html,
            "systematic",
            &t,
            &merged,
            Some(&merged_chance),
        )?;
        table(&mut md, &mut html, &merged, Some(&merged_chance));
    }

    // Pairwise matrices.
    let _ = writeln!(
        md,
        "## Pairwise tests (Holm-adjusted p, Hedges' g of row vs column)\n"
    );
    let _ = writeln!(html, "<h2>Pairwise tests</h2><p>Holm-adjusted p-values; in brackets Hedges' g of the row against the column.</p>");
    for set in &sets {
        let m = &data[set];
        let mut configs: Vec<&String> = m.keys().collect();
        configs.sort_by_key(|c| (arch_rank(c), c.to_string()));
        if configs.len() < 2 {
            continue;
        }
        let mut groups: Vec<String> = m.values().flat_map(|g| g.keys().cloned()).collect();
        groups.sort_by_key(|g| group_rank(g));
        groups.dedup();
        for g in &groups {
            let head = format!("{set} / {g}");
            let _ = writeln!(md, "**{head}**\n");
            let _ = write!(md, "| |");
            let _ = write!(
                html,
                "<table class=\"matrix\"><caption>{}</caption><tr><th></th>",
                escape(&head)
            );
            for c in &configs[1..] {
                let _ = write!(md, " {c} |");
                let _ = write!(html, "<th>{}</th>", escape(c));
            }
            let _ = writeln!(md, "\n|---|{}", "---|".repeat(configs.len() - 1));
            let _ = writeln!(html, "</tr>");
            for (i, r) in configs[..configs.len() - 1].iter().enumerate() {
                let _ = write!(md, "| {r} |");
                let _ = write!(html, "<tr><th>{}</th>", escape(r));
                for (j, c) in configs[1..].iter().enumerate() {
                    let cell = if j < i {
                        String::new()
                    } else {
                        match find(set, g, r, c) {
                            Some(t) => match &t.result {
                                Ok(w) => {
                                    let sign = if &t.a == *r { 1.0 } else { -1.0 };
                                    let gtxt = w
                                        .hedges_g
                                        .as_ref()
                                        .map(|g| format!("{:.2}", sign * g))
                                        .unwrap_or_else(|_| "–".into());
                                    format!("{} ({gtxt})", fmt_p(t.p_holm))
                                }
                                Err(_) => "undefined".into(),
                            },
                            None => "–".into(),
                        }
                    };
                    let _ = write!(md, " {cell} |");
                    let _ = write!(html, "<td>{}</td>", escape(&cell));
                }
                let _ = writeln!(md);
                let _ = writeln!(html, "</tr>");
            }
            let _ = writeln!(md);
            let _ = writeln!(html, "</table>");
        }
    }

    // The paper's comparisons.
    let comps = paper_comparisons(&data);
    let _ = writeln!(md, "## The paper's comparisons\n");
    let _ = writeln!(html, "<h2>The paper's comparisons</h2>");
    if comps.is_empty() {
        let _ = writeln!(
            md,
            "None of the paper's comparisons apply to the architectures and test sets here.\n"
        );
        let _ = writeln!(
            html,
            "<p>None of the paper's comparisons apply to the architectures and test sets here.</p>"
        );
    } else {
        let _ = writeln!(md, "| test set | group | A | B | mean A | mean B | A − B [95 % CI] | p (Holm) | Hedges' g | claim |\n|---|---|---|---|---|---|---|---|---|---|");
        let _ = writeln!(html, "<table><tr><th>test set</th><th>group</th><th>A</th><th>B</th><th>mean A</th><th>mean B</th><th>A − B [95 % CI]</th><th>p (Holm)</th><th>Hedges' g</th><th>claim</th></tr>");
        for (set, g, x, y, why) in comps {
            let Some(t) = find(&set, &g, &x, &y) else {
                continue;
            };
            let cells: Vec<String> = match &t.result {
                Ok(w) => {
                    let s = if t.a == x { 1.0 } else { -1.0 };
                    let (ma, mb) = if s > 0.0 {
                        (w.mean_a, w.mean_b)
                    } else {
                        (w.mean_b, w.mean_a)
                    };
                    let (lo, hi) = if s > 0.0 {
                        w.ci95
                    } else {
                        (-w.ci95.1, -w.ci95.0)
                    };
                    vec![
                        set.clone(),
                        g.clone(),
                        x.clone(),
                        y.clone(),
                        format!("{ma:.3}"),
                        format!("{mb:.3}"),
                        format!("{:.3} [{lo:.3}, {hi:.3}]", s * w.diff),
                        fmt_p(t.p_holm),
                        w.hedges_g
                            .as_ref()
                            .map(|g| format!("{:.2}", s * g))
                            .unwrap_or_else(|e| e.to_string()),
                        why.to_string(),
                    ]
                }
                Err(e) => vec![
                    set.clone(),
                    g.clone(),
                    x.clone(),
                    y.clone(),
                    "".into(),
                    "".into(),
                    e.to_string(),
                    "undefined".into(),
                    "".into(),
                    why.to_string(),
                ],
            };
            row(&mut md, &mut html, &cells);
        }
        let _ = writeln!(md);
        let _ = writeln!(html, "</table>");
    }

    // The paper's numbers beside ours.
    let _ = writeln!(md, "## The paper's numbers (10 seeds) beside ours\n");
    let _ = writeln!(html, "<h2>The paper's numbers (10 seeds) beside ours</h2>");
    let _ = writeln!(md, "| what | paper | ours |\n|---|---|---|");
    let _ = writeln!(
        html,
        "<table><tr><th>what</th><th>paper</th><th>ours</th></tr>"
    );
    let pooled = |set: &str, archs: &[&str], g: &str| -> String {
        let xs: Vec<f64> = data
            .get(set)
            .map(|m| {
                m.iter()
                    .filter(|(c, _)| archs.iter().any(|a| c.split(' ').next() == Some(*a)))
                    .filter_map(|(_, gs)| gs.get(g))
                    .flatten()
                    .copied()
                    .collect()
            })
            .unwrap_or_default();
        if xs.is_empty() {
            return "not in this sweep".into();
        }
        let s = query::summarize(&xs);
        format!(
            "{:.3}{} (n = {})",
            s.mean,
            s.sd.map(|d| format!(" ± {d:.3}")).unwrap_or_default(),
            s.n
        )
    };
    let tr = [
        "transformer_ut",
        "transformer_ut_wa",
        "transformer_tft",
        "transformer_tft_wa",
    ];
    let rows_paper: Vec<(String, &str, String)> = vec![
        (
            "random split, UT/TFT ± WA, basic".into(),
            "1.00 ± 0.003",
            pooled("random", &tr, "basic"),
        ),
        (
            "random split, UT/TFT ± WA, spatial".into(),
            "0.96 ± 0.020",
            pooled("random", &tr, "spatial"),
        ),
        (
            "random split, UT/TFT ± WA, temporal".into(),
            "0.96 ± 0.009",
            pooled("random", &tr, "temporal"),
        ),
        (
            "random split, UT/TFT ± WA, spatio-temporal".into(),
            "0.89 ± 0.027",
            pooled("random", &tr, "spatio-temporal"),
        ),
        (
            "random split, SFT ± WA, spatio-temporal".into(),
            "0.75 ± 0.020",
            pooled(
                "random",
                &["transformer_sft", "transformer_sft_wa"],
                "spatio-temporal",
            ),
        ),
        (
            "random split, LSTMs, spatio-temporal".into(),
            "0.80 ± 0.019",
            pooled("random", &["lstm_flat", "lstm_factored"], "spatio-temporal"),
        ),
    ];
    for (what, paper, ours) in rows_paper {
        let _ = writeln!(md, "| {what} | {paper} | {ours} |");
        let _ = writeln!(
            html,
            "<tr><td>{}</td><td>{}</td><td>{}</td></tr>",
            escape(&what),
            escape(paper),
            escape(&ours)
        );
    }
    let wa_delta = |set: &str, x: &str, y: &str| -> String {
        let get = |c: &str| {
            data.get(set)
                .and_then(|m| m.get(c))
                .and_then(|g| g.get(set))
                .map(|v| stats::mean(v))
        };
        match (get(x), get(y)) {
            (Some(a), Some(b)) => format!("{:+.2}", a - b),
            _ => "not in this sweep".into(),
        }
    };
    for (set, paper) in [
        ("3", "−0.14 / −0.15 / −0.20"),
        ("5", "+0.71 / +0.45 / +0.52"),
    ] {
        let ours = ["ut", "sft", "tft"]
            .map(|m| {
                wa_delta(
                    set,
                    &format!("transformer_{m}_wa"),
                    &format!("transformer_{m}"),
                )
            })
            .join(" / ");
        let what = format!("systematic split {set}: WA − non-WA (UT / SFT / TFT)");
        let _ = writeln!(md, "| {what} | {paper} | {ours} |");
        let _ = writeln!(
            html,
            "<tr><td>{}</td><td>{}</td><td>{}</td></tr>",
            escape(&what),
            escape(paper),
            escape(&ours)
        );
    }
    let _ = writeln!(md);
    let _ = writeln!(html, "</table></body></html>");
    write_atomic(&a.out.join("report.md"), md.as_bytes())?;
    write_atomic(&a.out.join("report.html"), html.as_bytes())?;
    Ok(format!(
        "wrote {} and {} ({} figures, {} tests)\n",
        a.out.join("report.md").display(),
        a.out.join("report.html").display(),
        figures,
        tests.len()
    ))
}

/// Mean ± sd (n) per configuration and group, and last the F1 of answering "true" to every
/// pair of the same test sets (`chance`, group → F1).
fn table(
    md: &mut String,
    html: &mut String,
    d: &BTreeMap<String, BTreeMap<String, Vec<f64>>>,
    chance: Option<&BTreeMap<String, f64>>,
) {
    let mut configs: Vec<&String> = d.keys().collect();
    configs.sort_by_key(|c| (arch_rank(c), c.to_string()));
    let mut groups: Vec<String> = d.values().flat_map(|g| g.keys().cloned()).collect();
    groups.sort_by_key(|g| group_rank(g));
    groups.dedup();
    let _ = writeln!(
        md,
        "| configuration | {} |\n|---|{}",
        groups.join(" | "),
        "---|".repeat(groups.len())
    );
    let _ = write!(html, "<table><tr><th>configuration</th>");
    for g in &groups {
        let _ = write!(html, "<th>{}</th>", escape(g));
    }
    let _ = writeln!(html, "</tr>");
    for c in configs {
        let cells: Vec<String> = groups
            .iter()
            .map(|g| match d[c].get(g) {
                Some(xs) => {
                    let s = query::summarize(xs);
                    format!(
                        "{:.3}{} ({})",
                        s.mean,
                        s.sd.map(|x| format!(" ± {x:.3}")).unwrap_or_default(),
                        s.n
                    )
                }
                None => "–".into(),
            })
            .collect();
        labelled_row(md, html, c, &cells);
    }
    if let Some(chance) = chance {
        let cells: Vec<String> = groups
            .iter()
            .map(|g| chance.get(g).map_or("–".into(), |x| format!("{x:.3}")))
            .collect();
        labelled_row(md, html, ALWAYS_TRUE, &cells);
    }
    let _ = writeln!(md);
    let _ = writeln!(html, "</table>");
}

/// One table row in both documents, its first cell a header.
fn labelled_row(md: &mut String, html: &mut String, label: &str, cells: &[String]) {
    let _ = writeln!(md, "| {label} | {} |", cells.join(" | "));
    let tds: String = cells
        .iter()
        .map(|x| format!("<td>{}</td>", escape(x)))
        .collect();
    let _ = writeln!(html, "<tr><th>{}</th>{tds}</tr>", escape(label));
}

/// One table row in both documents.
fn row(md: &mut String, html: &mut String, cells: &[String]) {
    let _ = writeln!(md, "| {} |", cells.join(" | "));
    let tds: String = cells
        .iter()
        .map(|c| format!("<td>{}</td>", escape(c)))
        .collect();
    let _ = writeln!(html, "<tr>{tds}</tr>");
}

fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    Ok(groundlab_shared::atomic::write_atomic(path, bytes)?)
}

const CSS: &str = "body{font-family:system-ui,sans-serif;max-width:1100px;margin:2em auto;padding:0 1em;color:#222}\
table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #ccc;padding:4px 8px;text-align:left;font-size:14px}\
th{background:#f4f4f4}caption{font-weight:600;text-align:left;padding:4px 0}figure{margin:1em 0}\
figcaption{font-size:13px;color:#555}.warn li{color:#8a4b00}";
