//! Parity with the PyTorch twin (fixtures/parity, format in its README): strict weight
//! loading, eval-mode probabilities and loss, and every parameter's gradient — on both paths
//! of the ops: the fused CPU kernels and candle's composite primitives (what CUDA runs).

mod common;
use candle_core::{Device, Tensor};
use common::max_abs;
use groundlab_shared::spec::{Arch, ModelConfig, SftVariant};
use groundlab_worker::models::ops::{with_backend, Backend};
use groundlab_worker::models::{bce_loss, Mode, Model};
use std::collections::HashMap;

const FIXTURES: [&str; 10] = [
    "transformer_ut",
    "transformer_ut_wa",
    "transformer_sft",
    "transformer_sft_wa",
    "transformer_sft_paper",
    "transformer_sft_wa_paper",
    "transformer_tft",
    "transformer_tft_wa",
    "lstm_flat",
    "lstm_factored",
];

fn fixture(name: &str) -> (ModelConfig, HashMap<String, Tensor>) {
    let path = format!(
        "{}/../fixtures/parity/{name}.safetensors",
        env!("CARGO_MANIFEST_DIR")
    );
    let bytes = std::fs::read(&path).unwrap();
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let meta = meta.metadata().clone().unwrap();
    let get = |k: &str| {
        meta.get(k)
            .unwrap_or_else(|| panic!("{name}: metadata {k}"))
            .clone()
    };
    let mut cfg = ModelConfig::new(
        get("arch").parse::<Arch>().unwrap(),
        get("hidden").parse().unwrap(),
        get("layers").parse().unwrap(),
        get("heads").parse().unwrap(),
    );
    cfg.vocab_size = get("voc_size").parse().unwrap();
    cfg.sft_variant = if get("sft_variant") == "paper" {
        SftVariant::Paper
    } else {
        SftVariant::Coded
    };
    let tensors = candle_core::safetensors::load(&path, &Device::Cpu).unwrap();
    (cfg, tensors)
}

#[test]
fn every_model_matches_pytorch_outputs_loss_and_gradients() {
    matches_pytorch(Backend::Fused);
}

#[test]
fn every_model_matches_pytorch_on_the_composite_path_too() {
    with_backend(Backend::Composite, || matches_pytorch(Backend::Composite));
}

fn matches_pytorch(backend: Backend) {
    for name in FIXTURES {
        let name = &format!("{name} ({})", backend.name())[..];
        let name_only = name.split(' ').next().unwrap();
        let (cfg, t) = fixture(name_only);
        let model = Model::new(&cfg, 0, &Device::Cpu).unwrap();
        model
            .load_tensors(&t)
            .unwrap_or_else(|e| panic!("{name}: {e}"));
        let prob = model
            .forward(
                &t["input.objs"],
                &t["input.body"],
                &t["input.descr"],
                &mut Mode::Eval,
            )
            .unwrap();
        let dp = max_abs(&(prob.clone() - &t["output.prob"]).unwrap());
        assert!(dp <= 1e-5, "{name}: prob differs by {dp}");
        let loss = bce_loss(&prob, &t["input.label"]).unwrap();
        let dl =
            (loss.to_scalar::<f32>().unwrap() - t["output.loss"].to_scalar::<f32>().unwrap()).abs();
        assert!(dl <= 1e-5, "{name}: loss differs by {dl}");
        let grads = loss.backward().unwrap();
        let mut n = 0;
        for (key, var) in groundlab_worker::models::params::named(&model.varmap) {
            let want = &t[&format!("grad.{key}")];
            let got = grads
                .get(var.as_tensor())
                .unwrap_or_else(|| panic!("{name}: no gradient for {key}"));
            let scale = max_abs(want);
            let diff = max_abs(&(got - want).unwrap());
            assert!(
                diff <= 1e-4 * scale,
                "{name}: grad {key} off by {diff} (max |g| {scale})"
            );
            assert!(max_abs(got) > 0.0, "{name}: zero gradient for {key}");
            n += 1;
        }
        let expected = t.keys().filter(|k| k.starts_with("grad.")).count();
        assert_eq!(n, expected, "{name}: every fixture gradient checked");
    }
}

#[test]
fn bad_weights_are_refused_with_the_key() {
    let (cfg, mut t) = fixture("transformer_ut");
    let wrong = ModelConfig {
        hidden: 64,
        heads: 4,
        ..cfg.clone()
    };
    let e = Model::new(&wrong, 0, &Device::Cpu)
        .unwrap()
        .load_tensors(&t)
        .unwrap_err()
        .to_string();
    assert!(e.contains("shape"), "{e}");
    let other = ModelConfig {
        arch: Arch::TransformerUtWa,
        ..cfg.clone()
    };
    let e = Model::new(&other, 0, &Device::Cpu)
        .unwrap()
        .load_tensors(&t)
        .unwrap_err()
        .to_string();
    assert!(e.contains("word_transformer"), "{e}");
    t.insert(
        "extra.weight".into(),
        Tensor::zeros(3, candle_core::DType::F32, &Device::Cpu).unwrap(),
    );
    let e = Model::new(&cfg, 0, &Device::Cpu)
        .unwrap()
        .load_tensors(&t)
        .unwrap_err()
        .to_string();
    assert!(e.contains("extra.weight"), "{e}");
}
