//! A sweep's test harness: tiny grids, a scratch directory with its own database, and the
//! coordinator's commands run in it.

use crate::{bin, scratch, shared_data_cache, Scratch};
use serde_json::Value;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

/// A tiny grid: `archs` at h = 8, one layer, `seeds` slots, `steps` steps.
pub fn grid(name: &str, archs: &[&str], seeds: u32, steps: usize) -> String {
    let archs: Vec<String> = archs.iter().map(|a| format!("\"{a}\"")).collect();
    format!(
        r#"name = "{name}"
[grid]
archs = [{}]
lrs = [1e-3]
seeds = {seeds}
conditions = [{{ hidden = 8, layers = 1, heads = 2 }}]

[fixed]
steps = {steps}
batch_size = 16
eval_every = {steps}
checkpoint_every = 20
log_every = 20

[fixed.data]
min_positives = 2
obs_test_traces = 400
hard_negatives_per_description = 30

[fixed.eval]
test_size = 10
obs_test = false
hard_negatives = false
"#,
        archs.join(", ")
    )
}

pub struct Env {
    pub dir: Scratch,
}

impl Env {
    pub fn new(name: &str) -> Env {
        Env { dir: scratch(name) }
    }
    pub fn write(&self, file: &str, text: &str) -> PathBuf {
        let p = self.dir.join(file);
        std::fs::write(&p, text).unwrap();
        p
    }
    pub fn db(&self) -> PathBuf {
        self.dir.join("results.db")
    }
    pub fn cmd(&self, args: &[&str]) -> Command {
        let mut c = Command::new(bin("coordinator"));
        c.current_dir(&self.dir)
            .args(args)
            .env("GROUNDLAB_DB", self.db())
            .env("GROUNDLAB_WORKER", bin("worker"))
            .stdin(Stdio::null());
        c
    }
    pub fn sweep_args(&self, grid: &Path, workers: usize) -> Vec<String> {
        vec![
            "sweep".into(),
            grid.display().to_string(),
            "--workers".into(),
            workers.to_string(),
            "--data-cache".into(),
            shared_data_cache().display().to_string(),
        ]
    }
    pub fn sweep(&self, grid: &Path, workers: usize) -> Output {
        let args = self.sweep_args(grid, workers);
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        self.cmd(&args).output().unwrap()
    }
    /// A sweep in the background; its stderr goes to `<dir>/<log>`.
    pub fn spawn_sweep(&self, grid: &Path, workers: usize, extra: &[&str], log: &str) -> Child {
        let mut args = self.sweep_args(grid, workers);
        args.extend(extra.iter().map(|s| s.to_string()));
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        let err = std::fs::File::create(self.dir.join(log)).unwrap();
        self.cmd(&args)
            .stdout(Stdio::null())
            .stderr(err)
            .spawn()
            .unwrap()
    }
    pub fn export(&self, what: &str) -> Vec<Value> {
        let out = self
            // Every sweep of the test's database: the tests that hold several read them all.
            .cmd(&[
                "export", "--what", what, "--format", "json", "--sweep", "all",
            ])
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        serde_json::from_slice::<Value>(&out.stdout)
            .unwrap()
            .as_array()
            .unwrap()
            .clone()
    }
    /// Final group F1 per (job, test set, group): what "the results" are.
    pub fn finals(&self) -> BTreeMap<(String, String, String), f64> {
        let rows = self.export("groups");
        let mut last: BTreeMap<String, i64> = BTreeMap::new();
        for r in &rows {
            let e = last
                .entry(r["job_id"].as_str().unwrap().to_string())
                .or_default();
            *e = (*e).max(r["step"].as_i64().unwrap());
        }
        let mut out = BTreeMap::new();
        for r in &rows {
            let job = r["job_id"].as_str().unwrap().to_string();
            if r["step"].as_i64() == last.get(&job).copied() {
                let k = (
                    job,
                    r["test_set"].as_str().unwrap().into(),
                    r["group"].as_str().unwrap().into(),
                );
                assert!(
                    out.insert(k.clone(), r["f1"].as_f64().unwrap()).is_none(),
                    "doubled row {k:?}"
                );
            }
        }
        out
    }
}

pub fn ok(out: &Output) -> String {
    let err = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(
        out.status.success(),
        "exit {:?}\nstderr:\n{err}",
        out.status
    );
    String::from_utf8_lossy(&out.stdout).to_string()
}

pub fn wait_for(what: &str, limit: Duration, mut f: impl FnMut() -> bool) {
    let t0 = Instant::now();
    while !f() {
        assert!(t0.elapsed() < limit, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(20));
    }
}
