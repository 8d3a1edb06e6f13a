//! Adam's update, in place.

use super::*;

/// `m ← β m + (1 − β) g` (or `g²` for the second moment), in place.
struct Moment {
    beta: f32,
    square: bool,
}

impl candle_core::InplaceOp2 for Moment {
    fn name(&self) -> &'static str {
        "groundlab-adam-moment"
    }

    fn cpu_fwd(
        &self,
        s1: &mut CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<()> {
        let m = cpu_f32_mut(s1, l1, self.name())?;
        let g = cpu_f32(s2, l2, self.name())?;
        if m.len() != g.len() {
            candle_core::bail!(
                "{}: {} moments for {} gradients",
                self.name(),
                m.len(),
                g.len()
            );
        }
        let (b, c) = (self.beta, 1.0 - self.beta);
        m.par_chunks_mut(16384)
            .zip(g.par_chunks(16384))
            .for_each(|(m, g)| {
                simd(
                    #[inline(always)]
                    || {
                        for (m, &g) in m.iter_mut().zip(g) {
                            let g = if self.square { g * g } else { g };
                            *m = *m * b + g * c;
                        }
                    },
                )
            });
        Ok(())
    }
}

/// `p ← p − (lr / bc1) · m / (√v / √bc2 + eps)`, in place (PyTorch's Adam update).
struct AdamStep {
    step_size: f32,
    sqrt_bc2: f32,
    eps: f32,
}

impl candle_core::InplaceOp3 for AdamStep {
    fn name(&self) -> &'static str {
        "groundlab-adam-step"
    }

    fn cpu_fwd(
        &self,
        s1: &mut CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<()> {
        let p = cpu_f32_mut(s1, l1, self.name())?;
        let (m, v) = (cpu_f32(s2, l2, self.name())?, cpu_f32(s3, l3, self.name())?);
        if p.len() != m.len() || p.len() != v.len() {
            candle_core::bail!("{}: parameter and moments differ in size", self.name());
        }
        p.par_chunks_mut(16384)
            .zip(m.par_chunks(16384).zip(v.par_chunks(16384)))
            .for_each(|(p, (m, v))| {
                simd(
                    #[inline(always)]
                    || {
                        for ((p, &m), &v) in p.iter_mut().zip(m).zip(v) {
                            *p -= self.step_size * (m / (v.sqrt() / self.sqrt_bc2 + self.eps));
                        }
                    },
                )
            });
        Ok(())
    }
}

/// One Adam update of `param` from `grad`, updating the moments `m` and `v` in place; all
/// four must be contiguous f32 CPU tensors of one shape, `m` and `v` not sharing storage.
pub fn adam_update(
    param: &Tensor,
    grad: &Tensor,
    m: &Tensor,
    v: &Tensor,
    (b1, b2, eps): (f64, f64, f64),
    step_size: f64,
    bias_correction2: f64,
) -> Result<()> {
    let g = grad.contiguous()?;
    m.inplace_op2(
        &g,
        &Moment {
            beta: b1 as f32,
            square: false,
        },
    )?;
    v.inplace_op2(
        &g,
        &Moment {
            beta: b2 as f32,
            square: true,
        },
    )?;
    param.inplace_op3(
        m,
        v,
        &AdamStep {
            step_size: step_size as f32,
            sqrt_bc2: bias_correction2.sqrt() as f32,
            eps: eps as f32,
        },
    )
}
