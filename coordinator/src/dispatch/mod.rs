//! Local dispatch: `worker serve` children, one iceoryx2 link each, jobs one at a time per
//! worker, results into the store. The rules live in the pure [`core`] state machine; this
//! module is the driver that runs it over real processes, a [`Transport`] and the clock.
//!
//! Faults handled here: a worker that exits (watched with `try_wait`) or stops sending
//! heartbeats for the lease (then killed) loses its job, which goes back to the front of the
//! queue with the next attempt number and resumes from its checkpoint; the worker is
//! replaced. A job that has killed `crash_limit` workers ends in `error` with the reason. A
//! report whose attempt is not the job's current one is ignored. An optional per-job timeout
//! cancels the job (and kills the worker if it does not stop).

pub mod core;

pub use self::core::Pruning;
use self::core::{Action, Core, Place, Rules};
use crate::backend::MIMALLOC_PURGE;
pub use crate::backend::{Interrupted, Monitor};
use crate::store::{QueuedJob, Store};
use anyhow::{Context, Result};
use groundlab_shared::ipc::{self, Link, Side};
use groundlab_shared::protocol::{ToCoordinator, ToWorker};
use std::collections::VecDeque;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

#[derive(Clone, Debug)]
pub struct DispatchOptions {
    /// CPU workers.
    pub workers: usize,
    /// GPUs to run the CUDA jobs on (`--gpus 0,1`), by index as `nvidia-smi` numbers them.
    pub gpus: Vec<u32>,
    /// Workers per GPU, taking turns at it (`--jobs-per-gpu`).
    pub jobs_per_gpu: usize,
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

/// Counters of a dispatch, and the time the coordinator itself spent per job.
#[derive(Clone, Debug, Default)]
pub struct DispatchStats {
    pub finished: usize,
    /// Runs that stopped at a rung (a pruned sweep).
    pub rungs: usize,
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

/// The link to each worker slot's current process. A sweep uses iceoryx2 ([`IpcLinks`]).
pub trait Transport {
    /// Opens the services of slot `k`'s `generation`, before its process starts; returns
    /// the name the worker is given (`worker serve --prefix`).
    fn open(&mut self, k: usize, generation: usize) -> Result<String>;
    fn send(&mut self, k: usize, bytes: &[u8]) -> Result<()>;
    fn try_recv(&mut self, k: usize) -> Result<Option<Vec<u8>>>;
    /// Slot `k`'s process is gone: drop its link. `died`: it exited or was killed before
    /// the sweep ended (its leftovers are cleaned up now, as a replacement may follow).
    fn close(&mut self, k: usize, died: bool);
}

/// One iceoryx2 [`Link`] per worker slot, under one node of the coordinator's.
pub struct IpcLinks {
    node: iceoryx2::prelude::Node<iceoryx2::prelude::ipc::Service>,
    prefix: String,
    links: Vec<Option<Link>>,
}

impl IpcLinks {
    pub fn new(prefix: &str) -> Result<IpcLinks> {
        ipc::quiet_logs();
        let cleaned = ipc::cleanup_dead_nodes();
        if cleaned > 0 {
            tracing::info!(cleaned, "removed what dead iceoryx2 nodes left behind");
        }
        Ok(IpcLinks {
            node: ipc::node(&format!("groundlab-coordinator-{}", std::process::id()))?,
            prefix: prefix.to_string(),
            links: Vec::new(),
        })
    }

    fn link(&self, k: usize) -> Result<&Link> {
        self.links
            .get(k)
            .and_then(|l| l.as_ref())
            .with_context(|| format!("worker {k} has no link"))
    }
}

impl Transport for IpcLinks {
    fn open(&mut self, k: usize, generation: usize) -> Result<String> {
        // Each generation gets fresh services: a replaced worker's leftovers (its unread
        // samples, its dead ports) can never reach the new one.
        let name = format!("{}/g{generation}", self.prefix);
        let link = Link::open(&self.node, &name, k, Side::Coordinator)?;
        if self.links.len() <= k {
            self.links.resize_with(k + 1, || None);
        }
        self.links[k] = Some(link);
        Ok(name)
    }
    fn send(&mut self, k: usize, bytes: &[u8]) -> Result<()> {
        Ok(self.link(k)?.send(bytes)?)
    }
    fn try_recv(&mut self, k: usize) -> Result<Option<Vec<u8>>> {
        match self.links.get(k).and_then(|l| l.as_ref()) {
            Some(l) => Ok(l.try_recv()?),
            None => Ok(None),
        }
    }
    fn close(&mut self, k: usize, died: bool) {
        if let Some(l) = self.links.get_mut(k) {
            *l = None;
        }
        // What a dead worker's node left in shared memory goes now, not at the next sweep.
        // (Workers that exit at the end remove their own; the scan costs tens of ms.)
        if died {
            ipc::cleanup_dead_nodes();
        }
    }
}

/// Runs the queue to the end (or until `stop` is set: Ctrl-C) on `worker serve` children
/// over iceoryx2. Returns the counters.
pub async fn run(
    store: &Store,
    prefix: &str,
    queue: VecDeque<QueuedJob>,
    opts: &DispatchOptions,
    monitor: &mut dyn Monitor,
    stop: &std::sync::atomic::AtomicBool,
    pruning: Option<SweepPruning>,
) -> Result<DispatchStats> {
    let mut links = IpcLinks::new(prefix)?;
    drive(store, &mut links, queue, opts, monitor, stop, pruning).await
}

/// A pruned sweep's state for the dispatcher, and the sweep its decisions are stored under.
pub struct SweepPruning {
    pub sweep: String,
    pub pruning: Pruning,
}

/// The driver: feeds the [`Core`] what the children and their links do, with the time, and
/// carries out its actions (processes, sends, the store, the display).
pub async fn drive(
    store: &Store,
    links: &mut dyn Transport,
    queue: VecDeque<QueuedJob>,
    opts: &DispatchOptions,
    monitor: &mut dyn Monitor,
    stop: &std::sync::atomic::AtomicBool,
    pruning: Option<SweepPruning>,
) -> Result<DispatchStats> {
    let rules = Rules {
        slots: Place::slots(opts.workers, &opts.gpus, opts.jobs_per_gpu),
        lease: opts.lease,
        job_timeout: opts.job_timeout,
        crash_limit: opts.crash_limit,
        handshake_timeout: HANDSHAKE_TIMEOUT,
        max_bad_starts: MAX_BAD_STARTS,
        worker_bin: opts.worker_bin.display().to_string(),
    };
    let decided_under = pruning.as_ref().map(|p| {
        let c = p.pruning.pruner.config();
        (p.sweep.clone(), c.method.name(), c.metric.name())
    });
    let (mut core, actions) =
        Core::new_pruned(queue, rules, Instant::now(), pruning.map(|p| p.pruning));
    let mut d = Driver {
        decided_under,
        store,
        links,
        opts,
        monitor,
        children: Vec::new(),
        stats: DispatchStats::default(),
        // The coordinator's time dispatching each worker's current job.
        cost: Vec::new(),
        decode: Duration::ZERO,
        end: None,
    };
    d.carry_out(actions).await?;
    while d.end.is_none() {
        let mut active = false;
        let workers: Vec<usize> = core.workers().collect();
        for k in workers {
            // Messages first: a worker that sent its result and then exited is not a crash.
            while let Some(bytes) = d.links.try_recv(k)? {
                active = true;
                let t0 = Instant::now();
                let actions = match ToCoordinator::decode(&bytes) {
                    Ok(msg) => core.on_message(k, msg, Instant::now()),
                    Err(e) => core.on_unreadable(k, &e.to_string(), Instant::now()),
                };
                d.decode = t0.elapsed();
                d.carry_out(actions).await?;
                if d.end.is_some() {
                    break;
                }
            }
            if d.end.is_some() {
                break;
            }
            let exited = match d.children.get_mut(k).and_then(|c| c.as_mut()) {
                Some(child) => match child.try_wait() {
                    Ok(Some(status)) => Some(describe_exit(status)),
                    Ok(None) => None,
                    Err(e) => Some(format!("cannot watch the worker: {e}")),
                },
                None => None,
            };
            if let Some(how) = exited {
                active = true;
                d.reap(k, true);
                let actions = core.on_exit(k, &how, Instant::now());
                d.carry_out(actions).await?;
            }
        }
        if d.end.is_some() {
            break;
        }
        let actions = core.tick(Instant::now());
        active |= !actions.is_empty();
        d.carry_out(actions).await?;
        d.monitor.tick();
        if d.end.is_none() && stop.load(std::sync::atomic::Ordering::Relaxed) {
            let actions = core.interrupt();
            d.carry_out(actions).await?;
        }
        if !active && d.end.is_none() {
            tokio::time::sleep(Duration::from_millis(1)).await;
        }
    }
    match d.end.take().expect("ended") {
        End::Done => {
            let c = &core.counts;
            Ok(DispatchStats {
                finished: c.finished,
                rungs: c.rungs,
                errors: c.errors,
                crashes: c.crashes,
                ..d.stats.clone()
            })
        }
        End::Failed(m) => Err(anyhow::anyhow!(m)),
        End::Interrupted => Err(Interrupted::LOCAL.into()),
    }
}

const HANDSHAKE_TIMEOUT: Duration = Duration::from_secs(60);
/// Consecutive workers that fail before saying hello: the binary is broken, stop.
const MAX_BAD_STARTS: usize = 3;

enum End {
    Done,
    Failed(String),
    Interrupted,
}

struct Driver<'a> {
    /// A pruned sweep's name, method and metric, stored with each decision.
    decided_under: Option<(String, &'static str, String)>,
    store: &'a Store,
    links: &'a mut dyn Transport,
    opts: &'a DispatchOptions,
    monitor: &'a mut dyn Monitor,
    children: Vec<Option<Child>>,
    stats: DispatchStats,
    cost: Vec<Duration>,
    /// The time the last message took to decode (counted with its result's ingest).
    decode: Duration,
    end: Option<End>,
}

impl Driver<'_> {
    /// Kills (if still running) and waits for slot `k`'s process; drops its link (`died`:
    /// see [`Transport::close`]).
    fn reap(&mut self, k: usize, died: bool) {
        if let Some(mut c) = self.children.get_mut(k).and_then(|c| c.take()) {
            let _ = c.kill();
            let _ = c.wait();
        }
        self.links.close(k, died);
    }

    /// The end of the sweep: every worker process goes.
    fn reap_all(&mut self) {
        for k in 0..self.children.len() {
            self.reap(k, false);
        }
    }

    async fn carry_out(&mut self, actions: Vec<Action>) -> Result<()> {
        for a in actions {
            match a {
                Action::Spawn {
                    worker,
                    generation,
                    place,
                } => {
                    let name = self.links.open(worker, generation)?;
                    let child = spawn(&name, worker, place, self.opts)?;
                    self.monitor.worker_started(worker, child.id(), place.gpu());
                    if self.children.len() <= worker {
                        self.children.resize_with(worker + 1, || None);
                    }
                    self.children[worker] = Some(child);
                }
                Action::Send { worker, msg } => {
                    let t0 = Instant::now();
                    let bytes = msg.encode();
                    match self.links.send(worker, &bytes) {
                        Ok(()) => {}
                        // A refused or closing worker that cannot be answered is handled
                        // when it exits or its lease runs out.
                        Err(e) if !matches!(msg, ToWorker::Job(_)) => {
                            tracing::warn!(worker, "cannot send to the worker: {e}")
                        }
                        Err(e) => return Err(e),
                    }
                    if matches!(msg, ToWorker::Job(_)) {
                        let c = self.cost[worker] + t0.elapsed();
                        self.cost[worker] = c;
                        self.stats.dispatch_time += t0.elapsed();
                    }
                }
                Action::Kill { worker } => self.reap(worker, true),
                Action::StartAttempt {
                    worker,
                    job_id,
                    attempt,
                    place,
                } => {
                    let t0 = Instant::now();
                    self.store
                        .start_attempt(&job_id, attempt, worker, place.gpu())
                        .await?;
                    if self.cost.len() <= worker {
                        self.cost.resize(worker + 1, Duration::ZERO);
                    }
                    self.cost[worker] = t0.elapsed();
                    self.stats.dispatch_time += t0.elapsed();
                }
                Action::Ingest {
                    worker,
                    job,
                    attempt,
                    result,
                } => {
                    let t0 = Instant::now();
                    self.store.ingest(&job.id, attempt, &result).await?;
                    self.stats.ingest_time += self.decode + t0.elapsed();
                    let cost = self.cost.get(worker).copied().unwrap_or_default();
                    self.stats.per_job.push(cost + self.decode + t0.elapsed());
                    self.monitor.job_finished(worker, &job, &result);
                }
                Action::EndAttempt {
                    worker,
                    job,
                    attempt,
                    crashed,
                    reason,
                    status,
                    stored: _,
                } => {
                    let stored = self
                        .store
                        .end_attempt_without_result(
                            &job.id,
                            attempt,
                            crashed,
                            &reason,
                            self.opts.crash_limit,
                        )
                        .await?;
                    debug_assert_eq!(stored, Some(status), "the store and the core agree");
                    if !crashed {
                        tracing::warn!(worker, job = %job.id, %reason, "job error");
                    }
                    self.monitor.job_lost(worker, &job, &reason, stored);
                }
                Action::Rung {
                    worker,
                    job,
                    attempt,
                    rung,
                    report,
                    metric,
                } => {
                    self.store
                        .record_rung(&job.id, attempt, rung, &report, metric)
                        .await?;
                    self.monitor.job_stopped(worker, &job, rung, metric);
                }
                Action::Decisions(decisions) => {
                    let (sweep, method, metric) = self
                        .decided_under
                        .as_ref()
                        .expect("only a pruned sweep decides");
                    self.store
                        .record_decisions(sweep, method, metric, &decisions)
                        .await?;
                    self.monitor.decided(&decisions);
                }
                Action::JobStarted {
                    worker,
                    job,
                    attempt,
                    resumed_from,
                } => self
                    .monitor
                    .job_started(worker, &job, attempt, resumed_from),
                Action::Progress {
                    worker,
                    step,
                    total,
                    loss,
                } => self.monitor.progress(worker, step, total, loss),
                Action::Shutdown => {
                    for k in 0..self.children.len() {
                        if self.children[k].is_some() {
                            let _ = self.links.send(k, &ToWorker::Shutdown.encode());
                        }
                    }
                    for c in self.children.iter_mut().flatten() {
                        let t0 = Instant::now();
                        while t0.elapsed() < Duration::from_secs(5) {
                            if let Ok(Some(_)) = c.try_wait() {
                                break;
                            }
                            std::thread::sleep(Duration::from_millis(5));
                        }
                    }
                    self.reap_all();
                    self.end = Some(End::Done);
                }
                Action::Fail(m) => {
                    self.reap_all();
                    self.end = Some(End::Failed(m));
                }
                Action::Interrupted { .. } => {
                    self.reap_all();
                    self.end = Some(End::Interrupted);
                }
            }
        }
        Ok(())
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

/// Starts `worker serve` for slot `k` on the services named `name`; a GPU slot's worker
/// sees only its GPU.
fn spawn(name: &str, k: usize, place: Place, opts: &DispatchOptions) -> Result<Child> {
    // Through `nice`, which execs the worker (same pid): when workers fill every core, the
    // coordinator still gets one at once to store a result and hand out the next job.
    let mut cmd = if opts.nice > 0 && nice_available() {
        let mut c = Command::new("nice");
        c.arg("-n").arg(opts.nice.to_string()).arg(&opts.worker_bin);
        c
    } else {
        Command::new(&opts.worker_bin)
    };
    if let Place::Gpu(g) = place {
        cmd.env("CUDA_VISIBLE_DEVICES", g.to_string());
    }
    let child = cmd
        .arg("serve")
        .arg("--prefix")
        .arg(name)
        .arg("--index")
        .arg(k.to_string())
        .env("RAYON_NUM_THREADS", opts.threads.to_string())
        .env(
            MIMALLOC_PURGE.0,
            std::env::var(MIMALLOC_PURGE.0).unwrap_or_else(|_| MIMALLOC_PURGE.1.into()),
        )
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::inherit())
        .spawn()
        .with_context(|| format!("cannot start {}", opts.worker_bin.display()))?;
    Ok(child)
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
