//! The groundlab worker: the Temporal Playground (environment, scripted bot, language), and
//! the command-line tools that check the port against the authors' recordings.

pub mod alloc;
pub mod bot;
pub mod cli;
pub mod data;
pub mod data_cli;
pub mod env;
pub mod grammar;
pub mod model_cli;
pub mod models;
pub mod replay;
pub mod rng;
pub mod serve;
pub mod shard;
pub mod svg;
pub mod train;
pub mod train_cli;
