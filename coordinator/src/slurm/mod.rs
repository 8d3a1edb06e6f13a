//! The Slurm backend: `coordinator sweep GRID --backend slurm` and `coordinator sync`.
//!
//! A sweep's missing jobs become one *submission*: a plan (JSON, on the shared filesystem)
//! that splits the trials into shards of `--per-task` trials, submitted as job arrays of at
//! most the cluster's `MaxArraySize` tasks. Array task `i` runs `worker run-shard`, which
//! writes one result file per trial; the coordinator, the only process that opens the
//! SQLite file, ingests those files (idempotently: a trial Slurm ran twice is stored once)
//! and follows the arrays with `squeue` (and `sacct` or `scontrol` for how tasks ended).
//! When every task of a submission is over, the trials that left no result lose their
//! attempt as a crash, and the sweep submits them again (resuming from their checkpoints)
//! until the crash limit. `--no-wait` submits and returns; `coordinator sync` ingests later.
//!
//! The store records submissions before `sbatch` runs and each array right after, so a
//! coordinator killed at any point finds, next time, what Slurm is running for it.

pub mod cluster;

use crate::backend::{Interrupted, Monitor};
use crate::prune::Pruner;
use crate::store::{now, JobStatus, QueuedJob, Store};
use anyhow::{bail, Context, Result};
use cluster::{Cluster, SbatchOptions};
use groundlab_shared::job::CODE_VERSION;
use groundlab_shared::protocol::JobOrder;
use groundlab_shared::shard::{self, Outcome, Plan, TaskProgress, TrialReport};
use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

#[derive(clap::ValueEnum, Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Backend {
    /// `worker serve` processes on this machine, over iceoryx2.
    #[default]
    Local,
    /// Job arrays on a Slurm cluster; results come back as files.
    Slurm,
}

#[derive(clap::Args, Debug, Clone)]
pub struct SlurmArgs {
    /// Where the jobs run.
    #[arg(long, value_enum, default_value_t = Backend::Local)]
    pub backend: Backend,
    /// Slurm partition (`sbatch --partition`).
    #[arg(long, help_heading = "Slurm")]
    pub partition: Option<String>,
    /// Slurm account (`sbatch --account`).
    #[arg(long, help_heading = "Slurm")]
    pub account: Option<String>,
    /// Time limit per array task (`sbatch --time`, e.g. `2-00:00:00`). A task that runs
    /// out is submitted again and resumes from its checkpoints.
    #[arg(long, help_heading = "Slurm")]
    pub time: Option<String>,
    /// Memory per array task (`sbatch --mem`, e.g. `16G`).
    #[arg(long, help_heading = "Slurm")]
    pub mem: Option<String>,
    /// Generic resources per task (`sbatch --gres`, e.g. `gpu:1`, `gpu:a100:1`).
    #[arg(long, help_heading = "Slurm")]
    pub gres: Option<String>,
    /// GPUs per array task (`sbatch --gpus-per-task`): for grids whose specs ask for CUDA
    /// (`device = "cuda"`), with a worker built with `--features cuda`. A task's trials
    /// (`--per-task`) take turns on its GPU, each as `cuda:0` (Slurm sets
    /// `CUDA_VISIBLE_DEVICES`).
    #[arg(long, value_name = "N", help_heading = "Slurm")]
    pub gpus_per_task: Option<usize>,
    /// Trials per array task, run one after the other (pack short trials to spare Slurm's
    /// scheduler, which starts a few tasks per second).
    #[arg(long, default_value_t = 1, help_heading = "Slurm")]
    pub per_task: usize,
    /// At most this many tasks of an array run at once (`--array=…%N`).
    #[arg(long, help_heading = "Slurm")]
    pub max_concurrent: Option<usize>,
    /// Split arrays below this many tasks even when the cluster allows more.
    #[arg(long, help_heading = "Slurm")]
    pub max_array_size: Option<usize>,
    /// A further sbatch option, passed as one argument (repeatable): `--sbatch-arg=--qos=long`.
    #[arg(
        long = "sbatch-arg",
        value_name = "OPTION",
        allow_hyphen_values = true,
        help_heading = "Slurm"
    )]
    pub sbatch_args: Vec<String>,
    /// Submit and return; `coordinator sync` ingests the results later.
    #[arg(long, help_heading = "Slurm")]
    pub no_wait: bool,
    /// Seconds between looks at Slurm and at the results directory.
    #[arg(long, default_value_t = 2.0, help_heading = "Slurm")]
    pub poll: f64,
}

/// The Slurm options as the backend takes them ([`SlurmArgs::options`]).
#[derive(Clone, Debug)]
pub struct SlurmOptions {
    pub backend: Backend,
    pub sbatch: SbatchOptions,
    pub per_task: usize,
    /// The user's cap on array sizes (the cluster's `MaxArraySize` applies as well).
    pub max_array_size: Option<usize>,
    pub no_wait: bool,
    pub poll: Duration,
}

impl SlurmArgs {
    /// The options; checked where the backend is Slurm (a local sweep ignores them).
    pub fn options(&self, threads: usize) -> Result<SlurmOptions> {
        let sbatch = if self.backend == Backend::Slurm {
            self.sbatch_options(threads)?
        } else {
            self.unchecked_sbatch(threads)
        };
        Ok(SlurmOptions {
            backend: self.backend,
            sbatch,
            per_task: self.per_task,
            max_array_size: self.max_array_size,
            no_wait: self.no_wait,
            poll: Duration::from_secs_f64(if self.poll > 0.0 && self.poll.is_finite() {
                self.poll
            } else {
                2.0
            }),
        })
    }

    fn unchecked_sbatch(&self, threads: usize) -> SbatchOptions {
        SbatchOptions {
            partition: self.partition.clone(),
            account: self.account.clone(),
            time: self.time.clone(),
            mem: self.mem.clone(),
            gres: self.gres.clone(),
            gpus_per_task: self.gpus_per_task,
            cpus_per_task: threads.max(1),
            max_concurrent: self.max_concurrent,
            extra: self.sbatch_args.clone(),
        }
    }

    fn sbatch_options(&self, threads: usize) -> Result<SbatchOptions> {
        let o = self.unchecked_sbatch(threads);
        o.validate().map_err(anyhow::Error::msg)?;
        if self.per_task == 0 {
            bail!("--per-task 0: an array task runs at least one trial");
        }
        if self.max_array_size == Some(0) {
            bail!("--max-array-size 0: must be at least 1");
        }
        if !(self.poll > 0.0 && self.poll.is_finite()) {
            bail!("--poll {}: must be a positive number of seconds", self.poll);
        }
        Ok(o)
    }
}

pub use crate::store::{Held, Submission};

fn absolute(p: &Path) -> Result<PathBuf> {
    Ok(if p.is_absolute() {
        p.to_path_buf()
    } else {
        std::env::current_dir()
            .context("cannot read the working directory")?
            .join(p)
    })
}

pub async fn submissions(
    store: &Store,
    sweep: Option<&str>,
    active_only: bool,
) -> Result<Vec<Submission>> {
    Ok(store.submissions(sweep, active_only).await?)
}

/// The trials a submission still carries (no result yet, attempt not given up).
pub async fn held(store: &Store, submission: i64) -> Result<Vec<Held>> {
    Ok(store.held(submission).await?)
}

/// A trial that ended without a result and without a crash (its submission never reached
/// Slurm): back to `pending`, the attempt closed as `interrupted`.
async fn release(store: &Store, h: &Held, why: &str) -> Result<()> {
    Ok(store.release_trial(&h.job.id, h.attempt(), why).await?)
}

async fn set_state(store: &Store, id: i64, state: &str) -> Result<()> {
    Ok(store.set_submission_state(id, state).await?)
}

/// Where a sweep's submissions live: `<runs-dir>/<sweep>/slurm/<id>`.
fn submission_dir(runs_dir: &Path, sweep: &str, id: i64) -> PathBuf {
    runs_dir.join(sweep).join("slurm").join(id.to_string())
}

/// The Slurm job name of a submission: the sweep and the submission, plus a short hash of
/// its directory, so that two databases never share a name (`scancel --name` uses it).
fn job_name(sweep: &str, id: i64, dir: &Path) -> String {
    use sha2::{Digest, Sha256};
    let h = Sha256::digest(dir.display().to_string().as_bytes());
    let hex: String = h.iter().take(4).map(|b| format!("{b:02x}")).collect();
    format!("gl-{sweep}-{id}-{hex}")
}

/// What one submission sends: recorded first, then written, then submitted.
pub struct SubmitSpec<'a> {
    pub sweep: &'a str,
    pub runs_dir: &'a Path,
    pub worker_bin: &'a Path,
    pub threads: usize,
    pub per_task: usize,
    pub max_array: usize,
    pub sbatch: &'a SbatchOptions,
}

/// Records, writes and submits one submission of `jobs`; returns it (active). With a
/// pruner, each trial's order names its next rung.
pub async fn submit(
    store: &Store,
    slurm: &dyn Cluster,
    s: &SubmitSpec<'_>,
    jobs: &[QueuedJob],
    pruner: Option<&Pruner>,
) -> Result<Submission> {
    let runs_dir = absolute(s.runs_dir)?;
    let workdir = std::env::current_dir().context("cannot read the working directory")?;
    let shards: Vec<&[QueuedJob]> = jobs.chunks(s.per_task).collect();
    // 1. Record: the submission, its trials, each job's new attempt.
    let (id, dir, name) = store
        .record_submission(s.sweep, &shards, |id| {
            let dir = submission_dir(&runs_dir, s.sweep, id);
            let name = job_name(s.sweep, id, &dir);
            (dir, name)
        })
        .await?;
    let plan_shards: Vec<Vec<JobOrder>> = shards
        .iter()
        .map(|chunk| {
            chunk
                .iter()
                .map(|j| order(j, s.sbatch.has_gpus(), pruner))
                .collect()
        })
        .collect();

    let sub = Submission {
        id,
        sweep: s.sweep.to_string(),
        dir: dir.clone(),
        job_name: name.clone(),
        state: "preparing".into(),
        arrays: Vec::new(),
    };
    match write_and_submit(store, slurm, s, &sub, plan_shards, &workdir).await {
        Ok(arrays) => {
            set_state(store, id, "active").await?;
            Ok(Submission {
                state: "active".into(),
                arrays,
                ..sub
            })
        }
        Err(e) => {
            // Nothing half-submitted stays behind: cancel what reached Slurm, hand the
            // trials back to the queue.
            let _ = slurm.cancel_by_name(&name);
            for h in held(store, id).await? {
                release(store, &h, "the submission failed").await?;
            }
            set_state(store, id, "ended").await?;
            Err(e)
        }
    }
}

/// A trial's order in a plan. On tasks with GPUs a CUDA trial runs on `cuda:0`: the task's
/// own GPU, whatever index the grid named (Slurm numbers a task's GPUs from 0).
fn order(j: &QueuedJob, gpus: bool, pruner: Option<&Pruner>) -> JobOrder {
    let spec = j.spec.clone();
    JobOrder {
        job_id: j.id.clone(),
        attempt: j.attempts + 1,
        stop_at: pruner.and_then(|p| p.stop_for(&j.id, &spec)),
        spec: if gpus {
            crate::dispatch::core::on_own_gpu(spec)
        } else {
            spec
        },
    }
}

/// Refuses a Slurm sweep whose trials ask for CUDA on tasks that get no GPU (each would
/// fail in its task); warns of CPU trials on tasks that hold a GPU. `jobs`: (all, CUDA).
pub fn check_devices(o: &SbatchOptions, jobs: (usize, usize)) -> Result<()> {
    let (all, cuda) = jobs;
    if cuda > 0 && !o.has_gpus() {
        bail!(
            "{cuda} of {all} trials ask for CUDA but the array tasks get no GPU: add --gpus-per-task 1 (or --gres gpu:1)"
        );
    }
    if o.has_gpus() && cuda < all {
        tracing::warn!(
            "{} of {all} trials run on the CPU in tasks that hold a GPU; sweep them separately to leave the GPUs to CUDA trials",
            all - cuda
        );
    }
    if let Some(n) = o.gpus_per_task.filter(|&n| n > 1) {
        tracing::warn!(
            "--gpus-per-task {n}: a task runs its trials one at a time on cuda:0, so {} of its GPUs stay idle",
            n - 1
        );
    }
    Ok(())
}

/// Where a Slurm sweep's trials run, in words (`sweep --dry-run`). `jobs`: (all, CUDA).
pub fn describe_placement(o: &SlurmOptions, jobs: (usize, usize)) -> Vec<String> {
    let (all, cuda) = jobs;
    let tasks = all.div_ceil(o.per_task.max(1));
    let gpus = match (o.sbatch.gpus_per_task, &o.sbatch.gres) {
        (Some(n), _) => format!(", {n} GPU{}", if n == 1 { "" } else { "s" }),
        (None, Some(g)) if o.sbatch.has_gpus() => format!(", --gres {g}"),
        _ => String::new(),
    };
    let mut out = vec![format!(
        "placement (Slurm): {all} trials in {tasks} array tasks of up to {} trials run in turn; each task asks for {} CPUs{gpus}",
        o.per_task, o.sbatch.cpus_per_task
    )];
    if cuda > 0 {
        out.push(if o.sbatch.has_gpus() {
            format!(
                "  {cuda} CUDA trials run on their task's GPU, as {} (Slurm sets CUDA_VISIBLE_DEVICES)",
                crate::dispatch::core::GPU_WORKER_DEVICE
            )
        } else {
            format!("  {cuda} trials ask for CUDA but the tasks get no GPU: the sweep refuses to submit (add --gpus-per-task 1)")
        });
    }
    out
}

async fn write_and_submit(
    store: &Store,
    slurm: &dyn Cluster,
    s: &SubmitSpec<'_>,
    sub: &Submission,
    shards: Vec<Vec<JobOrder>>,
    workdir: &Path,
) -> Result<Vec<(String, usize, usize)>> {
    let results = sub.results_dir();
    let logs = sub.dir.join("logs");
    if sub.dir.exists() {
        // Left by a database that no longer exists (submission ids restart with a new
        // one): its result files must not pass for this submission's.
        let aside = sub
            .dir
            .with_file_name(format!("{}.stale-{:.0}", sub.id, now()));
        std::fs::rename(&sub.dir, &aside)
            .with_context(|| format!("cannot move {} aside", sub.dir.display()))?;
        eprintln!(
            "{} was left by another database; moved to {}",
            sub.dir.display(),
            aside.display()
        );
    }
    for d in [&results.join("progress"), &logs] {
        std::fs::create_dir_all(d).with_context(|| format!("cannot create {}", d.display()))?;
    }
    let n = shards.len();
    let plan = Plan {
        protocol: groundlab_shared::PROTOCOL_VERSION,
        code_version: CODE_VERSION.to_string(),
        sweep: sub.sweep.clone(),
        submission: sub.id,
        results_dir: results,
        shards,
    };
    let plan_path = sub.dir.join("plan.json");
    shard::write_atomic(&plan_path, &serde_json::to_vec(&plan)?)
        .with_context(|| format!("cannot write {}", plan_path.display()))?;
    let mut arrays = Vec::new();
    let mut first = 0;
    while first < n {
        let tasks = (n - first).min(s.max_array);
        let script = sub.dir.join(format!("array-{first}.sh"));
        let text = cluster::batch_script(
            &format!(
                "groundlab sweep {}, submission {}, shards {first}..{}",
                sub.sweep,
                sub.id,
                first + tasks - 1
            ),
            s.worker_bin,
            &plan_path,
            first,
            s.threads,
        );
        shard::write_atomic(&script, text.as_bytes())
            .with_context(|| format!("cannot write {}", script.display()))?;
        let array = slurm
            .submit_array(&script, tasks, &sub.job_name, &logs, workdir, s.sbatch)
            .with_context(|| format!("submitting {}", script.display()))?;
        store.record_array(sub.id, &array, first, tasks).await?;
        tracing::info!(array = %array, first, tasks, "submitted");
        arrays.push((array, first, tasks));
        first += tasks;
    }
    Ok(arrays)
}

/// Counters of the work `sync` did.
#[derive(Clone, Debug, Default)]
pub struct Synced {
    pub ingested: usize,
    /// Rung reports of a pruned sweep stored.
    pub rungs: usize,
    pub errors: usize,
    pub lost: usize,
    pub live_tasks: usize,
    pub ended_submissions: usize,
}

/// What a sync remembers between polls (for the display only).
#[derive(Default)]
pub struct Follow {
    /// The pruner of each followed sweep that prunes, by sweep name: rung reports feed it,
    /// and its decisions are stored as they come.
    pub pruners: HashMap<String, Pruner>,
    shown: HashMap<(i64, usize), (String, u32)>,
    warned_held: BTreeSet<String>,
    pub ingest_time: Duration,
}

fn read_report(path: &Path, h: &Held) -> std::result::Result<TrialReport, String> {
    let bytes = std::fs::read(path).map_err(|e| format!("cannot read {}: {e}", path.display()))?;
    let r: TrialReport = serde_json::from_slice(&bytes)
        .map_err(|e| format!("{}: not a trial result: {e}", path.display()))?;
    if r.job_id != h.job.id || r.attempt != h.attempt() {
        return Err(format!(
            "{} holds job {} attempt {}, not job {} attempt {}",
            path.display(),
            r.job_id,
            r.attempt,
            h.job.id,
            h.attempt()
        ));
    }
    Ok(r)
}

/// One look at the submissions: ingest new result files, show progress, and end the
/// submissions whose tasks are all over (their trials without a result lose the attempt).
pub async fn sync_once(
    store: &Store,
    slurm: &dyn Cluster,
    subs: &mut Vec<Submission>,
    crash_limit: u32,
    monitor: &mut dyn Monitor,
    follow: &mut Follow,
) -> Result<Synced> {
    let mut out = Synced::default();
    for sub in subs.iter_mut() {
        // Slurm first, files second: a task that Slurm says is over wrote its files before
        // it ended, so this scan sees all of them.
        let arrays: Vec<String> = sub.arrays.iter().map(|a| a.0.clone()).collect();
        let live = if sub.state == "preparing" {
            // A coordinator died while submitting: what reached Slurm under this name is
            // cancelled, and the trials go back to the queue.
            slurm.cancel_by_name(&sub.job_name).with_context(|| {
                format!("cancelling the unfinished submission {}", sub.job_name)
            })?;
            Vec::new()
        } else {
            slurm.live_tasks(&arrays)?
        };
        out.live_tasks += live.len();
        for t in &live {
            if t.state == "PENDING" && (t.reason.contains("Held") || t.reason.contains("held")) {
                let key = format!("{}_{}", t.array, t.task);
                if follow.warned_held.insert(key.clone()) {
                    eprintln!(
                        "Slurm holds task {key} ({}): `scontrol release {key}` lets it run",
                        t.reason
                    );
                }
            }
        }
        let results = sub.results_dir();
        // Most polls find nothing new: look for files by (job, attempt) alone, and read
        // the jobs' specs only when some have arrived.
        let keys = store.held_keys(sub.id).await?;
        let arrived: BTreeSet<String> = keys
            .into_iter()
            .filter(|(job, attempt)| shard::result_path(&results, job, *attempt as u32).exists())
            .map(|(job, _)| job)
            .collect();
        let ready = if arrived.is_empty() {
            Vec::new()
        } else {
            held(store, sub.id).await?
        };
        for h in ready.into_iter().filter(|h| arrived.contains(&h.job.id)) {
            let path = shard::result_path(&results, &h.job.id, h.attempt());
            let t0 = Instant::now();
            let report = read_report(&path, &h);
            let shown = follow.shown.remove(&(sub.id, h.shard)).is_some();
            if !shown {
                let resumed = report.as_ref().ok().and_then(|r| r.resumed_from);
                monitor.job_started(h.shard, &h.job, h.attempt(), resumed);
            }
            // A run that reported an error is not retried; an unreadable file counts as a
            // crash (the next attempt writes a file of its own).
            let (reason, crashed) = match report {
                Ok(TrialReport {
                    outcome: Outcome::Finished(r),
                    ..
                }) => {
                    if store.ingest(&h.job.id, h.attempt(), &r).await? {
                        out.ingested += 1;
                        follow.ingest_time += t0.elapsed();
                        monitor.job_finished(h.shard, &h.job, &r);
                        if r.status == groundlab_shared::run::RunStatus::Failed {
                            drop_out(store, follow, &sub.sweep, &h.job.id, monitor).await?;
                        }
                    }
                    continue;
                }
                Ok(TrialReport {
                    outcome: Outcome::Rung(r),
                    ..
                }) => {
                    let pruner = follow.pruners.get_mut(&sub.sweep);
                    // Without the sweep's pruner (a grid that no longer prunes) the report
                    // is kept, ranked by the default metric.
                    let metric = pruner
                        .as_ref()
                        .map_or(r.mean_f1, |p| p.config().metric.of(&r));
                    if store
                        .record_rung(&h.job.id, h.attempt(), r.rung, &r, metric)
                        .await?
                    {
                        out.rungs += 1;
                        follow.ingest_time += t0.elapsed();
                        monitor.job_stopped(h.shard, &h.job, r.rung, metric);
                        if let Some(p) = pruner {
                            p.record(&h.job.id, r.rung, metric, r.loss);
                            if p.next(&h.job.id) != crate::prune::Next::Wait {
                                store.unpark(std::slice::from_ref(&h.job.id)).await?;
                            }
                            decide(store, &sub.sweep, p, monitor).await?;
                        }
                    }
                    continue;
                }
                Ok(TrialReport {
                    outcome: Outcome::Error { reason },
                    ran_on,
                    ..
                }) => (format!("{reason} (on {ran_on})"), false),
                Err(reason) => (reason, true),
            };
            let st = store
                .end_attempt_without_result(&h.job.id, h.attempt(), crashed, &reason, crash_limit)
                .await?;
            if crashed {
                out.lost += 1;
            } else {
                out.errors += 1;
            }
            monitor.job_lost(h.shard, &h.job, &reason, st);
            if st == Some(JobStatus::Error) {
                drop_out(store, follow, &sub.sweep, &h.job.id, monitor).await?;
            }
        }
        show_progress(store, sub, monitor, follow).await?;
        if live.is_empty() {
            let left = held(store, sub.id).await?;
            // How tasks ended is asked only when some trial lacks its result.
            let states: BTreeMap<String, BTreeMap<usize, String>> =
                if sub.state == "preparing" || left.is_empty() {
                    BTreeMap::new()
                } else {
                    arrays
                        .iter()
                        .map(|a| (a.clone(), slurm.final_states(a)))
                        .collect()
                };
            let mut charged = BTreeSet::new();
            for h in left {
                if sub.state == "preparing" {
                    release(store, &h, "the coordinator stopped while submitting").await?;
                    continue;
                }
                // A shard runs its trials in order: the first one without a result is the
                // one its task was running (or failed to start); it is charged the crash.
                // Those after it never started and go back to the queue uncharged.
                if !charged.insert(h.shard) {
                    release(store, &h, "its array task ended before reaching it").await?;
                    follow.shown.remove(&(sub.id, h.shard));
                    monitor.job_lost(
                        h.shard,
                        &h.job,
                        "its array task ended before reaching it",
                        Some(JobStatus::Pending),
                    );
                    continue;
                }
                let reason = match sub.array_of(h.shard) {
                    Some((a, task)) => {
                        let how = states
                            .get(a)
                            .and_then(|m| m.get(&task))
                            .cloned()
                            .unwrap_or_else(|| "(Slurm no longer knows how)".into());
                        format!("Slurm task {a}_{task} ended {how} without this trial's result")
                    }
                    None => "its array was never submitted".into(),
                };
                let st = store
                    .end_attempt_without_result(&h.job.id, h.attempt(), true, &reason, crash_limit)
                    .await?;
                out.lost += 1;
                follow.shown.remove(&(sub.id, h.shard));
                monitor.job_lost(h.shard, &h.job, &reason, st);
                if st == Some(JobStatus::Error) {
                    drop_out(store, follow, &sub.sweep, &h.job.id, monitor).await?;
                }
            }
            set_state(store, sub.id, "ended").await?;
            sub.state = "ended".into();
            out.ended_submissions += 1;
        }
    }
    subs.retain(|s| s.state != "ended");
    Ok(out)
}

/// The pruner's promotions now, stored (the promoted trials are `pending` again, and the
/// sweep's next submission carries them to their next rung).
async fn decide(
    store: &Store,
    sweep: &str,
    p: &mut Pruner,
    monitor: &mut dyn Monitor,
) -> Result<()> {
    let d = p.decide();
    if !d.is_empty() {
        let c = p.config();
        store
            .record_decisions(sweep, c.method.name(), &c.metric.name(), &d)
            .await?;
        monitor.decided(&d);
    }
    Ok(())
}

/// A trial of a pruned sweep ended before its rungs were behind it.
async fn drop_out(
    store: &Store,
    follow: &mut Follow,
    sweep: &str,
    job: &str,
    monitor: &mut dyn Monitor,
) -> Result<()> {
    if let Some(p) = follow.pruners.get_mut(sweep) {
        p.job_out(job);
        decide(store, sweep, p, monitor).await?;
    }
    Ok(())
}

/// Reads the running tasks' progress files into the display.
async fn show_progress(
    store: &Store,
    sub: &Submission,
    monitor: &mut dyn Monitor,
    follow: &mut Follow,
) -> Result<()> {
    let dir = sub.results_dir().join("progress");
    let Ok(entries) = std::fs::read_dir(&dir) else {
        return Ok(());
    };
    let mut jobs: Option<HashMap<String, Held>> = None;
    for e in entries.flatten() {
        let name = e.file_name();
        if name.to_string_lossy().starts_with('.') {
            continue;
        }
        let Ok(bytes) = std::fs::read(e.path()) else {
            continue;
        };
        let Ok(p) = serde_json::from_slice::<TaskProgress>(&bytes) else {
            continue;
        };
        let key = (sub.id, p.shard);
        let known = follow.shown.get(&key) == Some(&(p.job_id.clone(), p.attempt));
        if !known {
            let map = match &mut jobs {
                Some(m) => m,
                None => jobs.insert(
                    held(store, sub.id)
                        .await?
                        .into_iter()
                        .map(|h| (h.job.id.clone(), h))
                        .collect(),
                ),
            };
            let Some(h) = map.get(&p.job_id).filter(|h| h.attempt() == p.attempt) else {
                continue;
            };
            monitor.job_started(p.shard, &h.job, h.attempt(), p.resumed_from);
            follow.shown.insert(key, (p.job_id.clone(), p.attempt));
        }
        if p.loss.is_finite() {
            monitor.progress(p.shard, p.step, p.total, p.loss);
        }
    }
    Ok(())
}

/// What a Slurm sweep did.
#[derive(Clone, Debug, Default)]
pub struct SlurmStats {
    pub submissions: usize,
    pub submitted_trials: usize,
    pub synced: Synced,
    pub ingest_time: Duration,
}

/// Runs a sweep's missing jobs on Slurm: follows the submissions already out, submits what
/// is missing, and (unless `no_wait`) waits, re-submitting lost trials until each job has a
/// result or has reached the crash limit.
#[allow(clippy::too_many_arguments)]
pub async fn run(
    store: &Store,
    slurm: &dyn Cluster,
    sweep: &str,
    spec: &SubmitSpec<'_>,
    args: &SlurmOptions,
    crash_limit: u32,
    monitor: &mut dyn Monitor,
    stop: &AtomicBool,
    pruner: Option<Pruner>,
) -> Result<SlurmStats> {
    let mut stats = SlurmStats::default();
    let mut follow = Follow::default();
    let prunes = pruner.is_some();
    if let Some(mut p) = pruner {
        // What the stored reports allow already (a later run of a grid promotes what an
        // earlier one stopped), and the stopped jobs whose configuration went on already.
        decide(store, sweep, &mut p, monitor).await?;
        let ready: Vec<String> = store
            .parked(sweep)
            .await?
            .into_iter()
            .filter(|j| p.next(&j.id) != crate::prune::Next::Wait)
            .map(|j| j.id)
            .collect();
        store.unpark(&ready).await?;
        follow.pruners.insert(sweep.to_string(), p);
    }
    let mut subs = submissions(store, Some(sweep), true).await?;
    if !subs.is_empty() {
        eprintln!(
            "following {} earlier submission(s) of sweep {sweep}: {}",
            subs.len(),
            subs.iter()
                .map(|s| s.job_name.clone())
                .collect::<Vec<_>>()
                .join(", ")
        );
    }
    let poll = args.poll;
    loop {
        let s = sync_once(store, slurm, &mut subs, crash_limit, monitor, &mut follow).await?;
        add(&mut stats.synced, &s);
        if subs.is_empty() {
            let queue = store.queue(sweep, !prunes).await?;
            if queue.is_empty() {
                if let Some(p) = follow.pruners.get(sweep) {
                    let stopped = p.stopped();
                    if !stopped.is_empty() {
                        let c = p.config();
                        store
                            .record_decisions(sweep, c.method.name(), &c.metric.name(), &stopped)
                            .await?;
                        monitor.decided(&stopped);
                    }
                }
                break;
            }
            let sub = submit(store, slurm, spec, &queue, follow.pruners.get(sweep)).await?;
            stats.submissions += 1;
            stats.submitted_trials += queue.len();
            eprintln!(
                "submitted {} trials of sweep {sweep} in {} array task(s) as {} (Slurm array{} {}); files under {}",
                queue.len(),
                sub.arrays.iter().map(|a| a.2).sum::<usize>(),
                sub.job_name,
                if sub.arrays.len() == 1 { "" } else { "s" },
                sub.arrays.iter().map(|a| a.0.clone()).collect::<Vec<_>>().join(", "),
                sub.dir.display()
            );
            subs.push(sub);
        }
        if args.no_wait {
            break;
        }
        monitor.tick();
        if stopped_during(poll, stop).await {
            return Err(Interrupted::SLURM.into());
        }
    }
    stats.ingest_time = follow.ingest_time;
    Ok(stats)
}

fn add(a: &mut Synced, b: &Synced) {
    a.ingested += b.ingested;
    a.rungs += b.rungs;
    a.errors += b.errors;
    a.lost += b.lost;
    a.live_tasks = b.live_tasks;
    a.ended_submissions += b.ended_submissions;
}

/// How `sync` follows the submissions.
#[derive(Clone, Copy, Debug)]
pub struct Following {
    /// Keep following until every submission has ended.
    pub wait: bool,
    /// Between looks at Slurm.
    pub poll: Duration,
    /// A trial lost this many times ends in `error`.
    pub crash_limit: u32,
}

/// `coordinator sync`: ingests what the open submissions' tasks wrote, ends those whose
/// tasks are over; with `wait`, until none is left.
pub async fn sync(
    store: &Store,
    slurm: &dyn Cluster,
    mut subs: Vec<Submission>,
    how: Following,
    monitor: &mut dyn Monitor,
    stop: &AtomicBool,
    pruners: HashMap<String, Pruner>,
) -> Result<Synced> {
    let Following {
        wait,
        poll,
        crash_limit,
    } = how;
    let mut total = Synced::default();
    let mut follow = Follow {
        pruners,
        ..Follow::default()
    };
    loop {
        let s = sync_once(store, slurm, &mut subs, crash_limit, monitor, &mut follow).await?;
        add(&mut total, &s);
        if !wait || subs.is_empty() {
            return Ok(total);
        }
        if stopped_during(poll, stop).await {
            return Err(Interrupted::SLURM.into());
        }
    }
}

/// Waits `poll`; true (at once) if the user pressed Ctrl-C meanwhile.
async fn stopped_during(poll: Duration, stop: &AtomicBool) -> bool {
    let t0 = Instant::now();
    while t0.elapsed() < poll {
        if stop.load(Ordering::Relaxed) {
            return true;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    false
}

/// The largest array this cluster (and the user) allows.
pub fn array_limit(slurm: &dyn Cluster, user: Option<usize>) -> Result<usize> {
    let cluster = slurm.max_array_size().context("reading MaxArraySize")?;
    Ok(user.unwrap_or(usize::MAX).min(cluster).max(1))
}

#[cfg(test)]
mod tests;
