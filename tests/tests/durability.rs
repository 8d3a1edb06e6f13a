//! Nothing lost: real coordinator and worker processes killed at random moments and at the
//! worst moments (right after a checkpoint is written, right after a result commits), the
//! database file alone after a sweep, honest exit codes, and the fsyncs of a training run.
//!
//! The comparisons with an uninterrupted run rely on bit-identity per CPU kind: both runs
//! are on this machine.

use groundlab_tests::sweep::{grid, ok, wait_for, Env};
use groundlab_tests::{bin, children, kill9, ppid, scratch, shared_data_cache};
use serde_json::Value;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Child, Command};
use std::time::{Duration, Instant};

/// SplitMix64: the test's own seeded generator (the kill schedule must be reproducible).
struct SplitMix(u64);

impl SplitMix {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }
    /// Uniform in [lo, hi).
    fn between(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * (self.next() >> 11) as f64 / (1u64 << 53) as f64
    }
}

/// Kills `coord` and waits for its orphaned workers to notice and exit.
fn kill_coordinator(coord: &mut Child) {
    let workers = children(coord.id());
    kill9(coord.id());
    coord.wait().unwrap();
    for w in workers {
        wait_for(
            "an orphaned worker to exit",
            Duration::from_secs(20),
            || ppid(w).is_none(),
        );
    }
}

/// (status, attempts) per job.
fn jobs(env: &Env) -> BTreeMap<String, (String, i64)> {
    env.export("jobs")
        .iter()
        .map(|j| {
            (
                j["job_id"].as_str().unwrap().to_string(),
                (
                    j["status"].as_str().unwrap().to_string(),
                    j["attempts"].as_i64().unwrap(),
                ),
            )
        })
        .collect()
}

/// A temporary of a writer killed mid-write (`.tmp-…`) or mid-removal (`.trash-…`).
fn is_temporary(name: &str) -> bool {
    name.contains(".tmp-") || name.starts_with(".trash-")
}

/// Every entry under `runs`, at any depth, without looking inside temporaries. Directories
/// that vanish while it reads (a sweep still running) are skipped.
fn entries_under(runs: &Path) -> Vec<PathBuf> {
    let mut found = Vec::new();
    let mut stack = vec![runs.to_path_buf()];
    while let Some(d) = stack.pop() {
        let Ok(rd) = std::fs::read_dir(&d) else {
            continue;
        };
        for e in rd.flatten() {
            let p = e.path();
            if p.is_dir() && !is_temporary(&e.file_name().to_string_lossy()) {
                stack.push(p.clone());
            }
            found.push(p);
        }
    }
    found
}

fn name_of(p: &Path) -> String {
    p.file_name()
        .unwrap_or_default()
        .to_string_lossy()
        .into_owned()
}

/// The temporaries under `runs`, at any depth.
fn leftovers(runs: &Path) -> Vec<PathBuf> {
    entries_under(runs)
        .into_iter()
        .filter(|p| is_temporary(&name_of(p)))
        .collect()
}

/// Every file a run directory holds is whole: each checkpoint verifies (its checksums), each
/// JSON file parses. Temporaries of a writer killed mid-write (`.tmp-…`) or mid-removal
/// (`.trash-…`) are skipped: they are never read, and the run removes those of dead writers
/// when it resumes or checkpoints.
fn assert_runs_whole(runs: &Path) {
    let mut stack = vec![runs.to_path_buf()];
    let mut checkpoints = 0;
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap().flatten() {
            let p = e.path();
            let name = e.file_name().to_string_lossy().to_string();
            if is_temporary(&name) {
                continue;
            }
            if p.is_dir() {
                if name.starts_with("step_") {
                    checkpoints += 1;
                }
                stack.push(p);
            } else if name.ends_with(".json") {
                let b = std::fs::read(&p).unwrap();
                serde_json::from_slice::<Value>(&b)
                    .unwrap_or_else(|e| panic!("{}: not whole: {e}", p.display()));
            }
        }
        // Every kept checkpoint verifies (state and checksums), not only the newest; read
        // only, so that a damaged one fails here instead of being fallen back from.
        if d.file_name().is_some_and(|n| n == "checkpoints") {
            for c in std::fs::read_dir(&d).unwrap().flatten() {
                if c.file_name().to_string_lossy().starts_with("step_") {
                    groundlab_worker::train::checkpoint::load(&c.path())
                        .unwrap_or_else(|e| panic!("not whole: {e:#}"));
                }
            }
        }
    }
    assert!(checkpoints > 0, "the runs wrote checkpoints");
}

const CHAOS_JOBS: usize = 8;
const CHAOS_STEPS: u64 = 2000;
const CHAOS_KILLS: usize = 24;

/// How far the sweep under `runs` has got, in steps summed over its jobs: a job's newest
/// checkpoint, or all of its `steps` once its `result.json` is written. It never goes back:
/// a killed attempt resumes from its newest checkpoint, which stays until a newer one is
/// whole.
fn steps_done(runs: &Path, steps: u64) -> u64 {
    let mut per_run: BTreeMap<PathBuf, u64> = BTreeMap::new();
    for p in entries_under(runs) {
        let name = name_of(&p);
        let (run, at) = if name == "result.json" {
            (p.parent().unwrap().to_path_buf(), steps)
        } else if let Some(n) = name.strip_prefix("step_").and_then(|s| s.parse().ok()) {
            let dir = p.parent().unwrap();
            if name_of(dir) != "checkpoints" {
                continue;
            }
            (dir.parent().unwrap().to_path_buf(), n)
        } else {
            continue;
        };
        let e = per_run.entry(run).or_default();
        *e = (*e).max(at);
    }
    per_run.values().sum()
}

/// A sweep of 8 small jobs under 24 kill -9s at seeded random points of its progress — of
/// workers mostly, of the coordinator every fourth time (restarted at once, as a user
/// would) — resumed to completion: every job has exactly one result, equal to the
/// uninterrupted run's.
#[test]
fn a_sweep_under_two_dozen_kill9s_ends_with_the_uninterrupted_results() {
    let text = grid(
        "chaos",
        &["lstm_flat", "transformer_ut"],
        4,
        CHAOS_STEPS as usize,
    )
    .replace("checkpoint_every = 20", "checkpoint_every = 25");
    let reference = Env::new("chaos-ref");
    let g = reference.write("g.toml", &text);
    let t0 = Instant::now();
    ok(&reference.sweep(&g, 2));
    let uninterrupted = t0.elapsed();
    let expected = reference.finals();
    assert_eq!(jobs(&reference).len(), CHAOS_JOBS);

    let env = Env::new("chaos");
    let g = env.write("g.toml", &text);
    let runs = env.dir.join("runs");
    // Every job may crash as often as it is hit.
    let extra = ["--crash-limit", "1000"];
    let mut rng = SplitMix(0x5eed_c4a0);
    // The kills follow the sweep's progress, not the clock, so that they land while jobs
    // run on a machine of any speed: the i-th waits until the jobs have done about
    // (i + ½)/25 of their steps.
    let total = CHAOS_JOBS as u64 * CHAOS_STEPS;
    let at: Vec<u64> = (0..CHAOS_KILLS)
        .map(|i| {
            let share = (i as f64 + 0.5 + rng.between(-0.4, 0.4)) / (CHAOS_KILLS + 1) as f64;
            (share * total as f64) as u64
        })
        .collect();
    // A worker killed before its handshake is a bad start, and three in a row stop a sweep
    // (rightly: that is a broken worker binary); so only processes this old are killed.
    let settled = Duration::from_millis(300);
    let mut first_seen: BTreeMap<u32, Instant> = BTreeMap::new();
    let mut coord = env.spawn_sweep(&g, 2, &extra, "sweep-0.log");
    let mut coord_since = Instant::now();
    let (mut worker_kills, mut coordinator_kills) = (0, 0);
    let mut log = 0;
    while worker_kills + coordinator_kills < CHAOS_KILLS {
        std::thread::sleep(Duration::from_millis(25));
        if let Some(status) = coord.try_wait().unwrap() {
            // Finished before the schedule did: the kills so far stand; the sweep is done.
            assert!(status.success(), "{status:?}");
            break;
        }
        let now = Instant::now();
        let workers = children(coord.id());
        for w in &workers {
            first_seen.entry(*w).or_insert(now);
        }
        let kill = worker_kills + coordinator_kills;
        if steps_done(&runs, CHAOS_STEPS) < at[kill] {
            continue;
        }
        if kill % 4 == 3 {
            if now - coord_since < settled {
                continue;
            }
            kill_coordinator(&mut coord);
            coordinator_kills += 1;
            log += 1;
            coord = env.spawn_sweep(&g, 2, &extra, &format!("sweep-{log}.log"));
            coord_since = Instant::now();
        } else {
            let old: Vec<u32> = workers
                .into_iter()
                .filter(|w| now - first_seen[w] >= settled)
                .collect();
            if old.is_empty() {
                continue;
            }
            let w = old[(rng.next() % old.len() as u64) as usize];
            // A worker that exited between the look and the kill is no kill.
            if Command::new("kill")
                .args(["-9", &w.to_string()])
                .status()
                .unwrap()
                .success()
            {
                worker_kills += 1;
            }
        }
    }
    let status = coord.wait().unwrap();
    assert!(status.success(), "the last coordinator: {status:?}");
    eprintln!(
        "chaos: {worker_kills} worker kills, {coordinator_kills} coordinator kills; uninterrupted run {:.1} s",
        uninterrupted.as_secs_f64()
    );
    assert!(
        worker_kills + coordinator_kills >= 20 && coordinator_kills >= 4 && worker_kills >= 14,
        "the sweep outran the schedule ({worker_kills} + {coordinator_kills} kills)"
    );
    // One more run is a resume with nothing to do.
    let again = env.sweep(&g, 2);
    ok(&again);
    assert!(
        String::from_utf8_lossy(&again.stderr).contains("0 to run"),
        "{}",
        String::from_utf8_lossy(&again.stderr)
    );
    let js = jobs(&env);
    assert_eq!(js.len(), CHAOS_JOBS);
    for (id, (status, _)) in &js {
        assert!(
            ["completed", "collapsed"].contains(&status.as_str()),
            "{id}: {status}"
        );
    }
    assert!(
        js.values().map(|(_, a)| a).sum::<i64>() > CHAOS_JOBS as i64,
        "the kills cost attempts"
    );
    // `finals` asserts that no result row is doubled.
    assert_eq!(
        env.finals(),
        expected,
        "the same results as without the kills"
    );
    assert_runs_whole(&env.dir.join("runs"));
}

/// Runs grid `text` in `env` to completion with every worker process aborting at crash point
/// `at` (`point:n`), retried as often as it takes; asserts that the sweep succeeded and that
/// workers died there, and returns its stderr.
fn sweep_crashing_workers(env: &Env, text: &str, at: &str) -> String {
    let g = env.write("g.toml", text);
    let mut args = env.sweep_args(&g, 2);
    args.extend(["--crash-limit".into(), "1000".into()]);
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    let out = env
        .cmd(&args)
        .env(groundlab_shared::fault::ENV, at)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(out.status.success(), "{err}");
    assert!(
        err.contains("killed by signal 6"),
        "the workers died at the crash point {at}:\n{err}"
    );
    err
}

/// A crash at the worst moments: right after each checkpoint is on disk (every attempt of
/// every job dies there, so each resumes from the checkpoint it just wrote), and right after
/// each result commits (the coordinator dies; the next one must not run that job again).
/// After each crash every file is whole, and the sweep completes to the uninterrupted
/// results.
#[test]
fn crashes_right_after_a_checkpoint_and_right_after_a_commit_leave_whole_files() {
    let text = grid("worst", &["lstm_flat", "transformer_ut"], 2, 200);
    let reference = Env::new("worst-ref");
    let g = reference.write("g.toml", &text);
    ok(&reference.sweep(&g, 2));
    let expected = reference.finals();

    // Every worker process aborts right after its second checkpoint.
    let env = Env::new("worst-checkpoint");
    let err = sweep_crashing_workers(&env, &text, "checkpoint-written:2");
    assert!(err.contains("resuming from step"), "{err}");
    assert_eq!(env.finals(), expected);
    assert_runs_whole(&env.dir.join("runs"));

    // Every worker process aborts in the middle of removing an old checkpoint (renamed out
    // of the `step_` names, not yet deleted): no half-deleted checkpoint is ever taken for
    // one, and what the removal left is cleared when the run resumes.
    let env = Env::new("worst-discard");
    sweep_crashing_workers(&env, &text, "checkpoint-discarding:1");
    assert_eq!(env.finals(), expected);
    assert_runs_whole(&env.dir.join("runs"));
    assert_eq!(
        leftovers(&env.dir.join("runs")),
        Vec::<PathBuf>::new(),
        "every resumed run cleared its dead writers' trash"
    );

    // The coordinator aborts right after its first result commits, run after run.
    let env = Env::new("worst-commit");
    let g = env.write("g.toml", &text);
    let mut runs = 0;
    // Job → its attempts when its result was first seen: a committed job never runs again.
    let mut committed: BTreeMap<String, i64> = BTreeMap::new();
    loop {
        runs += 1;
        assert!(runs <= 8, "no progress after {runs} runs");
        let mut args = env.sweep_args(&g, 2);
        args.push("--no-report".into());
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        let mut child = env
            .cmd(&args)
            .env(groundlab_shared::fault::ENV, "result-committed:1")
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap();
        let pid = child.id();
        // Its workers outlive it by a moment: wait for them before the next run.
        let mut workers = Vec::new();
        let status = loop {
            workers.extend(children(pid));
            if let Some(s) = child.try_wait().unwrap() {
                break s;
            }
            std::thread::sleep(Duration::from_millis(20));
        };
        for w in workers {
            wait_for(
                "an orphaned worker to exit",
                Duration::from_secs(20),
                || ppid(w).is_none(),
            );
        }
        let js = jobs(&env);
        for (id, (s, attempts)) in &js {
            if s == "completed" || s == "collapsed" {
                let first = *committed.entry(id.clone()).or_insert(*attempts);
                assert_eq!(first, *attempts, "{id}: committed, then run again");
            }
        }
        let done = committed.len();
        if status.success() {
            assert_eq!(done, 4, "{js:?}");
            break;
        }
        // The committed results are there, whole, each once (`finals` checks).
        assert!(done >= runs.min(4), "run {runs}: {done} results: {js:?}");
        env.finals();
        assert_runs_whole(&env.dir.join("runs"));
    }
    assert!(runs >= 4, "one commit per run: {runs} runs");
    assert_eq!(env.finals(), expected);
}

/// After a sweep the `.db` file alone is the database: copied without its `-wal`, it shows
/// every result. A sweep whose jobs end in `error` exits 3; bad flags exit 1.
#[test]
fn the_db_file_alone_is_the_database_and_exit_codes_tell_errors_from_results() {
    let env = Env::new("self-contained");
    let g = env.write("g.toml", &grid("alone", &["lstm_flat"], 2, 20));
    ok(&env.sweep(&g, 2));
    let mut wal = env.db().into_os_string();
    wal.push("-wal");
    assert_eq!(
        std::fs::metadata(&wal).map(|m| m.len()).unwrap_or(0),
        0,
        "the WAL is checkpointed and emptied when the sweep ends"
    );
    let elsewhere = scratch("self-contained-copy");
    std::fs::copy(env.db(), elsewhere.join("copy.db")).unwrap();
    let status = Command::new(bin("coordinator"))
        .args(["status", "--db"])
        .arg(elsewhere.join("copy.db"))
        .output()
        .unwrap();
    let text = ok(&status);
    assert!(text.contains("sweep alone: 2 jobs"), "{text}");
    let table = Command::new(bin("coordinator"))
        .args(["results", "--sweep", "alone", "--db"])
        .arg(elsewhere.join("copy.db"))
        .output()
        .unwrap();
    assert!(ok(&table).contains("lstm_flat"));
    // A damaged database is an error (exit 1, said once), not an empty export.
    let damaged = elsewhere.join("damaged.db");
    let mut bytes = std::fs::read(elsewhere.join("copy.db")).unwrap();
    let n = bytes.len();
    assert!(n > 60_000, "a database of some pages: {n} bytes");
    for b in &mut bytes[n / 3..n / 3 + 20_000] {
        *b = 0x5a;
    }
    std::fs::write(&damaged, bytes).unwrap();
    for what in ["jobs", "groups", "descriptions"] {
        let out = Command::new(bin("coordinator"))
            .args(["export", "--what", what, "--db"])
            .arg(&damaged)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(1), "export {what}: {err}");
        assert_eq!(err.matches("malformed").count(), 1, "said once: {err}");
    }
    // Each result says what computed it.
    let compute = env.export("jobs")[0]["compute"]
        .as_str()
        .unwrap()
        .to_string();
    assert!(compute.starts_with("cpu "), "{compute}");

    // A device this build lacks: every job ends in `error`; exit 3, the reason stored.
    let bad = env.write(
        "cuda.toml",
        &grid("nocuda", &["lstm_flat"], 1, 20)
            .replace("[fixed]\n", "[fixed]\ndevice = \"cuda:0\"\n"),
    );
    let out = env.sweep(&bad, 1);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(3), "{err}");
    assert!(
        err.contains("sweep nocuda: 1 of 1 jobs ended in `error`"),
        "{err}"
    );
    let st = ok(&env.cmd(&["status", "--sweep", "nocuda"]).output().unwrap());
    assert!(st.contains("--features cuda"), "{st}");
    // Out-of-range flags are refused, not clamped.
    for (flag, v) in [
        ("--workers", "0"),
        ("--threads", "0"),
        ("--crash-limit", "0"),
    ] {
        let g = g.display().to_string();
        let out = env.cmd(&["sweep", &g, flag, v]).output().unwrap();
        assert_eq!(out.status.code(), Some(1), "{flag} {v}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            err.contains(&format!("{flag} 0: must be at least 1")),
            "{err}"
        );
    }
}

/// Ctrl-C (SIGINT) mid-sweep: exit 130, the running jobs back in the queue, and the WAL
/// checkpointed into the `.db` file as at a normal end; the same command then completes.
#[test]
fn ctrl_c_leaves_a_self_contained_database_and_the_sweep_resumes() {
    let env = Env::new("ctrl-c");
    let g = env.write("g.toml", &grid("ctrlc", &["lstm_flat"], 2, 2000));
    let mut coord = env.spawn_sweep(&g, 2, &[], "sweep.log");
    wait_for("a checkpoint", Duration::from_secs(120), || {
        std::fs::read_dir(env.dir.join("runs/ctrlc"))
            .map(|rd| {
                rd.flatten()
                    .any(|j| j.path().join("checkpoints/LATEST").exists())
            })
            .unwrap_or(false)
    });
    assert!(Command::new("kill")
        .args(["-INT", &coord.id().to_string()])
        .status()
        .unwrap()
        .success());
    let status = coord.wait().unwrap();
    let log = std::fs::read_to_string(env.dir.join("sweep.log")).unwrap();
    assert_eq!(status.code(), Some(130), "{log}");
    assert!(log.contains("interrupted"), "{log}");
    let mut wal = env.db().into_os_string();
    wal.push("-wal");
    assert_eq!(
        std::fs::metadata(&wal).map(|m| m.len()).unwrap_or(0),
        0,
        "the WAL is checkpointed on Ctrl-C too"
    );
    let st = ok(&env.cmd(&["status"]).output().unwrap());
    assert!(st.contains("pending"), "{st}");
    ok(&env.sweep(&g, 2));
    let js = jobs(&env);
    assert!(
        js.values()
            .all(|(s, _)| s == "completed" || s == "collapsed"),
        "{js:?}"
    );
}

/// `strace` counts the fsyncs of a real training run with two checkpoints: each checkpoint's
/// files and directories, the run's outputs.
#[test]
fn a_training_run_with_two_checkpoints_syncs_its_files() {
    if Command::new("strace").arg("-V").output().is_err() {
        eprintln!("SKIPPED a_training_run_with_two_checkpoints_syncs_its_files: strace is not installed (.ci/run installs it)");
        return;
    }
    let root = scratch("fsync");
    let spec = root.join("spec.toml");
    std::fs::write(
        &spec,
        format!(
            "steps = 8\nbatch_size = 16\neval_every = 8\ncheckpoint_every = 4\nlog_every = 4\n\
             lr = 1e-3\ndata_cache = \"{}\"\n\
             [model]\narch = \"lstm_flat\"\nhidden = 8\nlayers = 1\nheads = 2\n\
             [data]\nmin_positives = 2\nobs_test_traces = 400\nhard_negatives_per_description = 30\n\
             [eval]\ntest_size = 10\nobs_test = false\nhard_negatives = false\n",
            shared_data_cache().display()
        ),
    )
    .unwrap();
    let trace = root.join("strace.txt");
    let out = Command::new("strace")
        .args(["-f", "-c", "-e", "trace=fsync,fdatasync", "-o"])
        .arg(&trace)
        .arg(bin("worker"))
        .args(["train", "--config"])
        .arg(&spec)
        .arg("--set")
        .arg(format!("out_dir={}", root.join("run").display()))
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let summary = std::fs::read_to_string(&trace).unwrap();
    let calls: u64 = summary
        .lines()
        .filter(|l| l.trim_end().ends_with("fsync") || l.trim_end().ends_with("fdatasync"))
        .filter_map(|l| l.split_whitespace().nth(3)?.parse::<u64>().ok())
        .sum();
    let checkpoints = std::fs::read_dir(root.join("run/checkpoints"))
        .unwrap()
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().starts_with("step_"))
        .count();
    assert_eq!(checkpoints, 2, "steps 4 and 8");
    // Per checkpoint: 3 files + the new directory + its parent after the rename + LATEST and
    // the directory again = 7; the outputs add more.
    assert!(calls >= 3 * 2, "{calls} fsync calls:\n{summary}");
    eprintln!("a training run with two checkpoints: {calls} fsync calls");
}
