//! What writers killed mid-write leave behind: temporary directories under a hidden prefix
//! (`.tmp-…`, `.trash-…`, `.stale-…`) whose names end in the writer's tag, `<pid>@<host>`.
//! They are never read, only take space, and are removed by the next writer that finds them
//! — but only where the writer is known dead: on this host, with no such process. A
//! directory on a shared filesystem (a Slurm cluster's run or data directory) may hold a
//! live writer's temporary from another node, whose pid means nothing here.

use std::path::Path;
use std::sync::OnceLock;

/// This process's tag, `<pid>@<host>`, for the end of its temporaries' names.
pub fn writer_tag() -> String {
    format!("{}@{}", std::process::id(), host())
}

/// The host name as the kernel has it, reduced to characters a file name and the tag's
/// parser keep (`@` and `/` dropped); read once per process.
pub fn host() -> &'static str {
    static HOST: OnceLock<String> = OnceLock::new();
    HOST.get_or_init(|| {
        let raw = std::fs::read_to_string("/proc/sys/kernel/hostname").unwrap_or_default();
        let h: String = raw
            .trim()
            .chars()
            .filter(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '.' | '_'))
            .collect();
        if h.is_empty() {
            "localhost".into()
        } else {
            h
        }
    })
}

/// Whether the writer of temporary `name` (`<prefix><anything>-<pid>@<host>`, or the older
/// `<prefix><anything>-<pid>` of this host) is known to be dead. Unknown shapes, other hosts
/// and a system without `/proc` count as alive.
pub fn writer_dead(name: &str) -> bool {
    let (rest, host_of) = match name.rsplit_once('@') {
        Some((rest, h)) => (rest, Some(h)),
        None => (name, None),
    };
    if host_of.is_some_and(|h| h != host()) {
        return false;
    }
    let Some(pid) = rest
        .rsplit_once('-')
        .and_then(|(_, p)| p.parse::<u32>().ok())
    else {
        return false;
    };
    Path::new("/proc/self").exists() && !Path::new("/proc").join(pid.to_string()).exists()
}

/// Removes the entries of `dir` whose names start with one of `prefixes` and whose writers
/// are dead ([`writer_dead`]); returns how many went. Errors are ignored: a leftover that
/// cannot be removed now is tried again by the next writer.
pub fn remove_dead_writers(dir: &Path, prefixes: &[&str]) -> usize {
    remove_dead_writers_where(dir, |name| prefixes.iter().any(|p| name.starts_with(p)))
}

/// [`remove_dead_writers`] for the temporaries whose names `is_temporary` recognises.
pub fn remove_dead_writers_where(dir: &Path, is_temporary: impl Fn(&str) -> bool) -> usize {
    let Ok(rd) = std::fs::read_dir(dir) else {
        return 0;
    };
    let mut removed = 0;
    for e in rd.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        if is_temporary(&name) && writer_dead(&name) {
            let p = e.path();
            let gone = if p.is_dir() {
                std::fs::remove_dir_all(&p)
            } else {
                std::fs::remove_file(&p)
            };
            removed += usize::from(gone.is_ok());
        }
    }
    removed
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A pid that is never alive: above the kernel's `pid_max` ceiling (2^22).
    const DEAD: u32 = 4_194_305;

    #[test]
    fn only_this_hosts_dead_writers_are_dead() {
        let me = writer_tag();
        assert!(me.starts_with(&format!("{}@", std::process::id())), "{me}");
        let h = host();
        assert!(!h.is_empty() && !h.contains('@') && !h.contains('/'));
        assert!(writer_dead(&format!(".tmp-step_0000000020-{DEAD}@{h}")));
        // Alive: this process, on this host.
        assert!(!writer_dead(&format!(".tmp-step_0000000020-{me}")));
        // Another host's writer is never judged from here.
        assert!(!writer_dead(&format!(".tmp-abc-{DEAD}@some-other-node")));
        // The older shape without a host: this host's.
        assert!(writer_dead(&format!(".trash-step_0000000020-{DEAD}")));
        // Unknown shapes are left alone.
        assert!(!writer_dead(".tmp-no-pid-here"));
        assert!(!writer_dead(".tmp-"));
    }

    #[test]
    fn removal_takes_only_dead_writers_leftovers() {
        let dir = std::env::temp_dir().join(format!("groundlab-leftovers-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let h = host();
        let dead = dir.join(format!(".tmp-abc-{DEAD}@{h}"));
        std::fs::create_dir_all(dead.join("inner")).unwrap();
        std::fs::write(dead.join("inner/f"), b"x").unwrap();
        let stale = dir.join(format!(".stale-abc-3-{DEAD}@{h}"));
        std::fs::create_dir(&stale).unwrap();
        let keep = [
            dir.join(format!(".tmp-abc-{}", writer_tag())),
            dir.join(format!(".tmp-abc-{DEAD}@some-other-node")),
            dir.join(format!("abc-{DEAD}@{h}")),
        ];
        for k in &keep {
            std::fs::create_dir(k).unwrap();
        }
        assert_eq!(remove_dead_writers(&dir, &[".tmp-", ".stale-"]), 2);
        assert!(!dead.exists() && !stale.exists());
        assert!(keep.iter().all(|k| k.exists()));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
