//! One training run end to end at toy scale: determinism, resume, failure and collapse as
//! data, outputs, the evaluation's shortcuts, and config errors. Learning on a step budget is
//! in `learning.rs`.

use candle_core::Device;
use groundlab_shared::run::{RunSpec, RunStatus};
use groundlab_shared::spec::{Arch, DataConfig, ModelConfig};
use groundlab_tests::Scratch;
use groundlab_worker::cli::train::read_spec;
use groundlab_worker::data::Sampler;
use groundlab_worker::grammar::Vocab;
use groundlab_worker::models::{Model, Net};
use groundlab_worker::train::eval::Evaluator;
use groundlab_worker::train::{dataset_for, train, Observer, Quiet};
use std::ops::ControlFlow;
use std::path::PathBuf;

fn root() -> PathBuf {
    let d = std::env::temp_dir().join("groundlab-train-tests");
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// A run directory, removed when the test passes (see `Scratch`).
fn out(name: &str) -> Scratch {
    Scratch::new("groundlab-train-tests", name)
}

/// A test run's spec with the scratch directory its `out_dir` lives in.
struct Run {
    spec: RunSpec,
    _dir: Scratch,
}

impl std::ops::Deref for Run {
    type Target = RunSpec;
    fn deref(&self) -> &RunSpec {
        &self.spec
    }
}

impl std::ops::DerefMut for Run {
    fn deref_mut(&mut self) -> &mut RunSpec {
        &mut self.spec
    }
}

fn data() -> DataConfig {
    DataConfig {
        min_positives: 2,
        obs_test_traces: 400,
        hard_negatives_per_description: 30,
        ..Default::default()
    }
}

fn spec(name: &str, arch: Arch) -> Run {
    let mut s: RunSpec = toml::from_str(&format!(
        "[model]\narch = \"{}\"\nhidden = 16\nlayers = 1\nheads = 2\n",
        arch.name()
    ))
    .unwrap();
    s.data = data();
    s.data_cache = root().join("data");
    let dir = out(name);
    s.out_dir = dir.to_path_buf();
    s.steps = 12;
    s.batch_size = 32;
    s.eval_every = 6;
    s.checkpoint_every = 4;
    s.log_every = 4;
    s.lr = 1e-3;
    // Small evaluations: the full protocol's sizes are for real runs.
    s.eval.test_size = 10;
    s.eval.obs_test = false;
    s.eval.hard_negatives = false;
    s.eval.obs_test_size = 10;
    s.eval.batch_size = 512;
    Run { spec: s, _dir: dir }
}

fn finals(r: &groundlab_shared::run::RunResult) -> String {
    serde_json::to_string(
        &r.evals
            .iter()
            .map(|e| (&e.step, &e.test_sets))
            .collect::<Vec<_>>(),
    )
    .unwrap()
}

/// Relies on bit-identity per CPU kind: both runs are on this machine, so they must agree
/// exactly; nothing here is compared with a number recorded elsewhere.
#[test]
fn same_spec_same_metrics() {
    let a = train(&spec("det-a", Arch::TransformerTft), false, &mut Quiet).unwrap();
    let b = train(&spec("det-b", Arch::TransformerTft), false, &mut Quiet).unwrap();
    assert_eq!(a.status, b.status);
    assert_eq!(a.evals.len(), 2, "evaluations at step 6 and at the end");
    assert_eq!(finals(&a), finals(&b));
}

struct StopAt(usize);
impl Observer for StopAt {
    fn step(&mut self, step: usize, _: usize, _: f64) -> ControlFlow<()> {
        if step >= self.0 {
            ControlFlow::Break(())
        } else {
            ControlFlow::Continue(())
        }
    }
}

/// Relies on bit-identity per CPU kind, as `same_spec_same_metrics` does.
#[test]
fn resume_reaches_the_same_result() {
    for arch in [Arch::TransformerUt, Arch::LstmFactored] {
        let fs = spec(&format!("full-{arch}"), arch);
        let full = train(&fs, false, &mut Quiet).unwrap();
        let s = spec(&format!("resumed-{arch}"), arch);
        // Stopped after the checkpoint at step 8, mid-window.
        let e = train(&s, false, &mut StopAt(10)).unwrap_err();
        assert!(e.to_string().contains("interrupted"), "{e}");
        let again = train(&s, false, &mut Quiet).unwrap_err();
        assert!(again.to_string().contains("--resume"), "{again}");
        let resumed = train(&s, true, &mut Quiet).unwrap();
        assert_eq!(finals(&full), finals(&resumed), "{arch}");
        assert_eq!(resumed.steps_done, 12);
        let curve = |d: &PathBuf| std::fs::read_to_string(d.join("train_curve.csv")).unwrap();
        assert_eq!(curve(&fs.out_dir), curve(&s.out_dir));
    }
}

/// A pruned sweep's run stops at its rungs (checkpointed there, with a rung evaluation of
/// its own M) and, promoted past them, ends with the numbers of a run that never stopped:
/// the rung evaluation draws nothing from the training's generators. Relies on
/// bit-identity per CPU kind, as `same_spec_same_metrics` does.
#[test]
fn a_run_stopped_at_its_rungs_and_resumed_ends_as_one_that_never_stopped() {
    use groundlab_shared::run::{RunOutcome, RungReport, StopAt as Rung};
    use groundlab_worker::train::train_to;
    let full = train(&spec("rung-full", Arch::TransformerUt), false, &mut Quiet).unwrap();
    let s = spec("rung-stopped", Arch::TransformerUt);
    // Rungs at 5 (mid-window, off the checkpoint grid) and 9.
    let mut at = Vec::new();
    for (step, m) in [(5, 4), (9, 6)] {
        let stop = Some(Rung { step, test_size: m });
        match train_to(&s, true, stop, &mut Quiet).unwrap() {
            RunOutcome::Rung(r) => {
                assert_eq!((r.rung, r.step, r.test_size), (step, step, m));
                assert!(r.loss.is_finite() && r.loss > 0.0, "{r:?}");
                assert!(
                    !r.by_group.is_empty() && (0.0..=1.0).contains(&r.mean_f1),
                    "{r:?}"
                );
                let mean = r.by_group.values().sum::<f64>() / r.by_group.len() as f64;
                assert!((r.mean_f1 - mean).abs() < 1e-12);
                at.push(r);
            }
            RunOutcome::Finished(r) => panic!("stopped at {step}, got a result: {r:?}"),
        }
        assert_eq!(
            groundlab_worker::train::checkpoint::latest_step(&s.out_dir),
            Some(step),
            "checkpointed at the rung"
        );
        assert!(s
            .out_dir
            .join(format!("rungs/rung_{step:010}.json"))
            .exists());
    }
    // Asked to stop where it already is: it reports there again, training nothing.
    match train_to(
        &s,
        true,
        Some(Rung {
            step: 9,
            test_size: 6,
        }),
        &mut Quiet,
    )
    .unwrap()
    {
        RunOutcome::Rung(r) => assert_eq!(
            RungReport { seconds: 0.0, ..r },
            RungReport {
                seconds: 0.0,
                ..at[1].clone()
            }
        ),
        other => panic!("{other:?}"),
    }
    // A rung at or past the last step is none.
    let end = train_to(
        &s,
        true,
        Some(Rung {
            step: 12,
            test_size: 6,
        }),
        &mut Quiet,
    )
    .unwrap();
    let RunOutcome::Finished(resumed) = end else {
        panic!("{end:?}")
    };
    assert_eq!(finals(&full), finals(&resumed));
    assert_eq!(resumed.steps_done, 12);
}

#[test]
fn outputs_have_the_reference_columns_and_loadable_weights() {
    let mut s = spec("outputs", Arch::TransformerTftWa);
    s.eval.obs_test = true;
    s.eval.obs_test_size = 4;
    s.eval.hard_negatives = true;
    let r = train(&s, false, &mut Quiet).unwrap();
    let d = &s.out_dir;
    for f in [
        "spec.json",
        "result.json",
        "f1_test.csv",
        "f1_test_by_type.csv",
        "f1_test_obs_test.csv",
        "f1_test_hard.csv",
        "train_curve.csv",
    ] {
        assert!(d.join(f).exists(), "{f}");
    }
    let by = std::fs::read_to_string(d.join("f1_test_by_type.csv")).unwrap();
    assert_eq!(
        by.lines().next().unwrap(),
        ",f1_basic,f1_spatial,f1_temporal,f1_spatio-temporal"
    );
    assert_eq!(by.lines().count(), 3, "header + 2 evaluations");
    let f1 = std::fs::read_to_string(d.join("f1_test.csv")).unwrap();
    let header: Vec<&str> = f1.lines().next().unwrap().split(',').collect();
    assert_eq!(header.len(), 1 + 399 + 1);
    assert_eq!(*header.last().unwrap(), "f1_mean");
    let curve = std::fs::read_to_string(d.join("train_curve.csv")).unwrap();
    assert_eq!(curve.lines().count(), 1 + 3);
    let ck = groundlab_worker::train::checkpoint::load_newest_intact(d)
        .unwrap()
        .unwrap();
    let w = candle_core::safetensors::load_buffer(&ck.model, &candle_core::Device::Cpu).unwrap();
    assert!(w.contains_key("pe.pe") && w.contains_key("word_transformer.tfm.norm.weight"));
    let m = groundlab_worker::models::Model::new(&s.model, 99, &candle_core::Device::Cpu).unwrap();
    m.load_tensors(&w).unwrap();
    let res: groundlab_shared::run::RunResult =
        serde_json::from_slice(&std::fs::read(d.join("result.json")).unwrap()).unwrap();
    assert_eq!(res, r);
}

fn corrupt(file: &std::path::Path) {
    let mut b = std::fs::read(file).unwrap();
    let n = b.len();
    b[n - 3] ^= 1;
    std::fs::write(file, b).unwrap();
}

/// Relies on bit-identity per CPU kind, as `same_spec_same_metrics` does.
#[test]
fn a_damaged_checkpoint_falls_back_to_the_previous_one_and_then_to_the_start() {
    use groundlab_worker::train::checkpoint::{checkpoints_dir, latest_step, load_newest_intact};
    let arch = Arch::LstmFlat;
    let fs = spec("fallback-full", arch);
    let full = train(&fs, false, &mut Quiet).unwrap();
    let s = spec("fallback", arch);
    // Stopped at step 10: the two newest checkpoints are on disk.
    train(&s, false, &mut StopAt(10)).unwrap_err();
    let root = checkpoints_dir(&s.out_dir);
    let steps = |root: &std::path::Path| {
        let mut v: Vec<std::path::PathBuf> = std::fs::read_dir(root)
            .unwrap()
            .flatten()
            .map(|e| e.path())
            .filter(|p| {
                p.file_name()
                    .unwrap()
                    .to_str()
                    .unwrap()
                    .starts_with("step_")
            })
            .collect();
        v.sort();
        v
    };
    let [previous, newest] = <[_; 2]>::try_from(steps(&root)).unwrap();
    corrupt(&newest.join("model.safetensors"));
    let ck = load_newest_intact(&s.out_dir)
        .unwrap()
        .expect("the previous one");
    assert_eq!(ck.dir, previous);
    assert!(!newest.exists(), "the damaged checkpoint is removed");
    // `LATEST` is never followed out of the run.
    let latest = root.join("LATEST");
    let named = std::fs::read_to_string(&latest).unwrap();
    std::fs::write(&latest, "../..").unwrap();
    assert_eq!(latest_step(&s.out_dir), None);
    std::fs::write(&latest, named).unwrap();
    let resumed = train(&s, true, &mut Quiet).unwrap();
    assert_eq!(
        finals(&full),
        finals(&resumed),
        "from the previous checkpoint to the same end"
    );

    // Every checkpoint damaged (a truncated optimizer, a corrupt state): the run starts over.
    let s = spec("fallback-none", arch);
    train(&s, false, &mut StopAt(10)).unwrap_err();
    let [previous, newest] = <[_; 2]>::try_from(steps(&checkpoints_dir(&s.out_dir))).unwrap();
    std::fs::write(newest.join("optimizer.safetensors"), b"").unwrap();
    std::fs::write(previous.join("state.json"), b"{").unwrap();
    assert!(load_newest_intact(&s.out_dir).unwrap().is_none());
    let restarted = train(&s, true, &mut Quiet).unwrap();
    assert_eq!(
        finals(&full),
        finals(&restarted),
        "from step 0 to the same end"
    );
    assert_eq!(restarted.steps_done, 12);
}

#[test]
fn failure_and_collapse_are_data() {
    let mut s = spec("fail", Arch::TransformerUt);
    s.lr = 1e30;
    s.steps = 30;
    let r = train(&s, false, &mut Quiet).unwrap();
    assert_eq!(r.status, RunStatus::Failed);
    assert!(
        r.reason.as_deref().unwrap().contains("non-finite loss"),
        "{:?}",
        r.reason
    );
    assert!(s.out_dir.join("result.json").exists());

    let mut c = spec("collapse", Arch::LstmFlat);
    c.positive_ratio = 0.0;
    c.lr = 1e-2;
    c.steps = 40;
    c.eval_every = 40;
    let r = train(&c, false, &mut Quiet).unwrap();
    assert_eq!(r.status, RunStatus::Collapsed, "{:?}", r.reason);
}

fn largest_difference(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0f32, f32::max)
}

/// The pairs' distinct traces, checked to repeat across descriptions (what the shared
/// evaluation paths exploit).
fn distinct_traces_repeating(pairs: &[(groundlab_worker::grammar::DescrId, u32, bool)]) -> usize {
    let distinct: std::collections::HashSet<u32> = pairs.iter().map(|p| p.1).collect();
    assert!(
        distinct.len() * 2 < pairs.len(),
        "traces repeat across descriptions"
    );
    distinct.len()
}

/// LSTM evaluation summarises each distinct trace and description once and runs only the
/// head per pair: its probabilities equal one full forward per pair, for both LSTMs.
#[test]
fn lstm_evaluation_with_shared_summaries_equals_forwards() {
    for arch in [Arch::LstmFlat, Arch::LstmFactored] {
        let s = spec("shared-eval", arch);
        let ds = dataset_for(&s).unwrap();
        let vocab = Vocab::new(s.data.vocab);
        let model = Model::new(&s.model, 5, &Device::Cpu).unwrap();
        let one_hot = Sampler::new(&ds, &vocab, 0.5, 1).one_hot();
        let ev = Evaluator {
            ds: &ds,
            spec: &s.eval,
            one_hot: &one_hot,
            vocab_size: vocab.size(),
            device: &Device::Cpu,
        };
        let pairs = ev.pairs_of(&ds.split.tests[0].ids);
        let distinct = distinct_traces_repeating(&pairs);
        let a = ev.probabilities(&model, &ds.traces, &pairs).unwrap();
        let Net::Lstm(l) = &model.net else {
            unreachable!()
        };
        assert_eq!(a.len(), pairs.len());
        // Summaries in several batches (rows cross batch boundaries) and in a single one.
        for batch_size in [100, 100_000] {
            let es = groundlab_shared::run::EvalSpec {
                batch_size,
                ..s.eval.clone()
            };
            let b = Evaluator { spec: &es, ..ev }
                .probabilities_shared(l, &ds.traces, &pairs)
                .unwrap();
            assert_eq!(b.len(), pairs.len());
            let worst = largest_difference(&a, &b);
            eprintln!(
                "{}: {} pairs, {} traces, batches of {batch_size}: worst {worst:e}",
                arch.name(),
                pairs.len(),
                distinct
            );
            assert!(
                worst <= 1e-6,
                "{}, batches of {batch_size}: shared summaries differ by {worst}",
                arch.name()
            );
        }
        let spread =
            a.iter().fold(f32::MIN, |m, &x| m.max(x)) - a.iter().fold(f32::MAX, |m, &x| m.min(x));
        assert!(
            spread > 1e-3,
            "{}: the probabilities vary ({spread})",
            arch.name()
        );
    }
}

/// Transformer evaluation takes the pairs in trace order and runs each batch's trace side
/// once per distinct trace: its probabilities equal one full forward per pair, for every
/// Transformer (both SFT variants), with one layer (the first layer is also the last) and
/// two, in batches that split a trace's pairs and in one batch.
#[test]
fn transformer_evaluation_by_trace_equals_forwards() {
    use groundlab_shared::spec::SftVariant;
    let base = spec("by-trace-eval", Arch::TransformerUt);
    let ds = dataset_for(&base).unwrap();
    let vocab = Vocab::new(base.data.vocab);
    let one_hot = Sampler::new(&ds, &vocab, 0.5, 1).one_hot();
    let ev = Evaluator {
        ds: &ds,
        spec: &base.eval,
        one_hot: &one_hot,
        vocab_size: vocab.size(),
        device: &Device::Cpu,
    };
    // A third of the set keeps the test short; its traces still repeat.
    let mut pairs = ev.pairs_of(&ds.split.tests[0].ids);
    pairs.truncate(1200);
    distinct_traces_repeating(&pairs);
    let mut cases = Vec::new();
    for arch in Arch::ALL.into_iter().filter(|a| !a.is_lstm()) {
        for layers in [1, 2] {
            cases.push((arch, SftVariant::Coded, layers));
        }
    }
    cases.push((Arch::TransformerSft, SftVariant::Paper, 2));
    cases.push((Arch::TransformerSftWa, SftVariant::Paper, 1));
    for (arch, sft_variant, layers) in cases {
        let cfg = ModelConfig {
            arch,
            sft_variant,
            layers,
            ..spec("by-trace-eval", arch).model
        };
        let model = Model::new(&cfg, 9, &Device::Cpu)
            .unwrap()
            .inference()
            .unwrap();
        let Net::Transformer(t) = &model.net else {
            unreachable!()
        };
        let a = ev.probabilities(&model, &ds.traces, &pairs).unwrap();
        for batch_size in [37, 100_000] {
            let es = groundlab_shared::run::EvalSpec {
                batch_size,
                ..base.eval.clone()
            };
            let b = Evaluator { spec: &es, ..ev }
                .probabilities_by_trace(t, &ds.traces, &pairs)
                .unwrap();
            assert_eq!(b.len(), pairs.len());
            let worst = largest_difference(&a, &b);
            let what = format!(
                "{} {sft_variant:?}, {layers} layers, batches of {batch_size}",
                arch.name()
            );
            eprintln!("{what}: {} pairs, worst {worst:e}", pairs.len());
            assert!(
                worst <= 1e-5,
                "{what}: by-trace evaluation differs by {worst}"
            );
        }
        let spread =
            a.iter().fold(f32::MIN, |m, &x| m.max(x)) - a.iter().fold(f32::MAX, |m, &x| m.min(x));
        assert!(
            spread > 1e-4,
            "{}: the probabilities vary ({spread})",
            arch.name()
        );
    }
}

#[test]
fn spec_files_reject_unknown_keys_and_take_overrides() {
    let dir = out("specs");
    std::fs::create_dir_all(&dir).unwrap();
    let p = dir.join("run.toml");
    std::fs::write(
        &p,
        "steps = 5\n[model]\narch = \"lstm_flat\"\nhidden = 8\nlayers = 1\n",
    )
    .unwrap();
    let s = read_spec(
        &p,
        &[
            "model.hidden=16".into(),
            "lr=0.01".into(),
            "device=cpu".into(),
        ],
    )
    .unwrap();
    assert_eq!((s.model.hidden, s.lr, s.steps), (16, 0.01, 5));
    std::fs::write(
        &p,
        "stepz = 5\n[model]\narch = \"lstm_flat\"\nhidden = 8\nlayers = 1\n",
    )
    .unwrap();
    let e = read_spec(&p, &[]).unwrap_err().to_string();
    assert!(e.contains("run.toml") && e.contains("stepz"), "{e}");
    std::fs::write(
        &p,
        "[model]\narch = \"lstm_flat\"\nhidden = 8\nlayers = 1\n[data]\nmin_positives = \"many\"\n",
    )
    .unwrap();
    let e = read_spec(&p, &[]).unwrap_err().to_string();
    assert!(e.contains("data.min_positives"), "{e}");
    let e = read_spec(&p, &["data.min_positives=0".into()])
        .unwrap_err()
        .to_string();
    assert!(e.contains("min_positives"), "{e}");
    std::fs::write(
        &p,
        "[model]\narch = \"transformer_xl\"\nhidden = 8\nlayers = 1\n",
    )
    .unwrap();
    let e = read_spec(&p, &[]).unwrap_err().to_string();
    assert!(e.contains("model.arch"), "{e}");
}

#[test]
fn shipped_run_specs_parse_and_validate() {
    let dir = PathBuf::from(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../experiments/cpu_study"
    ));
    let mut n = 0;
    for e in std::fs::read_dir(&dir).unwrap() {
        let p = e.unwrap().path();
        if p.extension().is_some_and(|x| x == "toml") {
            let s = read_spec(&p, &[]).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
            assert_eq!(
                p.file_stem().unwrap().to_str().unwrap(),
                s.model.arch.name()
            );
            n += 1;
        }
    }
    assert_eq!(n, 3);
}

/// Every step's training loss, as the observer sees it.
#[derive(Default)]
struct Curve(Vec<f64>);
impl Observer for Curve {
    fn step(&mut self, _: usize, _: usize, loss: f64) -> ControlFlow<()> {
        self.0.push(loss);
        ControlFlow::Continue(())
    }
}

/// The composite path (candle's primitives: what a CUDA worker runs) trains as the fused
/// CPU kernels do: the same initial weights, batches and dropout masks (all made on the
/// host from the spec's seed), so 200 steps of every architecture, dropout on, give the
/// fused path's loss curve within 1e-4 relative. Both runs are on this machine.
#[test]
fn the_composite_path_trains_along_the_fused_paths_loss_curve() {
    use groundlab_worker::models::ops::{with_backend, Backend};
    for arch in [
        Arch::TransformerUt,
        Arch::TransformerSft,
        Arch::TransformerTft,
        Arch::LstmFlat,
        Arch::LstmFactored,
    ] {
        let run = |backend: Backend| {
            let mut s = spec(&format!("paths-{arch}-{}", backend.name()), arch);
            s.steps = 200;
            s.eval_every = 200;
            s.checkpoint_every = 200;
            s.model.layers = 2;
            s.model.dropout = 0.1;
            // The paper's learning rate. At 1e-3 the two paths' rounding differences (their
            // sums run in other orders; 3e-6 of the gradients) are amplified past 1e-4 in
            // SFT after about 90 steps: measured, 6.7e-3 at step 200 (2.9e-6 at 1e-4).
            s.lr = 1e-4;
            let mut curve = Curve::default();
            let r = with_backend(backend, || train(&s, false, &mut curve)).unwrap();
            assert_eq!(r.steps_done, 200, "{arch} {}", backend.name());
            curve.0
        };
        let (fused, composite) = (run(Backend::Fused), run(Backend::Composite));
        assert_eq!(fused.len(), 200, "{arch}: a loss per step");
        assert_eq!(fused.len(), composite.len(), "{arch}");
        let worst = fused
            .iter()
            .zip(&composite)
            .map(|(f, c)| ((f - c) / f).abs())
            .fold(0.0, f64::max);
        assert!(
            worst <= 1e-4,
            "{arch}: the composite loss curve is {worst:.2e} off the fused one (relative)"
        );
        // The losses moved: the comparison is of two trainings, not of two initial states.
        assert!(
            (fused[0] - fused[199]).abs() > 1e-3,
            "{arch}: {} → {}",
            fused[0],
            fused[199]
        );
    }
}
