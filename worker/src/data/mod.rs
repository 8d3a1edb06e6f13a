//! Datasets (docs/spec/EXPERIMENTS.md §1–§3, §6): generation from the scripted bot with coverage and
//! pruning, labels, splits and evaluation sets, the on-disk format, and the modular-buffer
//! batch sampler.

pub mod generate;
pub mod sampler;
pub mod store;
pub mod traces;

pub use generate::{generate, GenerateError, Generated, Progress};
pub use sampler::{Batch, Sampler};
pub use store::{Dataset, StoreError, FORMAT_VERSION};
pub use traces::Traces;
