//! How much the evaluation's batches share: for each test set of the default dataset and
//! evaluation (`RunSpec` defaults: the random split, 8,000 pairs per description, batches of
//! 512), the pairs, their distinct traces, and the distinct traces per batch once the pairs
//! are taken in trace order as the Transformers' evaluation takes them. The figure behind the
//! `--pairs-per-trace` cells of the `train_step` benchmark.
//!
//! `cargo run --release -p groundlab-worker --example eval_batches [-- DATA_CACHE]`
//! (generates the dataset into `DATA_CACHE`, default `/tmp/groundlab-data`, if absent).

use groundlab_shared::run::RunSpec;
use groundlab_worker::data::Sampler;
use groundlab_worker::grammar::Vocab;
use groundlab_worker::train::dataset_for;
use groundlab_worker::train::eval::Evaluator;

fn main() -> anyhow::Result<()> {
    // The model is not built: any will do.
    let mut s: RunSpec =
        toml::from_str("[model]\narch = \"transformer_ut\"\nhidden = 16\nlayers = 1\nheads = 2\n")?;
    s.data_cache = std::env::args()
        .nth(1)
        .unwrap_or("/tmp/groundlab-data".into())
        .into();
    let ds = dataset_for(&s)?;
    let vocab = Vocab::new(s.data.vocab);
    let one_hot = Sampler::new(&ds, &vocab, 0.5, 1).one_hot();
    let ev = Evaluator {
        ds: &ds,
        spec: &s.eval,
        one_hot: &one_hot,
        vocab_size: vocab.size(),
        device: &candle_core::Device::Cpu,
    };
    let bs = s.eval.batch_size;
    for set in &ds.split.tests {
        let mut traces: Vec<u32> = ev.pairs_of(&set.ids).iter().map(|p| p.1).collect();
        traces.sort_unstable();
        let distinct = 1 + traces.windows(2).filter(|w| w[0] != w[1]).count();
        let per_batch: Vec<usize> = traces
            .chunks(bs)
            .map(|c| 1 + c.windows(2).filter(|w| w[0] != w[1]).count())
            .collect();
        let mean = per_batch.iter().sum::<usize>() as f64 / per_batch.len() as f64;
        println!(
            "{}: {} descriptions, {} pairs on {distinct} distinct traces; {} batches of {bs}: \
             {mean:.2} distinct traces per batch (at most {}), {:.1} pairs per trace",
            set.name,
            set.ids.len(),
            traces.len(),
            per_batch.len(),
            per_batch.iter().max().unwrap_or(&0),
            bs as f64 / mean
        );
    }
    Ok(())
}
