//! What the two backends (local workers in `dispatch`, Slurm arrays in `slurm`) share with
//! whoever runs them: the [`Monitor`] a display implements, the [`Interrupted`] error of a
//! Ctrl-C, and the environment every worker process gets. Neither backend depends on the
//! other.

use crate::store::{JobStatus, QueuedJob};
use groundlab_shared::run::RunResult;

/// What a caller wants to see while a sweep runs.
pub trait Monitor {
    /// `gpu`: the GPU a GPU worker runs on (`None`: a CPU worker).
    fn worker_started(&mut self, _worker: usize, _pid: u32, _gpu: Option<u32>) {}
    fn job_started(
        &mut self,
        _worker: usize,
        _job: &QueuedJob,
        _attempt: u32,
        _resumed_from: Option<usize>,
    ) {
    }
    fn progress(&mut self, _worker: usize, _step: usize, _total: usize, _loss: f64) {}
    fn job_finished(&mut self, _worker: usize, _job: &QueuedJob, _result: &RunResult) {}
    /// `new_status`: the job's status now (`None`: the attempt was no longer current).
    fn job_lost(
        &mut self,
        _worker: usize,
        _job: &QueuedJob,
        _reason: &str,
        _new_status: Option<JobStatus>,
    ) {
    }
    /// A pruned sweep's job stopped at the rung at step `rung`, scoring `metric` there.
    fn job_stopped(&mut self, _worker: usize, _job: &QueuedJob, _rung: usize, _metric: f64) {}
    /// The pruner promoted (`promoted`) or left stopped configurations.
    fn decided(&mut self, _decisions: &[crate::prune::Decision]) {}
    fn tick(&mut self) {}
}

/// The sweep was stopped by the user (Ctrl-C); what happens to its jobs depends on where
/// they ran (the message says).
#[derive(Debug, thiserror::Error)]
#[error("interrupted: {0}")]
pub struct Interrupted(pub &'static str);

impl Interrupted {
    pub const LOCAL: Interrupted = Interrupted(
        "running jobs go back to the queue and resume from their checkpoints next time",
    );
    pub const SLURM: Interrupted = Interrupted(
        "Slurm keeps running the submitted tasks; `coordinator sync` (or the same sweep command) collects their results, `scancel --name=<job name>` stops them",
    );
}

/// Workers keep the memory they free: a training step frees and re-allocates the same
/// tensor sizes, and memory handed back to the kernel is zero-filled again on its next page
/// fault (≈ 15 % of a one-step job's time, measured in docs/perf-history.md, "Trials per second through Slurm"). A value the user
/// set is kept.
pub const MIMALLOC_PURGE: (&str, &str) = ("MIMALLOC_PURGE_DELAY", "-1");
