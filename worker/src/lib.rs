//! The groundlab worker: the Temporal Playground (environment, scripted bot, language),
//! datasets, the eight models, training and evaluation, and the `worker` command line.
//!
//! Domain modules first; `cli` (the command files: one per command group, the `serve` loop
//! of local sweeps and the `run-shard` loop of Slurm tasks) depends on them, never the other
//! way.

pub mod alloc;
pub mod data;
pub mod env;
pub mod episode;
pub mod grammar;
pub mod models;
pub mod rng;
pub mod train;

pub mod cli;
