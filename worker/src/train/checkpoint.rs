//! Checkpoints: the weights (PyTorch names, `pe.pe` included, loadable by the PyTorch twin),
//! the optimizer's moments, every generator's state, the step and the history so far. A
//! checkpoint is a directory written under a temporary name and renamed into place; `LATEST`
//! (rewritten atomically) names the newest. Files carry SHA-256 sums, checked on load.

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
    let tmp = root.join(format!(".tmp-{name}-{}", std::process::id()));
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp)?;
    }
    std::fs::create_dir(&tmp)?;
    state.files = BTreeMap::from([
        (MODEL_FILE.into(), sha256_hex(&model)),
        (OPTIM_FILE.into(), sha256_hex(&optim)),
    ]);
    std::fs::write(tmp.join(MODEL_FILE), &model)?;
    std::fs::write(tmp.join(OPTIM_FILE), &optim)?;
    std::fs::write(tmp.join(STATE_FILE), serde_json::to_vec_pretty(&state)?)?;
    let dir = root.join(&name);
    if dir.exists() {
        std::fs::remove_dir_all(&dir)?;
    }
    std::fs::rename(&tmp, &dir)?;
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
        std::fs::remove_dir_all(old.remove(0)).ok();
    }
    Ok(dir)
}

/// A verified checkpoint: its state and the bytes of its two tensor files.
pub struct Loaded {
    pub dir: PathBuf,
    pub state: TrainState,
    pub model: Vec<u8>,
    pub optim: Vec<u8>,
}

/// The step of the newest checkpoint, for display (what a resume will continue from): reads
/// only `LATEST` and its state file, not the tensors; [`load_latest`] verifies those.
pub fn latest_step(out: &Path) -> Option<usize> {
    let root = checkpoints_dir(out);
    let name = std::fs::read_to_string(root.join(LATEST)).ok()?;
    let text = std::fs::read(root.join(name.trim()).join(STATE_FILE)).ok()?;
    serde_json::from_slice::<TrainState>(&text)
        .ok()
        .map(|s| s.step)
}

/// The newest checkpoint, or `None` when there is none; a damaged one is an error naming it.
pub fn load_latest(out: &Path) -> anyhow::Result<Option<Loaded>> {
    let root = checkpoints_dir(out);
    let latest = root.join(LATEST);
    if !latest.exists() {
        return Ok(None);
    }
    let name = std::fs::read_to_string(&latest)?;
    let dir = root.join(name.trim());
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
            anyhow::bail!("checkpoint {}: checksum mismatch (corrupt or truncated); refusing to resume from it", p.display());
        }
        Ok(b)
    };
    let model = read(MODEL_FILE)?;
    let optim = read(OPTIM_FILE)?;
    Ok(Some(Loaded {
        dir,
        state,
        model,
        optim,
    }))
}
