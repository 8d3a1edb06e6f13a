//! The allocator setting every groundlab binary starts with.
//!
//! A training step frees and reallocates the same few gigabytes of tensors; by default
//! mimalloc hands freed memory back to the kernel after 10 ms, and on a virtual machine
//! faulting it back in (zeroed pages, and the host's own faults behind them) cost as much
//! as the arithmetic: a UT 256/4/8 step at B = 64 took 8.4 s with purging and 4.1 s without.
#![allow(unsafe_code)]

use std::ffi::{c_int, c_long};

/// `mi_option_purge_delay` in mimalloc's `mi_option_t` (v2 and v3).
const MI_OPTION_PURGE_DELAY: c_int = 15;

unsafe extern "C" {
    /// From the mimalloc library that the `mimalloc` crate links in.
    fn mi_option_set(option: c_int, value: c_long);
}

/// Keeps freed memory mapped for reuse (`MIMALLOC_PURGE_DELAY=-1`), unless the environment
/// already chose a purge delay. Call first thing in `main`.
pub fn keep_freed_memory() {
    if std::env::var_os("MIMALLOC_PURGE_DELAY").is_none() {
        // SAFETY: a plain setter of a global integer option, valid at any time.
        unsafe { mi_option_set(MI_OPTION_PURGE_DELAY, -1) }
    }
}
