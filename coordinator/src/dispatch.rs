//! Local dispatch: `worker serve` children, one iceoryx2 link each, jobs one at a time per
//! worker, results into the store.
//!
//! Faults handled here: a worker that exits (watched with `try_wait`) or stops sending
//! heartbeats for the lease (then killed) loses its job, which goes back to the front of the
//! queue with the next attempt number and resumes from its checkpoint; the worker is
//! replaced. A job that has killed `crash_limit` workers ends in `error` with the reason. A
//! report whose attempt is not the job's current one is ignored. An optional per-job timeout
//! cancels the job (and kills the worker if it does not stop).

use crate::store::{QueuedJob, Store, StoreError};
use anyhow::{bail, Context, Result};
use groundlab_shared::ipc::{self, Link, Side};
use groundlab_shared::job::CODE_VERSION;
use groundlab_shared::protocol::{JobOrder, ToCoordinator, ToWorker};
use groundlab_shared::run::RunResult;
use std::collections::VecDeque;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

#[derive(Clone, Debug)]
pub struct DispatchOptions {
    pub workers: usize,
    pub worker_bin: PathBuf,
    /// Compute threads per worker.
    pub threads: usize,
    /// A busy worker silent for this long is presumed dead.
    pub lease: Duration,
    pub job_timeout: Option<Duration>,
    pub crash_limit: u32,
    /// Workers run this much below the coordinator's CPU priority (0: the same).
    pub nice: u32,
}

/// What a caller wants to see while a sweep runs.
pub trait Monitor {
    fn worker_started(&mut self, _worker: usize, _pid: u32) {}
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
    fn job_lost(&mut self, _worker: usize, _job: &QueuedJob, _reason: &str, _new_status: &str) {}
    fn tick(&mut self) {}
}

/// Counters of a dispatch, and the time the coordinator itself spent per job.
#[derive(Clone, Debug, Default)]
pub struct DispatchStats {
    pub finished: usize,
    pub errors: usize,
    pub crashes: usize,
    /// Time spent encoding and sending jobs.
    pub dispatch_time: Duration,
    /// Time spent decoding results and storing them.
    pub ingest_time: Duration,
    /// Per finished job: its dispatch + the decoding and storing of its result.
    pub per_job: Vec<Duration>,
}

impl DispatchStats {
    /// (mean, median, 90th percentile) of the per-job overhead, in ms.
    pub fn overhead_ms(&self) -> (f64, f64, f64) {
        if self.per_job.is_empty() {
            return (0.0, 0.0, 0.0);
        }
        let mut v: Vec<f64> = self.per_job.iter().map(|d| d.as_secs_f64() * 1e3).collect();
        v.sort_by(|a, b| a.total_cmp(b));
        let mean = v.iter().sum::<f64>() / v.len() as f64;
        let q = |p: f64| v[((v.len() - 1) as f64 * p).round() as usize];
        (mean, q(0.5), q(0.9))
    }
}

enum State {
    Handshake {
        since: Instant,
    },
    Idle,
    Busy {
        job: Box<QueuedJob>,
        attempt: u32,
        since: Instant,
        cancelled: bool,
        /// The coordinator's time spent dispatching it.
        cost: Duration,
    },
}

struct Slot {
    index: usize,
    child: Child,
    link: Link,
    state: State,
    last_seen: Instant,
}

const HANDSHAKE_TIMEOUT: Duration = Duration::from_secs(60);
/// Consecutive workers that fail before saying hello: the binary is broken, stop.
const MAX_BAD_STARTS: usize = 3;

/// Runs the queue to the end (or until `stop` resolves: Ctrl-C). Returns the counters.
pub async fn run(
    store: &Store,
    prefix: &str,
    mut queue: VecDeque<QueuedJob>,
    opts: &DispatchOptions,
    monitor: &mut dyn Monitor,
    stop: &std::sync::atomic::AtomicBool,
) -> Result<DispatchStats> {
    ipc::quiet_logs();
    let cleaned = ipc::cleanup_dead_nodes();
    if cleaned > 0 {
        tracing::info!(cleaned, "removed what dead iceoryx2 nodes left behind");
    }
    let node = ipc::node(&format!("groundlab-coordinator-{}", std::process::id()))?;
    let n_workers = opts
        .workers
        .min(queue.len())
        .max(if queue.is_empty() { 0 } else { 1 });
    let mut slots: Vec<Option<Slot>> = Vec::new();
    let mut spawned = 0usize;
    let mut bad_starts = 0usize;
    let mut stats = DispatchStats::default();
    for k in 0..n_workers {
        slots.push(Some(spawn(&node, prefix, k, spawned, opts, monitor)?));
        spawned += 1;
    }
    loop {
        let mut active = false;
        for k in 0..slots.len() {
            let Some(slot) = slots[k].as_mut() else {
                continue;
            };
            // Messages first: a worker that sent its result and then exited is not a crash.
            while let Some(bytes) = slot.link.try_recv()? {
                active = true;
                slot.last_seen = Instant::now();
                let t0 = Instant::now();
                let msg = match ToCoordinator::decode(&bytes) {
                    Ok(m) => m,
                    Err(e) => {
                        if matches!(slot.state, State::Handshake { .. }) {
                            // Its very first message is unreadable: another groundlab build.
                            shutdown(&mut slots);
                            bail!(
                                "{} sent a hello this coordinator cannot read ({e}); it is from another groundlab version: rebuild the workspace",
                                opts.worker_bin.display()
                            );
                        }
                        tracing::warn!(worker = k, "unreadable message: {e}");
                        continue;
                    }
                };
                let decode = t0.elapsed();
                if matches!(msg, ToCoordinator::Finished { .. }) {
                    stats.ingest_time += decode;
                }
                handle(store, slot, msg, decode, opts, monitor, &mut stats).await?;
                if matches!(slot.state, State::Handshake { .. }) {
                    continue;
                }
            }
            // Liveness.
            let died = match slot.child.try_wait() {
                Ok(Some(status)) => Some(describe_exit(status)),
                Ok(None) => None,
                Err(e) => Some(format!("cannot watch the worker: {e}")),
            };
            let reason = died.or_else(|| match &slot.state {
                State::Handshake { since } if since.elapsed() > HANDSHAKE_TIMEOUT => {
                    Some("no hello within 60 s".into())
                }
                State::Busy { .. } if slot.last_seen.elapsed() > opts.lease => Some(format!(
                    "no heartbeat for {:.0} s (lease)",
                    opts.lease.as_secs_f64()
                )),
                _ => None,
            });
            if let Some(reason) = reason {
                active = true;
                let _ = slot.child.kill();
                let _ = slot.child.wait();
                // What the dead worker's node left in shared memory goes now, not at the
                // next sweep.
                ipc::cleanup_dead_nodes();
                let slot = slots[k].take().expect("present");
                match slot.state {
                    State::Busy { job, attempt, .. } => {
                        let job = *job;
                        stats.crashes += 1;
                        bad_starts = 0;
                        let status = store
                            .end_attempt_without_result(
                                &job.id,
                                attempt,
                                true,
                                &reason,
                                opts.crash_limit,
                            )
                            .await?;
                        tracing::warn!(worker = k, job = %job.id, attempt, %reason, status, "worker lost its job");
                        monitor.job_lost(k, &job, &reason, status);
                        if status == "pending" {
                            let mut j = job;
                            j.attempts = attempt;
                            j.crashes += 1;
                            queue.push_front(j);
                        } else {
                            stats.errors += 1;
                        }
                    }
                    State::Handshake { .. } => {
                        bad_starts += 1;
                        tracing::warn!(worker = k, %reason, "worker failed to start");
                        if bad_starts >= MAX_BAD_STARTS {
                            shutdown(&mut slots);
                            bail!(
                                "{} workers in a row failed before the handshake ({reason}); check {}",
                                bad_starts,
                                opts.worker_bin.display()
                            );
                        }
                    }
                    State::Idle => {
                        tracing::warn!(worker = k, %reason, "idle worker exited");
                    }
                }
                let busy_or_queued = !queue.is_empty();
                if busy_or_queued {
                    slots[k] = Some(spawn(&node, prefix, k, spawned, opts, monitor)?);
                    spawned += 1;
                }
                continue;
            }
            // Timeout.
            if let (
                Some(limit),
                State::Busy {
                    job,
                    attempt,
                    since,
                    cancelled,
                    ..
                },
            ) = (opts.job_timeout, &mut slot.state)
            {
                if since.elapsed() > limit && !*cancelled {
                    *cancelled = true;
                    let msg = ToWorker::Cancel {
                        job_id: job.id.clone(),
                        attempt: *attempt,
                    };
                    slot.link.send(&msg.encode())?;
                }
            }
            // Dispatch.
            if matches!(slot.state, State::Idle) {
                if let Some(mut job) = queue.pop_front() {
                    active = true;
                    let t0 = Instant::now();
                    let attempt = job.attempts + 1;
                    store.start_attempt(&job.id, attempt, k).await?;
                    job.attempts = attempt;
                    let msg = ToWorker::Job(Box::new(JobOrder {
                        job_id: job.id.clone(),
                        attempt,
                        spec: job.spec.clone(),
                    }));
                    slot.link.send(&msg.encode())?;
                    let cost = t0.elapsed();
                    stats.dispatch_time += cost;
                    slot.state = State::Busy {
                        job: Box::new(job),
                        attempt,
                        since: Instant::now(),
                        cancelled: false,
                        cost,
                    };
                    slot.last_seen = Instant::now();
                }
            }
        }
        // Done: nothing queued and nobody busy.
        let busy = slots
            .iter()
            .flatten()
            .any(|s| matches!(s.state, State::Busy { .. }));
        if queue.is_empty() && !busy {
            for s in slots.iter_mut().flatten() {
                let _ = s.link.send(&ToWorker::Shutdown.encode());
            }
            for s in slots.iter_mut().flatten() {
                let t0 = Instant::now();
                while t0.elapsed() < Duration::from_secs(5) {
                    if let Ok(Some(_)) = s.child.try_wait() {
                        break;
                    }
                    std::thread::sleep(Duration::from_millis(5));
                }
                let _ = s.child.kill();
                let _ = s.child.wait();
            }
            return Ok(stats);
        }
        if slots.iter().all(|s| s.is_none()) && !queue.is_empty() {
            // Every worker died and none was respawned (cannot happen with a queue) — respawn.
            slots[0] = Some(spawn(&node, prefix, 0, spawned, opts, monitor)?);
            spawned += 1;
        }
        monitor.tick();
        if stop.load(std::sync::atomic::Ordering::Relaxed) {
            shutdown(&mut slots);
            return Err(Interrupted::LOCAL.into());
        }
        if !active {
            tokio::time::sleep(Duration::from_millis(1)).await;
        }
    }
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

fn shutdown(slots: &mut [Option<Slot>]) {
    for s in slots.iter_mut().flatten() {
        let _ = s.child.kill();
        let _ = s.child.wait();
    }
}

fn describe_exit(status: std::process::ExitStatus) -> String {
    use std::os::unix::process::ExitStatusExt;
    match (status.code(), status.signal()) {
        (_, Some(sig)) => format!("worker killed by signal {sig}"),
        (Some(c), _) => format!("worker exited with status {c}"),
        _ => "worker exited".into(),
    }
}

fn spawn(
    node: &iceoryx2::prelude::Node<iceoryx2::prelude::ipc::Service>,
    prefix: &str,
    k: usize,
    generation: usize,
    opts: &DispatchOptions,
    monitor: &mut dyn Monitor,
) -> Result<Slot> {
    // Each generation of worker k gets fresh services: a replaced worker's leftovers (its
    // unread samples, its dead ports) can never reach the new one.
    let name = format!("{prefix}/g{generation}");
    let link = Link::open(node, &name, k, Side::Coordinator)?;
    // Through `nice`, which execs the worker (same pid): when workers fill every core, the
    // coordinator still gets one at once to store a result and hand out the next job.
    let mut cmd = if opts.nice > 0 && nice_available() {
        let mut c = Command::new("nice");
        c.arg("-n").arg(opts.nice.to_string()).arg(&opts.worker_bin);
        c
    } else {
        Command::new(&opts.worker_bin)
    };
    let child = cmd
        .arg("serve")
        .arg("--prefix")
        .arg(&name)
        .arg("--index")
        .arg(k.to_string())
        .env("RAYON_NUM_THREADS", opts.threads.to_string())
        .env(
            crate::slurm::cluster::MIMALLOC_PURGE.0,
            std::env::var(crate::slurm::cluster::MIMALLOC_PURGE.0)
                .unwrap_or_else(|_| crate::slurm::cluster::MIMALLOC_PURGE.1.into()),
        )
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::inherit())
        .spawn()
        .with_context(|| format!("cannot start {}", opts.worker_bin.display()))?;
    monitor.worker_started(k, child.id());
    Ok(Slot {
        index: k,
        child,
        link,
        state: State::Handshake {
            since: Instant::now(),
        },
        last_seen: Instant::now(),
    })
}

fn nice_available() -> bool {
    static OK: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *OK.get_or_init(|| {
        Command::new("nice")
            .arg("true")
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .status()
            .is_ok_and(|s| s.success())
    })
}

async fn handle(
    store: &Store,
    slot: &mut Slot,
    msg: ToCoordinator,
    decode: Duration,
    opts: &DispatchOptions,
    monitor: &mut dyn Monitor,
    stats: &mut DispatchStats,
) -> Result<(), StoreError> {
    let k = slot.index;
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
                slot.state = State::Idle;
                ToWorker::Welcome
            };
            if let Err(e) = slot.link.send(&reply.encode()) {
                tracing::warn!(worker = k, "cannot answer hello: {e}");
            }
        }
        ToCoordinator::Heartbeat { .. } => {}
        ToCoordinator::Started {
            job_id,
            attempt,
            resumed_from,
        } => {
            if let State::Busy {
                job, attempt: a, ..
            } = &slot.state
            {
                if job.id == job_id && *a == attempt {
                    monitor.job_started(k, job, attempt, resumed_from);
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
            if let State::Busy {
                job, attempt: a, ..
            } = &slot.state
            {
                if job.id == job_id && *a == attempt {
                    monitor.progress(k, step, total, loss);
                }
            }
        }
        ToCoordinator::Finished {
            job_id,
            attempt,
            result,
        } => {
            let t0 = Instant::now();
            let current = matches!(&slot.state, State::Busy { job, attempt: a, .. } if job.id == job_id && *a == attempt);
            if !current {
                tracing::warn!(worker = k, job = %job_id, attempt, "ignoring a result of an attempt that is not current");
                return Ok(());
            }
            store.ingest(&job_id, attempt, &result).await?;
            stats.ingest_time += t0.elapsed();
            stats.finished += 1;
            if let State::Busy { job, cost, .. } = std::mem::replace(&mut slot.state, State::Idle) {
                stats.per_job.push(cost + decode + t0.elapsed());
                monitor.job_finished(k, &job, &result);
            }
        }
        ToCoordinator::Error {
            job_id,
            attempt,
            reason,
        } => {
            let current = matches!(&slot.state, State::Busy { job, attempt: a, .. } if job.id == job_id && *a == attempt);
            if !current {
                return Ok(());
            }
            let cancelled = matches!(
                &slot.state,
                State::Busy {
                    cancelled: true,
                    ..
                }
            );
            let reason = match (cancelled, opts.job_timeout) {
                (true, Some(t)) => format!("timed out after {:.0} s", t.as_secs_f64()),
                _ => reason,
            };
            let status = store
                .end_attempt_without_result(&job_id, attempt, false, &reason, opts.crash_limit)
                .await?;
            stats.errors += 1;
            if let State::Busy { job, .. } = std::mem::replace(&mut slot.state, State::Idle) {
                tracing::warn!(worker = k, job = %job.id, %reason, "job error");
                monitor.job_lost(k, &job, &reason, status);
            }
        }
    }
    Ok(())
}
