//! Crash points for the durability tests. With `GROUNDLAB_CRASH_AT=<point>:<n>` in its
//! environment, a process aborts the `n`-th time it passes `point` (and every time after
//! that count is reached again in a new process): no unwinding, no buffered output flushed,
//! no destructor run — the state its files are in is what a `kill -9` or a power cut at
//! that moment leaves (with the fsyncs that came before). Without the variable a point
//! costs one atomic load.
//!
//! Points: `checkpoint-written` (worker: a checkpoint and `LATEST` are on disk),
//! `checkpoint-discarding` (worker: an old checkpoint is renamed to trash, not yet deleted),
//! `result-committed` (coordinator: a result's transaction has committed).

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::OnceLock;

pub const ENV: &str = "GROUNDLAB_CRASH_AT";

static PASSED: AtomicUsize = AtomicUsize::new(0);

fn target() -> Option<&'static (String, usize)> {
    static T: OnceLock<Option<(String, usize)>> = OnceLock::new();
    T.get_or_init(|| {
        let v = std::env::var(ENV).ok()?;
        let (p, n) = v.rsplit_once(':')?;
        Some((p.to_string(), n.parse().ok().filter(|n| *n > 0)?))
    })
    .as_ref()
}

/// Passes crash point `name` (see the module's doc).
pub fn point(name: &str) {
    if let Some((p, n)) = target() {
        if p == name && PASSED.fetch_add(1, Ordering::SeqCst) + 1 == *n {
            eprintln!("{ENV}: aborting at {name} #{n}");
            std::process::abort();
        }
    }
}
