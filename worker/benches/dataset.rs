//! Dataset generation at paper scale (min_positives 50, random split) on all cores, its size
//! on disk, the load-and-verify time, and the modular-buffer sampler's time per batch.
//!
//! `cargo bench -p groundlab-worker --bench dataset [-- MIN_POSITIVES]`

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

use groundlab_shared::spec::DataConfig;
use groundlab_worker::data::{generate, store, Batch, Dataset, Sampler};
use groundlab_worker::grammar::Vocab;
use std::time::Instant;

fn main() {
    groundlab_worker::alloc::keep_freed_memory();
    let min: usize = std::env::args()
        .skip(1)
        .find_map(|a| a.parse().ok())
        .unwrap_or(50);
    let cfg = DataConfig {
        min_positives: min,
        ..Default::default()
    };
    let threads = rayon::current_num_threads();
    let t0 = Instant::now();
    let g = generate(&cfg, None, &mut |_| {}).expect("generation");
    let gen_s = t0.elapsed().as_secs_f64();
    let cache = std::env::temp_dir().join(format!("groundlab-bench-ds-{}", std::process::id()));
    let t1 = Instant::now();
    let dir = store::save(&cache, &cfg, &g).expect("save");
    let save_s = t1.elapsed().as_secs_f64();
    let t2 = Instant::now();
    let ds = Dataset::load(&dir).expect("load");
    let load_s = t2.elapsed().as_secs_f64();
    println!("min_positives {min}, {threads} threads");
    println!("episodes run        {}", g.episodes_run);
    println!("traces kept         {}", g.traces.n);
    println!("obs-test traces     {}", g.obs_test.n);
    println!("generate            {gen_s:.2} s (incl. obs-test set and hard negatives)");
    println!("save                {save_s:.2} s");
    println!("bytes on disk       {}", ds.bytes_on_disk());
    println!("load + verify       {load_s:.2} s");
    let vocab = Vocab::new(cfg.vocab);
    for b in [64usize, 512] {
        let mut s = Sampler::new(&ds, &vocab, 0.1, 1);
        let mut batch = Batch::default();
        for _ in 0..20 {
            s.next_batch(b, &mut batch);
        }
        let n = 400;
        let t = Instant::now();
        for _ in 0..n {
            s.next_batch(b, &mut batch);
        }
        let ms = t.elapsed().as_secs_f64() / n as f64 * 1e3;
        println!("sampler B = {b:<4}     {ms:.3} ms/batch (one thread)");
    }
    std::fs::remove_dir_all(&cache).ok();
}
