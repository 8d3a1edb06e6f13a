//! What the coordinator benchmarks share: a sweep of one-step jobs with full results, run by
//! the release binaries in a scratch directory whose dataset cache is warmed first.

use std::path::PathBuf;
use std::process::Command;
use std::time::Instant;

pub struct Bench {
    pub coordinator: PathBuf,
    pub worker: PathBuf,
    pub dir: PathBuf,
}

/// `name`'s env var as a number, or `default`.
pub fn env_or(name: &str, default: usize) -> usize {
    std::env::var(name)
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(default)
}

impl Bench {
    pub fn new(tag: &str) -> Bench {
        let coordinator = PathBuf::from(env!("CARGO_BIN_EXE_coordinator"));
        let worker = coordinator.with_file_name("worker");
        assert!(
            worker.exists(),
            "{} missing: build the workspace in the same profile first",
            worker.display()
        );
        let dir = std::env::temp_dir().join(format!("groundlab-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        Bench {
            coordinator,
            worker,
            dir,
        }
    }

    /// Writes a grid of `jobs` one-step LSTM-flat 8/1 jobs whose results are full ones (the
    /// random split's 399 held-out descriptions, 4 category F1s, the curve);
    /// `test_size` traces per description and label (4 in the overhead benchmark).
    pub fn one_step_grid(&self, name: &str, jobs: usize, test_size: usize) -> PathBuf {
        let p = self.dir.join(format!("{name}.toml"));
        std::fs::write(
            &p,
            format!(
                r#"name = "{name}"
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
test_size = {test_size}
obs_test = false
hard_negatives = false
"#
            ),
        )
        .unwrap();
        p
    }

    /// Runs `coordinator sweep GRID ARGS…`; (wall seconds, stderr). Panics on failure.
    pub fn sweep(&self, grid: &std::path::Path, args: &[&str]) -> (f64, String) {
        let t0 = Instant::now();
        let out = Command::new(&self.coordinator)
            .current_dir(&self.dir)
            .arg("sweep")
            .arg(grid)
            .args(args)
            .env("GROUNDLAB_WORKER", &self.worker)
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
    }

    /// Generates the grid's dataset once, so that generation is not part of a measurement.
    pub fn warm(&self) {
        // A grid of its own (slot 0 of a measured grid would be the same job).
        let g = self.one_step_grid("warm", 1, 3);
        self.sweep(&g, &["--workers", "1"]);
    }
}

impl Drop for Bench {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}
