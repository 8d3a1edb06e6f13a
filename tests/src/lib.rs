//! Helpers for the end-to-end tests: where the built binaries and the repository's
//! fixtures are.

use std::path::{Path, PathBuf};

pub mod sweep;

/// The repository root.
pub fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("tests/ sits in the repo root")
        .to_path_buf()
}

pub fn fixture(name: &str) -> PathBuf {
    repo_root().join("fixtures").join(name)
}

/// A binary of the workspace, built by cargo for the test run (see `tests/Cargo.toml`).
pub fn bin(name: &str) -> PathBuf {
    let mut dir = std::env::current_exe().expect("test binary path");
    dir.pop();
    if dir.ends_with("deps") {
        dir.pop();
    }
    let p = dir.join(name);
    assert!(
        p.exists(),
        "{} not built; run the tests through cargo from the workspace",
        p.display()
    );
    // `cargo test -p groundlab-tests` alone does not rebuild other packages' binaries: a
    // binary older than its sources would test yesterday's code.
    let built = std::fs::metadata(&p)
        .and_then(|m| m.modified())
        .expect("binary mtime");
    for src in [
        format!("{name}/src"),
        format!("{name}/migrations"),
        "shared/src".into(),
    ] {
        if let Some(newer) = newest(&repo_root().join(&src)) {
            assert!(
                newer <= built,
                "{} is older than its sources under {src}/; run `cargo test --workspace` (or `cargo build --workspace` first)",
                p.display()
            );
        }
    }
    p
}

fn newest(dir: &Path) -> Option<std::time::SystemTime> {
    let mut best = None;
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).ok()?.flatten() {
            let path = e.path();
            if path.is_dir() {
                stack.push(path);
            } else if path
                .extension()
                .is_some_and(|x| x == "rs" || x == "sql" || x == "toml")
            {
                let t = e.metadata().ok()?.modified().ok()?;
                best = Some(best.map_or(t, |b: std::time::SystemTime| b.max(t)));
            }
        }
    }
    best
}

/// A test's scratch directory. It is removed when the test passes and kept, with its path
/// on stderr, when the test fails (the logs, databases and run folders in it are what one
/// reads to find out why); so a green run leaves nothing behind in the temp directory.
pub struct Scratch(PathBuf);

impl Scratch {
    /// `<temp>/<parent>/<name>-<pid>`, emptied first if an earlier failed run left it.
    pub fn new(parent: &str, name: &str) -> Scratch {
        let d = std::env::temp_dir()
            .join(parent)
            .join(format!("{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap_or_else(|e| panic!("scratch dir {}: {e}", d.display()));
        Scratch(d)
    }
}

impl std::ops::Deref for Scratch {
    type Target = Path;
    fn deref(&self) -> &Path {
        &self.0
    }
}

impl AsRef<Path> for Scratch {
    fn as_ref(&self) -> &Path {
        &self.0
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        if std::thread::panicking() {
            eprintln!("kept for inspection: {}", self.0.display());
        } else {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }
}

/// A scratch directory for one end-to-end test (see [`Scratch`]).
pub fn scratch(name: &str) -> Scratch {
    Scratch::new("groundlab-e2e", name)
}

/// One dataset cache for every end-to-end test (content-addressed and safe to share).
pub fn shared_data_cache() -> PathBuf {
    let d = std::env::temp_dir().join("groundlab-e2e").join("data");
    std::fs::create_dir_all(&d).expect("data cache");
    d
}

/// The parent pid of a process (from /proc), if it is alive.
pub fn ppid(pid: u32) -> Option<u32> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // "pid (comm) state ppid ..." — comm may hold spaces; split after the last ')'.
    let rest = &stat[stat.rfind(')')? + 2..];
    rest.split_whitespace().nth(1)?.parse().ok()
}

/// Live children of `pid`.
pub fn children(pid: u32) -> Vec<u32> {
    let mut out = Vec::new();
    if let Ok(rd) = std::fs::read_dir("/proc") {
        for e in rd.flatten() {
            if let Some(p) = e.file_name().to_str().and_then(|s| s.parse::<u32>().ok()) {
                let zombie = std::fs::read_to_string(format!("/proc/{p}/stat"))
                    .map(|s| s[s.rfind(')').map_or(0, |i| i + 2)..].starts_with('Z'))
                    .unwrap_or(true);
                if ppid(p) == Some(pid) && !zombie {
                    out.push(p);
                }
            }
        }
    }
    out
}

/// Sends SIGKILL to a process.
pub fn kill9(pid: u32) {
    let ok = std::process::Command::new("kill")
        .args(["-9", &pid.to_string()])
        .status()
        .expect("run kill")
        .success();
    assert!(ok, "kill -9 {pid}");
}
