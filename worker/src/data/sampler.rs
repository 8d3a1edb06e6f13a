//! The modular-buffer batch sampler (docs/spec/EXPERIMENTS.md §3): B distinct training descriptions per
//! batch, each paired with one of its positive traces with probability `p_pos` (else one of
//! its negatives), deterministic from its seed.

use super::store::Dataset;
use super::traces::Traces;
use crate::env::{N_OBJECTS, OBJ_FEATURES};
use crate::grammar::{DescrId, Vocab};
use crate::rng::{Seeded, Source};
use std::sync::Arc;

/// One batch of model inputs, row-major f32.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Batch {
    pub size: usize,
    /// `[B, T, 3, 39]`
    pub objs: Vec<f32>,
    /// `[B, T, 1, 3]`
    pub body: Vec<f32>,
    /// `[B, 8, V]`
    pub descr: Vec<f32>,
    /// `[B]`, 1 for a true pair.
    pub labels: Vec<f32>,
    pub descriptions: Vec<DescrId>,
    pub traces: Vec<u32>,
}

pub struct Sampler<'a> {
    traces: &'a Traces,
    positives: &'a [Vec<u32>],
    /// Training descriptions with at least one positive and one negative trace.
    pool: Vec<DescrId>,
    /// One-hot encodings of every description, `[D, 8, V]`.
    one_hot: Arc<[f32]>,
    vocab_size: usize,
    p_pos: f64,
    rng: Seeded,
}

impl<'a> Sampler<'a> {
    pub fn new(ds: &'a Dataset, vocab: &Vocab, p_pos: f64, seed: u64) -> Sampler<'a> {
        let traces = &ds.traces;
        let positives = &ds.positives;
        let pool = ds
            .split
            .train
            .iter()
            .copied()
            .filter(|&d| {
                let n = positives[d as usize].len();
                n > 0 && n < traces.n
            })
            .collect();
        let one_hot: Arc<[f32]> = vocab.description_table().into();
        Sampler {
            traces,
            positives,
            pool,
            one_hot,
            vocab_size: vocab.size(),
            p_pos,
            rng: Seeded::new(seed, 0x5A3),
        }
    }

    /// The generator's state, for checkpoints.
    pub fn rng(&self) -> &Seeded {
        &self.rng
    }

    pub fn set_rng(&mut self, rng: Seeded) {
        self.rng = rng;
    }

    /// The description encodings the batches use (shared, e.g. with the evaluator).
    pub fn one_hot(&self) -> Arc<[f32]> {
        self.one_hot.clone()
    }

    pub fn pool_size(&self) -> usize {
        self.pool.len()
    }

    /// Draws the (description, trace, label) triples of one batch.
    pub fn draw(&mut self, b: usize) -> Vec<(DescrId, u32, bool)> {
        let k = self.pool.len();
        let mut ids = self.pool.clone();
        let chosen: Vec<DescrId> = if b <= k {
            for i in 0..b {
                let j = i + self.rng.index(k - i);
                ids.swap(i, j);
            }
            ids.truncate(b);
            ids
        } else {
            for i in 0..k {
                let j = i + self.rng.index(k - i);
                ids.swap(i, j);
            }
            let extra: Vec<DescrId> = (0..b - k).map(|_| self.pool[self.rng.index(k)]).collect();
            ids.extend(extra);
            ids
        };
        chosen
            .into_iter()
            .map(|d| {
                let pos = &self.positives[d as usize];
                if self.rng.uniform() < self.p_pos {
                    (d, pos[self.rng.index(pos.len())], true)
                } else {
                    // Uniform over the negatives by rejection: most traces are negatives.
                    loop {
                        let t = self.rng.index(self.traces.n);
                        if !self.traces.label(t, d as usize) {
                            break (d, t as u32, false);
                        }
                    }
                }
            })
            .collect()
    }

    /// The next batch of `b` samples (into `out`, reusing its buffers).
    pub fn next_batch(&mut self, b: usize, out: &mut Batch) {
        let triples = self.draw(b);
        fill(self.traces, &self.one_hot, self.vocab_size, &triples, out);
    }
}

/// Builds model inputs for explicit (description, trace, label) triples.
pub fn fill(
    traces: &Traces,
    one_hot: &[f32],
    v: usize,
    triples: &[(DescrId, u32, bool)],
    out: &mut Batch,
) {
    let b = triples.len();
    let t = traces.t;
    let (obj_sz, body_sz, d_sz) = (t * N_OBJECTS * OBJ_FEATURES, t * 3, 8 * v);
    out.size = b;
    out.objs.resize(b * obj_sz, 0.0);
    out.body.resize(b * body_sz, 0.0);
    out.descr.resize(b * d_sz, 0.0);
    out.labels.clear();
    out.descriptions.clear();
    out.traces.clear();
    for (k, &(d, tr, y)) in triples.iter().enumerate() {
        traces.expand_into(
            tr as usize,
            &mut out.objs[k * obj_sz..(k + 1) * obj_sz],
            &mut out.body[k * body_sz..(k + 1) * body_sz],
        );
        out.descr[k * d_sz..(k + 1) * d_sz]
            .copy_from_slice(&one_hot[d as usize * d_sz..(d as usize + 1) * d_sz]);
        out.labels.push(if y { 1.0 } else { 0.0 });
        out.descriptions.push(d);
        out.traces.push(tr);
    }
}
