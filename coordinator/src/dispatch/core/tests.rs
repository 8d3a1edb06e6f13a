//! The dispatcher's rules, driven by hand: no process, no link, no sleep; the clock is an
//! `Instant` moved forward by the test.

use super::*;
use groundlab_shared::run::{RunResult, RunStatus};

fn job(id: &str) -> QueuedJob {
    QueuedJob {
        id: id.into(),
        spec: toml::from_str("[model]\narch = \"lstm_flat\"\nhidden = 8\nlayers = 1\n").unwrap(),
        attempts: 0,
        crashes: 0,
        arch: "lstm_flat".into(),
    }
}

fn rules(workers: usize) -> Rules {
    Rules {
        workers,
        lease: Duration::from_secs(30),
        job_timeout: None,
        crash_limit: 3,
        handshake_timeout: Duration::from_secs(60),
        max_bad_starts: 3,
        worker_bin: "/bin/worker".into(),
    }
}

fn hello() -> ToCoordinator {
    ToCoordinator::Hello {
        protocol: groundlab_shared::PROTOCOL_VERSION,
        code_version: CODE_VERSION.into(),
        pid: 42,
    }
}

fn result() -> Box<RunResult> {
    Box::new(RunResult {
        status: RunStatus::Completed,
        reason: None,
        steps_done: 1,
        parameters: 1,
        evals: Vec::new(),
        curve: Vec::new(),
        train_seconds: 0.0,
        eval_seconds: 0.0,
        compute: String::new(),
    })
}

fn finished(id: &str, attempt: u32) -> ToCoordinator {
    ToCoordinator::Finished {
        job_id: id.into(),
        attempt,
        result: result(),
    }
}

/// The job orders among `actions`: (worker, job id, attempt) each.
fn orders(actions: &[Action]) -> Vec<(usize, String, u32)> {
    actions
        .iter()
        .filter_map(|a| match a {
            Action::Send {
                worker,
                msg: ToWorker::Job(o),
            } => Some((*worker, o.job_id.clone(), o.attempt)),
            _ => None,
        })
        .collect()
}

fn spawns(actions: &[Action]) -> Vec<usize> {
    actions
        .iter()
        .filter_map(|a| match a {
            Action::Spawn { worker, .. } => Some(*worker),
            _ => None,
        })
        .collect()
}

/// A core whose `workers` workers have all said hello at `t0` and been given the first
/// jobs of `ids`.
fn running(ids: &[&str], workers: usize, r: Rules) -> (Core, Instant, Vec<Action>) {
    let t0 = Instant::now();
    let (mut core, start) = Core::new(ids.iter().map(|i| job(i)).collect(), r, t0);
    assert_eq!(spawns(&start), (0..workers).collect::<Vec<_>>());
    for k in 0..workers {
        let a = core.on_message(k, hello(), t0);
        assert!(matches!(
            a[..],
            [Action::Send {
                msg: ToWorker::Welcome,
                ..
            }]
        ));
    }
    let a = core.tick(t0);
    (core, t0, a)
}

#[test]
fn dispatch_gives_each_idle_worker_the_next_job_and_records_the_attempt() {
    let (_, _, a) = running(&["a", "b", "c"], 2, rules(2));
    assert_eq!(orders(&a), [(0, "a".into(), 1), (1, "b".into(), 1)]);
    assert!(
        matches!(&a[0], Action::StartAttempt { worker: 0, job_id, attempt: 1 } if job_id == "a")
    );
}

#[test]
fn dispatch_lease_expiry_kills_and_requeues_at_the_front_with_the_next_attempt() {
    let (mut core, t0, _) = running(&["a", "b"], 1, rules(1));
    assert!(core.tick(t0 + Duration::from_secs(29)).is_empty());
    let a = core.tick(t0 + Duration::from_secs(31));
    assert!(matches!(a[0], Action::Kill { worker: 0 }));
    match &a[1] {
        Action::EndAttempt {
            job,
            attempt: 1,
            crashed: true,
            status: JobStatus::Pending,
            reason,
            ..
        } => {
            assert_eq!(job.id, "a");
            assert!(reason.contains("no heartbeat for 30 s (lease)"), "{reason}");
        }
        other => panic!("{other:?}"),
    }
    assert_eq!(spawns(&a), [0], "a replacement");
    let front = core.queued().next().unwrap();
    assert_eq!(
        (front.id.as_str(), front.attempts, front.crashes),
        ("a", 1, 1)
    );
    // The replacement says hello and resumes the job as attempt 2, before b.
    let t1 = t0 + Duration::from_secs(32);
    core.on_message(0, hello(), t1);
    assert_eq!(orders(&core.tick(t1)), [(0, "a".into(), 2)]);
    assert_eq!(core.counts.crashes, 1);
}

#[test]
fn dispatch_heartbeats_extend_leases() {
    let (mut core, t0, _) = running(&["a"], 1, rules(1));
    for s in (20..=200).step_by(20) {
        let t = t0 + Duration::from_secs(s);
        core.on_message(0, ToCoordinator::Heartbeat { job: None }, t);
        assert!(core.tick(t).is_empty(), "alive at {s} s");
    }
    let a = core.tick(t0 + Duration::from_secs(231));
    assert!(matches!(a[0], Action::Kill { worker: 0 }));
}

#[test]
fn dispatch_crash_limit_ends_the_job_in_error_with_the_reason() {
    let (mut core, mut t, _) = running(&["a"], 1, rules(1));
    for attempt in 1..=3 {
        let a = core.on_exit(0, "worker killed by signal 9", t);
        let Action::EndAttempt { status, stored, .. } = &a[0] else {
            panic!("{a:?}")
        };
        if attempt < 3 {
            assert_eq!(*status, JobStatus::Pending);
            assert_eq!(spawns(&a), [0]);
            t += Duration::from_secs(1);
            core.on_message(0, hello(), t);
            assert_eq!(orders(&core.tick(t)), [(0, "a".into(), attempt + 1)]);
        } else {
            assert_eq!(*status, JobStatus::Error);
            assert_eq!(
                stored,
                "worker died 3 times running this job (limit 3); last: worker killed by signal 9"
            );
            assert!(spawns(&a).is_empty(), "no work left: no replacement");
        }
    }
    assert!(matches!(core.tick(t)[..], [Action::Shutdown]));
    assert_eq!(core.counts.errors, 1);
}

#[test]
fn dispatch_ignores_a_stale_attempts_result() {
    let (mut core, t0, _) = running(&["a"], 1, rules(1));
    assert!(core.on_message(0, finished("a", 0), t0).is_empty());
    assert!(core.on_message(0, finished("b", 1), t0).is_empty());
    let a = core.on_message(0, finished("a", 1), t0);
    assert!(matches!(&a[..], [Action::Ingest { attempt: 1, job, .. }] if job.id == "a"));
    assert!(matches!(core.tick(t0)[..], [Action::Shutdown]));
}

#[test]
fn dispatch_ignores_a_result_that_arrives_after_its_job_was_requeued() {
    let (mut core, t0, _) = running(&["a", "b"], 2, rules(2));
    // Worker 1 finishes b and idles; worker 0 falls silent on a. Its lease runs out: a goes
    // back to the queue and to worker 1 as attempt 2.
    assert_eq!(core.on_message(1, finished("b", 1), t0).len(), 1);
    let t1 = t0 + Duration::from_secs(31);
    let a = core.tick(t1);
    assert!(matches!(a[0], Action::Kill { worker: 0 }));
    assert_eq!(orders(&a), [(1, "a".into(), 2)]);
    // Attempt 1's result, late (through either link): ignored.
    assert!(core.on_message(1, finished("a", 1), t1).is_empty());
    assert!(core.on_message(0, finished("a", 1), t1).is_empty());
    let a = core.on_message(1, finished("a", 2), t1);
    assert!(matches!(&a[..], [Action::Ingest { attempt: 2, .. }]));
    assert_eq!(core.counts.finished, 2);
}

#[test]
fn dispatch_job_timeout_cancels_then_ends_in_error() {
    let r = Rules {
        job_timeout: Some(Duration::from_secs(100)),
        ..rules(1)
    };
    let (mut core, t0, _) = running(&["a", "b"], 1, r);
    let t = t0 + Duration::from_secs(101);
    core.on_message(0, ToCoordinator::Heartbeat { job: None }, t);
    let a = core.tick(t);
    assert!(
        matches!(&a[..], [Action::Send { worker: 0, msg: ToWorker::Cancel { job_id, attempt: 1 } }] if job_id == "a"),
        "{a:?}"
    );
    assert!(core.tick(t).is_empty(), "cancelled once");
    let a = core.on_message(
        0,
        ToCoordinator::Error {
            job_id: "a".into(),
            attempt: 1,
            reason: "cancelled".into(),
        },
        t,
    );
    match &a[..] {
        [Action::EndAttempt {
            crashed: false,
            status: JobStatus::Error,
            reason,
            ..
        }] => assert_eq!(reason, "timed out after 100 s"),
        other => panic!("{other:?}"),
    }
    assert_eq!(
        orders(&core.tick(t)),
        [(0, "b".into(), 1)],
        "the worker goes on"
    );
}

#[test]
fn dispatch_a_reported_error_ends_the_job_without_a_retry() {
    let (mut core, t0, _) = running(&["a"], 1, rules(1));
    let a = core.on_message(
        0,
        ToCoordinator::Error {
            job_id: "a".into(),
            attempt: 1,
            reason: "device cuda:0 is not available".into(),
        },
        t0,
    );
    assert!(
        matches!(&a[..], [Action::EndAttempt { status: JobStatus::Error, reason, .. }] if reason.contains("cuda:0"))
    );
    assert!(core.queued().next().is_none());
    assert!(matches!(core.tick(t0)[..], [Action::Shutdown]));
}

#[test]
fn dispatch_stops_after_three_workers_die_before_the_handshake_naming_the_binary() {
    let t0 = Instant::now();
    let (mut core, _) = Core::new([job("a")].into(), rules(1), t0);
    for n in 1..=3 {
        let a = core.on_exit(0, "worker exited with status 127", t0);
        if n < 3 {
            assert_eq!(spawns(&a), [0]);
        } else {
            match &a[..] {
                [Action::Fail(m)] => {
                    assert!(
                        m.contains("3 workers in a row failed before the handshake"),
                        "{m}"
                    );
                    assert!(m.contains("/bin/worker") && m.contains("status 127"), "{m}");
                }
                other => panic!("{other:?}"),
            }
        }
    }
    assert!(core.is_done());
}

#[test]
fn dispatch_a_silent_new_worker_times_out_as_a_bad_start() {
    let t0 = Instant::now();
    let (mut core, _) = Core::new([job("a")].into(), rules(1), t0);
    let a = core.tick(t0 + Duration::from_secs(61));
    assert!(matches!(a[0], Action::Kill { worker: 0 }));
    assert_eq!(spawns(&a), [0]);
}

#[test]
fn dispatch_refuses_a_handshake_from_another_code_version() {
    let t0 = Instant::now();
    let (mut core, _) = Core::new([job("a")].into(), rules(1), t0);
    let a = core.on_message(
        0,
        ToCoordinator::Hello {
            protocol: groundlab_shared::PROTOCOL_VERSION,
            code_version: "0.0.0-other".into(),
            pid: 7,
        },
        t0,
    );
    match &a[..] {
        [Action::Send {
            msg: ToWorker::Reject { reason },
            ..
        }] => assert!(reason.contains("0.0.0-other") && reason.contains(CODE_VERSION)),
        other => panic!("{other:?}"),
    }
    assert!(
        orders(&core.tick(t0)).is_empty(),
        "no job for a refused worker"
    );
    // It exits: a bad start.
    core.on_exit(0, "worker exited with status 1", t0);
    core.on_exit(0, "worker exited with status 1", t0);
    assert!(matches!(
        &core.on_exit(0, "worker exited with status 1", t0)[..],
        [Action::Fail(_)]
    ));
}

#[test]
fn dispatch_one_unreadable_hello_replaces_the_worker_and_a_run_of_them_stops_the_sweep() {
    let t0 = Instant::now();
    let (mut core, _) = Core::new([job("a")].into(), rules(1), t0);
    let a = core.on_unreadable(0, "expected value at line 1", t0);
    assert!(
        matches!(
            &a[..],
            [Action::Kill { worker: 0 }, Action::Spawn { worker: 0, .. }]
        ),
        "{a:?}"
    );
    core.on_unreadable(0, "expected value at line 1", t0);
    match &core.on_unreadable(0, "expected value at line 1", t0)[..] {
        [Action::Kill { worker: 0 }, Action::Fail(m), ..] => {
            assert!(
                m.contains("3 workers in a row") && m.contains("another groundlab version"),
                "{m}"
            )
        }
        other => panic!("{other:?}"),
    }
}

#[test]
fn dispatch_ctrl_c_returns_running_jobs_to_the_queue() {
    let (mut core, _, _) = running(&["a", "b", "c"], 2, rules(2));
    match &core.interrupt()[..] {
        [Action::Interrupted { returned }] => assert_eq!(returned.len(), 2),
        other => panic!("{other:?}"),
    }
    let ids: Vec<&str> = core.queued().map(|j| j.id.as_str()).collect();
    assert_eq!(ids.len(), 3);
    assert!(ids.contains(&"a") && ids.contains(&"b") && ids[2] == "c");
    assert!(core.is_done());
}

#[test]
fn dispatch_a_worker_that_sent_its_result_then_exited_is_no_crash() {
    let (mut core, t0, _) = running(&["a"], 1, rules(1));
    core.on_message(0, finished("a", 1), t0);
    let a = core.on_exit(0, "worker exited with status 0", t0);
    assert!(a.is_empty(), "{a:?}");
    assert_eq!(core.counts.crashes, 0);
    assert!(matches!(core.tick(t0)[..], [Action::Shutdown]));
}

#[test]
fn dispatch_an_empty_queue_starts_no_worker() {
    let (core, a) = Core::new(VecDeque::new(), rules(4), Instant::now());
    assert!(matches!(a[..], [Action::Shutdown]));
    assert!(core.is_done());
}
