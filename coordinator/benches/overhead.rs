//! Coordinator overhead per job: a sweep of one-step jobs through real workers, and the
//! coordinator's own time per job to dispatch it (a transaction + an iceoryx2 send) and to
//! ingest its full result (decode + one transaction with every group, description and
//! curve row). Prints one JSON line.
//!
//! `cargo build --release --workspace && cargo bench -p groundlab-coordinator --bench overhead`
//! (`OVERHEAD_JOBS`, default 200; `OVERHEAD_WORKERS`, default 2).

use std::path::PathBuf;
use std::process::Command;
use std::time::Instant;

fn main() {
    let coordinator = PathBuf::from(env!("CARGO_BIN_EXE_coordinator"));
    let worker = coordinator.with_file_name("worker");
    assert!(
        worker.exists(),
        "{} missing: build the workspace in the same profile first",
        worker.display()
    );
    let jobs: usize = std::env::var("OVERHEAD_JOBS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(200);
    let workers: usize = std::env::var("OVERHEAD_WORKERS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(2);
    let dir = std::env::temp_dir().join(format!("groundlab-overhead-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let grid = dir.join("grid.toml");
    std::fs::write(
        &grid,
        format!(
            r#"name = "overhead"
[grid]
archs = ["lstm_flat"]
lrs = [1e-3]
seeds = {jobs}
conditions = [{{ hidden = 8, layers = 1 }}]
[fixed]
steps = 1
batch_size = 8
[fixed.data]
min_positives = 2
obs_test_traces = 400
[fixed.eval]
test_size = 4
obs_test = false
hard_negatives = false
"#
        ),
    )
    .unwrap();
    // Warm the dataset cache so that generation is not part of the measurement.
    let warm = dir.join("warm.toml");
    std::fs::write(
        &warm,
        std::fs::read_to_string(&grid)
            .unwrap()
            .replace("seeds = ", "seeds = 1 #")
            .replace("name = \"overhead\"", "name = \"warm\""),
    )
    .unwrap();
    let run = |g: &PathBuf| {
        let t0 = Instant::now();
        let out = Command::new(&coordinator)
            .current_dir(&dir)
            .args([
                "sweep",
                &g.display().to_string(),
                "--workers",
                &workers.to_string(),
            ])
            .env("GROUNDLAB_WORKER", &worker)
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        (
            t0.elapsed().as_secs_f64(),
            String::from_utf8_lossy(&out.stderr).to_string(),
        )
    };
    run(&warm);
    let (wall, stderr) = run(&grid);
    let line = stderr
        .lines()
        .find(|l| l.contains("ms dispatch"))
        .expect("summary line")
        .to_string();
    let num = |tag: &str| -> f64 {
        let i = line.find(tag).expect(tag);
        line[..i]
            .trim_end()
            .rsplit([' ', '('])
            .next()
            .unwrap()
            .parse()
            .unwrap()
    };
    let dispatch = num("ms dispatch");
    let ingest = num("ms ingest");
    let median = num("ms, p90");
    let mean = num("ms, median");
    let p90 = num("ms)");
    println!(
        "{{\"bench\":\"coordinator_overhead\",\"jobs\":{jobs},\"workers\":{workers},\"wall_s\":{wall:.2},\"jobs_per_s\":{:.1},\"dispatch_ms_per_job\":{dispatch},\"ingest_ms_per_job\":{ingest},\"overhead_ms_per_job\":{:.3},\"overhead_mean_ms\":{mean},\"overhead_median_ms\":{median},\"overhead_p90_ms\":{p90}}}",
        jobs as f64 / wall,
        dispatch + ingest
    );
    let _ = std::fs::remove_dir_all(&dir);
}
