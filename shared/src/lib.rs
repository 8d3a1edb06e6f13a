//! What crosses the process boundary between the groundlab coordinator and its workers:
//! job specs, ids and (later) the IPC protocol. No candle, no sqlx, no I/O.

pub mod run;
pub mod spec;

/// Bumped whenever a serialized type shared by the two binaries changes.
pub const PROTOCOL_VERSION: u32 = 1;
