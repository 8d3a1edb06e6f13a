//! The dispatcher's rules, driven by hand: no process, no link, no sleep; the clock is an
//! `Instant` moved forward by the test.

use super::*;
use groundlab_shared::run::{RunResult, RunStatus};

/// A job whose spec asks for `device`.
fn on(id: &str, device: &str) -> QueuedJob {
    let mut j = job(id);
    j.spec.device = device.into();
    j
}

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
        slots: Place::slots(workers, &[], 1),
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

/// The job orders among `actions`, with the worker each goes to.
fn sent(actions: &[Action]) -> Vec<(usize, &JobOrder)> {
    actions
        .iter()
        .filter_map(|a| match a {
            Action::Send {
                worker,
                msg: ToWorker::Job(o),
            } => Some((*worker, &**o)),
            _ => None,
        })
        .collect()
}

/// The job orders among `actions`: (worker, job id, attempt) each.
fn orders(actions: &[Action]) -> Vec<(usize, String, u32)> {
    sent(actions)
        .into_iter()
        .map(|(w, o)| (w, o.job_id.clone(), o.attempt))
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
        matches!(&a[0], Action::StartAttempt { worker: 0, job_id, attempt: 1, place: Place::Cpu } if job_id == "a")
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

/// The orders among `actions` with the device each names: (worker, job id, device).
fn devices(actions: &[Action]) -> Vec<(usize, String, String)> {
    sent(actions)
        .into_iter()
        .map(|(w, o)| (w, o.job_id.clone(), o.spec.device.clone()))
        .collect()
}

fn welcome_all(core: &mut Core, workers: &[usize], t: Instant) {
    for &k in workers {
        core.on_message(k, hello(), t);
    }
}

#[test]
fn placement_numbers_cpu_slots_first_then_each_gpus_workers_side_by_side() {
    use Place::*;
    assert_eq!(
        Place::slots(2, &[0, 3], 2),
        [Cpu, Cpu, Gpu(0), Gpu(0), Gpu(3), Gpu(3)]
    );
    assert_eq!(Place::slots(1, &[], 4), [Cpu]);
}

#[test]
fn placement_sends_cuda_jobs_to_gpu_workers_as_cuda_0_and_the_rest_to_cpu_workers() {
    let mut r = rules(1);
    r.slots = Place::slots(1, &[0, 1], 1);
    let t0 = Instant::now();
    let queue = [
        on("g1", "cuda"),
        job("c1"),
        on("g2", "cuda:1"),
        on("g3", "cuda:0"),
        job("c2"),
    ];
    let (mut core, start) = Core::new(queue.into_iter().collect(), r, t0);
    // One worker per slot: the CPU one and one per GPU, each GPU worker told its GPU.
    let spawned: Vec<(usize, Place)> = start
        .iter()
        .filter_map(|a| match a {
            Action::Spawn { worker, place, .. } => Some((*worker, *place)),
            _ => None,
        })
        .collect();
    assert_eq!(
        spawned,
        [(0, Place::Cpu), (1, Place::Gpu(0)), (2, Place::Gpu(1))]
    );
    welcome_all(&mut core, &[0, 1, 2], t0);
    let a = core.tick(t0);
    // Whatever GPU index the grid named, a GPU worker sees only its own GPU: cuda:0.
    assert_eq!(
        devices(&a),
        [
            (0, "c1".into(), "cpu".into()),
            (1, "g1".into(), "cuda:0".into()),
            (2, "g2".into(), "cuda:0".into()),
        ]
    );
    let gpus: Vec<(usize, Option<u32>)> = a
        .iter()
        .filter_map(|a| match a {
            Action::StartAttempt { worker, place, .. } => Some((*worker, place.gpu())),
            _ => None,
        })
        .collect();
    assert_eq!(
        gpus,
        [(0, None), (1, Some(0)), (2, Some(1))],
        "the store learns the GPU"
    );
    // GPU 1's worker finishes first: it takes the next CUDA job, never the CPU one.
    core.on_message(2, finished("g2", 1), t0);
    let a = core.tick(t0);
    assert_eq!(devices(&a), [(2, "g3".into(), "cuda:0".into())]);
    core.on_message(0, finished("c1", 1), t0);
    assert_eq!(devices(&core.tick(t0)), [(0, "c2".into(), "cpu".into())]);
    for (k, id) in [(0, "c2"), (1, "g1"), (2, "g3")] {
        core.on_message(k, finished(id, 1), t0);
    }
    assert!(matches!(core.tick(t0)[..], [Action::Shutdown]));
}

#[test]
fn placement_starts_only_the_workers_each_kind_of_job_needs() {
    let mut r = rules(4);
    r.slots = Place::slots(4, &[0], 2);
    // One CPU job, no CUDA job: one CPU worker, no GPU worker.
    let (_, start) = Core::new([job("c")].into_iter().collect(), r.clone(), Instant::now());
    assert_eq!(spawns(&start), [0]);
    // Three CUDA jobs: both of GPU 0's workers, no CPU worker.
    let q = [on("a", "cuda"), on("b", "cuda"), on("c", "cuda")];
    let (_, start) = Core::new(q.into_iter().collect(), r, Instant::now());
    assert_eq!(spawns(&start), [4, 5]);
}

#[test]
fn placement_without_gpus_sends_every_job_to_the_cpu_workers() {
    // No --gpus: a CUDA job goes to any worker unchanged (it runs there if that worker has
    // a CUDA build and a GPU, and ends in `error` otherwise).
    let t0 = Instant::now();
    let (mut core, _) = Core::new(
        [on("g", "cuda:1"), job("c")].into_iter().collect(),
        rules(2),
        t0,
    );
    welcome_all(&mut core, &[0, 1], t0);
    assert_eq!(
        devices(&core.tick(t0)),
        [
            (0, "g".into(), "cuda:1".into()),
            (1, "c".into(), "cpu".into())
        ]
    );
}

#[test]
fn placement_a_crashed_gpu_job_goes_back_to_the_gpu_queue_and_a_gpu_worker_replaces_the_dead_one() {
    let mut r = rules(1);
    r.slots = Place::slots(1, &[7], 1);
    let t0 = Instant::now();
    let (mut core, _) = Core::new([on("g", "cuda"), job("c")].into_iter().collect(), r, t0);
    welcome_all(&mut core, &[0, 1], t0);
    core.tick(t0);
    let a = core.on_exit(1, "worker killed by signal 9", t0);
    assert!(
        a.iter().any(|a| matches!(
            a,
            Action::Spawn {
                worker: 1,
                place: Place::Gpu(7),
                ..
            }
        )),
        "{a:?}"
    );
    // The CPU worker, idle after its job, never takes the CUDA job.
    core.on_message(0, finished("c", 1), t0);
    assert!(devices(&core.tick(t0)).is_empty());
    core.on_message(1, hello(), t0);
    assert_eq!(devices(&core.tick(t0)), [(1, "g".into(), "cuda:0".into())]);
}

#[test]
fn placement_fails_at_once_when_cpu_jobs_have_no_cpu_worker() {
    let mut r = rules(1);
    r.slots = vec![Place::Gpu(0)];
    let (core, a) = Core::new([job("c")].into_iter().collect(), r, Instant::now());
    assert!(core.is_done());
    assert!(
        matches!(&a[..], [Action::Fail(m)] if m.contains("1 jobs run on the CPU but the sweep has only GPU workers")),
        "{a:?}"
    );
}

#[test]
fn placement_is_described_as_the_core_applies_it() {
    let d = describe_placement(&Place::slots(2, &[0, 1], 2), (3, 8));
    assert_eq!(
        d[0],
        "placement: 3 CPU jobs on 2 CPU workers (workers 0, 1)"
    );
    assert_eq!(
        d[1],
        "  8 CUDA jobs on 4 GPU workers (GPU 0: workers 2, 3; GPU 1: workers 4, 5); each worker sees only its GPU, as cuda:0"
    );
    let none = describe_placement(&Place::slots(2, &[], 1), (3, 2));
    assert_eq!(none[0], "placement: 5 jobs on 2 CPU workers (workers 0, 1)");
    assert!(
        none[1].contains("2 of them ask for CUDA: without --gpus"),
        "{none:?}"
    );
}

mod pruning {
    use super::*;
    use crate::prune::{Method, Metric, PruneConfig, PrunedJob, Pruner, Within};
    use groundlab_shared::run::RungReport;

    /// ASHA at one rung (step 5), keep a third, over one-seed configurations `ids`.
    fn pruner(ids: &[&str]) -> Pruner {
        let cfg = PruneConfig {
            method: Method::Asha,
            rungs: vec![5],
            keep: 1.0 / 3.0,
            metric: Metric::MeanCategoryF1,
            test_size: 100,
            within: vec![Within::Arch],
            evidence: None,
        };
        let jobs: Vec<PrunedJob> = ids
            .iter()
            .map(|i| PrunedJob {
                id: i.to_string(),
                config_key: i.to_string(),
                config_label: format!("config {i}"),
                group_key: "lstm_flat".into(),
                chance_loss: std::f64::consts::LN_2,
            })
            .collect();
        Pruner::new(cfg, &jobs)
    }

    fn rung(id: &str, attempt: u32, f1: f64) -> ToCoordinator {
        ToCoordinator::Rung {
            job_id: id.into(),
            attempt,
            report: RungReport {
                rung: 5,
                step: 5,
                loss: 0.5,
                by_group: Default::default(),
                mean_f1: f1,
                test_size: 100,
                seconds: 0.0,
            },
        }
    }

    /// (worker, job, attempt, the step the order stops at).
    fn stops(actions: &[Action]) -> Vec<(usize, String, u32, Option<usize>)> {
        sent(actions)
            .into_iter()
            .map(|(w, o)| (w, o.job_id.clone(), o.attempt, o.stop_at.map(|s| s.step)))
            .collect()
    }

    fn decisions(actions: &[Action]) -> Vec<(String, bool, usize)> {
        actions
            .iter()
            .filter_map(|a| match a {
                Action::Decisions(d) => Some(d),
                _ => None,
            })
            .flatten()
            .map(|d| (d.config.clone(), d.promoted, d.rank))
            .collect()
    }

    fn start(
        queue: &[&str],
        parked: &[&str],
        p: Pruner,
        workers: usize,
    ) -> (Core, Instant, Vec<Action>) {
        let t0 = Instant::now();
        let pruning = Pruning {
            pruner: p,
            parked: parked.iter().map(|i| job(i)).collect(),
        };
        let (core, a) = Core::new_pruned(
            queue.iter().map(|i| job(i)).collect(),
            rules(workers),
            t0,
            Some(pruning),
        );
        (core, t0, a)
    }

    #[test]
    fn orders_stop_at_the_rung_and_asha_promotes_as_reports_arrive() {
        let (mut core, t0, a) = start(&["a", "b", "c"], &[], pruner(&["a", "b", "c"]), 2);
        assert_eq!(spawns(&a), [0, 1]);
        for k in 0..2 {
            core.on_message(k, hello(), t0);
        }
        let a = core.tick(t0);
        assert_eq!(
            stops(&a),
            [(0, "a".into(), 1, Some(5)), (1, "b".into(), 1, Some(5))]
        );
        // The rung evaluation's M is the grid's (100), under the job's own 8000.
        assert_eq!(sent(&a)[0].1.stop_at.unwrap().test_size, 100);
        // a reports 0.2 at the rung: stored, nothing decided (⌊1/3⌋ = 0); its worker
        // takes c.
        let r = core.on_message(0, rung("a", 1, 0.2), t0);
        assert!(
            matches!(&r[..], [Action::Rung { rung: 5, metric, job, .. }] if *metric == 0.2 && job.id == "a"),
            "{r:?}"
        );
        assert_eq!(stops(&core.tick(t0)), [(0, "c".into(), 1, Some(5))]);
        assert!(decisions(&core.on_message(1, rung("b", 1, 0.6), t0)).is_empty());
        assert!(core.tick(t0).is_empty(), "nothing to run: b waits");
        // c completes the cohort: b is the top third, promoted, and goes to the idle
        // worker first, to its end (no rung left), as attempt 2.
        let r = core.on_message(0, rung("c", 1, 0.4), t0);
        assert_eq!(decisions(&r), [("config b".into(), true, 1)]);
        assert_eq!(stops(&core.tick(t0)), [(0, "b".into(), 2, None)]);
        let mut parked: Vec<&str> = core.parked().map(|j| j.id.as_str()).collect();
        parked.sort();
        assert_eq!(parked, ["a", "c"]);
        // b ends: the sweep stores the two left stopped, with their ranks, and ends.
        let r = core.on_message(0, finished("b", 2), t0);
        assert!(matches!(&r[..], [Action::Ingest { .. }]));
        let end = core.tick(t0);
        assert_eq!(
            decisions(&end),
            [("config c".into(), false, 2), ("config a".into(), false, 3)]
        );
        assert!(matches!(end.last(), Some(Action::Shutdown)));
    }

    #[test]
    fn a_restart_promotes_what_the_stored_reports_allow_and_starts_a_worker_for_it() {
        let mut p = pruner(&["a", "b"]);
        p.record("a", 5, 0.3, 0.3);
        p.record("b", 5, 0.7, 0.7);
        // Both stopped at the rung; nothing queued. The cohort is complete: b goes on.
        let (mut core, t0, a) = start(&[], &["a", "b"], p, 2);
        assert_eq!(decisions(&a), [("config b".into(), true, 1)]);
        assert_eq!(spawns(&a), [0], "one worker for the one promoted job");
        core.on_message(0, hello(), t0);
        assert_eq!(stops(&core.tick(t0)), [(0, "b".into(), 1, None)]);
    }

    #[test]
    fn a_run_that_fails_before_the_rung_leaves_the_others_to_be_compared() {
        let (mut core, t0, _) = start(&["a", "b"], &[], pruner(&["a", "b"]), 2);
        for k in 0..2 {
            core.on_message(k, hello(), t0);
        }
        core.tick(t0);
        assert!(decisions(&core.on_message(0, rung("a", 1, 0.1), t0)).is_empty());
        let failed = ToCoordinator::Finished {
            job_id: "b".into(),
            attempt: 1,
            result: Box::new(RunResult {
                status: RunStatus::Failed,
                reason: Some("non-finite loss".into()),
                ..*result()
            }),
        };
        let r = core.on_message(1, failed, t0);
        assert!(matches!(&r[0], Action::Ingest { .. }));
        assert_eq!(decisions(&r), [("config a".into(), true, 1)]);
        assert_eq!(stops(&core.tick(t0)), [(0, "a".into(), 2, None)]);
    }

    #[test]
    fn a_seed_added_after_its_configuration_was_promoted_goes_on_without_waiting() {
        // Configuration x has seeds x0 (reported, and promoted by an earlier run) and x1
        // (new to the grid).
        let cfg = PruneConfig {
            method: Method::Asha,
            rungs: vec![5],
            keep: 1.0 / 3.0,
            metric: Metric::MeanCategoryF1,
            test_size: 100,
            within: vec![Within::Arch],
            evidence: None,
        };
        let jobs: Vec<PrunedJob> = ["x0", "x1"]
            .iter()
            .map(|i| PrunedJob {
                id: i.to_string(),
                config_key: "x".into(),
                config_label: "config x".into(),
                group_key: "g".into(),
                chance_loss: std::f64::consts::LN_2,
            })
            .collect();
        let mut p = Pruner::new(cfg, &jobs);
        p.record("x0", 5, 0.5, 0.5);
        p.restore_promotion("config x", 5);
        let (mut core, t0, _) = start(&["x1"], &["x0"], p, 1);
        core.on_message(0, hello(), t0);
        // x0 was parked in the store but its configuration went on: it is queued first.
        assert_eq!(stops(&core.tick(t0)), [(0, "x0".into(), 1, None)]);
        core.on_message(0, finished("x0", 1), t0);
        assert_eq!(stops(&core.tick(t0)), [(0, "x1".into(), 1, Some(5))]);
        let r = core.on_message(0, rung("x1", 1, 0.4), t0);
        assert!(decisions(&r).is_empty());
        assert_eq!(stops(&core.tick(t0)), [(0, "x1".into(), 2, None)]);
    }

    #[test]
    fn a_stale_rung_report_is_ignored() {
        let (mut core, t0, _) = start(&["a"], &[], pruner(&["a"]), 1);
        core.on_message(0, hello(), t0);
        core.tick(t0);
        assert!(core.on_message(0, rung("a", 0, 0.5), t0).is_empty());
        let r = core.on_message(0, rung("a", 1, 0.5), t0);
        // A cohort of one, complete: promoted at once.
        assert_eq!(decisions(&r), [("config a".into(), true, 1)]);
    }
}
