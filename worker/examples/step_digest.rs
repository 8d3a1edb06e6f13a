//! A digest of the numbers a few training steps and an eval forward give, for comparing two
//! builds (or two commits) bit for bit on one machine: kernels that are meant to change no
//! bit (a new operand layout, a new thread split) must print the same digest as the build
//! before them. Bit identity holds per CPU kind only, so the digests are compared between
//! builds on one machine, never against a stored value.
//!
//! `cargo run --release -p groundlab-worker --example step_digest [-- STEPS]` (default 3):
//! one line per cell (UT, TFT, LSTM-flat at B = 64, with dropout), each the FNV-1a hash of
//! every loss's bits, every parameter's bits after the steps (in name order) and the eval
//! forward's outputs, run from the main thread and from a pool thread.

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

use candle_core::{DType, Device};
use groundlab_shared::spec::{Arch, ModelConfig};
use groundlab_worker::models::params::named;
use groundlab_worker::models::{bce_loss, Mode, Model};
use groundlab_worker::rng::Seeded;
use groundlab_worker::train::adam::Adam;
use groundlab_worker::train::timing::synthetic;

/// FNV-1a over 32-bit words.
struct Fnv(u64);

impl Fnv {
    fn add(&mut self, bits: u32) {
        for b in bits.to_le_bytes() {
            self.0 = (self.0 ^ b as u64).wrapping_mul(0x100_0000_01b3);
        }
    }
    fn floats(&mut self, xs: &[f32]) {
        xs.iter().for_each(|x| self.add(x.to_bits()));
    }
}

fn main() -> anyhow::Result<()> {
    groundlab_worker::alloc::keep_freed_memory();
    let steps: usize = std::env::args().nth(1).map_or(Ok(3), |s| s.parse())?;
    println!(
        "kernels {}, {} threads, {steps} steps",
        groundlab_worker::models::kernels::isa(),
        candle_core::utils::get_num_threads()
    );
    for (arch, hidden, heads) in [
        (Arch::TransformerUt, 256, 8),
        (Arch::TransformerTft, 256, 4),
        (Arch::LstmFlat, 512, 1),
    ] {
        let cfg = ModelConfig::new(arch, hidden, 4, heads);
        // From this thread, then from a thread of the pool (as training runs its steps,
        // `kernels::on_pool`; `rayon::scope` here, so that the example builds on older
        // commits too): the same digest both ways.
        let here = digest(&cfg, steps)?;
        let pooled = rayon::scope(|_| digest(&cfg, steps))?;
        println!("{:<16} {here:016x} {pooled:016x}", arch.name());
    }
    Ok(())
}

/// The digest of `steps` training steps of a fresh `cfg` model and an eval forward.
fn digest(cfg: &ModelConfig, steps: usize) -> anyhow::Result<u64> {
    let dev = Device::Cpu;
    let model = Model::new(cfg, 0, &dev)?;
    let (objs, body, descr, y) = synthetic(64, cfg.vocab_size, &dev)?;
    let mut opt = Adam::new(named(&model.varmap), 1e-4)?;
    let mut rng = Seeded::new(7, 0);
    let mut h = Fnv(0xcbf2_9ce4_8422_2325);
    for _ in 0..steps {
        let p = model.forward(&objs, &body, &descr, &mut Mode::Train(&mut rng))?;
        let loss = bce_loss(&p, &y)?;
        h.add(loss.to_scalar::<f32>()?.to_bits());
        opt.step(&groundlab_worker::models::backward(&loss)?)?;
    }
    let mut params = named(&model.varmap);
    params.sort_by(|a, b| a.0.cmp(&b.0));
    for (_, v) in &params {
        h.floats(
            &v.as_tensor()
                .flatten_all()?
                .to_dtype(DType::F32)?
                .to_vec1()?,
        );
    }
    let p = model
        .inference()?
        .forward(&objs, &body, &descr, &mut Mode::Eval)?;
    h.floats(&p.flatten_all()?.to_vec1()?);
    Ok(h.0)
}
