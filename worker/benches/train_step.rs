//! One training step (train-mode forward + BCE + backward + Adam) or one eval forward,
//! timed like `scripts/twin/torch_train_step.py` so the two can be compared; one JSON line
//! per configuration.
//!
//! `cargo bench -p groundlab-worker --bench train_step -- --arch transformer_ut --hidden 256
//!  --layers 4 --heads 8 --batch 64 [--eval [--pairs-per-trace K]] [--steps 20] [--warmup 3]
//!  [--ab-row-blocks | --ab-trace-prefix | --ab-dense-weights | --ab-on-pool |
//!  --ab-thread-blocks | --ab-positions | --ab-direct-grads | --ab-tokens |
//!  --ab-stack-over] [--share] [--gemm-bound]`, or
//!  `-- --gemm M,N,K` (candle's matmul on
//! `[M,K]·[K,N]`), or `-- --peak` (the cores' multiply-add ceiling, see `fma_peak`).
//!
//! `--ab-row-blocks` (`--ab-trace-prefix`): every other step without the kernels' row-blocked
//! GEMMs (`kernels::set_row_blocks`; without the first layer attending grouped by trace,
//! `kernels::set_trace_prefix`, with `--pairs-per-trace`; without the dense `Wᵀ` copies of
//! the tall linear products, `kernels::set_dense_weights`; started from the calling thread
//! instead of a pool thread, `kernels::on_pool`, which runs every other step; with gemm's
//! own split of the products under 1,024 rows instead of blocks by the pool's size,
//! `kernels::set_thread_blocks`; with the positional table added by candle's broadcast add
//! before the dropout, `kernels::set_fused_positions`; with every parameter gradient
//! through candle's store, `kernels::set_direct`; with a Transformer's input tokens as
//! separate ops, `kernels::set_fused_tokens`; with the sequences assembled by their own op
//! before the encoder stack, `kernels::set_stack_over_sequences`); the timings
//! (`median_ms`, the phases) are the steps with them, and `ab` gives the median without and
//! the geometric mean of with / without over neighbouring pairs of steps.
//!
//! `--share`: after each timed step, one product of the yardstick (candle's matmul on
//! 2048³); `share_of_yardstick` gives each step's GEMM FLOP rate over the yardstick's rate
//! just after it (median, range, pairs). The step times are then of steps that follow a
//! yardstick product.
//!
//! `--gemm-bound`: after the timed steps, one more step with the kernels' GEMM calls recorded
//! (`kernels::record_gemms`), then each distinct call replayed alone on hot buffers of its
//! own (a one-thread call as one copy a pool thread, side by side, as the pool runs such
//! calls in a step), five times, each time just after a short reading of the FMA probe: its
//! best rate as a fraction of the best of those readings (`of_the_peak`), so that the VM's
//! drift cancels. `gemm_alone.over_floor` is the step's FLOPs over their calls'
//! efficiencies, over the FLOPs: how many times the floor the step's GEMMs alone take at
//! their best, a lower bound for any step that makes these calls, whatever the rest of it
//! does (`ms`: that at the best peak read; `top`: the calls that take most of it).
//!
//! `--pairs-per-trace K`: the eval forward as the evaluation runs it, its B pairs drawn from
//! ⌈B / K⌉ distinct traces (a test set pairs each trace with many descriptions, and the
//! evaluation takes the pairs in trace order): a Transformer's trace side runs once per trace
//! (`Transformer::forward_shared`), an LSTM's scene summary once per trace (its sentence
//! summaries here once per pair, though the evaluation makes them once per description).

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

use candle_core::{Device, Tensor};
use groundlab_shared::spec::{Arch, ModelConfig};
use groundlab_worker::models::kernels::on_pool;
use groundlab_worker::models::params::named;
use groundlab_worker::models::{bce_loss, Mode, Model, Net};
use groundlab_worker::rng::Seeded;
use groundlab_worker::train::adam::Adam;
use groundlab_worker::train::timing::synthetic;
use std::time::Instant;

fn arg(args: &[String], k: &str) -> Option<String> {
    args.iter()
        .position(|a| a == k)
        .and_then(|i| args.get(i + 1).cloned())
}

/// Process CPU seconds (user + system) from /proc/self/stat.
fn cpu_seconds() -> f64 {
    let s = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    let rest = s.rsplit(')').next().unwrap_or("");
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks = |i: usize| f.get(i).and_then(|x| x.parse::<f64>().ok()).unwrap_or(0.0);
    (ticks(11) + ticks(12)) / 100.0
}

/// CPU seconds of the whole machine (all processes), from /proc/stat.
fn machine_cpu_seconds() -> f64 {
    let s = std::fs::read_to_string("/proc/stat").unwrap_or_default();
    let line = s.lines().next().unwrap_or("");
    let v: Vec<f64> = line
        .split_whitespace()
        .skip(1)
        .filter_map(|x| x.parse().ok())
        .collect();
    // user nice system (idle iowait excluded) irq softirq steal
    (v.first().unwrap_or(&0.0)
        + v.get(1).unwrap_or(&0.0)
        + v.get(2).unwrap_or(&0.0)
        + v.get(5).unwrap_or(&0.0)
        + v.get(6).unwrap_or(&0.0))
        / 100.0
}

fn main() -> anyhow::Result<()> {
    groundlab_worker::alloc::keep_freed_memory();
    let args: Vec<String> = std::env::args().collect();
    if let Some(mnk) = arg(&args, "--gemm") {
        return gemm_throughput(&mnk);
    }
    if args.iter().any(|a| a == "--peak") {
        return fma_peak();
    }
    let arch: Arch = arg(&args, "--arch")
        .unwrap_or("transformer_ut".into())
        .parse()
        .map_err(anyhow::Error::msg)?;
    let hidden: usize = arg(&args, "--hidden").map_or(Ok(256), |s| s.parse())?;
    let layers: usize = arg(&args, "--layers").map_or(Ok(4), |s| s.parse())?;
    let heads: usize = arg(&args, "--heads").map_or(Ok(8), |s| s.parse())?;
    let batch: usize = arg(&args, "--batch").map_or(Ok(64), |s| s.parse())?;
    let steps: usize = arg(&args, "--steps").map_or(Ok(20), |s| s.parse())?;
    let warmup: usize = arg(&args, "--warmup").map_or(Ok(3), |s| s.parse())?;
    let eval = args.iter().any(|a| a == "--eval");
    // At most one A/B: every other step without the feature it names.
    let abs: Vec<&str> = [
        "row-blocks",
        "trace-prefix",
        "dense-weights",
        "on-pool",
        "thread-blocks",
        "positions",
        "direct-grads",
        "tokens",
        "stack-over",
    ]
    .into_iter()
    .filter(|f| args.iter().any(|a| *a == format!("--ab-{f}")))
    .collect();
    if abs.len() > 1 {
        anyhow::bail!("--ab-{}: one A/B at a time", abs.join(" and --ab-"));
    }
    let ab_feature = abs.first().copied();
    // `--share`: after each step, the yardstick once; the step's GEMM rate over the rate of
    // the yardstick just after it. This VM's speed drifts by half within a minute, so a
    // share against a yardstick read minutes away measures the drift as much as the step.
    let share = args.iter().any(|a| a == "--share");
    if share && ab_feature.is_some() {
        anyhow::bail!("--share times every step beside the yardstick: not with an --ab-…");
    }
    let bound = args.iter().any(|a| a == "--gemm-bound");
    let per_trace: Option<usize> = arg(&args, "--pairs-per-trace")
        .map(|s| s.parse())
        .transpose()?;
    if per_trace.is_some_and(|k| k == 0 || !eval) {
        anyhow::bail!("--pairs-per-trace wants --eval and a count of at least 1");
    }
    let dev = Device::Cpu;
    let cfg = ModelConfig::new(arch, hidden, layers, heads);
    let model = Model::new(&cfg, 0, &dev)?;
    let (objs, body, descr, y) = synthetic(batch, cfg.vocab_size, &dev)?;
    // The optimizer training runs (PyTorch's Adam), as the twin uses `torch.optim.Adam`.
    let mut opt = Adam::new(named(&model.varmap), 1e-4)?;
    let mut rng = Seeded::new(7, 0);
    // Milliseconds in forward (with the loss), backward and the update, summed over steps.
    let mut phases = [0f64; 3];
    // Eval forwards as the evaluation runs them (and as the twin, under `torch.no_grad`):
    // through the graph-free twin of the model.
    let inference = model.inference()?;
    // Shared traces: the first ⌈B / K⌉ of the batch's, pair k on trace k / K.
    let shared = per_trace
        .map(|k| -> candle_core::Result<_> {
            let u = batch.div_ceil(k);
            let which: Vec<u32> = (0..batch).map(|i| (i / k) as u32).collect();
            Ok((objs.narrow(0, 0, u)?, body.narrow(0, 0, u)?, which))
        })
        .transpose()?;
    let mut step = |phases: &mut [f64; 3]| -> candle_core::Result<()> {
        let t0 = Instant::now();
        if let Some((objs, body, which)) = &shared {
            let p = match &inference.net {
                Net::Transformer(t) => t.forward_shared(objs, body, which, &descr)?,
                Net::Lstm(l) => {
                    let rows = Tensor::from_slice(which, which.len(), &dev)?;
                    let scenes = l.scene(objs, body)?.contiguous()?.index_select(&rows, 0)?;
                    l.head(&scenes, &l.sentence(&descr)?)?
                }
            };
            let _ = p.sum_all()?.to_scalar::<f32>()?;
            phases[0] += t0.elapsed().as_secs_f64() * 1e3;
        } else if eval {
            let p = inference.forward(&objs, &body, &descr, &mut Mode::Eval)?;
            let _ = p.sum_all()?.to_scalar::<f32>()?;
            phases[0] += t0.elapsed().as_secs_f64() * 1e3;
        } else {
            let p = model.forward(&objs, &body, &descr, &mut Mode::Train(&mut rng))?;
            let loss = bce_loss(&p, &y)?;
            let t1 = Instant::now();
            let grads = groundlab_worker::models::backward(&loss)?;
            let t2 = Instant::now();
            opt.step(&grads)?;
            phases[0] += (t1 - t0).as_secs_f64() * 1e3;
            phases[1] += (t2 - t1).as_secs_f64() * 1e3;
            phases[2] += t2.elapsed().as_secs_f64() * 1e3;
        }
        Ok(())
    };
    for _ in 0..warmup {
        on_pool(|| step(&mut [0f64; 3]))?;
    }
    let f0 = groundlab_worker::models::kernels::gemm_flops();
    let (c0, m0, w0) = (cpu_seconds(), machine_cpu_seconds(), Instant::now());
    let mut times = Vec::with_capacity(steps);
    let yardstick = share.then(|| Product::new(2048, 2048, 2048)).transpose()?;
    // (step ms, the yardstick's GFLOP/s just after it), with `--share`.
    let mut beside = Vec::new();
    // With `--ab-…`, every other step runs without the feature.
    let mut off_times = Vec::new();
    let toggle = |on: bool| match ab_feature {
        Some("row-blocks") => groundlab_worker::models::kernels::set_row_blocks(on),
        Some("trace-prefix") => groundlab_worker::models::kernels::set_trace_prefix(on),
        Some("dense-weights") => groundlab_worker::models::kernels::set_dense_weights(on),
        Some("thread-blocks") => groundlab_worker::models::kernels::set_thread_blocks(on),
        Some("positions") => groundlab_worker::models::kernels::set_fused_positions(on),
        Some("direct-grads") => groundlab_worker::models::kernels::set_direct(on),
        Some("tokens") => groundlab_worker::models::kernels::set_fused_tokens(on),
        Some("stack-over") => groundlab_worker::models::kernels::set_stack_over_sequences(on),
        _ => {}
    };
    for i in 0..steps {
        let off = ab_feature.is_some() && i % 2 == 1;
        toggle(!off);
        let t = Instant::now();
        // The phases, like the step times, are the steps with the feature's.
        let mut discarded = [0f64; 3];
        let phases = if off { &mut discarded } else { &mut phases };
        if off && ab_feature == Some("on-pool") {
            step(phases)?;
        } else {
            on_pool(|| step(phases))?;
        }
        let ms = t.elapsed().as_secs_f64() * 1e3;
        if let Some(y) = &yardstick {
            beside.push((ms, y.gflops()?));
        }
        if off {
            off_times.push(ms);
        } else {
            times.push(ms);
        }
    }
    toggle(true);
    // Pairs of neighbouring steps, with / without: the drift of the machine's speed
    // cancels within a pair.
    let ab = (!off_times.is_empty()).then(|| {
        let logs: Vec<f64> = times
            .iter()
            .zip(&off_times)
            .map(|(a, b)| (a / b).ln())
            .collect();
        let geomean = (logs.iter().sum::<f64>() / logs.len() as f64).exp();
        serde_json::json!({"pairs": logs.len(), "on_over_off": geomean,
            "off_median_ms": median_of(&mut off_times)})
    });
    // The wall time and CPU share include the yardstick's runs with `--share`.
    let wall = w0.elapsed().as_secs_f64();
    // Every GEMM of a step runs through the kernels (candle's matmul is not called on the
    // CPU path), so this is the step's GEMM work, the attention's recomputed scores included.
    let flops = (groundlab_worker::models::kernels::gemm_flops() - f0) as f64 / steps as f64;
    let (cpu, machine) = (cpu_seconds() - c0, machine_cpu_seconds() - m0);
    let median = median_of(&mut times);
    let timed = times.len() as f64;
    let gemm_alone = if bound {
        Some(gemm_bound(
            || on_pool(|| step(&mut [0f64; 3])),
            flops,
            median,
        )?)
    } else {
        None
    };
    // Each step's GEMM rate (its FLOPs are the same every step) over the yardstick's beside it.
    let share = (!beside.is_empty()).then(|| {
        let mut shares: Vec<f64> = beside.iter().map(|&(ms, y)| flops / ms / 1e6 / y).collect();
        let mut yards: Vec<f64> = beside.iter().map(|&(_, y)| y).collect();
        serde_json::json!({"pairs": shares.len(), "median": median_of(&mut shares),
            "min": shares[0], "max": shares[shares.len() - 1],
            "yardstick_median_gflops": median_of(&mut yards)})
    });
    println!(
        "{}",
        serde_json::json!({
            "impl": "groundlab-candle", "arch": arch.name(), "hidden": hidden, "layers": layers, "heads": heads,
            "batch": batch, "mode": if eval { "eval" } else { "train" }, "steps": steps,
            "pairs_per_trace": per_trace,
            "median_ms": median, "min_ms": times[0], "max_ms": times[times.len() - 1],
            "samples_per_s": batch as f64 / median * 1e3, "cpu_seconds": cpu, "wall_seconds": wall,
            "cpu_per_wall": cpu / wall, "other_cpu_seconds": (machine - cpu).max(0.0),
            "threads": candle_core::utils::get_num_threads(), "params": model.parameter_count(),
            "cpu": groundlab_shared::machine::cpu_model(),
            "kernels_isa": groundlab_worker::models::kernels::isa(),
            "gemm_gflop_per_step": flops / 1e9, "gemm_gflops": flops / median / 1e6,
            "forward_ms": phases[0] / timed, "backward_ms": phases[1] / timed,
            "update_ms": phases[2] / timed,
            "ab": ab.map(|r| serde_json::json!({
                "what": ab_feature, "result": r})),
            "share_of_yardstick": share,
            "gemm_alone": gemm_alone,
        })
    );
    Ok(())
}

/// `--gemm-bound`: one step with its GEMM calls recorded, then each distinct call replayed
/// alone, its best rate of five runs taken as a fraction of the best of the five FMA-probe
/// readings between them (see the top of this file). `flops` and `median_ms` are the timed
/// steps'.
fn gemm_bound(
    mut step: impl FnMut() -> candle_core::Result<()>,
    flops: f64,
    median_ms: f64,
) -> anyhow::Result<serde_json::Value> {
    use groundlab_worker::models::kernels::{peak, record_gemms, recorded_gemms};
    let threads = candle_core::utils::get_num_threads().max(1);
    record_gemms(true);
    let stepped = step();
    record_gemms(false);
    stepped?;
    let calls = recorded_gemms();
    // The widest FMA set at its best accumulator count, read once in full; then a short
    // reading of it before every replay, so that each call's rate is taken against the
    // cores' rate of that moment (this VM's speed drifts by half within a minute).
    let isas = peak::probe(threads, 3e10, 7);
    let (isa, chains) = (peak::fma_isas()[0], isas[0].chains);
    let mut best_peak = isas[0].by_threads.last().map_or(0.0, |&(_, g)| g);
    let total: f64 = calls.iter().map(|(c, n)| c.flop() * *n as f64).sum();
    // (description, calls, FLOPs over the efficiency, efficiency, GFLOP/s)
    let mut rows: Vec<(String, usize, f64, f64, f64)> = Vec::new();
    let mut covered = 0.0;
    let mut weighted = 0.0;
    on_pool(|| {
        for (call, n) in &calls {
            let f = call.flop() * *n as f64;
            // The calls past 99.5 % of the FLOPs count as if at the peak: the bound only
            // gets lower for it.
            if covered >= 0.995 * total {
                weighted += f;
                continue;
            }
            covered += f;
            // A one-thread call runs as the pool runs such calls in a step: one copy a thread.
            let copies = if call.single_threaded() { threads } else { 1 };
            let mut replay = call.replay(copies);
            // About 20 ms a run at 200 GFLOP/s.
            let reps = ((4e9 / (call.flop() * copies as f64)) as usize).clamp(1, 20_000);
            replay.run(1);
            // The best of five runs over the best of the five probe readings between them:
            // each best is of the VM's good moments in the same second or so, and a probe
            // read low for a moment (a vCPU held elsewhere) does not count against the call.
            let (mut p, mut rate) = (0f64, 0f64);
            for _ in 0..5 {
                p = p.max(peak::fma_rate(isa, chains, threads, 6e9, 1));
                rate = rate.max(call.flop() * (copies * reps) as f64 / replay.run(reps) / 1e9);
            }
            best_peak = best_peak.max(p);
            let eff = rate / p;
            weighted += f / eff;
            rows.push((call.describe(), *n, f / eff, eff, rate));
        }
    });
    let over_floor = weighted / total;
    let floor = flops / best_peak / 1e9;
    rows.sort_by(|x, y| y.2.total_cmp(&x.2));
    let top: Vec<serde_json::Value> = rows
        .iter()
        .take(12)
        .map(|(what, n, w, e, g)| {
            serde_json::json!({"call": what, "calls": n, "share_of_alone": w / weighted,
                "of_the_peak": e, "gflops": g})
        })
        .collect();
    Ok(serde_json::json!({
        "over_floor": over_floor, "floor_ms": floor * 1e3, "ms": over_floor * floor * 1e3,
        "peak_gflops": best_peak, "peak_isa": isa.name(),
        "step_over_alone": median_ms * 1e-3 / (over_floor * floor),
        "calls": calls.iter().map(|c| c.1).sum::<usize>(), "distinct": calls.len(),
        "replayed": rows.len(), "top": top,
    }))
}

/// The median of `xs`, which it sorts.
fn median_of(xs: &mut [f64]) -> f64 {
    xs.sort_by(f64::total_cmp);
    xs[xs.len() / 2]
}

/// `--gemm M,N,K`: GFLOP/s of candle's matmul (the GEMM the kernels call) on `[M,K]·[K,N]`,
/// the yardstick for a training step's FLOP rate.
fn gemm_throughput(mnk: &str) -> anyhow::Result<()> {
    let d: Vec<usize> = mnk
        .split(',')
        .map(|x| x.parse())
        .collect::<Result<_, _>>()?;
    let [m, n, k] = d[..] else {
        anyhow::bail!("--gemm wants M,N,K");
    };
    let (med, gflops) = gemm_timing(m, n, k)?;
    println!(
        "{}",
        serde_json::json!({
            "impl": "groundlab-candle", "gemm": [m, n, k], "median_ms": med * 1e3,
            "gflops": gflops, "threads": candle_core::utils::get_num_threads(),
            "cpu": groundlab_shared::machine::cpu_model(),
            "kernels_isa": groundlab_worker::models::kernels::isa(),
        })
    );
    Ok(())
}

/// One candle matmul `[M,K]·[K,N]`, its operands made once and the first product (which
/// faults its output's pages in) run: `--gemm` times it over and over, `--share` once after
/// each step on the yardstick's 2048³.
struct Product {
    a: Tensor,
    b: Tensor,
    flop: f64,
}

impl Product {
    fn new(m: usize, n: usize, k: usize) -> anyhow::Result<Product> {
        let ones = |r, c| Tensor::ones((r, c), candle_core::DType::F32, &Device::Cpu);
        let p = Product {
            a: ones(m, k)?,
            b: ones(k, n)?,
            flop: 2.0 * (m * n * k) as f64,
        };
        let _ = p.a.matmul(&p.b)?;
        Ok(p)
    }

    /// One product's seconds.
    fn seconds(&self) -> anyhow::Result<f64> {
        let t = Instant::now();
        let _ = self.a.matmul(&self.b)?;
        Ok(t.elapsed().as_secs_f64())
    }

    /// One product's GFLOP/s.
    fn gflops(&self) -> anyhow::Result<f64> {
        Ok(self.flop / self.seconds()? / 1e9)
    }
}

/// The median seconds and GFLOP/s of candle's matmul on `[M,K]·[K,N]`.
fn gemm_timing(m: usize, n: usize, k: usize) -> anyhow::Result<(f64, f64)> {
    let p = Product::new(m, n, k)?;
    let reps = ((4e10 / p.flop) as usize).clamp(3, 1000);
    let mut times = (0..reps)
        .map(|_| p.seconds())
        .collect::<anyhow::Result<Vec<f64>>>()?;
    let med = median_of(&mut times);
    Ok((med, p.flop / med / 1e9))
}

/// `--peak`: the cores' multiply-add ceiling (`kernels::peak`): every FMA instruction set of
/// this CPU, widest first, at 1, 2, 4, … threads up to as many as candle uses; and candle's
/// 2048³ matmul, the yardstick, in the same run. `gflops` (the ceiling the bench script holds
/// floors against) is the widest set's rate at candle's thread count, never below the
/// yardstick: a GEMM that outruns the probe proves the probe missed something, which
/// `below_yardstick` and a warning say.
fn fma_peak() -> anyhow::Result<()> {
    use groundlab_worker::models::kernels::{isa, peak};
    let threads = candle_core::utils::get_num_threads().max(1);
    // 3·10¹⁰ FLOP per thread and trial: 0.1–0.3 s at 100–300 GFLOP/s a core, long against
    // the timer; best of seven. With three, a Zen 5 VM once read 219 GFLOP/s on two threads,
    // one thread's rate (the other vCPU held elsewhere for the half second the three took),
    // beside a yardstick of 270 and 360 on two threads a few minutes later.
    let isas = peak::probe(threads, 3e10, 7);
    let widest = &isas[0];
    let fma = widest.by_threads.last().map_or(0.0, |&(_, g)| g);
    let (_, yardstick) = gemm_timing(2048, 2048, 2048)?;
    let below = fma < yardstick;
    if below {
        eprintln!(
            "warning: the FMA probe ({} on {threads} threads: {fma:.0} GFLOP/s) reads below \
             candle's GEMM ({yardstick:.0} GFLOP/s): the ceiling is the GEMM's",
            widest.isa
        );
    }
    println!(
        "{}",
        serde_json::json!({
            "impl": "groundlab-candle", "peak": "fma", "cpu": groundlab_shared::machine::cpu_model(),
            "isa": widest.isa, "kernels_isa": isa(), "threads": threads,
            "chains": widest.chains, "gflops_one_thread": widest.by_threads[0].1,
            "fma_gflops": fma, "yardstick_gflops": yardstick, "below_yardstick": below,
            "gflops": fma.max(yardstick), "isas": isas,
        })
    );
    Ok(())
}
