//! Learning on a step budget, asserted so that it holds on any x86 CPU.
//!
//! Training is bit-identical per instruction set only: the AVX-512 and the AVX2 GEMM kernels
//! add in different orders, so after thousands of steps two machines follow different
//! trajectories, as two seeds do. A learning test therefore asserts only what every
//! trajectory of its budget reaches, with margins read off the spread over seeds
//! (`learning_holds_over_seeds` below, figures in BENCHMARKS.md "Learning tests"):
//!
//! - the basic-category F1 on held-out descriptions (and, for the Transformer, on new
//!   observations) above that of a constant "always true" predictor on the same pairs,
//!   averaged over the test sets and the evaluations at 3/4 of the budget and at its end,
//!   since one evaluation of a small Transformer swings by ±0.2× and more;
//! - for the LSTM, also the training loss of the last quarter of the steps well below the
//!   constant predictor's (ln 2 at half positives), which no model that learned nothing
//!   reaches. A small Transformer's loss at this budget (0.88–0.99 of ln 2 over the seeds)
//!   leaves no room for such a bound, so its test asserts the F1 alone.
//!
//! The same check is shown to reject runs whose learning is switched off (lr ≈ 0).

use groundlab_shared::run::{RunResult, RunSpec, TestSetResult};
use groundlab_shared::spec::{Arch, DataConfig, DescrCategory, ModelConfig};
use groundlab_tests::Scratch;
use groundlab_worker::models::kernels;
use groundlab_worker::train::{train, Quiet};

/// A learning run: B = 64, half the pairs positive (to learn quickly), evaluations at three
/// quarters of the budget and at its end, with 50 samples per description.
fn learning_spec(name: &str, model: ModelConfig, steps: usize, lr: f64, seed: u64) -> Run {
    let dir = Scratch::new("groundlab-learning-tests", name);
    let mut s: RunSpec = toml::from_str(&format!(
        "[model]\narch = \"{}\"\nhidden = 8\nlayers = 1\n",
        model.arch.name()
    ))
    .unwrap();
    s.model = model;
    s.data = DataConfig {
        min_positives: 2,
        obs_test_traces: 400,
        hard_negatives_per_description: 30,
        ..Default::default()
    };
    s.data_cache = std::env::temp_dir().join("groundlab-train-tests/data");
    s.out_dir = dir.to_path_buf();
    s.seed = seed;
    s.steps = steps;
    s.batch_size = 64;
    s.eval_every = steps * 3 / 4;
    s.checkpoint_every = 0;
    s.log_every = steps / 4;
    s.lr = lr;
    s.positive_ratio = 0.5;
    s.eval.test_size = 50;
    s.eval.obs_test = false;
    s.eval.obs_test_size = 50;
    s.eval.hard_negatives = false;
    s.eval.batch_size = 512;
    Run { spec: s, _dir: dir }
}

struct Run {
    spec: RunSpec,
    _dir: Scratch,
}

/// One of the two learning tests: a model, its budget, and the bounds its runs meet.
struct Case {
    name: &'static str,
    model: ModelConfig,
    steps: usize,
    lr: f64,
    obs_test: bool,
    bounds: Bounds,
}

/// What a run that learned reaches at the case's budget on every trajectory measured
/// (BENCHMARKS.md "Learning tests": the worst over the seeds, with room to spare), and a
/// run whose learning is switched off does not.
#[derive(Clone, Copy, Debug)]
struct Bounds {
    /// The last quarter's mean training loss is at most this share of the constant
    /// predictor's. `None` where the measured spread leaves no room for a bound.
    tail_loss_share: Option<f64>,
    /// The basic F1 over the always-true predictor's, averaged over the test sets and the
    /// evaluations after the budget's midpoint (at 3/4 and at the end), is at least this.
    f1_ratio: f64,
}

/// An LSTM 32/1 for 1,200 steps at lr 3e-3.
fn lstm() -> Case {
    Case {
        name: "lstm",
        model: ModelConfig::new(Arch::LstmFlat, 32, 1, 1),
        steps: 1200,
        lr: 3e-3,
        obs_test: false,
        // Measured over 8 seeds (AVX2): loss share 0.68–0.72, F1 ratio 1.93–2.34; with
        // learning off 1.01 and 0.92.
        bounds: Bounds {
            tail_loss_share: Some(0.85),
            f1_ratio: 1.5,
        },
    }
}

/// A UT 64/1/4 for 3,000 steps at lr 1e-3. At this scale a Transformer learns far more
/// slowly than the LSTM (docs/perf-history.md, "Small Transformers"): h = 32 needs about three
/// times the steps, so the test uses h = 64. The new-observation test set (training
/// descriptions on fresh traces) is checked too.
fn ut() -> Case {
    Case {
        name: "ut",
        model: ModelConfig::new(Arch::TransformerUt, 64, 1, 4),
        steps: 3000,
        lr: 1e-3,
        obs_test: true,
        // Measured over 6 seeds (AVX2): F1 ratio 1.19–1.54; with learning off ≤ 1. The loss
        // share, 0.88–0.99 of the constant predictor's, leaves no room for a bound: at
        // this budget a small Transformer has only just left the loss plateau.
        bounds: Bounds {
            tail_loss_share: None,
            f1_ratio: 1.1,
        },
    }
}

/// What a learning check reads off a run.
#[derive(Debug)]
struct Evidence {
    /// The mean training loss of the last window (the last quarter of the steps) over the
    /// constant predictor's (the entropy of the positive share: ln 2 at half positives).
    tail_loss_share: f64,
    /// Per test set: its basic F1 over the always-true predictor's, per evaluation of the
    /// last half (in step order), and their mean.
    f1_ratios: Vec<(String, Vec<f64>, f64)>,
    /// The mean of all of those ratios: what the bound applies to.
    f1_ratio: f64,
}

/// The basic-category F1 of a test set over that of a constant "always true" predictor on
/// the same descriptions and samples (2p / (1 + p) per description, p its positive share).
fn basic_ratio(set: &TestSetResult) -> f64 {
    let constant: Vec<f64> = set
        .descriptions
        .iter()
        .filter(|m| m.category == DescrCategory::Basic)
        .map(|m| {
            let p = m.n_pos as f64 / (m.n_pos + m.n_neg) as f64;
            2.0 * p / (1.0 + p)
        })
        .collect();
    assert!(!constant.is_empty(), "{}: no basic description", set.name);
    set.by_group["basic"] / (constant.iter().sum::<f64>() / constant.len() as f64)
}

fn evidence(spec: &RunSpec, r: &RunResult) -> Evidence {
    let p = spec.positive_ratio;
    let constant_loss = -(p * p.ln() + (1.0 - p) * (1.0 - p).ln());
    let tail = r.curve.last().expect("a training curve").loss;
    let late: Vec<_> = r.evals.iter().filter(|e| 2 * e.step > spec.steps).collect();
    assert!(!late.is_empty(), "no evaluation in the last half");
    let names: Vec<String> = late[0].test_sets.iter().map(|t| t.name.clone()).collect();
    let f1_ratios: Vec<(String, Vec<f64>, f64)> = names
        .into_iter()
        .map(|name| {
            let v: Vec<f64> = late
                .iter()
                .map(|e| basic_ratio(e.test_sets.iter().find(|t| t.name == name).unwrap()))
                .collect();
            let mean = v.iter().sum::<f64>() / v.len() as f64;
            (name, v, mean)
        })
        .collect();
    let all: Vec<f64> = f1_ratios.iter().flat_map(|r| r.1.clone()).collect();
    Evidence {
        tail_loss_share: tail / constant_loss,
        f1_ratio: all.iter().sum::<f64>() / all.len() as f64,
        f1_ratios,
    }
}

/// `Ok` where the run meets every bound, else what it missed.
fn check(e: &Evidence, b: &Bounds) -> Result<(), String> {
    let mut missed = Vec::new();
    if let Some(b) = b.tail_loss_share {
        if e.tail_loss_share.is_nan() || e.tail_loss_share > b {
            missed.push(format!(
                "last-quarter training loss {:.3} × the constant predictor's (bound {b})",
                e.tail_loss_share
            ));
        }
    }
    if e.f1_ratio.is_nan() || e.f1_ratio < b.f1_ratio {
        missed.push(format!(
            "basic F1 {:.3} × always-true's over the late evaluations (bound {})",
            e.f1_ratio, b.f1_ratio
        ));
    }
    if missed.is_empty() {
        Ok(())
    } else {
        Err(missed.join("; "))
    }
}

/// Runs a case at a seed and learning rate; returns its evidence.
fn run_case(c: &Case, seed: u64, lr: f64, steps: usize) -> Evidence {
    let mut s = learning_spec(
        &format!("{}-s{seed}-lr{lr:e}-{steps}", c.name),
        c.model.clone(),
        steps,
        lr,
        seed,
    );
    s.spec.eval.obs_test = c.obs_test;
    let r = train(&s.spec, false, &mut Quiet).unwrap();
    let e = evidence(&s.spec, &r);
    eprintln!(
        "{} seed {seed} lr {lr:e} ({}): loss share {:.3}, basic F1 / always-true {:.3}: {}",
        c.name,
        kernels::isa(),
        e.tail_loss_share,
        e.f1_ratio,
        e.f1_ratios
            .iter()
            .map(|(n, v, m)| format!("{n} {m:.3} {v:.3?}"))
            .collect::<Vec<_>>()
            .join(", ")
    );
    e
}

fn learns(c: Case) {
    let e = run_case(&c, 0, c.lr, c.steps);
    if let Err(m) = check(&e, &c.bounds) {
        panic!("{} did not learn: {m}", c.name);
    }
}

/// The check rejects a run whose learning is switched off (lr 1e-12: the model stays at
/// its initialisation); a quarter of the budget is enough to show it.
fn does_not_learn_without_updates(c: Case) {
    let e = run_case(&c, 0, 1e-12, c.steps / 4);
    assert!(
        check(&e, &c.bounds).is_err(),
        "{}: a run without learning passes the check: {e:?}",
        c.name
    );
}

#[test]
fn a_small_lstm_learns() {
    learns(lstm());
}

#[test]
fn a_small_transformer_learns() {
    learns(ut());
}

#[test]
fn the_learning_checks_reject_a_model_that_does_not_learn() {
    does_not_learn_without_updates(lstm());
    does_not_learn_without_updates(ut());
}

/// The study behind the bounds (not run by `cargo test`: about 40 minutes on 2 cores):
/// every case at `GROUNDLAB_LEARNING_SEEDS` seeds (default 8; `A..B` for a range) meets its bounds, and at its
/// full budget with learning switched off misses them. Each line printed is one run;
/// BENCHMARKS.md "Learning tests" has the spread on both instruction sets
/// (`scripts/learning-both-isas.sh`).
#[test]
#[ignore = "a study: cargo test -p groundlab-worker --test learning -- --ignored"]
fn learning_holds_over_seeds() {
    // `N` (seeds 0..N) or `A..B`; GROUNDLAB_LEARNING_CASES: `lstm`, `ut` or both (default).
    let seeds = std::env::var("GROUNDLAB_LEARNING_SEEDS").unwrap_or_else(|_| "8".into());
    let seeds: std::ops::Range<u64> = match seeds.split_once("..") {
        Some((a, b)) => a.parse().expect("seeds: A..B")..b.parse().expect("seeds: A..B"),
        None => 0..seeds.parse().expect("GROUNDLAB_LEARNING_SEEDS: N or A..B"),
    };
    let only = std::env::var("GROUNDLAB_LEARNING_CASES").unwrap_or_default();
    let mut failures = Vec::new();
    for c in [lstm(), ut()] {
        if !only.is_empty() && !only.split(',').any(|n| n == c.name) {
            continue;
        }
        let mut least = (f64::INFINITY, f64::NEG_INFINITY);
        for seed in seeds.clone() {
            let e = run_case(&c, seed, c.lr, c.steps);
            least.0 = least.0.min(e.f1_ratio);
            least.1 = least.1.max(e.tail_loss_share);
            if let Err(m) = check(&e, &c.bounds) {
                failures.push(format!("{} seed {seed}: {m}", c.name));
            }
        }
        eprintln!(
            "{} ({}): over seeds {seeds:?} the least F1 ratio {:.3} (bound {}), the largest loss share {:.3} (bound {:?})",
            c.name,
            kernels::isa(),
            least.0,
            c.bounds.f1_ratio,
            least.1,
            c.bounds.tail_loss_share
        );
        let e = run_case(&c, 0, 1e-12, c.steps);
        if check(&e, &c.bounds).is_ok() {
            failures.push(format!("{}: passes without learning: {e:?}", c.name));
        }
    }
    assert!(failures.is_empty(), "{failures:#?}");
}
