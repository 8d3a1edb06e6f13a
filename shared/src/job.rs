//! Job identity: a job is its fully resolved run spec plus the seed slot it fills, under one
//! version of the code. The id is a hash of exactly that, so running a grid again finds the
//! same ids (a resume), changing it adds only new ids, and a new groundlab version never
//! mixes its numbers with an older one's. The run's seed is derived from the id and
//! recorded with it: nothing random is left unrecorded (unlike the reference's
//! `random.randint` seeds, docs/spec/EXPERIMENTS.md §7.1).

use crate::run::RunSpec;
use serde::Serialize;
use sha2::{Digest, Sha256};
use std::path::PathBuf;

/// The version of the code that produces results; part of every job id.
pub const CODE_VERSION: &str = env!("CARGO_PKG_VERSION");

/// A job's id and the seed derived from it.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct JobIdentity {
    /// 20 hex digits (80 bits of SHA-256).
    pub id: String,
    /// Fits SQLite's signed 64-bit integers.
    pub seed: u64,
}

#[derive(Serialize)]
struct Identity<'a> {
    code_version: &'a str,
    protocol: u32,
    seed_slot: u32,
    spec: &'a RunSpec,
}

/// The identity of `spec` in seed slot `slot`. The spec's `seed`, `out_dir` and `data_cache`
/// are not part of it: the seed comes from the id, and where files go changes no number.
pub fn identify(spec: &RunSpec, slot: u32) -> JobIdentity {
    let mut canon = spec.clone();
    canon.seed = 0;
    canon.out_dir = PathBuf::new();
    canon.data_cache = PathBuf::new();
    // Which GPU runs a CUDA job is placement (`--gpus`, Slurm's), not content: `cuda:1` and
    // `cuda` are one job. The device kind stays in: CPU and CUDA runs differ in their bits.
    if canon.wants_cuda() {
        canon.device = "cuda".into();
    }
    let bytes = serde_json::to_vec(&Identity {
        code_version: CODE_VERSION,
        protocol: crate::PROTOCOL_VERSION,
        seed_slot: slot,
        spec: &canon,
    })
    .expect("a run spec always serializes");
    let h = Sha256::digest(&bytes);
    let id: String = h[..10].iter().map(|b| format!("{b:02x}")).collect();
    let seed = u64::from_le_bytes(h[24..32].try_into().expect("8 bytes")) >> 1;
    JobIdentity { id, seed }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::spec::{Arch, ModelConfig};

    fn spec() -> RunSpec {
        toml_like(ModelConfig::new(Arch::TransformerUt, 32, 1, 2))
    }
    fn toml_like(model: ModelConfig) -> RunSpec {
        serde_json::from_value(serde_json::json!({ "model": model })).unwrap()
    }

    #[test]
    fn identity_ignores_placement_and_seed_but_not_content() {
        let a = spec();
        let mut b = a.clone();
        b.out_dir = "elsewhere".into();
        b.data_cache = "cache2".into();
        b.seed = 99;
        assert_eq!(identify(&a, 0), identify(&b, 0));
        assert_ne!(identify(&a, 0), identify(&a, 1));
        let mut c = a.clone();
        c.lr = 2e-4;
        assert_ne!(identify(&a, 0).id, identify(&c, 0).id);
        let (mut g0, mut g1) = (a.clone(), a.clone());
        g0.device = "cuda".into();
        g1.device = "cuda:1".into();
        assert_eq!(identify(&g0, 0), identify(&g1, 0), "the GPU is placement");
        assert_ne!(
            identify(&a, 0).id,
            identify(&g0, 0).id,
            "CPU and CUDA runs differ"
        );
        assert_eq!(identify(&a, 0).id.len(), 20);
        assert!(identify(&a, 0).seed < (1 << 63));
    }
}
