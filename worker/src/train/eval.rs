//! Evaluation (docs/spec/EXPERIMENTS.md §6): per description the first `n_pos` positives and first
//! `n_neg` negatives, eval-mode forwards in batches, metrics with the NaN conventions, and
//! per-group macro F1. Test sets: the split's held-out sets, the new-observation set
//! (training descriptions on fresh traces) and the hard-negative control.

use super::metrics::{mean_nan_as_zero, nanmean, Counts};
use crate::data::sampler::fill;
use crate::data::{Batch, Dataset, Traces};
use crate::grammar::{descriptions, DescrId};
use crate::models::lstm::LstmModel;
use crate::models::transformer::Transformer;
use crate::models::{Mode, Model, Net};
use candle_core::{Device, Tensor};
use groundlab_shared::run::{DescrMetrics, EvalSpec, TestSetResult};
use groundlab_shared::spec::SplitSpec;
use std::collections::{BTreeMap, HashMap};

/// One description's evaluation samples.
struct Item {
    d: DescrId,
    pos: Vec<u32>,
    neg: Vec<u32>,
}

pub struct Evaluator<'a> {
    pub ds: &'a Dataset,
    pub spec: &'a EvalSpec,
    pub one_hot: &'a [f32],
    pub vocab_size: usize,
    pub device: &'a Device,
}

impl Evaluator<'_> {
    /// Predictions (p > 0.5) for explicit (description, trace) pairs over `traces`.
    fn predict(
        &self,
        model: &Model,
        traces: &Traces,
        pairs: &[(DescrId, u32, bool)],
    ) -> candle_core::Result<Vec<bool>> {
        let p = match &model.net {
            Net::Lstm(l) => self.probabilities_shared(l, traces, pairs)?,
            Net::Transformer(t) => self.probabilities_by_trace(t, traces, pairs)?,
        };
        Ok(p.iter().map(|&x| x > 0.5).collect())
    }

    /// Probabilities from one forward per pair, in batches: the reference the paths that
    /// share work between pairs are tested against.
    pub fn probabilities(
        &self,
        model: &Model,
        traces: &Traces,
        pairs: &[(DescrId, u32, bool)],
    ) -> candle_core::Result<Vec<f32>> {
        let mut out = Vec::with_capacity(pairs.len());
        let mut batch = Batch::default();
        for chunk in pairs.chunks(self.spec.batch_size) {
            fill(traces, self.one_hot, self.vocab_size, chunk, &mut batch);
            let [objs, body, descr] = self.inputs(&batch, traces)?;
            let p = model.forward(&objs, &body, &descr, &mut Mode::Eval)?;
            out.extend(p.flatten_all()?.to_vec1::<f32>()?);
        }
        Ok(out)
    }

    /// The same probabilities for a Transformer, with the pairs taken in trace order: a
    /// batch then holds few distinct traces (a test set pairs each description with its
    /// first traces, so each trace with many descriptions), and their trace-side work runs
    /// once per trace ([`Transformer::forward_shared`]). Results in the pairs' order.
    pub fn probabilities_by_trace(
        &self,
        model: &Transformer,
        traces: &Traces,
        pairs: &[(DescrId, u32, bool)],
    ) -> candle_core::Result<Vec<f32>> {
        let mut order: Vec<usize> = (0..pairs.len()).collect();
        order.sort_by_key(|&k| pairs[k].1);
        let mut out = vec![0f32; pairs.len()];
        let mut batch = Batch::default();
        let d_sz = 8 * self.vocab_size;
        let (mut distinct, mut which, mut descr) = (Vec::new(), Vec::new(), Vec::new());
        for chunk in order.chunks(self.spec.batch_size) {
            distinct.clear();
            which.clear();
            descr.clear();
            for &k in chunk {
                let (d, t, y) = pairs[k];
                if distinct.last().map(|&(_, u, _)| u) != Some(t) {
                    distinct.push((d, t, y));
                }
                which.push((distinct.len() - 1) as u32);
                let d = d as usize;
                descr.extend_from_slice(&self.one_hot[d * d_sz..(d + 1) * d_sz]);
            }
            fill(traces, self.one_hot, self.vocab_size, &distinct, &mut batch);
            let [objs, body, _] = self.inputs(&batch, traces)?;
            let descr = Tensor::from_slice(&descr, (chunk.len(), 8, self.vocab_size), self.device)?;
            let p = model.forward_shared(&objs, &body, &which, &descr)?;
            for (&k, p) in chunk.iter().zip(p.flatten_all()?.to_vec1::<f32>()?) {
                out[k] = p;
            }
        }
        Ok(out)
    }

    /// The same probabilities for an LSTM, whose scene and sentence summaries meet only in
    /// the head (docs/spec/MODELS.md §6): every distinct trace and description of the pairs is
    /// summarised once, then the head runs per pair. A test set pairs each description with
    /// its first traces, so the traces repeat across descriptions: at the paper's sizes the
    /// recurrences run for at most the 36k traces of the dataset instead of 3.19 M pairs.
    pub fn probabilities_shared(
        &self,
        model: &LstmModel,
        traces: &Traces,
        pairs: &[(DescrId, u32, bool)],
    ) -> candle_core::Result<Vec<f32>> {
        // Rows of the summary tables, in first-seen order.
        let mut trace_row: HashMap<u32, u32> = HashMap::new();
        let mut descr_row: HashMap<DescrId, u32> = HashMap::new();
        let (mut ts, mut ds) = (Vec::new(), Vec::new());
        // Each pair's rows in the two tables.
        let (mut si, mut di) = (
            Vec::with_capacity(pairs.len()),
            Vec::with_capacity(pairs.len()),
        );
        for &(d, t, _) in pairs {
            si.push(*trace_row.entry(t).or_insert_with(|| {
                ts.push((d, t, false));
                (ts.len() - 1) as u32
            }));
            di.push(*descr_row.entry(d).or_insert_with(|| {
                ds.push((d, t, false));
                (ds.len() - 1) as u32
            }));
        }
        let bs = self.spec.batch_size;
        let mut batch = Batch::default();
        let mut summarise = |items: &[(DescrId, u32, bool)], scene: bool| {
            let mut parts = Vec::new();
            for chunk in items.chunks(bs) {
                fill(traces, self.one_hot, self.vocab_size, chunk, &mut batch);
                let [objs, body, descr] = self.inputs(&batch, traces)?;
                // Detached: a kept summary would otherwise keep its whole forward graph
                // (the recurrence's saved gates, hundreds of MB per batch at paper size).
                parts.push(if scene {
                    model.scene(&objs, &body)?.detach()
                } else {
                    model.sentence(&descr)?.detach()
                });
            }
            if parts.is_empty() {
                return Ok(None);
            }
            // (`cat` of one part returns it as is: a strided view, which index_select refuses.)
            Tensor::cat(&parts, 0)?.contiguous().map(Some)
        };
        let (Some(scenes), Some(sentences)) = (summarise(&ts, true)?, summarise(&ds, false)?)
        else {
            return Ok(Vec::new());
        };
        let mut out = Vec::with_capacity(pairs.len());
        for (sc, dc) in si.chunks(bs).zip(di.chunks(bs)) {
            let rows = |r: &[u32]| Tensor::from_slice(r, r.len(), self.device);
            let p = model.head(
                &scenes.index_select(&rows(sc)?, 0)?,
                &sentences.index_select(&rows(dc)?, 0)?,
            )?;
            out.extend(p.flatten_all()?.to_vec1::<f32>()?);
        }
        Ok(out)
    }

    fn inputs(&self, batch: &Batch, traces: &Traces) -> candle_core::Result<[Tensor; 3]> {
        let b = batch.size;
        Ok([
            Tensor::from_slice(&batch.objs, (b, traces.t, 3, 39), self.device)?,
            Tensor::from_slice(&batch.body, (b, traces.t, 1, 3), self.device)?,
            Tensor::from_slice(&batch.descr, (b, 8, self.vocab_size), self.device)?,
        ])
    }

    /// The (description, trace, label) pairs of every description of `ids`, as a test set
    /// of `traces` pairs them: for tests and benchmarks of the prediction paths.
    pub fn pairs_of(&self, ids: &[DescrId]) -> Vec<(DescrId, u32, bool)> {
        let items = standard_items(
            &self.ds.traces,
            &self.ds.positives,
            ids.iter().copied(),
            self.spec.test_size,
            self.spec.test_pos_proportion,
        );
        pairs_of_items(&items)
    }

    fn run_set(
        &self,
        model: &Model,
        name: &str,
        traces: &Traces,
        items: Vec<Item>,
        grouping: Grouping,
    ) -> candle_core::Result<TestSetResult> {
        let d = descriptions();
        let pairs = pairs_of_items(&items);
        let preds = self.predict(model, traces, &pairs)?;
        let mut k = 0;
        let mut out = Vec::with_capacity(items.len());
        for it in &items {
            let mut c = Counts::default();
            for _ in 0..it.pos.len() + it.neg.len() {
                c.add(preds[k], pairs[k].2);
                k += 1;
            }
            let desc = d.get(it.d);
            out.push(DescrMetrics {
                text: desc.text.clone(),
                category: desc.category,
                n_pos: it.pos.len(),
                n_neg: it.neg.len(),
                accuracy: c.accuracy(),
                precision: c.precision(),
                recall: c.recall(),
                f1: c.f1(),
            });
        }
        let mut groups: BTreeMap<String, Vec<Option<f64>>> = BTreeMap::new();
        for m in &out {
            let key = match grouping {
                Grouping::Category => m.category.name().to_string(),
                Grouping::Whole => name.trim_start_matches("hard_").to_string(),
            };
            groups.entry(key).or_default().push(m.f1);
        }
        let f1s: Vec<Option<f64>> = out.iter().map(|m| m.f1).collect();
        Ok(TestSetResult {
            name: name.to_string(),
            by_group: groups
                .into_iter()
                .map(|(k, v)| (k, mean_nan_as_zero(&v)))
                .collect(),
            f1_mean: nanmean(&f1s),
            descriptions: out,
        })
    }

    /// How many (description, trace) pairs [`Evaluator::evaluate`] predicts: the same
    /// samples, counted without a forward (for compute estimates).
    pub fn pairs(&self) -> usize {
        let ds = self.ds;
        let s = self.spec;
        let count = |traces: &Traces, pos: usize, m: usize, prop: f64| {
            let n_pos = Dataset::n_positives(pos, m, prop);
            n_pos + (m - n_pos).min(traces.n.saturating_sub(pos))
        };
        let mut n = 0;
        for set in &ds.split.tests {
            for &d in &set.ids {
                let pos = ds.positives[d as usize].len();
                n += count(&ds.traces, pos, s.test_size, s.test_pos_proportion);
                if s.hard_negatives {
                    if let Some(hard) = ds.hard_negatives.get(&d) {
                        let n_pos = Dataset::n_positives(pos, s.test_size, s.test_pos_proportion);
                        n += n_pos + (s.test_size - n_pos).min(hard.len());
                    }
                }
            }
        }
        if s.obs_test && ds.obs_test.n > 0 {
            for &d in &ds.split.train {
                let pos = ds.obs_positives[d as usize].len();
                if pos > 0 {
                    n += count(&ds.obs_test, pos, s.obs_test_size, s.obs_pos_proportion);
                }
            }
        }
        n
    }

    /// Every configured test set, on a pool thread (`kernels::on_pool`).
    pub fn evaluate(
        &self,
        model: &Model,
        split: &SplitSpec,
    ) -> candle_core::Result<Vec<TestSetResult>> {
        crate::models::kernels::on_pool(|| self.evaluate_here(model, split))
    }

    fn evaluate_here(
        &self,
        model: &Model,
        split: &SplitSpec,
    ) -> candle_core::Result<Vec<TestSetResult>> {
        // Without a graph: nothing is kept for a backward that never comes.
        let inference = model.inference()?;
        let model = &inference;
        let ds = self.ds;
        let s = self.spec;
        let grouping = match split {
            SplitSpec::Random { .. } => Grouping::Category,
            SplitSpec::Systematic { .. } => Grouping::Whole,
        };
        let mut out = Vec::new();
        for set in &ds.split.tests {
            let items = standard_items(
                &ds.traces,
                &ds.positives,
                set.ids.iter().copied(),
                s.test_size,
                s.test_pos_proportion,
            );
            out.push(self.run_set(model, &set.name, &ds.traces, items, grouping)?);
        }
        if s.hard_negatives {
            for set in &ds.split.tests {
                let items = set
                    .ids
                    .iter()
                    .filter_map(|&d| {
                        let hard = ds.hard_negatives.get(&d)?;
                        let pos = &ds.positives[d as usize];
                        let n_pos =
                            Dataset::n_positives(pos.len(), s.test_size, s.test_pos_proportion);
                        let n_neg = (s.test_size - n_pos).min(hard.len());
                        Some(Item {
                            d,
                            pos: pos[..n_pos].to_vec(),
                            neg: hard[..n_neg].to_vec(),
                        })
                    })
                    .collect();
                out.push(self.run_set(
                    model,
                    &format!("hard_{}", set.name),
                    &ds.traces,
                    items,
                    grouping,
                )?);
            }
        }
        if s.obs_test && ds.obs_test.n > 0 {
            // Training descriptions with a positive among the fresh traces; the others are
            // absent from the set, as the reference skips descriptions absent from its buffer.
            let known = ds
                .split
                .train
                .iter()
                .copied()
                .filter(|&d| !ds.obs_positives[d as usize].is_empty());
            let items = standard_items(
                &ds.obs_test,
                &ds.obs_positives,
                known,
                s.obs_test_size,
                s.obs_pos_proportion,
            );
            out.push(self.run_set(model, "obs", &ds.obs_test, items, Grouping::Category)?);
        }
        Ok(out)
    }
}

/// Every item's (description, trace, label) pairs: its positives, then its negatives.
fn pairs_of_items(items: &[Item]) -> Vec<(DescrId, u32, bool)> {
    let mut pairs = Vec::new();
    for it in items {
        pairs.extend(it.pos.iter().map(|&t| (it.d, t, true)));
        pairs.extend(it.neg.iter().map(|&t| (it.d, t, false)));
    }
    pairs
}

/// The §6.2 samples of each description: its first positives and first negatives.
fn standard_items(
    traces: &Traces,
    positives: &[Vec<u32>],
    ids: impl Iterator<Item = DescrId>,
    m: usize,
    prop: f64,
) -> Vec<Item> {
    ids.map(|d| {
        let (pos, neg) = Dataset::eval_set(traces, &positives[d as usize], d, m, prop);
        Item { d, pos, neg }
    })
    .collect()
}

#[derive(Clone, Copy)]
enum Grouping {
    /// Per description category (random split, new observations).
    Category,
    /// The whole set is one group (the systematic splits).
    Whole,
}
