//! The Slurm backend's records: submissions, their arrays, and the trials they hold.

use super::{now, QueuedJob, Store, StoreError};
use sqlx::Row;
use std::path::PathBuf;

/// A submission as the store records it.
#[derive(Clone, Debug)]
pub struct Submission {
    pub id: i64,
    pub sweep: String,
    pub dir: PathBuf,
    pub job_name: String,
    pub state: String,
    /// (array job id, first shard, tasks).
    pub arrays: Vec<(String, usize, usize)>,
}

impl Submission {
    pub fn results_dir(&self) -> PathBuf {
        self.dir.join("results")
    }
    pub fn array_of(&self, shard: usize) -> Option<(&str, usize)> {
        self.arrays
            .iter()
            .find(|(_, first, n)| shard >= *first && shard < first + n)
            .map(|(a, first, _)| (a.as_str(), shard - first))
    }
}

/// A trial out on Slurm: the job and the shard that runs it.
#[derive(Clone, Debug)]
pub struct Held {
    /// Its current attempt is `job.attempts` (the one the submission carries).
    pub job: QueuedJob,
    pub shard: usize,
}

impl Held {
    pub fn attempt(&self) -> u32 {
        self.job.attempts
    }
}

impl Store {
    /// A sweep's (or every) submission, oldest first; `active_only`: those not ended.
    pub async fn submissions(
        &self,
        sweep: Option<&str>,
        active_only: bool,
    ) -> Result<Vec<Submission>, StoreError> {
        let sql = self.sql();
        let rows = sqlx::query(
            "SELECT id, sweep, dir, job_name, state FROM slurm_submissions
             WHERE (?1 IS NULL OR sweep = ?1) AND (?2 = 0 OR state != 'ended') ORDER BY id",
        )
        .bind(sweep)
        .bind(active_only as i64)
        .fetch_all(&self.pool)
        .await
        .map_err(&sql)?;
        let mut out = Vec::new();
        for r in rows {
            let id: i64 = r.get(0);
            let arrays = sqlx::query(
                "SELECT array_id, first_shard, tasks FROM slurm_arrays WHERE submission = ? ORDER BY first_shard",
            )
            .bind(id)
            .fetch_all(&self.pool)
            .await
            .map_err(&sql)?
            .into_iter()
            .map(|a| {
                (
                    a.get::<String, _>(0),
                    a.get::<i64, _>(1) as usize,
                    a.get::<i64, _>(2) as usize,
                )
            })
            .collect();
            out.push(Submission {
                id,
                sweep: r.get(1),
                dir: PathBuf::from(r.get::<String, _>(2)),
                job_name: r.get(3),
                state: r.get(4),
                arrays,
            });
        }
        Ok(out)
    }

    /// The trials a submission still carries (no result yet, attempt not given up), by
    /// shard and order in it.
    pub async fn held(&self, submission: i64) -> Result<Vec<Held>, StoreError> {
        let rows = sqlx::query(
            "SELECT j.id, j.spec, j.attempts, j.crashes, j.arch, h.shard FROM slurm_held h
             JOIN jobs j ON j.id = h.job_id WHERE h.submission = ? ORDER BY h.shard, h.seq",
        )
        .bind(submission)
        .fetch_all(&self.pool)
        .await
        .map_err(self.sql())?;
        rows.iter()
            .map(|r| {
                Ok(Held {
                    job: self.queued_job(r)?,
                    shard: r.get::<i64, _>(5) as usize,
                })
            })
            .collect()
    }

    /// (job, attempt) of every trial a submission still carries: what its result files
    /// are named by.
    pub async fn held_keys(&self, submission: i64) -> Result<Vec<(String, i64)>, StoreError> {
        sqlx::query_as("SELECT job_id, attempt FROM slurm_held WHERE submission = ?")
            .bind(submission)
            .fetch_all(&self.pool)
            .await
            .map_err(self.sql())
    }

    /// A held trial goes back to `pending` without a crash; its attempt is closed as
    /// `interrupted` with `why`.
    pub async fn release_trial(
        &self,
        job: &str,
        attempt: u32,
        why: &str,
    ) -> Result<(), StoreError> {
        let sql = self.sql();
        let mut tx = self.pool.begin().await.map_err(&sql)?;
        sqlx::query("UPDATE jobs SET status = 'pending', worker = NULL WHERE id = ? AND attempts = ? AND status = 'running'")
            .bind(job)
            .bind(attempt as i64)
            .execute(&mut *tx)
            .await
            .map_err(&sql)?;
        sqlx::query("UPDATE attempts SET ended_at = ?, outcome = 'interrupted', detail = ? WHERE job_id = ? AND attempt = ?")
            .bind(now())
            .bind(why)
            .bind(job)
            .bind(attempt as i64)
            .execute(&mut *tx)
            .await
            .map_err(&sql)?;
        tx.commit().await.map_err(&sql)?;
        Ok(())
    }

    /// `preparing`, `active` or `ended` (which stamps the end).
    pub async fn set_submission_state(&self, id: i64, state: &str) -> Result<(), StoreError> {
        sqlx::query("UPDATE slurm_submissions SET state = ?, ended_at = CASE WHEN ? = 'ended' THEN ? END WHERE id = ?")
            .bind(state)
            .bind(state)
            .bind(now())
            .bind(id)
            .execute(&self.pool)
            .await
            .map_err(self.sql())?;
        Ok(())
    }

    /// Records a submission of `shards` (each a task's trials, in order) in one
    /// transaction: the submission (`preparing`), the directory and job name `place` gives
    /// its id, and each job's next attempt as running in its shard. Returns (id, dir, name).
    pub async fn record_submission(
        &self,
        sweep: &str,
        shards: &[&[QueuedJob]],
        place: impl FnOnce(i64) -> (PathBuf, String),
    ) -> Result<(i64, PathBuf, String), StoreError> {
        let sql = self.sql();
        let t = now();
        let trials: usize = shards.iter().map(|s| s.len()).sum();
        let mut tx = self.pool.begin().await.map_err(&sql)?;
        let id: i64 = sqlx::query_scalar(
            "INSERT INTO slurm_submissions (sweep, dir, job_name, trials, shards, created_at)
             VALUES (?, '', '', ?, ?, ?) RETURNING id",
        )
        .bind(sweep)
        .bind(trials as i64)
        .bind(shards.len() as i64)
        .bind(t)
        .fetch_one(&mut *tx)
        .await
        .map_err(&sql)?;
        let (dir, name) = place(id);
        sqlx::query("UPDATE slurm_submissions SET dir = ?, job_name = ? WHERE id = ?")
            .bind(dir.display().to_string())
            .bind(&name)
            .bind(id)
            .execute(&mut *tx)
            .await
            .map_err(&sql)?;
        for (k, chunk) in shards.iter().enumerate() {
            for j in chunk.iter() {
                let attempt = j.attempts + 1;
                sqlx::query(
                    "UPDATE jobs SET status = 'running', attempts = ?, worker = NULL,
                       started_at = COALESCE(started_at, ?) WHERE id = ?",
                )
                .bind(attempt as i64)
                .bind(t)
                .bind(&j.id)
                .execute(&mut *tx)
                .await
                .map_err(&sql)?;
                sqlx::query(
                    "INSERT INTO slurm_trials (submission, job_id, attempt, shard) VALUES (?, ?, ?, ?)",
                )
                .bind(id)
                .bind(&j.id)
                .bind(attempt as i64)
                .bind(k as i64)
                .execute(&mut *tx)
                .await
                .map_err(&sql)?;
            }
        }
        tx.commit().await.map_err(&sql)?;
        Ok((id, dir, name))
    }

    /// An array of a submission reached Slurm: its id, first shard and task count.
    pub async fn record_array(
        &self,
        submission: i64,
        array: &str,
        first: usize,
        tasks: usize,
    ) -> Result<(), StoreError> {
        sqlx::query("INSERT INTO slurm_arrays (submission, array_id, first_shard, tasks) VALUES (?, ?, ?, ?)")
            .bind(submission)
            .bind(array)
            .bind(first as i64)
            .bind(tasks as i64)
            .execute(&self.pool)
            .await
            .map_err(self.sql())?;
        Ok(())
    }
}
