//! `coordinator report --out DIR`: `report.md` and a self-contained `report.html` (inline
//! SVG figures drawn with plotters, inline CSS, every text escaped) from the final
//! evaluations of a sweep: F1 per category for every configuration with sd error bars and
//! the chance level as a dashed line (the paper's random-split figure), the five
//! systematic sets, new observations, hard negatives; tables of mean ± sd (n), each closed
//! by the chance level (the F1 of answering true to every pair of the same test sets); per
//! group a matrix of pairwise Welch tests with Holm-adjusted p-values (one family: every
//! pairwise test of the report); the paper's own comparisons;
//! the paper's numbers (docs/spec/EXPERIMENTS.md §8) beside ours; warnings where n < 5 or runs
//! collapsed.
//!
//! Three steps: [`collect`] (the store → plain [`collect::ReportData`]), [`analyse`] (pure:
//! the tests, Holm, the warnings, the paper's comparisons), and the rendering: [`document`]
//! lays the analysis out once, [`markdown`] and [`html`] each render that layout.

pub mod analyse;
pub mod collect;
pub mod document;
pub mod figure;
pub mod html;
pub mod markdown;

use crate::DbArg;
use anyhow::{Context, Result};
use groundlab_shared::atomic::write_atomic;
use std::path::{Path, PathBuf};

#[derive(clap::Args, Debug)]
pub struct ReportArgs {
    #[command(flatten)]
    pub db: DbArg,
    #[command(flatten)]
    pub sweep: crate::query::SweepArg,
    /// Where report.md and report.html go (created if missing). Default:
    /// `reports/<sweep>`, as `sweep` writes it (`reports/all` for `--sweep all`).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// The significance level of every verdict (Holm-adjusted p < α).
    #[arg(long, default_value_t = 0.05)]
    pub alpha: f64,
}

/// Writes the report of a sweep (or all, pooled, when asked) of a database into its `out`;
/// says what it wrote.
pub async fn run(a: &ReportArgs) -> Result<String> {
    let chosen = {
        let st = crate::store::Store::open_reader(&a.db.db).await?;
        crate::query::choose(&st, a.sweep.sweep.as_deref()).await?
    };
    let data = collect::collect(&a.db.db, &chosen).await?;
    let alpha = crate::verdict::check_alpha(a.alpha).map_err(anyhow::Error::msg)?;
    let analysis = analyse::analyse(&data, alpha);
    let doc = document::layout(&data, &analysis)?;
    let out = a
        .out
        .clone()
        .unwrap_or_else(|| Path::new("reports").join(chosen.sweep.as_deref().unwrap_or("all")));
    write(&doc, &out)?;
    Ok(format!(
        "wrote {} and {} ({}; {} figures, {} tests)\n",
        out.join("report.md").display(),
        out.join("report.html").display(),
        chosen.line,
        doc.blocks
            .iter()
            .filter(|b| matches!(b, document::Block::Figure { .. }))
            .count(),
        analysis.tests.len()
    ))
}

/// The figures' SVG files, `report.md` and `report.html`, each written atomically.
fn write(doc: &document::Doc, out: &Path) -> Result<()> {
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    for b in &doc.blocks {
        if let document::Block::Figure { file, svg, .. } = b {
            write_atomic(&out.join(file), svg.as_bytes())?;
        }
    }
    write_atomic(&out.join("report.md"), markdown::render(doc).as_bytes())?;
    write_atomic(&out.join("report.html"), html::render(doc).as_bytes())?;
    Ok(())
}
