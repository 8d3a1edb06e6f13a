//! Parameters: a `VarBuilder` backend that creates every parameter from our seeded
//! generator (candle's CPU generator cannot be seeded), and strict loading and saving of
//! weights under their PyTorch `state_dict` names.
//!
//! A parameter's values depend only on the seed and its name, never on creation order. The
//! layers of one Transformer stack start identical, as `nn.TransformerEncoder`'s deep copies
//! do: `….layers.K.…` draws from the stream of `….layers.0.…`.

use crate::rng::{mix_seed, Seeded, Source};
use candle_core::{DType, Device, Result, Shape, Tensor, Var};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::{Init, VarBuilder, VarMap};
use std::collections::HashMap;

pub struct SeededBackend {
    varmap: VarMap,
    seed: u64,
}

/// The stream of a parameter name: FNV-1a of the name with layer indices set to 0.
fn name_stream(name: &str) -> u64 {
    let mut canon = String::with_capacity(name.len());
    let mut prev = "";
    for p in name.split('.') {
        if !canon.is_empty() {
            canon.push('.');
        }
        canon.push_str(
            if prev == "layers" && p.chars().all(|c| c.is_ascii_digit()) {
                "0"
            } else {
                p
            },
        );
        prev = p;
    }
    canon.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
        (h ^ b as u64).wrapping_mul(0x100_0000_01b3)
    })
}

fn init_values(seed: u64, name: &str, n: usize, h: &Init) -> Result<Vec<f32>> {
    Ok(match *h {
        Init::Const(c) => vec![c as f32; n],
        Init::Uniform { lo, up } => {
            let mut rng = Seeded::new(mix_seed(seed, name_stream(name)), 0);
            (0..n).map(|_| rng.range(lo, up) as f32).collect()
        }
        ref other => candle_core::bail!("parameter {name}: unsupported init {other:?}"),
    })
}

impl SimpleBackend for SeededBackend {
    fn get(&self, s: Shape, name: &str, h: Init, dtype: DType, dev: &Device) -> Result<Tensor> {
        let mut data = self.varmap.data().lock().expect("var map lock");
        if let Some(v) = data.get(name) {
            if v.shape() != &s {
                candle_core::bail!(
                    "parameter {name}: shape {:?} requested, {:?} exists",
                    s,
                    v.shape()
                );
            }
            return Ok(v.as_tensor().clone());
        }
        let vals = init_values(self.seed, name, s.elem_count(), &h)?;
        let t = Tensor::from_vec(vals, s, dev)?.to_dtype(dtype)?;
        let var = Var::from_tensor(&t)?;
        data.insert(name.to_string(), var.clone());
        Ok(var.as_tensor().clone())
    }

    fn get_unchecked(&self, name: &str, _dtype: DType, _dev: &Device) -> Result<Tensor> {
        let data = self.varmap.data().lock().expect("var map lock");
        match data.get(name) {
            Some(v) => Ok(v.as_tensor().clone()),
            None => candle_core::bail!("parameter {name} does not exist"),
        }
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.varmap
            .data()
            .lock()
            .expect("var map lock")
            .contains_key(name)
    }
}

/// A `VarBuilder` whose parameters are seeded, and the `VarMap` that will hold them.
pub fn seeded_builder(seed: u64, dtype: DType, device: &Device) -> (VarBuilder<'static>, VarMap) {
    let varmap = VarMap::new();
    let backend: Box<dyn SimpleBackend> = Box::new(SeededBackend {
        varmap: varmap.clone(),
        seed,
    });
    (
        VarBuilder::from_backend(backend, dtype, device.clone()),
        varmap,
    )
}

#[derive(Debug, thiserror::Error)]
pub enum WeightsError {
    #[error("weights lack `{0}` (is the architecture or its config right?)")]
    Missing(String),
    #[error("`{key}` has shape {found:?} in the weights, the model needs {expected:?} (hidden/layers/heads/vocab mismatch?)")]
    Shape {
        key: String,
        found: Vec<usize>,
        expected: Vec<usize>,
    },
    #[error("unexpected weight `{0}`: the model has no such parameter (another architecture?)")]
    Unexpected(String),
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
}

/// Keys that may accompany weights without being parameters: fixture inputs, outputs and
/// gradients, and PyTorch's positional-encoding buffer.
fn ignored(key: &str) -> bool {
    key.starts_with("input.")
        || key.starts_with("output.")
        || key.starts_with("grad.")
        || key == "pe.pe"
}

/// Overwrites every parameter with the tensor of the same name; every parameter must be
/// present with its shape, and every weight must be used.
pub fn load_into(
    varmap: &VarMap,
    tensors: &HashMap<String, Tensor>,
) -> std::result::Result<(), WeightsError> {
    let data = varmap.data().lock().expect("var map lock");
    for (name, var) in data.iter() {
        let t = tensors
            .get(name)
            .ok_or_else(|| WeightsError::Missing(name.clone()))?;
        if t.dims() != var.dims() {
            return Err(WeightsError::Shape {
                key: name.clone(),
                found: t.dims().to_vec(),
                expected: var.dims().to_vec(),
            });
        }
        var.set(&t.to_dtype(var.dtype())?.to_device(var.device())?)?;
    }
    let mut extra: Vec<&String> = tensors
        .keys()
        .filter(|k| !ignored(k) && !data.contains_key(*k))
        .collect();
    extra.sort();
    if let Some(k) = extra.first() {
        return Err(WeightsError::Unexpected((*k).clone()));
    }
    Ok(())
}

/// Parameters by name, sorted.
pub fn named(varmap: &VarMap) -> Vec<(String, Var)> {
    let data = varmap.data().lock().expect("var map lock");
    let mut v: Vec<(String, Var)> = data.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layer_copies_share_a_stream() {
        assert_eq!(
            name_stream("t.tfm.layers.3.linear1.weight"),
            name_stream("t.tfm.layers.0.linear1.weight")
        );
        assert_ne!(
            name_stream("t.tfm.layers.0.linear1.weight"),
            name_stream("t.tfm.layers.0.linear2.weight")
        );
        assert_ne!(
            name_stream("fc_out.fc_layers.1.weight"),
            name_stream("fc_out.fc_layers.0.weight")
        );
    }
}
