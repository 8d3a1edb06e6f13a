//! The eight truth-function models (docs/spec/MODELS.md), weight-compatible with the authors' PyTorch
//! classes: parameters carry the PyTorch `state_dict` names, so a safetensors file written by
//! PyTorch loads as is and ours loads in PyTorch.

pub mod kernels;
pub mod lstm;
pub mod nn;
pub mod ops;
pub mod params;
pub mod parity;
pub mod transformer;

use candle_core::{Device, Result, Tensor};
use candle_nn::VarMap;
use groundlab_shared::spec::ModelConfig;
/// The gradients of a loss: every call that trains goes through it, not `Tensor::backward`,
/// because the fused kernels hand their parameters' gradients to it directly (see
/// `kernels/grads.rs`).
pub use kernels::backward;
pub use ops::Mode;
pub use params::WeightsError;
use std::collections::HashMap;
use std::path::Path;

pub enum Net {
    Transformer(Box<transformer::Transformer>),
    Lstm(lstm::LstmModel),
}

/// A model and its parameters.
impl Net {
    /// The network `cfg` names, its parameters from `vb`.
    fn new(cfg: &ModelConfig, vb: candle_nn::VarBuilder) -> Result<Net> {
        Ok(if cfg.arch.is_lstm() {
            Net::Lstm(lstm::LstmModel::new(cfg, vb)?)
        } else {
            Net::Transformer(Box::new(transformer::Transformer::new(cfg, vb)?))
        })
    }
}

pub struct Model {
    pub cfg: ModelConfig,
    pub net: Net,
    pub varmap: VarMap,
}

impl Model {
    /// Builds a model with parameters initialised as PyTorch does, from our seeded generator.
    pub fn new(cfg: &ModelConfig, seed: u64, device: &Device) -> Result<Model> {
        cfg.validate()
            .map_err(|e| candle_core::Error::Msg(e.to_string()))?;
        let (vb, varmap) = params::seeded_builder(seed, nn::DTYPE, device);
        let net = Net::new(cfg, vb)?;
        Ok(Model {
            cfg: cfg.clone(),
            net,
            varmap,
        })
    }

    /// `objs [B,T,3,39]`, `body [B,T,1,3]`, `descr [B,8,V]` → `prob [B,1]`.
    pub fn forward(
        &self,
        objs: &Tensor,
        body: &Tensor,
        descr: &Tensor,
        mode: &mut Mode,
    ) -> Result<Tensor> {
        match &self.net {
            Net::Transformer(t) => t.forward(objs, body, descr, mode),
            Net::Lstm(l) => l.forward(objs, body, descr),
        }
    }

    /// A twin for inference only, candle's `no_grad`: the same weights as plain tensors
    /// sharing their storage (an in-place update of the model is seen by the twin). With no
    /// variable among its inputs, candle records no graph: each intermediate is freed as
    /// soon as the forward is done with it, and the fused ops keep nothing for a backward.
    /// Its `varmap` is empty.
    pub fn inference(&self) -> Result<Model> {
        let tensors: HashMap<String, Tensor> = params::named(&self.varmap)
            .into_iter()
            .map(|(k, v)| (k, v.as_tensor().detach()))
            .collect();
        let device = tensors
            .values()
            .next()
            .map_or(Device::Cpu, |t| t.device().clone());
        let vb = candle_nn::VarBuilder::from_tensors(tensors, nn::DTYPE, &device);
        Ok(Model {
            cfg: self.cfg.clone(),
            net: Net::new(&self.cfg, vb)?,
            varmap: VarMap::new(),
        })
    }

    pub fn parameter_count(&self) -> usize {
        self.varmap.all_vars().iter().map(|v| v.elem_count()).sum()
    }

    /// Loads weights by their PyTorch names (strict: every parameter, every weight).
    pub fn load_tensors(
        &self,
        tensors: &HashMap<String, Tensor>,
    ) -> std::result::Result<(), WeightsError> {
        params::load_into(&self.varmap, tensors)
    }

    pub fn load_file(&self, path: &Path) -> anyhow::Result<()> {
        let tensors = candle_core::safetensors::load(path, &Device::Cpu)
            .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
        self.load_tensors(&tensors)
            .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))
    }

    /// Weights by name, with the `pe.pe` buffer for Transformers, as PyTorch's state_dict.
    pub fn state_dict(&self) -> Result<HashMap<String, Tensor>> {
        let mut m: HashMap<String, Tensor> = params::named(&self.varmap)
            .into_iter()
            .map(|(k, v)| (k, v.as_tensor().clone()))
            .collect();
        if let Net::Transformer(t) = &self.net {
            m.insert("pe.pe".into(), t.pe_buffer()?);
        }
        Ok(m)
    }
}

/// The loss of docs/spec/EXPERIMENTS.md §4: mean of −[y log(p + 1e-7) + (1 − y) log(1 − p + 1e-7)].
pub fn bce_loss(prob: &Tensor, labels: &Tensor) -> Result<Tensor> {
    let p = prob.flatten_all()?;
    let y = labels.flatten_all()?.to_dtype(p.dtype())?;
    let pos = (y.clone() * (p.clone() + 1e-7)?.log()?)?;
    let neg = ((1.0 - y)? * ((1.0 - p)? + 1e-7)?.log()?)?;
    (pos + neg)?.mean_all()?.neg()
}

/// What computes on `dev`, as a result records it: `cpu <isa>` (the instruction set the
/// fused kernels dispatch to, [`kernels::isa`]), `cpu composite` (`GROUNDLAB_KERNELS=
/// composite`: candle's primitives) or the CUDA device.
pub fn compute_of(dev: &Device) -> String {
    match (dev, ops::backend()) {
        (Device::Cpu, ops::Backend::Fused) => format!("cpu {}", kernels::isa()),
        // candle's own CPU kernels, whatever our ISA dispatch would pick.
        (Device::Cpu, ops::Backend::Composite) => "cpu composite".to_string(),
        // The GPU's model: CUDA runs are bit-identical only on one kind of GPU.
        #[cfg(feature = "cuda")]
        (Device::Cuda(d), _) => match d.cuda_stream().context().name() {
            Ok(name) => format!("cuda {name}"),
            Err(_) => "cuda".to_string(),
        },
        (other, _) => format!("{:?}", other.location()),
    }
}

/// `cpu`, `cuda` (the first GPU this process sees: a GPU worker's own, see docs/gpu.md) or
/// `cuda:N`; CUDA needs the `cuda` feature.
pub fn device(spec: &str) -> anyhow::Result<Device> {
    if spec == "cpu" {
        return Ok(Device::Cpu);
    }
    if let Some(n) = spec
        .strip_prefix("cuda:")
        .or((spec == "cuda").then_some("0"))
    {
        let n: usize = n
            .parse()
            .map_err(|_| anyhow::anyhow!("bad device `{spec}`: expected cuda:N"))?;
        if !cfg!(feature = "cuda") {
            // A GPU worker of `sweep --gpus` was given its GPU: say which, for the record.
            let visible = std::env::var("CUDA_VISIBLE_DEVICES")
                .map(|v| format!("; CUDA_VISIBLE_DEVICES={v}"))
                .unwrap_or_default();
            anyhow::bail!(
                "device `{spec}` needs a build with `--features cuda` (this one is CPU-only{visible})"
            );
        }
        return Ok(Device::new_cuda(n)?);
    }
    anyhow::bail!("bad device `{spec}`: expected cpu or cuda:N")
}
