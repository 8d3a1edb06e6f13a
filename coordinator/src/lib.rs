//! The groundlab coordinator as a library: grids, the results store, local dispatch and
//! its state machine, the Slurm backend, queries, statistics and reports. The `coordinator`
//! binary (`main.rs`) parses the command line and calls [`cli::run`].
//!
//! Modules, each depending only on those after it in this list: [`cli`] (the command line),
//! [`report`] (report.md and report.html), [`compare`] (the `compare` command),
//! [`pipeline`] (multi-stage sweeps), [`sweep`] (the `sweep` and `sync` commands, their
//! live display, and the rounds of adaptive seeds), [`dispatch`] (worker processes over
//! iceoryx2, driven by the pure [`dispatch::core`]), [`slurm`] (the Slurm backend),
//! [`backend`] (what the two backends share), [`query`] (status, results, export),
//! [`estimate`] (compute estimates from timing probes), [`store`] (the SQLite results store:
//! all SQL), [`grid`] (grid files → jobs), [`prune`] (ASHA and the median rule, pure),
//! [`adaptive`] (adaptive seeds: the rounds replayed, pure), [`claims`] (the paper's
//! comparisons), [`verdict`] (a test's decision, its power and the n it would need),
//! [`sequential`] (group-sequential boundaries), [`stats`] (Welch, Holm, Hedges' g).

pub mod adaptive;
pub mod backend;
pub mod claims;
pub mod cli;
pub mod compare;
pub mod dispatch;
pub mod estimate;
pub mod grid;
pub mod pipeline;
pub mod prune;
pub mod query;
pub mod report;
pub mod sequential;
pub mod slurm;
pub mod stats;
pub mod store;
pub mod sweep;
pub mod verdict;

pub use cli::DbArg;
