//! Adam with PyTorch's defaults and update rule (β1 0.9, β2 0.999, eps 1e-8, no weight
//! decay, no AMSGrad, constant learning rate), with state that checkpoints can save.

use candle_core::backprop::GradStore;
use candle_core::{Result, Tensor, Var};
use std::collections::HashMap;

pub struct Adam {
    params: Vec<(String, Var)>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    pub step: usize,
    pub lr: f64,
    b1: f64,
    b2: f64,
    eps: f64,
}

impl Adam {
    pub fn new(params: Vec<(String, Var)>, lr: f64) -> Result<Adam> {
        let m = params
            .iter()
            .map(|(_, v)| v.zeros_like())
            .collect::<Result<Vec<_>>>()?;
        let v = m.clone();
        Ok(Adam {
            params,
            m,
            v,
            step: 0,
            lr,
            b1: 0.9,
            b2: 0.999,
            eps: 1e-8,
        })
    }

    /// One update from `grads`; parameters without a gradient are left alone, as in PyTorch.
    pub fn step(&mut self, grads: &GradStore) -> Result<()> {
        self.step += 1;
        let t = self.step as i32;
        let bc1 = 1.0 - self.b1.powi(t);
        let bc2 = 1.0 - self.b2.powi(t);
        for (k, (_, var)) in self.params.iter().enumerate() {
            let Some(g) = grads.get(var.as_tensor()) else {
                continue;
            };
            let m = ((&self.m[k] * self.b1)? + (g * (1.0 - self.b1))?)?;
            let v = ((&self.v[k] * self.b2)? + (g.sqr()? * (1.0 - self.b2))?)?;
            let denom = ((v.sqrt()? / bc2.sqrt())? + self.eps)?;
            let update = ((&m / denom)? * (self.lr / bc1))?;
            var.set(&(var.as_tensor() - update)?)?;
            self.m[k] = m;
            self.v[k] = v;
        }
        Ok(())
    }

    /// The moments as `m.<name>` / `v.<name>`.
    pub fn state_tensors(&self) -> HashMap<String, Tensor> {
        let mut out = HashMap::new();
        for (k, (name, _)) in self.params.iter().enumerate() {
            out.insert(format!("m.{name}"), self.m[k].clone());
            out.insert(format!("v.{name}"), self.v[k].clone());
        }
        out
    }

    pub fn load_state(
        &mut self,
        t: &HashMap<String, Tensor>,
        step: usize,
    ) -> std::result::Result<(), String> {
        for (k, (name, var)) in self.params.iter().enumerate() {
            for (prefix, slot) in [("m", &mut self.m[k]), ("v", &mut self.v[k])] {
                let key = format!("{prefix}.{name}");
                let x = t
                    .get(&key)
                    .ok_or_else(|| format!("optimizer state lacks `{key}`"))?;
                if x.dims() != var.dims() {
                    return Err(format!(
                        "optimizer state `{key}` has shape {:?}, expected {:?}",
                        x.dims(),
                        var.dims()
                    ));
                }
                *slot = x.to_device(var.device()).map_err(|e| e.to_string())?;
            }
        }
        self.step = step;
        Ok(())
    }
}
