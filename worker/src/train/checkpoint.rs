//! Checkpoints: the weights (PyTorch names, `pe.pe` included, loadable by the PyTorch twin),
//! the optimizer's moments, every generator's state, the step and the history so far. A
//! checkpoint is a directory written under a temporary name — each file flushed to disk, then
//! the directory — and renamed into place (the rename flushed too); `LATEST` (rewritten
//! atomically) names the newest. The previous checkpoint is kept: files carry SHA-256 sums,
//! checked on load, and a damaged newest checkpoint falls back to the previous one
//! ([`load_newest_intact`]), so a run is never stuck on a bad file.

use crate::rng::RngState;
use groundlab_shared::run::{CurveRow, EvalRecord};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

pub const MODEL_FILE: &str = "model.safetensors";
pub const OPTIM_FILE: &str = "optimizer.safetensors";
pub const STATE_FILE: &str = "state.json";
const LATEST: &str = "LATEST";

/// Training-metric accumulators of the current window.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Window {
    pub n: usize,
    pub loss: f64,
    pub accuracy: f64,
    pub precision: f64,
    pub recall: f64,
    pub f1: f64,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainState {
    pub step: usize,
    pub sampler_rng: RngState,
    pub dropout_rng: RngState,
    pub window: Window,
    pub curve: Vec<CurveRow>,
    pub evals: Vec<EvalRecord>,
    pub train_seconds: f64,
    pub eval_seconds: f64,
    /// SHA-256 of the model and optimizer files.
    pub files: BTreeMap<String, String>,
}

pub fn sha256_hex(bytes: &[u8]) -> String {
    Sha256::digest(bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

pub use groundlab_shared::atomic::write_atomic;
use groundlab_shared::atomic::{rename_durable, sync_dir, write_new_synced};
use groundlab_shared::leftovers::writer_tag;

pub fn checkpoints_dir(out: &Path) -> PathBuf {
    out.join("checkpoints")
}

/// Saves a checkpoint of `step` (files given as bytes) and points `LATEST` at it; older
/// checkpoints but the previous one are removed.
pub fn save(
    out: &Path,
    mut state: TrainState,
    model: Vec<u8>,
    optim: Vec<u8>,
) -> anyhow::Result<PathBuf> {
    let root = checkpoints_dir(out);
    std::fs::create_dir_all(&root)?;
    let name = format!("step_{:010}", state.step);
    let tmp = root.join(format!(".tmp-{name}-{}", writer_tag()));
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp)?;
    }
    remove_abandoned(&root);
    std::fs::create_dir(&tmp)?;
    state.files = BTreeMap::from([
        (MODEL_FILE.into(), sha256_hex(&model)),
        (OPTIM_FILE.into(), sha256_hex(&optim)),
    ]);
    write_new_synced(&tmp.join(MODEL_FILE), &model)?;
    write_new_synced(&tmp.join(OPTIM_FILE), &optim)?;
    write_new_synced(&tmp.join(STATE_FILE), &serde_json::to_vec_pretty(&state)?)?;
    sync_dir(&tmp)?;
    let dir = root.join(&name);
    if dir.exists() {
        discard(&dir)?;
    }
    rename_durable(&tmp, &dir)?;
    write_atomic(&root.join(LATEST), name.as_bytes())?;
    let mut old: Vec<PathBuf> = std::fs::read_dir(&root)?
        .flatten()
        .map(|e| e.path())
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with("step_"))
                && *p != dir
        })
        .collect();
    old.sort();
    while old.len() > 1 {
        discard(&old.remove(0)).ok();
    }
    groundlab_shared::fault::point("checkpoint-written");
    Ok(dir)
}

/// Removes a checkpoint directory so that no crash leaves half of it under its `step_` name:
/// it is first renamed out of that namespace (`.trash-<name>-<tag>`, the rename flushed), then
/// deleted. A `kill -9` during the deletion leaves only a trash directory, which nothing reads
/// and [`remove_abandoned`] clears; a half-deleted `step_` directory would be taken for a
/// checkpoint (and fail its checks) on the next resume.
fn discard(dir: &Path) -> std::io::Result<()> {
    let (Some(root), Some(name)) = (dir.parent(), dir.file_name()) else {
        return std::fs::remove_dir_all(dir);
    };
    let trash = root.join(format!(
        ".trash-{}-{}",
        name.to_string_lossy(),
        writer_tag()
    ));
    if trash.exists() {
        std::fs::remove_dir_all(&trash)?;
    }
    rename_durable(dir, &trash)?;
    groundlab_shared::fault::point("checkpoint-discarding");
    std::fs::remove_dir_all(&trash)
}

/// Removes what writers that died mid-checkpoint (`kill -9`, a node lost) left behind: the
/// temporary directory of a write (`.tmp-<name>-<tag>`) or of a removal
/// (`.trash-<name>-<tag>`) whose writer is known dead (this host, no such pid:
/// [`groundlab_shared::leftovers`]). Never read, they only take space. A live writer's (an
/// orphaned worker finishing its write, here or on another node of a shared filesystem) is
/// left alone.
fn remove_abandoned(root: &Path) {
    groundlab_shared::leftovers::remove_dead_writers(root, &[".tmp-", ".trash-"]);
}

/// A verified checkpoint: its state and the bytes of its two tensor files.
pub struct Loaded {
    pub dir: PathBuf,
    pub state: TrainState,
    pub model: Vec<u8>,
    pub optim: Vec<u8>,
}

/// The step of the newest checkpoint, for display (what a resume will continue from): reads
/// only `LATEST` and its state file, not the tensors; [`load_newest_intact`] verifies those.
pub fn latest_step(out: &Path) -> Option<usize> {
    let root = checkpoints_dir(out);
    let name = std::fs::read_to_string(root.join(LATEST)).ok()?;
    let name = name.trim();
    // Only a checkpoint of this run: `LATEST` is never followed out of it.
    if !name.starts_with("step_") || name.contains(['/', '\\']) {
        return None;
    }
    let text = std::fs::read(root.join(name).join(STATE_FILE)).ok()?;
    serde_json::from_slice::<TrainState>(&text)
        .ok()
        .map(|s| s.step)
}

/// Whether `out` holds any checkpoint (intact or not).
pub fn any(out: &Path) -> bool {
    !step_dirs(&checkpoints_dir(out)).is_empty()
}

/// The checkpoint directories under `root`, newest (highest step) first. Only complete
/// ones carry the `step_` name: a directory is renamed to it after its files are on disk.
fn step_dirs(root: &Path) -> Vec<PathBuf> {
    let mut dirs: Vec<PathBuf> = std::fs::read_dir(root)
        .map(|rd| {
            rd.flatten()
                .map(|e| e.path())
                .filter(|p| {
                    p.file_name()
                        .and_then(|n| n.to_str())
                        .is_some_and(|n| n.starts_with("step_"))
                })
                .collect()
        })
        .unwrap_or_default();
    // Zero-padded steps: the names sort as the steps do.
    dirs.sort();
    dirs.reverse();
    dirs
}

/// The newest intact checkpoint, or `None` when there is none. A damaged one (a missing or
/// truncated file, a checksum that does not match) is logged with its step, removed, and
/// the previous one tried; when none is intact the run starts over (logged too).
pub fn load_newest_intact(out: &Path) -> anyhow::Result<Option<Loaded>> {
    let root = checkpoints_dir(out);
    // What a killed predecessor left mid-write or mid-removal goes now, not at the next save:
    // a run resumed at its last step saves nothing more.
    remove_abandoned(&root);
    let dirs = step_dirs(&root);
    let n = dirs.len();
    for dir in dirs {
        match load(&dir) {
            Ok(ck) => return Ok(Some(ck)),
            Err(e) => {
                tracing::warn!("{e:#}; removing it and trying the previous checkpoint");
                discard(&dir).ok();
            }
        }
    }
    if n > 0 {
        tracing::warn!(
            "{}: none of its {n} checkpoints is intact; the run starts over from step 0",
            out.display()
        );
    }
    Ok(None)
}

/// One checkpoint directory, verified (its state parses, its files match their checksums);
/// an error names the damaged file. Reads only: nothing is removed.
pub fn load(dir: &Path) -> anyhow::Result<Loaded> {
    let dir = dir.to_path_buf();
    let spath = dir.join(STATE_FILE);
    let text = std::fs::read(&spath)
        .map_err(|e| anyhow::anyhow!("checkpoint {}: {e}", spath.display()))?;
    let state: TrainState = serde_json::from_slice(&text)
        .map_err(|e| anyhow::anyhow!("checkpoint {}: corrupt state: {e}", spath.display()))?;
    let read = |f: &str| -> anyhow::Result<Vec<u8>> {
        let p = dir.join(f);
        let b =
            std::fs::read(&p).map_err(|e| anyhow::anyhow!("checkpoint {}: {e}", p.display()))?;
        let want = state.files.get(f).ok_or_else(|| {
            anyhow::anyhow!("checkpoint {}: no checksum for {f}", spath.display())
        })?;
        if &sha256_hex(&b) != want {
            anyhow::bail!(
                "checkpoint {} (step {}): checksum mismatch (corrupt or truncated)",
                p.display(),
                state.step
            );
        }
        Ok(b)
    };
    let model = read(MODEL_FILE)?;
    let optim = read(OPTIM_FILE)?;
    Ok(Loaded {
        dir,
        state,
        model,
        optim,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use groundlab_tests::Scratch;

    fn state(step: usize) -> TrainState {
        let rng = RngState {
            seed: [7; 32],
            stream: 0,
            word_pos: "0".into(),
        };
        TrainState {
            step,
            sampler_rng: rng.clone(),
            dropout_rng: rng,
            window: Window::default(),
            curve: Vec::new(),
            evals: Vec::new(),
            train_seconds: 0.0,
            eval_seconds: 0.0,
            files: BTreeMap::new(),
        }
    }

    fn save_step(out: &Path, step: usize) -> PathBuf {
        let w = format!("weights {step}").into_bytes();
        save(out, state(step), w, b"moments".to_vec()).unwrap()
    }

    fn names(root: &Path) -> Vec<String> {
        let mut v: Vec<String> = std::fs::read_dir(root)
            .unwrap()
            .flatten()
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .collect();
        v.sort();
        v
    }

    /// A pid that is not alive: above the kernel's `pid_max` ceiling (2^22).
    const DEAD: u32 = 4_194_305;

    #[test]
    fn two_checkpoints_are_kept_and_a_removal_killed_midway_leaves_no_step_directory() {
        let out = Scratch::new("groundlab-checkpoint-tests", "keep");
        let root = checkpoints_dir(&out);
        for step in [10, 20, 30] {
            save_step(&out, step);
        }
        assert_eq!(
            names(&root),
            ["LATEST", "step_0000000020", "step_0000000030"]
        );
        assert_eq!(latest_step(&out), Some(30));

        // A writer killed while it deleted step 20: renamed out of the `step_` names first,
        // only a trash directory is left, missing files and all; and one killed mid-write.
        let trash = root.join(format!(".trash-step_0000000020-{DEAD}"));
        std::fs::rename(root.join("step_0000000020"), &trash).unwrap();
        std::fs::remove_file(trash.join(STATE_FILE)).unwrap();
        std::fs::create_dir(root.join(format!(".tmp-step_0000000040-{DEAD}"))).unwrap();
        // A live writer's temporary is not touched (this process is alive), nor another
        // host's (a node sharing the filesystem); a dead writer's of this host goes.
        let live = root.join(format!(".tmp-step_0000000040-{}", writer_tag()));
        std::fs::create_dir(&live).unwrap();
        let remote = root.join(format!(".tmp-step_0000000040-{DEAD}@some-other-node"));
        std::fs::create_dir(&remote).unwrap();
        let host = groundlab_shared::leftovers::host();
        std::fs::create_dir(root.join(format!(".trash-step_0000000010-{DEAD}@{host}"))).unwrap();
        let ck = load_newest_intact(&out)
            .unwrap()
            .expect("step 30 is intact");
        assert_eq!(ck.state.step, 30);
        assert_eq!(ck.model, b"weights 30");
        std::fs::remove_dir(&live).unwrap();
        std::fs::remove_dir(&remote).unwrap();
        assert_eq!(
            names(&root),
            ["LATEST", "step_0000000030"],
            "the dead writers' leftovers are gone at resume"
        );

        save_step(&out, 40);
        save_step(&out, 50);
        assert_eq!(
            names(&root),
            ["LATEST", "step_0000000040", "step_0000000050"]
        );
        for n in ["step_0000000040", "step_0000000050"] {
            load(&root.join(n)).unwrap();
        }
    }

    #[test]
    fn a_damaged_checkpoint_is_discarded_whole_and_its_predecessor_loaded() {
        let out = Scratch::new("groundlab-checkpoint-tests", "damaged");
        let root = checkpoints_dir(&out);
        save_step(&out, 1);
        let newest = save_step(&out, 2);
        std::fs::write(newest.join(MODEL_FILE), b"truncated").unwrap();
        let ck = load_newest_intact(&out).unwrap().unwrap();
        assert_eq!(ck.state.step, 1);
        assert_eq!(names(&root), ["LATEST", "step_0000000001"]);
        // Saving a step that already exists replaces it whole.
        save_step(&out, 1);
        assert_eq!(
            load(&root.join("step_0000000001")).unwrap().model,
            b"weights 1"
        );
        assert_eq!(names(&root), ["LATEST", "step_0000000001"]);
    }
}
