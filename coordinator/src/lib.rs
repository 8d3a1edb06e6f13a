//! The groundlab coordinator as a library: grids, the results store, local dispatch and
//! its state machine, the Slurm backend, queries, statistics and reports. The `coordinator`
//! binary (`main.rs`) parses the command line and calls [`cli::run`].
//!
//! Modules: [`grid`] (grid files → jobs), [`store`] (the SQLite results store),
//! [`dispatch`] (worker processes over iceoryx2, driven by the pure [`dispatch::core`]),
//! [`query`] (status, results, export), [`sweep`] (the `sweep` and `sync` commands and their
//! live display), [`slurm`] (the Slurm backend), [`stats`] (Welch, Holm, Hedges' g),
//! [`compare`] (the `compare` command), [`pipeline`] (multi-stage sweeps), [`report`]
//! (report.md and report.html), [`cli`] (the command line).

pub mod cli;
pub mod compare;
pub mod dispatch;
pub mod grid;
pub mod pipeline;
pub mod query;
pub mod report;
pub mod slurm;
pub mod stats;
pub mod store;
pub mod sweep;

pub use cli::DbArg;
