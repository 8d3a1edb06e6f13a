//! The coordinator end to end: real `coordinator` and `worker` processes, real iceoryx2,
//! a real SQLite file. Tiny training jobs (a few hundred steps of h = 8 models) keep each
//! sweep to seconds.

use groundlab_tests::sweep::{grid, ok, wait_for, Env};
use groundlab_tests::{bin, children, kill9, shared_data_cache};
use serde_json::Value;
use std::collections::BTreeMap;
use std::path::Path;
use std::process::Command;
use std::time::Duration;

fn has_checkpoint(runs: &Path) -> bool {
    let Ok(sweeps) = std::fs::read_dir(runs) else {
        return false;
    };
    sweeps.flatten().any(|s| {
        std::fs::read_dir(s.path())
            .map(|jobs| {
                jobs.flatten()
                    .any(|j| j.path().join("checkpoints").join("LATEST").exists())
            })
            .unwrap_or(false)
    })
}

#[test]
fn a_tiny_sweep_completes_and_a_rerun_is_a_resume() {
    let env = Env::new("tiny-sweep");
    let g = env.write(
        "tiny.toml",
        &grid("tiny", &["lstm_flat", "transformer_ut"], 2, 20),
    );
    let out = env.sweep(&g, 2);
    let table = ok(&out);
    assert!(
        table.contains("lstm_flat") && table.contains("transformer_ut"),
        "{table}"
    );
    assert!(table.contains("spatio-temporal"), "{table}");
    let jobs = env.export("jobs");
    assert_eq!(jobs.len(), 4);
    for j in &jobs {
        assert!(
            ["completed", "collapsed"].contains(&j["status"].as_str().unwrap()),
            "{j}"
        );
        assert_eq!(j["attempts"], 1);
        assert_eq!(j["steps_done"], 20);
    }
    let finals = env.finals();
    // 4 jobs × the random test set's 4 categories.
    assert_eq!(finals.len(), 16, "{finals:?}");
    let descr = env.export("descriptions");
    assert_eq!(
        descr.len(),
        4 * 399,
        "every held-out description of every job, once"
    );
    let curves = env.export("curves");
    assert_eq!(curves.len(), 4, "one window of 20 steps per job");
    // The report is written at the end, where the command said.
    let md = std::fs::read_to_string(env.dir.join("reports/tiny/report.md")).unwrap();
    assert!(
        md.contains("lstm_flat") && md.contains("transformer_ut"),
        "{md}"
    );
    assert!(env.dir.join("reports/tiny/report.html").exists());
    // Under each table, the chance level: the F1 of answering true to every pair, here
    // recomputed from the stored per-description counts (basic, held-out descriptions).
    let mut per_job: BTreeMap<String, Vec<f64>> = BTreeMap::new();
    for d in &descr {
        if d["test_set"] == "random" && d["category"] == "basic" {
            let (p, n) = (d["n_pos"].as_f64().unwrap(), d["n_neg"].as_f64().unwrap());
            let f1 = if p > 0.0 {
                2.0 * p / (2.0 * p + n)
            } else {
                0.0
            };
            per_job
                .entry(d["job_id"].as_str().unwrap().to_string())
                .or_default()
                .push(f1);
        }
    }
    assert_eq!(per_job.len(), 4);
    let chance = per_job
        .values()
        .map(|v| v.iter().sum::<f64>() / v.len() as f64)
        .sum::<f64>()
        / 4.0;
    assert!(chance > 0.05, "some positives in the test sets: {chance}");
    let row = format!("| always true (chance level) | {chance:.3} |");
    assert!(md.contains(&row), "no `{row}` in\n{md}");
    let fig = std::fs::read_to_string(env.dir.join("reports/tiny/figure_1_random.svg")).unwrap();
    assert!(
        fig.contains("always true (chance level)"),
        "the figure draws the chance level"
    );
    let line = format!("always true (chance level) on random: basic {chance:.3},");
    assert!(table.contains(&line), "no `{line}` under\n{table}");
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("report: wrote reports/tiny/report.md"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );

    // The same grid again runs nothing; a grown grid runs only the new jobs.
    let again = env.sweep(&g, 2);
    ok(&again);
    assert!(String::from_utf8_lossy(&again.stderr).contains("0 new, 4 with results, 0 to run"));
    let g3 = env.write(
        "tiny3.toml",
        &grid("tiny", &["lstm_flat", "transformer_ut"], 3, 20),
    );
    let grown = env.sweep(&g3, 2);
    ok(&grown);
    assert!(String::from_utf8_lossy(&grown.stderr).contains("2 new, 4 with results, 2 to run"));
    let after = env.finals();
    assert_eq!(after.len(), 24);
    for (k, v) in &finals {
        assert_eq!(after[k], *v, "stored results are kept as they were");
    }
    for j in env.export("jobs") {
        assert_eq!(j["attempts"], 1, "no job ran twice: {j}");
    }

    // Queries.
    let csv = ok(&env
        .cmd(&["results", "--group-by", "arch,category", "--format", "csv"])
        .output()
        .unwrap());
    assert!(csv.starts_with("arch,category,mean,sd,n\n"), "{csv}");
    assert_eq!(csv.lines().count(), 1 + 2 * 4);
    assert!(csv.lines().skip(1).all(|l| l.ends_with(",3")), "{csv}");
    let status = ok(&env.cmd(&["status"]).output().unwrap());
    assert!(status.contains("sweep tiny: 6 jobs"), "{status}");
    let bad = env
        .cmd(&["results", "--group-by", "arch,colour"])
        .output()
        .unwrap();
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("unknown key `colour`"));

    // `upgrade` on a current database changes nothing and says so; the results read the same.
    let up = ok(&env.cmd(&["upgrade"]).output().unwrap());
    assert!(up.contains(", already this groundlab's"), "{up}");
    assert_eq!(env.finals(), after);
    let missing = env
        .cmd(&["upgrade", "--db", "no-such.db"])
        .output()
        .unwrap();
    assert!(!missing.status.success());
    assert!(String::from_utf8_lossy(&missing.stderr).contains("no-such.db: no such database"));
    assert!(!env.dir.join("no-such.db").exists());
}

/// Relies on bit-identity per CPU kind: the killed and the uninterrupted run are both on this
/// machine.
#[test]
fn a_worker_killed_mid_job_costs_one_attempt_and_changes_no_result() {
    // Reference: the same grid, uninterrupted.
    let reference = Env::new("worker-kill-ref");
    let text = grid("wk", &["lstm_flat"], 1, 400);
    let g = reference.write("g.toml", &text);
    ok(&reference.sweep(&g, 1));
    let expected = reference.finals();

    let env = Env::new("worker-kill");
    let g = env.write("g.toml", &text);
    let mut coord = env.spawn_sweep(&g, 1, &[], "sweep.log");
    let runs = env.dir.join("runs");
    wait_for("a checkpoint", Duration::from_secs(120), || {
        has_checkpoint(&runs)
    });
    let workers = children(coord.id());
    assert_eq!(workers.len(), 1, "one worker: {workers:?}");
    kill9(workers[0]);
    let status = coord.wait().unwrap();
    assert!(status.success(), "{status:?}");
    let log = std::fs::read_to_string(env.dir.join("sweep.log")).unwrap();
    assert!(log.contains("killed by signal 9; re-queued"), "{log}");
    assert!(log.contains("(attempt 2, resuming from step"), "{log}");
    let jobs = env.export("jobs");
    assert_eq!(jobs.len(), 1);
    assert_eq!(jobs[0]["status"], reference.export("jobs")[0]["status"]);
    assert_eq!(jobs[0]["attempts"], 2, "{}", jobs[0]);
    assert_eq!(jobs[0]["crashes"], 1);
    assert_eq!(
        env.finals(),
        expected,
        "resumed from the checkpoint to the same result"
    );
}

/// Relies on bit-identity per CPU kind, as the test above does.
#[test]
fn a_coordinator_killed_mid_sweep_resumes_to_the_uninterrupted_results() {
    let text = grid("ck", &["lstm_flat", "transformer_ut"], 1, 300);
    let reference = Env::new("coord-kill-ref");
    let g = reference.write("g.toml", &text);
    ok(&reference.sweep(&g, 1));
    let expected = reference.finals();

    let env = Env::new("coord-kill");
    let g = env.write("g.toml", &text);
    let mut coord = env.spawn_sweep(&g, 1, &[], "sweep.log");
    let runs = env.dir.join("runs");
    wait_for("a checkpoint", Duration::from_secs(120), || {
        has_checkpoint(&runs)
    });

    // A second coordinator on the same database refuses, naming the holder.
    let second = env.sweep(&g, 1);
    assert!(!second.status.success());
    let err = String::from_utf8_lossy(&second.stderr);
    assert!(
        err.contains("in use by another coordinator")
            && err.contains(&format!("pid {}", coord.id())),
        "{err}"
    );

    let workers = children(coord.id());
    kill9(coord.id());
    coord.wait().unwrap();
    // Its orphaned worker notices and exits.
    for w in workers {
        wait_for(
            "the orphaned worker to exit",
            Duration::from_secs(10),
            || groundlab_tests::ppid(w).is_none(),
        );
    }
    // `status` does not claim a dead coordinator's job is running on its worker.
    let st = ok(&env.cmd(&["status"]).output().unwrap());
    assert!(
        st.contains("its coordinator is gone") && !st.contains("on worker"),
        "{st}"
    );
    let resumed = env.sweep(&g, 1);
    let stderr = String::from_utf8_lossy(&resumed.stderr).to_string();
    ok(&resumed);
    assert!(
        stderr.contains("were running when the last coordinator stopped"),
        "{stderr}"
    );
    assert_eq!(env.finals(), expected);
    let statuses = |e: &Env| -> Vec<(Value, Value)> {
        e.export("jobs")
            .iter()
            .map(|j| (j["job_id"].clone(), j["status"].clone()))
            .collect()
    };
    assert_eq!(statuses(&env), statuses(&reference));
}

#[test]
fn bad_grid_files_are_refused_with_file_line_and_key_and_leave_the_database_alone() {
    let env = Env::new("bad-grids");
    let g = env.write("good.toml", &grid("good", &["lstm_flat"], 1, 4));
    ok(&env.sweep(&g, 1));
    let before = std::fs::read(env.db()).unwrap();
    let jobs_before = env.export("jobs");
    let good = grid("good", &["lstm_flat"], 1, 4);
    let cases: [(&str, String, &str); 5] = [
        (
            "unknown key",
            good.replace("seeds = 1", "seeds = 1\ncolour = \"red\""),
            "unknown field `colour`",
        ),
        (
            "wrong type",
            good.replace("steps = 4", "steps = \"four\""),
            "fixed.steps",
        ),
        (
            "empty axis",
            good.replace("lrs = [1e-3]", "lrs = []"),
            "grid.lrs",
        ),
        (
            "unknown architecture",
            good.replace("\"lstm_flat\"", "\"lstm_flatt\""),
            "unknown architecture `lstm_flatt`",
        ),
        (
            "reserved key",
            good.replace("steps = 4", "steps = 4\nseed = 3"),
            "fixed.seed",
        ),
    ];
    for (what, text, needle) in cases {
        let p = env.write("bad.toml", &text);
        let out = env.sweep(&p, 1);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{what}: accepted");
        assert!(err.contains("bad.toml:"), "{what}: no file:line in {err}");
        assert!(err.contains(needle), "{what}: {err}");
    }
    assert_eq!(
        std::fs::read(env.db()).unwrap(),
        before,
        "database bytes unchanged"
    );
    assert_eq!(env.export("jobs"), jobs_before);
}

/// Adaptive seeds end to end over real workers: two architectures start with 2 seeds each;
/// after each round the comparisons are tested again, and seeds are added (one a round) to
/// the groups of undecided ones, never past 4. What the runs score is this machine's, so the
/// test checks what holds whatever they score: the seeds each group ran, that the jobs
/// registered are exactly those slots, that a group below the maximum had every comparison
/// decided, that the report and `status` say so, and that running the grid again replays the
/// same rounds and runs nothing.
#[test]
fn adaptive_seeds_run_rounds_until_decided_or_at_max_and_a_rerun_replays_them() {
    let env = Env::new("adaptive-seeds");
    // Half the pairs positive, so that runs learn something in 60 steps and the tests have
    // numbers to work on.
    let text = grid("adaptive", &["lstm_flat", "transformer_ut"], 2, 60)
        .replace("seeds = 2\n", "")
        .replace("[fixed]\n", "[fixed]\npositive_ratio = 0.5\n")
        + "\n[seeds]\nadaptive = { min = 2, max = 4, step = 1, comparisons = \"all\" }\n";
    let g = env.write("adaptive.toml", &text);
    let out = env.sweep(&g, 2);
    ok(&out);
    let err = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(
        err.contains("adaptive seeds: 2 to 4 per configuration, 1 more per round while a comparison is undecided (all comparisons; Pocock-type α-spending, Holm across comparisons, α = 0.05)"),
        "{err}"
    );
    assert!(
        err.contains("seeds round 1: lstm_flat 2, transformer_ut 2"),
        "{err}"
    );
    let jobs = env.export("jobs");
    let md = std::fs::read_to_string(env.dir.join("reports/adaptive/report.md")).unwrap();
    assert!(md.contains("Adaptive seeds"), "{md}");
    let mut most = 0;
    for arch in ["lstm_flat", "transformer_ut"] {
        let mut slots: Vec<i64> = jobs
            .iter()
            .filter(|j| j["arch"] == arch)
            .map(|j| j["seed_slot"].as_i64().unwrap())
            .collect();
        slots.sort();
        let n = slots.len();
        assert!((2..=4).contains(&n), "{arch}: {n} seeds: {jobs:?}");
        assert_eq!(slots, (0..n as i64).collect::<Vec<_>>(), "{arch}");
        most = most.max(n);
        let row = md
            .lines()
            .find(|l| l.starts_with(&format!("| {arch} | {n} |")))
            .unwrap_or_else(|| panic!("no seeds row for {arch} with {n} seeds in\n{md}"));
        if n == 4 {
            assert!(row.contains("the maximum"), "{row}");
        } else {
            assert!(row.contains("every comparison decided"), "{row}");
        }
    }
    // A round after the first ran only if some group needed more seeds.
    assert_eq!(err.contains("seeds round 2"), most > 2, "{err}");
    assert!(!err.contains("seeds round 4"), "{err}");
    let status = ok(&env.cmd(&["status"]).output().unwrap());
    assert!(status.contains("adaptive seeds after round"), "{status}");
    // Again: the rounds replay from the store, nothing runs, the same jobs stand.
    let again = env.sweep(&g, 2);
    ok(&again);
    let err = String::from_utf8_lossy(&again.stderr);
    assert!(!err.contains("seeds round"), "{err}");
    assert!(!err.contains("jobs finished"), "{err}");
    let ids = |js: &[Value]| {
        let mut v: Vec<String> = js.iter().map(|j| j["job_id"].to_string()).collect();
        v.sort();
        v
    };
    assert_eq!(ids(&env.export("jobs")), ids(&jobs));
    // A futility rule no undecided comparison can pass at the first look: conditional power
    // 0.999 at 2 of 4 seeds a side (fraction ½) asks for z/√½ ≥ 1.96 + 3.09·√½, i.e.
    // p ≤ 0.0034, under which the look's own boundary has decided it already (Pocock's
    // 0.05 · ln(1 + (e − 1)/2) / m = 0.031 / m for m ≤ 9 comparisons; these grids have 4).
    // So every group stops at its first 2 seeds, decided or futile, and the report and
    // `status` say which. Only a comparison with no test at all
    // (both sides' F1s equal, as when every run answers always true) stays open.
    let futile = text
        .replace("name = \"adaptive\"", "name = \"futile\"")
        .replace(
            "comparisons = \"all\" }",
            "comparisons = \"all\", futility = 0.999 }",
        );
    let out = env.sweep(&env.write("futile.toml", &futile), 2);
    ok(&out);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("a comparison whose conditional power at the maximum falls below 0.999 is dropped as futile"),
        "{err}"
    );
    let md = std::fs::read_to_string(env.dir.join("reports/futile/report.md")).unwrap();
    if md.contains("not testable (") {
        eprintln!(
            "a comparison had no test (equal F1s): the futility run's 2-seed checks are skipped"
        );
    } else {
        assert!(!err.contains("seeds round 2"), "{err}");
        for arch in ["lstm_flat", "transformer_ut"] {
            let row = md
                .lines()
                .find(|l| l.starts_with(&format!("| {arch} | 2 | 2 |")))
                .unwrap_or_else(|| panic!("no 2-seed row for {arch} in\n{md}"));
            assert!(
                row.contains("every comparison decided (round 1)")
                    || row.contains(" futile (round 1)")
                    || row.contains(" decided (round 1)"),
                "{row}"
            );
        }
    }
    // Whichever it was for each comparison, the report says it, and `status` counts the same.
    let futile_rows = md.matches("futile at look ").count();
    let decided_rows = md.matches("decided at look ").count();
    assert!(futile_rows + decided_rows > 0, "{md}");
    assert!(md.contains("dropped as futile."), "{md}");
    let status = ok(&env.cmd(&["status", "--sweep", "futile"]).output().unwrap());
    assert!(
        status.contains(&format!("{decided_rows} of "))
            && status.contains(&format!(
                "comparisons decided at α = 0.05, {futile_rows} dropped as futile (conditional power under 0.999)"
            )),
        "{status}\n{md}"
    );

    // One architecture alone is in none of the paper's comparisons: its first seeds only,
    // and the sweep says why.
    let lone = text
        .replace("name = \"adaptive\"", "name = \"lone\"")
        .replace("\"lstm_flat\", \"transformer_ut\"", "\"lstm_flat\"")
        .replace("comparisons = \"all\"", "comparisons = \"paper\"");
    let out = env.sweep(&env.write("lone.toml", &lone), 2);
    ok(&out);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("warning: no paper comparison applies to these configurations and test sets, so each ran its first 2 seeds only"),
        "{err}"
    );
    let md = std::fs::read_to_string(env.dir.join("reports/lone/report.md")).unwrap();
    assert!(
        md.contains("| lstm_flat | 2 | 2 | in no comparison |"),
        "{md}"
    );
}

#[test]
fn the_paper_grids_expand_to_the_papers_job_counts() {
    let root = groundlab_tests::repo_root();
    for (file, n) in [
        ("experiments/paper/hparam_search.toml", 432),
        ("experiments/paper/retrain_random.toml", 80),
        ("experiments/paper/retrain_systematic.toml", 80),
        ("experiments/paper/retrain_random_adaptive.toml", 160),
        ("experiments/paper/retrain_systematic_adaptive.toml", 160),
    ] {
        let out = Command::new(bin("coordinator"))
            // Without timing probes: the paper's shapes take minutes each to time here.
            .args([
                "sweep",
                &root.join(file).display().to_string(),
                "--dry-run",
                "--no-probe",
            ])
            .current_dir(std::env::temp_dir())
            .output()
            .unwrap();
        let text = ok(&out);
        assert!(text.contains(&format!("total: {n} jobs")), "{file}: {text}");
        let listed = text
            .lines()
            .filter(|l| l.trim_start().starts_with(char::is_numeric))
            .count();
        assert_eq!(listed, n, "{file}");
        if file.ends_with("_adaptive.toml") {
            assert!(
                text.contains("adaptive seeds: 3 to 20 per configuration")
                    && text.contains("the first round runs 24 of these jobs"),
                "{file}: {text}"
            );
        }
    }
    let out = Command::new(bin("coordinator"))
        .args([
            "sweep",
            &root
                .join("experiments/paper/pipeline.toml")
                .display()
                .to_string(),
            "--dry-run",
            "--no-probe",
        ])
        .current_dir(std::env::temp_dir())
        .output()
        .unwrap();
    let text = ok(&out);
    for line in [
        "stage search (hparam_search.toml): 432 jobs",
        "stage retrain_random (retrain_random.toml): 80 jobs; configuration per architecture selected from stage search",
        "stage retrain_systematic (retrain_systematic.toml): 80 jobs; configuration per architecture selected from stage search",
        "total: 592 jobs in 3 stages",
    ] {
        assert!(text.contains(line), "pipeline dry run lacks `{line}`:\n{text}");
    }
}

#[test]
fn a_broken_worker_binary_stops_the_sweep_with_a_clear_error() {
    let env = Env::new("broken-worker");
    let g = env.write("g.toml", &grid("bw", &["lstm_flat"], 1, 4));
    let out = env
        .cmd(&[
            "sweep",
            &g.display().to_string(),
            "--workers",
            "1",
            "--worker-bin",
            "/bin/false",
        ])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("failed before the handshake") && err.contains("/bin/false"),
        "{err}"
    );
    let jobs = env.export("jobs");
    assert_eq!(
        jobs[0]["status"], "pending",
        "nothing is lost: the job waits for the next run"
    );
}

#[test]
fn a_silent_worker_loses_its_lease_and_a_slow_job_times_out() {
    // A worker stopped with SIGSTOP is alive but silent: after the lease it is killed and
    // replaced, and its job resumes on the new worker.
    let env = Env::new("lease");
    let g = env.write("g.toml", &grid("lease", &["lstm_flat"], 1, 400));
    let mut coord = env.spawn_sweep(&g, 1, &["--lease", "2"], "sweep.log");
    let runs = env.dir.join("runs");
    wait_for("a checkpoint", Duration::from_secs(120), || {
        has_checkpoint(&runs)
    });
    let workers = children(coord.id());
    assert_eq!(workers.len(), 1);
    let stopped = Command::new("kill")
        .args(["-STOP", &workers[0].to_string()])
        .status()
        .unwrap();
    assert!(stopped.success());
    assert!(coord.wait().unwrap().success());
    let log = std::fs::read_to_string(env.dir.join("sweep.log")).unwrap();
    assert!(log.contains("no heartbeat for 2 s (lease)"), "{log}");
    let jobs = env.export("jobs");
    assert_eq!(jobs[0]["attempts"], 2, "{}", jobs[0]);
    assert_eq!(jobs[0]["steps_done"], 400);

    // A job over its time limit is cancelled and recorded as an error with the reason.
    let env = Env::new("timeout");
    let g = env.write("g.toml", &grid("timeout", &["lstm_flat"], 1, 100_000));
    let out = env
        .cmd(&[
            "sweep",
            &g.display().to_string(),
            "--workers",
            "1",
            "--job-timeout",
            "3",
            "--data-cache",
            &shared_data_cache().display().to_string(),
        ])
        .output()
        .unwrap();
    // The sweep ran to its end, but a job has no result: exit 3.
    assert_eq!(
        out.status.code(),
        Some(3),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let jobs = env.export("jobs");
    assert_eq!(jobs[0]["status"], "error");
    assert_eq!(jobs[0]["reason"], "timed out after 3 s");
    let status = ok(&env.cmd(&["status"]).output().unwrap());
    assert!(status.contains("timed out after 3 s"), "{status}");
}

#[test]
fn a_pipeline_selects_the_best_search_configuration_and_retrains_it() {
    let env = Env::new("pipeline");
    let search = grid("s", &["lstm_flat", "transformer_ut"], 2, 20).replace(
        "conditions = [{ hidden = 8, layers = 1, heads = 2 }]",
        "conditions = [{ hidden = 8, layers = 1, heads = 2 }, { hidden = 12, layers = 1, heads = 2 }]",
    );
    env.write("search.toml", &search);
    env.write(
        "retrain.toml",
        &grid("r", &["lstm_flat", "transformer_ut"], 3, 20),
    );
    let p = env.write(
        "pipe.toml",
        "name = \"pipe\"\n[[stage]]\nname = \"search\"\ngrid = \"search.toml\"\n\n[[stage]]\nname = \"retrain\"\ngrid = \"retrain.toml\"\nselect_from = \"search\"\n",
    );
    let dry = ok(&env
        .cmd(&["sweep", &p.display().to_string(), "--dry-run"])
        .output()
        .unwrap());
    assert!(
        dry.contains("stage search (search.toml): 8 jobs")
            && dry.contains("stage retrain (retrain.toml): 6 jobs"),
        "{dry}"
    );
    let out = env.sweep(&p, 2);
    ok(&out);
    let log = String::from_utf8_lossy(&out.stderr);
    assert!(
        log.contains("configurations selected from pipe.search"),
        "{log}"
    );

    // The expected choice, from the search's results: the best mean over the four
    // categories of the per-category means over seeds, per (arch, hidden) (the rule's
    // score; `results` itself never averages over categories).
    let res = ok(&env
        .cmd(&[
            "results",
            "--sweep",
            "pipe.search",
            "--test-set",
            "random",
            "--group-by",
            "arch,hidden,category",
            "--format",
            "json",
        ])
        .output()
        .unwrap());
    let groups: Vec<Value> = serde_json::from_str(&res).unwrap();
    // Keyed by the numeric width: ties go to the first in grid order (the smaller here).
    let mut per: BTreeMap<(String, i64), Vec<f64>> = BTreeMap::new();
    for g in &groups {
        let arch = g["keys"]["arch"].as_str().unwrap().to_string();
        let hidden: i64 = g["keys"]["hidden"].as_str().unwrap().parse().unwrap();
        per.entry((arch, hidden))
            .or_default()
            .push(g["mean"].as_f64().unwrap());
    }
    let mut best: BTreeMap<String, (f64, String)> = BTreeMap::new();
    for ((arch, hidden), means) in per {
        assert_eq!(means.len(), 4, "four categories");
        let mean = means.iter().sum::<f64>() / 4.0;
        if best.get(&arch).is_none_or(|b| mean > b.0 + 1e-12) {
            best.insert(arch, (mean, hidden.to_string()));
        }
    }
    let jobs = ok(&env
        .cmd(&[
            "export",
            "--sweep",
            "pipe.retrain",
            "--what",
            "jobs",
            "--format",
            "json",
        ])
        .output()
        .unwrap());
    let jobs: Vec<Value> = serde_json::from_str(&jobs).unwrap();
    assert_eq!(jobs.len(), 6);
    for j in &jobs {
        let arch = j["arch"].as_str().unwrap();
        assert_eq!(
            j["hidden"].to_string(),
            best[arch].1,
            "{arch}: retrained the search's best"
        );
    }
    let out = env
        .cmd(&["report", "--sweep", "pipe.retrain", "--out", "rep"])
        .output()
        .unwrap();
    ok(&out);
    let md = std::fs::read_to_string(env.dir.join("rep/report.md")).unwrap();
    assert!(
        md.contains("Selected configurations")
            && md.contains("chosen from pipe.search by the rule"),
        "{md}"
    );
    // Again: a resume, nothing runs.
    let again = env.sweep(&p, 2);
    ok(&again);
    assert_eq!(
        String::from_utf8_lossy(&again.stderr)
            .matches(" 0 to run")
            .count(),
        2
    );
}

/// Two sweeps in one database: every query reads one — the most recent unless named — and
/// says which in its first line; `--sweep all` pools them and says so. `results` never
/// averages over test sets or categories it was not asked to.
#[test]
fn two_sweeps_are_never_pooled_unless_asked() {
    let env = Env::new("two-sweeps");
    // Other steps: other jobs (a job's id is its spec and seed slot, not its sweep).
    let one = env.write(
        "one.toml",
        &grid("one", &["lstm_flat", "transformer_ut"], 2, 24),
    );
    ok(&env.sweep(&one, 2));
    let two = env.write(
        "two.toml",
        &grid("two", &["lstm_flat", "transformer_ut"], 3, 20),
    );
    ok(&env.sweep(&two, 2));
    let run = |args: &[&str]| {
        let out = env.cmd(args).output().unwrap();
        (
            out.status.code(),
            String::from_utf8_lossy(&out.stdout).to_string(),
            String::from_utf8_lossy(&out.stderr).to_string(),
        )
    };
    let n_of = |csv: &str| -> Vec<String> {
        csv.lines()
            .skip(1)
            .map(|l| l.rsplit(',').next().unwrap().to_string())
            .collect()
    };
    // The default: the most recent sweep, named.
    let (_, table, _) = run(&["results"]);
    assert!(
        table.starts_with("sweep two (the most recent of 2: --sweep NAME for another of two, one, --sweep all to pool them)"),
        "{table}"
    );
    let (_, csv, err) = run(&["results", "--format", "csv"]);
    assert!(err.contains("sweep two (the most recent"), "{err}");
    assert!(
        n_of(&csv).iter().all(|n| n == "3"),
        "3 seeds of sweep two only:\n{csv}"
    );
    let (_, csv, _) = run(&["results", "--format", "csv", "--sweep", "one"]);
    assert!(n_of(&csv).iter().all(|n| n == "2"), "{csv}");
    // Pooling, when asked: jobs of the same configuration from both sweeps.
    let (_, table, _) = run(&["results", "--sweep", "all"]);
    assert!(
        table.starts_with("all 2 sweeps, pooled (--sweep all): two, one"),
        "{table}"
    );
    let (_, csv, _) = run(&["results", "--format", "csv", "--sweep", "all"]);
    assert!(n_of(&csv).iter().all(|n| n == "5"), "{csv}");
    // compare reads one sweep too.
    let (code, text, err) = run(&[
        "compare",
        "arch=lstm_flat",
        "arch=transformer_ut",
        "--category",
        "basic",
    ]);
    assert_eq!(code, Some(0), "{err}");
    assert!(text.starts_with("sweep two (the most recent"), "{text}");
    assert!(
        text.contains("(n = 3)") && !text.contains("(n = 5)"),
        "{text}"
    );
    // status and export.
    let (_, st, _) = run(&["status"]);
    assert!(
        st.contains("sweep two: 6 jobs") && !st.contains("sweep one:"),
        "{st}"
    );
    let (_, st, _) = run(&["status", "--sweep", "all"]);
    assert!(
        st.contains("sweep two: 6 jobs") && st.contains("sweep one: 4 jobs"),
        "{st}"
    );
    let (_, jobs, _) = run(&["export"]);
    assert_eq!(jobs.lines().count(), 1 + 6, "{jobs}");
    // No averaging over categories or test sets that are not group keys.
    let (code, _, err) = run(&["results", "--group-by", "arch"]);
    assert_eq!(code, Some(1));
    assert!(
        err.contains("these results span categories (basic, spatial, spatio-temporal, temporal); add `category` to --group-by"),
        "{err}"
    );
    let (code, _, err) = run(&["results", "--sweep", "three"]);
    assert_eq!(code, Some(1));
    assert!(
        err.contains("--sweep three: no such sweep (the database has: two, one)"),
        "{err}"
    );
    // A sweep of the same jobs under another name runs nothing, and pooled, its jobs count
    // once.
    let again = env.write(
        "again.toml",
        &grid("again", &["lstm_flat", "transformer_ut"], 3, 20),
    );
    let out = env.sweep(&again, 2);
    assert!(String::from_utf8_lossy(&out.stderr).contains("0 new, 6 with results, 0 to run"));
    let (_, csv, _) = run(&["results", "--format", "csv", "--sweep", "all"]);
    assert!(
        n_of(&csv).iter().all(|n| n == "5"),
        "no job counted twice:\n{csv}"
    );
    // A reader that goes away is a normal end, in both binaries.
    for (bin_name, args) in [
        ("coordinator", "export --what descriptions --sweep all"),
        ("worker", "descriptions"),
    ] {
        let out = std::process::Command::new("bash")
            .arg("-c")
            .arg(format!(
                "\"$0\" {args} | head -1 >/dev/null; exit ${{PIPESTATUS[0]}}"
            ))
            .arg(bin(bin_name))
            .env("GROUNDLAB_DB", env.db())
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            out.status.success() && !err.contains("panicked") && !err.contains("Broken pipe"),
            "{bin_name} {args} | head: {:?}\n{err}",
            out.status
        );
    }
}

/// Settings over the grid's are what runs, and the sweep records them with its grid text.
#[test]
fn settings_over_the_grid_run_and_are_recorded() {
    let env = Env::new("sets");
    let g = env.write(
        "g.toml",
        &grid("sets", &["lstm_flat", "transformer_ut"], 3, 40),
    );
    let mut args = env.sweep_args(&g, 2);
    args.extend(["fixed.steps=10".into(), "grid.seeds=1".into()]);
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    let out = env.cmd(&args).output().unwrap();
    ok(&out);
    let jobs = env.export("jobs");
    assert_eq!(jobs.len(), 2, "one seed of each arch");
    assert!(jobs.iter().all(|j| j["steps_done"] == 10), "{jobs:?}");
    let sweeps = env.export("sweeps");
    let text = sweeps[0]["grid_text"].as_str().unwrap();
    assert!(
        text.contains("steps = 10")
            && text.contains("# run with overrides: fixed.steps=10 grid.seeds=1"),
        "{text}"
    );
}

/// The pruning tests' grid: three LSTM-flat configurations (lr 1e-2, 1e-3, 1e-5) of `seeds`
/// seeds, 60 steps, checkpoints at 50 (and at a rung).
fn three_lrs(name: &str, seeds: u32) -> String {
    grid(name, &["lstm_flat"], seeds, 60)
        .replace("lrs = [1e-3]", "lrs = [1e-2, 1e-3, 1e-5]")
        .replace("checkpoint_every = 20", "checkpoint_every = 50")
}

/// `[prune] evidence` end to end over real workers: whatever the seeds score at the rung,
/// every configuration stopped there tests worse than the lowest promoted one at the level,
/// every other one trains to the end, and `status` and the report say the rule.
#[test]
fn a_sweep_that_prunes_on_evidence_stops_only_what_its_seeds_show_worse() {
    let env = Env::new("evidence-sweep");
    let base = three_lrs("evidence", 3);
    let g = env.write(
        "evidence.toml",
        &format!("{base}\n[prune]\nmethod = \"asha\"\nrungs = [20]\nkeep = 0.33\nmetric = \"loss\"\ntest_size = 5\nevidence = 0.05\n"),
    );
    let dry = env.sweep_args(&g, 2);
    let mut dry: Vec<&str> = dry.iter().map(String::as_str).collect();
    dry.push("--dry-run");
    let listing = ok(&env.cmd(&dry).output().unwrap());
    assert!(
        listing.contains("as the rule is expected to promote: at least ")
            && listing.contains("(with evidence, ties go on too)"),
        "{listing}"
    );
    ok(&env.sweep(&g, 2));
    let jobs = env.export("jobs");
    let decisions = env.export("decisions");
    assert_eq!((jobs.len(), decisions.len()), (9, 3), "{decisions:?}");
    // Whatever the scores, the two configurations outside the top (⌊3/3⌋ = 1) were each
    // tested against the top one on the real path: their bar is stored.
    let top = decisions.iter().find(|d| d["rank"] == 1).unwrap();
    let outside: Vec<&Value> = decisions.iter().filter(|d| d["rank"] != 1).collect();
    assert_eq!(outside.len(), 2, "{decisions:?}");
    assert!(
        outside.iter().all(|d| d["bar"] == top["config"]),
        "{decisions:?}"
    );
    for d in &decisions {
        let ids: Vec<String> = serde_json::from_str(d["jobs"].as_str().unwrap()).unwrap();
        let status: Vec<&str> = ids
            .iter()
            .map(|id| {
                jobs.iter().find(|j| j["job_id"] == id.as_str()).unwrap()["status"]
                    .as_str()
                    .unwrap()
            })
            .collect();
        // Evidence: worse than the bar, and the bar has learned something.
        let shown = |key: &str| d[key].as_f64().is_some_and(|p| p < 0.05);
        assert_eq!(d["evidence"], 0.05, "{d}");
        if d["decision"] == "pruned" {
            assert!(
                shown("p_worse") && shown("bar_p_learned"),
                "stopped without evidence: {d}"
            );
            assert!(status.iter().all(|s| *s == "pruned"), "{status:?}");
        } else {
            assert!(
                d["rank"] == 1 || !(shown("p_worse") && shown("bar_p_learned")),
                "promoted though shown worse: {d}"
            );
            assert!(
                status
                    .iter()
                    .all(|s| ["completed", "collapsed"].contains(s)),
                "{status:?}"
            );
        }
    }
    let status = ok(&env.cmd(&["status"]).output().unwrap());
    assert!(
        status.contains("pruning (asha, metric loss, stopping only on evidence at α = 0.05)"),
        "{status}"
    );
    let md = std::fs::read_to_string(env.dir.join("reports/evidence/report.md")).unwrap();
    assert!(
        md.contains(
            "With evidence = 0.05, a configuration outside the rule's top stopped only where"
        ),
        "{md}"
    );
}

/// ASHA end to end over real workers: three configurations of two seeds stop at the rung,
/// the best (by the mean of its seeds' rung F1) is promoted and trains on from its rung
/// checkpoint; the others end `pruned` with their rung and metric, shown by `status` and
/// exported with the decisions. A run of the grid without `[prune]` trains them on.
#[test]
fn a_pruned_sweep_stops_configurations_at_their_rung_and_trains_the_best_to_the_end() {
    let env = Env::new("pruned-sweep");
    let base = three_lrs("pruned", 2);
    let pruned =
        format!("{base}\n[prune]\nmethod = \"asha\"\nrungs = [20]\nkeep = 0.33\ntest_size = 5\n");
    let g = env.write("pruned.toml", &pruned);
    // The dry run probes the one model shape on this machine, keeps the probe, and
    // estimates with and without the pruning; a second uses the kept probe.
    let mut dry = env.sweep_args(&g, 2);
    dry.push("--dry-run".into());
    let dry: Vec<&str> = dry.iter().map(String::as_str).collect();
    let out = env.cmd(&dry).output().unwrap();
    let listing = ok(&out);
    assert!(
        String::from_utf8_lossy(&out.stderr)
            .contains("timing probe 1 of 1 on this machine: lstm_flat h8 L1 k2 B16"),
        "{out:?}"
    );
    assert!(
        listing.contains("estimated compute: ")
            && listing.contains("core-hours for 6 jobs, 360 steps"),
        "{listing}"
    );
    assert!(
        listing.contains("with its pruning, as the rule is expected to promote: ")
            && listing.contains("200 steps (56 % of the steps)"),
        "{listing}"
    );
    let out = env.cmd(&dry).output().unwrap();
    assert!(
        !String::from_utf8_lossy(&out.stderr).contains("timing probe"),
        "{out:?}"
    );
    assert!(ok(&out).contains("estimated compute: "));
    let out = env.sweep(&g, 2);
    let table = ok(&out);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("stopped at the rung at step 20"), "{err}");
    assert!(err.contains("promoted lstm_flat h8 L1 k2 lr"), "{err}");
    let jobs = env.export("jobs");
    assert_eq!(jobs.len(), 6);
    let by_lr = |status: &str| -> Vec<f64> {
        let mut v: Vec<f64> = jobs
            .iter()
            .filter(|j| j["status"] == status)
            .map(|j| j["lr"].as_f64().unwrap())
            .collect();
        v.sort_by(f64::total_cmp);
        v
    };
    let done: Vec<&Value> = jobs
        .iter()
        .filter(|j| ["completed", "collapsed"].contains(&j["status"].as_str().unwrap()))
        .collect();
    // One configuration (both its seeds) went on: the top third of three.
    assert_eq!(done.len(), 2, "{jobs:?}");
    assert_eq!(done[0]["lr"], done[1]["lr"]);
    for j in &done {
        // Stopped at the rung (attempt 1), promoted, resumed to the end (attempt 2).
        assert_eq!(
            (j["attempts"].as_i64(), j["steps_done"].as_i64()),
            (Some(2), Some(60)),
            "{j}"
        );
        assert_eq!(j["rung"], 20);
    }
    let pruned_lrs = by_lr("pruned");
    assert_eq!(pruned_lrs.len(), 4, "{jobs:?}");
    for j in jobs.iter().filter(|j| j["status"] == "pruned") {
        assert_eq!(
            (
                j["attempts"].as_i64(),
                j["steps_done"].as_i64(),
                j["rung"].as_i64()
            ),
            (Some(1), Some(20), Some(20)),
            "{j}"
        );
        assert!(j["rung_metric"].as_f64().is_some(), "{j}");
    }
    // Every job reported at the rung; the decisions rank the configurations by the mean
    // of their seeds' metrics, and the promoted one ranks first.
    let rungs = env.export("rungs");
    assert_eq!(rungs.len(), 6);
    let decisions = env.export("decisions");
    assert_eq!(decisions.len(), 3, "{decisions:?}");
    for d in &decisions {
        let ids: Vec<String> = serde_json::from_str(d["jobs"].as_str().unwrap()).unwrap();
        assert_eq!(ids.len(), 2);
        let mean = ids
            .iter()
            .map(|id| {
                rungs.iter().find(|r| r["job_id"] == id.as_str()).unwrap()["mean_f1"]
                    .as_f64()
                    .unwrap()
            })
            .sum::<f64>()
            / 2.0;
        assert!((d["score"].as_f64().unwrap() - mean).abs() < 1e-12, "{d}");
        assert_eq!(
            (d["cohort"].as_i64(), d["quota"].as_i64()),
            (Some(3), Some(1))
        );
        let promoted = d["decision"] == "promoted";
        assert_eq!(promoted, d["rank"] == 1, "{d}");
        assert_eq!(
            promoted,
            ids.iter()
                .any(|id| done.iter().any(|j| j["job_id"] == id.as_str())),
            "{d}"
        );
        // A stopped configuration was tested against the promoted one (the rank decided:
        // no evidence level), a promoted one against nothing.
        let top = decisions.iter().find(|x| x["rank"] == 1).unwrap();
        assert_eq!(promoted, d["bar"].is_null(), "{d}");
        if !promoted {
            assert_eq!(d["bar"], top["config"], "{d}");
        }
        assert!(d["evidence"].is_null(), "{d}");
    }
    // Only completed configurations are results; the report says what was decided, and
    // which of its stops the seeds bore out.
    assert!(table.contains("lstm_flat"), "{table}");
    let md = std::fs::read_to_string(env.dir.join("reports/pruned/report.md")).unwrap();
    assert!(md.contains("Pruning"), "{md}");
    let weak = decisions
        .iter()
        .filter(|d| d["decision"] == "pruned")
        .filter(|d| {
            d["p_worse"].as_f64().is_none_or(|p| p >= 0.05)
                || d["bar_p_learned"].as_f64().is_none_or(|p| p >= 0.05)
        })
        .count();
    let said = if weak == 0 {
        "Each of the 2 stops is borne out by the seeds".to_string()
    } else {
        format!("**{weak} of the 2 stop(s) rest on rank alone**")
    };
    assert!(md.contains(&said), "want `{said}` in {md}");
    assert!(
        md.contains("Of 3 configurations compared, 2 stopped at a rung and 1 went on")
            && md.contains("The jobs trained 200 of the 360 steps their specs ask for (56 %)"),
        "{md}"
    );
    let status = ok(&env.cmd(&["status"]).output().unwrap());
    assert!(status.contains("4 pruned"), "{status}");
    assert!(
        status.contains("pruning (asha, metric mean_category_f1)"),
        "{status}"
    );
    assert!(
        status.contains("rung at step 20: 1 of 3 configurations decided there promoted"),
        "{status}"
    );
    assert!(
        status.contains("stopped at step 20: lstm_flat h8 L1 k2 lr"),
        "{status}"
    );
    assert_eq!(
        status.matches("one-sided Welch p = ").count()
            + status.matches("not testable against").count(),
        2,
        "each stop with its test: {status}"
    );
    // Run again: nothing to do, and it says why.
    let again = env.sweep(&g, 2);
    ok(&again);
    let err = String::from_utf8_lossy(&again.stderr);
    assert!(err.contains("0 to run, 4 stopped at a rung"), "{err}");
    // The grid without [prune]: the stopped jobs resume from their rung checkpoints.
    let g2 = env.write("unpruned.toml", &base);
    let out = env.sweep(&g2, 2);
    ok(&out);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("resuming from step 20"), "{err}");
    let jobs = env.export("jobs");
    assert!(
        jobs.iter()
            .all(|j| j["steps_done"] == 60 && j["status"] != "pruned"),
        "{jobs:?}"
    );
}
