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
        // Two separate allocations: the CPU update writes the moments in place.
        let zeros = || {
            params
                .iter()
                .map(|(_, v)| v.zeros_like())
                .collect::<Result<Vec<_>>>()
        };
        let (m, v) = (zeros()?, zeros()?);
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
            crate::models::ops::adam_update(
                var,
                g,
                &mut self.m[k],
                &mut self.v[k],
                (self.b1, self.b2, self.eps),
                self.lr / bc1,
                bc2,
            )?;
        }
        Ok(())
    }

    /// The moments as `m.<name>` / `v.<name>`.
    pub fn state_tensors(&self) -> Result<HashMap<String, Tensor>> {
        let mut out = HashMap::new();
        for (k, (name, _)) in self.params.iter().enumerate() {
            // Copies: the moments are updated in place by the next step.
            for (prefix, t) in [("m", &self.m[k]), ("v", &self.v[k])] {
                out.insert(format!("{prefix}.{name}"), t.copy()?);
            }
        }
        Ok(out)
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
                // A private copy: the update writes it in place.
                *slot = x
                    .to_device(var.device())
                    .and_then(|x| x.copy())
                    .map_err(|e| e.to_string())?;
            }
        }
        self.step = step;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    /// The in-place CPU update follows PyTorch's Adam formula, step after step (checked in
    /// f64 arithmetic), and leaves the saved state untouched by later steps.
    #[test]
    fn the_update_is_pytorchs_adam() {
        let dev = Device::Cpu;
        let p0: Vec<f32> = (0..1000).map(|i| ((i as f32) * 0.37).sin()).collect();
        let var = Var::from_tensor(&Tensor::from_vec(p0.clone(), 1000, &dev).unwrap()).unwrap();
        let mut opt = Adam::new(vec![("w".into(), var.clone())], 1e-2).unwrap();
        let (mut p, mut m, mut v) = (
            p0.iter().map(|&x| x as f64).collect::<Vec<_>>(),
            vec![0f64; 1000],
            vec![0f64; 1000],
        );
        let mut saved = None;
        for t in 1..=4 {
            // loss = Σ w³/3 → g = w².
            let loss = (var.as_tensor().powf(3.0).unwrap() / 3.0)
                .unwrap()
                .sum_all()
                .unwrap();
            let g: Vec<f32> = var.as_tensor().sqr().unwrap().to_vec1().unwrap();
            opt.step(&crate::models::backward(&loss).unwrap()).unwrap();
            let (bc1, bc2) = (1.0 - 0.9f64.powi(t), 1.0 - 0.999f64.powi(t));
            for i in 0..1000 {
                let g = g[i] as f64;
                m[i] = 0.9 * m[i] + 0.1 * g;
                v[i] = 0.999 * v[i] + 0.001 * g * g;
                p[i] -= 1e-2 / bc1 * m[i] / (v[i].sqrt() / bc2.sqrt() + 1e-8);
            }
            if t == 2 {
                saved = Some(opt.state_tensors().unwrap());
            }
        }
        let got: Vec<f32> = var.as_tensor().to_vec1().unwrap();
        let worst = got
            .iter()
            .zip(&p)
            .map(|(a, b)| (*a as f64 - b).abs())
            .fold(0.0, f64::max);
        assert!(worst < 1e-5, "parameters off by {worst}");
        let m_saved: Vec<f32> = saved.unwrap()["m.w"].to_vec1().unwrap();
        let m_now: Vec<f32> = opt.state_tensors().unwrap()["m.w"].to_vec1().unwrap();
        assert_ne!(
            m_saved, m_now,
            "a saved state must be a copy, not the live moments"
        );
    }
}
