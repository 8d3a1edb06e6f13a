//! `worker run-shard`: one Slurm array task. It reads its share of a submission's plan
//! ([`groundlab_shared::shard::Plan`]) and runs those trials one after the other, each
//! leaving one result file, written atomically, in the plan's results directory. It never
//! opens the SQLite file: the coordinator ingests the files.
//!
//! A task that Slurm runs again (a requeue, or a relaunch after a controller crash) skips
//! the trials whose result file exists and resumes the others from their checkpoints, which
//! live in each run's directory on the shared filesystem.

use crate::train::{train_to, Observer};
use anyhow::{bail, Context, Result};
use clap::Args;
use groundlab_shared::job::CODE_VERSION;
use groundlab_shared::protocol::JobOrder;
use groundlab_shared::run::RunOutcome;
use groundlab_shared::shard::{self, Outcome, Plan, TaskProgress, TrialReport};
use std::ops::ControlFlow;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

#[derive(Args, Debug)]
pub struct RunShardArgs {
    /// The submission's plan (written by `coordinator sweep --backend slurm`).
    #[arg(long)]
    pub plan: PathBuf,
    /// The shard to run. Default: `--shard-offset` + `$SLURM_ARRAY_TASK_ID`.
    #[arg(long)]
    pub shard: Option<usize>,
    /// Added to `$SLURM_ARRAY_TASK_ID` (a submission split into several arrays).
    #[arg(long, default_value_t = 0)]
    pub shard_offset: usize,
}

const PROGRESS_EVERY: Duration = Duration::from_secs(1);

struct ProgressFile {
    path: PathBuf,
    shard: usize,
    job_id: String,
    attempt: u32,
    resumed_from: Option<usize>,
    last: Option<Instant>,
}

impl ProgressFile {
    fn write(&mut self, step: usize, total: usize, loss: f64) {
        let p = TaskProgress {
            shard: self.shard,
            job_id: self.job_id.clone(),
            attempt: self.attempt,
            step,
            total,
            loss,
            resumed_from: self.resumed_from,
        };
        // Progress is for display only: a failed write must not fail the trial.
        if let Err(e) = shard::write_atomic_unsynced(
            &self.path,
            &serde_json::to_vec(&p).expect("progress serializes"),
        ) {
            tracing::debug!(error = %e, "progress file not written");
        }
        self.last = Some(Instant::now());
    }
}

impl Observer for ProgressFile {
    fn step(&mut self, step: usize, total: usize, loss: f64) -> ControlFlow<()> {
        if self.last.is_none_or(|t| t.elapsed() >= PROGRESS_EVERY) || step == total {
            self.write(step, total, loss);
        }
        ControlFlow::Continue(())
    }
}

fn ran_on(shard: usize) -> String {
    let host = std::fs::read_to_string("/proc/sys/kernel/hostname").unwrap_or_default();
    let task = match (
        std::env::var("SLURM_ARRAY_JOB_ID"),
        std::env::var("SLURM_ARRAY_TASK_ID"),
    ) {
        (Ok(j), Ok(t)) => format!("slurm {j}_{t}"),
        _ => "outside slurm".to_string(),
    };
    format!(
        "{}, {task}, shard {shard}, pid {}",
        host.trim(),
        std::process::id()
    )
}

fn read_plan(path: &Path) -> Result<Plan> {
    let bytes =
        std::fs::read(path).with_context(|| format!("cannot read the plan {}", path.display()))?;
    serde_json::from_slice(&bytes)
        .with_context(|| format!("{}: not a groundlab plan", path.display()))
}

fn run_trial(order: &JobOrder, shard: usize, results: &Path) -> (Outcome, Option<usize>) {
    let resumed_from = crate::train::checkpoint::latest_step(&order.spec.out_dir);
    let mut progress = ProgressFile {
        path: shard::progress_path(results, shard),
        shard,
        job_id: order.job_id.clone(),
        attempt: order.attempt,
        resumed_from,
        last: None,
    };
    progress.write(resumed_from.unwrap_or(0), order.spec.steps, f64::NAN);
    // A panic in one trial is that trial's error, not the end of the task's other trials.
    let run = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        train_to(&order.spec, true, order.stop_at, &mut progress)
    }));
    let outcome = match run {
        Ok(Ok(RunOutcome::Finished(r))) => Outcome::Finished(r),
        Ok(Ok(RunOutcome::Rung(report))) => Outcome::Rung(report),
        Ok(Err(e)) => Outcome::Error {
            reason: format!("{e:#}"),
        },
        Err(_) => Outcome::Error {
            reason: "the training code panicked".into(),
        },
    };
    (outcome, resumed_from)
}

pub fn run(a: RunShardArgs) -> Result<()> {
    let plan = read_plan(&a.plan)?;
    let shard = match a.shard {
        Some(s) => s,
        None => {
            let t = std::env::var("SLURM_ARRAY_TASK_ID")
                .context("no --shard and no $SLURM_ARRAY_TASK_ID (not a Slurm array task?)")?;
            let t: usize = t
                .trim()
                .parse()
                .with_context(|| format!("$SLURM_ARRAY_TASK_ID = {t:?}: not a number"))?;
            a.shard_offset + t
        }
    };
    let Some(orders) = plan.shards.get(shard) else {
        bail!(
            "{}: shard {shard} does not exist (the plan has {})",
            a.plan.display(),
            plan.shards.len()
        );
    };
    let results = &plan.results_dir;
    std::fs::create_dir_all(results.join("progress"))
        .with_context(|| format!("cannot create {}", results.display()))?;
    let here = ran_on(shard);
    // A worker of another version would store numbers under ids that promise this
    // version's code: every trial reports the mismatch instead of running.
    let mismatch = (plan.protocol != groundlab_shared::PROTOCOL_VERSION
        || plan.code_version != CODE_VERSION)
        .then(|| {
            format!(
                "this worker is groundlab {CODE_VERSION} (protocol {}); the plan needs {} (protocol {}): install the coordinator's version on the cluster",
                groundlab_shared::PROTOCOL_VERSION,
                plan.code_version,
                plan.protocol
            )
        });
    let mut ran = 0;
    for order in orders {
        let path = shard::result_path(results, &order.job_id, order.attempt);
        if path.exists() {
            tracing::info!(job = %order.job_id, "result already written (task ran before); skipped");
            continue;
        }
        tracing::info!(job = %order.job_id, attempt = order.attempt, shard, "trial starts");
        let (outcome, resumed_from) = match &mismatch {
            Some(reason) => (
                Outcome::Error {
                    reason: reason.clone(),
                },
                None,
            ),
            None => run_trial(order, shard, results),
        };
        let report = TrialReport {
            job_id: order.job_id.clone(),
            attempt: order.attempt,
            code_version: CODE_VERSION.to_string(),
            ran_on: here.clone(),
            resumed_from,
            outcome,
        };
        let bytes = serde_json::to_vec(&report).context("a result that cannot be encoded")?;
        shard::write_atomic(&path, &bytes)
            .with_context(|| format!("cannot write {}", path.display()))?;
        ran += 1;
    }
    let _ = std::fs::remove_file(shard::progress_path(results, shard));
    tracing::info!(shard, ran, of = orders.len(), "shard done");
    Ok(())
}
