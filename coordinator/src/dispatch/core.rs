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

use crate::store::{after_lost_attempt, JobStatus, QueuedJob};
use groundlab_shared::job::CODE_VERSION;
use groundlab_shared::protocol::{JobOrder, ToCoordinator, ToWorker};
use groundlab_shared::run::RunResult;
use std::collections::VecDeque;
use std::time::{Duration, Instant};

/// The rules the core applies.
#[derive(Clone, Debug)]
pub struct Rules {
    pub workers: usize,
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
    pub errors: usize,
    pub crashes: usize,
}

pub struct Core {
    rules: Rules,
    queue: VecDeque<QueuedJob>,
    slots: Vec<Option<Slot>>,
    generation: usize,
    bad_starts: usize,
    done: bool,
    pub counts: Counts,
}

impl Core {
    /// A core for `queue`; the actions start its workers (one per job at most).
    pub fn new(queue: VecDeque<QueuedJob>, rules: Rules, now: Instant) -> (Core, Vec<Action>) {
        let n = rules
            .workers
            .min(queue.len())
            .max(usize::from(!queue.is_empty()));
        let mut core = Core {
            rules,
            queue,
            slots: Vec::new(),
            generation: 0,
            bad_starts: 0,
            done: false,
            counts: Counts::default(),
        };
        let mut out = Vec::new();
        for k in 0..n {
            core.slots.push(None);
            core.spawn(k, now, &mut out);
        }
        if n == 0 {
            core.done = true;
            out.push(Action::Shutdown);
        }
        (core, out)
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

    /// The queued jobs, front first.
    pub fn queued(&self) -> impl Iterator<Item = &QueuedJob> {
        self.queue.iter()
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
                    out.push(Action::Ingest {
                        worker: k,
                        job,
                        attempt,
                        result,
                    });
                }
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
                    out.push(Action::EndAttempt {
                        worker: k,
                        job,
                        attempt,
                        crashed: false,
                        reason,
                        status,
                        stored,
                    });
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
                    self.queue.push_front(j);
                } else {
                    self.counts.errors += 1;
                }
                out.push(Action::EndAttempt {
                    worker: k,
                    job,
                    attempt,
                    crashed: true,
                    reason: reason.to_string(),
                    status,
                    stored,
                });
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
        if !self.queue.is_empty() {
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
            if matches!(slot.phase, Phase::Idle) {
                if let Some(mut job) = self.queue.pop_front() {
                    let attempt = job.attempts + 1;
                    job.attempts = attempt;
                    out.push(Action::StartAttempt {
                        worker: k,
                        job_id: job.id.clone(),
                        attempt,
                    });
                    out.push(Action::Send {
                        worker: k,
                        msg: ToWorker::Job(Box::new(JobOrder {
                            job_id: job.id.clone(),
                            attempt,
                            spec: job.spec.clone(),
                        })),
                    });
                    slot.phase = Phase::Busy {
                        job: Box::new(job),
                        attempt,
                        since: now,
                        cancelled: false,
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
        if self.queue.is_empty() && !busy {
            self.done = true;
            out.push(Action::Shutdown);
        } else if !self.queue.is_empty() && self.slots.iter().all(|s| s.is_none()) {
            // Every worker died and none was replaced (a failed start with work left): one
            // more, which the bad-start count bounds.
            self.spawn(0, now, &mut out);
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
                self.queue.push_front(*job);
            }
        }
        vec![Action::Interrupted { returned }]
    }
}

#[cfg(test)]
mod tests;
