//! Parity with the PyTorch twin (fixtures/parity, format in its README): strict weight
//! loading, eval-mode probabilities and loss, and every parameter's gradient — on both paths
//! of the ops: the fused CPU kernels and candle's composite primitives (what CUDA runs).

use candle_core::{Device, Tensor};
use groundlab_shared::spec::{Arch, ModelConfig};
use groundlab_worker::models::ops::{with_backend, Backend};
use groundlab_worker::models::{parity, Model};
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

fn path(name: &str) -> std::path::PathBuf {
    format!(
        "{}/../fixtures/parity/{name}.safetensors",
        env!("CARGO_MANIFEST_DIR")
    )
    .into()
}

fn fixture(name: &str) -> (ModelConfig, HashMap<String, Tensor>) {
    parity::load_fixture(&path(name)).unwrap()
}

#[test]
fn every_model_matches_pytorch_outputs_loss_and_gradients() {
    matches_pytorch(Backend::Fused);
}

#[test]
fn every_model_matches_pytorch_on_the_composite_path_too() {
    with_backend(Backend::Composite, || matches_pytorch(Backend::Composite));
}

/// Every fixture within tolerance (`models::parity`: prob and loss 1e-5, gradients
/// 1e-4 × max|g|, every parameter a nonzero gradient), on this path of the ops.
fn matches_pytorch(backend: Backend) {
    for name in FIXTURES {
        let r = parity::compare(&path(name), &Device::Cpu).unwrap();
        if let Err(e) = r.check() {
            panic!("{} path: {e}", backend.name());
        }
        // `check` counts the gradients; a fixture without any would pass it vacuously.
        assert!(r.expected > 0, "{name}: the fixture holds gradients");
    }
}

/// The check itself fails where it should: weights nudged off PyTorch's are caught in
/// the probabilities and the gradients, by key.
#[test]
fn the_parity_check_catches_a_nudged_weight() {
    let clean = parity::compare(&path("lstm_flat"), &Device::Cpu).unwrap();
    assert!(clean.check().is_ok());
    let (cfg, mut t) = fixture("lstm_flat");
    let key = t
        .keys()
        .find(|k| {
            !k.starts_with("grad.")
                && !k.starts_with("input.")
                && !k.starts_with("output.")
                && k.ends_with("weight")
        })
        .unwrap()
        .clone();
    let w = t[&key].clone();
    t.insert(key.clone(), (w + 1e-2).unwrap());
    let e = parity::compare_tensors("nudged", &cfg, &t, &Device::Cpu)
        .unwrap()
        .check()
        .unwrap_err();
    assert!(e.contains("prob differs") && e.contains("grad "), "{e}");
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
