//! The dispatcher's state machine: plain data in, actions out. It owns the queue, what each
//! worker slot is doing, the leases, the crash limit and the timeouts; it spawns, sends,
//! kills and stores nothing itself. The driver (`super::run`) feeds it what the worker
//! processes and their links did, with the time, and carries out the [`Action`]s it returns
//! in order; the unit tests below feed it by hand with a virtual clock.
//!
//! Why a pure core: every fault rule (a lease that expires, a result from an attempt that
//! is no longer current, a worker that dies before its handshake) is a few lines here, and
//! each is tested without processes or sleeps; the end-to-end tests in `tests/` still run
//! the real binaries over iceoryx2.

use crate::prune::{Decision, Next, Pruner};
use crate::store::{after_lost_attempt, JobStatus, QueuedJob};
use groundlab_shared::job::CODE_VERSION;
use groundlab_shared::protocol::{JobOrder, ToCoordinator, ToWorker};
use groundlab_shared::run::{RunResult, RunSpec, RunStatus, RungReport, StopAt};
use std::collections::{HashMap, VecDeque};
use std::time::{Duration, Instant};

/// Where a worker slot runs its jobs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Place {
    /// A CPU worker. In a sweep without GPUs it takes every job (a job that names a CUDA
    /// device then runs, or fails, on whatever device the worker has).
    Cpu,
    /// A worker started with `CUDA_VISIBLE_DEVICES=<gpu>`: it sees that one GPU as `cuda:0`
    /// and takes only the jobs whose spec asks for CUDA.
    Gpu(u32),
}

impl Place {
    /// The slots of a sweep: `cpu` CPU workers, then `per_gpu` workers for each of `gpus`
    /// (slot numbers in that order, GPU workers of one GPU side by side).
    pub fn slots(cpu: usize, gpus: &[u32], per_gpu: usize) -> Vec<Place> {
        let mut v = vec![Place::Cpu; cpu];
        for &g in gpus {
            v.extend(std::iter::repeat_n(Place::Gpu(g), per_gpu));
        }
        v
    }

    /// The GPU, for the store and the display.
    pub fn gpu(self) -> Option<u32> {
        match self {
            Place::Cpu => None,
            Place::Gpu(g) => Some(g),
        }
    }
}

/// The device a GPU worker's orders name: the one GPU it sees.
pub const GPU_WORKER_DEVICE: &str = "cuda:0";

/// The spec as a worker that sees one GPU (a `--gpus` worker, a Slurm task with its GPU)
/// runs it: a CUDA job on [`GPU_WORKER_DEVICE`], whatever index the grid named.
pub fn on_own_gpu(mut spec: RunSpec) -> RunSpec {
    if spec.wants_cuda() {
        spec.device = GPU_WORKER_DEVICE.into();
    }
    spec
}

/// How a local sweep places its jobs, in words (`sweep --dry-run`): which slots take the
/// CPU jobs and which the CUDA jobs, per GPU. `jobs`: (jobs on the CPU, jobs asking for
/// CUDA). The same rule as [`Core::new`], which fails where this says "cannot run".
pub fn describe_placement(slots: &[Place], jobs: (usize, usize)) -> Vec<String> {
    let (cpu_jobs, cuda_jobs) = jobs;
    let list = |ks: &[usize]| -> String {
        ks.iter()
            .map(|k| k.to_string())
            .collect::<Vec<_>>()
            .join(", ")
    };
    let cpu: Vec<usize> = (0..slots.len())
        .filter(|&k| slots[k] == Place::Cpu)
        .collect();
    let mut per_gpu: std::collections::BTreeMap<u32, Vec<usize>> = Default::default();
    for (k, p) in slots.iter().enumerate() {
        if let Place::Gpu(g) = p {
            per_gpu.entry(*g).or_default().push(k);
        }
    }
    let mut out = Vec::new();
    if per_gpu.is_empty() {
        out.push(format!(
            "placement: {} jobs on {} CPU workers (workers {})",
            cpu_jobs + cuda_jobs,
            cpu.len(),
            list(&cpu)
        ));
        if cuda_jobs > 0 {
            out.push(format!(
                "  {cuda_jobs} of them ask for CUDA: without --gpus they run on these workers, which then need a build with --features cuda and a GPU they can see"
            ));
        }
        return out;
    }
    out.push(if cpu_jobs == 0 {
        "placement: no CPU jobs".to_string()
    } else if cpu.is_empty() {
        format!("placement: {cpu_jobs} CPU jobs cannot run: no CPU workers")
    } else {
        format!(
            "placement: {cpu_jobs} CPU jobs on {} CPU workers (workers {})",
            cpu.len(),
            list(&cpu)
        )
    });
    let gpu_slots: usize = per_gpu.values().map(Vec::len).sum();
    let gpus: Vec<String> = per_gpu
        .iter()
        .map(|(g, ks)| format!("GPU {g}: workers {}", list(ks)))
        .collect();
    out.push(format!(
        "  {cuda_jobs} CUDA jobs on {gpu_slots} GPU workers ({}); each worker sees only its GPU, as {GPU_WORKER_DEVICE}",
        gpus.join("; ")
    ));
    out
}

/// The rules the core applies.
#[derive(Clone, Debug)]
pub struct Rules {
    /// The worker slots and where each runs its jobs (see [`Place::slots`]).
    pub slots: Vec<Place>,
    /// A busy worker silent for this long is presumed dead.
    pub lease: Duration,
    pub job_timeout: Option<Duration>,
    pub crash_limit: u32,
    /// A worker that has not said hello by then is presumed broken.
    pub handshake_timeout: Duration,
    /// Consecutive workers that fail before their handshake: the binary is broken, stop.
    pub max_bad_starts: usize,
    /// The worker binary, named in the errors that stop a sweep.
    pub worker_bin: String,
}

/// What the driver does for the core, in the order given.
#[derive(Debug)]
pub enum Action {
    /// Start worker process `worker` with fresh services for `generation` (a replaced
    /// worker's leftovers can never reach the new one).
    Spawn {
        worker: usize,
        generation: usize,
        place: Place,
    },
    Send {
        worker: usize,
        msg: ToWorker,
    },
    /// Kill the worker process and wait for it (its job, if any, is handled by the actions
    /// that follow).
    Kill {
        worker: usize,
    },
    /// Record that attempt `attempt` of job `job_id` starts on `worker`; the `Send` of the
    /// order follows.
    StartAttempt {
        worker: usize,
        job_id: String,
        attempt: u32,
        place: Place,
    },
    /// Store a result of the job's current attempt.
    Ingest {
        worker: usize,
        job: Box<QueuedJob>,
        attempt: u32,
        result: Box<RunResult>,
    },
    /// Record that an attempt ended without a result: `crashed` (the worker died) or an
    /// error the run reported, for `reason`; the job's new status is `status` (pending:
    /// queued again), stored with `stored` as its reason.
    EndAttempt {
        worker: usize,
        job: Box<QueuedJob>,
        attempt: u32,
        crashed: bool,
        reason: String,
        status: JobStatus,
        stored: String,
    },
    /// Store that the job stopped at the rung at step `rung` (a pruned sweep): its report
    /// and `metric`, the value the pruner ranks; the job is `pruned` until promoted.
    Rung {
        worker: usize,
        job: Box<QueuedJob>,
        attempt: u32,
        rung: usize,
        report: Box<RungReport>,
        metric: f64,
    },
    /// Store the pruner's decisions: promotions (the promoted jobs are queued again), or,
    /// at the end of the sweep, the configurations it leaves stopped at a rung.
    Decisions(Vec<Decision>),
    /// For the display: the worker began the job (and from which checkpoint step).
    JobStarted {
        worker: usize,
        job: Box<QueuedJob>,
        attempt: u32,
        resumed_from: Option<usize>,
    },
    Progress {
        worker: usize,
        step: usize,
        total: usize,
        loss: f64,
    },
    /// Nothing is queued or running: ask every live worker to exit, then the sweep is done.
    Shutdown,
    /// The sweep cannot go on: kill every worker and fail with this message.
    Fail(String),
    /// Ctrl-C: kill every worker; the jobs they ran go back to the queue (the store's
    /// recovery resumes them from their checkpoints next time).
    Interrupted {
        returned: Vec<String>,
    },
}

#[derive(Debug)]
enum Phase {
    Handshake,
    Idle,
    Busy {
        job: Box<QueuedJob>,
        attempt: u32,
        since: Instant,
        cancelled: bool,
        /// The rung the order named.
        stop: Option<StopAt>,
    },
}

#[derive(Debug)]
struct Slot {
    phase: Phase,
    started: Instant,
    last_seen: Instant,
}

/// Counters the core keeps.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Counts {
    pub finished: usize,
    /// Runs that stopped at a rung (a pruned sweep).
    pub rungs: usize,
    pub errors: usize,
    pub crashes: usize,
}

pub struct Core {
    rules: Rules,
    /// The queued jobs by the kind of slot that takes them: `[CPU, GPU]`. Without GPU slots
    /// every job is in the first.
    queues: [VecDeque<QueuedJob>; 2],
    slots: Vec<Option<Slot>>,
    generation: usize,
    bad_starts: usize,
    done: bool,
    pub counts: Counts,
    /// A pruned sweep's rule, and its jobs stopped at a rung (queued again when promoted).
    pruner: Option<Pruner>,
    parked: HashMap<String, QueuedJob>,
}

/// A pruned sweep, for [`Core::new_pruned`]: the pruner (its reports and promotions so far
/// restored) and the sweep's jobs stopped at a rung.
pub struct Pruning {
    pub pruner: Pruner,
    pub parked: Vec<QueuedJob>,
}

impl Core {
    /// A core for `queue`; the actions start its workers: of each kind of slot, one per
    /// job of that kind at most.
    pub fn new(queue: VecDeque<QueuedJob>, rules: Rules, now: Instant) -> (Core, Vec<Action>) {
        Core::new_pruned(queue, rules, now, None)
    }

    /// [`Core::new`] for a sweep that may prune: each order names the job's next rung, a
    /// job that reports there waits for the pruner's promotion. The promotions the restored
    /// state allows already are made first (a later run of a grid promotes what an earlier
    /// one stopped).
    pub fn new_pruned(
        mut queue: VecDeque<QueuedJob>,
        rules: Rules,
        now: Instant,
        pruning: Option<Pruning>,
    ) -> (Core, Vec<Action>) {
        let mut first = Vec::new();
        let mut parked = HashMap::new();
        let pruner = pruning.map(|mut p| {
            parked = p.parked.into_iter().map(|j| (j.id.clone(), j)).collect();
            let decisions = p.pruner.decide();
            for d in decisions.iter().filter(|d| d.promoted) {
                for id in &d.jobs {
                    if let Some(j) = parked.remove(id) {
                        queue.push_front(j);
                    }
                }
            }
            if !decisions.is_empty() {
                first.push(Action::Decisions(decisions));
            }
            // A stopped job whose configuration went on already (a seed a grid gained after
            // the promotion) goes on too.
            let ready: Vec<String> = parked
                .keys()
                .filter(|id| p.pruner.next(id) != Next::Wait)
                .cloned()
                .collect();
            for id in ready {
                if let Some(j) = parked.remove(&id) {
                    queue.push_front(j);
                }
            }
            p.pruner
        });
        let gpus = rules.slots.iter().any(|p| p.gpu().is_some());
        let mut queues = [VecDeque::new(), VecDeque::new()];
        for j in queue {
            queues[usize::from(gpus && j.spec.wants_cuda())].push_back(j);
        }
        let mut core = Core {
            slots: rules.slots.iter().map(|_| None).collect(),
            rules,
            queues,
            generation: 0,
            bad_starts: 0,
            done: false,
            counts: Counts::default(),
            pruner,
            parked,
        };
        let mut out = first;
        for class in 0..2 {
            let jobs = core.queues[class].len();
            let slots: Vec<usize> = (0..core.slots.len())
                .filter(|&k| core.class(k) == class)
                .collect();
            // Only CPU jobs can lack workers: without GPU slots every job is in the first
            // queue.
            if jobs > 0 && slots.is_empty() {
                let why = format!("{jobs} jobs run on the CPU but the sweep has only GPU workers");
                out.extend(core.fail(why));
                return (core, out);
            }
            for &k in slots.iter().take(jobs) {
                core.spawn(k, now, &mut out);
            }
        }
        if core.queues.iter().all(|q| q.is_empty()) {
            core.finish(&mut out);
        }
        (core, out)
    }

    /// The sweep is over: a pruned sweep stores what it leaves stopped, then every worker
    /// is asked to exit.
    fn finish(&mut self, out: &mut Vec<Action>) {
        self.done = true;
        if let Some(p) = &self.pruner {
            let stopped = p.stopped();
            if !stopped.is_empty() {
                out.push(Action::Decisions(stopped));
            }
        }
        out.push(Action::Shutdown);
    }

    /// The jobs stopped at a rung, waiting for a promotion.
    pub fn parked(&self) -> impl Iterator<Item = &QueuedJob> {
        self.parked.values()
    }

    /// Where a job's order stops: its next rung, if the sweep prunes.
    fn stop_for(&self, job: &QueuedJob) -> Option<StopAt> {
        self.pruner.as_ref()?.stop_for(&job.id, &job.spec)
    }

    /// The pruner's promotions now: the promoted jobs that wait at a rung go to the front
    /// of their queue (ASHA prefers a promotion to a new configuration), and workers start
    /// in empty slots for them.
    fn promote(&mut self, now: Instant, out: &mut Vec<Action>) {
        let Some(p) = self.pruner.as_mut() else {
            return;
        };
        let decisions = p.decide();
        if decisions.is_empty() {
            return;
        }
        let gpus = self.rules.slots.iter().any(|p| p.gpu().is_some());
        for d in decisions.iter().filter(|d| d.promoted) {
            for id in d.jobs.iter().rev() {
                if let Some(j) = self.parked.remove(id) {
                    let class = usize::from(gpus && j.spec.wants_cuda());
                    self.queues[class].push_front(j);
                }
            }
        }
        out.push(Action::Decisions(decisions));
        for class in 0..2 {
            let waiting = self.queues[class].len();
            let ready = (0..self.slots.len())
                .filter(|&k| self.class(k) == class)
                .filter(|&k| {
                    matches!(
                        self.slots[k].as_ref().map(|s| &s.phase),
                        Some(Phase::Idle | Phase::Handshake)
                    )
                })
                .count();
            let empty: Vec<usize> = (0..self.slots.len())
                .filter(|&k| self.class(k) == class && self.slots[k].is_none())
                .collect();
            for &k in empty.iter().take(waiting.saturating_sub(ready)) {
                self.spawn(k, now, out);
            }
        }
    }

    /// A job of a pruned sweep ended before its rungs were behind it: its configuration
    /// leaves the comparisons (which may complete a cohort and promote).
    fn drop_out(&mut self, job: &str, now: Instant, out: &mut Vec<Action>) {
        if let Some(p) = self.pruner.as_mut() {
            p.job_out(job);
            self.promote(now, out);
        }
    }

    /// The queue slot `k` takes its jobs from.
    fn class(&self, k: usize) -> usize {
        usize::from(self.rules.slots[k].gpu().is_some())
    }

    /// The live worker slots' indices.
    pub fn workers(&self) -> impl Iterator<Item = usize> + '_ {
        self.slots
            .iter()
            .enumerate()
            .filter_map(|(k, s)| s.as_ref().map(|_| k))
    }

    /// Whether the sweep has ended (shut down, failed or interrupted).
    pub fn is_done(&self) -> bool {
        self.done
    }

    /// The queued jobs, front first (the CPU jobs, then the GPU jobs).
    pub fn queued(&self) -> impl Iterator<Item = &QueuedJob> {
        self.queues.iter().flatten()
    }

    /// Where slot `k` runs its jobs.
    pub fn place(&self, k: usize) -> Place {
        self.rules.slots[k]
    }

    fn spawn(&mut self, k: usize, now: Instant, out: &mut Vec<Action>) {
        self.slots[k] = Some(Slot {
            phase: Phase::Handshake,
            started: now,
            last_seen: now,
        });
        out.push(Action::Spawn {
            worker: k,
            generation: self.generation,
            place: self.rules.slots[k],
        });
        self.generation += 1;
    }

    fn fail(&mut self, msg: String) -> Vec<Action> {
        self.done = true;
        vec![Action::Fail(msg)]
    }

    /// A message from worker `k`. Any message renews its lease.
    pub fn on_message(&mut self, k: usize, msg: ToCoordinator, now: Instant) -> Vec<Action> {
        let mut out = Vec::new();
        let Some(slot) = self.slots.get_mut(k).and_then(|s| s.as_mut()) else {
            return out;
        };
        slot.last_seen = now;
        let current = |slot: &Slot, id: &str, at: u32| matches!(&slot.phase, Phase::Busy { job, attempt, .. } if job.id == id && *attempt == at);
        match msg {
            ToCoordinator::Hello {
                protocol,
                code_version,
                pid,
            } => {
                let reply = if protocol != groundlab_shared::PROTOCOL_VERSION
                    || code_version != CODE_VERSION
                {
                    let reason = format!(
                        "worker (pid {pid}) speaks protocol {protocol}, code {code_version}; this coordinator speaks protocol {}, code {CODE_VERSION}",
                        groundlab_shared::PROTOCOL_VERSION
                    );
                    tracing::error!("{reason}");
                    ToWorker::Reject { reason }
                } else {
                    slot.phase = Phase::Idle;
                    ToWorker::Welcome
                };
                out.push(Action::Send {
                    worker: k,
                    msg: reply,
                });
            }
            ToCoordinator::Heartbeat { .. } => {}
            ToCoordinator::Started {
                job_id,
                attempt,
                resumed_from,
            } => {
                if let Phase::Busy { job, .. } = &slot.phase {
                    if current(slot, &job_id, attempt) {
                        out.push(Action::JobStarted {
                            worker: k,
                            job: job.clone(),
                            attempt,
                            resumed_from,
                        });
                    }
                }
            }
            ToCoordinator::Progress {
                job_id,
                attempt,
                step,
                total,
                loss,
            } => {
                if current(slot, &job_id, attempt) {
                    out.push(Action::Progress {
                        worker: k,
                        step,
                        total,
                        loss,
                    });
                }
            }
            ToCoordinator::Finished {
                job_id,
                attempt,
                result,
            } => {
                if !current(slot, &job_id, attempt) {
                    tracing::warn!(worker = k, job = %job_id, attempt, "ignoring a result of an attempt that is not current");
                    return out;
                }
                if let Phase::Busy { job, .. } = std::mem::replace(&mut slot.phase, Phase::Idle) {
                    self.counts.finished += 1;
                    let early = result.status == RunStatus::Failed;
                    let id = job.id.clone();
                    out.push(Action::Ingest {
                        worker: k,
                        job,
                        attempt,
                        result,
                    });
                    if early {
                        self.drop_out(&id, now, &mut out);
                    }
                }
            }
            ToCoordinator::Rung {
                job_id,
                attempt,
                report,
            } => {
                if !current(slot, &job_id, attempt) {
                    tracing::warn!(worker = k, job = %job_id, attempt, "ignoring a rung report of an attempt that is not current");
                    return out;
                }
                let Phase::Busy { job, stop, .. } = std::mem::replace(&mut slot.phase, Phase::Idle)
                else {
                    return out;
                };
                let (Some(stop), Some(p)) = (stop, self.pruner.as_mut()) else {
                    // A rung report for an order that named no rung: a worker of another
                    // build. The job runs again, to its end.
                    tracing::warn!(worker = k, job = %job_id, "a rung report for an order without a rung");
                    let class = self.class(k);
                    self.queues[class].push_front(*job);
                    return out;
                };
                let metric = p.config().metric.of(&report);
                p.record(&job.id, stop.step, metric, report.loss);
                self.counts.rungs += 1;
                if p.next(&job.id) == Next::Wait {
                    self.parked.insert(job.id.clone(), (*job).clone());
                } else {
                    // Its configuration went on already (the seed was added after the
                    // promotion): so does it.
                    let class = self.class(k);
                    self.queues[class].push_front((*job).clone());
                }
                out.push(Action::Rung {
                    worker: k,
                    job,
                    attempt,
                    rung: stop.step,
                    report: Box::new(report),
                    metric,
                });
                self.promote(now, &mut out);
            }
            ToCoordinator::Error {
                job_id,
                attempt,
                reason,
            } => {
                if !current(slot, &job_id, attempt) {
                    return out;
                }
                if let Phase::Busy { job, cancelled, .. } =
                    std::mem::replace(&mut slot.phase, Phase::Idle)
                {
                    let reason = match (cancelled, self.rules.job_timeout) {
                        (true, Some(t)) => format!("timed out after {:.0} s", t.as_secs_f64()),
                        _ => reason,
                    };
                    let (status, _, stored) =
                        after_lost_attempt(job.crashes, false, self.rules.crash_limit, &reason);
                    self.counts.errors += 1;
                    let id = job.id.clone();
                    out.push(Action::EndAttempt {
                        worker: k,
                        job,
                        attempt,
                        crashed: false,
                        reason,
                        status,
                        stored,
                    });
                    self.drop_out(&id, now, &mut out);
                }
            }
        }
        out
    }

    /// Worker `k` sent bytes that are no message of this protocol. As its first message,
    /// that is a worker of another groundlab build: the sweep stops.
    pub fn on_unreadable(&mut self, k: usize, error: &str, now: Instant) -> Vec<Action> {
        match self.slots.get(k).and_then(|s| s.as_ref()) {
            // One garbled hello is one bad start (the worker is replaced); only a run of them
            // — a worker binary of another groundlab version — stops the sweep.
            Some(Slot {
                phase: Phase::Handshake,
                ..
            }) => {
                let mut out = vec![Action::Kill { worker: k }];
                self.lose(
                    k,
                    &format!("sent a hello this coordinator cannot read ({error}): a worker of another groundlab version? rebuild the workspace"),
                    now,
                    &mut out,
                );
                out
            }
            _ => {
                tracing::warn!(worker = k, "unreadable message: {error}");
                Vec::new()
            }
        }
    }

    /// Worker `k`'s process is gone (`how`: its exit status or signal).
    pub fn on_exit(&mut self, k: usize, how: &str, now: Instant) -> Vec<Action> {
        let mut out = Vec::new();
        self.lose(k, how, now, &mut out);
        out
    }

    /// Slot `k` lost its worker for `reason`: its job goes back to the queue (or ends in
    /// `error` at the crash limit), and a replacement starts while there is work.
    fn lose(&mut self, k: usize, reason: &str, now: Instant, out: &mut Vec<Action>) {
        let Some(slot) = self.slots.get_mut(k).and_then(|s| s.take()) else {
            return;
        };
        match slot.phase {
            Phase::Busy { job, attempt, .. } => {
                self.counts.crashes += 1;
                self.bad_starts = 0;
                let (status, crashes, stored) =
                    after_lost_attempt(job.crashes, true, self.rules.crash_limit, reason);
                tracing::warn!(worker = k, job = %job.id, attempt, %reason, %status, "worker lost its job");
                if status == JobStatus::Pending {
                    let mut j = (*job).clone();
                    j.attempts = attempt;
                    j.crashes = crashes;
                    let class = self.class(k);
                    self.queues[class].push_front(j);
                } else {
                    self.counts.errors += 1;
                }
                let gone = (status != JobStatus::Pending).then(|| job.id.clone());
                out.push(Action::EndAttempt {
                    worker: k,
                    job,
                    attempt,
                    crashed: true,
                    reason: reason.to_string(),
                    status,
                    stored,
                });
                if let Some(id) = gone {
                    self.drop_out(&id, now, out);
                }
            }
            Phase::Handshake => {
                self.bad_starts += 1;
                tracing::warn!(worker = k, %reason, "worker failed to start");
                if self.bad_starts >= self.rules.max_bad_starts {
                    out.extend(self.fail(format!(
                        "{} workers in a row failed before the handshake ({reason}); check {}",
                        self.bad_starts, self.rules.worker_bin
                    )));
                    return;
                }
            }
            Phase::Idle => tracing::warn!(worker = k, %reason, "idle worker exited"),
        }
        if !self.queues[self.class(k)].is_empty() {
            self.spawn(k, now, out);
        }
    }

    /// The clock moved: expired handshakes and leases, timeouts, idle workers given jobs, and
    /// the end of the sweep.
    pub fn tick(&mut self, now: Instant) -> Vec<Action> {
        let mut out = Vec::new();
        if self.done {
            return out;
        }
        for k in 0..self.slots.len() {
            let Some(slot) = self.slots[k].as_mut() else {
                continue;
            };
            let expired = match &slot.phase {
                Phase::Handshake
                    if now.saturating_duration_since(slot.started)
                        > self.rules.handshake_timeout =>
                {
                    Some(format!(
                        "no hello within {:.0} s",
                        self.rules.handshake_timeout.as_secs_f64()
                    ))
                }
                Phase::Busy { .. }
                    if now.saturating_duration_since(slot.last_seen) > self.rules.lease =>
                {
                    Some(format!(
                        "no heartbeat for {:.0} s (lease)",
                        self.rules.lease.as_secs_f64()
                    ))
                }
                _ => None,
            };
            if let Some(reason) = expired {
                out.push(Action::Kill { worker: k });
                self.lose(k, &reason, now, &mut out);
                if self.done {
                    return out;
                }
                continue;
            }
            if let (
                Some(limit),
                Phase::Busy {
                    job,
                    attempt,
                    since,
                    cancelled,
                    ..
                },
            ) = (self.rules.job_timeout, &mut slot.phase)
            {
                if now.saturating_duration_since(*since) > limit && !*cancelled {
                    *cancelled = true;
                    out.push(Action::Send {
                        worker: k,
                        msg: ToWorker::Cancel {
                            job_id: job.id.clone(),
                            attempt: *attempt,
                        },
                    });
                }
            }
            let place = self.rules.slots[k];
            let class = usize::from(place.gpu().is_some());
            if matches!(slot.phase, Phase::Idle) {
                if let Some(mut job) = self.queues[class].pop_front() {
                    let stop = self.stop_for(&job);
                    let slot = self.slots[k].as_mut().expect("checked above");
                    let attempt = job.attempts + 1;
                    job.attempts = attempt;
                    out.push(Action::StartAttempt {
                        worker: k,
                        job_id: job.id.clone(),
                        attempt,
                        place,
                    });
                    let spec = match place {
                        Place::Gpu(_) => on_own_gpu(job.spec.clone()),
                        Place::Cpu => job.spec.clone(),
                    };
                    out.push(Action::Send {
                        worker: k,
                        msg: ToWorker::Job(Box::new(JobOrder {
                            job_id: job.id.clone(),
                            attempt,
                            spec,
                            stop_at: stop,
                        })),
                    });
                    slot.phase = Phase::Busy {
                        job: Box::new(job),
                        attempt,
                        since: now,
                        cancelled: false,
                        stop,
                    };
                    slot.last_seen = now;
                }
            }
        }
        let busy = self
            .slots
            .iter()
            .flatten()
            .any(|s| matches!(s.phase, Phase::Busy { .. }));
        if self.queues.iter().all(|q| q.is_empty()) && !busy {
            self.finish(&mut out);
            return out;
        }
        for class in 0..2 {
            if self.queues[class].is_empty() {
                continue;
            }
            let of_class: Vec<usize> = (0..self.slots.len())
                .filter(|&k| self.class(k) == class)
                .collect();
            if let Some(&first) = of_class.first() {
                if of_class.iter().all(|&k| self.slots[k].is_none()) {
                    // Every worker of this kind died and none was replaced (a failed start
                    // with work left): one more, which the bad-start count bounds.
                    self.spawn(first, now, &mut out);
                }
            }
        }
        out
    }

    /// Ctrl-C: every worker is killed and the jobs they ran return to the queue.
    pub fn interrupt(&mut self) -> Vec<Action> {
        self.done = true;
        let mut returned = Vec::new();
        for s in self.slots.iter_mut() {
            if let Some(Slot {
                phase: Phase::Busy { job, .. },
                ..
            }) = s.take()
            {
                returned.push(job.id.clone());
                self.queues[0].push_front(*job);
            }
        }
        vec![Action::Interrupted { returned }]
    }
}

#[cfg(test)]
mod tests;
