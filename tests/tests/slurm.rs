//! The Slurm backend end to end on a real Slurm cluster (the single-node one that `.ci/run`
//! starts with `scripts/local-slurm.sh`): `sbatch` arrays of `worker run-shard` tasks,
//! result files on the filesystem, the coordinator ingesting them into a real SQLite file.
//! Without a cluster the tests say so loudly and pass without checking anything.

use groundlab_tests::kill9;
use groundlab_tests::sweep::{grid, ok, wait_for, Env};
use std::path::Path;
use std::process::{Command, Output};
use std::time::Duration;

/// Whether a Slurm cluster answers; a loud skip otherwise.
fn cluster(test: &str) -> bool {
    let up = Command::new("sinfo")
        .args(["--noheader", "--format=%t"])
        .output()
        .is_ok_and(|o| {
            o.status.success()
                && String::from_utf8_lossy(&o.stdout)
                    .lines()
                    .any(|l| ["idle", "mix", "alloc"].contains(&l.trim()))
        });
    if !up {
        eprintln!(
            "SKIPPED {test}: no Slurm cluster answers `sinfo` (start one with scripts/local-slurm.sh start; .ci/run does)"
        );
    }
    up
}

/// What makes a test's sweep a Slurm sweep.
const SLURM: &[&str] = &["--backend", "slurm", "--poll", "0.3"];

fn slurm_args(env: &Env, grid: &Path, extra: &[&str]) -> Vec<String> {
    let mut a = env.sweep_args(grid, 1);
    a.extend(SLURM.iter().chain(extra).map(|s| s.to_string()));
    a
}

fn run(env: &Env, args: &[String]) -> Output {
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    env.cmd(&args).output().unwrap()
}

/// The Slurm array ids a database's submissions used.
fn arrays(env: &Env) -> Vec<String> {
    env.export("slurm")
        .iter()
        .filter_map(|r| r["array_id"].as_str().map(str::to_string))
        .collect()
}

fn live_tasks(array: &str) -> usize {
    let o = Command::new("squeue")
        .args([
            "--noheader",
            "--array",
            &format!("--jobs={array}"),
            "--format=%i",
        ])
        .output()
        .unwrap();
    String::from_utf8_lossy(&o.stdout).lines().count()
}

/// A local sweep of the same grid: the reference table.
fn local_reference(name: &str, g: &str) -> Env {
    let env = Env::new(name);
    let p = env.write("grid.toml", g);
    ok(&env.sweep(&p, 2));
    env
}

#[test]
fn a_slurm_sweep_gives_the_local_table_and_a_rerun_submits_nothing() {
    if !cluster("a_slurm_sweep_gives_the_local_table_and_a_rerun_submits_nothing") {
        return;
    }
    let g = grid("viaslurm", &["lstm_flat", "transformer_ut"], 2, 20);
    let reference = local_reference("slurm-ref", &g);
    let env = Env::new("slurm-sweep");
    let p = env.write("grid.toml", &g);
    // A hostile runs directory: quotes, a command substitution, backquotes, a `%`. Every
    // path in the batch scripts is quoted, so the shell runs none of it.
    let hostile = "runs dir 'q' \"d\" $(touch PWNED) `touch PWNED2` %A";
    let args = slurm_args(
        &env,
        &p,
        &[
            "--per-task",
            "2",
            "--max-array-size",
            "1",
            "--runs-dir",
            hostile,
        ],
    );
    let out = run(&env, &args);
    let table = ok(&out);
    let err = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(
        err.contains("in 2 array task(s)") && err.contains("Slurm arrays"),
        "{err}"
    );
    assert!(
        table.contains("lstm_flat") && table.contains("transformer_ut"),
        "{table}"
    );
    assert!(!env.dir.join("PWNED").exists() && !env.dir.join("PWNED2").exists());
    // Two arrays of one task each (MaxArraySize 1), each with its own quoted script.
    assert_eq!(arrays(&env).len(), 2);
    let sub = env
        .dir
        .join(hostile)
        .join("viaslurm")
        .join("slurm")
        .join("1");
    let script = std::fs::read_to_string(sub.join("array-1.sh")).unwrap();
    assert!(script.contains("--shard-offset 1"), "{script}");
    assert!(script.contains(r#"'\''q'\''"#), "{script}");
    // Task logs landed where asked, with the literal `%A` of the directory kept.
    let logs: Vec<_> = std::fs::read_dir(sub.join("logs"))
        .unwrap()
        .flatten()
        .collect();
    assert_eq!(logs.len(), 2, "{logs:?}");

    // The same numbers as the local workers', nothing doubled, one attempt each.
    assert_eq!(env.finals(), reference.finals());
    for j in env.export("jobs") {
        assert_eq!(j["attempts"], 1, "{j}");
    }
    assert_eq!(
        env.export("descriptions").len(),
        reference.export("descriptions").len()
    );

    // Again: a resume with nothing to do submits nothing.
    let out = run(&env, &args);
    ok(&out);
    let err = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(
        err.contains("0 to run") && !err.lines().any(|l| l.starts_with("submitted")),
        "{err}"
    );
    assert_eq!(arrays(&env).len(), 2);

    // A new database over the same runs directory: submission ids start again at 1, and
    // the old submission's result files are moved aside instead of being taken as new.
    for ext in ["", "-wal", "-shm"] {
        let _ = std::fs::remove_file(format!("{}{ext}", env.db().display()));
    }
    let out = run(&env, &args);
    ok(&out);
    let err = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(
        err.contains("was left by another database") && err.contains("4 results ingested"),
        "{err}"
    );
    assert_eq!(env.finals(), reference.finals());
}

#[test]
fn a_task_killed_mid_run_is_retried_and_resumes_to_the_same_result() {
    if !cluster("a_task_killed_mid_run_is_retried_and_resumes_to_the_same_result") {
        return;
    }
    // Long enough that the kill lands mid-training: with the fused kernels 600 steps of this
    // model take half a second, and the kill could arrive after training had ended.
    let g = grid("slurmkill", &["lstm_flat"], 1, 4000);
    let reference = local_reference("slurm-kill-ref", &g);
    let env = Env::new("slurm-kill");
    let p = env.write("grid.toml", &g);
    let mut child = env.spawn_sweep(&p, 1, SLURM, "sweep.log");
    // The task's worker, once it has written a checkpoint.
    let runs = env.dir.join("runs").join("slurmkill");
    let mut pid = None;
    wait_for(
        "a checkpoint of the Slurm task",
        Duration::from_secs(120),
        || {
            let ck = std::fs::read_dir(&runs).ok().is_some_and(|d| {
                d.flatten()
                    .any(|j| j.path().join("checkpoints").join("LATEST").exists())
            });
            if ck {
                pid = run_shard_pid(&env.dir);
            }
            pid.is_some()
        },
    );
    kill9(pid.unwrap());
    let status = child.wait().unwrap();
    let err = std::fs::read_to_string(env.dir.join("sweep.log")).unwrap();
    assert!(status.success(), "{err}");
    assert!(
        err.contains("ended FAILED"),
        "the lost task is reported: {err}"
    );
    assert!(err.contains("attempt 2, resuming from step"), "{err}");
    // The worker's own word for it, in the second submission's result file: it continued
    // from a checkpoint the first attempt wrote (every 20 steps), not from step 0.
    let results = runs.join("slurm").join("2").join("results");
    let file = std::fs::read_dir(&results)
        .unwrap()
        .flatten()
        .find(|e| e.file_name().to_string_lossy().ends_with(".a2.json"))
        .expect("attempt 2's result file");
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(file.path()).unwrap()).unwrap();
    let from = report["resumed_from"].as_u64().unwrap_or(0);
    assert!(from > 0 && from.is_multiple_of(20), "{report:#}");
    assert!(err.contains(&format!("resuming from step {from}")), "{err}");
    let jobs = env.export("jobs");
    assert_eq!(jobs[0]["attempts"], 2, "{jobs:?}");
    assert_eq!(jobs[0]["crashes"], 1, "{jobs:?}");
    assert_eq!(env.finals(), reference.finals());
}

/// The pid of a `worker run-shard` whose plan lies under `dir`.
fn run_shard_pid(dir: &Path) -> Option<u32> {
    let needle = dir.display().to_string();
    std::fs::read_dir("/proc").ok()?.flatten().find_map(|e| {
        let pid: u32 = e.file_name().to_str()?.parse().ok()?;
        let cmd = std::fs::read(format!("/proc/{pid}/cmdline")).ok()?;
        let cmd = String::from_utf8_lossy(&cmd).replace('\0', " ");
        (cmd.contains("run-shard") && cmd.contains(&needle)).then_some(pid)
    })
}

#[test]
fn no_wait_then_sync_and_a_requeued_task_doubles_nothing() {
    if !cluster("no_wait_then_sync_and_a_requeued_task_doubles_nothing") {
        return;
    }
    let g = grid("slurmsync", &["lstm_flat", "transformer_tft"], 2, 20);
    let reference = local_reference("slurm-sync-ref", &g);
    let env = Env::new("slurm-sync");
    let p = env.write("grid.toml", &g);
    let out = run(
        &env,
        &slurm_args(&env, &p, &["--no-wait", "--per-task", "2"]),
    );
    ok(&out);
    let err = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(
        err.contains("`coordinator sync") && err.contains("4 trials submitted"),
        "{err}"
    );
    let status = ok(&env.cmd(&["status"]).output().unwrap());
    assert!(
        status.contains("slurm submission") && status.contains("4 running"),
        "{status}"
    );
    let ids = arrays(&env);
    assert_eq!(ids.len(), 1);
    wait_for("the array to finish", Duration::from_secs(180), || {
        live_tasks(&ids[0]) == 0
    });

    // Slurm runs a finished task again before anyone synced…
    requeue(&format!("{}_0", ids[0]));
    wait_for("the requeued task", Duration::from_secs(120), || {
        live_tasks(&ids[0]) == 0
    });
    let out = env.cmd(&["sync"]).output().unwrap();
    ok(&out);
    let err = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(
        err.contains("4 results ingested") && err.contains("1 submission(s) ended"),
        "{err}"
    );
    let first = env.finals();
    assert_eq!(first, reference.finals());
    // The sync that ended the sweep's last submission wrote its report, as `sweep` does.
    let report = env.dir.join("reports").join("slurmsync");
    assert!(err.contains("report: "), "{err}");
    let md = std::fs::read_to_string(report.join("report.md")).unwrap();
    assert!(
        md.contains("lstm_flat") && md.contains("transformer_tft"),
        "{md}"
    );
    assert!(report.join("report.html").is_file());

    // …and once more after: nothing changes, nothing doubles.
    requeue(&format!("{}_1", ids[0]));
    wait_for("the requeued task", Duration::from_secs(120), || {
        live_tasks(&ids[0]) == 0
    });
    let out = env.cmd(&["sync"]).output().unwrap();
    ok(&out);
    assert_eq!(env.finals(), first);
    for j in env.export("jobs") {
        assert_eq!(j["attempts"], 1, "{j}");
    }
    assert_eq!(
        env.export("descriptions").len(),
        reference.export("descriptions").len()
    );
    let status = ok(&env.cmd(&["status"]).output().unwrap());
    assert!(!status.contains("slurm submission"), "{status}");
}

/// `scontrol requeue`, made eligible at once (Slurm otherwise waits two minutes).
fn requeue(task: &str) {
    let ok = Command::new("scontrol")
        .args(["requeue", task])
        .status()
        .unwrap();
    assert!(ok.success(), "scontrol requeue {task}");
    let _ = Command::new("scontrol")
        .args(["update", &format!("JobId={task}"), "StartTime=now"])
        .status();
}

#[test]
fn bad_slurm_options_are_refused_and_a_failed_submission_leaves_jobs_pending() {
    let g = grid("slurmbad", &["lstm_flat"], 1, 20);
    let env = Env::new("slurm-bad");
    let p = env.write("grid.toml", &g);
    // Refused before anything is opened or submitted (no cluster needed).
    let out = run(
        &env,
        &slurm_args(&env, &p, &["--partition", "gpu; touch PWNED"]),
    );
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("--partition") && err.contains("gpu; touch PWNED"),
        "{err}"
    );
    assert!(!env.db().exists() && !env.dir.join("PWNED").exists());
    let out = run(&env, &slurm_args(&env, &p, &["--per-task", "0"]));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--per-task 0"));

    if !cluster("bad_slurm_options_are_refused_and_a_failed_submission_leaves_jobs_pending") {
        return;
    }
    // sbatch itself refuses: its message comes through, and the job goes back to pending.
    let out = run(
        &env,
        &slurm_args(&env, &p, &["--partition", "nosuchpartition"]),
    );
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("sbatch") && err.contains("partition"), "{err}");
    let jobs = env.export("jobs");
    assert_eq!(jobs[0]["status"], "pending", "{jobs:?}");
    let status = ok(&env.cmd(&["status"]).output().unwrap());
    assert!(!status.contains("slurm submission"), "{status}");
    // And the same sweep with a good partition runs it.
    ok(&run(&env, &slurm_args(&env, &p, &["--partition", "local"])));
}

#[test]
fn a_coordinator_killed_while_slurm_runs_is_followed_up_by_the_next_one() {
    if !cluster("a_coordinator_killed_while_slurm_runs_is_followed_up_by_the_next_one") {
        return;
    }
    let g = grid("slurmfollow", &["lstm_flat"], 2, 400);
    let reference = local_reference("slurm-follow-ref", &g);
    let env = Env::new("slurm-follow");
    let p = env.write("grid.toml", &g);
    let mut child = env.spawn_sweep(&p, 1, SLURM, "first.log");
    // Killed once a task reports progress: the jobs are out on Slurm.
    let sub = env
        .dir
        .join("runs")
        .join("slurmfollow")
        .join("slurm")
        .join("1");
    wait_for("a task's progress", Duration::from_secs(120), || {
        std::fs::read_dir(sub.join("results").join("progress")).is_ok_and(|d| {
            d.flatten()
                .any(|e| !e.file_name().to_string_lossy().starts_with('.'))
        })
    });
    kill9(child.id());
    child.wait().unwrap();
    // Meanwhile the database says where the jobs run; the next coordinator follows them
    // instead of running them again.
    let status = ok(&env.cmd(&["status"]).output().unwrap());
    assert!(status.contains("on Slurm task"), "{status}");
    let out = run(&env, &slurm_args(&env, &p, &[]));
    ok(&out);
    let err = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(err.contains("following 1 earlier submission"), "{err}");
    assert!(!err.lines().any(|l| l.starts_with("submitted")), "{err}");
    assert_eq!(arrays(&env).len(), 1);
    for j in env.export("jobs") {
        assert_eq!(j["attempts"], 1, "{j}");
    }
    assert_eq!(env.finals(), reference.finals());
}

#[test]
fn ctrl_c_leaves_the_tasks_running_and_sync_wait_collects_them() {
    if !cluster("ctrl_c_leaves_the_tasks_running_and_sync_wait_collects_them") {
        return;
    }
    let g = grid("slurmint", &["lstm_flat"], 2, 300);
    let reference = local_reference("slurm-int-ref", &g);
    let env = Env::new("slurm-int");
    let p = env.write("grid.toml", &g);
    let mut child = env.spawn_sweep(&p, 1, SLURM, "sweep.log");
    wait_for("the submission", Duration::from_secs(60), || {
        std::fs::read_to_string(env.dir.join("sweep.log")).is_ok_and(|l| l.contains("submitted"))
    });
    let sent = Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(sent.success());
    let status = child.wait().unwrap();
    let err = std::fs::read_to_string(env.dir.join("sweep.log")).unwrap();
    assert_eq!(status.code(), Some(130), "{err}");
    assert!(
        err.contains("Slurm keeps running") && err.contains("coordinator sync"),
        "{err}"
    );
    // An interrupted sweep writes no report; the sync that collects its tasks does.
    assert!(!env.dir.join("reports").exists());
    let report = env.dir.join("elsewhere").join("slurmint").join("report.md");
    let out = env
        .cmd(&[
            "sync",
            "--wait",
            "--poll",
            "0.3",
            "--report-dir",
            "elsewhere",
        ])
        .output()
        .unwrap();
    ok(&out);
    let err = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(err.contains("2 results ingested"), "{err}");
    assert_eq!(env.finals(), reference.finals());
    let md = std::fs::read_to_string(&report).unwrap();
    assert!(md.contains("lstm_flat"), "{md}");
}

/// A pruned grid on Slurm: trials stop at the rung and say so in their result files, the
/// coordinator decides as the files arrive, and submits the promoted configuration again,
/// resuming from its rung checkpoint; the decisions match a local sweep of the same grid
/// (the rung reports are the same numbers on one machine).
#[test]
fn a_pruned_sweep_on_slurm_promotes_through_the_result_files() {
    if !cluster("a_pruned_sweep_on_slurm_promotes_through_the_result_files") {
        return;
    }
    let base = grid("slurmpruned", &["lstm_flat"], 2, 40)
        .replace("lrs = [1e-3]", "lrs = [1e-2, 1e-3, 1e-5]")
        .replace("checkpoint_every = 20", "checkpoint_every = 30");
    let g = format!("{base}\n[prune]\nmethod = \"asha\"\nrungs = [10]\ntest_size = 5\n");
    let reference = local_reference("slurm-pruned-ref", &g);
    let env = Env::new("slurm-pruned");
    let p = env.write("grid.toml", &g);
    let out = run(&env, &slurm_args(&env, &p, &["--per-task", "2"]));
    ok(&out);
    let err = String::from_utf8_lossy(&out.stderr).to_string();
    // The first submission carries all six trials to the rung; the second, the two seeds
    // of the promoted configuration to the end.
    let submitted: Vec<&str> = err.lines().filter(|l| l.starts_with("submitted")).collect();
    assert_eq!(submitted.len(), 2, "{err}");
    assert!(submitted[0].starts_with("submitted 6 trials"), "{err}");
    assert!(submitted[1].starts_with("submitted 2 trials"), "{err}");
    let jobs = env.export("jobs");
    let status = |id: &str, js: &[serde_json::Value]| {
        js.iter().find(|j| j["job_id"] == id).unwrap()["status"]
            .as_str()
            .unwrap()
            .to_string()
    };
    let local = reference.export("jobs");
    for j in &jobs {
        let id = j["job_id"].as_str().unwrap();
        assert_eq!(status(id, &jobs), status(id, &local), "{j}");
    }
    assert_eq!(jobs.iter().filter(|j| j["status"] == "pruned").count(), 4);
    let decided = |e: &Env| -> Vec<(String, String, i64)> {
        e.export("decisions")
            .iter()
            .map(|d| {
                (
                    d["config"].as_str().unwrap().to_string(),
                    d["decision"].as_str().unwrap().to_string(),
                    d["rank"].as_i64().unwrap(),
                )
            })
            .collect()
    };
    assert_eq!(decided(&env), decided(&reference));
    assert_eq!(env.finals(), reference.finals());
}

/// Adaptive seeds on Slurm: each round is a submission of the seeds it adds, and the rounds
/// come out as a local sweep's of the same grid (the same runs score the same on one
/// machine, so the same comparisons are decided and the same seeds run).
#[test]
fn adaptive_seeds_on_slurm_submit_one_round_at_a_time_as_a_local_sweep_decides() {
    if !cluster("adaptive_seeds_on_slurm_submit_one_round_at_a_time_as_a_local_sweep_decides") {
        return;
    }
    let g = grid("slurmseeds", &["lstm_flat", "transformer_ut"], 2, 40)
        .replace("seeds = 2\n", "")
        .replace("[fixed]\n", "[fixed]\npositive_ratio = 0.5\n")
        + "\n[seeds]\nadaptive = { min = 2, max = 4, step = 1, comparisons = \"all\" }\n";
    let reference = local_reference("slurm-seeds-ref", &g);
    let env = Env::new("slurm-seeds");
    let p = env.write("grid.toml", &g);
    let out = run(&env, &slurm_args(&env, &p, &[]));
    ok(&out);
    let err = String::from_utf8_lossy(&out.stderr).to_string();
    let ids = |e: &Env| {
        let mut v: Vec<String> = e
            .export("jobs")
            .iter()
            .map(|j| j["job_id"].as_str().unwrap().to_string())
            .collect();
        v.sort();
        v
    };
    let (mine, local) = (ids(&env), ids(&reference));
    assert_eq!(mine, local, "{err}");
    // One submission per round: the first carries 2 seeds of each, each later one the seeds
    // of the round.
    let rounds = err.lines().filter(|l| l.contains("seeds round")).count();
    let submitted: Vec<&str> = err.lines().filter(|l| l.starts_with("submitted")).collect();
    assert_eq!(submitted.len(), rounds, "{err}");
    assert!(submitted[0].starts_with("submitted 4 trials"), "{err}");
    assert!((1..=3).contains(&rounds), "{err}");
    assert_eq!(mine.len(), 4 + 2 * (rounds - 1).min(2), "{err}");
}
