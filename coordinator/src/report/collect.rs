//! The report's first step: everything it shows, read from the store into plain data.

use crate::pipeline::Selection;
use crate::query::{self, FinalRow};
use crate::store::Store;
use anyhow::{bail, Result};
use std::collections::BTreeMap;
use std::path::Path;

/// What a report is made of: no database handle, so that the analysis is tested on data a
/// test writes by hand.
#[derive(Default)]
pub struct ReportData {
    /// The sweep reported on (`None`: every sweep of the database, pooled as asked).
    pub sweep: Option<String>,
    /// What the report covers, in words (`sweep quick`, `all 2 sweeps, pooled …`).
    pub scope: String,
    /// The database, as the report names it.
    pub source: String,
    /// The final-evaluation F1 of every group of every job.
    pub rows: Vec<FinalRow>,
    /// Test set → group → the F1 of answering true to every pair of the same test sets.
    pub chance: BTreeMap<String, BTreeMap<String, f64>>,
    /// A pipeline's choices of configuration, with their rule.
    pub selections: Vec<Selection>,
    /// Every job's training curve.
    pub curves: Vec<crate::store::CurvePoint>,
    /// Every job's evaluations (each step's group F1s).
    pub evals: Vec<crate::store::EvalPoint>,
    /// (steps, batch size, jobs) of the runs.
    pub budgets: Vec<(i64, i64, i64)>,
    /// A pruned sweep's decisions.
    pub decisions: Vec<crate::store::DecisionRow>,
    /// (steps trained, steps the specs ask for) over the jobs.
    pub steps: (i64, i64),
    /// A sweep with adaptive seeds: its design and what each seed slot holds.
    pub seeds: Option<(crate::adaptive::Design, crate::adaptive::Runs)>,
}

/// Reads the chosen sweep (or all) of the database at `db`; an error where it has no
/// results.
pub async fn collect(db: &Path, chosen: &query::Chosen) -> Result<ReportData> {
    let sweep = chosen.sweep.as_deref();
    let st = Store::open_reader(db).await?;
    let rows = query::final_rows(&st, sweep).await?;
    if rows.is_empty() {
        bail!(
            "no results{} in {}",
            sweep.map(|s| format!(" for sweep {s}")).unwrap_or_default(),
            db.display()
        );
    }
    let seeds = match sweep {
        Some(name) => query::adaptive_state(&st, name).await?,
        None => None,
    };
    Ok(ReportData {
        sweep: sweep.map(String::from),
        seeds,
        scope: chosen.line.clone(),
        source: db.display().to_string(),
        chance: query::always_true_f1(&st, sweep, &rows).await?,
        selections: crate::pipeline::selections(&st, sweep).await?,
        curves: st.curve_points(sweep).await?,
        evals: st.eval_points(sweep).await?,
        budgets: st.budgets(sweep).await?,
        decisions: st.decisions_of(sweep).await?,
        steps: st.steps_trained(sweep).await?,
        rows,
    })
}
