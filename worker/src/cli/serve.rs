//! `worker serve`: a worker process of a local sweep. It talks to its coordinator over
//! iceoryx2 ([`groundlab_shared::ipc`]): a version handshake, then jobs one at a time.
//!
//! The main thread owns the IPC ports and never trains: it answers the coordinator, sends a
//! heartbeat every second (also during long evaluations), forwards progress and the result,
//! and exits when its parent is gone (a coordinator killed with SIGKILL cannot tell us).
//! Training runs on a second thread. A job whose run directory already holds a checkpoint
//! resumes from it, so a re-queued job continues instead of starting over.

use crate::train::{train_to, Observer};
use anyhow::{bail, Context, Result};
use clap::Args;
use groundlab_shared::ipc::{self, Link, Side};
use groundlab_shared::job::CODE_VERSION;
use groundlab_shared::protocol::{JobOrder, ToCoordinator, ToWorker};
use groundlab_shared::run::RunOutcome;
use std::ops::ControlFlow;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

#[derive(Args, Debug)]
pub struct ServeArgs {
    /// The sweep's service prefix (given by the coordinator).
    #[arg(long)]
    pub prefix: String,
    /// This worker's index under the prefix.
    #[arg(long)]
    pub index: usize,
}

const HEARTBEAT: Duration = Duration::from_secs(1);
const PROGRESS_EVERY: Duration = Duration::from_millis(200);
const HANDSHAKE_TIMEOUT: Duration = Duration::from_secs(60);

struct Running {
    job_id: String,
    attempt: u32,
    cancel: Arc<AtomicBool>,
    progress: mpsc::Receiver<(usize, usize, f64)>,
    handle: JoinHandle<Result<RunOutcome>>,
}

struct ChannelObserver {
    tx: mpsc::Sender<(usize, usize, f64)>,
    cancel: Arc<AtomicBool>,
}

impl Observer for ChannelObserver {
    fn step(&mut self, step: usize, total: usize, loss: f64) -> ControlFlow<()> {
        let _ = self.tx.send((step, total, loss));
        if self.cancel.load(Ordering::Relaxed) {
            ControlFlow::Break(())
        } else {
            ControlFlow::Continue(())
        }
    }
}

fn start(order: JobOrder) -> Running {
    let cancel = Arc::new(AtomicBool::new(false));
    let (tx, progress) = mpsc::channel();
    let obs_cancel = cancel.clone();
    let (spec, stop) = (order.spec, order.stop_at);
    let handle = std::thread::spawn(move || {
        let mut obs = ChannelObserver {
            tx,
            cancel: obs_cancel,
        };
        // Resume: continues from the run directory's last checkpoint if it has one, and
        // starts afresh otherwise.
        train_to(&spec, true, stop, &mut obs)
    });
    Running {
        job_id: order.job_id,
        attempt: order.attempt,
        cancel,
        progress,
        handle,
    }
}

fn send(link: &Link, msg: &ToCoordinator) -> Result<()> {
    link.send(&msg.encode())?;
    Ok(())
}

pub fn run(a: ServeArgs) -> Result<()> {
    ipc::quiet_logs();
    let parent = std::os::unix::process::parent_id();
    let node = ipc::node(&format!("groundlab-worker-{}", a.index))?;
    let link = Link::open(&node, &a.prefix, a.index, Side::Worker)
        .with_context(|| format!("worker {} under {}", a.index, a.prefix))?;
    send(
        &link,
        &ToCoordinator::Hello {
            protocol: groundlab_shared::PROTOCOL_VERSION,
            code_version: CODE_VERSION.to_string(),
            pid: std::process::id(),
        },
    )?;
    let t0 = Instant::now();
    loop {
        if let Some(bytes) = link.try_recv()? {
            match ToWorker::decode(&bytes).context("coordinator sent an unreadable message")? {
                ToWorker::Welcome => break,
                ToWorker::Reject { reason } => {
                    bail!("the coordinator refused this worker: {reason}")
                }
                other => bail!("expected a welcome, got {other:?}"),
            }
        }
        if t0.elapsed() > HANDSHAKE_TIMEOUT || std::os::unix::process::parent_id() != parent {
            bail!("no welcome from the coordinator");
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    tracing::info!(index = a.index, "worker ready");

    let mut running: Option<Running> = None;
    let mut last_beat = Instant::now() - HEARTBEAT;
    let mut last_progress = Instant::now();
    let mut pending_progress: Option<(usize, usize, f64)> = None;
    loop {
        if std::os::unix::process::parent_id() != parent {
            // The coordinator is gone; the last checkpoint is what a new attempt resumes from.
            tracing::warn!("coordinator gone; exiting");
            std::process::exit(3);
        }
        let mut busy_io = false;
        while let Some(bytes) = link.try_recv()? {
            busy_io = true;
            match ToWorker::decode(&bytes).context("coordinator sent an unreadable message")? {
                ToWorker::Job(order) => {
                    if let Some(r) = &running {
                        send(
                            &link,
                            &ToCoordinator::Error {
                                job_id: order.job_id,
                                attempt: order.attempt,
                                reason: format!("worker busy with job {}", r.job_id),
                            },
                        )?;
                        continue;
                    }
                    send(
                        &link,
                        &ToCoordinator::Started {
                            job_id: order.job_id.clone(),
                            attempt: order.attempt,
                            resumed_from: crate::train::checkpoint::latest_step(
                                &order.spec.out_dir,
                            ),
                        },
                    )?;
                    running = Some(start(*order));
                }
                ToWorker::Cancel { job_id, attempt } => {
                    if let Some(r) = &running {
                        if r.job_id == job_id && r.attempt == attempt {
                            r.cancel.store(true, Ordering::Relaxed);
                        }
                    }
                }
                ToWorker::Shutdown => return Ok(()),
                ToWorker::Welcome | ToWorker::Reject { .. } => {}
            }
        }
        if let Some(r) = &running {
            while let Ok(p) = r.progress.try_recv() {
                pending_progress = Some(p);
            }
            if let Some((step, total, loss)) = pending_progress {
                if last_progress.elapsed() >= PROGRESS_EVERY {
                    send(
                        &link,
                        &ToCoordinator::Progress {
                            job_id: r.job_id.clone(),
                            attempt: r.attempt,
                            step,
                            total,
                            loss,
                        },
                    )?;
                    pending_progress = None;
                    last_progress = Instant::now();
                }
            }
        }
        if running.as_ref().is_some_and(|r| r.handle.is_finished()) {
            let r = running.take().expect("checked");
            pending_progress = None;
            let msg = match r.handle.join() {
                Ok(Ok(RunOutcome::Finished(result))) => ToCoordinator::Finished {
                    job_id: r.job_id,
                    attempt: r.attempt,
                    result,
                },
                Ok(Ok(RunOutcome::Rung(report))) => ToCoordinator::Rung {
                    job_id: r.job_id,
                    attempt: r.attempt,
                    report,
                },
                Ok(Err(e)) => ToCoordinator::Error {
                    job_id: r.job_id,
                    attempt: r.attempt,
                    reason: format!("{e:#}"),
                },
                Err(_) => ToCoordinator::Error {
                    job_id: r.job_id,
                    attempt: r.attempt,
                    reason: "the training thread panicked".into(),
                },
            };
            send(&link, &msg)?;
            busy_io = true;
        }
        if last_beat.elapsed() >= HEARTBEAT {
            let job = running.as_ref().map(|r| (r.job_id.clone(), r.attempt));
            send(&link, &ToCoordinator::Heartbeat { job })?;
            last_beat = Instant::now();
        }
        if !busy_io {
            let idle = if running.is_some() { 5 } else { 1 };
            std::thread::sleep(Duration::from_millis(idle));
        }
    }
}
