//! The models beyond parity: parameter counts (docs/spec/MODELS.md §8), PyTorch's initialisation from
//! our seeded generator, gradients on every parameter in train mode, seeded dropout, and
//! the state_dict round trip.

mod common;
use candle_core::{Device, Tensor};
use common::max_abs;
use groundlab_shared::spec::{Arch, ModelConfig, SftVariant};
use groundlab_worker::models::params::named;
use groundlab_worker::models::{backward, bce_loss, Mode, Model};
use groundlab_worker::rng::{Seeded, Source};

#[test]
fn parameter_counts_match_the_spec_table() {
    // (arch, h, L, H, count at V = 53, count at V = 54)
    let table = [
        (Arch::TransformerUt, 256, 4, 8, 1_938_689, 1_938_945),
        (Arch::TransformerUtWa, 512, 4, 8, 13_991_425, 13_991_937),
        (Arch::TransformerTft, 256, 4, 4, 3_522_305, 3_522_561),
        (Arch::TransformerTftWa, 512, 4, 8, 20_304_385, 20_304_897),
        (Arch::TransformerSft, 256, 4, 4, 3_522_305, 3_522_561),
        (Arch::TransformerSftWa, 256, 2, 8, 2_731_265, 2_731_521),
        (Arch::LstmFlat, 512, 4, 4, 15_592_449, 15_594_497),
        (Arch::LstmFactored, 512, 4, 8, 17_204_225, 17_206_273),
    ];
    for (arch, h, l, heads, n53, n54) in table {
        for (v, n) in [(53, n53), (54, n54)] {
            let cfg = ModelConfig {
                vocab_size: v,
                ..ModelConfig::new(arch, h, l, heads)
            };
            assert_eq!(cfg.parameter_count(), n, "{arch} V={v} closed form");
            if v == 54 {
                let m = Model::new(&cfg, 0, &Device::Cpu).unwrap();
                assert_eq!(m.parameter_count(), n, "{arch} V={v} built");
            }
        }
    }
}

fn small(arch: Arch) -> ModelConfig {
    ModelConfig::new(arch, 16, 2, 2)
}

fn values(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1().unwrap()
}

#[test]
fn initialisation_follows_pytorch_from_the_seed() {
    let cfg = ModelConfig::new(Arch::TransformerTftWa, 32, 3, 4);
    let a = Model::new(&cfg, 9, &Device::Cpu).unwrap();
    let b = Model::new(&cfg, 9, &Device::Cpu).unwrap();
    let c = Model::new(&cfg, 10, &Device::Cpu).unwrap();
    let (pa, pb, pc) = (named(&a.varmap), named(&b.varmap), named(&c.varmap));
    let get = |p: &[(String, candle_core::Var)], k: &str| {
        values(p.iter().find(|(n, _)| n == k).unwrap().1.as_tensor())
    };
    for ((ka, va), (_, vb)) in pa.iter().zip(&pb) {
        assert_eq!(
            values(va.as_tensor()),
            values(vb.as_tensor()),
            "{ka}: same seed, same values"
        );
    }
    assert_ne!(
        get(&pa, "fc_out.fc_layers.0.weight"),
        get(&pc, "fc_out.fc_layers.0.weight")
    );
    // All layers of a stack start identical (deep copies).
    for stack in [
        "spatial_transformer",
        "temporal_transformer",
        "word_transformer",
    ] {
        for part in [
            "self_attn.in_proj_weight",
            "linear1.weight",
            "linear2.bias",
            "self_attn.out_proj.weight",
        ] {
            let l0 = get(&pa, &format!("{stack}.tfm.layers.0.{part}"));
            for k in 1..3 {
                assert_eq!(
                    l0,
                    get(&pa, &format!("{stack}.tfm.layers.{k}.{part}")),
                    "{stack} layer {k} {part}"
                );
            }
        }
    }
    assert!(get(&pa, "query").iter().all(|&x| x == 0.0));
    assert!(get(&pa, "fc_cast_obj.fc_layers.0.bias")
        .iter()
        .all(|&x| x == 0.0));
    assert!(get(
        &pa,
        "temporal_transformer.tfm.layers.0.self_attn.in_proj_bias"
    )
    .iter()
    .all(|&x| x == 0.0));
    assert!(get(
        &pa,
        "temporal_transformer.tfm.layers.0.self_attn.out_proj.bias"
    )
    .iter()
    .all(|&x| x == 0.0));
    assert!(get(&pa, "temporal_transformer.tfm.norm.weight")
        .iter()
        .all(|&x| x == 1.0));
    let bound = |v: &[f32], b: f64| {
        v.iter().all(|&x| (x as f64).abs() <= b) && v.iter().any(|&x| (x as f64).abs() > b * 0.9)
    };
    assert!(
        bound(
            &get(&pa, "fc_cast_obj.fc_layers.0.weight"),
            (6.0f64 / 39.0).sqrt()
        ),
        "kaiming uniform"
    );
    assert!(
        bound(&get(&pa, "dim_adjust_proj.weight"), 1.0 / 34f64.sqrt()),
        "default Linear"
    );
    assert!(
        bound(
            &get(
                &pa,
                "temporal_transformer.tfm.layers.0.self_attn.in_proj_weight"
            ),
            (6.0f64 / 128.0).sqrt()
        ),
        "xavier"
    );
    let l = Model::new(&ModelConfig::new(Arch::LstmFlat, 32, 2, 1), 1, &Device::Cpu).unwrap();
    let pl = named(&l.varmap);
    assert!(
        bound(&get(&pl, "lstm_scene.bias_hh_l1"), 1.0 / 32f64.sqrt()),
        "LSTM U(±1/√h)"
    );
}

fn batch(b: usize, v: usize, seed: u64) -> (Tensor, Tensor, Tensor, Tensor) {
    let mut r = Seeded::new(seed, 0);
    let dev = Device::Cpu;
    let objs: Vec<f32> = (0..b * 30 * 3 * 39)
        .map(|_| r.range(-1.0, 1.0) as f32)
        .collect();
    let body: Vec<f32> = (0..b * 30 * 3).map(|_| r.range(-1.0, 1.0) as f32).collect();
    let mut descr = vec![0f32; b * 8 * v];
    for i in 0..b {
        for k in 0..(3 + i % 5) {
            descr[(i * 8 + k) * v + 1 + r.index(v - 1)] = 1.0;
        }
    }
    let labels: Vec<f32> = (0..b).map(|i| (i % 2) as f32).collect();
    (
        Tensor::from_vec(objs, (b, 30, 3, 39), &dev).unwrap(),
        Tensor::from_vec(body, (b, 30, 1, 3), &dev).unwrap(),
        Tensor::from_vec(descr, (b, 8, v), &dev).unwrap(),
        Tensor::from_vec(labels, b, &dev).unwrap(),
    )
}

#[test]
fn every_parameter_gets_a_gradient_in_train_mode() {
    let (objs, body, descr, y) = batch(4, 54, 3);
    for arch in Arch::ALL {
        for variant in [SftVariant::Coded, SftVariant::Paper] {
            if variant == SftVariant::Paper
                && !matches!(arch, Arch::TransformerSft | Arch::TransformerSftWa)
            {
                continue;
            }
            let cfg = ModelConfig {
                sft_variant: variant,
                ..small(arch)
            };
            let m = Model::new(&cfg, 1, &Device::Cpu).unwrap();
            let mut rng = Seeded::new(4, 0);
            let p = m
                .forward(&objs, &body, &descr, &mut Mode::Train(&mut rng))
                .unwrap();
            assert_eq!(p.dims(), &[4, 1]);
            let g = backward(&bce_loss(&p, &y).unwrap()).unwrap();
            for (k, v) in named(&m.varmap) {
                let gr = g
                    .get(v.as_tensor())
                    .unwrap_or_else(|| panic!("{arch} {variant:?}: {k} has no gradient"));
                let mx = max_abs(gr);
                assert!(mx > 0.0, "{arch} {variant:?}: {k} has a zero gradient");
            }
        }
    }
}

/// The fused kernels hand their parameters' gradients to `models::backward` directly (a
/// Transformer's encoder stack as one op reading its variables outside candle's graph, the
/// LSTM's `W_hh`, every linear's weight and bias): every parameter gets the gradient the
/// graph candle differentiates alone gives (`kernels::set_direct(false)`), to the bit but
/// for the sign of a zero (candle's `0 + g` makes a −0 +0). On such a graph
/// `Tensor::backward` is an error naming the way out, never gradients silently missing.
#[test]
fn gradients_handed_to_the_store_are_the_ones_candle_gives() {
    use groundlab_worker::models::kernels;
    let (objs, body, descr, y) = batch(4, 54, 6);
    let unsigned = |t: &Tensor| -> Vec<u32> {
        values(t)
            .iter()
            .map(|v| if *v == 0.0 { 0 } else { v.to_bits() })
            .collect()
    };
    // Stacks of one layer and of three (the stack op in both).
    for (arch, layers) in Arch::ALL.into_iter().flat_map(|a| [(a, 1), (a, 3)]) {
        let m = Model::new(&ModelConfig::new(arch, 16, layers, 2), 8, &Device::Cpu).unwrap();
        let loss = |direct: bool| {
            kernels::set_direct(direct);
            let mut rng = Seeded::new(2, 0);
            let p = m.forward(&objs, &body, &descr, &mut Mode::Train(&mut rng));
            kernels::set_direct(true);
            bce_loss(&p.unwrap(), &y).unwrap()
        };
        let handed = loss(true);
        let err = handed.backward().map(|_| ()).unwrap_err().to_string();
        assert!(err.contains("kernels::backward"), "{arch} ×{layers}: {err}");
        let handed = backward(&handed).unwrap();
        let candles = loss(false).backward().unwrap();
        for (k, v) in named(&m.varmap) {
            let (a, b) = (handed.get(v.as_tensor()), candles.get(v.as_tensor()));
            let (a, b) = (
                a.unwrap_or_else(|| panic!("{arch} ×{layers}: {k}: no gradient handed")),
                b.unwrap_or_else(|| panic!("{arch} ×{layers}: {k}: no gradient from candle")),
            );
            assert_eq!(unsigned(a), unsigned(b), "{arch} ×{layers}: {k}");
        }
    }
}

/// Six training steps at once (UT, LSTM-flat, TFT, twice), each started on the kernels'
/// pool: while a kernel of one waits for its parallel loop, rayon may run another's whole
/// backward on the waiting thread, and each must still get its own gradients, the ones it
/// gets alone. (A thread's collected gradients reset instead of restored after such a
/// nested backward failed this test 2 times in 2.)
#[test]
fn steps_at_once_on_the_pool_each_get_their_own_gradients() {
    use groundlab_worker::models::kernels::on_pool;
    let (objs, body, descr, y) = batch(16, 54, 9);
    let grads_of = |arch: Arch| -> Vec<Vec<f32>> {
        let m = Model::new(&ModelConfig::new(arch, 64, 3, 2), 3, &Device::Cpu).unwrap();
        let mut rng = Seeded::new(5, 0);
        on_pool(|| {
            let p = m.forward(&objs, &body, &descr, &mut Mode::Train(&mut rng));
            let g = backward(&bce_loss(&p.unwrap(), &y).unwrap()).unwrap();
            named(&m.varmap)
                .iter()
                .map(|(k, v)| {
                    values(
                        g.get(v.as_tensor())
                            .unwrap_or_else(|| panic!("{arch}: {k}")),
                    )
                })
                .collect()
        })
    };
    let archs = [Arch::TransformerUt, Arch::LstmFlat, Arch::TransformerTft].repeat(2);
    let alone: Vec<_> = archs.iter().map(|&a| grads_of(a)).collect();
    for round in 0..4 {
        let together: Vec<_> = std::thread::scope(|s| {
            let runs: Vec<_> = archs
                .iter()
                .map(|&a| s.spawn(move || grads_of(a)))
                .collect();
            runs.into_iter().map(|r| r.join().unwrap()).collect()
        });
        for ((a, t), arch) in alone.iter().zip(&together).zip(&archs) {
            assert!(
                a == t,
                "round {round}: {arch}'s gradients changed beside the others"
            );
        }
    }
}

#[test]
fn dropout_is_seeded_and_off_in_eval() {
    let (objs, body, descr, _) = batch(3, 54, 5);
    let m = Model::new(&small(Arch::TransformerUt), 2, &Device::Cpu).unwrap();
    let run = |seed: u64| {
        let mut r = Seeded::new(seed, 0);
        values(
            &m.forward(&objs, &body, &descr, &mut Mode::Train(&mut r))
                .unwrap(),
        )
    };
    assert_eq!(run(1), run(1));
    assert_ne!(run(1), run(2));
    let e1 = values(&m.forward(&objs, &body, &descr, &mut Mode::Eval).unwrap());
    let e2 = values(&m.forward(&objs, &body, &descr, &mut Mode::Eval).unwrap());
    assert_eq!(e1, e2);
    assert_ne!(e1, run(1));
}

#[test]
fn state_dict_round_trips_with_the_pe_buffer() {
    let cfg = small(Arch::TransformerSftWa);
    let a = Model::new(&cfg, 3, &Device::Cpu).unwrap();
    let sd = a.state_dict().unwrap();
    assert_eq!(sd["pe.pe"].dims(), &[5000, 1, 16]);
    let b = Model::new(&cfg, 4, &Device::Cpu).unwrap();
    b.load_tensors(&sd).unwrap();
    let (objs, body, descr, _) = batch(2, 54, 6);
    let pa = values(&a.forward(&objs, &body, &descr, &mut Mode::Eval).unwrap());
    let pb = values(&b.forward(&objs, &body, &descr, &mut Mode::Eval).unwrap());
    assert_eq!(pa, pb);
}

#[test]
fn the_inference_twin_gives_the_eval_forward_and_records_no_graph() {
    let (objs, body, descr, _) = batch(4, 54, 7);
    for arch in Arch::ALL {
        let m = Model::new(&small(arch), 5, &Device::Cpu).unwrap();
        let twin = m.inference().unwrap();
        let want = m.forward(&objs, &body, &descr, &mut Mode::Eval).unwrap();
        let got = twin.forward(&objs, &body, &descr, &mut Mode::Eval).unwrap();
        assert_eq!(values(&got), values(&want), "{arch}");
        // No graph: the twin's output has no gradient to give (the model's does).
        assert!(backward(&want.sum_all().unwrap()).is_ok());
        let grads = backward(&got.sum_all().unwrap()).unwrap();
        assert!(
            named(&m.varmap)
                .iter()
                .all(|(_, v)| grads.get(v.as_tensor()).is_none()),
            "{arch}: the twin's forward reached a variable"
        );
        // It shares the weights' storage: an in-place update of the model (as Adam's) is
        // what the twin computes with.
        for (_, v) in named(&m.varmap) {
            v.set(&(v.as_tensor() * 0.5).unwrap()).unwrap();
        }
        let want = values(&m.forward(&objs, &body, &descr, &mut Mode::Eval).unwrap());
        assert_ne!(want, values(&got), "{arch}");
        assert_eq!(
            values(&twin.forward(&objs, &body, &descr, &mut Mode::Eval).unwrap()),
            want,
            "{arch}"
        );
    }
}
