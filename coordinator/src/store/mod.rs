//! The results store: one SQLite file through sqlx. Embedded migrations, WAL, and the
//! coordinator as its only writer: a sweep holds an exclusive OS lock on `<db>.lock` beside
//! the database's *canonical* path (so a symlink or a symlinked directory names the same
//! lock; the kernel releases it when the process dies, however it dies), and the lock file
//! says who holds it. Every change is one transaction, committed with `synchronous = FULL`
//! (the WAL is fsynced at each commit, so a committed result survives a power cut), so a
//! coordinator killed at any point leaves the database as it was before the change or after
//! it, never between. [`Store::close`] checkpoints the WAL into the `.db` file and empties
//! it: after a sweep that ended (normally, with an error or by Ctrl-C) the `.db` file alone
//! is the whole database, to copy, attach or commit. Only a coordinator killed outright
//! leaves results in `<db>-wal`, which the next open folds back in.

mod probes;
mod prune;
mod results;
mod selections;
mod slurm;
mod status;

pub use prune::{DecisionRow, PrunedRow};
pub use results::{
    CurvePoint, DescriptionCount, EvalPoint, FinalRow, OpenSubmission, RunningJob, SeedJob,
    StatusCount, Table, UnsuccessfulJob,
};
pub use selections::{ConfiguredResult, SelectionRow};
pub use slurm::{Held, Submission};
pub use status::{after_lost_attempt, JobStatus};

use crate::grid::{Grid, Job};
use groundlab_shared::run::RunResult;
use sqlx::sqlite::{SqliteConnectOptions, SqliteJournalMode, SqlitePoolOptions, SqliteSynchronous};
use sqlx::{Row, Sqlite, SqlitePool};
use std::fs::File;
use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::time::Duration;

/// The schema this build writes (`PRAGMA user_version`, set by the last migration).
pub const SCHEMA_VERSION: i64 = 7;

static MIGRATOR: sqlx::migrate::Migrator = sqlx::migrate!("./migrations");

#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("{path}: {source}")]
    Sql {
        path: String,
        #[source]
        source: sqlx::Error,
    },
    #[error("{path}: migrations: {source}")]
    Migrate {
        path: String,
        #[source]
        source: sqlx::migrate::MigrateError,
    },
    #[error("{path}: schema version {found} is newer than this groundlab's ({SCHEMA_VERSION}); use the groundlab that wrote it, or a newer one")]
    Newer { path: String, found: i64 },
    #[error("{path}: schema version {found} is older than this groundlab's ({SCHEMA_VERSION}); `coordinator upgrade --db {path}` brings it up to date (so does the next `coordinator sweep` or `sync` of it)")]
    Older { path: String, found: i64 },
    #[error("{path}: no such database (run `coordinator sweep` first, or pass --db)")]
    Missing { path: String },
    #[error(
        "{path} is in use by another coordinator ({holder}); wait for it to finish or stop it"
    )]
    Locked { path: String, holder: String },
    #[error("{path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: job {job}: stored data is unreadable: {detail}")]
    Corrupt {
        path: String,
        job: String,
        detail: String,
    },
}

/// Wraps an sqlx error with the database's path.
fn sql_at(path: &str) -> impl Fn(sqlx::Error) -> StoreError + '_ {
    move |source| StoreError::Sql {
        path: path.to_string(),
        source,
    }
}

/// `secs` since the epoch as `YYYY-MM-DD HH:MM:SS UTC`, for messages people read.
pub fn utc_time(secs: f64) -> String {
    let t = secs.max(0.0) as i64;
    let (days, rem) = (t.div_euclid(86_400), t.rem_euclid(86_400));
    // Howard Hinnant's civil-from-days.
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!(
        "{y:04}-{m:02}-{d:02} {:02}:{:02}:{:02} UTC",
        rem / 3600,
        rem % 3600 / 60,
        rem % 60
    )
}

pub fn now() -> f64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs_f64())
        .unwrap_or(0.0)
}

/// The store, open for reading (queries) or writing (a sweep, holding the lock).
pub struct Store {
    pool: SqlitePool,
    pub path: PathBuf,
    /// The writer lock (`None`: a reader); held until the store is dropped.
    lock: Option<File>,
    /// Description text → id in the `descriptions` table (filled as results arrive).
    descr_ids: std::sync::Mutex<std::collections::HashMap<String, i64>>,
}

/// A job as the dispatcher needs it.
#[derive(Clone, Debug)]
pub struct QueuedJob {
    pub id: String,
    pub spec: groundlab_shared::run::RunSpec,
    pub attempts: u32,
    pub crashes: u32,
    pub arch: String,
}

/// What registering a grid found.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Registered {
    pub total: usize,
    pub new: usize,
    pub done: usize,
    pub to_run: usize,
    /// Jobs that ended in `error` last time and are retried.
    pub retried: usize,
    /// Jobs an earlier run of a pruned grid stopped at a rung, which this one prunes too:
    /// they run again only if promoted (not in `to_run`).
    pub pruned: usize,
}

/// The lock file of the database at `db`: beside its canonical path, so that every spelling
/// of one file (a symlink to it, a symlinked directory, `./x/../db`) takes the same lock. The
/// database's directory must exist; the database itself need not yet.
fn lock_path(db: &Path) -> std::io::Result<PathBuf> {
    let real = match std::fs::canonicalize(db) {
        Ok(p) => p,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            let parent = db.parent().filter(|d| !d.as_os_str().is_empty());
            let dir = std::fs::canonicalize(parent.unwrap_or(Path::new(".")))?;
            dir.join(db.file_name().ok_or_else(|| {
                std::io::Error::new(std::io::ErrorKind::InvalidInput, "not a file name")
            })?)
        }
        Err(e) => return Err(e),
    };
    let mut s = real.into_os_string();
    s.push(".lock");
    Ok(PathBuf::from(s))
}

/// A database path that names a directory: said plainly (SQLite says "disk I/O error").
fn refuse_directory(path: &Path) -> Result<(), StoreError> {
    if path.is_dir() {
        return Err(StoreError::Io {
            path: path.display().to_string(),
            source: std::io::Error::new(
                std::io::ErrorKind::IsADirectory,
                "is a directory, not a database file (pass --db DIR/groundlab.db)",
            ),
        });
    }
    Ok(())
}

impl Store {
    /// Wraps an sqlx error with the database's path.
    fn sql(&self) -> impl Fn(sqlx::Error) -> StoreError + '_ {
        move |source| StoreError::Sql {
            path: self.path.display().to_string(),
            source,
        }
    }

    async fn check_version(pool: &SqlitePool, path: &Path) -> Result<i64, StoreError> {
        let v: i64 = sqlx::query_scalar("PRAGMA user_version")
            .fetch_one(pool)
            .await
            .map_err(|source| StoreError::Sql {
                path: path.display().to_string(),
                source,
            })?;
        if v > SCHEMA_VERSION {
            return Err(StoreError::Newer {
                path: path.display().to_string(),
                found: v,
            });
        }
        Ok(v)
    }

    /// Opens (creating if needed) the database for a sweep: takes the lock, checks the
    /// schema version, applies migrations.
    pub async fn open_writer(path: &Path) -> Result<Store, StoreError> {
        let p = path.display().to_string();
        let io = |source| StoreError::Io {
            path: p.clone(),
            source,
        };
        refuse_directory(path)?;
        if let Some(parent) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(parent).map_err(io)?;
        }
        let lp = lock_path(path).map_err(io)?;
        let mut lock = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(&lp)
            .map_err(|source| StoreError::Io {
                path: lp.display().to_string(),
                source,
            })?;
        if lock.try_lock().is_err() {
            let mut holder = String::new();
            let _ = lock.read_to_string(&mut holder);
            return Err(StoreError::Locked {
                path: p,
                holder: if holder.trim().is_empty() {
                    "unknown".into()
                } else {
                    holder.trim().to_string()
                },
            });
        }
        let host = std::fs::read_to_string("/etc/hostname").unwrap_or_default();
        let _ = lock.set_len(0);
        let _ = write!(
            lock,
            "pid {} on {}, since {}",
            std::process::id(),
            host.trim(),
            utc_time(now())
        );
        let _ = lock.flush();

        let opts = SqliteConnectOptions::new()
            .filename(path)
            .create_if_missing(true)
            .journal_mode(SqliteJournalMode::Wal)
            // FULL: in WAL mode, the WAL is fsynced at every commit, so a result the store
            // has acknowledged survives a power loss (NORMAL keeps the database consistent
            // but may lose the last commits). One fsync per ingested result is far below a
            // training job's cost (BENCHMARKS.md: coordinator overhead per job).
            .synchronous(SqliteSynchronous::Full)
            .foreign_keys(true)
            .busy_timeout(Duration::from_secs(10));
        // One connection, never pinged before use: every round trip to sqlx's SQLite thread
        // costs a thread wake-up, which is most of the ingest time on a busy machine.
        let pool = SqlitePoolOptions::new()
            .max_connections(1)
            .min_connections(1)
            .test_before_acquire(false)
            .connect_with(opts)
            .await
            .map_err(sql_at(&p))?;
        Store::check_version(&pool, path).await?;
        MIGRATOR
            .run(&pool)
            .await
            .map_err(|source| StoreError::Migrate {
                path: p.clone(),
                source,
            })?;
        Ok(Store {
            pool,
            path: path.to_path_buf(),
            lock: Some(lock),
            descr_ids: Default::default(),
        })
    }

    /// Brings an existing database's schema up to this groundlab's: takes the writer lock
    /// (refused while a sweep holds it), applies the missing migrations (each in its own
    /// transaction, as a sweep's opening does), checkpoints and closes. Returns the schema
    /// versions before and after.
    pub async fn upgrade(path: &Path) -> Result<(i64, i64), StoreError> {
        let before = {
            let st = Store::open_existing_read_only(path).await?;
            let v = Store::check_version(&st, path).await?;
            st.close().await;
            v
        };
        if before == 0 {
            return Err(StoreError::Missing {
                path: path.display().to_string(),
            });
        }
        let store = Store::open_writer(path).await?;
        let after = Store::check_version(&store.pool, path).await?;
        store.close().await?;
        Ok((before, after))
    }

    /// A read-only pool on an existing file, without the version check.
    async fn open_existing_read_only(path: &Path) -> Result<SqlitePool, StoreError> {
        let p = path.display().to_string();
        refuse_directory(path)?;
        if !path.exists() {
            return Err(StoreError::Missing { path: p });
        }
        let opts = SqliteConnectOptions::new()
            .filename(path)
            .read_only(true)
            .busy_timeout(Duration::from_secs(10));
        SqlitePoolOptions::new()
            .max_connections(2)
            .connect_with(opts)
            .await
            .map_err(sql_at(&p))
    }

    /// Opens an existing database read-only (allowed while a sweep writes to it).
    pub async fn open_reader(path: &Path) -> Result<Store, StoreError> {
        let p = path.display().to_string();
        let pool = Store::open_existing_read_only(path).await?;
        let v = Store::check_version(&pool, path).await?;
        if v == 0 {
            return Err(StoreError::Missing { path: p });
        }
        if v < SCHEMA_VERSION {
            return Err(StoreError::Older { path: p, found: v });
        }
        Ok(Store {
            pool,
            path: path.to_path_buf(),
            lock: None,
            descr_ids: Default::default(),
        })
    }

    /// Whether a coordinator holds this database's writer lock now (this process's own
    /// writer included). A shared lock is tried and dropped at once: it succeeds only when
    /// no writer holds the exclusive one.
    pub fn writer_alive(&self) -> bool {
        if self.lock.is_some() {
            return true;
        }
        let Ok(lp) = lock_path(&self.path) else {
            return false;
        };
        match File::open(&lp) {
            Ok(f) => f.try_lock_shared().is_err(),
            Err(_) => false,
        }
    }

    /// Closes the store. A writer first checkpoints the WAL into the database file and
    /// truncates it (`wal_checkpoint(TRUNCATE)`), so the `.db` file alone holds every
    /// result; then the connections close (SQLite removes the empty WAL) and the lock is
    /// released. Every command that opened a writer calls this on every way out.
    pub async fn close(self) -> Result<(), StoreError> {
        if self.lock.is_some() {
            let (busy, _, _): (i64, i64, i64) = sqlx::query_as("PRAGMA wal_checkpoint(TRUNCATE)")
                .fetch_one(&self.pool)
                .await
                .map_err(self.sql())?;
            if busy != 0 {
                // A reader held the WAL open past the busy timeout: the results are safe
                // in the WAL and the next writer's checkpoint folds them in.
                tracing::warn!(
                    "{}: a reader kept the write-ahead log busy; it was not emptied (the results in {}-wal are safe)",
                    self.path.display(),
                    self.path.display()
                );
            }
        }
        self.pool.close().await;
        Ok(())
    }

    /// Records the grid as a sweep: new jobs are added, jobs already stored keep their
    /// results, jobs that ended in `error` are reset for another try. The sweep's job list
    /// becomes exactly the grid's.
    pub async fn register(&self, grid: &Grid) -> Result<Registered, StoreError> {
        let sql = self.sql();
        let t = now();
        let mut tx = self.pool.begin().await.map_err(&sql)?;
        sqlx::query(
            "INSERT INTO sweeps (name, grid_path, grid_text, description, created_at, updated_at)
             VALUES (?, ?, ?, ?, ?, ?)
             ON CONFLICT(name) DO UPDATE SET grid_path = excluded.grid_path,
               grid_text = excluded.grid_text, description = excluded.description,
               updated_at = excluded.updated_at",
        )
        .bind(&grid.name)
        .bind(grid.path.display().to_string())
        .bind(&grid.text)
        .bind(&grid.description)
        .bind(t)
        .bind(t)
        .execute(&mut *tx)
        .await
        .map_err(&sql)?;
        sqlx::query("DELETE FROM sweep_jobs WHERE sweep = ?")
            .bind(&grid.name)
            .execute(&mut *tx)
            .await
            .map_err(&sql)?;
        let mut reg = Registered {
            total: grid.jobs.len(),
            ..Default::default()
        };
        for (pos, job) in grid.jobs.iter().enumerate() {
            let status: Option<JobStatus> =
                sqlx::query_scalar("SELECT status FROM jobs WHERE id = ?")
                    .bind(&job.id)
                    .fetch_optional(&mut *tx)
                    .await
                    .map_err(&sql)?;
            match status {
                None => {
                    insert_job(&mut tx, job, t).await.map_err(&sql)?;
                    reg.new += 1;
                    reg.to_run += 1;
                }
                Some(s) if s.has_result() => reg.done += 1,
                Some(JobStatus::Pruned) if grid.prune.is_some() => reg.pruned += 1,
                Some(JobStatus::Error) => {
                    sqlx::query(
                        "UPDATE jobs SET status = 'pending', crashes = 0, reason = NULL WHERE id = ?",
                    )
                    .bind(&job.id)
                    .execute(&mut *tx)
                    .await
                    .map_err(&sql)?;
                    reg.retried += 1;
                    reg.to_run += 1;
                }
                Some(_) => reg.to_run += 1,
            }
            sqlx::query(
                "INSERT INTO sweep_jobs (sweep, job_id, position, condition) VALUES (?, ?, ?, ?)",
            )
            .bind(&grid.name)
            .bind(&job.id)
            .bind(pos as i64)
            .bind(job.condition as i64)
            .execute(&mut *tx)
            .await
            .map_err(&sql)?;
        }
        tx.commit().await.map_err(&sql)?;
        Ok(reg)
    }

    /// Jobs left `running` by a coordinator that died go back to `pending` (their attempt
    /// is closed as `interrupted`; the next attempt resumes from the run's checkpoint).
    /// Jobs out on Slurm stay as they are: Slurm still runs them.
    pub async fn recover_running(&self) -> Result<u64, StoreError> {
        let sql = self.sql();
        let mut tx = self.pool.begin().await.map_err(&sql)?;
        sqlx::query(
            "UPDATE attempts SET ended_at = ?, outcome = 'interrupted',
               detail = 'the coordinator stopped while the job ran'
             WHERE ended_at IS NULL AND NOT EXISTS (SELECT 1 FROM slurm_held h
               WHERE h.job_id = attempts.job_id AND h.attempt = attempts.attempt)",
        )
        .bind(now())
        .execute(&mut *tx)
        .await
        .map_err(&sql)?;
        let n = sqlx::query(
            "UPDATE jobs SET status = 'pending', worker = NULL WHERE status = 'running'
             AND id NOT IN (SELECT job_id FROM slurm_held)",
        )
        .execute(&mut *tx)
        .await
        .map_err(&sql)?
        .rows_affected();
        tx.commit().await.map_err(&sql)?;
        Ok(n)
    }

    /// The sweep's jobs still to run, in grid order (not those out on Slurm). `with_pruned`:
    /// with the jobs an earlier pruned sweep stopped at a rung (a sweep that does not prune
    /// trains them to their end).
    pub async fn queue(
        &self,
        sweep: &str,
        with_pruned: bool,
    ) -> Result<Vec<QueuedJob>, StoreError> {
        let rows = sqlx::query(
            "SELECT j.id, j.spec, j.attempts, j.crashes, j.arch FROM jobs j
             JOIN sweep_jobs s ON s.job_id = j.id
             WHERE s.sweep = ? AND (j.status IN ('pending', 'running')
                                    OR (?2 AND j.status = 'pruned'))
               AND j.id NOT IN (SELECT job_id FROM slurm_held)
             ORDER BY s.position",
        )
        .bind(sweep)
        .bind(with_pruned)
        .fetch_all(&self.pool)
        .await
        .map_err(self.sql())?;
        rows.iter().map(|r| self.queued_job(r)).collect()
    }

    /// A job from a row whose first columns are `id, spec, attempts, crashes, arch`.
    fn queued_job(&self, r: &sqlx::sqlite::SqliteRow) -> Result<QueuedJob, StoreError> {
        let id: String = r.get(0);
        let spec = serde_json::from_str(r.get::<&str, _>(1)).map_err(|e| StoreError::Corrupt {
            path: self.path.display().to_string(),
            job: id.clone(),
            detail: e.to_string(),
        })?;
        Ok(QueuedJob {
            id,
            spec,
            attempts: r.get::<i64, _>(2) as u32,
            crashes: r.get::<i64, _>(3) as u32,
            arch: r.get(4),
        })
    }

    /// A job goes to a worker: a new attempt.
    /// `gpu`: the GPU of a GPU worker (shown by `status`).
    pub async fn start_attempt(
        &self,
        job: &str,
        attempt: u32,
        worker: usize,
        gpu: Option<u32>,
    ) -> Result<(), StoreError> {
        let sql = self.sql();
        let t = now();
        // One statement: the `attempt_opens` trigger logs the attempt.
        sqlx::query(
            "UPDATE jobs SET status = 'running', attempts = ?, worker = ?, gpu = ?,
               started_at = COALESCE(started_at, ?) WHERE id = ?",
        )
        .bind(attempt as i64)
        .bind(worker as i64)
        .bind(gpu.map(i64::from))
        .bind(t)
        .bind(job)
        .execute(&self.pool)
        .await
        .map_err(&sql)?;
        Ok(())
    }

    /// An attempt ended without a result. `crashed`: the worker died (counts towards the
    /// crash limit); otherwise the run reported an error. Returns the job's new status.
    pub async fn end_attempt_without_result(
        &self,
        job: &str,
        attempt: u32,
        crashed: bool,
        reason: &str,
        crash_limit: u32,
    ) -> Result<Option<JobStatus>, StoreError> {
        let sql = self.sql();
        let mut tx = self.pool.begin().await.map_err(&sql)?;
        let (current, crashes): (i64, i64) =
            sqlx::query_as("SELECT attempts, crashes FROM jobs WHERE id = ?")
                .bind(job)
                .fetch_one(&mut *tx)
                .await
                .map_err(&sql)?;
        if current != attempt as i64 {
            return Ok(None);
        }
        let (status, crashes, reason) =
            after_lost_attempt(crashes as u32, crashed, crash_limit, reason);
        sqlx::query(
            "UPDATE jobs SET status = ?, crashes = ?, reason = ?, worker = NULL WHERE id = ?",
        )
        .bind(status)
        .bind(crashes)
        .bind(&reason)
        .bind(job)
        .execute(&mut *tx)
        .await
        .map_err(&sql)?;
        sqlx::query(
            "UPDATE attempts SET ended_at = ?, outcome = ?, detail = ? WHERE job_id = ? AND attempt = ?",
        )
        .bind(now())
        .bind(if crashed { "crashed" } else { "error" })
        .bind(&reason)
        .bind(job)
        .bind(attempt as i64)
        .execute(&mut *tx)
        .await
        .map_err(&sql)?;
        tx.commit().await.map_err(&sql)?;
        Ok(Some(status))
    }

    async fn description_id(
        &self,
        tx: &mut sqlx::Transaction<'_, Sqlite>,
        text: &str,
        category: &str,
    ) -> Result<i64, sqlx::Error> {
        if let Some(id) = self.descr_ids.lock().expect("not poisoned").get(text) {
            return Ok(*id);
        }
        sqlx::query("INSERT OR IGNORE INTO descriptions (text, category) VALUES (?, ?)")
            .bind(text)
            .bind(category)
            .execute(&mut **tx)
            .await?;
        let id: i64 = sqlx::query_scalar("SELECT id FROM descriptions WHERE text = ?")
            .bind(text)
            .fetch_one(&mut **tx)
            .await?;
        // Cached only once the transaction commits would be stricter; a rolled-back insert
        // is re-done by the next `INSERT OR IGNORE` anyway, and ids are never reused.
        self.descr_ids
            .lock()
            .expect("not poisoned")
            .insert(text.to_string(), id);
        Ok(id)
    }

    /// Stores a run's result, with every per-group, per-description and curve row, in one
    /// transaction. Idempotent: a report from another attempt than the job's current one,
    /// or for a job that already has its result, changes nothing (returns false).
    pub async fn ingest(&self, job: &str, attempt: u32, r: &RunResult) -> Result<bool, StoreError> {
        let sql = self.sql();
        let mut tx = self.pool.begin().await.map_err(&sql)?;
        let status = JobStatus::from(r.status);
        let t = now();
        // Guarded: only the job's current attempt, and only once. Result rows are written in
        // this same transaction, so a job without its result has none to clean up.
        let changed = sqlx::query(
            "UPDATE jobs SET status = ?, reason = ?, finished_at = ?, steps_done = ?, parameters = ?,
               train_seconds = ?, eval_seconds = ?, result = ?, compute = ?, worker = NULL
             WHERE id = ? AND attempts = ? AND status IN ('running', 'pending')",
        )
        .bind(status)
        .bind(&r.reason)
        .bind(t)
        .bind(r.steps_done as i64)
        .bind(r.parameters as i64)
        .bind(r.train_seconds)
        .bind(r.eval_seconds)
        .bind(serde_json::to_string(&summary_of(r)).expect("results serialize"))
        .bind(&r.compute)
        .bind(job)
        .bind(attempt as i64)
        .execute(&mut *tx)
        .await
        .map_err(&sql)?
        .rows_affected();
        if changed == 0 {
            return Ok(false);
        }
        // The `attempt_ends_with_result` trigger closed the attempt.
        // Every row of the result in one round trip to SQLite's thread (each round trip is a
        // thread hand-off, the main cost of an ingest): three statements in one query,
        // each fanning a JSON array out into rows.
        let mut groups = Vec::new();
        let mut sets = Vec::new();
        for e in &r.evals {
            for set in &e.test_sets {
                for (g, f1) in &set.by_group {
                    groups.push((e.step, set.name.as_str(), g.as_str(), *f1));
                }
                let mut rows = Vec::with_capacity(set.descriptions.len());
                for d in &set.descriptions {
                    let id = self
                        .description_id(&mut tx, &d.text, d.category.name())
                        .await
                        .map_err(&sql)?;
                    rows.push((
                        id,
                        d.n_pos,
                        d.n_neg,
                        d.accuracy,
                        d.precision,
                        d.recall,
                        d.f1,
                    ));
                }
                sets.push((
                    e.step,
                    set.name.as_str(),
                    serde_json::to_string(&rows).expect("metrics serialize"),
                ));
            }
        }
        let curve: Vec<_> = r
            .curve
            .iter()
            .map(|c| (c.step, c.loss, c.accuracy, c.precision, c.recall, c.f1))
            .collect();
        sqlx::query(
            "INSERT INTO group_results (job_id, step, test_set, grp, f1)
               SELECT ?1, value ->> 0, value ->> 1, value ->> 2, value ->> 3 FROM json_each(?2);
             INSERT INTO description_sets (job_id, step, test_set, metrics)
               SELECT ?1, value ->> 0, value ->> 1, value ->> 2 FROM json_each(?3);
             INSERT INTO curves (job_id, step, loss, accuracy, precision, recall, f1)
               SELECT ?1, value ->> 0, value ->> 1, value ->> 2, value ->> 3, value ->> 4, value ->> 5
               FROM json_each(?4);",
        )
        .bind(job)
        .bind(serde_json::to_string(&groups).expect("groups serialize"))
        .bind(serde_json::to_string(&sets).expect("sets serialize"))
        .bind(serde_json::to_string(&curve).expect("curve serializes"))
        .execute(&mut *tx)
        .await
        .map_err(&sql)?;
        tx.commit().await.map_err(&sql)?;
        groundlab_shared::fault::point("result-committed");
        Ok(true)
    }
}

/// The result as stored in `jobs.result`: everything but the rows that have their own tables.
fn summary_of(r: &RunResult) -> RunResult {
    use groundlab_shared::run::{EvalRecord, TestSetResult};
    // Built field by field: cloning the result first would copy every description.
    RunResult {
        status: r.status,
        reason: r.reason.clone(),
        steps_done: r.steps_done,
        parameters: r.parameters,
        evals: r
            .evals
            .iter()
            .map(|e| EvalRecord {
                step: e.step,
                seconds: e.seconds,
                test_sets: e
                    .test_sets
                    .iter()
                    .map(|t| TestSetResult {
                        name: t.name.clone(),
                        by_group: t.by_group.clone(),
                        f1_mean: t.f1_mean,
                        descriptions: Vec::new(),
                    })
                    .collect(),
            })
            .collect(),
        curve: Vec::new(),
        train_seconds: r.train_seconds,
        eval_seconds: r.eval_seconds,
        compute: r.compute.clone(),
    }
}

async fn insert_job(
    tx: &mut sqlx::Transaction<'_, Sqlite>,
    job: &Job,
    t: f64,
) -> Result<(), sqlx::Error> {
    let m = &job.spec.model;
    sqlx::query(
        "INSERT INTO jobs (id, spec, arch, hidden, layers, heads, lr, split, seed_slot, seed, created_at)
         VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
    )
    .bind(&job.id)
    .bind(serde_json::to_string(&job.spec).expect("specs serialize"))
    .bind(m.arch.name())
    .bind(m.hidden as i64)
    .bind(m.layers as i64)
    .bind(m.heads as i64)
    .bind(job.spec.lr)
    .bind(&job.split)
    .bind(job.seed_slot as i64)
    .bind(job.spec.seed as i64)
    .bind(t)
    .execute(&mut **tx)
    .await?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A database path in a scratch directory (removed when the test passes) and its guard.
    fn temp_db(name: &str) -> (PathBuf, groundlab_tests::Scratch) {
        let d = groundlab_tests::Scratch::new("groundlab-store", name);
        (d.join("s.db"), d)
    }

    #[tokio::test]
    async fn a_database_from_a_newer_groundlab_is_refused() {
        let (p, _dir) = temp_db("newer");
        let st = Store::open_writer(&p).await.unwrap();
        sqlx::query("PRAGMA user_version = 99")
            .execute(&st.pool)
            .await
            .unwrap();
        st.pool.close().await;
        drop(st);
        let e = Store::open_writer(&p)
            .await
            .err()
            .expect("refused")
            .to_string();
        assert!(e.contains("schema version 99 is newer"), "{e}");
        let e = Store::open_reader(&p)
            .await
            .err()
            .expect("refused")
            .to_string();
        assert!(e.contains("schema version 99 is newer"), "{e}");
    }

    #[tokio::test]
    async fn a_schema_1_database_is_refused_by_readers_until_upgraded() {
        let (p, _dir) = temp_db("upgrade");
        // A database as groundlab with schema 1 left it: only the first migration.
        let only_first = p.with_file_name("migrations-1");
        std::fs::create_dir_all(&only_first).unwrap();
        std::fs::copy(
            concat!(env!("CARGO_MANIFEST_DIR"), "/migrations/0001_init.sql"),
            only_first.join("0001_init.sql"),
        )
        .unwrap();
        let old = sqlx::migrate::Migrator::new(only_first.as_path())
            .await
            .unwrap();
        let opts = SqliteConnectOptions::new()
            .filename(&p)
            .create_if_missing(true);
        let pool = SqlitePool::connect_with(opts).await.unwrap();
        old.run(&pool).await.unwrap();
        pool.close().await;
        let e = Store::open_reader(&p)
            .await
            .err()
            .expect("older")
            .to_string();
        assert!(
            e.contains("schema version 1 is older")
                && e.contains(&format!("`coordinator upgrade --db {}`", p.display())),
            "{e}"
        );
        assert_eq!(Store::upgrade(&p).await.unwrap(), (1, SCHEMA_VERSION));
        assert_eq!(
            Store::upgrade(&p).await.unwrap(),
            (SCHEMA_VERSION, SCHEMA_VERSION)
        );
        // Refused while a sweep holds the writer lock.
        let held = Store::open_writer(&p).await.unwrap();
        let e = Store::upgrade(&p).await.expect_err("locked").to_string();
        assert!(e.contains("in use"), "{e}");
        held.close().await.unwrap();
        Store::open_reader(&p).await.expect("upgraded");
        // No file, no database: the upgrade creates nothing.
        let none = p.with_file_name("none.db");
        assert!(Store::upgrade(&none).await.is_err());
        assert!(!none.exists());
    }

    #[tokio::test]
    async fn a_schema_4_database_with_jobs_is_upgraded_in_place_to_allow_pruned_jobs() {
        let (p, _dir) = temp_db("upgrade-4");
        // A database as groundlab with schema 4 left it, holding a sweep, a job and an
        // attempt.
        let four = p.with_file_name("migrations-4");
        std::fs::create_dir_all(&four).unwrap();
        for m in [
            "0001_init.sql",
            "0002_slurm.sql",
            "0003_compute.sql",
            "0004_gpu.sql",
        ] {
            std::fs::copy(
                Path::new(env!("CARGO_MANIFEST_DIR"))
                    .join("migrations")
                    .join(m),
                four.join(m),
            )
            .unwrap();
        }
        let old = sqlx::migrate::Migrator::new(four.as_path()).await.unwrap();
        let opts = SqliteConnectOptions::new()
            .filename(&p)
            .create_if_missing(true)
            .foreign_keys(true);
        let pool = SqlitePool::connect_with(opts).await.unwrap();
        old.run(&pool).await.unwrap();
        for q in [
            "INSERT INTO sweeps VALUES ('s', 'g.toml', '', '', 0, 0)",
            "INSERT INTO jobs (id, spec, arch, hidden, layers, heads, lr, split, seed_slot, seed, created_at, status, attempts, compute, gpu)
             VALUES ('j', '{}', 'lstm_flat', 8, 1, 1, 0.001, 'random', 0, 1, 0, 'completed', 1, 'cpu avx2+fma', 3)",
            "INSERT INTO sweep_jobs VALUES ('s', 'j', 0, 0)",
            "INSERT INTO attempts VALUES ('j', 1, 0, 0, 1, 'completed', NULL)",
        ] {
            sqlx::query(q).execute(&pool).await.unwrap();
        }
        pool.close().await;
        let w = Store::open_writer(&p).await.unwrap();
        let v: i64 = sqlx::query_scalar("PRAGMA user_version")
            .fetch_one(&w.pool)
            .await
            .unwrap();
        assert_eq!(v, SCHEMA_VERSION);
        // Every connection of the pool sees the new definition: the row as it was, the
        // new columns, and a status the old CHECK refused.
        for _ in 0..4 {
            let row: (String, String, i64, Option<i64>) =
                sqlx::query_as("SELECT status, compute, gpu, rung FROM jobs WHERE id = 'j'")
                    .fetch_one(&w.pool)
                    .await
                    .unwrap();
            assert_eq!(row, ("completed".into(), "cpu avx2+fma".into(), 3, None));
        }
        sqlx::query(
            "UPDATE jobs SET status = 'pruned', rung = 5, rung_metric = 0.5 WHERE id = 'j'",
        )
        .execute(&w.pool)
        .await
        .unwrap();
        let e = sqlx::query("UPDATE jobs SET status = 'paused' WHERE id = 'j'")
            .execute(&w.pool)
            .await
            .unwrap_err();
        assert!(e.to_string().contains("CHECK constraint failed"), "{e}");
        let ok: String = sqlx::query_scalar("PRAGMA integrity_check")
            .fetch_one(&w.pool)
            .await
            .unwrap();
        assert_eq!(ok, "ok");
        let fk: Vec<(String,)> = sqlx::query_as("SELECT \"table\" FROM pragma_foreign_key_check")
            .fetch_all(&w.pool)
            .await
            .unwrap();
        assert!(fk.is_empty());
        drop(w);
        let r = Store::open_reader(&p).await.expect("upgraded");
        assert_eq!(
            r.job_statuses("s").await.unwrap(),
            [("j".into(), JobStatus::Pruned)]
        );
    }

    #[tokio::test]
    async fn a_result_is_stored_once_and_only_for_the_current_attempt() {
        use groundlab_shared::run::{CurveRow, DescrMetrics, EvalRecord, RunStatus, TestSetResult};
        use groundlab_shared::spec::DescrCategory;
        let (p, _dir) = temp_db("ingest");
        let st = Store::open_writer(&p).await.unwrap();
        // A job in attempt `attempts`, running.
        let running_job = |id: &'static str, slot: i64, attempts: i64| {
            let pool = st.pool.clone();
            async move {
                sqlx::query(
                    "INSERT INTO jobs (id, spec, arch, hidden, layers, heads, lr, split, seed_slot, seed, created_at, status, attempts)
                     VALUES (?, '{}', 'lstm_flat', 8, 1, 1, 0.001, 'random', ?, ?, 0, 'running', ?)",
                )
                .bind(id)
                .bind(slot)
                .bind(slot + 1)
                .bind(attempts)
                .execute(&pool)
                .await
                .unwrap();
            }
        };
        running_job("j1", 0, 2).await;
        let r = RunResult {
            status: RunStatus::Completed,
            reason: None,
            steps_done: 3,
            parameters: 10,
            evals: vec![EvalRecord {
                step: 3,
                seconds: 0.1,
                test_sets: vec![TestSetResult {
                    name: "random".into(),
                    by_group: [("basic".to_string(), 0.5)].into_iter().collect(),
                    f1_mean: Some(0.5),
                    descriptions: vec![DescrMetrics {
                        text: "grasp any cat".into(),
                        category: DescrCategory::Basic,
                        n_pos: 1,
                        n_neg: 1,
                        accuracy: Some(0.5),
                        precision: None,
                        recall: Some(0.0),
                        f1: None,
                    }],
                }],
            }],
            curve: vec![CurveRow {
                step: 3,
                loss: 0.7,
                accuracy: 0.5,
                precision: 0.5,
                recall: 0.5,
                f1: 0.5,
            }],
            train_seconds: 1.0,
            eval_seconds: 0.1,
            compute: "cpu avx2+fma".into(),
        };
        let count = |table: &'static str| {
            let pool = st.pool.clone();
            async move {
                sqlx::query_scalar::<_, i64>(sqlx::AssertSqlSafe(format!(
                    "SELECT COUNT(*) FROM {table}"
                )))
                .fetch_one(&pool)
                .await
                .unwrap()
            }
        };
        assert!(
            !st.ingest("j1", 1, &r).await.unwrap(),
            "a stale attempt is ignored"
        );
        assert_eq!(count("group_results").await, 0);
        assert!(st.ingest("j1", 2, &r).await.unwrap());
        assert!(!st.ingest("j1", 2, &r).await.unwrap(), "stored once");
        for (t, n) in [
            ("group_results", 1),
            ("description_sets", 1),
            ("curves", 1),
            ("description_results", 1),
        ] {
            assert_eq!(count(t).await, n, "{t}");
        }
        let status: String = sqlx::query_scalar("SELECT status FROM jobs WHERE id = 'j1'")
            .fetch_one(&st.pool)
            .await
            .unwrap();
        assert_eq!(status, "completed");

        // An ingest that fails half-way (here: a table gone after the guarded update) rolls
        // back the update too, and leaves the connection usable for the next one.
        running_job("j2", 1, 1).await;
        sqlx::query("ALTER TABLE curves RENAME TO curves_away")
            .execute(&st.pool)
            .await
            .unwrap();
        assert!(st.ingest("j2", 1, &r).await.is_err());
        let status: String = sqlx::query_scalar("SELECT status FROM jobs WHERE id = 'j2'")
            .fetch_one(&st.pool)
            .await
            .unwrap();
        assert_eq!(status, "running", "the update was rolled back");
        assert_eq!(
            count("group_results").await,
            1,
            "no rows of the failed ingest"
        );
        sqlx::query("ALTER TABLE curves_away RENAME TO curves")
            .execute(&st.pool)
            .await
            .unwrap();
        assert!(st.ingest("j2", 1, &r).await.unwrap());
        assert_eq!(count("group_results").await, 2);
        assert_eq!(count("curves").await, 2);
    }

    #[tokio::test]
    async fn one_writer_at_a_time_and_readers_need_a_database() {
        let (p, _dir) = temp_db("lock");
        let e = Store::open_reader(&p)
            .await
            .err()
            .expect("missing")
            .to_string();
        assert!(e.contains("no such database"), "{e}");
        let w = Store::open_writer(&p).await.unwrap();
        let e = Store::open_writer(&p)
            .await
            .err()
            .expect("locked")
            .to_string();
        assert!(e.contains(&format!("pid {}", std::process::id())), "{e}");
        Store::open_reader(&p).await.expect("readers are welcome");
        drop(w);
        Store::open_writer(&p).await.expect("free again");
    }

    #[tokio::test]
    async fn the_lock_is_the_files_whatever_its_spelling() {
        let (p, dir) = temp_db("lock-spelling");
        let w = Store::open_writer(&p).await.unwrap();
        // A symlink to the file, a symlinked directory, and a detour through `..`.
        let link = dir.join("link.db");
        std::os::unix::fs::symlink(&p, &link).unwrap();
        let dlink = dir.join("dirlink");
        std::os::unix::fs::symlink(p.parent().unwrap(), &dlink).unwrap();
        std::fs::create_dir(dir.join("sub")).unwrap();
        let detour = dir.join("sub/..").join(p.file_name().unwrap());
        for other in [link, dlink.join(p.file_name().unwrap()), detour] {
            let e = Store::open_writer(&other)
                .await
                .err()
                .unwrap_or_else(|| panic!("{} opened beside the writer", other.display()))
                .to_string();
            assert!(e.contains("in use by another coordinator"), "{e}");
            assert!(
                e.contains(" UTC"),
                "a readable time, not epoch seconds: {e}"
            );
        }
        w.close().await.unwrap();
        Store::open_writer(&dir.join("link.db"))
            .await
            .expect("free again, through the link")
            .close()
            .await
            .unwrap();
    }

    #[tokio::test]
    async fn a_closed_store_is_one_self_contained_file() {
        let (p, dir) = temp_db("self-contained");
        let w = Store::open_writer(&p).await.unwrap();
        for i in 0..50 {
            sqlx::query(
                "INSERT INTO jobs (id, spec, arch, hidden, layers, heads, lr, split, seed_slot, seed, created_at, status, attempts)
                 VALUES (?, '{}', 'lstm_flat', 8, 1, 1, 0.001, 'random', ?, ?, 0, 'pending', 0)",
            )
            .bind(format!("j{i}"))
            .bind(i)
            .bind(i + 1)
            .execute(&w.pool)
            .await
            .unwrap();
        }
        let mut wal = p.clone().into_os_string();
        wal.push("-wal");
        assert!(
            std::fs::metadata(&wal).map(|m| m.len()).unwrap_or(0) > 0,
            "the writes are in the WAL while the store is open"
        );
        w.close().await.unwrap();
        assert_eq!(std::fs::metadata(&wal).map(|m| m.len()).unwrap_or(0), 0);
        // The `.db` file alone, copied elsewhere, is the database.
        std::fs::create_dir(dir.join("copy")).unwrap();
        let copy = dir.join("copy/alone.db");
        std::fs::copy(&p, &copy).unwrap();
        let r = Store::open_reader(&copy).await.unwrap();
        let n: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM jobs")
            .fetch_one(&r.pool)
            .await
            .unwrap();
        assert_eq!(n, 50, "every row, from the .db file alone");
    }

    #[tokio::test]
    async fn a_directory_is_not_a_database() {
        let (_, dir) = temp_db("dir-db");
        for e in [
            Store::open_reader(&dir).await.err().unwrap(),
            Store::open_writer(&dir).await.err().unwrap(),
        ] {
            let e = e.to_string();
            assert!(e.contains("is a directory"), "{e}");
        }
    }

    #[test]
    fn utc_times_read_as_dates() {
        assert_eq!(utc_time(0.0), "1970-01-01 00:00:00 UTC");
        assert_eq!(utc_time(951_782_400.0), "2000-02-29 00:00:00 UTC");
        // Checked against Python's datetime.fromtimestamp(1797603723, UTC).
        assert_eq!(utc_time(1_797_603_723.9), "2026-12-18 14:22:03 UTC");
    }
}
