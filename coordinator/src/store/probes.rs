//! Timing probes for compute estimates, kept per machine (see [`crate::estimate`]).

use super::{now, Store, StoreError};
use groundlab_shared::run::Probe;
use std::collections::HashMap;

type Probes = HashMap<(String, String), Probe>;

#[derive(sqlx::FromRow)]
struct ProbeRow {
    shape: String,
    workload: String,
    train_ms: f64,
    eval_ms_per_pair: f64,
    eval_pairs: i64,
    rung_pairs: Option<i64>,
    params: i64,
    compute: String,
}

impl Store {
    /// Every probe measured on `machine`, by (shape, workload).
    pub async fn probes(&self, machine: &str) -> Result<Probes, StoreError> {
        let rows: Vec<ProbeRow> = sqlx::query_as(
            "SELECT shape, workload, train_ms, eval_ms_per_pair, eval_pairs, rung_pairs, params, compute
             FROM timing_probes WHERE machine = ?",
        )
        .bind(machine)
        .fetch_all(&self.pool)
        .await
        .map_err(self.sql())?;
        Ok(rows
            .into_iter()
            .map(|r| {
                (
                    (r.shape, r.workload),
                    Probe {
                        train_ms: r.train_ms,
                        eval_ms_per_pair: r.eval_ms_per_pair,
                        eval_pairs: r.eval_pairs as usize,
                        rung_pairs: r.rung_pairs.map(|n| n as usize),
                        params: r.params as usize,
                        compute: r.compute,
                    },
                )
            })
            .collect())
    }

    /// Keeps a probe (replacing an older one of the same key).
    pub async fn record_probe(
        &self,
        machine: &str,
        shape: &str,
        workload: &str,
        p: &Probe,
    ) -> Result<(), StoreError> {
        sqlx::query(
            "INSERT OR REPLACE INTO timing_probes (machine, shape, workload, train_ms,
               eval_ms_per_pair, eval_pairs, rung_pairs, params, compute, measured_at)
             VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
        )
        .bind(machine)
        .bind(shape)
        .bind(workload)
        .bind(p.train_ms)
        .bind(p.eval_ms_per_pair)
        .bind(p.eval_pairs as i64)
        .bind(p.rung_pairs.map(|r| r as i64))
        .bind(p.params as i64)
        .bind(&p.compute)
        .bind(now())
        .execute(&self.pool)
        .await
        .map_err(self.sql())?;
        Ok(())
    }
}
