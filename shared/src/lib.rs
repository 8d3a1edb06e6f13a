//! What crosses the process boundary between the groundlab coordinator and its workers:
//! run specs and results, job identity, the protocol messages and their iceoryx2 transport,
//! the Slurm plan and result files, the one atomic file write, the crash points of the
//! durability tests, and the name of the machine that timing probes are filed under. No
//! candle, no sqlx.

pub mod atomic;
pub mod fault;
pub mod ipc;
pub mod job;
pub mod leftovers;
pub mod machine;
pub mod protocol;
pub mod run;
pub mod shard;
pub mod spec;

/// Bumped whenever a serialized type shared by the two binaries changes.
pub const PROTOCOL_VERSION: u32 = 5;
