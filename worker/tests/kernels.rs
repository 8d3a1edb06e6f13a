//! Every fused CPU kernel against the same function written with candle's differentiable
//! primitives: outputs and the gradients of every input, on odd shapes.

mod common;
use candle_core::{Device, Tensor, Var, D};
use common::max_abs;
use groundlab_worker::models::kernels::{self, Mask, Rows};
use groundlab_worker::rng::{Seeded, Source};

fn random(r: &mut Seeded, shape: &[usize], lo: f64, hi: f64) -> Var {
    let n = shape.iter().product();
    let v = (0..n).map(|_| r.range(lo, hi) as f32).collect();
    Var::from_tensor(&Tensor::from_vec(v, shape, &Device::Cpu).unwrap()).unwrap()
}

/// The bits of every element of `t`, for comparisons that allow no rounding.
fn bits(t: &Tensor) -> Vec<u32> {
    let v = t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    v.iter().map(|x| x.to_bits()).collect()
}

/// `f` (fused) and `g` (composite) agree in value and in the gradient of `Σ w ⊙ out` with
/// respect to each input.
fn agree(
    name: &str,
    inputs: &[&Var],
    f: impl Fn() -> Tensor,
    g: impl Fn() -> Tensor,
    tol: f32,
    r: &mut Seeded,
) {
    let a = f();
    let b = g();
    assert_eq!(a.dims(), b.dims(), "{name}: shapes");
    let d = max_abs(&(&a - &b).unwrap());
    assert!(
        d <= tol * max_abs(&b).max(1.0),
        "{name}: outputs differ by {d}"
    );
    let w = random(r, a.dims(), -1.0, 1.0);
    let ga = kernels::backward(&(a * w.as_tensor()).unwrap().sum_all().unwrap()).unwrap();
    let gb = kernels::backward(&(b * w.as_tensor()).unwrap().sum_all().unwrap()).unwrap();
    for (k, v) in inputs.iter().enumerate() {
        let x = ga
            .get(v.as_tensor())
            .unwrap_or_else(|| panic!("{name}: no gradient for input {k}"));
        let y = gb.get(v.as_tensor()).expect("composite gradient");
        let d = max_abs(&(x - y).unwrap());
        let scale = max_abs(y);
        assert!(scale > 0.0, "{name}: input {k} has a zero gradient");
        assert!(
            d <= tol * scale.max(1.0),
            "{name}: gradient of input {k} differs by {d} (max {scale})"
        );
    }
}

#[test]
fn linear_with_and_without_relu() {
    let mut r = Seeded::new(1, 0);
    let x = random(&mut r, &[37, 19], -1.0, 1.0);
    let w = random(&mut r, &[23, 19], -1.0, 1.0);
    let b = random(&mut r, &[23], -1.0, 1.0);
    for relu in [false, true] {
        agree(
            &format!("linear relu={relu}"),
            &[&x, &w, &b],
            || kernels::linear(x.as_tensor(), w.as_tensor(), b.as_tensor(), relu).unwrap(),
            || {
                let y = x
                    .as_tensor()
                    .matmul(&w.as_tensor().t().unwrap())
                    .unwrap()
                    .broadcast_add(b.as_tensor())
                    .unwrap();
                if relu {
                    y.relu().unwrap()
                } else {
                    y
                }
            },
            1e-5,
            &mut r,
        );
    }
}

/// At a size where gemm splits the product between the threads itself, and at one where
/// the kernels split its rows into blocks (2,100 rows: six blocks of 352 rows, a shorter
/// last one; forward and `d x`).
#[test]
fn linear_at_sizes_the_gemm_runs_in_parallel_or_in_row_blocks() {
    let mut r = Seeded::new(2, 0);
    for (rows, out, inp) in [(300, 140, 130), (2100, 40, 48)] {
        let x = random(&mut r, &[rows, inp], -1.0, 1.0);
        let w = random(&mut r, &[out, inp], -0.2, 0.2);
        let b = random(&mut r, &[out], -1.0, 1.0);
        agree(
            &format!("linear {rows}x{inp} -> {out}"),
            &[&x, &w, &b],
            || kernels::linear(x.as_tensor(), w.as_tensor(), b.as_tensor(), true).unwrap(),
            || {
                x.as_tensor()
                    .matmul(&w.as_tensor().t().unwrap())
                    .unwrap()
                    .broadcast_add(b.as_tensor())
                    .unwrap()
                    .relu()
                    .unwrap()
            },
            1e-5,
            &mut r,
        );
    }
}

/// `on_pool` moves its closure onto a thread of the pool and hands back its value; called
/// from a pool thread it runs the closure where it is.
#[test]
fn on_pool_runs_on_a_pool_thread() {
    assert_eq!(
        rayon::current_thread_index(),
        None,
        "the test thread is not the pool's"
    );
    let (outer, inner) = kernels::on_pool(|| {
        let outer = rayon::current_thread_index();
        (outer, kernels::on_pool(rayon::current_thread_index))
    });
    assert!(outer.is_some(), "the closure ran outside the pool");
    assert_eq!(inner, outer, "a nested call moved to another thread");
}

#[test]
fn layer_norm() {
    let mut r = Seeded::new(3, 0);
    let x = random(&mut r, &[41, 24], -3.0, 5.0);
    let w = random(&mut r, &[24], 0.5, 1.5);
    let b = random(&mut r, &[24], -1.0, 1.0);
    agree(
        "layer_norm",
        &[&x, &w, &b],
        || kernels::layer_norm(x.as_tensor(), w.as_tensor(), b.as_tensor(), 1e-5).unwrap(),
        || {
            let x = x.as_tensor();
            let mean = x.mean_keepdim(D::Minus1).unwrap();
            let xc = x.broadcast_sub(&mean).unwrap();
            let var = xc.sqr().unwrap().mean_keepdim(D::Minus1).unwrap();
            xc.broadcast_div(&(var + 1e-5).unwrap().sqrt().unwrap())
                .unwrap()
                .broadcast_mul(w.as_tensor())
                .unwrap()
                .broadcast_add(b.as_tensor())
                .unwrap()
        },
        1e-5,
        &mut r,
    );
}

#[test]
fn sequences_are_the_concatenations_they_replace() {
    use kernels::Assembly;
    let mut r = Seeded::new(4, 0);
    // Odd sizes: 3 samples, 5 steps, 3 objects, a tail of 4 rows, 7 features; and a
    // one-row tail (word aggregation leaves one word token before the query).
    for (rows, name) in [(4, "tail 4"), (1, "tail 1")] {
        let (b, t, n, h) = (3, 5, 3, 7);
        let o = random(&mut r, &[b, t, n, h], -2.0, 2.0);
        let bd = random(&mut r, &[b, t, 1, h], -2.0, 2.0);
        let tail = random(&mut r, &[b, rows, h], -2.0, 2.0);
        // SFT's candle form: every tail row repeated at each step, `[B, T, K, h]`.
        let k = n + 1 + rows;
        let y1 = || {
            let tb = tail
                .unsqueeze(1)
                .unwrap()
                .broadcast_as((b, t, rows, h))
                .unwrap();
            Tensor::cat(&[o.as_tensor(), bd.as_tensor(), &tb], 2).unwrap()
        };
        type Composite<'a> = Box<dyn Fn() -> Tensor + 'a>;
        let cases: [(Assembly, f32, Composite); 4] = [
            (
                Assembly::Joint,
                0.0,
                Box::new(|| {
                    let parts = [
                        o.reshape((b, t * n, h)).unwrap(),
                        bd.reshape((b, t, h)).unwrap(),
                        tail.as_tensor().clone(),
                    ];
                    Tensor::cat(&parts, 1).unwrap()
                }),
            ),
            (
                Assembly::PerEntity,
                1e-6,
                Box::new(|| {
                    let e = n + 1;
                    let x = Tensor::cat(&[o.as_tensor(), bd.as_tensor()], 2)
                        .unwrap()
                        .permute((0, 2, 1, 3))
                        .unwrap()
                        .reshape((b * e, t, h))
                        .unwrap();
                    let tb = tail
                        .unsqueeze(1)
                        .unwrap()
                        .broadcast_as((b, e, rows, h))
                        .unwrap()
                        .reshape((b * e, rows, h))
                        .unwrap();
                    Tensor::cat(&[&x, &tb], 1).unwrap()
                }),
            ),
            // As coded: per token over time.
            (
                Assembly::PerToken,
                1e-6,
                Box::new(|| {
                    y1().permute((0, 2, 1, 3))
                        .unwrap()
                        .reshape((b * k, t, h))
                        .unwrap()
                }),
            ),
            // The paper's variant: per step over the tokens.
            (
                Assembly::PerStep,
                1e-6,
                Box::new(|| y1().reshape((b * t, k, h)).unwrap()),
            ),
        ];
        for (how, tol, composite) in cases {
            agree(
                &format!("sequences, {how:?}, {name}"),
                &[&o, &bd, &tail],
                || kernels::sequences(&o, &bd, &tail, how).unwrap(),
                composite,
                tol,
                &mut r,
            );
        }
    }
    // An empty part is an error, not a panic.
    let o = random(&mut r, &[2, 3, 3, 4], -1.0, 1.0);
    let bd = random(&mut r, &[2, 3, 1, 4], -1.0, 1.0);
    let empty = Tensor::zeros((2, 0, 4), candle_core::DType::F32, &Device::Cpu).unwrap();
    let e = kernels::sequences(&o, &bd, &empty, Assembly::Joint).unwrap_err();
    assert!(e.to_string().contains("none empty"), "{e}");
}

#[test]
fn dropout_is_the_hashed_mask_and_keeps_about_one_minus_p() {
    let mut r = Seeded::new(4, 0);
    let shape = [5, 7, 1001];
    let n: usize = shape.iter().product();
    let x = random(&mut r, &shape, -1.0, 1.0);
    let m = Mask { seed: 99, p: 0.1 };
    let mask = Tensor::from_vec(m.values(n), &shape, &Device::Cpu).unwrap();
    agree(
        "dropout",
        &[&x],
        || kernels::dropout(x.as_tensor(), m).unwrap(),
        || (x.as_tensor() * &mask).unwrap(),
        0.0,
        &mut r,
    );
    let kept = m.values(n).iter().filter(|&&v| v > 0.0).count() as f64 / n as f64;
    assert!((kept - 0.9).abs() < 0.01, "kept {kept}");
    // Neighbouring elements are independent: both kept about 0.81 of the time.
    let v = m.values(n);
    let both = v.windows(2).filter(|w| w[0] > 0.0 && w[1] > 0.0).count() as f64 / (n - 1) as f64;
    assert!((both - 0.81).abs() < 0.012, "neighbours both kept {both}");
    assert_ne!(m.values(64), Mask { seed: 100, p: 0.1 }.values(64));
}

/// Attention from primitives: per head softmax(q kᵀ/√dh) (⊙ mask) v.
fn attention_composite(qkv: &Tensor, heads: usize, mask: Option<Mask>) -> Tensor {
    let (n, l, h3) = qkv.dims3().unwrap();
    let h = h3 / 3;
    let dh = h / heads;
    let split = |k: usize| {
        qkv.narrow(2, k * h, h)
            .unwrap()
            .reshape((n, l, heads, dh))
            .unwrap()
            .transpose(1, 2)
            .unwrap()
            .contiguous()
            .unwrap()
    };
    let (q, k, v) = (split(0), split(1), split(2));
    let s = (q.matmul(&k.t().unwrap()).unwrap() * (1.0 / (dh as f64).sqrt())).unwrap();
    let mut p = groundlab_worker::models::nn::softmax_last(&s).unwrap();
    if let Some(m) = mask {
        let vals = m.values(n * heads * l * l);
        // The documented index order.
        assert_eq!(
            kernels::attention_mask_index(1, 2, 3, 4, heads, l),
            ((heads + 2) * l + 3) * l + 4
        );
        p = (p * Tensor::from_vec(vals, (n, heads, l, l), &Device::Cpu).unwrap()).unwrap();
    }
    p.matmul(&v)
        .unwrap()
        .transpose(1, 2)
        .unwrap()
        .reshape((n, l, h))
        .unwrap()
}

#[test]
fn attention_with_and_without_dropout() {
    let mut r = Seeded::new(5, 0);
    for (n, l, h, heads) in [(3, 11, 16, 4), (2, 129, 32, 2), (5, 9, 8, 1)] {
        let qkv = random(&mut r, &[n, l, 3 * h], -2.0, 2.0);
        for mask in [None, Some(Mask { seed: 7, p: 0.1 })] {
            agree(
                &format!("attention {n}×{l}×{h}/{heads} mask={}", mask.is_some()),
                &[&qkv],
                || kernels::attention(qkv.as_tensor(), heads, mask).unwrap(),
                || attention_composite(qkv.as_tensor(), heads, mask),
                2e-5,
                &mut r,
            );
        }
    }
}

/// The recurrence from primitives, every step's output.
fn lstm_composite(xi: &Tensor, whh: &Tensor) -> Tensor {
    let (b, len, h4) = xi.dims3().unwrap();
    let h = h4 / 4;
    let sig = |t: &Tensor| groundlab_worker::models::nn::sigmoid(t).unwrap();
    let mut hs = Tensor::zeros((b, h), xi.dtype(), xi.device()).unwrap();
    let mut cs = hs.clone();
    let mut outs = vec![];
    for t in 0..len {
        let g = (xi.narrow(1, t, 1).unwrap().squeeze(1).unwrap()
            + hs.matmul(&whh.t().unwrap()).unwrap())
        .unwrap();
        let i = sig(&g.narrow(1, 0, h).unwrap());
        let f = sig(&g.narrow(1, h, h).unwrap());
        let gg = g.narrow(1, 2 * h, h).unwrap().tanh().unwrap();
        let o = sig(&g.narrow(1, 3 * h, h).unwrap());
        cs = ((f * &cs).unwrap() + (i * gg).unwrap()).unwrap();
        hs = (o * cs.tanh().unwrap()).unwrap();
        outs.push(hs.clone());
    }
    Tensor::stack(&outs, 1).unwrap()
}

#[test]
fn lstm_layer() {
    let mut r = Seeded::new(6, 0);
    for (b, len, d_in, h) in [(3, 7, 4, 5), (70, 12, 9, 64), (1, 2, 3, 3)] {
        let x = random(&mut r, &[b, len, d_in], -1.5, 1.5);
        let wih = random(&mut r, &[4 * h, d_in], -0.5, 0.5);
        let bias = random(&mut r, &[4 * h], -0.5, 0.5);
        let whh = random(&mut r, &[4 * h, h], -0.5, 0.5);
        let (x_, wih_, bias_, whh_) = (
            x.as_tensor(),
            wih.as_tensor(),
            bias.as_tensor(),
            whh.as_tensor(),
        );
        agree(
            &format!("lstm {b}×{len}×{d_in}→{h}"),
            &[&x, &wih, &bias, &whh],
            || kernels::lstm_layer(x_, wih_, bias_, whh_).unwrap(),
            || {
                let xi = x_
                    .broadcast_matmul(&wih_.t().unwrap())
                    .unwrap()
                    .broadcast_add(bias_)
                    .unwrap();
                lstm_composite(&xi, whh_)
            },
            2e-5,
            &mut r,
        );
    }
}

/// The positional table added inside dropout's pass gives the bits of the broadcast add and
/// the dropout as two ops, output and gradient, for the layouts the Transformers use (a
/// table along time for `[B, T, N, h]` objects, along words for `[B, S, h]`) and without a
/// mask (eval mode); the table gets no gradient.
#[test]
fn positions_added_inside_dropout_give_the_two_ops_bits() {
    let mut r = Seeded::new(9, 0);
    // (x's shape, the table's broadcast shape, its rows, rows of x to a position)
    let cases: [(&[usize], &[usize], usize, usize); 3] = [
        (&[5, 7, 3, 24], &[1, 7, 1, 24], 7, 3),
        (&[9, 11, 40], &[1, 11, 40], 11, 1),
        (&[300, 2, 1, 130], &[1, 2, 1, 130], 2, 1),
    ];
    for (k, (xs, ps, period, inner)) in cases.into_iter().enumerate() {
        let x = random(&mut r, xs, -1.0, 1.0);
        let pe = random(&mut r, ps, -1.0, 1.0).as_tensor().detach();
        let table = pe.reshape((period, xs[xs.len() - 1])).unwrap();
        let w = random(&mut r, xs, -1.0, 1.0);
        for mask in [
            Some(Mask {
                seed: 77 + k as u64,
                p: 0.1,
            }),
            None,
        ] {
            let fused = kernels::add_positions(x.as_tensor(), &table, inner, mask).unwrap();
            let sum = x.as_tensor().broadcast_add(&pe).unwrap();
            let two = match mask {
                Some(m) => kernels::dropout(&sum, m).unwrap(),
                None => sum,
            };
            assert_eq!(bits(&fused), bits(&two), "case {k}, {mask:?}: outputs");
            let gf = (&fused * w.as_tensor()).unwrap().sum_all().unwrap();
            let gf = kernels::backward(&gf).unwrap();
            let gt = (&two * w.as_tensor()).unwrap().sum_all().unwrap();
            let gt = kernels::backward(&gt).unwrap();
            let (a, b) = (
                gf.get(x.as_tensor()).unwrap(),
                gt.get(x.as_tensor()).unwrap(),
            );
            assert_eq!(bits(a), bits(b), "case {k}, {mask:?}: gradients");
            assert!(
                gf.get(&table).is_none() && gf.get(&pe).is_none(),
                "case {k}: the table got a gradient"
            );
        }
    }
}

/// A Transformer's input tokens as one op (`kernels::tokens`: the input encoder's two
/// layers, the positions and dropout, the flagged projection) give the bits of the separate
/// ops, output and every parameter's gradient (but for the sign of a zero, which candle's
/// `0 + g` between the ops makes +0), with and without a mask, for the objects' layout (a
/// table along time, several rows a position) and the words' (one row a position); the data
/// gets no gradient. Its parameters are read outside candle's graph: `Tensor::backward`
/// refuses it, which shows the one op ran.
#[test]
fn input_tokens_as_one_op_give_the_separate_ops_bits() {
    let mut r = Seeded::new(10, 0);
    let h = 24;
    // (rows of x, its width, the table's rows, rows of x to a position)
    for (k, (m, d_in, period, inner)) in [(3 * 5 * 4, 39, 5, 4), (6 * 9, 50, 9, 1)]
        .into_iter()
        .enumerate()
    {
        let x = random(&mut r, &[m, d_in], -1.0, 1.0).as_tensor().detach();
        let params = [
            random(&mut r, &[h, d_in], -0.5, 0.5),
            random(&mut r, &[h], -0.5, 0.5),
            random(&mut r, &[h, h], -0.5, 0.5),
            random(&mut r, &[h], -0.5, 0.5),
            random(&mut r, &[h, h], -0.5, 0.5),
            random(&mut r, &[h], -0.5, 0.5),
        ];
        let t = |i: usize| params[i].as_tensor();
        let table = random(&mut r, &[period, h], -1.0, 1.0).as_tensor().detach();
        let out = random(&mut r, &[m, h], -1.0, 1.0);
        let layers = [(t(0), t(1), true), (t(2), t(3), false)];
        for mask in [
            Some(Mask {
                seed: 31 + k as u64,
                p: 0.25,
            }),
            None,
        ] {
            let pe = kernels::Positions {
                table: &table,
                inner,
            };
            let one = kernels::tokens(&x, &layers, pe, mask, (t(4), t(5))).unwrap();
            let mut y = x.clone();
            for (w, b, relu) in layers {
                y = kernels::linear(&y, w, b, relu).unwrap();
            }
            let y = kernels::add_positions(&y, &table, inner, mask).unwrap();
            let ops = kernels::linear(&y, t(4), t(5), false).unwrap();
            assert_eq!(bits(&one), bits(&ops), "case {k}, {mask:?}: outputs");
            let loss = |y: &Tensor| (y * out.as_tensor()).unwrap().sum_all().unwrap();
            let err = loss(&one).backward().map(|_| ()).unwrap_err().to_string();
            assert!(err.contains("kernels::backward"), "case {k}: {err}");
            let (g1, g2) = (
                kernels::backward(&loss(&one)).unwrap(),
                kernels::backward(&loss(&ops)).unwrap(),
            );
            for (i, p) in params.iter().enumerate() {
                let (a, b) = (g1.get(p.as_tensor()), g2.get(p.as_tensor()));
                let (a, b) = (
                    a.unwrap_or_else(|| panic!("case {k}: parameter {i}: no gradient")),
                    b.expect("the separate ops' gradient"),
                );
                let d = differing(a, b);
                assert_eq!(d, 0, "case {k}, {mask:?}: parameter {i}: {d} floats differ");
                assert!(values_nonzero(a), "case {k}: parameter {i}: all zero");
            }
            assert!(g1.get(&x).is_none(), "case {k}: the data got a gradient");
        }
    }
}

/// The encoder stack over the sequences it assembles itself (`kernels::encoder_stack_over`)
/// gives the bits of the assembly and the stack as two ops, output and every gradient (the
/// stack's parameters and the three parts; but for the sign of a zero), for each of the four
/// layouts, stacks of one and two layers, with masks and without.
#[test]
fn the_stack_over_its_own_sequences_gives_the_two_ops_bits() {
    use kernels::Assembly;
    let mut r = Seeded::new(12, 0);
    let (b, t, n, rr, h, heads) = (3, 4, 2, 3, 16, 4);
    let o = random(&mut r, &[b, t, n, h], -1.0, 1.0);
    let bd = random(&mut r, &[b, t, 1, h], -1.0, 1.0);
    let tail = random(&mut r, &[b, rr, h], -1.0, 1.0);
    let layers: Vec<Vec<Var>> = (0..2).map(|_| random_layer(&mut r, h)).collect();
    let hows = [
        Assembly::Joint,
        Assembly::PerEntity,
        Assembly::PerToken,
        Assembly::PerStep,
    ];
    for (how, depth, masked) in hows
        .into_iter()
        .flat_map(|how| [(how, 1, true), (how, 2, true), (how, 2, false)])
    {
        let ps: Vec<_> = layers[..depth].iter().map(|l| layer_params(l)).collect();
        let masks = |k: u64| {
            masked.then(|| {
                [1, 2, 3, 4].map(|i| Mask {
                    seed: 10 * k + i,
                    p: 0.2,
                })
            })
        };
        let ms = || (0..depth as u64).map(masks).collect::<Vec<_>>();
        let parts = (o.as_tensor(), bd.as_tensor(), tail.as_tensor());
        let case = format!("{how:?}, {depth} layers, masks {masked}");
        let one =
            kernels::encoder_stack_over(parts, how, &ps, heads, ms(), Rows::Last, true).unwrap();
        let x = kernels::sequences(parts.0, parts.1, parts.2, how).unwrap();
        let two = kernels::encoder_stack(&x, &ps, heads, ms(), Rows::Last, true).unwrap();
        assert_eq!(bits(&one), bits(&two), "{case}: outputs");
        let w = random(&mut r, one.dims(), -1.0, 1.0);
        let loss = |y: &Tensor| (y * w.as_tensor()).unwrap().sum_all().unwrap();
        let (g1, g2) = (
            kernels::backward(&loss(&one)).unwrap(),
            kernels::backward(&loss(&two)).unwrap(),
        );
        let mut vars: Vec<&Var> = vec![&o, &bd, &tail];
        vars.extend(layers[..depth].iter().flatten());
        for (i, v) in vars.into_iter().enumerate() {
            let (a, b) = (g1.get(v.as_tensor()), g2.get(v.as_tensor()));
            let a = a.unwrap_or_else(|| panic!("{case}: input {i}: no gradient"));
            let d = differing(a, b.expect("the two ops' gradient"));
            assert_eq!(d, 0, "{case}: input {i}: {d} floats differ");
            assert!(values_nonzero(a), "{case}: input {i}: all zero");
        }
    }
}

/// How many elements of `a` and `b` differ in their bits, a zero's sign aside.
fn differing(a: &Tensor, b: &Tensor) -> usize {
    let unsigned = |t: &Tensor| -> Vec<u32> {
        bits(t)
            .into_iter()
            .map(|b| if b == 0x8000_0000 { 0 } else { b })
            .collect()
    };
    let (a, b) = (unsigned(a), unsigned(b));
    assert_eq!(a.len(), b.len(), "shapes");
    a.iter().zip(&b).filter(|(x, y)| x != y).count()
}

fn values_nonzero(t: &Tensor) -> bool {
    t.flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap()
        .iter()
        .any(|v| *v != 0.0)
}

/// An input no parameter reaches (a first layer's: the data) gets no gradient from the
/// linear and LSTM kernels, which skip its product, and every parameter's gradient is then
/// the same to the bit as when the input is a variable.
#[test]
fn an_input_no_parameter_reaches_gets_no_gradient_and_changes_no_bit() {
    let mut r = Seeded::new(8, 0);
    // The gradients of `Σ w ⊙ f(x)` for the parameters, and whether x got one.
    let grads = |x: &Tensor, params: &[&Var], f: &dyn Fn(&Tensor) -> Tensor, w: &Tensor| {
        let g = kernels::backward(&(f(x) * w).unwrap().sum_all().unwrap()).unwrap();
        let ps: Vec<Vec<u32>> = params
            .iter()
            .map(|p| bits(g.get(p.as_tensor()).expect("a parameter's gradient")))
            .collect();
        (ps, g.get(x).is_some())
    };
    for relu in [false, true] {
        let x = random(&mut r, &[300, 37], -1.0, 1.0);
        let w = random(&mut r, &[41, 37], -0.5, 0.5);
        let b = random(&mut r, &[41], -0.5, 0.5);
        let out = random(&mut r, &[300, 41], -1.0, 1.0);
        let f = |x: &Tensor| kernels::linear(x, w.as_tensor(), b.as_tensor(), relu).unwrap();
        let (tracked, got) = grads(x.as_tensor(), &[&w, &b], &f, out.as_tensor());
        assert!(
            got,
            "linear relu={relu}: a variable input gets its gradient"
        );
        let data = x.as_tensor().detach();
        let (plain, got) = grads(&data, &[&w, &b], &f, out.as_tensor());
        assert!(!got, "linear relu={relu}: the data got a gradient");
        assert_eq!(
            tracked, plain,
            "linear relu={relu}: parameter gradients differ"
        );
    }
    let (bsz, len, d_in, h) = (40, 9, 13, 48);
    let x = random(&mut r, &[bsz, len, d_in], -1.5, 1.5);
    let wih = random(&mut r, &[4 * h, d_in], -0.3, 0.3);
    let bias = random(&mut r, &[4 * h], -0.3, 0.3);
    let whh = random(&mut r, &[4 * h, h], -0.3, 0.3);
    let out = random(&mut r, &[bsz, len, h], -1.0, 1.0);
    let f = |x: &Tensor| {
        kernels::lstm_layer(x, wih.as_tensor(), bias.as_tensor(), whh.as_tensor()).unwrap()
    };
    let params = [&wih, &bias, &whh];
    let (tracked, got) = grads(x.as_tensor(), &params, &f, out.as_tensor());
    assert!(got, "lstm: a variable input gets its gradient");
    let (plain, got) = grads(&x.as_tensor().detach(), &params, &f, out.as_tensor());
    assert!(!got, "lstm: the data got a gradient");
    assert_eq!(tracked, plain, "lstm: parameter gradients differ");
}

#[test]
fn the_vectorisable_exp_is_within_two_ulps_of_libm() {
    let mut worst = 0f64;
    let mut x = -87.0f32;
    while x <= 88.0 {
        let (a, b) = (kernels::exp(x) as f64, (x as f64).exp());
        worst = worst.max(((a - b) / b).abs());
        x += 0.001_3;
    }
    assert!(worst < 2.5e-7, "relative error {worst}");
    assert!(kernels::exp(-1000.0) < 1e-37 && kernels::exp(-1000.0) >= 0.0);
    assert_eq!(kernels::exp(0.0), 1.0);
}

/// The fused encoder layer against the same layer from the separate kernels and candle
/// ops (residuals, masks), in train mode and without dropout.
/// An encoder layer's twelve parameters at random, in `EncoderParams` order (LayerNorm
/// weights around 1).
fn random_layer(r: &mut Seeded, h: usize) -> Vec<Var> {
    let w = |r: &mut Seeded, s: &[usize]| random(r, s, -0.4, 0.4);
    vec![
        w(r, &[3 * h, h]),
        w(r, &[3 * h]),
        w(r, &[h, h]),
        w(r, &[h]),
        w(r, &[h, h]),
        w(r, &[h]),
        w(r, &[h, h]),
        w(r, &[h]),
        random(r, &[h], 0.5, 1.5),
        w(r, &[h]),
        random(r, &[h], 0.5, 1.5),
        w(r, &[h]),
    ]
}

fn layer_params(ps: &[Var]) -> kernels::EncoderParams<'_> {
    let t = |k: usize| ps[k].as_tensor();
    kernels::EncoderParams {
        in_proj_weight: t(0),
        in_proj_bias: t(1),
        out_proj_weight: t(2),
        out_proj_bias: t(3),
        linear1_weight: t(4),
        linear1_bias: t(5),
        linear2_weight: t(6),
        linear2_bias: t(7),
        norm1_weight: t(8),
        norm1_bias: t(9),
        norm2_weight: t(10),
        norm2_bias: t(11),
    }
}

#[test]
fn encoder_layer_equals_its_parts() {
    let mut r = Seeded::new(8, 0);
    let (n, l, h, heads) = (3, 13, 16, 4);
    let x = random(&mut r, &[n, l, h], -2.0, 2.0);
    let ps = random_layer(&mut r, h);
    let t = |k: usize| ps[k].as_tensor();
    let params = layer_params(&ps);
    let lin = |x: &Tensor, k: usize, relu: bool| {
        let y = kernels::linear(
            &x.reshape((n * l, x.dim(2).unwrap())).unwrap(),
            t(k),
            t(k + 1),
            relu,
        )
        .unwrap();
        y.reshape((n, l, t(k).dim(0).unwrap())).unwrap()
    };
    let drop = |x: Tensor, m: Option<Mask>| match m {
        Some(m) => kernels::dropout(&x, m).unwrap(),
        None => x,
    };
    let mut inputs: Vec<&Var> = vec![&x];
    inputs.extend(ps.iter());
    // Every combination of masks and of keeping the softmax for backward or recomputing it.
    for (masks, keep) in [
        None,
        Some([11, 12, 13, 14].map(|seed| Mask { seed, p: 0.2 })),
    ]
    .into_iter()
    .flat_map(|m| [(m, false), (m, true)])
    {
        let m = |k: usize| masks.map(|ms| ms[k]);
        agree(
            &format!("encoder layer masks={} keep={keep}", masks.is_some()),
            &inputs,
            || {
                kernels::encoder_layer(x.as_tensor(), &params, heads, masks, Rows::All, keep)
                    .unwrap()
            },
            || {
                let qkv = lin(x.as_tensor(), 0, false);
                let o = kernels::attention(&qkv, heads, m(0)).unwrap();
                let a = drop(lin(&o, 2, false), m(1));
                let x1 =
                    kernels::layer_norm(&(x.as_tensor() + a).unwrap(), t(8), t(9), 1e-5).unwrap();
                let f = drop(lin(&x1, 4, true), m(2));
                let f2 = drop(lin(&f, 6, false), m(3));
                kernels::layer_norm(&(x1 + f2).unwrap(), t(10), t(11), 1e-5).unwrap()
            },
            2e-5,
            &mut r,
        );
        // The last position alone (what `reduce` reads) equals the full layer's last row,
        // masks included, and so do the gradients flowing back from it.
        agree(
            &format!("last-position layer masks={}", masks.is_some()),
            &inputs,
            || {
                kernels::encoder_layer(x.as_tensor(), &params, heads, masks, Rows::Last, keep)
                    .unwrap()
            },
            || {
                kernels::encoder_layer(x.as_tensor(), &params, heads, masks, Rows::All, keep)
                    .unwrap()
                    .narrow(1, l - 1, 1)
                    .unwrap()
            },
            2e-5,
            &mut r,
        );
    }
}

/// Inference with shared traces: `gathered_sequences` equals `sequences` of the gathered
/// parts, value for value, in every layout; an encoder layer given its input projection
/// equals the layer that projects, for all positions and for the last alone; a bad trace
/// index is refused with its value.
#[test]
fn shared_trace_inference_equals_the_per_pair_kernels() {
    use kernels::Assembly;
    let mut r = Seeded::new(21, 0);
    let (u, t, n, rows, h, heads) = (3, 4, 3, 2, 8, 2);
    let which = [2u32, 0, 0, 1, 2];
    let b = which.len();
    let o = random(&mut r, &[u, t, n, h], -2.0, 2.0);
    let bd = random(&mut r, &[u, t, 1, h], -2.0, 2.0);
    let tail = random(&mut r, &[b, rows, h], -2.0, 2.0);
    let idx = Tensor::from_slice(&which, b, &Device::Cpu).unwrap();
    let pick = |x: &Var| x.as_tensor().index_select(&idx, 0).unwrap();
    let values = |x: &Tensor| x.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    for how in [
        Assembly::Joint,
        Assembly::PerEntity,
        Assembly::PerToken,
        Assembly::PerStep,
    ] {
        let g = kernels::gathered_sequences(
            o.as_tensor(),
            bd.as_tensor(),
            &which,
            tail.as_tensor(),
            how,
        )
        .unwrap();
        let e = kernels::sequences(&pick(&o), &pick(&bd), tail.as_tensor(), how).unwrap();
        assert_eq!(g.dims(), e.dims(), "{how:?}");
        assert_eq!(values(&g), values(&e), "{how:?}");
    }
    let err = kernels::gathered_sequences(
        o.as_tensor(),
        bd.as_tensor(),
        &[0, 3, 1, 1, 1],
        tail.as_tensor(),
        Assembly::Joint,
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("trace 3 of 3"), "{err}");

    let (seqs, l) = (4, 6);
    let x = random(&mut r, &[seqs, l, h], -2.0, 2.0);
    let ps = random_layer(&mut r, h);
    let params = layer_params(&ps);
    let xt = x.as_tensor();
    let qkv = kernels::linear(
        &xt.reshape((seqs * l, h)).unwrap(),
        ps[0].as_tensor(),
        ps[1].as_tensor(),
        false,
    )
    .unwrap()
    .reshape((seqs, l, 3 * h))
    .unwrap();
    for rows in [Rows::All, Rows::Last] {
        let given = kernels::encoder_layer_projected(xt, &qkv, &params, heads, rows).unwrap();
        let own = kernels::encoder_layer(xt, &params, heads, None, rows, false).unwrap();
        assert_eq!(given.dims(), own.dims());
        let worst = values(&given)
            .iter()
            .zip(values(&own))
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        assert!(worst <= 1e-6, "given projection differs by {worst}");
    }
    let err = kernels::encoder_layer_projected(
        xt,
        &qkv.narrow(2, 0, h).unwrap(),
        &params,
        heads,
        Rows::All,
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("want [n, l, h], [n, l, 3h]"), "{err}");
}

/// The first layer grouped by trace (its attention from the trace prefixes and the pairs'
/// tails, the prefix's attention among its own rows once per trace) equals the layer given
/// the assembled projection, in the layouts whose sequences start with their trace (UT's,
/// TFT's), with pairs of one trace not next to each other and scores spread wide enough that
/// the softmax is far from uniform; the other layouts get no prefix, and shapes that do not
/// belong together are refused.
#[test]
fn the_first_layer_grouped_by_trace_equals_the_per_sequence_layer() {
    use kernels::Assembly;
    let mut r = Seeded::new(22, 0);
    let (u, t, n, rows, h, heads) = (3, 5, 3, 3, 8, 2);
    let which = [2u32, 0, 0, 1, 2, 1, 0];
    let b = which.len();
    let o = random(&mut r, &[u, t, n, h], -3.0, 3.0);
    let bd = random(&mut r, &[u, t, 1, h], -3.0, 3.0);
    let tail = random(&mut r, &[b, rows, h], -3.0, 3.0);
    let ps = random_layer(&mut r, h);
    let params = layer_params(&ps);
    let proj = |x: &Var| {
        let dims = x.dims().to_vec();
        let m = x.elem_count() / h;
        let mut out = dims.clone();
        *out.last_mut().unwrap() = 3 * h;
        kernels::linear(
            &x.as_tensor().reshape((m, h)).unwrap(),
            ps[0].as_tensor(),
            ps[1].as_tensor(),
            false,
        )
        .unwrap()
        .reshape(out)
        .unwrap()
    };
    let (po, pb, pt) = (proj(&o), proj(&bd), proj(&tail));
    let values = |x: &Tensor| x.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let (ot, bt, tt) = (o.as_tensor(), bd.as_tensor(), tail.as_tensor());
    for how in [Assembly::Joint, Assembly::PerEntity] {
        let x = kernels::gathered_sequences(ot, bt, &which, tt, how).unwrap();
        let qkv = kernels::gathered_sequences(&po, &pb, &which, &pt, how).unwrap();
        let pre = kernels::trace_prefix(&po, &pb, &which, how)
            .unwrap()
            .expect("a layout with trace prefixes");
        let plain = kernels::encoder_layer_projected(&x, &qkv, &params, heads, Rows::All).unwrap();
        let grouped = kernels::encoder_layer_grouped(&x, &pre, &pt, &params, heads).unwrap();
        assert_eq!(plain.dims(), grouped.dims(), "{how:?}");
        let (a, c) = (values(&plain), values(&grouped));
        let worst = a
            .iter()
            .zip(&c)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        assert!(
            worst <= 1e-5,
            "{how:?}: the grouped layer differs by {worst}"
        );
        // Not a vacuous agreement: the layer's outputs differ across sequences.
        let first = &a[..x.dim(1).unwrap() * h];
        assert!(a.chunks(first.len()).any(|s| s != first), "{how:?}");
        // Tails of other pairs are refused, not read out of bounds.
        let err =
            kernels::encoder_layer_grouped(&x, &pre, &pt.narrow(0, 0, 2).unwrap(), &params, heads)
                .unwrap_err()
                .to_string();
        assert!(err.contains("groundlab-encoder-layer-grouped"), "{err}");
    }
    for how in [Assembly::PerStep, Assembly::PerToken] {
        assert!(kernels::trace_prefix(&po, &pb, &which, how)
            .unwrap()
            .is_none());
    }
    let err = kernels::trace_prefix(&po, &pb, &[0, 3], Assembly::Joint)
        .err()
        .expect("an index past the traces")
        .to_string();
    assert!(err.contains("trace 3 of 3"), "{err}");
}

#[test]
fn training_layers_keep_the_softmax_only_up_to_the_bound() {
    // UT 256/4/8 at the paper's batch (129 tokens): kept, 68 M floats per layer.
    assert!(kernels::keep_softmax(512, 8, 129));
    // The bound itself, and one sequence past it.
    let per_seq = 8 * 129 * 129;
    let n = kernels::KEPT_SOFTMAX_MAX / per_seq;
    assert!(kernels::keep_softmax(n, 8, 129));
    assert!(!kernels::keep_softmax(n + 1, 8, 129));
    // No overflow on absurd sizes.
    assert!(!kernels::keep_softmax(usize::MAX, 8, 129));
}
