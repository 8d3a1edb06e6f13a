//! Compute estimates before a sweep starts (`sweep --dry-run`) and while it runs
//! (`status`): core-hours (CPU jobs: seconds × compute threads per worker) and GPU-hours
//! (CUDA jobs: one GPU each), from timing probes measured on this machine (`worker check
//! probe`, one per distinct model shape and workload, kept in the database per machine).
//!
//! The arithmetic is pure and tested on made-up probes. A probe times one worker alone:
//! workers that share the memory bus of a busy machine run somewhat slower, so the figures
//! are a floor, not a promise.

use crate::grid::Grid;
use crate::prune::PruneConfig;
use groundlab_shared::run::{Probe, RunSpec};
use std::collections::{BTreeMap, HashMap};

/// This machine as probes are filed under: its host name and CPU (model name, family and
/// model: a host whose VM moves to another CPU kind gets probed again).
pub fn machine() -> String {
    let host = std::fs::read_to_string("/proc/sys/kernel/hostname")
        .map(|h| h.trim().to_string())
        .unwrap_or_else(|_| "unknown-host".into());
    format!("{host} ({})", groundlab_shared::machine::cpu_model())
}

/// What a job's step and evaluation rates depend on.
pub fn shape_key(spec: &RunSpec, threads: usize) -> String {
    let m = &spec.model;
    let device = if spec.wants_cuda() { "cuda" } else { "cpu" };
    format!(
        "{} h{} L{} k{} B{} eval-B{} {device} threads {threads}",
        m.arch.name(),
        m.hidden,
        m.layers,
        m.heads,
        spec.batch_size,
        spec.eval.batch_size,
    )
}

/// What the size of a job's evaluations depends on: its data and evaluation specs, and the
/// M of a rung evaluation.
pub fn workload_key(spec: &RunSpec, rung_test_size: Option<usize>) -> String {
    serde_json::json!({
        "data": spec.data,
        "eval": spec.eval,
        "rung_test_size": rung_test_size.map(|m| m.min(spec.eval.test_size)),
    })
    .to_string()
}

/// The probe a job needs: (shape, workload).
pub fn probe_key(spec: &RunSpec, threads: usize, prune: Option<&PruneConfig>) -> (String, String) {
    (
        shape_key(spec, threads),
        workload_key(spec, prune.map(|p| p.test_size)),
    )
}

/// Evaluations a run makes in its first `steps` steps: at every multiple of `eval_every`,
/// and after its last step (`to_end`).
fn evals_within(spec: &RunSpec, steps: usize, to_end: bool) -> usize {
    let at = steps / spec.eval_every;
    if to_end && !steps.is_multiple_of(spec.eval_every) {
        at + 1
    } else {
        at
    }
}

/// Seconds of one job: training `steps` steps, its evaluations, and `rungs` rung
/// evaluations.
fn seconds(spec: &RunSpec, p: &Probe, steps: usize, to_end: bool, rungs: f64) -> f64 {
    let train = steps as f64 * p.train_ms;
    let evals = evals_within(spec, steps, to_end) as f64 * p.eval_pairs as f64;
    let rung = rungs * p.rung_pairs.unwrap_or(0) as f64;
    (train + (evals + rung) * p.eval_ms_per_pair) / 1e3
}

/// The expected seconds of one job of a pruned grid whose group holds `n` configurations:
/// it trains each segment between rungs with the chance that its configuration gets there
/// (the share of the group the rule is expected to promote:
/// [`PruneConfig::expected_survivors`]).
fn pruned_seconds(spec: &RunSpec, p: &Probe, cfg: &PruneConfig, n: usize) -> (f64, f64) {
    let surv = cfg.expected_survivors(n);
    let share = |k: usize| surv[k] as f64 / n.max(1) as f64;
    let mut secs = 0.0;
    let mut steps = 0.0;
    let mut prev = 0;
    for (k, &r) in cfg.rungs.iter().enumerate() {
        let seg = r.min(spec.steps) - prev;
        // Training and the regular evaluations of the segment, and the rung evaluation.
        let s = seconds(spec, p, r, false, 1.0) - seconds(spec, p, prev, false, 0.0);
        secs += share(k) * s;
        steps += share(k) * seg as f64;
        prev = r;
    }
    let last = cfg.rungs.len();
    let s = seconds(spec, p, spec.steps, true, 0.0) - seconds(spec, p, prev, false, 0.0);
    secs += share(last) * s;
    steps += share(last) * (spec.steps - prev) as f64;
    (secs, steps)
}

/// A grid's estimate.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Estimate {
    pub jobs: usize,
    pub steps: f64,
    /// CPU jobs: seconds × threads / 3600.
    pub core_hours: f64,
    /// CUDA jobs: seconds / 3600 (one GPU each).
    pub gpu_hours: f64,
    /// The same with the grid's pruning, as expected.
    pub pruned: Option<(f64, f64, f64)>,
    /// The grid's pruning stops only on evidence: the rule's top goes on, and so may the
    /// ties, so `pruned` is the least it costs.
    pub pruned_at_least: bool,
    /// Shapes without a probe (not estimated), with why.
    pub missing: BTreeMap<String, String>,
    /// Jobs left out for lack of a probe.
    pub unestimated: usize,
}

/// The estimate of `jobs` (all of a grid's, or those still to run) from `probes` keyed by
/// [`probe_key`]; `threads` per worker; `failed`: why a probe is missing.
pub fn estimate<'a>(
    grid: &Grid,
    jobs: impl Iterator<Item = &'a crate::grid::Job>,
    probes: &HashMap<(String, String), Probe>,
    threads: usize,
    failed: &HashMap<String, String>,
) -> Estimate {
    let prune = grid.prune.as_ref();
    // Configurations per group, for the share the rule is expected to keep.
    let mut per_group: HashMap<String, std::collections::HashSet<String>> = HashMap::new();
    for j in grid.pruned_jobs() {
        per_group
            .entry(j.group_key)
            .or_default()
            .insert(j.config_key);
    }
    let group_of: HashMap<String, usize> = grid
        .pruned_jobs()
        .into_iter()
        .map(|j| {
            let n = per_group[&j.group_key].len();
            (j.id, n)
        })
        .collect();
    let mut e = Estimate::default();
    let mut pruned = (0.0, 0.0, 0.0);
    for job in jobs {
        let spec = &job.spec;
        e.jobs += 1;
        let key = probe_key(spec, threads, prune);
        let Some(p) = probes.get(&key) else {
            e.unestimated += 1;
            e.missing.entry(key.0.clone()).or_insert_with(|| {
                failed
                    .get(&key.0)
                    .cloned()
                    .unwrap_or_else(|| "not probed".into())
            });
            continue;
        };
        let per_hour = |secs: f64| {
            if spec.wants_cuda() {
                (0.0, secs / 3600.0)
            } else {
                (secs * threads as f64 / 3600.0, 0.0)
            }
        };
        let full = seconds(spec, p, spec.steps, true, 0.0);
        let (c, g) = per_hour(full);
        e.core_hours += c;
        e.gpu_hours += g;
        e.steps += spec.steps as f64;
        if let Some(cfg) = prune {
            let n = group_of.get(&job.id).copied().unwrap_or(1);
            let (secs, steps) = pruned_seconds(spec, p, cfg, n);
            let (c, g) = per_hour(secs);
            pruned.0 += steps;
            pruned.1 += c;
            pruned.2 += g;
        }
    }
    if let Some(cfg) = prune {
        e.pruned = Some(pruned);
        e.pruned_at_least = cfg.evidence.is_some();
    }
    e
}

/// Hours to two significant figures below 1 (a small sweep's 0.0021), fewer above.
/// What the jobs without a result still cost (`status`): each from the step it reached
/// (`done`: the steps it trained, where the store knows them) to its end, at the probe of
/// its shape measured on this machine with any thread count (the first found, from 1 up).
/// Returns (core-hours, GPU-hours, jobs estimated, jobs without a probe).
pub fn remaining(
    grid: &Grid,
    jobs: &[(&crate::grid::Job, usize)],
    probes: &HashMap<(String, String), Probe>,
) -> (f64, f64, usize, usize) {
    let (mut core, mut gpu, mut n, mut missing) = (0.0, 0.0, 0, 0);
    for (job, done) in jobs {
        let spec = &job.spec;
        let found = (1..=256).find_map(|t| {
            probes
                .get(&probe_key(spec, t, grid.prune.as_ref()))
                .map(|p| (t, p))
        });
        let Some((threads, p)) = found else {
            missing += 1;
            continue;
        };
        let secs = if *done >= spec.steps {
            0.0
        } else {
            seconds(spec, p, spec.steps, true, 0.0) - seconds(spec, p, *done, false, 0.0)
        };
        if spec.wants_cuda() {
            gpu += secs / 3600.0;
        } else {
            core += secs * threads as f64 / 3600.0;
        }
        n += 1;
    }
    (core, gpu, n, missing)
}

/// [`remaining`] in words, for `status`.
pub fn describe_remaining(r: (f64, f64, usize, usize), pruned: bool) -> String {
    let (core, gpu, n, missing) = r;
    if n == 0 && missing == 0 {
        return String::new();
    }
    if n == 0 {
        return format!("remaining compute: not estimated ({missing} jobs to run, no timing probe of this machine for their shapes: `coordinator sweep GRID --dry-run` measures them)");
    }
    let mut s = format!(
        "remaining compute: {}about {} core-hours",
        if pruned { "at most " } else { "" },
        hours(core)
    );
    if gpu > 0.0 {
        s.push_str(&format!(" and {} GPU-hours", hours(gpu)));
    }
    s.push_str(&format!(" for {n} jobs"));
    if pruned {
        s.push_str(" if every one trains to its end (the pruning stops most)");
    }
    if missing > 0 {
        s.push_str(&format!("; {missing} more without a probe of this machine"));
    }
    s
}

pub fn hours(h: f64) -> String {
    if h >= 100.0 {
        format!("{h:.0}")
    } else if h >= 1.0 {
        format!("{h:.1}")
    } else if h > 0.0 {
        let decimals = (1 - h.log10().floor() as i32).clamp(2, 8) as usize;
        format!("{h:.decimals$}")
    } else {
        "0".into()
    }
}

fn big(n: f64) -> String {
    if n >= 1e6 {
        format!("{:.1} M", n / 1e6)
    } else if n >= 1e3 {
        format!("{:.1} k", n / 1e3)
    } else {
        format!("{n:.0}")
    }
}

/// The estimate in words: `estimated compute: N core-hours (and M GPU-hours) for J jobs,
/// S steps`, the wall time on `cores` cores (CPU workers × their threads; 0: not said),
/// with pruning what it is expected to save, and what could not be estimated.
pub fn describe(e: &Estimate, cores: usize) -> Vec<String> {
    let mut out = Vec::new();
    let est = e.jobs - e.unestimated;
    let mut line = format!("estimated compute: {} core-hours", hours(e.core_hours));
    if e.gpu_hours > 0.0 {
        line.push_str(&format!(" and {} GPU-hours", hours(e.gpu_hours)));
    }
    line.push_str(&format!(" for {est} jobs, {} steps", big(e.steps)));
    if e.core_hours > 0.0 && cores > 0 {
        line.push_str(&format!(
            " (about {} h of wall time on {cores} cores)",
            hours(e.core_hours / cores as f64)
        ));
    }
    out.push(line);
    if let Some((steps, c, g)) = e.pruned {
        let share = if e.steps > 0.0 {
            100.0 * steps / e.steps
        } else {
            0.0
        };
        let mut l = format!(
            "  with its pruning, as the rule is expected to promote: {}{} core-hours",
            if e.pruned_at_least { "at least " } else { "" },
            hours(c)
        );
        if g > 0.0 {
            l.push_str(&format!(" and {} GPU-hours", hours(g)));
        }
        l.push_str(&format!(
            ", {} steps ({share:.0} % of the steps); the sweep's own count depends on the scores{}",
            big(steps),
            if e.pruned_at_least {
                " (with evidence, ties go on too)"
            } else {
                ""
            }
        ));
        out.push(l);
    }
    const LISTED: usize = 5;
    for (shape, why) in e.missing.iter().take(LISTED) {
        out.push(format!("  not estimated: {shape}: {why}"));
    }
    if e.missing.len() > LISTED {
        out.push(format!(
            "  … and {} more shapes not estimated ({} jobs in all)",
            e.missing.len() - LISTED,
            e.unestimated
        ));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::grid::Placement;
    use std::path::Path;

    fn grid(extra: &str) -> Grid {
        let text = format!(
            "name = \"e\"\n[grid]\narchs = [\"lstm_flat\"]\nlrs = [1e-3, 1e-4, 1e-5]\nseeds = 2\nconditions = [{{ hidden = 8, layers = 1 }}]\n[fixed]\nsteps = 1000\neval_every = 400\n{extra}"
        );
        let place = Placement {
            runs_dir: "runs".into(),
            data_cache: "data".into(),
        };
        Grid::parse("e.toml", &text, Path::new("e.toml"), &place).unwrap()
    }

    fn probe() -> Probe {
        Probe {
            train_ms: 100.0,
            eval_ms_per_pair: 0.01,
            eval_pairs: 100_000,
            rung_pairs: Some(10_000),
            params: 1,
            compute: "cpu avx2+fma".into(),
        }
    }

    #[test]
    fn a_grid_costs_its_steps_and_evaluations_at_the_probed_rates() {
        let g = grid("");
        let mut probes = HashMap::new();
        probes.insert(probe_key(&g.jobs[0].spec, 2, None), probe());
        let e = estimate(&g, g.jobs.iter(), &probes, 2, &HashMap::new());
        // Per job: 1000 steps × 0.1 s = 100 s; evaluations at 400, 800 and the end:
        // 3 × 100,000 pairs × 0.01 ms = 3 s. Six jobs, two threads each.
        let per_job = 103.0;
        assert_eq!((e.jobs, e.unestimated, e.steps), (6, 0, 6000.0));
        assert!(
            (e.core_hours - 6.0 * per_job * 2.0 / 3600.0).abs() < 1e-9,
            "{e:?}"
        );
        assert_eq!(e.gpu_hours, 0.0);
        assert!(e.pruned.is_none());
        let words = describe(&e, 2).join("\n");
        assert!(words.contains("estimated compute: 0.34 core-hours for 6 jobs, 6.0 k steps (about 0.17 h of wall time on 2 cores)"), "{words}");
        // A shape without a probe is named, not guessed.
        let e = estimate(&g, g.jobs.iter(), &HashMap::new(), 2, &HashMap::new());
        assert_eq!((e.unestimated, e.core_hours), (6, 0.0));
        assert!(describe(&e, 2).join("\n").contains(
            "not estimated: lstm_flat h8 L1 k8 B512 eval-B512 cpu threads 2: not probed"
        ));
    }

    #[test]
    fn pruning_costs_each_segment_with_the_share_expected_to_reach_it() {
        let g = grid("[prune]\nmethod = \"asha\"\nrungs = [200]\nkeep = 0.33\n");
        let mut probes = HashMap::new();
        probes.insert(probe_key(&g.jobs[0].spec, 1, g.prune.as_ref()), probe());
        let e = estimate(&g, g.jobs.iter(), &probes, 1, &HashMap::new());
        let (steps, core, _) = e.pruned.unwrap();
        // Three configurations: all train 200 steps and a rung evaluation (10,000 pairs);
        // one (a third) trains on to 1000 with its three evaluations.
        assert!(
            (steps - 6.0 * (200.0 + 800.0 / 3.0)).abs() < 1e-9,
            "{steps}"
        );
        let per_job = 20.0 + 0.1 + (80.0 + 3.0) / 3.0;
        assert!((core - 6.0 * per_job / 3600.0).abs() < 1e-9, "{core}");
        let words = describe(&e, 1).join("\n");
        assert!(
            words.contains("with its pruning, as the rule is expected to promote"),
            "{words}"
        );
        assert!(words.contains("(47 % of the steps)"), "{words}");
    }

    #[test]
    fn what_remains_is_costed_from_where_each_job_stopped_at_any_thread_count() {
        let g = grid("");
        let mut probes = HashMap::new();
        // Probed with 3 threads only: found, and counted at 3 cores.
        probes.insert(probe_key(&g.jobs[0].spec, 3, None), probe());
        let left: Vec<(&crate::grid::Job, usize)> =
            vec![(&g.jobs[0], 0), (&g.jobs[1], 600), (&g.jobs[2], 5000)];
        let r = remaining(&g, &left, &probes);
        // 103 s from the start; from step 600: 40 s of training and the evaluations at
        // 800 and the end (2 s); past its end: nothing.
        assert!((r.0 - (103.0 + 42.0) * 3.0 / 3600.0).abs() < 1e-9, "{r:?}");
        assert_eq!((r.1, r.2, r.3), (0.0, 3, 0));
        assert_eq!(
            describe_remaining(r, false),
            "remaining compute: about 0.12 core-hours for 3 jobs"
        );
        let none = remaining(&g, &left, &HashMap::new());
        assert!(describe_remaining(none, true)
            .starts_with("remaining compute: not estimated (3 jobs to run"));
        assert_eq!(describe_remaining(remaining(&g, &[], &probes), false), "");
    }

    #[test]
    fn cuda_jobs_cost_gpu_hours() {
        let g = grid("device = \"cuda\"\n");
        let mut probes = HashMap::new();
        probes.insert(probe_key(&g.jobs[0].spec, 4, None), probe());
        let e = estimate(&g, g.jobs.iter(), &probes, 4, &HashMap::new());
        assert_eq!(e.core_hours, 0.0);
        assert!((e.gpu_hours - 6.0 * 103.0 / 3600.0).abs() < 1e-9);
        assert!(describe(&e, 0)
            .join("\n")
            .contains("0 core-hours and 0.17 GPU-hours"));
    }
}
