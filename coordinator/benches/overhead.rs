//! Coordinator overhead per job: a sweep of one-step jobs through real workers, and the
//! coordinator's own time per job to dispatch it (a transaction + an iceoryx2 send) and to
//! ingest its full result (decode + one transaction with every group, description and
//! curve row). Prints one JSON line.
//!
//! `cargo build --release --workspace && cargo bench -p groundlab-coordinator --bench overhead`
//! (`OVERHEAD_JOBS`, default 200; `OVERHEAD_WORKERS`, default 2; `OVERHEAD_NICE`, the
//! workers' `--worker-nice`, default 10).

mod common;

fn main() {
    let jobs = common::env_or("OVERHEAD_JOBS", 200);
    let workers = common::env_or("OVERHEAD_WORKERS", 2);
    let b = common::Bench::new("overhead");
    b.warm();
    let grid = b.one_step_grid("overhead", jobs, 4);
    let nice = common::env_or("OVERHEAD_NICE", 10);
    let (wall, stderr) = b.sweep(
        &grid,
        &[
            "--workers",
            &workers.to_string(),
            "--worker-nice",
            &nice.to_string(),
        ],
    );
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
        "{{\"bench\":\"coordinator_overhead\",\"jobs\":{jobs},\"workers\":{workers},\"worker_nice\":{nice},\"wall_s\":{wall:.2},\"jobs_per_s\":{:.1},\"dispatch_ms_per_job\":{dispatch},\"ingest_ms_per_job\":{ingest},\"overhead_ms_per_job\":{:.3},\"overhead_mean_ms\":{mean},\"overhead_median_ms\":{median},\"overhead_p90_ms\":{p90}}}",
        jobs as f64 / wall,
        dispatch + ingest
    );
}
