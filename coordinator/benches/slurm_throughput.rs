//! Trials per second through a real Slurm cluster: a sweep of one-step jobs (full results)
//! with `--backend slurm`, several trials packed into each array task, from the first
//! `sbatch` to the last result in SQLite. Prints one JSON line. Needs a cluster that answers
//! `sinfo` (`scripts/local-slurm.sh start`); says so and exits otherwise.
//!
//! `cargo build --release --workspace && cargo bench -p groundlab-coordinator --bench
//! slurm_throughput` (`SLURM_TRIALS`, default 400; `SLURM_PER_TASK`, default 50;
//! `SLURM_TEST_SIZE`, the evaluation's traces per description and label, default 4;
//! `SLURM_REPEATS`, default 3).

mod common;

fn main() {
    let up = std::process::Command::new("sinfo")
        .arg("--noheader")
        .output()
        .is_ok_and(|o| o.status.success());
    if !up {
        eprintln!("SKIPPED slurm_throughput: no Slurm cluster answers `sinfo` (scripts/local-slurm.sh start)");
        return;
    }
    let trials = common::env_or("SLURM_TRIALS", 400);
    let per_task = common::env_or("SLURM_PER_TASK", 50);
    let test_size = common::env_or("SLURM_TEST_SIZE", 4);
    let repeats = common::env_or("SLURM_REPEATS", 3).max(1);
    let b = common::Bench::new("slurm-throughput");
    b.warm();
    let grid = b.one_step_grid("throughput", trials, test_size);
    // Each repeat: the same trials into a fresh database and runs directory (this machine
    // is noisy; the best and the median of a few runs say more than one).
    let mut rates = Vec::new();
    let mut ingest = Vec::new();
    for k in 0..repeats {
        let (wall, stderr) = b.sweep(
            &grid,
            &[
                "--backend",
                "slurm",
                "--per-task",
                &per_task.to_string(),
                "--poll",
                "0.2",
                "--db",
                &format!("r{k}.db"),
                "--runs-dir",
                &format!("runs{k}"),
            ],
        );
        let line = stderr
            .lines()
            .find(|l| l.contains("results ingested"))
            .expect("summary line");
        assert!(
            line.contains(&format!("{trials} results ingested")),
            "{line}"
        );
        let ms: f64 = line
            .rsplit("ingest ")
            .next()
            .and_then(|r| r.split(' ').next())
            .and_then(|n| n.parse().ok())
            .expect("ingest time");
        rates.push(trials as f64 / wall);
        ingest.push(ms);
    }
    rates.sort_by(f64::total_cmp);
    println!(
        "{{\"bench\":\"slurm_throughput\",\"trials\":{trials},\"per_task\":{per_task},\"test_size\":{test_size},\"tasks\":{},\"repeats\":{repeats},\"trials_per_s_median\":{:.1},\"trials_per_s_best\":{:.1},\"ingest_ms_per_trial\":{:.2}}}",
        trials.div_ceil(per_task),
        rates[rates.len() / 2],
        rates[rates.len() - 1],
        ingest.iter().sum::<f64>() / ingest.len() as f64
    );
}
