//! One training run end to end (docs/spec/EXPERIMENTS.md §3–§6): the dataset (generated into the
//! cache when missing), the model, the modular-buffer sampler, train-mode forwards, the BCE
//! on the probability, Adam, windowed training metrics, evaluation at the configured steps
//! and after the last, checkpoints that resume to the same result, and the outputs.
//!
//! Failure is data: a non-finite loss ends the run with status `failed` and its reason; a
//! run whose final evaluation predicts no positive on any test description is `collapsed`.

pub mod adam;
pub mod checkpoint;
pub mod eval;
pub mod metrics;
pub mod timing;

use crate::data::{generate, store, Batch, Dataset, Sampler};
use crate::grammar::Vocab;
use crate::models::kernels::on_pool;
use crate::models::params::named;
use crate::models::{bce_loss, device, Mode, Model};
use crate::rng::{mix_seed, Seeded};
use anyhow::{bail, Context, Result};
use candle_core::Tensor;
use checkpoint::{TrainState, Window};
use groundlab_shared::run::{
    CurveRow, EvalRecord, RunOutcome, RunResult, RunSpec, RunStatus, RungReport, StopAt,
    TestSetResult,
};
use groundlab_shared::spec::{DescrCategory, TestSet};
use metrics::Counts;
use std::collections::HashMap;
use std::ops::ControlFlow;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::Instant;

const WEIGHTS_STREAM: u64 = 0x3E16;
const DROPOUT_STREAM: u64 = 0xD809;
const SAMPLER_STREAM: u64 = 0x5A4B;

/// What a caller wants to hear while a run goes; returning `Break` from `step` stops the run
/// where it is (as a kill would: the last checkpoint is what a resume continues from).
pub trait Observer {
    fn step(&mut self, _step: usize, _total: usize, _loss: f64) -> ControlFlow<()> {
        ControlFlow::Continue(())
    }
    fn evaluated(&mut self, _step: usize, _seconds: f64) {}
}

/// An observer that says nothing.
pub struct Quiet;
impl Observer for Quiet {}

/// Loads the run's dataset from the cache, generating it first when it is missing.
///
/// The last dataset loaded stays in memory: a worker runs many jobs on one data config, and
/// loading checks every file's SHA-256 (tens of milliseconds, more than a one-step job).
/// Dataset directories are immutable once renamed into place, so a cached copy never
/// goes stale.
pub fn dataset_for(spec: &RunSpec) -> Result<Arc<Dataset>> {
    static LAST: Mutex<Option<(PathBuf, Arc<Dataset>)>> = Mutex::new(None);
    let dir = spec.data_cache.join(store::config_hash(&spec.data));
    let mut last = LAST.lock().unwrap_or_else(|p| p.into_inner());
    if let Some((d, ds)) = last.as_ref() {
        if *d == dir && dir.join(store::MANIFEST).exists() {
            return Ok(ds.clone());
        }
    }
    if !dir.join(store::MANIFEST).exists() {
        tracing::info!(dir = %dir.display(), "generating the run's dataset");
        let g = generate(&spec.data, None, &mut |_| {})?;
        store::save(&spec.data_cache, &spec.data, &g)?;
    }
    let ds = Arc::new(Dataset::load(&dir)?);
    *last = Some((dir, ds.clone()));
    Ok(ds)
}

fn tensors_bytes(map: &HashMap<String, Tensor>) -> Result<Vec<u8>> {
    let mut items: Vec<(&String, &Tensor)> = map.iter().collect();
    items.sort_by(|a, b| a.0.cmp(b.0));
    Ok(safetensors::serialize(items, None)?)
}

fn window_row(step: usize, w: &Window) -> CurveRow {
    let n = w.n.max(1) as f64;
    CurveRow {
        step,
        loss: w.loss / n,
        accuracy: w.accuracy / n,
        precision: w.precision / n,
        recall: w.recall / n,
        f1: w.f1 / n,
    }
}

/// Runs (or, with `resume`, continues) one training run.
pub fn train(spec: &RunSpec, resume: bool, obs: &mut dyn Observer) -> Result<RunResult> {
    match train_to(spec, resume, None, obs)? {
        RunOutcome::Finished(r) => Ok(*r),
        RunOutcome::Rung(_) => unreachable!("a run without a rung trains to its end"),
    }
}

/// [`train`], stopping at a pruned sweep's rung: at `stop.step` the run checkpoints, runs
/// the rung evaluation (the held-out test sets at M = `stop.test_size`, without the
/// hard-negative and new-observation sets) and reports it. The rung evaluation draws no
/// random numbers and leaves the training state alone, so a run promoted past its rungs
/// ends with the numbers of a run that never stopped. A rung at or past the last step is
/// no rung: the run trains to its end.
pub fn train_to(
    spec: &RunSpec,
    resume: bool,
    stop: Option<StopAt>,
    obs: &mut dyn Observer,
) -> Result<RunOutcome> {
    let stop = stop.filter(|s| s.step < spec.steps);
    spec.validate()?;
    let out = &spec.out_dir;
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let spec_path = out.join("spec.json");
    let spec_json = serde_json::to_vec_pretty(spec)?;
    if spec_path.exists() {
        let old: RunSpec = serde_json::from_slice(&std::fs::read(&spec_path)?)
            .with_context(|| format!("{}: not a run spec", spec_path.display()))?;
        if old != *spec {
            bail!(
                "{} holds another run's spec; use a new out_dir or the same spec",
                spec_path.display()
            );
        }
        if !resume && checkpoint::any(out) {
            bail!(
                "{} already has checkpoints: pass --resume to continue, or use a new out_dir",
                out.display()
            );
        }
    }
    checkpoint::write_atomic(&spec_path, &spec_json)?;

    let ds = dataset_for(spec)?;
    let vocab = Vocab::new(spec.data.vocab);
    if vocab.size() != spec.model.vocab_size {
        bail!(
            "model.vocab_size = {} but the data's vocabulary ({:?}) has V = {}",
            spec.model.vocab_size,
            spec.data.vocab,
            vocab.size()
        );
    }
    let dev = device(&spec.device)?;
    let model = Model::new(&spec.model, mix_seed(spec.seed, WEIGHTS_STREAM), &dev)?;
    let mut opt = adam::Adam::new(named(&model.varmap), spec.lr)?;
    let mut sampler = Sampler::new(
        &ds,
        &vocab,
        spec.positive_ratio,
        mix_seed(spec.seed, SAMPLER_STREAM),
    );
    if sampler.pool_size() == 0 {
        bail!(
            "no training description has both positive and negative traces in {}",
            ds.dir.display()
        );
    }
    let mut dropout_rng = Seeded::new(mix_seed(spec.seed, DROPOUT_STREAM), 0);
    let mut st = TrainState {
        step: 0,
        sampler_rng: sampler.rng().state(),
        dropout_rng: dropout_rng.state(),
        window: Window::default(),
        curve: Vec::new(),
        evals: Vec::new(),
        train_seconds: 0.0,
        eval_seconds: 0.0,
        files: Default::default(),
    };
    if resume {
        if let Some(ck) = checkpoint::load_newest_intact(out)? {
            let weights = candle_core::safetensors::load_buffer(&ck.model, &dev)?;
            model
                .load_tensors(&weights)
                .map_err(|e| anyhow::anyhow!("checkpoint {}: {e}", ck.dir.display()))?;
            let moments = candle_core::safetensors::load_buffer(&ck.optim, &dev)?;
            opt.load_state(&moments, ck.state.step)
                .map_err(|e| anyhow::anyhow!("checkpoint {}: {e}", ck.dir.display()))?;
            let bad = || anyhow::anyhow!("checkpoint {}: bad generator state", ck.dir.display());
            sampler.set_rng(Seeded::from_state(&ck.state.sampler_rng).ok_or_else(bad)?);
            dropout_rng = Seeded::from_state(&ck.state.dropout_rng).ok_or_else(bad)?;
            tracing::info!(step = ck.state.step, dir = %ck.dir.display(), "resuming");
            st = ck.state;
        }
    }

    let one_hot = sampler.one_hot();
    let evaluator = eval::Evaluator {
        ds: &ds,
        spec: &spec.eval,
        one_hot: &one_hot,
        vocab_size: vocab.size(),
        device: &dev,
    };
    let t = ds.traces.t;
    let v = vocab.size();
    let mut batch = Batch::default();
    let mut failure: Option<String> = None;
    let mut t_train = Instant::now();
    while st.step < spec.steps && stop.is_none_or(|s| st.step < s.step) {
        sampler.next_batch(spec.batch_size, &mut batch);
        let b = batch.size;
        let objs = Tensor::from_slice(&batch.objs, (b, t, 3, 39), &dev)?;
        let body = Tensor::from_slice(&batch.body, (b, t, 1, 3), &dev)?;
        let descr = Tensor::from_slice(&batch.descr, (b, 8, v), &dev)?;
        let labels = Tensor::from_slice(&batch.labels, b, &dev)?;
        // The step runs on a pool thread (`kernels::on_pool`): its parallel loops then start
        // without waking a thread each way. No update follows a non-finite loss.
        let (lv, p) = on_pool(|| -> Result<(f64, Vec<f32>)> {
            let prob = model.forward(&objs, &body, &descr, &mut Mode::Train(&mut dropout_rng))?;
            let loss = bce_loss(&prob, &labels)?;
            let lv = loss.to_scalar::<f32>()? as f64;
            if !lv.is_finite() {
                return Ok((lv, Vec::new()));
            }
            let p: Vec<f32> = prob.flatten_all()?.to_vec1()?;
            opt.step(&crate::models::backward(&loss)?)?;
            Ok((lv, p))
        })?;
        if !lv.is_finite() {
            failure = Some(format!("non-finite loss ({lv}) at step {}", st.step + 1));
            break;
        }
        let mut c = Counts::default();
        for (pi, yi) in p.iter().zip(&batch.labels) {
            c.add(*pi > 0.5, *yi > 0.5);
        }
        st.step += 1;
        let w = &mut st.window;
        w.n += 1;
        w.loss += lv;
        w.accuracy += c.accuracy().unwrap_or(0.0);
        w.precision += c.precision().unwrap_or(0.0);
        w.recall += c.recall().unwrap_or(0.0);
        w.f1 += c.f1().unwrap_or(0.0);
        if obs.step(st.step, spec.steps, lv).is_break() {
            bail!("run interrupted at step {}", st.step);
        }
        if st.step.is_multiple_of(spec.log_every) || st.step == spec.steps {
            let row = window_row(st.step, &st.window);
            tracing::info!(step = st.step, loss = row.loss, f1 = row.f1, "train window");
            st.curve.push(row);
            st.window = Window::default();
            write_curve(out, &st.curve)?;
        }
        let eval_now = st.step.is_multiple_of(spec.eval_every) || st.step == spec.steps;
        if eval_now {
            st.train_seconds += t_train.elapsed().as_secs_f64();
            let t0 = Instant::now();
            let sets = evaluator.evaluate(&model, &spec.data.split)?;
            let secs = t0.elapsed().as_secs_f64();
            st.eval_seconds += secs;
            st.evals.push(EvalRecord {
                step: st.step,
                seconds: secs,
                test_sets: sets,
            });
            write_eval_outputs(out, &st.evals)?;
            obs.evaluated(st.step, secs);
            t_train = Instant::now();
        }
        let at_rung = stop.is_some_and(|s| st.step == s.step);
        if eval_now
            || at_rung
            || (spec.checkpoint_every > 0 && st.step.is_multiple_of(spec.checkpoint_every))
        {
            st.train_seconds += t_train.elapsed().as_secs_f64();
            t_train = Instant::now();
            st.sampler_rng = sampler.rng().state();
            st.dropout_rng = dropout_rng.state();
            let mw = tensors_bytes(&model.state_dict()?)?;
            let mo = tensors_bytes(&opt.state_tensors()?)?;
            checkpoint::save(out, st.clone(), mw, mo)?;
        }
    }
    st.train_seconds += t_train.elapsed().as_secs_f64();
    write_curve(out, &st.curve)?;
    if let (Some(s), None) = (stop, &failure) {
        if st.step < spec.steps {
            let report = rung_evaluation(&evaluator, &model, spec, &st, s)?;
            let dir = out.join("rungs");
            std::fs::create_dir_all(&dir)?;
            checkpoint::write_atomic(
                &dir.join(format!("rung_{:010}.json", report.step)),
                &serde_json::to_vec_pretty(&report)?,
            )?;
            obs.evaluated(report.step, report.seconds);
            return Ok(RunOutcome::Rung(report));
        }
    }
    let status = match &failure {
        Some(_) => RunStatus::Failed,
        None if collapsed(st.evals.last()) => RunStatus::Collapsed,
        None => RunStatus::Completed,
    };
    let result = RunResult {
        status,
        reason: failure.or_else(|| {
            (status == RunStatus::Collapsed)
                .then(|| "predicts no positive on any test description".to_string())
        }),
        steps_done: st.step,
        parameters: model.parameter_count(),
        evals: st.evals,
        curve: st.curve,
        train_seconds: st.train_seconds,
        eval_seconds: st.eval_seconds,
        compute: crate::models::compute_of(&dev),
    };
    checkpoint::write_atomic(
        &out.join("result.json"),
        &serde_json::to_vec_pretty(&result)?,
    )?;
    Ok(RunOutcome::Finished(Box::new(result)))
}

/// The rung evaluation of a run stopped at `stop` (see [`train_to`]).
fn rung_evaluation(
    full: &eval::Evaluator,
    model: &Model,
    spec: &RunSpec,
    st: &TrainState,
    stop: StopAt,
) -> Result<RungReport> {
    let cheap = groundlab_shared::run::EvalSpec {
        test_size: stop.test_size,
        obs_test: false,
        hard_negatives: false,
        ..spec.eval.clone()
    };
    let evaluator = eval::Evaluator {
        spec: &cheap,
        ..*full
    };
    let t0 = Instant::now();
    let sets = evaluator.evaluate(model, &spec.data.split)?;
    let mut by_group = std::collections::BTreeMap::new();
    for s in sets
        .iter()
        .filter(|s| s.name.parse::<TestSet>().is_ok_and(|t| t.is_held_out()))
    {
        by_group.extend(s.by_group.iter().map(|(g, f)| (g.clone(), *f)));
    }
    let mean_f1 = if by_group.is_empty() {
        0.0
    } else {
        by_group.values().sum::<f64>() / by_group.len() as f64
    };
    // The last complete window, or the steps since it when the rung is not on its edge.
    let loss = if st.window.n > 0 {
        st.window.loss / st.window.n as f64
    } else {
        st.curve.last().map_or(f64::NAN, |r| r.loss)
    };
    Ok(RungReport {
        rung: stop.step,
        step: st.step,
        loss,
        by_group,
        mean_f1,
        test_size: stop.test_size,
        seconds: t0.elapsed().as_secs_f64(),
    })
}

/// No positive predicted on any description of the held-out test sets.
fn collapsed(last: Option<&EvalRecord>) -> bool {
    let Some(e) = last else { return false };
    let main: Vec<&TestSetResult> = e
        .test_sets
        .iter()
        .filter(|s| s.name.parse::<TestSet>().is_ok_and(|t| t.is_held_out()))
        .collect();
    !main.is_empty()
        && main
            .iter()
            .all(|s| s.descriptions.iter().all(|m| m.precision.is_none()))
}

fn fmt_opt(v: Option<f64>) -> String {
    v.map_or("nan".to_string(), |x| format!("{x}"))
}

fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}

/// `f1_test.csv` / `f1_test_by_type.csv` with the reference's columns (one row per
/// evaluation, a pandas index column first), for the held-out sets, the new observations
/// (`*_obs_test.csv`) and the hard negatives (`*_hard.csv`); plus `metrics/eval_<step>.json`.
fn write_eval_outputs(out: &Path, evals: &[EvalRecord]) -> Result<()> {
    let mdir = out.join("metrics");
    std::fs::create_dir_all(&mdir)?;
    if let Some(last) = evals.last() {
        checkpoint::write_atomic(
            &mdir.join(format!("eval_{:010}.json", last.step)),
            &serde_json::to_vec_pretty(last)?,
        )?;
    }
    type Keep = fn(&TestSet) -> bool;
    let kinds: [(&str, Keep); 3] = [
        ("", TestSet::is_held_out),
        ("_obs_test", |t| *t == TestSet::Obs),
        ("_hard", |t| matches!(t, TestSet::Hard(_))),
    ];
    for (suffix, keep) in kinds {
        let sets = |e: &EvalRecord| -> Vec<TestSetResult> {
            e.test_sets
                .iter()
                .filter(|s| s.name.parse().is_ok_and(|t| keep(&t)))
                .cloned()
                .collect()
        };
        let first = sets(&evals[0]);
        if first.is_empty() {
            continue;
        }
        let mut cols: Vec<String> = Vec::new();
        let mut group_cols: Vec<String> = Vec::new();
        for s in &first {
            for m in &s.descriptions {
                if !cols.contains(&m.text) {
                    cols.push(m.text.clone());
                }
            }
            for g in s.by_group.keys() {
                if !group_cols.contains(g) {
                    group_cols.push(g.clone());
                }
            }
        }
        let order = |g: &String| {
            DescrCategory::ALL
                .iter()
                .position(|c| c.name() == g)
                .unwrap_or(usize::MAX)
        };
        group_cols.sort_by_key(|g| (order(g), g.clone()));
        let mut f1 = String::from(",");
        f1.push_str(
            &cols
                .iter()
                .map(|c| csv_field(&format!("f1_{c}")))
                .collect::<Vec<_>>()
                .join(","),
        );
        f1.push_str(",f1_mean\n");
        let mut by = String::from(",");
        by.push_str(
            &group_cols
                .iter()
                .map(|g| format!("f1_{g}"))
                .collect::<Vec<_>>()
                .join(","),
        );
        by.push('\n');
        for (i, e) in evals.iter().enumerate() {
            let ss = sets(e);
            let mut per: HashMap<&str, Option<f64>> = HashMap::new();
            let mut all = Vec::new();
            let mut groups: HashMap<&str, f64> = HashMap::new();
            for s in &ss {
                for m in &s.descriptions {
                    per.insert(m.text.as_str(), m.f1);
                    all.push(m.f1);
                }
                for (g, v) in &s.by_group {
                    groups.insert(g.as_str(), *v);
                }
            }
            f1.push_str(&i.to_string());
            for c in &cols {
                f1.push(',');
                f1.push_str(&fmt_opt(per.get(c.as_str()).copied().flatten()));
            }
            f1.push(',');
            f1.push_str(&fmt_opt(metrics::nanmean(&all)));
            f1.push('\n');
            by.push_str(&i.to_string());
            for g in &group_cols {
                by.push(',');
                by.push_str(&fmt_opt(groups.get(g.as_str()).copied()));
            }
            by.push('\n');
        }
        checkpoint::write_atomic(&out.join(format!("f1_test{suffix}.csv")), f1.as_bytes())?;
        checkpoint::write_atomic(
            &out.join(format!("f1_test_by_type{suffix}.csv")),
            by.as_bytes(),
        )?;
    }
    Ok(())
}

fn write_curve(out: &Path, curve: &[CurveRow]) -> Result<()> {
    let mut s = String::from("step,mean_loss,mean_accuracy,mean_precision,mean_recall,mean_f1\n");
    for r in curve {
        s.push_str(&format!(
            "{},{},{},{},{},{}\n",
            r.step, r.loss, r.accuracy, r.precision, r.recall, r.f1
        ));
    }
    checkpoint::write_atomic(&out.join("train_curve.csv"), s.as_bytes())?;
    Ok(())
}
