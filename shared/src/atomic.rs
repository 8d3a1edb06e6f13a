//! The one way the workspace replaces a file: atomically and durably.
//!
//! A temporary file beside the target (same directory, so the same filesystem) is written
//! and flushed to disk, renamed over the target, and the directory is flushed so that the
//! rename itself survives a power cut. Readers see the old file or the new one, never a
//! part; after a crash the target is the old file or the new one, never an empty one.
//!
//! The temporary is `.<name>.tmp-<pid>@<host>` (the writer's tag, [`crate::leftovers`]). A
//! writer killed between creating it and the rename leaves it behind; the first replacement
//! a process makes in a directory removes what dead writers of this host left there.

use std::collections::BTreeSet;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use crate::leftovers;

/// Writes `bytes` to `path` atomically and durably (see the module's doc). The error names
/// the file.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    replace(path, bytes, true)
}

/// Like [`write_atomic`] but without waiting for the disk: for files that only inform a
/// display (progress), where a crash may lose the last version but never leaves a part.
pub fn write_atomic_unsynced(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    replace(path, bytes, false)
}

/// Writes a *new* file `path` (inside a directory that is still to be renamed into place)
/// and flushes it to disk; the caller flushes the directory and renames it. The error names
/// the file.
pub fn write_new_synced(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    (|| {
        let mut f = std::fs::File::create(path)?;
        f.write_all(bytes)?;
        f.sync_all()
    })()
    .map_err(|e| std::io::Error::new(e.kind(), format!("cannot write {}: {e}", path.display())))
}

/// Renames the finished, flushed directory (or file) `from` to `to` and flushes the
/// parent directory, so that the rename survives a power cut.
pub fn rename_durable(from: &Path, to: &Path) -> std::io::Result<()> {
    let named = |e: std::io::Error, what: &Path| {
        std::io::Error::new(
            e.kind(),
            format!("cannot rename to {}: {e}", what.display()),
        )
    };
    std::fs::rename(from, to).map_err(|e| named(e, to))?;
    let dir = match to.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    sync_dir(dir).map_err(|e| named(e, dir))
}

/// Flushes directory `dir` itself (its entries: a rename or a new file in it) to disk.
pub fn sync_dir(dir: &Path) -> std::io::Result<()> {
    std::fs::File::open(dir)?.sync_all()
}

fn replace(path: &Path, bytes: &[u8], sync: bool) -> std::io::Result<()> {
    let named = |e: std::io::Error, what: &Path| {
        std::io::Error::new(e.kind(), format!("cannot write {}: {e}", what.display()))
    };
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    clear_dead_writers_once(dir);
    let tmp = dir.join(format!(".{name}.tmp-{}", leftovers::writer_tag()));
    let written = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        if sync {
            f.sync_all()?;
        }
        Ok(())
    })();
    if let Err(e) = written {
        let _ = std::fs::remove_file(&tmp);
        return Err(named(e, &tmp));
    }
    if let Err(e) = std::fs::rename(&tmp, path) {
        let _ = std::fs::remove_file(&tmp);
        return Err(named(e, path));
    }
    if sync {
        sync_dir(dir).map_err(|e| named(e, dir))?;
    }
    Ok(())
}

/// Whether `name` is a file temporary of [`write_atomic`]'s shape, `.<name>.tmp-<tag>`.
fn is_file_temporary(name: &str) -> bool {
    name.starts_with('.') && name[1..].contains(".tmp-")
}

/// Removes dead writers' file temporaries in `dir`, once per directory and process: a
/// directory is listed at its first replacement, not at every one (a shard's results
/// directory holds thousands of files and takes a write per trial, a run directory a
/// progress file every few steps).
fn clear_dead_writers_once(dir: &Path) {
    static SWEPT: Mutex<BTreeSet<PathBuf>> = Mutex::new(BTreeSet::new());
    let first = SWEPT
        .lock()
        .map(|mut s| !s.contains(dir) && s.insert(dir.to_path_buf()))
        .unwrap_or(false);
    if first {
        leftovers::remove_dead_writers_where(dir, is_file_temporary);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn replaces_whole_files_and_leaves_no_temporary_behind() {
        let dir = std::env::temp_dir().join(format!("groundlab-atomic-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("a.json");
        write_atomic(&p, b"one").unwrap();
        write_atomic(&p, b"two, longer").unwrap();
        write_atomic_unsynced(&p, b"three").unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"three");
        let names: Vec<_> = std::fs::read_dir(&dir)
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(names, ["a.json"]);
        let e = write_atomic(&dir.join("no/such/dir/b"), b"x").unwrap_err();
        assert!(e.to_string().contains("no/such/dir"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_dead_writers_temporary_goes_at_the_first_write_into_its_directory() {
        let dir =
            std::env::temp_dir().join(format!("groundlab-atomic-left-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let h = leftovers::host();
        // A pid above the kernel's pid_max ceiling (2^22) is never alive.
        let dead = dir.join(format!(".a.json.tmp-4194305@{h}"));
        let dead_old_shape = dir.join(".b.json.tmp-4194305");
        let other_host = dir.join(".a.json.tmp-4194305@some-other-node");
        let live = dir.join(format!(".c.json.tmp-{}", leftovers::writer_tag()));
        let not_ours = dir.join(".tmp-step_0000000020-4194305");
        for p in [&dead, &dead_old_shape, &other_host, &live, &not_ours] {
            std::fs::write(p, b"part").unwrap();
        }
        write_atomic(&dir.join("a.json"), b"whole").unwrap();
        assert!(!dead.exists() && !dead_old_shape.exists());
        assert!(other_host.exists() && live.exists() && not_ours.exists());
        assert_eq!(std::fs::read(dir.join("a.json")).unwrap(), b"whole");
        // Listed once per process: a leftover that appears later waits for the next process.
        std::fs::write(&dead, b"part").unwrap();
        write_atomic(&dir.join("a.json"), b"again").unwrap();
        assert!(dead.exists());
        assert!(is_file_temporary(".a.json.tmp-1@h") && !is_file_temporary("a.json.tmp-1"));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
