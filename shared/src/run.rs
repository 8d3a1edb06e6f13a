//! One training run: its spec (what the coordinator sends as a job) and its result (what a
//! worker reports back). Failure is data: a run that fails or collapses still has a result.

use crate::spec::{DataConfig, DescrCategory, ModelConfig};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::PathBuf;

/// Everything that determines a training run (docs/spec/EXPERIMENTS.md §3–§6).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunSpec {
    #[serde(default)]
    pub data: DataConfig,
    pub model: ModelConfig,
    #[serde(default = "d_lr")]
    pub lr: f64,
    #[serde(default = "d_steps")]
    pub steps: usize,
    #[serde(default = "d_batch")]
    pub batch_size: usize,
    /// Probability that a sampled description is paired with a positive trace.
    #[serde(default = "d_pos")]
    pub positive_ratio: f64,
    /// Evaluate every this many steps, and always after the last one.
    #[serde(default = "d_eval_every")]
    pub eval_every: usize,
    #[serde(default)]
    pub eval: EvalSpec,
    /// Checkpoint every this many steps (0: only at evaluations and the end).
    #[serde(default = "d_ckpt")]
    pub checkpoint_every: usize,
    /// Training metrics are averaged over windows of this many steps.
    #[serde(default = "d_log")]
    pub log_every: usize,
    /// Seeds the weights, the dropout masks and the batch sampler (each its own stream).
    #[serde(default)]
    pub seed: u64,
    #[serde(default = "d_device")]
    pub device: String,
    /// The run directory.
    #[serde(default = "d_out")]
    pub out_dir: PathBuf,
    /// Where datasets are cached (generated there when missing).
    #[serde(default = "d_cache")]
    pub data_cache: PathBuf,
}

/// The evaluation protocol (docs/spec/EXPERIMENTS.md §6.2–§6.5).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EvalSpec {
    /// M for the held-out test sets.
    pub test_size: usize,
    /// `n_pos = min(|pos|, ⌊M · proportion / 2⌋)`.
    pub test_pos_proportion: f64,
    /// The new-observation test (training descriptions on fresh traces).
    pub obs_test: bool,
    pub obs_test_size: usize,
    pub obs_pos_proportion: f64,
    /// The hard-negative control on the test sets.
    pub hard_negatives: bool,
    /// Samples per evaluation forward.
    pub batch_size: usize,
}

impl Default for EvalSpec {
    fn default() -> Self {
        EvalSpec {
            test_size: 8000,
            test_pos_proportion: 0.2,
            obs_test: true,
            obs_test_size: 5000,
            obs_pos_proportion: 0.2,
            hard_negatives: true,
            batch_size: 512,
        }
    }
}

fn d_lr() -> f64 {
    1e-4
}
fn d_steps() -> usize {
    150_000
}
fn d_batch() -> usize {
    512
}
fn d_pos() -> f64 {
    0.1
}
fn d_eval_every() -> usize {
    100_000
}
fn d_ckpt() -> usize {
    10_000
}
fn d_log() -> usize {
    1000
}
fn d_device() -> String {
    "cpu".into()
}
fn d_out() -> PathBuf {
    PathBuf::from("runs/run")
}
fn d_cache() -> PathBuf {
    PathBuf::from("data")
}

impl RunSpec {
    /// Whether the run asks for a CUDA device: `cuda` (the first GPU the worker sees) or
    /// `cuda:N`. A local sweep with `--gpus` sends such runs to its GPU workers.
    pub fn wants_cuda(&self) -> bool {
        self.device == "cuda" || self.device.starts_with("cuda:")
    }

    /// Range checks; errors name the key and the value.
    pub fn validate(&self) -> Result<(), crate::spec::ConfigError> {
        use crate::spec::ConfigError;
        let err = |key, value: String, reason| Err(ConfigError { key, value, reason });
        self.data.validate()?;
        self.model.validate()?;
        if !(self.lr.is_finite() && self.lr > 0.0) {
            return err("lr", self.lr.to_string(), "must be a positive number");
        }
        if self.steps == 0 {
            return err("steps", "0".into(), "must be ≥ 1");
        }
        if self.batch_size == 0 {
            return err("batch_size", "0".into(), "must be ≥ 1");
        }
        if !(0.0..=1.0).contains(&self.positive_ratio) {
            return err(
                "positive_ratio",
                self.positive_ratio.to_string(),
                "must be in [0, 1]",
            );
        }
        if self.eval_every == 0 {
            return err("eval_every", "0".into(), "must be ≥ 1");
        }
        if self.log_every == 0 {
            return err("log_every", "0".into(), "must be ≥ 1");
        }
        let cuda_index = self.device.strip_prefix("cuda:");
        if !(self.device == "cpu"
            || self.device == "cuda"
            || cuda_index.is_some_and(|n| n.parse::<u32>().is_ok()))
        {
            return err(
                "device",
                self.device.clone(),
                "expected cpu, cuda or cuda:N",
            );
        }
        if self.eval.test_size == 0 || self.eval.batch_size == 0 {
            return err(
                "eval.test_size",
                self.eval.test_size.to_string(),
                "sizes must be ≥ 1",
            );
        }
        Ok(())
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RunStatus {
    Completed,
    /// Stopped early (a non-finite loss); `reason` says why.
    Failed,
    /// Finished, but predicts no positive on any test description.
    Collapsed,
}

/// Accuracy, precision, recall and F1 of one description; `None` where the reference has NaN.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DescrMetrics {
    pub text: String,
    pub category: DescrCategory,
    pub n_pos: usize,
    pub n_neg: usize,
    pub accuracy: Option<f64>,
    pub precision: Option<f64>,
    pub recall: Option<f64>,
    pub f1: Option<f64>,
}

/// One test set at one evaluation.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TestSetResult {
    /// `random`, `1`…`5` (systematic), `obs` (new observations), `hard_1`… (hard negatives).
    pub name: String,
    /// Macro F1 per group with NaN counted as 0: per category, or the whole set for a
    /// systematic split (key = the set's name).
    pub by_group: BTreeMap<String, f64>,
    /// Mean F1 ignoring NaN (`f1_mean` of the reference); `None` if all are NaN.
    pub f1_mean: Option<f64>,
    pub descriptions: Vec<DescrMetrics>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EvalRecord {
    pub step: usize,
    pub seconds: f64,
    pub test_sets: Vec<TestSetResult>,
}

/// One row of the training curve: metrics averaged over a window of `log_every` steps.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CurveRow {
    pub step: usize,
    pub loss: f64,
    pub accuracy: f64,
    pub precision: f64,
    pub recall: f64,
    pub f1: f64,
}

/// What a run reports.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RunResult {
    pub status: RunStatus,
    pub reason: Option<String>,
    pub steps_done: usize,
    pub parameters: usize,
    pub evals: Vec<EvalRecord>,
    /// The training curve (also `train_curve.csv` in the run directory).
    #[serde(default)]
    pub curve: Vec<CurveRow>,
    pub train_seconds: f64,
    pub eval_seconds: f64,
    /// What computed it: the device and, on the CPU, the instruction set the kernels ran
    /// with (`cpu avx2+fma`, `cpu avx512`). Results are bit-identical only between runs with
    /// the same value (any thread count); across CPU kinds they differ in the last bits,
    /// and a trajectory can diverge from there. Empty in results of older groundlabs.
    #[serde(default)]
    pub compute: String,
}

impl RunResult {
    pub fn final_eval(&self) -> Option<&EvalRecord> {
        self.evals.last()
    }
}

/// Where a run of a pruned sweep stops before its last step: at `step` (a rung), after a
/// checkpoint and a cheaper evaluation of the held-out test sets with M = `test_size`
/// pairs per description. The run continues from that checkpoint if the sweep promotes it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct StopAt {
    pub step: usize,
    pub test_size: usize,
}

/// What a run reports at a rung: the training loss and the rung evaluation's F1.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RungReport {
    /// The rung's step, as the order named it ([`StopAt::step`]).
    pub rung: usize,
    /// The step the run stopped at: the rung's, unless a checkpoint had it past the rung
    /// already (the rungs of a grid changed between two of its runs).
    pub step: usize,
    /// The mean training loss over the steps since the last `log_every` window closed, or
    /// of that window when the rung is on its edge.
    pub loss: f64,
    /// Macro F1 per group on the held-out test sets (per category on the random split,
    /// per set on the systematic one), NaN counted as 0 as in the report.
    pub by_group: BTreeMap<String, f64>,
    /// The mean of `by_group`.
    pub mean_f1: f64,
    /// The rung evaluation's M.
    pub test_size: usize,
    pub seconds: f64,
}

/// How a worker's run of a job ended: its result, or a stop at a rung.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RunOutcome {
    Finished(Box<RunResult>),
    Rung(RungReport),
}

/// What a sweep's compute estimate needs of one run spec on one machine (`worker check
/// probe`): the median training step, the evaluation's cost per pair, and the pairs of a
/// full evaluation (and of a rung evaluation).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Probe {
    pub train_ms: f64,
    pub eval_ms_per_pair: f64,
    pub eval_pairs: usize,
    pub rung_pairs: Option<usize>,
    pub params: usize,
    /// What computed it (`cpu avx2+fma`, a CUDA device).
    pub compute: String,
}
