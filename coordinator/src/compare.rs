//! `coordinator compare A B`: two groups of runs, each a selector such as
//! `arch=transformer_ut` or `arch=transformer_ut_wa,lr=1e-4`, compared on one category (or
//! systematic set) of one test set by their final-evaluation F1: Welch's t-test, Hedges' g
//! and the 95 % interval of the difference of means.

use crate::query::{self, FinalRow, Format};
use crate::stats;
use crate::store::Store;
use crate::DbArg;
use anyhow::{bail, Result};
use std::fmt::Write as _;

#[derive(clap::Args, Debug)]
pub struct CompareArgs {
    /// Group A: comma-separated `key=value` filters (keys as in `results --group-by`).
    pub a: String,
    /// Group B.
    pub b: String,
    #[command(flatten)]
    pub db: DbArg,
    #[command(flatten)]
    pub sweep: query::SweepArg,
    /// The category (`basic`, `spatial`, `temporal`, `spatio-temporal`) or systematic set.
    #[arg(long)]
    pub category: String,
    /// The test set (`random`, `1`…`5`, `obs`, `hard_…`).
    #[arg(long, default_value = "random")]
    pub test_set: String,
    /// A text summary, or JSON (CSV gives the text too).
    #[arg(long, value_enum, default_value_t = Format::Table)]
    pub format: Format,
    /// The significance level of the verdict.
    #[arg(long, default_value_t = 0.05)]
    pub alpha: f64,
}

/// A parsed selector: every `key=value` must match.
pub fn parse_selector(s: &str) -> Result<Vec<(String, String)>> {
    let mut out = Vec::new();
    for part in s.split(',').map(str::trim).filter(|p| !p.is_empty()) {
        let Some((k, v)) = part.split_once('=') else {
            bail!("selector `{s}`: `{part}` is not key=value");
        };
        let k = k.trim();
        if !query::GROUP_KEYS.contains(&k) || k == "category" || k == "test_set" {
            bail!(
                "selector `{s}`: unknown key `{k}` (expected one of {}; category and test set have their own options)",
                query::GROUP_KEYS.iter().filter(|k| **k != "category" && **k != "test_set").copied().collect::<Vec<_>>().join(", ")
            );
        }
        out.push((k.to_string(), v.trim().to_string()));
    }
    if out.is_empty() {
        bail!("selector `{s}` is empty");
    }
    Ok(out)
}

fn matches(r: &FinalRow, sel: &[(String, String)]) -> bool {
    sel.iter().all(|(k, v)| {
        let have = r.key(k);
        // Learning rates compare as numbers (`1e-4` = `0.0001`).
        match (have.parse::<f64>(), v.parse::<f64>()) {
            (Ok(x), Ok(y)) if k == "lr" => (x - y).abs() <= 1e-12 * y.abs(),
            _ => &have == v,
        }
    })
}

pub async fn run(a: &CompareArgs) -> Result<String> {
    let sa = parse_selector(&a.a)?;
    let sb = parse_selector(&a.b)?;
    let st = Store::open_reader(&a.db.db).await?;
    let chosen = query::choose(&st, a.sweep.sweep.as_deref()).await?;
    let rows = query::final_rows(&st, chosen.sweep.as_deref()).await?;
    let pick = |sel: &[(String, String)]| -> Vec<f64> {
        rows.iter()
            .filter(|r| r.test_set == a.test_set && r.category == a.category && matches(r, sel))
            .map(|r| r.f1)
            .collect()
    };
    let (xa, xb) = (pick(&sa), pick(&sb));
    if xa.is_empty() || xb.is_empty() {
        let cats: std::collections::BTreeSet<String> = rows
            .iter()
            .filter(|r| r.test_set == a.test_set)
            .map(|r| r.category.clone())
            .collect();
        bail!(
            "no runs for {} on test set `{}`, group `{}` (groups there: {})",
            if xa.is_empty() { &a.a } else { &a.b },
            a.test_set,
            a.category,
            cats.into_iter().collect::<Vec<_>>().join(", ")
        );
    }
    let alpha = crate::verdict::check_alpha(a.alpha).map_err(anyhow::Error::msg)?;
    let w = stats::welch(&xa, &xb);
    // One test, no family to adjust for.
    let verdict = crate::verdict::judge(&w, None, None, alpha);
    let mut out = String::new();
    match a.format {
        Format::Json => {
            let v = serde_json::json!({
                "sweep": chosen.sweep, "scope": chosen.line,
                "a": a.a, "b": a.b, "test_set": a.test_set, "category": a.category,
                "n_a": xa.len(), "n_b": xb.len(),
                "mean_a": stats::mean(&xa), "mean_b": stats::mean(&xb),
                "welch": w.as_ref().ok(),
                "undefined": w.as_ref().err().map(|e| e.0.clone()),
                "alpha": alpha,
                "verdict": verdict.word(),
                "verdict_explained": verdict.explained(),
            });
            out = serde_json::to_string_pretty(&v)?;
            out.push('\n');
        }
        Format::Table | Format::Csv => {
            let sd = |x: &[f64]| {
                if x.len() > 1 {
                    format!(" ± {:.4}", stats::variance(x).sqrt())
                } else {
                    String::new()
                }
            };
            let _ = writeln!(out, "{}", chosen.line);
            let _ = writeln!(out, "{} on {}:", a.category, a.test_set);
            let _ = writeln!(
                out,
                "  A {}: {:.4}{} (n = {})",
                a.a,
                stats::mean(&xa),
                sd(&xa),
                xa.len()
            );
            let _ = writeln!(
                out,
                "  B {}: {:.4}{} (n = {})",
                a.b,
                stats::mean(&xb),
                sd(&xb),
                xb.len()
            );
            match &w {
                Ok(w) => {
                    let _ = writeln!(
                        out,
                        "  Welch: t = {:.4}, df = {:.2}, p = {:.3e} (two-sided)",
                        w.t, w.df, w.p
                    );
                    let _ = writeln!(
                        out,
                        "  difference A − B = {:.4}, 95 % CI [{:.4}, {:.4}]",
                        w.diff, w.ci95.0, w.ci95.1
                    );
                    match &w.hedges_g {
                        Ok(g) => {
                            let (lo, hi) = stats::hedges_g_ci(*g, w.n_a, w.n_b);
                            let _ =
                                writeln!(out, "  Hedges' g = {g:.3}, 95 % CI [{lo:.3}, {hi:.3}]");
                        }
                        Err(e) => {
                            let _ = writeln!(out, "  Hedges' g {e}");
                        }
                    }
                    if xa.len() < 5 || xb.len() < 5 {
                        let _ = writeln!(
                            out,
                            "  warning: n < 5 in a group; the test has little power"
                        );
                    }
                }
                Err(e) => {
                    let _ = writeln!(out, "  Welch's test is {e}");
                }
            }
            let _ = writeln!(out, "  verdict at α = {alpha}: {}", verdict.explained());
        }
    }
    Ok(out)
}
