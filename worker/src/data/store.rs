//! The on-disk dataset format (see `docs/dataset-format.md`). A dataset lives in
//! `<cache>/<hash>/`, where the hash covers the data config and the format and generator
//! versions: two jobs with the same config share one copy, and a changed config or generator
//! never reuses a stale one. A dataset directory is written under a temporary name and
//! renamed into place; its manifest records a SHA-256 for every file, checked on load.

use super::generate::Generated;
use super::traces::{Traces, DYNAMIC, LABEL_BYTES, STATIC};
use crate::env::N_OBJECTS;
use crate::grammar::{descriptions, DescrId, Split, TestSet, N_DESCRIPTIONS};
use groundlab_shared::spec::{DataConfig, DescrCategory};
use safetensors::tensor::{Dtype, TensorView};
use safetensors::SafeTensors;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Version of the files' layout; a dataset of another version is refused.
pub const FORMAT_VERSION: u32 = 1;
/// Version of what generates the data (bot, environment, grammar): part of the hash, so a
/// behaviour change never reuses old data. Bump it with any change of their output.
pub const GENERATOR_VERSION: u32 = 2;
pub const MANIFEST: &str = "manifest.json";
pub const TRACES_FILE: &str = "traces.safetensors";
pub const OBS_FILE: &str = "obs_test.safetensors";
pub const HARD_FILE: &str = "hard_negatives.safetensors";

#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: {message}")]
    Invalid { path: PathBuf, message: String },
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> StoreError + '_ {
    move |source| StoreError::Io {
        path: path.to_path_buf(),
        source,
    }
}

fn invalid(path: &Path, message: impl Into<String>) -> StoreError {
    StoreError::Invalid {
        path: path.to_path_buf(),
        message: message.into(),
    }
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct FileInfo {
    pub bytes: u64,
    pub sha256: String,
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct DescriptionEntry {
    pub text: String,
    pub category: DescrCategory,
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct SplitEntry {
    pub train: Vec<DescrId>,
    pub tests: BTreeMap<String, Vec<DescrId>>,
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    pub format_version: u32,
    pub generator_version: u32,
    pub hash: String,
    pub config: DataConfig,
    pub created_by: String,
    pub episodes_run: usize,
    pub traces: usize,
    pub obs_test_traces: usize,
    pub episode_length: usize,
    pub vocab_size: usize,
    /// D in id order.
    pub descriptions: Vec<DescriptionEntry>,
    pub split: SplitEntry,
    pub files: BTreeMap<String, FileInfo>,
}

/// The cache key of a config: 16 hex digits of SHA-256 over the canonical JSON of the
/// config and the two versions. `max_episodes` is left out: it only decides whether
/// generation fails, never what a successful one produces.
pub fn config_hash(cfg: &DataConfig) -> String {
    let json = serde_json::to_string(&DataConfig {
        max_episodes: 0,
        ..cfg.clone()
    })
    .expect("config serializes");
    let mut h = Sha256::new();
    h.update(format!(
        "groundlab-dataset format {FORMAT_VERSION} generator {GENERATOR_VERSION}\n"
    ));
    h.update(json.as_bytes());
    hex(&h.finalize()[..8])
}

fn hex(b: &[u8]) -> String {
    b.iter().map(|x| format!("{x:02x}")).collect()
}

fn f32_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn u32_bytes(v: &[u32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn write_tensors(
    path: &Path,
    tensors: Vec<(&str, Dtype, Vec<usize>, Vec<u8>)>,
) -> Result<FileInfo, StoreError> {
    let views: Vec<(String, TensorView<'_>)> = tensors
        .iter()
        .map(|(name, dt, shape, data)| {
            let v = TensorView::new(*dt, shape.clone(), data).expect("shape matches data");
            (name.to_string(), v)
        })
        .collect();
    let mut meta = std::collections::HashMap::new();
    meta.insert("format_version".to_string(), FORMAT_VERSION.to_string());
    let bytes = safetensors::serialize(views, Some(meta))
        .map_err(|e| invalid(path, format!("cannot serialize: {e}")))?;
    groundlab_shared::atomic::write_new_synced(path, &bytes).map_err(io(path))?;
    Ok(FileInfo {
        bytes: bytes.len() as u64,
        sha256: hex(&Sha256::digest(&bytes)),
    })
}

fn trace_tensors(t: &Traces) -> Vec<(&'static str, Dtype, Vec<usize>, Vec<u8>)> {
    vec![
        ("body", Dtype::F32, vec![t.n, t.t, 3], f32_bytes(&t.body)),
        (
            "obj_static",
            Dtype::F32,
            vec![t.n, N_OBJECTS, STATIC],
            f32_bytes(&t.obj_static),
        ),
        (
            "obj_dyn",
            Dtype::F32,
            vec![t.n, t.t, N_OBJECTS, DYNAMIC],
            f32_bytes(&t.obj_dyn),
        ),
        (
            "labels",
            Dtype::U8,
            vec![t.n, LABEL_BYTES],
            t.labels.clone(),
        ),
        ("scenario", Dtype::U8, vec![t.n], t.scenario.clone()),
        ("present", Dtype::U8, vec![t.n], t.present.clone()),
        ("episode", Dtype::U32, vec![t.n], u32_bytes(&t.episode)),
        ("kinds", Dtype::U8, vec![t.n, N_OBJECTS], t.kinds.clone()),
        (
            "colours",
            Dtype::U8,
            vec![t.n, N_OBJECTS],
            t.colours.clone(),
        ),
    ]
}

/// Writes a generated dataset into `<cache>/<hash>/` and returns that directory. An existing
/// valid copy is reused as it is.
pub fn save(cache: &Path, cfg: &DataConfig, g: &Generated) -> Result<PathBuf, StoreError> {
    let hash = config_hash(cfg);
    let dir = cache.join(&hash);
    if dir.join(MANIFEST).exists() {
        Dataset::load(&dir)?;
        return Ok(dir);
    }
    std::fs::create_dir_all(cache).map_err(io(cache))?;
    // Unique per call: concurrent writers of one dataset (threads of one process included)
    // each build their own copy, and the first rename wins.
    static SEQ: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
    let seq = SEQ.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    // What writers killed mid-save left (this host's, known dead) goes first: up to a
    // dataset's size each, never read.
    groundlab_shared::leftovers::remove_dead_writers(cache, &[".tmp-", ".stale-"]);
    let tag = groundlab_shared::leftovers::writer_tag();
    let tmp = cache.join(format!(".tmp-{hash}-{seq}-{tag}"));
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(io(&tmp))?;
    }
    std::fs::create_dir(&tmp).map_err(io(&tmp))?;
    let mut files = BTreeMap::new();
    files.insert(
        TRACES_FILE.to_string(),
        write_tensors(&tmp.join(TRACES_FILE), trace_tensors(&g.traces))?,
    );
    files.insert(
        OBS_FILE.to_string(),
        write_tensors(&tmp.join(OBS_FILE), trace_tensors(&g.obs_test))?,
    );
    let mut offsets = vec![0u32];
    let mut ids = Vec::new();
    let mut flat = Vec::new();
    for (d, list) in &g.hard_negatives {
        ids.push(*d as u32);
        flat.extend_from_slice(list);
        offsets.push(flat.len() as u32);
    }
    files.insert(
        HARD_FILE.to_string(),
        write_tensors(
            &tmp.join(HARD_FILE),
            vec![
                ("descriptions", Dtype::U32, vec![ids.len()], u32_bytes(&ids)),
                (
                    "offsets",
                    Dtype::U32,
                    vec![offsets.len()],
                    u32_bytes(&offsets),
                ),
                ("traces", Dtype::U32, vec![flat.len()], u32_bytes(&flat)),
            ],
        )?,
    );
    let d = descriptions();
    let manifest = Manifest {
        format_version: FORMAT_VERSION,
        generator_version: GENERATOR_VERSION,
        hash: hash.clone(),
        config: cfg.clone(),
        created_by: format!("groundlab-worker {}", env!("CARGO_PKG_VERSION")),
        episodes_run: g.episodes_run,
        traces: g.traces.n,
        obs_test_traces: g.obs_test.n,
        episode_length: g.traces.t,
        vocab_size: crate::grammar::Vocab::new(cfg.vocab).size(),
        descriptions: d
            .all()
            .iter()
            .map(|x| DescriptionEntry {
                text: x.text.clone(),
                category: x.category,
            })
            .collect(),
        split: SplitEntry {
            train: g.split.train.clone(),
            tests: g
                .split
                .tests
                .iter()
                .map(|t| (t.name.clone(), t.ids.clone()))
                .collect(),
        },
        files,
    };
    let mpath = tmp.join(MANIFEST);
    let json = serde_json::to_vec_pretty(&manifest).expect("manifest serializes");
    groundlab_shared::atomic::write_new_synced(&mpath, &json).map_err(io(&mpath))?;
    groundlab_shared::atomic::sync_dir(&tmp).map_err(io(&tmp))?;
    let mut moved_stale = false;
    loop {
        match groundlab_shared::atomic::rename_durable(&tmp, &dir) {
            Ok(()) => return Ok(dir),
            // Another process finished the same dataset first: keep theirs.
            Err(_) if dir.join(MANIFEST).exists() => {
                std::fs::remove_dir_all(&tmp).ok();
                Dataset::load(&dir)?;
                return Ok(dir);
            }
            // A directory without a manifest is no dataset (ours are renamed into place
            // whole): a leftover of something else. It is moved aside and removed, once.
            Err(_) if dir.is_dir() && !moved_stale => {
                moved_stale = true;
                let stale = cache.join(format!(".stale-{hash}-{seq}-{tag}"));
                tracing::warn!(
                    "{}: no {MANIFEST}, not a dataset; replacing it",
                    dir.display()
                );
                if std::fs::rename(&dir, &stale).is_ok() {
                    std::fs::remove_dir_all(&stale).ok();
                }
            }
            Err(e) => {
                std::fs::remove_dir_all(&tmp).ok();
                return Err(StoreError::Io {
                    path: dir,
                    source: e,
                });
            }
        }
    }
}

/// A loaded, verified dataset.
pub struct Dataset {
    pub dir: PathBuf,
    pub manifest: Manifest,
    pub traces: Traces,
    pub obs_test: Traces,
    pub split: Split,
    /// Per description, its positive traces (trace order).
    pub positives: Vec<Vec<u32>>,
    pub obs_positives: Vec<Vec<u32>>,
    /// Per test description, its stored hard negatives.
    pub hard_negatives: BTreeMap<DescrId, Vec<u32>>,
}

fn read_checked(dir: &Path, name: &str, m: &Manifest) -> Result<Vec<u8>, StoreError> {
    let path = dir.join(name);
    let info = m
        .files
        .get(name)
        .ok_or_else(|| invalid(&dir.join(MANIFEST), format!("lists no file `{name}`")))?;
    let bytes = std::fs::read(&path).map_err(io(&path))?;
    if bytes.len() as u64 != info.bytes {
        return Err(invalid(
            &path,
            format!(
                "{} bytes, the manifest says {} (truncated or replaced)",
                bytes.len(),
                info.bytes
            ),
        ));
    }
    let sum = hex(&Sha256::digest(&bytes));
    if sum != info.sha256 {
        return Err(invalid(
            &path,
            format!(
                "checksum {sum} does not match the manifest's {} (corrupted)",
                info.sha256
            ),
        ));
    }
    Ok(bytes)
}

fn tensor<'a>(
    st: &'a SafeTensors<'a>,
    path: &Path,
    name: &str,
    dtype: Dtype,
    shape: &[usize],
) -> Result<&'a [u8], StoreError> {
    let t = st
        .tensor(name)
        .map_err(|e| invalid(path, format!("tensor `{name}`: {e}")))?;
    if t.dtype() != dtype || t.shape() != shape {
        return Err(invalid(
            path,
            format!(
                "tensor `{name}` is {:?} {:?}, expected {dtype:?} {shape:?}",
                t.dtype(),
                t.shape()
            ),
        ));
    }
    Ok(t.data())
}

fn f32s(b: &[u8]) -> Vec<f32> {
    b.chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect()
}

fn u32s(b: &[u8]) -> Vec<u32> {
    b.chunks_exact(4)
        .map(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect()
}

fn load_traces(dir: &Path, name: &str, m: &Manifest, n: usize) -> Result<Traces, StoreError> {
    let path = dir.join(name);
    let bytes = read_checked(dir, name, m)?;
    let st = SafeTensors::deserialize(&bytes)
        .map_err(|e| invalid(&path, format!("not a safetensors file: {e}")))?;
    let t = m.episode_length;
    Ok(Traces {
        n,
        t,
        body: f32s(tensor(&st, &path, "body", Dtype::F32, &[n, t, 3])?),
        obj_static: f32s(tensor(
            &st,
            &path,
            "obj_static",
            Dtype::F32,
            &[n, N_OBJECTS, STATIC],
        )?),
        obj_dyn: f32s(tensor(
            &st,
            &path,
            "obj_dyn",
            Dtype::F32,
            &[n, t, N_OBJECTS, DYNAMIC],
        )?),
        labels: tensor(&st, &path, "labels", Dtype::U8, &[n, LABEL_BYTES])?.to_vec(),
        scenario: tensor(&st, &path, "scenario", Dtype::U8, &[n])?.to_vec(),
        present: tensor(&st, &path, "present", Dtype::U8, &[n])?.to_vec(),
        episode: u32s(tensor(&st, &path, "episode", Dtype::U32, &[n])?),
        kinds: tensor(&st, &path, "kinds", Dtype::U8, &[n, N_OBJECTS])?.to_vec(),
        colours: tensor(&st, &path, "colours", Dtype::U8, &[n, N_OBJECTS])?.to_vec(),
    })
}

impl Dataset {
    pub fn load(dir: &Path) -> Result<Dataset, StoreError> {
        let mpath = dir.join(MANIFEST);
        let text = std::fs::read(&mpath).map_err(io(&mpath))?;
        let raw: serde_json::Value = serde_json::from_slice(&text)
            .map_err(|e| invalid(&mpath, format!("not valid JSON: {e}")))?;
        let version = raw.get("format_version").and_then(|v| v.as_u64());
        if version != Some(FORMAT_VERSION as u64) {
            return Err(invalid(
                &mpath,
                format!("format version {version:?}; this groundlab reads version {FORMAT_VERSION} (regenerate the dataset)"),
            ));
        }
        let m: Manifest = serde_json::from_value(raw)
            .map_err(|e| invalid(&mpath, format!("bad manifest: {e}")))?;
        if m.descriptions.len() != N_DESCRIPTIONS
            || m.descriptions
                .iter()
                .zip(descriptions().all())
                .any(|(a, b)| a.text != b.text)
        {
            return Err(invalid(
                &mpath,
                "its description list differs from this groundlab's D",
            ));
        }
        let traces = load_traces(dir, TRACES_FILE, &m, m.traces)?;
        let obs_test = load_traces(dir, OBS_FILE, &m, m.obs_test_traces)?;
        let hpath = dir.join(HARD_FILE);
        let hb = read_checked(dir, HARD_FILE, &m)?;
        let st = SafeTensors::deserialize(&hb)
            .map_err(|e| invalid(&hpath, format!("not a safetensors file: {e}")))?;
        let shape = |name: &str| {
            st.tensor(name)
                .map(|t| t.shape().to_vec())
                .map_err(|e| invalid(&hpath, format!("tensor `{name}`: {e}")))
        };
        let ids = u32s(tensor(
            &st,
            &hpath,
            "descriptions",
            Dtype::U32,
            &shape("descriptions")?,
        )?);
        let offsets = u32s(tensor(
            &st,
            &hpath,
            "offsets",
            Dtype::U32,
            &[ids.len() + 1],
        )?);
        let flat = u32s(tensor(
            &st,
            &hpath,
            "traces",
            Dtype::U32,
            &shape("traces")?,
        )?);
        let mut hard_negatives = BTreeMap::new();
        for (k, &id) in ids.iter().enumerate() {
            let (a, b) = (offsets[k] as usize, offsets[k + 1] as usize);
            if a > b || b > flat.len() || id as usize >= N_DESCRIPTIONS {
                return Err(invalid(&hpath, format!("entry {k} is out of range")));
            }
            hard_negatives.insert(id as DescrId, flat[a..b].to_vec());
        }
        let split = Split {
            train: m.split.train.clone(),
            tests: m
                .split
                .tests
                .iter()
                .map(|(name, ids)| TestSet {
                    name: name.clone(),
                    ids: ids.clone(),
                })
                .collect(),
        };
        let positives = traces.positives();
        let obs_positives = obs_test.positives();
        Ok(Dataset {
            dir: dir.to_path_buf(),
            manifest: m,
            traces,
            obs_test,
            split,
            positives,
            obs_positives,
            hard_negatives,
        })
    }

    /// The evaluation set of docs/spec/EXPERIMENTS.md §6.2 for description `d` over `traces` with its
    /// positive list: the first `min(|pos|, ⌊m·prop/2⌋)` positives and the first
    /// `m − n_pos` negatives, in trace order.
    pub fn eval_set(
        traces: &Traces,
        pos: &[u32],
        d: DescrId,
        m: usize,
        prop: f64,
    ) -> (Vec<u32>, Vec<u32>) {
        let n_pos = Self::n_positives(pos.len(), m, prop);
        let n_neg = m - n_pos;
        let negs = (0..traces.n as u32)
            .filter(|&i| !traces.label(i as usize, d as usize))
            .take(n_neg)
            .collect();
        (pos[..n_pos].to_vec(), negs)
    }

    /// `n_pos = min(available, ⌊m · prop / 2⌋)` (docs/spec/EXPERIMENTS.md §6.2).
    pub fn n_positives(available: usize, m: usize, prop: f64) -> usize {
        available.min((m as f64 * prop / 2.0).floor() as usize)
    }

    /// Bytes of the dataset's files on disk.
    pub fn bytes_on_disk(&self) -> u64 {
        self.manifest.files.values().map(|f| f.bytes).sum::<u64>()
            + std::fs::metadata(self.dir.join(MANIFEST))
                .map(|m| m.len())
                .unwrap_or(0)
    }
}
