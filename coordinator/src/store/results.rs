//! The read side's queries: final evaluations, description counts, job status, and the
//! tables `export` writes. The commands that shape them into text are in `query.rs`.

use super::{Store, StoreError};
use serde::Serialize;
use sqlx::Row;

/// One final-evaluation F1 of one job.
#[derive(Clone, Debug, Serialize, sqlx::FromRow)]
pub struct FinalRow {
    pub job_id: String,
    pub sweep: String,
    pub arch: String,
    pub hidden: i64,
    pub layers: i64,
    pub heads: i64,
    pub lr: f64,
    pub split: String,
    pub seed_slot: i64,
    pub condition: i64,
    pub status: String,
    pub test_set: String,
    pub category: String,
    pub f1: f64,
}

/// A job of a sweep with its configuration, seed slot and status.
#[derive(Clone, Debug, sqlx::FromRow)]
pub struct SeedJob {
    pub id: String,
    pub arch: String,
    pub hidden: i64,
    pub layers: i64,
    pub heads: i64,
    pub lr: f64,
    pub seed_slot: i64,
    pub status: super::JobStatus,
}

/// One point of a job's training curve: the mean loss of the window ending at `step`.
#[derive(Clone, Debug, PartialEq, sqlx::FromRow)]
pub struct CurvePoint {
    pub job_id: String,
    pub step: i64,
    pub loss: f64,
}

/// A group's F1 in one of a job's evaluations (not only the final one).
#[derive(Clone, Debug, PartialEq, sqlx::FromRow)]
pub struct EvalPoint {
    pub job_id: String,
    pub step: i64,
    pub test_set: String,
    pub category: String,
    pub f1: f64,
}

/// A description's positives and negatives in a job's final evaluation of a test set.
#[derive(sqlx::FromRow)]
pub struct DescriptionCount {
    pub job_id: String,
    pub test_set: String,
    pub category: String,
    pub n_pos: i64,
    pub n_neg: i64,
}

/// How many jobs of a sweep have a status, with their attempts and crashes.
#[derive(sqlx::FromRow)]
pub struct StatusCount {
    pub sweep: String,
    pub status: String,
    pub jobs: i64,
    pub attempts: i64,
    pub crashes: i64,
}

/// A Slurm submission that has not ended.
#[derive(sqlx::FromRow)]
pub struct OpenSubmission {
    pub job_name: String,
    pub dir: String,
    pub trials: i64,
    pub held: i64,
    pub arrays: Option<String>,
}

/// A running job and where it runs (a local worker, or a Slurm array task).
#[derive(sqlx::FromRow)]
pub struct RunningJob {
    pub id: String,
    pub arch: String,
    pub worker: Option<i64>,
    /// The GPU of a GPU worker.
    pub gpu: Option<i64>,
    pub attempts: i64,
    pub array_id: Option<String>,
    pub task: Option<i64>,
}

/// A job that ended in `error`, `failed` or `collapsed`, with its reason.
#[derive(sqlx::FromRow)]
pub struct UnsuccessfulJob {
    pub id: String,
    pub arch: String,
    pub status: String,
    pub reason: Option<String>,
}

/// The tables `export` writes, each joined to its sweep's jobs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Table {
    Sweeps,
    Jobs,
    Groups,
    Descriptions,
    Curves,
    Slurm,
    Rungs,
    Decisions,
}

impl Store {
    /// The F1 of every group of every job's last evaluation.
    /// Every job of `sweep` with its configuration and status, in grid order.
    pub async fn seed_jobs(&self, sweep: &str) -> Result<Vec<SeedJob>, StoreError> {
        sqlx::query_as(
            "SELECT j.id, j.arch, j.hidden, j.layers, j.heads, j.lr, j.seed_slot, j.status
             FROM jobs j JOIN sweep_jobs s ON s.job_id = j.id WHERE s.sweep = ? ORDER BY s.position",
        )
        .bind(sweep)
        .fetch_all(&self.pool)
        .await
        .map_err(self.sql())
    }

    pub async fn final_rows(&self, sweep: Option<&str>) -> Result<Vec<FinalRow>, StoreError> {
        sqlx::query_as(
            "SELECT j.id AS job_id, s.sweep, j.arch, j.hidden, j.layers, j.heads, j.lr, j.split, j.seed_slot,
                    s.condition, j.status, g.test_set, g.grp AS category, g.f1
             FROM group_results g
             JOIN jobs j ON j.id = g.job_id
             JOIN sweep_jobs s ON s.job_id = j.id
             WHERE (?1 IS NULL OR s.sweep = ?1)
               AND g.step = (SELECT MAX(step) FROM group_results g2 WHERE g2.job_id = g.job_id)
             ORDER BY s.sweep, s.position, g.test_set, g.grp",
        )
        .bind(sweep)
        .fetch_all(&self.pool)
        .await
        .map_err(self.sql())
    }

    /// The training budgets of a sweep's jobs (or all): each distinct (steps, batch size)
    /// and how many jobs have it.
    pub async fn budgets(&self, sweep: Option<&str>) -> Result<Vec<(i64, i64, i64)>, StoreError> {
        sqlx::query_as(
            "SELECT j.spec ->> '$.steps' AS steps, j.spec ->> '$.batch_size' AS batch, COUNT(DISTINCT j.id)
             FROM jobs j JOIN sweep_jobs s ON s.job_id = j.id
             WHERE (?1 IS NULL OR s.sweep = ?1) GROUP BY steps, batch ORDER BY steps, batch",
        )
        .bind(sweep)
        .fetch_all(&self.pool)
        .await
        .map_err(self.sql())
    }

    /// The training curves of a sweep's jobs (or all), by job and step.
    pub async fn curve_points(&self, sweep: Option<&str>) -> Result<Vec<CurvePoint>, StoreError> {
        sqlx::query_as(
            "SELECT DISTINCT c.job_id, c.step, c.loss FROM curves c
             JOIN sweep_jobs s ON s.job_id = c.job_id
             WHERE (?1 IS NULL OR s.sweep = ?1) ORDER BY c.job_id, c.step",
        )
        .bind(sweep)
        .fetch_all(&self.pool)
        .await
        .map_err(self.sql())
    }

    /// Every evaluation's group F1s of a sweep's jobs (or all), by job and step.
    pub async fn eval_points(&self, sweep: Option<&str>) -> Result<Vec<EvalPoint>, StoreError> {
        sqlx::query_as(
            "SELECT DISTINCT g.job_id, g.step, g.test_set, g.grp AS category, g.f1
             FROM group_results g JOIN sweep_jobs s ON s.job_id = g.job_id
             WHERE (?1 IS NULL OR s.sweep = ?1) ORDER BY g.job_id, g.step",
        )
        .bind(sweep)
        .fetch_all(&self.pool)
        .await
        .map_err(self.sql())
    }

    /// Every description's counts in the final evaluations of a sweep's jobs (or all).
    pub async fn final_description_counts(
        &self,
        sweep: Option<&str>,
    ) -> Result<Vec<DescriptionCount>, StoreError> {
        sqlx::query_as(
            "SELECT d.job_id, d.test_set, d.category, d.n_pos, d.n_neg
             FROM description_results d
             WHERE d.job_id IN (SELECT job_id FROM sweep_jobs WHERE ?1 IS NULL OR sweep = ?1)
               AND d.step = (SELECT MAX(step) FROM group_results g WHERE g.job_id = d.job_id)",
        )
        .bind(sweep)
        .fetch_all(&self.pool)
        .await
        .map_err(self.sql())
    }

    /// The names of the sweeps, the most recently run (registered) first.
    pub async fn sweeps_by_recency(&self) -> Result<Vec<String>, StoreError> {
        sqlx::query_scalar(
            "SELECT name FROM sweeps ORDER BY updated_at DESC, created_at DESC, name",
        )
        .fetch_all(&self.pool)
        .await
        .map_err(self.sql())
    }

    /// Job counts per sweep (or one) and status.
    pub async fn status_counts(&self, sweep: Option<&str>) -> Result<Vec<StatusCount>, StoreError> {
        sqlx::query_as(
            "SELECT s.sweep, j.status, COUNT(*) AS jobs, SUM(j.attempts) AS attempts,
                    SUM(j.crashes) AS crashes
             FROM sweep_jobs s JOIN jobs j ON j.id = s.job_id
             WHERE (?1 IS NULL OR s.sweep = ?1)
             GROUP BY s.sweep, j.status ORDER BY s.sweep",
        )
        .bind(sweep)
        .fetch_all(&self.pool)
        .await
        .map_err(self.sql())
    }

    /// A sweep's Slurm submissions that have not ended.
    pub async fn open_submissions(&self, sweep: &str) -> Result<Vec<OpenSubmission>, StoreError> {
        sqlx::query_as(
            "SELECT s.job_name, s.dir, s.trials,
               (SELECT COUNT(*) FROM slurm_held h WHERE h.submission = s.id) AS held,
               (SELECT group_concat(a.array_id, ', ') FROM slurm_arrays a WHERE a.submission = s.id) AS arrays
             FROM slurm_submissions s WHERE s.sweep = ? AND s.state != 'ended' ORDER BY s.id",
        )
        .bind(sweep)
        .fetch_all(&self.pool)
        .await
        .map_err(self.sql())
    }

    /// A sweep's running jobs, in grid order.
    pub async fn running_jobs(&self, sweep: &str) -> Result<Vec<RunningJob>, StoreError> {
        sqlx::query_as(
            "SELECT j.id, j.arch, j.worker, j.gpu, j.attempts, h.array_id, h.task FROM jobs j
             JOIN sweep_jobs s ON s.job_id = j.id
             LEFT JOIN slurm_held h ON h.job_id = j.id
             WHERE s.sweep = ? AND j.status = 'running' ORDER BY s.position",
        )
        .bind(sweep)
        .fetch_all(&self.pool)
        .await
        .map_err(self.sql())
    }

    /// A sweep's jobs that ended in `error`, `failed` or `collapsed`, in grid order.
    pub async fn unsuccessful_jobs(&self, sweep: &str) -> Result<Vec<UnsuccessfulJob>, StoreError> {
        sqlx::query_as(
            "SELECT j.id, j.arch, j.status, j.reason FROM jobs j JOIN sweep_jobs s ON s.job_id = j.id
             WHERE s.sweep = ? AND j.status IN ('error', 'failed', 'collapsed') ORDER BY s.position",
        )
        .bind(sweep)
        .fetch_all(&self.pool)
        .await
        .map_err(self.sql())
    }

    /// How many trials of a sweep (or all) are held by Slurm submissions.
    pub async fn held_trials(&self, sweep: Option<&str>) -> Result<i64, StoreError> {
        sqlx::query_scalar("SELECT COUNT(*) FROM slurm_held WHERE ?1 IS NULL OR sweep = ?1")
            .bind(sweep)
            .fetch_one(&self.pool)
            .await
            .map_err(self.sql())
    }

    /// A job's status, if the database has the job.
    pub async fn job_status(&self, id: &str) -> Result<Option<super::JobStatus>, StoreError> {
        sqlx::query_scalar("SELECT status FROM jobs WHERE id = ?")
            .bind(id)
            .fetch_optional(&self.pool)
            .await
            .map_err(self.sql())
    }

    /// One table of a sweep (or all): its column names and its rows as JSON values.
    pub async fn table(
        &self,
        sweep: Option<&str>,
        table: Table,
    ) -> Result<(&'static [&'static str], Vec<Vec<serde_json::Value>>), StoreError> {
        let (cols, sql) = export_sql(table);
        let rows = sqlx::query(sql)
            .bind(sweep)
            .fetch_all(&self.pool)
            .await
            .map_err(self.sql())?;
        let value = |r: &sqlx::sqlite::SqliteRow, i: usize| -> serde_json::Value {
            use sqlx::ValueRef;
            let raw = r.try_get_raw(i).expect("column index in range");
            if raw.is_null() {
                return serde_json::Value::Null;
            }
            if let Ok(v) = r.try_get::<i64, _>(i) {
                return v.into();
            }
            if let Ok(v) = r.try_get::<f64, _>(i) {
                return v.into();
            }
            r.try_get::<String, _>(i)
                .map(Into::into)
                .unwrap_or(serde_json::Value::Null)
        };
        Ok((
            cols,
            rows.iter()
                .map(|r| (0..cols.len()).map(|i| value(r, i)).collect())
                .collect(),
        ))
    }
}

fn export_sql(table: Table) -> (&'static [&'static str], &'static str) {
    match table {
        Table::Jobs => (
            &["sweep", "job_id", "arch", "hidden", "layers", "heads", "lr", "split", "seed_slot", "seed", "status", "attempts", "crashes", "reason", "steps_done", "parameters", "train_seconds", "eval_seconds", "compute", "gpu", "rung", "rung_metric"],
            "SELECT s.sweep, j.id, j.arch, j.hidden, j.layers, j.heads, j.lr, j.split, j.seed_slot, j.seed, j.status, j.attempts, j.crashes, j.reason, j.steps_done, j.parameters, j.train_seconds, j.eval_seconds, j.compute, j.gpu, j.rung, j.rung_metric
             FROM jobs j JOIN sweep_jobs s ON s.job_id = j.id WHERE (?1 IS NULL OR s.sweep = ?1) ORDER BY s.sweep, s.position",
        ),
        Table::Groups => (
            &["sweep", "job_id", "arch", "seed_slot", "step", "test_set", "group", "f1"],
            "SELECT s.sweep, j.id, j.arch, j.seed_slot, g.step, g.test_set, g.grp, g.f1
             FROM group_results g JOIN jobs j ON j.id = g.job_id JOIN sweep_jobs s ON s.job_id = j.id
             WHERE (?1 IS NULL OR s.sweep = ?1) ORDER BY s.sweep, s.position, g.step, g.test_set, g.grp",
        ),
        Table::Descriptions => (
            &["sweep", "job_id", "arch", "seed_slot", "step", "test_set", "description", "category", "n_pos", "n_neg", "accuracy", "precision", "recall", "f1"],
            "SELECT s.sweep, j.id, j.arch, j.seed_slot, d.step, d.test_set, d.description, d.category, d.n_pos, d.n_neg, d.accuracy, d.precision, d.recall, d.f1
             FROM description_results d JOIN jobs j ON j.id = d.job_id JOIN sweep_jobs s ON s.job_id = j.id
             WHERE (?1 IS NULL OR s.sweep = ?1) ORDER BY s.sweep, s.position, d.step, d.test_set, d.description",
        ),
        Table::Curves => (
            &["sweep", "job_id", "arch", "seed_slot", "step", "loss", "accuracy", "precision", "recall", "f1"],
            "SELECT s.sweep, j.id, j.arch, j.seed_slot, c.step, c.loss, c.accuracy, c.precision, c.recall, c.f1
             FROM curves c JOIN jobs j ON j.id = c.job_id JOIN sweep_jobs s ON s.job_id = j.id
             WHERE (?1 IS NULL OR s.sweep = ?1) ORDER BY s.sweep, s.position, c.step",
        ),
        Table::Rungs => (
            &["sweep", "job_id", "arch", "hidden", "layers", "heads", "lr", "seed_slot", "rung", "step", "loss", "mean_f1", "by_group", "test_size", "seconds"],
            "SELECT s.sweep, j.id, j.arch, j.hidden, j.layers, j.heads, j.lr, j.seed_slot, r.rung, r.step, r.loss, r.mean_f1, r.by_group, r.test_size, r.seconds
             FROM rung_results r JOIN jobs j ON j.id = r.job_id JOIN sweep_jobs s ON s.job_id = j.id
             WHERE (?1 IS NULL OR s.sweep = ?1) ORDER BY s.sweep, s.position, r.rung",
        ),
        Table::Decisions => (
            &["sweep", "config", "rung", "method", "metric", "score", "rank", "cohort", "quota", "decision", "jobs", "at", "bar", "p_worse", "evidence", "bar_p_learned"],
            "SELECT sweep, config, rung, method, metric, score, rank, cohort, quota, decision, jobs, at, bar, p_worse, evidence, bar_p_learned
             FROM prune_decisions WHERE (?1 IS NULL OR sweep = ?1) ORDER BY sweep, rung, rank",
        ),
        Table::Sweeps => (
            &["sweep", "grid_path", "grid_text", "description", "created_at", "updated_at"],
            "SELECT name, grid_path, grid_text, description, created_at, updated_at FROM sweeps
             WHERE (?1 IS NULL OR name = ?1) ORDER BY updated_at DESC",
        ),
        Table::Slurm => (
            &["sweep", "submission", "job_name", "state", "trials", "array_id", "first_shard", "tasks", "dir", "created_at", "ended_at"],
            "SELECT s.sweep, s.id, s.job_name, s.state, s.trials, a.array_id, a.first_shard, a.tasks, s.dir, s.created_at, s.ended_at
             FROM slurm_submissions s LEFT JOIN slurm_arrays a ON a.submission = s.id
             WHERE (?1 IS NULL OR s.sweep = ?1) ORDER BY s.id, a.first_shard",
        ),
    }
}
