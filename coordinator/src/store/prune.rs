//! What a pruned sweep stores: rung reports, the jobs stopped at a rung, and the pruner's
//! decisions (see [`crate::prune`]).

use super::{now, QueuedJob, Store, StoreError};
use crate::prune::Decision;
use groundlab_shared::run::RungReport;
use sqlx::Row;

/// A job of a sweep stopped at a rung.
#[derive(sqlx::FromRow, Clone, Debug)]
pub struct PrunedRow {
    pub id: String,
    pub arch: String,
    pub rung: Option<i64>,
    pub rung_metric: Option<f64>,
}

/// One stored decision.
#[derive(sqlx::FromRow, Clone, Debug)]
pub struct DecisionRow {
    pub sweep: String,
    pub config: String,
    pub rung: i64,
    pub method: String,
    pub metric: String,
    pub score: f64,
    pub rank: i64,
    pub cohort: i64,
    pub quota: i64,
    pub decision: String,
    /// JSON array of job ids.
    pub jobs: String,
    /// Outside the rule's top: the configuration it was tested against.
    pub bar: Option<String>,
    /// The one-sided Welch p that it scores worse than the bar (`None`: not tested, or
    /// not testable).
    pub p_worse: Option<f64>,
    /// The `evidence` level the decision acted on (`None`: by rank alone).
    pub evidence: Option<f64>,
    /// The one-sided p that the bar's training loss was below the constant predictor's.
    pub bar_p_learned: Option<f64>,
}

impl DecisionRow {
    /// Promoted from outside the rule's top (with `evidence`: not shown worse than its bar).
    pub fn tie(&self) -> bool {
        self.decision == "promoted" && self.rank > self.quota
    }
}

impl Store {
    /// A job's current attempt stopped at the rung at step `rung`: its report is stored and
    /// the job is `pruned` until a promotion queues it again, in one transaction. Like
    /// [`Store::ingest`], a report of another attempt changes nothing (returns false).
    pub async fn record_rung(
        &self,
        job: &str,
        attempt: u32,
        rung: usize,
        r: &RungReport,
        metric: f64,
    ) -> Result<bool, StoreError> {
        let sql = self.sql();
        let mut tx = self.pool.begin().await.map_err(&sql)?;
        let changed = sqlx::query(
            "UPDATE jobs SET status = 'pruned', rung = ?, rung_metric = ?, steps_done = ?,
               worker = NULL, gpu = NULL
             WHERE id = ? AND attempts = ? AND status IN ('running', 'pending')",
        )
        .bind(rung as i64)
        .bind(metric)
        .bind(r.step as i64)
        .bind(job)
        .bind(attempt as i64)
        .execute(&mut *tx)
        .await
        .map_err(&sql)?
        .rows_affected();
        if changed == 0 {
            return Ok(false);
        }
        sqlx::query(
            "INSERT OR REPLACE INTO rung_results
               (job_id, rung, step, loss, mean_f1, by_group, test_size, seconds, at)
             VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
        )
        .bind(job)
        .bind(rung as i64)
        .bind(r.step as i64)
        .bind(r.loss)
        .bind(r.mean_f1)
        .bind(serde_json::to_string(&r.by_group).expect("a map serializes"))
        .bind(r.test_size as i64)
        .bind(r.seconds)
        .bind(now())
        .execute(&mut *tx)
        .await
        .map_err(&sql)?;
        sqlx::query(
            "UPDATE attempts SET ended_at = ?, outcome = 'rung', detail = ?
             WHERE job_id = ? AND attempt = ?",
        )
        .bind(now())
        .bind(format!("stopped at the rung at step {rung}"))
        .bind(job)
        .bind(attempt as i64)
        .execute(&mut *tx)
        .await
        .map_err(&sql)?;
        tx.commit().await.map_err(&sql)?;
        Ok(true)
    }

    /// The pruner's decisions for `sweep`, in one transaction: each replaces the one
    /// before for its configuration and rung; a promotion sends the configuration's
    /// stopped jobs back to `pending`.
    pub async fn record_decisions(
        &self,
        sweep: &str,
        method: &str,
        metric: &str,
        decisions: &[Decision],
    ) -> Result<(), StoreError> {
        let sql = self.sql();
        let t = now();
        let mut tx = self.pool.begin().await.map_err(&sql)?;
        for d in decisions {
            sqlx::query(
                "INSERT OR REPLACE INTO prune_decisions
                   (sweep, config, rung, method, metric, score, rank, cohort, quota, decision, jobs, at,
                    bar, p_worse, evidence, bar_p_learned)
                 VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
            )
            .bind(sweep)
            .bind(&d.config)
            .bind(d.rung as i64)
            .bind(method)
            .bind(metric)
            .bind(d.score)
            .bind(d.rank as i64)
            .bind(d.cohort as i64)
            .bind(d.quota as i64)
            .bind(if d.promoted { "promoted" } else { "pruned" })
            .bind(serde_json::to_string(&d.jobs).expect("ids serialize"))
            .bind(t)
            .bind(&d.bar)
            .bind(d.p_worse)
            .bind(d.evidence)
            .bind(d.bar_p_learned)
            .execute(&mut *tx)
            .await
            .map_err(&sql)?;
            if d.promoted {
                for id in &d.jobs {
                    sqlx::query(
                        "UPDATE jobs SET status = 'pending' WHERE id = ? AND status = 'pruned'",
                    )
                    .bind(id)
                    .execute(&mut *tx)
                    .await
                    .map_err(&sql)?;
                }
            }
        }
        tx.commit().await.map_err(&sql)?;
        Ok(())
    }

    /// Stopped jobs that go on without a new decision (their configuration was promoted
    /// before they reported: a seed added to the grid later): `pending` again.
    pub async fn unpark(&self, ids: &[String]) -> Result<(), StoreError> {
        let sql = self.sql();
        let mut tx = self.pool.begin().await.map_err(&sql)?;
        for id in ids {
            sqlx::query("UPDATE jobs SET status = 'pending' WHERE id = ? AND status = 'pruned'")
                .bind(id)
                .execute(&mut *tx)
                .await
                .map_err(&sql)?;
        }
        tx.commit().await.map_err(&sql)?;
        Ok(())
    }

    /// Every rung report of the sweep's jobs: (job id, rung step, report).
    pub async fn rung_reports(
        &self,
        sweep: &str,
    ) -> Result<Vec<(String, usize, RungReport)>, StoreError> {
        let rows = sqlx::query(
            "SELECT r.job_id, r.rung, r.step, r.loss, r.mean_f1, r.by_group, r.test_size, r.seconds
             FROM rung_results r JOIN sweep_jobs s ON s.job_id = r.job_id
             WHERE s.sweep = ? ORDER BY s.position, r.rung",
        )
        .bind(sweep)
        .fetch_all(&self.pool)
        .await
        .map_err(self.sql())?;
        rows.iter()
            .map(|r| {
                let id: String = r.get(0);
                let by_group =
                    serde_json::from_str(r.get::<&str, _>(5)).map_err(|e| StoreError::Corrupt {
                        path: self.path.display().to_string(),
                        job: id.clone(),
                        detail: format!("rung_results.by_group: {e}"),
                    })?;
                Ok((
                    id,
                    r.get::<i64, _>(1) as usize,
                    RungReport {
                        rung: r.get::<i64, _>(1) as usize,
                        step: r.get::<i64, _>(2) as usize,
                        loss: r.get(3),
                        mean_f1: r.get(4),
                        by_group,
                        test_size: r.get::<i64, _>(6) as usize,
                        seconds: r.get(7),
                    },
                ))
            })
            .collect()
    }

    /// The sweep's stored decisions, by rung and configuration.
    pub async fn decisions(&self, sweep: &str) -> Result<Vec<DecisionRow>, StoreError> {
        self.decisions_of(Some(sweep)).await
    }

    /// The stored decisions of a sweep (`None`: of every sweep), by sweep, rung and rank.
    pub async fn decisions_of(&self, sweep: Option<&str>) -> Result<Vec<DecisionRow>, StoreError> {
        sqlx::query_as(
            "SELECT sweep, config, rung, method, metric, score, rank, cohort, quota, decision, jobs,
                    bar, p_worse, evidence, bar_p_learned
             FROM prune_decisions WHERE ?1 IS NULL OR sweep = ?1 ORDER BY sweep, rung, rank",
        )
        .bind(sweep)
        .fetch_all(&self.pool)
        .await
        .map_err(self.sql())
    }

    /// The sweep's jobs stopped at a rung, to be queued if promoted (not those out on
    /// Slurm).
    pub async fn parked(&self, sweep: &str) -> Result<Vec<QueuedJob>, StoreError> {
        let rows = sqlx::query(
            "SELECT j.id, j.spec, j.attempts, j.crashes, j.arch FROM jobs j
             JOIN sweep_jobs s ON s.job_id = j.id
             WHERE s.sweep = ? AND j.status = 'pruned' ORDER BY s.position",
        )
        .bind(sweep)
        .fetch_all(&self.pool)
        .await
        .map_err(self.sql())?;
        rows.iter().map(|r| self.queued_job(r)).collect()
    }

    /// Steps the sweep's jobs trained, and the steps their specs ask for: (trained, asked).
    pub async fn steps_trained(&self, sweep: Option<&str>) -> Result<(i64, i64), StoreError> {
        sqlx::query_as(
            "SELECT COALESCE(SUM(COALESCE(j.steps_done, 0)), 0),
                    COALESCE(SUM(json_extract(j.spec, '$.steps')), 0)
             FROM jobs j WHERE j.id IN (SELECT job_id FROM sweep_jobs WHERE ?1 IS NULL OR sweep = ?1)",
        )
        .bind(sweep)
        .fetch_one(&self.pool)
        .await
        .map_err(self.sql())
    }

    /// The steps each of the sweep's jobs is known to have trained (at its result, or at
    /// the rung it stopped at).
    pub async fn steps_done(&self, sweep: &str) -> Result<Vec<(String, i64)>, StoreError> {
        sqlx::query_as(
            "SELECT j.id, j.steps_done FROM jobs j JOIN sweep_jobs s ON s.job_id = j.id
             WHERE s.sweep = ? AND j.steps_done IS NOT NULL",
        )
        .bind(sweep)
        .fetch_all(&self.pool)
        .await
        .map_err(self.sql())
    }

    /// The grid file's name and text a sweep was recorded with.
    pub async fn sweep_grid(&self, sweep: &str) -> Result<Option<(String, String)>, StoreError> {
        sqlx::query_as("SELECT grid_path, grid_text FROM sweeps WHERE name = ?")
            .bind(sweep)
            .fetch_optional(&self.pool)
            .await
            .map_err(self.sql())
    }

    /// Every job of the sweep with its status, in grid order.
    pub async fn job_statuses(
        &self,
        sweep: &str,
    ) -> Result<Vec<(String, super::JobStatus)>, StoreError> {
        sqlx::query_as(
            "SELECT j.id, j.status FROM jobs j JOIN sweep_jobs s ON s.job_id = j.id
             WHERE s.sweep = ? ORDER BY s.position",
        )
        .bind(sweep)
        .fetch_all(&self.pool)
        .await
        .map_err(self.sql())
    }

    /// The sweep's jobs stopped at a rung, with where and what they scored.
    pub async fn pruned_jobs(&self, sweep: &str) -> Result<Vec<PrunedRow>, StoreError> {
        sqlx::query_as(
            "SELECT j.id, j.arch, j.rung, j.rung_metric FROM jobs j
             JOIN sweep_jobs s ON s.job_id = j.id
             WHERE s.sweep = ? AND j.status = 'pruned' ORDER BY s.position",
        )
        .bind(sweep)
        .fetch_all(&self.pool)
        .await
        .map_err(self.sql())
    }
}
