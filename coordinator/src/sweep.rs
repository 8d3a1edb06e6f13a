//! `coordinator sweep [GRID]`: expand the grid (the built-in quick grid without one), record
//! it, run what is missing on local workers, show progress, print the results table and
//! write the report. Running a grid again is a resume.

use crate::dispatch::{self, DispatchOptions, Monitor};
use crate::grid::{Grid, Placement};
use crate::slurm::Backend;
use crate::store::{JobStatus, QueuedJob, Store};
use crate::{query, DbArg};
use anyhow::{bail, Context, Result};
use groundlab_shared::run::RunResult;
use indicatif::{MultiProgress, ProgressBar, ProgressDrawTarget, ProgressStyle};
use std::collections::{BTreeMap, BTreeSet, VecDeque};
use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

#[derive(clap::Args, Debug)]
pub struct SweepArgs {
    /// The grid file (TOML; schema in experiments/README.md). Without it, the built-in copy
    /// of experiments/quick.toml: a small real sweep, about 4 minutes on 2 cores.
    pub grid: Option<PathBuf>,
    /// Settings over the grid file's, Hydra style: `fixed.steps=500 grid.seeds=5
    /// 'grid.archs=["lstm_flat"]'`; recorded with the sweep (`export --what sweeps`).
    #[arg(value_name = "KEY=VALUE")]
    pub sets: Vec<String>,
    #[command(flatten)]
    pub db: DbArg,
    /// Where the report of each finished sweep goes (report.md and report.html in
    /// `<report-dir>/<sweep>`).
    #[arg(long, default_value = "reports")]
    pub report_dir: PathBuf,
    /// Do not write the report at the end (`coordinator report` writes it at any time).
    #[arg(long)]
    pub no_report: bool,
    /// Worker processes (default: the number of cores).
    #[arg(long)]
    pub workers: Option<usize>,
    /// Compute threads per worker.
    #[arg(long, default_value_t = 1)]
    pub threads: usize,
    /// GPUs for the jobs whose spec asks for CUDA (`device = "cuda"`), numbered as
    /// `nvidia-smi` numbers them: `--gpus 0,1`. Each GPU gets `--jobs-per-gpu` workers,
    /// started with `CUDA_VISIBLE_DEVICES` set to it; the other jobs run on the CPU workers.
    /// Needs a worker built with `--features cuda` (docs/gpu.md).
    #[arg(long, value_delimiter = ',', value_name = "GPU,...")]
    pub gpus: Vec<u32>,
    /// Workers per GPU, taking turns at it: a second hides one run's data and evaluation
    /// time behind another's kernels.
    #[arg(long, default_value_t = 1, value_name = "N")]
    pub jobs_per_gpu: usize,
    /// List the jobs and their counts, where they would run, and the compute they need
    /// (from timing probes of this machine, measured once per model shape and kept in the
    /// database); run nothing.
    #[arg(long)]
    pub dry_run: bool,
    /// With --dry-run: estimate from the probes the database keeps for this machine only
    /// (shapes never probed here are listed as not estimated).
    #[arg(long)]
    pub no_probe: bool,
    /// Where run directories go (`<runs-dir>/<sweep>/<job id>`).
    #[arg(long, default_value = "runs")]
    pub runs_dir: PathBuf,
    /// Where datasets are cached.
    #[arg(long, default_value = "data")]
    pub data_cache: PathBuf,
    /// A busy worker silent for this many seconds is presumed dead and replaced.
    #[arg(long, default_value_t = 30.0)]
    pub lease: f64,
    /// Cancel a job that runs longer than this many seconds (status `error`).
    #[arg(long)]
    pub job_timeout: Option<f64>,
    /// A job that kills this many workers ends in `error`.
    #[arg(long, default_value_t = 3)]
    pub crash_limit: u32,
    /// Local workers run this much below the coordinator's CPU priority (`nice`; 0: the
    /// same), so that results are stored and jobs handed out without waiting for a core.
    #[arg(long, default_value_t = 10)]
    pub worker_nice: u32,
    /// The worker binary (default: `worker` beside this binary). With `--backend slurm`
    /// it must be reachable at the same path on the compute nodes.
    #[arg(long, env = "GROUNDLAB_WORKER")]
    pub worker_bin: Option<PathBuf>,
    #[command(flatten)]
    pub slurm: crate::slurm::SlurmArgs,
}

/// A sweep's options as the library takes them: the command line parsed and checked once
/// ([`SweepArgs::options`]).
#[derive(Clone, Debug)]
pub struct SweepOptions {
    /// The grid or pipeline file; `None`: the built-in grid.
    pub grid: Option<PathBuf>,
    /// `key.path=value` settings over the grid's.
    pub sets: Vec<String>,
    pub db: PathBuf,
    pub dry_run: bool,
    /// With `dry_run`: no new timing probes.
    pub no_probe: bool,
    pub place: Placement,
    /// Local CPU worker processes.
    pub workers: usize,
    /// GPUs of local GPU workers, and workers per GPU.
    pub gpus: Vec<u32>,
    pub jobs_per_gpu: usize,
    /// Compute threads per worker (or per Slurm task).
    pub threads: usize,
    pub lease: Duration,
    pub job_timeout: Option<Duration>,
    pub crash_limit: u32,
    pub nice: u32,
    /// `None`: `worker` beside this executable.
    pub worker_bin: Option<PathBuf>,
    pub slurm: crate::slurm::SlurmOptions,
}

impl SweepArgs {
    /// The options, checked: a bad value is an error naming its flag.
    pub fn options(&self) -> Result<SweepOptions> {
        if self.lease <= 0.0 || !self.lease.is_finite() {
            anyhow::bail!(
                "--lease {}: must be a positive number of seconds",
                self.lease
            );
        }
        if let Some(t) = self.job_timeout {
            if !(t > 0.0 && t.is_finite()) {
                anyhow::bail!("--job-timeout {t}: must be a positive number of seconds");
            }
        }
        let at_least_one = |flag: &str, v: u64| -> Result<()> {
            if v == 0 {
                anyhow::bail!("{flag} 0: must be at least 1");
            }
            Ok(())
        };
        if let Some(w) = self.workers {
            at_least_one("--workers", w as u64)?;
        }
        at_least_one("--threads", self.threads as u64)?;
        at_least_one("--jobs-per-gpu", self.jobs_per_gpu as u64)?;
        let mut seen = std::collections::BTreeSet::new();
        for g in &self.gpus {
            if !seen.insert(g) {
                anyhow::bail!("--gpus: GPU {g} is listed twice");
            }
        }
        if !self.gpus.is_empty() && self.slurm.backend == Backend::Slurm {
            anyhow::bail!(
                "--gpus places local workers; on Slurm ask for GPUs per array task with --gpus-per-task"
            );
        }
        at_least_one("--crash-limit", u64::from(self.crash_limit))?;
        if self.worker_nice > 19 {
            anyhow::bail!(
                "--worker-nice {}: must be 0 (the coordinator's priority) to 19",
                self.worker_nice
            );
        }
        let cores = std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(1);
        // `coordinator sweep fixed.steps=50`: settings for the built-in grid, no file.
        let (grid, mut sets) = match &self.grid {
            Some(g) if g.to_string_lossy().contains('=') && !g.exists() => {
                (None, vec![g.to_string_lossy().into_owned()])
            }
            g => (g.clone(), Vec::new()),
        };
        sets.extend(self.sets.iter().cloned());
        Ok(SweepOptions {
            grid,
            sets,
            db: self.db.db.clone(),
            dry_run: self.dry_run,
            no_probe: self.no_probe,
            place: Placement {
                runs_dir: self.runs_dir.clone(),
                data_cache: self.data_cache.clone(),
            },
            workers: self.workers.unwrap_or(cores),
            gpus: self.gpus.clone(),
            jobs_per_gpu: self.jobs_per_gpu,
            threads: self.threads,
            lease: Duration::from_secs_f64(self.lease),
            job_timeout: self.job_timeout.map(Duration::from_secs_f64),
            crash_limit: self.crash_limit,
            nice: self.worker_nice,
            worker_bin: self.worker_bin.clone(),
            slurm: self.slurm.options(self.threads)?,
        })
    }
}

fn default_worker_bin() -> Result<PathBuf> {
    let exe = std::env::current_exe().context("cannot find this executable")?;
    let p = exe.with_file_name("worker");
    if !p.exists() {
        anyhow::bail!(
            "no worker binary at {} (build the workspace, or pass --worker-bin)",
            p.display()
        );
    }
    Ok(p)
}

/// Where a sweep's jobs would run (`--dry-run`): local CPU and GPU workers, or Slurm array
/// tasks with their GPUs.
fn placement(grid: &Grid, a: &SweepOptions) -> String {
    use crate::dispatch::core::{describe_placement, Place};
    let cuda = grid.cuda_jobs();
    let jobs = (grid.jobs.len() - cuda, cuda);
    let lines = if a.slurm.backend == Backend::Slurm {
        crate::slurm::describe_placement(&a.slurm, (grid.jobs.len(), cuda))
    } else {
        let slots = Place::slots(a.workers, &a.gpus, a.jobs_per_gpu);
        describe_placement(&slots, jobs)
    };
    lines.iter().map(|l| format!("{l}\n")).collect()
}

pub fn dry_run(grid: &Grid) -> String {
    use std::fmt::Write;
    let mut out = String::new();
    let _ = writeln!(
        out,
        "sweep {}: {} jobs{}",
        grid.name,
        grid.jobs.len(),
        if grid.duplicates > 0 {
            format!(" ({} duplicate grid points merged)", grid.duplicates)
        } else {
            String::new()
        }
    );
    let _ = writeln!(
        out,
        "{:>4}  {:<20}  {:<20}  {:>6}  {:>6}  {:>5}  {:>7}  {:<10}  seed",
        "#", "job", "arch", "hidden", "layers", "heads", "lr", "split"
    );
    for (i, j) in grid.jobs.iter().enumerate() {
        let m = &j.spec.model;
        let _ = writeln!(
            out,
            "{:>4}  {:<20}  {:<20}  {:>6}  {:>6}  {:>5}  {:>7.0e}  {:<10}  {}",
            i,
            j.id,
            m.arch.name(),
            m.hidden,
            m.layers,
            m.heads,
            j.spec.lr,
            j.split,
            j.seed_slot
        );
    }
    let mut per: BTreeMap<&str, usize> = BTreeMap::new();
    for j in &grid.jobs {
        *per.entry(j.spec.model.arch.name()).or_default() += 1;
    }
    let parts: Vec<String> = per.iter().map(|(a, n)| format!("{a} {n}")).collect();
    let _ = writeln!(out, "per architecture: {}", parts.join(", "));
    let _ = writeln!(out, "total: {} jobs", grid.jobs.len());
    if let Some(d) = &grid.adaptive {
        let first = grid.jobs.iter().filter(|j| j.seed_slot < d.min).count();
        let _ = writeln!(
            out,
            "{}: the first round runs {first} of these jobs (seed slots below {}), later rounds at most the rest",
            d.describe(),
            d.min
        );
    }
    out
}

/// Step rates of the running jobs and the ETA they give: the remaining steps of the running
/// jobs and of the queued ones (each as long as the jobs seen so far) over the measured
/// steps per second. Pure: fed the progress reports and the clock.
#[derive(Default)]
struct Rates {
    /// Worker → (step, total, when, steps/s smoothed).
    running: BTreeMap<usize, (usize, usize, Instant, Option<f64>)>,
    /// Total steps of every job seen, for the queued ones' length.
    seen_steps: Vec<usize>,
}

impl Rates {
    fn update(&mut self, k: usize, step: usize, total: usize, now: Instant) -> Option<f64> {
        let new_job = self
            .running
            .get(&k)
            .is_none_or(|e| e.1 != total || step < e.0);
        if new_job {
            self.running.insert(k, (step, total, now, None));
            self.seen_steps.push(total);
            return None;
        }
        let e = self.running.get_mut(&k).expect("present");
        let dt = now.saturating_duration_since(e.2).as_secs_f64();
        if dt > 0.0 && step > e.0 {
            let r = (step - e.0) as f64 / dt;
            // Smoothed over about four reports.
            e.3 = Some(e.3.map_or(r, |old| 0.75 * old + 0.25 * r));
            e.0 = step;
            e.2 = now;
        }
        e.3
    }

    fn finished(&mut self, k: usize) {
        self.running.remove(&k);
    }

    /// The time left with `queued` jobs not yet started, if any rate is known.
    fn eta(&self, queued: usize) -> Option<Duration> {
        let rate: f64 = self.running.values().filter_map(|e| e.3).sum();
        if rate <= 0.0 {
            return None;
        }
        let left: usize = self.running.values().map(|e| e.1.saturating_sub(e.0)).sum();
        let mean = if self.seen_steps.is_empty() {
            0.0
        } else {
            self.seen_steps.iter().sum::<usize>() as f64 / self.seen_steps.len() as f64
        };
        Some(Duration::from_secs_f64(
            (left as f64 + queued as f64 * mean) / rate,
        ))
    }
}

fn human(d: Duration) -> String {
    let s = d.as_secs();
    match s {
        0..=59 => format!("{s}s"),
        60..=3599 => format!("{}m {:02}s", s / 60, s % 60),
        _ => format!("{}h {:02}m", s / 3600, s % 3600 / 60),
    }
}

/// Progress on a terminal: an overall bar (elapsed and ETA ticking every second) and one
/// line per worker (job, step/total, steps/s, last loss). Elsewhere: plain lines.
struct Live {
    rates: Rates,
    multi: MultiProgress,
    overall: ProgressBar,
    workers: BTreeMap<usize, ProgressBar>,
    job_of: BTreeMap<usize, String>,
    /// The GPU of each GPU worker (`--gpus`).
    gpu_of: BTreeMap<usize, u32>,
    term: bool,
    /// What runs a job: "worker" (local) or "task" (a Slurm array task).
    unit: &'static str,
    done: usize,
    total: usize,
    last_line: Instant,
}

impl Live {
    fn new(total: usize, done: usize, unit: &'static str) -> Live {
        let term = std::io::stderr().is_terminal();
        let multi = MultiProgress::with_draw_target(if term {
            ProgressDrawTarget::stderr()
        } else {
            ProgressDrawTarget::hidden()
        });
        let overall = multi.add(ProgressBar::new(total as u64));
        overall.set_style(
            ProgressStyle::with_template("{bar:30} {pos}/{len} jobs [{elapsed_precise}] {msg}")
                .expect("template"),
        );
        overall.set_position(done as u64);
        overall.set_message("eta: measuring step rates");
        if term {
            overall.enable_steady_tick(Duration::from_secs(1));
        }
        Live {
            rates: Rates::default(),
            multi,
            overall,
            workers: BTreeMap::new(),
            job_of: BTreeMap::new(),
            gpu_of: BTreeMap::new(),
            term,
            unit,
            done,
            total,
            last_line: Instant::now(),
        }
    }
    fn show_eta(&self) {
        let queued = self.total.saturating_sub(self.done + self.job_of.len());
        if let Some(eta) = self.rates.eta(queued) {
            self.overall
                .set_message(format!("eta ~{} (measured step rates)", human(eta)));
        }
    }

    fn line(&self, s: String) {
        if self.term {
            self.multi.suspend(|| eprintln!("{s}"));
        } else {
            eprintln!("{s}");
        }
    }
    fn bar(&mut self, k: usize) -> &ProgressBar {
        let multi = &self.multi;
        let unit = self.unit;
        let gpu = self
            .gpu_of
            .get(&k)
            .map(|g| format!(" gpu{g}"))
            .unwrap_or_default();
        self.workers.entry(k).or_insert_with(|| {
            let b = multi.add(ProgressBar::new(1));
            b.set_style(
                ProgressStyle::with_template("  {prefix} {bar:20} {pos}/{len} {msg}")
                    .expect("template"),
            );
            b.set_prefix(format!("{}{k}{gpu}", &unit[..1]));
            b
        })
    }
}

fn short(r: &RunResult) -> String {
    let Some(e) = r.final_eval() else {
        return String::new();
    };
    let Some(s) = e.test_sets.first() else {
        return String::new();
    };
    let g: Vec<String> = s
        .by_group
        .iter()
        .map(|(k, v)| format!("{k} {v:.2}"))
        .collect();
    format!("{}: {}", s.name, g.join(", "))
}

impl Monitor for Live {
    fn worker_started(&mut self, k: usize, _pid: u32, gpu: Option<u32>) {
        if let Some(g) = gpu {
            self.gpu_of.insert(k, g);
        }
    }
    fn job_started(
        &mut self,
        k: usize,
        job: &QueuedJob,
        attempt: u32,
        resumed_from: Option<usize>,
    ) {
        self.job_of
            .insert(k, format!("{} {}", &job.id[..8], job.arch));
        let steps = job.spec.steps as u64;
        let msg = format!("{} {}", &job.id[..8], job.arch);
        let b = self.bar(k);
        b.set_length(steps);
        b.set_position(0);
        b.set_message(msg);
        let extra = match (attempt, resumed_from) {
            (a, Some(s)) => format!(" (attempt {a}, resuming from step {s})"),
            (a, None) if a > 1 => format!(" (attempt {a})"),
            _ => String::new(),
        };
        if !self.term || !extra.is_empty() {
            let gpu = self
                .gpu_of
                .get(&k)
                .map(|g| format!(" (GPU {g})"))
                .unwrap_or_default();
            self.line(format!(
                "{} {k}{gpu}: job {} {}{extra}",
                self.unit, job.id, job.arch
            ));
        }
    }
    fn progress(&mut self, k: usize, step: usize, total: usize, loss: f64) {
        let label = self.job_of.get(&k).cloned().unwrap_or_default();
        let rate = self.rates.update(k, step, total, Instant::now());
        let b = self.bar(k);
        b.set_length(total as u64);
        b.set_position(step as u64);
        let rate = rate
            .map(|r| format!(", {r:.0} steps/s"))
            .unwrap_or_default();
        b.set_message(format!("{label}{rate}, loss {loss:.4}"));
        self.show_eta();
    }
    fn job_finished(&mut self, k: usize, job: &QueuedJob, r: &RunResult) {
        self.rates.finished(k);
        self.done += 1;
        self.overall.set_position(self.done as u64);
        self.line(format!(
            "[{}/{}] {} {} {:?} after {} steps; {}",
            self.done,
            self.total,
            job.id,
            job.arch,
            r.status,
            r.steps_done,
            short(r)
        ));
        self.job_of.remove(&k);
        if let Some(b) = self.workers.get(&k) {
            b.set_message("idle");
        }
    }
    fn job_stopped(&mut self, k: usize, job: &QueuedJob, rung: usize, metric: f64) {
        self.rates.finished(k);
        self.done += 1;
        self.overall.set_position(self.done as u64);
        self.line(format!(
            "[{}/{}] {} {} stopped at the rung at step {rung} (metric {metric:.4}); waits for a promotion",
            self.done, self.total, job.id, job.arch
        ));
        self.job_of.remove(&k);
        if let Some(b) = self.workers.get(&k) {
            b.set_message("idle");
        }
    }
    fn decided(&mut self, decisions: &[crate::prune::Decision]) {
        for d in decisions.iter().filter(|d| d.promoted) {
            // Its jobs run again: they are not done.
            self.done = self.done.saturating_sub(d.jobs.len());
            self.overall.set_position(self.done as u64);
            self.line(format!(
                "promoted {} past the rung at step {} (rank {} of {}, score {:.4})",
                d.config, d.rung, d.rank, d.cohort, d.score
            ));
        }
    }
    fn job_lost(&mut self, k: usize, job: &QueuedJob, reason: &str, status: Option<JobStatus>) {
        self.rates.finished(k);
        self.job_of.remove(&k);
        let requeued = status == Some(JobStatus::Pending);
        if !requeued {
            self.done += 1;
            self.overall.set_position(self.done as u64);
        }
        let what = if requeued { "re-queued" } else { "gave up" };
        self.line(format!(
            "{} {k}: job {} {}: {reason}; {what}",
            self.unit, job.id, job.arch
        ));
    }
    fn tick(&mut self) {
        if !self.term && self.last_line.elapsed() > Duration::from_secs(30) {
            self.last_line = Instant::now();
            let busy: Vec<String> = self.job_of.values().cloned().collect();
            let queued = self.total.saturating_sub(self.done + self.job_of.len());
            let eta = self
                .rates
                .eta(queued)
                .map(|e| format!("; eta ~{}", human(e)))
                .unwrap_or_default();
            eprintln!(
                "{}/{} jobs done; running: {}{eta}",
                self.done,
                self.total,
                busy.join(", ")
            );
        }
    }
}

/// What the caller of a sweep does with each sweep that finishes (all its jobs ended): the
/// command line writes its report. The sweep itself knows nothing of reports.
pub trait AfterSweep {
    fn finished(&mut self, sweep: &str) -> impl std::future::Future<Output = ()>;
}

/// Nothing after a sweep.
impl AfterSweep for () {
    async fn finished(&mut self, _: &str) {}
}

/// The grid `coordinator sweep` runs when it is given none (the README's main job), and the
/// name its errors and the database give it.
pub const BUILT_IN_GRID: &str = include_str!("../../experiments/quick.toml");
pub const BUILT_IN_GRID_NAME: &str = "built-in experiments/quick.toml";

/// Runs (or resumes) the sweep of one grid file (without one, the built-in grid). Pipelines
/// are the caller's (`pipeline::run`).
pub async fn run(a: &SweepOptions, after: &mut impl AfterSweep) -> Result<()> {
    let place = &a.place;
    let adjust = crate::grid::Adjust {
        sets: a.sets.clone(),
        ..Default::default()
    };
    let grid = match &a.grid {
        Some(file) => Grid::load_adjusted(file, place, &adjust)?,
        None => {
            eprintln!("no grid file given: running the {BUILT_IN_GRID_NAME}");
            Grid::parse_adjusted(
                BUILT_IN_GRID_NAME,
                BUILT_IN_GRID,
                Path::new(BUILT_IN_GRID_NAME),
                place,
                &adjust,
            )?
        }
    };
    if !a.sets.is_empty() {
        eprintln!("settings over the grid's: {}", a.sets.join(" "));
    }
    if a.dry_run {
        print!("{}", dry_run(&grid));
        print!("{}", placement(&grid, a));
        if a.db.exists() {
            if let Ok(st) = Store::open_reader(&a.db).await {
                let mut done = 0;
                for j in &grid.jobs {
                    if st
                        .job_status(&j.id)
                        .await?
                        .is_some_and(JobStatus::has_result)
                    {
                        done += 1;
                    }
                }
                println!(
                    "already in {}: {done} of {} jobs have results",
                    a.db.display(),
                    grid.jobs.len()
                );
            }
        }
        for l in estimate_grids(a, &[&grid]).await? {
            println!("{l}");
        }
        return Ok(());
    }
    let (store, worker_bin) = open_for_sweep(a).await?;
    let r = execute(a, &store, &grid, &worker_bin, after).await;
    let r = closing(store, r).await?;
    r.into_result()
}

/// The compute estimate of `grids` (a sweep, or a pipeline's stages) for a dry run, in
/// lines: per grid, and in total when there are several. Probes what this machine has not
/// measured yet (unless `--no-probe`), keeping each in the database when it can take the
/// writer's lock (a running sweep holds it: then the probes are used and not kept).
pub async fn estimate_grids(a: &SweepOptions, grids: &[&Grid]) -> Result<Vec<String>> {
    use crate::estimate::{describe, estimate, machine, probe_key};
    let machine = machine();
    let writer = if a.db.exists() || !a.no_probe {
        Store::open_writer(&a.db).await.ok()
    } else {
        None
    };
    let reader = match &writer {
        Some(_) => None,
        None if a.db.exists() => Store::open_reader(&a.db).await.ok(),
        None => None,
    };
    let store = writer.as_ref().or(reader.as_ref());
    let mut probes = match store {
        Some(st) => st.probes(&machine).await?,
        None => Default::default(),
    };
    let mut failed = std::collections::HashMap::new();
    if !a.no_probe {
        let worker_bin = match &a.worker_bin {
            Some(p) => p.clone(),
            None => default_worker_bin()?,
        };
        // One job per missing probe, in grid order.
        let mut todo: Vec<(
            &groundlab_shared::run::RunSpec,
            (String, String),
            Option<usize>,
        )> = Vec::new();
        for g in grids {
            for j in &g.jobs {
                let key = probe_key(&j.spec, a.threads, g.prune.as_ref());
                if !probes.contains_key(&key) && !todo.iter().any(|t| t.1 == key) {
                    todo.push((&j.spec, key, g.prune.as_ref().map(|p| p.test_size)));
                }
            }
        }
        for (i, (spec, key, rung_m)) in todo.iter().enumerate() {
            eprintln!(
                "timing probe {} of {} on this machine: {} (kept in the database for later estimates)",
                i + 1,
                todo.len(),
                key.0
            );
            match run_probe(&worker_bin, spec, *rung_m, a.threads) {
                Ok(p) => {
                    if let Some(w) = &writer {
                        w.record_probe(&machine, &key.0, &key.1, &p).await?;
                    }
                    probes.insert(key.clone(), p);
                }
                Err(e) => {
                    failed.insert(key.0.clone(), format!("the probe failed: {e:#}"));
                }
            }
        }
    }
    if let Some(w) = writer {
        w.close().await?;
    }
    let cpu_workers = if a.slurm.backend == Backend::Slurm {
        0
    } else {
        a.workers * a.threads
    };
    let mut out = vec![format!(
        "compute estimate from timing probes on {machine}, {} compute thread{} per worker (a probe times one worker alone: a floor)",
        a.threads,
        if a.threads == 1 { "" } else { "s" }
    )];
    let mut total = crate::estimate::Estimate::default();
    for g in grids {
        let e = estimate(g, g.jobs.iter(), &probes, a.threads, &failed);
        let mut lines = describe(&e, cpu_workers);
        if let Some(d) = &g.adaptive {
            let least = estimate(
                g,
                g.jobs.iter().filter(|j| j.seed_slot < d.min),
                &probes,
                a.threads,
                &failed,
            );
            lines.push(format!(
                "  with adaptive seeds: that is the most ({} seeds a configuration); the first round alone, {} each, is {} core-hours{}",
                d.max,
                d.min,
                crate::estimate::hours(least.core_hours),
                if least.gpu_hours > 0.0 {
                    format!(" and {} GPU-hours", crate::estimate::hours(least.gpu_hours))
                } else {
                    String::new()
                }
            ));
        }
        if grids.len() > 1 {
            out.push(format!("stage {}:", g.name));
            out.extend(lines.iter().map(|l| format!("  {l}")));
        } else {
            out.extend(lines);
        }
        total.jobs += e.jobs;
        total.unestimated += e.unestimated;
        total.steps += e.steps;
        total.core_hours += e.core_hours;
        total.gpu_hours += e.gpu_hours;
        total.missing.extend(e.missing);
        if let Some((s, c, gh)) = e.pruned {
            let t = total.pruned.get_or_insert((0.0, 0.0, 0.0));
            t.0 += s;
            t.1 += c;
            t.2 += gh;
        } else if total.pruned.is_some() || grids.iter().any(|g| g.prune.is_some()) {
            let t = total.pruned.get_or_insert((0.0, 0.0, 0.0));
            t.0 += e.steps;
            t.1 += e.core_hours;
            t.2 += e.gpu_hours;
        }
    }
    if grids.len() > 1 {
        total.missing.clear();
        out.push("total:".into());
        out.extend(
            describe(&total, cpu_workers)
                .iter()
                .map(|l| format!("  {l}")),
        );
    }
    Ok(out)
}

/// Runs `worker check probe` on one job's spec (its data cache, a scratch run directory)
/// with the sweep's compute threads.
fn run_probe(
    worker_bin: &Path,
    spec: &groundlab_shared::run::RunSpec,
    rung_test_size: Option<usize>,
    threads: usize,
) -> Result<groundlab_shared::run::Probe> {
    let dir = std::env::temp_dir().join(format!("groundlab-probe-{}", std::process::id()));
    std::fs::create_dir_all(&dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let mut spec = spec.clone();
    spec.out_dir = dir.join("run");
    let file = dir.join("spec.toml");
    std::fs::write(&file, toml::to_string(&spec)?)
        .with_context(|| format!("cannot write {}", file.display()))?;
    let mut cmd = std::process::Command::new(worker_bin);
    cmd.args(["check", "probe", "--spec"])
        .arg(&file)
        .env("RAYON_NUM_THREADS", threads.to_string())
        .stdin(std::process::Stdio::null());
    if let Some(m) = rung_test_size {
        cmd.args(["--rung-test-size", &m.to_string()]);
    }
    let out = cmd
        .output()
        .with_context(|| format!("cannot start {}", worker_bin.display()))?;
    let _ = std::fs::remove_dir_all(&dir);
    if !out.status.success() {
        let err = String::from_utf8_lossy(&out.stderr);
        anyhow::bail!("{}", err.trim().lines().last().unwrap_or("no message"));
    }
    let line = String::from_utf8_lossy(&out.stdout);
    serde_json::from_str(line.trim()).context("the worker's probe is not a probe")
}

/// Closes the writer `store` (its WAL checkpointed into the `.db` file) after `r`, whatever
/// `r` is: an error of the work wins over one of the close.
pub async fn closing<T>(store: Store, r: Result<T>) -> Result<T> {
    let closed = store.close().await;
    match (r, closed) {
        (Err(e), Err(c)) => {
            tracing::warn!("{c}");
            Err(e)
        }
        (Err(e), Ok(())) => Err(e),
        (Ok(_), Err(c)) => Err(c.into()),
        (Ok(v), Ok(())) => Ok(v),
    }
}

/// How a sweep's jobs ended: `collapsed` and `failed` are results (the model trained and was
/// evaluated); `error` is not (the job could not run: a bad device, the crash limit, a
/// timeout). Kept through a pipeline's stages.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Outcome {
    /// (sweep, jobs in `error`, jobs in the sweep) for each sweep with errors.
    pub errors: Vec<(String, i64, i64)>,
}

impl Outcome {
    /// The outcome of `sweep` as stored now.
    pub async fn of(store: &Store, sweep: &str) -> Result<Outcome> {
        Ok(Outcome::from_counts(
            sweep,
            &store.status_counts(Some(sweep)).await?,
        ))
    }

    /// The outcome of `sweep` from its job counts per status.
    fn from_counts(sweep: &str, counts: &[crate::store::StatusCount]) -> Outcome {
        let total: i64 = counts.iter().map(|c| c.jobs).sum();
        let errors = jobs_in(counts, JobStatus::Error);
        Outcome {
            errors: if errors > 0 {
                vec![(sweep.to_string(), errors, total)]
            } else {
                Vec::new()
            },
        }
    }

    pub fn add(&mut self, other: Outcome) {
        self.errors.extend(other.errors);
    }
    /// `Ok` when every job has a result; else [`JobsFailed`] (exit code 3).
    pub fn into_result(self) -> Result<()> {
        if self.errors.is_empty() {
            Ok(())
        } else {
            Err(JobsFailed(self.errors).into())
        }
    }
}

/// The sweep ran to its end but some jobs have no result (status `error`): the command exits
/// with [`JobsFailed::EXIT_CODE`].
#[derive(Debug)]
pub struct JobsFailed(pub Vec<(String, i64, i64)>);

impl JobsFailed {
    pub const EXIT_CODE: u8 = 3;
}

impl std::fmt::Display for JobsFailed {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let parts: Vec<String> = self
            .0
            .iter()
            .map(|(s, e, n)| format!("sweep {s}: {e} of {n} jobs ended in `error`"))
            .collect();
        write!(
            f,
            "{} (they have no result; `coordinator status` gives their reasons, and the same command retries them)",
            parts.join("; ")
        )
    }
}

impl std::error::Error for JobsFailed {}

/// Checks the options, takes the database (lock, migrations) and recovers jobs a killed
/// coordinator left running.
pub async fn open_for_sweep(a: &SweepOptions) -> Result<(Store, PathBuf)> {
    let worker_bin = match &a.worker_bin {
        Some(p) => p.clone(),
        None => default_worker_bin()?,
    };
    if a.slurm.backend == Backend::Slurm && !crate::slurm::cluster::available() {
        anyhow::bail!("--backend slurm: `sbatch` is not on PATH (run this on a Slurm login node)");
    }
    // Array tasks run on other machines: they need the worker's absolute path.
    let worker_bin = std::fs::canonicalize(&worker_bin)
        .with_context(|| format!("no worker binary at {}", worker_bin.display()))?;
    let store = Store::open_writer(&a.db).await?;
    let recovered = store.recover_running().await?;
    if recovered > 0 {
        eprintln!("{recovered} jobs were running when the last coordinator stopped; they resume from their checkpoints");
    }
    Ok((store, worker_bin))
}

/// A pruned grid's state as stored: the pruner with every rung report and promotion of
/// the sweep so far, and the jobs stopped at a rung. A job that has its result without
/// having passed the rungs (a failed run; one trained by a sweep that did not prune)
/// cannot be compared there and leaves the comparisons.
pub async fn pruning_of(store: &Store, grid: &Grid) -> Result<Option<dispatch::Pruning>> {
    use crate::prune::{Next, Pruner};
    let Some(cfg) = &grid.prune else {
        return Ok(None);
    };
    let mut pruner = Pruner::new(cfg.clone(), &grid.pruned_jobs());
    for (job, rung, report) in store.rung_reports(&grid.name).await? {
        pruner.record(&job, rung, cfg.metric.of(&report), report.loss);
    }
    for d in store.decisions(&grid.name).await? {
        if d.decision == "promoted" {
            pruner.restore_promotion(&d.config, d.rung as usize);
        }
    }
    for (id, status) in store.job_statuses(&grid.name).await? {
        if status.has_result() && pruner.next(&id) != Next::End {
            pruner.job_out(&id);
        }
    }
    Ok(Some(dispatch::Pruning {
        pruner,
        parked: store.parked(&grid.name).await?,
    }))
}

/// [`pruning_of`] a sweep's grid as stored with it (for `sync`, which has no grid file):
/// `None` for a sweep that does not prune, or whose stored grid no longer parses.
async fn stored_pruning(store: &Store, sweep: &str) -> Result<Option<dispatch::Pruning>> {
    let Some((path, text)) = store.sweep_grid(sweep).await? else {
        return Ok(None);
    };
    match Grid::from_stored(sweep, &path, &text) {
        Ok(grid) => pruning_of(store, &grid).await,
        Err(e) => {
            tracing::warn!(
                sweep,
                "the stored grid does not parse ({e}); its rung reports are stored undecided"
            );
            Ok(None)
        }
    }
}

/// Records one grid as a sweep, runs what it lacks, prints its results table (a grid with
/// adaptive seeds: round after round, [`execute_adaptive`]).
pub async fn execute(
    a: &SweepOptions,
    store: &Store,
    grid: &Grid,
    worker_bin: &std::path::Path,
    after: &mut impl AfterSweep,
) -> Result<Outcome> {
    if let Some(design) = &grid.adaptive {
        return execute_adaptive(a, store, grid, design, worker_bin, after).await;
    }
    match run_grid(a, store, grid, worker_bin).await? {
        Ran::Ended => print_outcome(a, store, grid, after).await,
        // Not yet ended: the trials that run on are no error; `sync` tells how they end.
        Ran::Continues => Ok(Outcome::default()),
    }
}

/// How a grid's dispatch ended.
enum Ran {
    /// Every job ended, or the user stopped the sweep.
    Ended,
    /// Slurm runs on (`--no-wait`).
    Continues,
}

/// Runs a grid with adaptive seeds: each round registers the seeds the design asks for
/// (all of them: a sweep resumed or re-run sees every job it has) and runs those without a
/// result; the rounds are replayed from the store, so a sweep resumed after a crash makes
/// the decisions it would have made.
async fn execute_adaptive(
    a: &SweepOptions,
    store: &Store,
    grid: &Grid,
    design: &crate::adaptive::Design,
    worker_bin: &std::path::Path,
    after: &mut impl AfterSweep,
) -> Result<Outcome> {
    use crate::adaptive::{replay, Next};
    if a.slurm.no_wait {
        bail!(
            "{}: --no-wait: adaptive seeds choose each round from the last one's results; run it without --no-wait (on a login node, under tmux or screen)",
            grid.path.display()
        );
    }
    eprintln!("sweep {}: {}", grid.name, design.describe());
    let labels = query::config_labels(grid.jobs.iter().map(|j| query::config_of(&j.spec)));
    let group_of = |j: &crate::grid::Job| labels[&query::config_of(&j.spec)].clone();
    let mut asked: Option<std::collections::BTreeMap<String, u32>> = None;
    loop {
        let mut runs = query::seed_runs(store, &grid.name).await?;
        // Groups of the grid not registered yet have every slot to run.
        for g in labels.values() {
            runs.entry(g.clone()).or_default();
        }
        let r = replay(design, &runs);
        let n = match &r.next {
            Next::Run(n) => n.clone(),
            Next::Done => r.seeds(),
        };
        if r.rounds > 0 && r.comparisons.is_empty() {
            eprintln!(
                "sweep {}: warning: no {} comparison applies to these configurations and test sets, so each ran its first {} seeds only{}",
                grid.name,
                design.family.name(),
                design.min,
                if design.family == crate::adaptive::Family::Paper {
                    " (comparisons = \"all\" compares every pair)"
                } else {
                    ""
                }
            );
        }
        let round = grid.with_jobs(|j| n.get(&group_of(j)).is_some_and(|&k| j.seed_slot < k));
        if r.next == Next::Done {
            // The sweep holds exactly the seeds the design ran (`status`, printed with the
            // outcome, says how many each group needed and why).
            store.register(&round).await?;
            return print_outcome(a, store, &round, after).await;
        }
        if asked.as_ref() == Some(&n) {
            // The last round's jobs did not all end: the sweep was stopped (Ctrl-C).
            eprintln!(
                "sweep {}: round {} did not end; run the sweep again to go on",
                grid.name,
                r.rounds + 1
            );
            return Outcome::of(store, &grid.name).await;
        }
        if r.rounds > 0 {
            eprint!("{}", crate::query::seeds_text(design, &r));
        }
        eprintln!(
            "sweep {}: seeds round {}: {}",
            grid.name,
            r.rounds + 1,
            n.iter()
                .map(|(g, k)| format!("{g} {k}"))
                .collect::<Vec<_>>()
                .join(", ")
        );
        run_grid(a, store, &round, worker_bin).await?;
        asked = Some(n);
    }
}

/// Records a grid as a sweep and runs what it lacks, printing nothing after.
async fn run_grid(
    a: &SweepOptions,
    store: &Store,
    grid: &Grid,
    worker_bin: &std::path::Path,
) -> Result<Ran> {
    if a.slurm.backend == Backend::Slurm {
        // Before the sweep is recorded: a refused grid leaves nothing behind.
        crate::slurm::check_devices(&a.slurm.sbatch, (grid.jobs.len(), grid.cuda_jobs()))?;
    }
    let reg = store.register(grid).await?;
    eprintln!(
        "sweep {}: {} jobs ({} new, {} with results, {} to run{}{})",
        grid.name,
        reg.total,
        reg.new,
        reg.done,
        reg.to_run,
        if reg.retried > 0 {
            format!(", {} retried after errors", reg.retried)
        } else {
            String::new()
        },
        if reg.pruned > 0 {
            format!(
                ", {} stopped at a rung (they go on if promoted)",
                reg.pruned
            )
        } else {
            String::new()
        }
    );
    if a.slurm.backend == Backend::Slurm {
        return execute_slurm(a, store, grid, worker_bin, reg).await;
    }
    let queue: VecDeque<QueuedJob> = store.queue(&grid.name, grid.prune.is_none()).await?.into();
    let pruning = pruning_of(store, grid)
        .await?
        .map(|pruning| dispatch::SweepPruning {
            sweep: grid.name.clone(),
            pruning,
        });
    let opts = DispatchOptions {
        workers: a.workers,
        gpus: a.gpus.clone(),
        jobs_per_gpu: a.jobs_per_gpu,
        worker_bin: worker_bin.to_path_buf(),
        threads: a.threads,
        lease: a.lease,
        job_timeout: a.job_timeout,
        crash_limit: a.crash_limit,
        nice: a.nice,
    };
    let stop = ctrl_c_flag();
    let t0 = Instant::now();
    // Jobs stopped at a rung count as done until a promotion sends them on.
    let parked = pruning.as_ref().map_or(0, |p| p.pruning.parked.len());
    let mut live = Live::new(reg.total, reg.done + parked, "worker");
    let prefix = format!("groundlab/{}/{}", grid.name, std::process::id());
    let stats = dispatch::run(store, &prefix, queue, &opts, &mut live, &stop, pruning).await;
    live.multi.clear().ok();
    let stats = match stats {
        Ok(s) => s,
        Err(e) => {
            // Jobs that were running go back to pending now, so `status` tells the truth.
            let _ = store.recover_running().await;
            return Err(e);
        }
    };
    let secs = t0.elapsed().as_secs_f64();
    let (mean, median, p90) = stats.overhead_ms();
    eprintln!(
        "sweep {}: {} jobs finished{}, {} errors, {} worker crashes in {:.1} s (coordinator: {:.2} ms dispatch + {:.2} ms ingest per job; overhead per job mean {mean:.2} ms, median {median:.2} ms, p90 {p90:.2} ms)",
        grid.name,
        stats.finished,
        if stats.rungs > 0 {
            format!(", {} stops at a rung", stats.rungs)
        } else {
            String::new()
        },
        stats.errors,
        stats.crashes,
        secs,
        per_job_ms(stats.dispatch_time, stats.finished + stats.rungs + stats.errors),
        per_job_ms(stats.ingest_time, stats.finished),
    );
    Ok(Ran::Ended)
}

/// The sweep's results table (stdout) and status (stderr); then the caller's `after`; then
/// how its jobs ended.
async fn print_outcome(
    a: &SweepOptions,
    store: &Store,
    grid: &Grid,
    after: &mut impl AfterSweep,
) -> Result<Outcome> {
    let keys: Vec<String> = ["arch", "test_set", "category"].map(String::from).into();
    match query::results_text(
        store,
        &a.db,
        Some(&grid.name),
        None,
        None,
        &keys,
        query::Format::Table,
    )
    .await
    {
        Ok(t) => print!("{t}"),
        Err(e) => eprintln!("{e:#}"),
    }
    let finals = query::final_rows(store, Some(&grid.name)).await?;
    let chance = query::always_true_f1(store, Some(&grid.name), &finals).await?;
    print!("{}", query::chance_lines(&chance));
    let status = query::status(store, Some(&grid.name)).await?;
    eprint!("{status}");
    let counts = store.status_counts(Some(&grid.name)).await?;
    let (collapsed, total) = (
        jobs_in(&counts, JobStatus::Collapsed),
        counts.iter().map(|c| c.jobs).sum::<i64>(),
    );
    if collapsed > 0 {
        eprintln!(
            "{collapsed} of {total} runs collapsed (they predict no positive; F1 0). {} The paper's regime is 150,000 steps × 512 per run.",
            query::COLLAPSE_HINT
        );
    }
    after.finished(&grid.name).await;
    Ok(Outcome::from_counts(&grid.name, &counts))
}

/// How many of the counted jobs have `status`.
fn jobs_in(counts: &[crate::store::StatusCount], status: JobStatus) -> i64 {
    counts
        .iter()
        .filter(|c| c.status == status.as_str())
        .map(|c| c.jobs)
        .sum()
}

fn ctrl_c_flag() -> Arc<AtomicBool> {
    let stop = Arc::new(AtomicBool::new(false));
    let s2 = stop.clone();
    tokio::spawn(async move {
        if tokio::signal::ctrl_c().await.is_ok() {
            s2.store(true, Ordering::Relaxed);
        }
    });
    stop
}

async fn execute_slurm(
    a: &SweepOptions,
    store: &Store,
    grid: &Grid,
    worker_bin: &std::path::Path,
    reg: crate::store::Registered,
) -> Result<Ran> {
    let slurm = crate::slurm::cluster::Slurm;
    let max_array = crate::slurm::array_limit(&slurm, a.slurm.max_array_size)?;
    let spec = crate::slurm::SubmitSpec {
        sweep: &grid.name,
        runs_dir: &a.place.runs_dir,
        worker_bin,
        threads: a.threads,
        per_task: a.slurm.per_task,
        max_array,
        sbatch: &a.slurm.sbatch,
    };
    let stop = ctrl_c_flag();
    let t0 = Instant::now();
    let pruning = pruning_of(store, grid).await?;
    let parked = pruning.as_ref().map_or(0, |p| p.parked.len());
    let mut live = Live::new(reg.total, reg.done + parked, "task");
    let stats = crate::slurm::run(
        store,
        &slurm,
        &grid.name,
        &spec,
        &a.slurm,
        a.crash_limit,
        &mut live,
        &stop,
        pruning.map(|p| p.pruner),
    )
    .await;
    live.multi.clear().ok();
    let stats = stats?;
    let secs = t0.elapsed().as_secs_f64();
    let s = &stats.synced;
    if a.slurm.no_wait && s.live_tasks + stats.submitted_trials > 0 {
        eprintln!(
            "sweep {}: {} trials submitted, {} results ingested so far; `coordinator sync{}` collects the rest",
            grid.name,
            stats.submitted_trials,
            s.ingested,
            if a.db == std::path::Path::new("groundlab.db") {
                String::new()
            } else {
                format!(" --db {}", a.db.display())
            }
        );
        let st = Store::open_reader(&a.db).await?;
        eprint!("{}", query::status(&st, Some(&grid.name)).await?);
        return Ok(Ran::Continues);
    }
    eprintln!(
        "sweep {}: {} results ingested, {} errors, {} trials lost (re-submitted up to the crash limit) in {:.1} s over {} submission(s); {:.1} trials/s; ingest {:.2} ms per result",
        grid.name,
        s.ingested,
        s.errors,
        s.lost,
        secs,
        stats.submissions,
        s.ingested as f64 / secs.max(1e-9),
        per_job_ms(stats.ingest_time, s.ingested),
    );
    Ok(Ran::Ended)
}

#[derive(clap::Args, Debug)]
pub struct SyncArgs {
    #[command(flatten)]
    pub db: DbArg,
    /// Only this sweep's submissions.
    #[arg(long)]
    pub sweep: Option<String>,
    /// Keep following until every submission has ended.
    #[arg(long)]
    pub wait: bool,
    /// Seconds between looks at Slurm (with --wait).
    #[arg(long, default_value_t = 2.0)]
    pub poll: f64,
    /// A trial lost this many times ends in `error`.
    #[arg(long, default_value_t = 3)]
    pub crash_limit: u32,
    /// Where the report of each sweep this sync finishes goes (report.md and report.html
    /// in `<report-dir>/<sweep>`), as `sweep` writes it.
    #[arg(long, default_value = "reports")]
    pub report_dir: PathBuf,
    /// Do not write those reports.
    #[arg(long)]
    pub no_report: bool,
}

impl SyncArgs {
    /// How the sync follows the submissions, checked.
    pub fn following(&self) -> Result<crate::slurm::Following> {
        if !(self.poll > 0.0 && self.poll.is_finite()) {
            anyhow::bail!("--poll {}: must be a positive number of seconds", self.poll);
        }
        if self.crash_limit == 0 {
            anyhow::bail!("--crash-limit 0: must be at least 1");
        }
        Ok(crate::slurm::Following {
            wait: self.wait,
            poll: Duration::from_secs_f64(self.poll),
            crash_limit: self.crash_limit,
        })
    }
}

/// `coordinator sync`: results of `--no-wait` Slurm sweeps (of `sweep`, or all) into the
/// store at `db`; `after` sees each sweep whose last submission this sync ends.
pub async fn sync(
    db: &Path,
    sweep: Option<&str>,
    how: crate::slurm::Following,
    after: &mut impl AfterSweep,
) -> Result<()> {
    if !db.exists() {
        Store::open_reader(db).await?;
    }
    let store = Store::open_writer(db).await?;
    let r = sync_with(&store, db, sweep, how, after).await;
    closing(store, r).await?.into_result()
}

async fn sync_with(
    store: &Store,
    db: &Path,
    sweep: Option<&str>,
    how: crate::slurm::Following,
    after: &mut impl AfterSweep,
) -> Result<Outcome> {
    let subs = crate::slurm::submissions(store, sweep, true).await?;
    let n_subs = subs.len();
    let synced: BTreeSet<String> = subs.iter().map(|s| s.sweep.clone()).collect();
    let total = store.held_trials(sweep).await?;
    let stop = ctrl_c_flag();
    let mut live = Live::new(total as usize, 0, "task");
    let mut pruners = std::collections::HashMap::new();
    for name in &synced {
        if let Some(p) = stored_pruning(store, name).await? {
            pruners.insert(name.clone(), p.pruner);
        }
    }
    let r = crate::slurm::sync(
        store,
        &crate::slurm::cluster::Slurm,
        subs,
        how,
        &mut live,
        &stop,
        pruners,
    )
    .await;
    live.multi.clear().ok();
    let r = r?;
    eprintln!(
        "synced {} submission(s): {} results ingested, {} errors, {} trials lost; {} submission(s) ended, {} Slurm tasks still queued or running",
        n_subs,
        r.ingested,
        r.errors,
        r.lost,
        r.ended_submissions,
        r.live_tasks
    );
    // The status of the sweeps this sync followed, not of every sweep in the database.
    let st = Store::open_reader(db).await?;
    for name in &synced {
        eprint!("{}", query::status(&st, Some(name)).await?);
    }
    // A sweep whose last submission this sync ended is as finished as `sweep` would have
    // left it in waiting mode: the caller's `after` sees it. (One that is still out on
    // Slurm is seen by the sync that ends it.)
    let mut outcome = Outcome::default();
    for name in &synced {
        if crate::slurm::submissions(store, Some(name), true)
            .await?
            .is_empty()
        {
            after.finished(name).await;
            outcome.add(Outcome::of(store, name).await?);
        }
    }
    Ok(outcome)
}

fn per_job_ms(d: Duration, n: usize) -> f64 {
    d.as_secs_f64() * 1e3 / n.max(1) as f64
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_eta_comes_from_measured_step_rates() {
        let t0 = Instant::now();
        let mut r = Rates::default();
        assert_eq!(r.update(0, 0, 1000, t0), None, "no rate from one report");
        assert_eq!(r.eta(3), None);
        // 100 steps in 1 s: 100 steps/s; 900 left here and 3 queued jobs of 1,000.
        let rate = r.update(0, 100, 1000, t0 + Duration::from_secs(1)).unwrap();
        assert!((rate - 100.0).abs() < 1e-9);
        let eta = r.eta(3).unwrap().as_secs_f64();
        assert!((eta - 39.0).abs() < 1e-6, "{eta}");
        // A second worker at 50 steps/s shares the queue.
        r.update(1, 0, 1000, t0);
        r.update(1, 50, 1000, t0 + Duration::from_secs(1));
        let eta = r.eta(3).unwrap().as_secs_f64();
        assert!(
            (eta - (900.0 + 950.0 + 3000.0) / 150.0).abs() < 1e-6,
            "{eta}"
        );
        // A finished job leaves the rates; a new job on the worker starts afresh.
        r.finished(1);
        assert_eq!(r.update(0, 5, 2000, t0 + Duration::from_secs(2)), None);
        assert_eq!(human(Duration::from_secs(59)), "59s");
        assert_eq!(human(Duration::from_secs(200)), "3m 20s");
        assert_eq!(human(Duration::from_secs(7300)), "2h 01m");
    }
}
