//! Timing probes for compute estimates, kept per machine (see [`crate::estimate`]).

use super::{now, Store, StoreError};
use groundlab_shared::run::Probe;
use std::collections::HashMap;

type Probes = HashMap<(String, String), Probe>;

impl Store {
    /// Every probe measured on `machine`, by (shape, workload).
    pub async fn probes(&self, machine: &str) -> Result<Probes, StoreError> {
        let rows: Vec<(String, String, f64, f64, i64, Option<i64>, i64, String)> = sqlx::query_as(
            "SELECT shape, workload, train_ms, eval_ms_per_pair, eval_pairs, rung_pairs, params, compute
             FROM timing_probes WHERE machine = ?",
        )
        .bind(machine)
        .fetch_all(&self.pool)
        .await
        .map_err(self.sql())?;
        Ok(rows
            .into_iter()
            .map(|(s, w, t, e, n, r, p, c)| {
                (
                    (s, w),
                    Probe {
                        train_ms: t,
                        eval_ms_per_pair: e,
                        eval_pairs: n as usize,
                        rung_pairs: r.map(|r| r as usize),
                        params: p as usize,
                        compute: c,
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
