//! A pipeline's selections: the configurations read for a stage and the choices recorded.

use super::{JobStatus, Store, StoreError};

/// A job of a sweep with its configuration, its status and its stored result (JSON).
#[derive(sqlx::FromRow)]
pub struct ConfiguredResult {
    pub arch: String,
    pub hidden: i64,
    pub layers: i64,
    pub heads: i64,
    pub lr: f64,
    pub status: JobStatus,
    pub result: Option<String>,
}

/// One architecture's chosen configuration for a stage.
#[derive(sqlx::FromRow)]
pub struct SelectionRow {
    pub sweep: String,
    pub arch: String,
    pub hidden: i64,
    pub layers: i64,
    pub heads: i64,
    pub lr: f64,
    pub score: f64,
    pub n: i64,
    /// The rule's name in the pipeline file.
    pub rule: String,
    pub source: String,
}

impl Store {
    /// Every job of `sweep`, in grid order.
    pub async fn configured_results(
        &self,
        sweep: &str,
    ) -> Result<Vec<ConfiguredResult>, StoreError> {
        sqlx::query_as(
            "SELECT j.arch, j.hidden, j.layers, j.heads, j.lr, j.status, j.result
             FROM jobs j JOIN sweep_jobs s ON s.job_id = j.id WHERE s.sweep = ? ORDER BY s.position",
        )
        .bind(sweep)
        .fetch_all(&self.pool)
        .await
        .map_err(self.sql())
    }

    /// Replaces the selections recorded for `sweep`, in one transaction.
    pub async fn record_selections(
        &self,
        sweep: &str,
        rows: &[SelectionRow],
    ) -> Result<(), StoreError> {
        let sql = self.sql();
        let mut tx = self.pool.begin().await.map_err(&sql)?;
        sqlx::query("DELETE FROM selections WHERE sweep = ?")
            .bind(sweep)
            .execute(&mut *tx)
            .await
            .map_err(&sql)?;
        for r in rows {
            sqlx::query("INSERT INTO selections (sweep, arch, source, rule, hidden, layers, heads, lr, score, n) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?)")
                .bind(&r.sweep).bind(&r.arch).bind(&r.source).bind(&r.rule)
                .bind(r.hidden).bind(r.layers).bind(r.heads).bind(r.lr)
                .bind(r.score).bind(r.n)
                .execute(&mut *tx).await.map_err(&sql)?;
        }
        tx.commit().await.map_err(&sql)?;
        Ok(())
    }

    /// The selections recorded for a sweep (or all), by sweep and architecture.
    pub async fn selections(&self, sweep: Option<&str>) -> Result<Vec<SelectionRow>, StoreError> {
        sqlx::query_as("SELECT sweep, arch, hidden, layers, heads, lr, score, n, rule, source FROM selections WHERE (?1 IS NULL OR sweep = ?1) ORDER BY sweep, arch")
            .bind(sweep)
            .fetch_all(&self.pool)
            .await
            .map_err(self.sql())
    }
}
