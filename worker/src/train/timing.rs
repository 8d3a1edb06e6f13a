//! Timing a training step on any device: the batch the benchmarks use (random, with the
//! real shapes and value ranges, T = 30, N = 3, S = 8; made on the host from a fixed seed),
//! and the median step time of forward (train mode) + BCE + backward + Adam, each step
//! ended by a device synchronisation. `cargo bench --bench train_step` (CPU, with phase
//! and GEMM accounting) and `worker check step-time` (any device: scripts/gpu-check.sh)
//! time the same step on the same batch as the PyTorch twin's `torch_train_step.py`.

use crate::models::kernels::on_pool;
use crate::models::params::named;
use crate::models::{bce_loss, Mode, Model};
use crate::rng::{Seeded, Source};
use crate::train::adam::Adam;
use candle_core::{Device, Tensor};
use groundlab_shared::spec::ModelConfig;
use std::time::Instant;

/// A batch of `b` random pairs (`objs`, `body`, `descr`, labels with 10 % positives) for a
/// vocabulary of `v` words, on `dev`.
pub fn synthetic(
    b: usize,
    v: usize,
    dev: &Device,
) -> candle_core::Result<(Tensor, Tensor, Tensor, Tensor)> {
    let mut r = Seeded::new(1, 0);
    let mut objs = vec![0f32; b * 30 * 3 * 39];
    for chunk in objs.chunks_mut(39) {
        chunk[r.index(32)] = 1.0;
        chunk[32] = r.range(-1.2, 1.2) as f32;
        chunk[33] = r.range(-1.2, 1.2) as f32;
        chunk[34] = r.range(0.2, 0.3) as f32;
        for c in &mut chunk[35..38] {
            *c = r.uniform() as f32;
        }
        chunk[38] = if r.bernoulli(0.2) { 1.0 } else { -1.0 };
    }
    let body: Vec<f32> = (0..b * 30)
        .flat_map(|_| {
            [
                r.range(-1.2, 1.2) as f32,
                r.range(-1.2, 1.2) as f32,
                if r.bernoulli(0.5) { 1.0 } else { -1.0 },
            ]
        })
        .collect();
    let mut descr = vec![0f32; b * 8 * v];
    for i in 0..b {
        for k in 0..3 + r.index(6) {
            descr[(i * 8 + k) * v + 1 + r.index(v - 1)] = 1.0;
        }
    }
    let labels: Vec<f32> = (0..b)
        .map(|_| if r.bernoulli(0.1) { 1.0 } else { 0.0 })
        .collect();
    Ok((
        Tensor::from_vec(objs, (b, 30, 3, 39), dev)?,
        Tensor::from_vec(body, (b, 30, 1, 3), dev)?,
        Tensor::from_vec(descr, (b, 8, v), dev)?,
        Tensor::from_vec(labels, b, dev)?,
    ))
}

/// Step times of a training run of `cfg` at batch `batch` on `dev`, in milliseconds,
/// sorted; `warmup` untimed steps first.
#[derive(Clone, Debug)]
pub struct StepTimes {
    pub sorted_ms: Vec<f64>,
    pub params: usize,
}

impl StepTimes {
    pub fn median(&self) -> f64 {
        self.sorted_ms[self.sorted_ms.len() / 2]
    }
}

/// Times `steps` training steps (after `warmup`) of a fresh `cfg` model on `dev`.
pub fn train_steps(
    cfg: &ModelConfig,
    batch: usize,
    steps: usize,
    warmup: usize,
    dev: &Device,
) -> anyhow::Result<StepTimes> {
    anyhow::ensure!(steps > 0, "time at least one step");
    let model = Model::new(cfg, 0, dev)?;
    let (objs, body, descr, y) = synthetic(batch, cfg.vocab_size, dev)?;
    let mut opt = Adam::new(named(&model.varmap), 1e-4)?;
    let mut rng = Seeded::new(7, 0);
    let mut step = || -> candle_core::Result<()> {
        let p = model.forward(&objs, &body, &descr, &mut Mode::Train(&mut rng))?;
        let loss = bce_loss(&p, &y)?;
        let grads = crate::models::backward(&loss)?;
        opt.step(&grads)?;
        dev.synchronize()
    };
    // On a pool thread, as training runs its steps (`kernels::on_pool`).
    for _ in 0..warmup {
        on_pool(&mut step)?;
    }
    let mut sorted_ms = Vec::with_capacity(steps);
    for _ in 0..steps {
        let t = Instant::now();
        on_pool(&mut step)?;
        sorted_ms.push(t.elapsed().as_secs_f64() * 1e3);
    }
    sorted_ms.sort_by(f64::total_cmp);
    Ok(StepTimes {
        sorted_ms,
        params: model.parameter_count(),
    })
}

pub use groundlab_shared::run::Probe;

/// Measures a [`Probe`] of `spec` on this machine: `steps` timed training steps on the
/// benchmarks' batch at the spec's size, and one real evaluation of the run's own dataset
/// shrunk to about 2,000 pairs (M scaled down). Generates the run's dataset into its cache if it is missing, as
/// the run itself would.
pub fn probe(
    spec: &groundlab_shared::run::RunSpec,
    rung_test_size: Option<usize>,
    steps: usize,
    warmup: usize,
) -> anyhow::Result<Probe> {
    use crate::grammar::Vocab;
    let dev = crate::models::device(&spec.device)?;
    let t = train_steps(&spec.model, spec.batch_size, steps, warmup, &dev)?;
    let ds = super::dataset_for(spec)?;
    let vocab = Vocab::new(spec.data.vocab);
    let sampler = crate::data::Sampler::new(&ds, &vocab, 0.5, 0);
    let one_hot = sampler.one_hot();
    let evaluator = |e: &groundlab_shared::run::EvalSpec| {
        super::eval::Evaluator {
            ds: &ds,
            spec: e,
            one_hot: &one_hot,
            vocab_size: vocab.size(),
            device: &dev,
        }
        .pairs()
    };
    let eval_pairs = evaluator(&spec.eval);
    let rung_pairs = rung_test_size.map(|m| {
        evaluator(&groundlab_shared::run::EvalSpec {
            test_size: m.min(spec.eval.test_size),
            obs_test: false,
            hard_negatives: false,
            ..spec.eval.clone()
        })
    });
    // A real evaluation of about 2,000 pairs (its own paths: traces shared between pairs,
    // summaries reused), timed once warm: at the paper's M a tenth would be 300,000.
    let per_pair = |e: &groundlab_shared::run::EvalSpec| evaluator(e).max(1) as f64;
    let shrink = (2048.0 / per_pair(&spec.eval)).min(1.0);
    let small = groundlab_shared::run::EvalSpec {
        test_size: ((spec.eval.test_size as f64 * shrink) as usize).max(1),
        obs_test_size: ((spec.eval.obs_test_size as f64 * shrink) as usize).max(1),
        ..spec.eval.clone()
    };
    let model = Model::new(&spec.model, 0, &dev)?;
    let e = super::eval::Evaluator {
        ds: &ds,
        spec: &small,
        one_hot: &one_hot,
        vocab_size: vocab.size(),
        device: &dev,
    };
    let pairs = e.pairs().max(1);
    e.evaluate(&model, &spec.data.split)?;
    let t0 = Instant::now();
    e.evaluate(&model, &spec.data.split)?;
    let eval_ms_per_pair = t0.elapsed().as_secs_f64() * 1e3 / pairs as f64;
    Ok(Probe {
        train_ms: t.median(),
        eval_ms_per_pair,
        eval_pairs,
        rung_pairs,
        params: t.params,
        compute: crate::models::compute_of(&dev),
    })
}
