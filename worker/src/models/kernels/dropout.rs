//! Dropout masks from a counter-based hash of (seed, element index): backward regenerates
//! them instead of storing them, and any chunking of a tensor gives the same mask.
#![allow(unsafe_code)]

use super::*;

/// The keep-or-drop decision of element `i` under dropout seed `seed`: murmur3's 32-bit
/// finaliser of the index mixed with the seed (two 32-bit multiplies, which vectorise, where
/// a 64-bit mix costs six times as much per element in the attention's score loops).
#[inline(always)]
pub fn keep(seed: u64, i: u64, threshold: u32) -> bool {
    hash(i as u32, salt(seed, i >> 32), (seed >> 32) as u32) <= threshold
}

/// The part of the hash fixed by the seed and the index's high word.
#[inline(always)]
fn salt(seed: u64, hi: u64) -> u32 {
    (seed as u32) ^ (hi as u32).wrapping_mul(0x27D4_EB2D)
}

/// The hash of an index's low word `lo` (see [`keep`]): 32-bit lanes only.
#[inline(always)]
fn hash(lo: u32, salt: u32, add: u32) -> u32 {
    let mut z = (lo.wrapping_mul(0x9E37_79B9) ^ salt).wrapping_add(add);
    z = (z ^ (z >> 16)).wrapping_mul(0x85EB_CA6B);
    z = (z ^ (z >> 13)).wrapping_mul(0xC2B2_AE35);
    z ^ (z >> 16)
}

/// A dropout draw: the seed and the drop probability.
#[derive(Clone, Copy, Debug)]
pub struct Mask {
    pub seed: u64,
    pub p: f64,
}

impl Mask {
    #[inline(always)]
    pub(super) fn threshold(&self) -> u32 {
        (((1.0 - self.p) * 4294967296.0) as u64)
            .saturating_sub(1)
            .min(u32::MAX as u64) as u32
    }
    #[inline(always)]
    pub(super) fn scale(&self) -> f32 {
        (1.0 / (1.0 - self.p)) as f32
    }
    /// The scaled mask value of element `i` (0 or 1/(1−p)).
    #[inline(always)]
    pub(super) fn at(&self, i: u64, thr: u32, scale: f32) -> f32 {
        if keep(self.seed, i, thr) {
            scale
        } else {
            0.0
        }
    }
    /// The scaled mask over elements `0..n`: what the composite path multiplies by, made on
    /// the host whatever the device.
    pub fn values(&self, n: usize) -> Vec<f32> {
        let (thr, s) = (self.threshold(), self.scale());
        (0..n as u64).map(|i| self.at(i, thr, s)).collect()
    }
    /// Calls `f(range, run)` over `0..n` for the elements with mask indices `base..base + n`,
    /// in runs whose indices share their high 32 bits (one run unless the indices cross a
    /// multiple of 2³²). Within a run the hash needs only 32-bit lanes: the loops over a
    /// run vectorise eight wide, where 64-bit indices made them four wide with shuffles.
    #[inline(always)]
    pub(super) fn runs(&self, base: u64, n: usize, mut f: impl FnMut(Range<usize>, MaskRun)) {
        let (thr, scale) = (self.threshold(), self.scale());
        let mut k = 0;
        while k < n {
            let i = base + k as u64;
            let len = ((1u64 << 32) - (i & 0xFFFF_FFFF)).min((n - k) as u64) as usize;
            let run = MaskRun {
                lo: i as u32,
                salt: salt(self.seed, i >> 32),
                add: (self.seed >> 32) as u32,
                thr,
                scale,
            };
            f(k..k + len, run);
            k += len;
        }
    }
}

/// Consecutive mask indices with the same high word (see `Mask::runs`).
#[derive(Clone, Copy)]
pub(super) struct MaskRun {
    lo: u32,
    salt: u32,
    add: u32,
    thr: u32,
    scale: f32,
}

impl MaskRun {
    /// The scaled mask value of the run's element `k` (as `Mask::at` of its index; the low
    /// word cannot wrap inside a run).
    #[inline(always)]
    pub(super) fn at(&self, k: usize) -> f32 {
        if hash(self.lo + k as u32, self.salt, self.add) <= self.thr {
            self.scale
        } else {
            0.0
        }
    }
}

struct Dropout(Mask);

impl CustomOp1 for Dropout {
    fn name(&self) -> &'static str {
        "groundlab-dropout"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = cpu_f32(s, l, self.name())?;
        Ok((CpuStorage::F32(masked(x, self.0)), l.shape().clone()))
    }

    fn bwd(&self, _arg: &Tensor, _res: &Tensor, g: &Tensor) -> Result<Option<Tensor>> {
        let d = with_data(g, |g| masked(g, self.0))?;
        Ok(Some(tensor(d, g)?))
    }
}

/// `x ⊙ mask`, in place (element indices from 0, whatever the chunking).
pub(super) fn mask_in_place(x: &mut [f32], m: Mask) {
    const CHUNK: usize = 16384;
    x.par_chunks_mut(CHUNK)
        .enumerate()
        .for_each(|(c, x)| mask_from(x, m, (c * CHUNK) as u64));
}

/// `x ⊙ mask` in place on one thread, for a slice whose element k has mask index `base + k`.
pub(super) fn mask_from(x: &mut [f32], m: Mask, base: u64) {
    simd(
        #[inline(always)]
        || {
            m.runs(
                base,
                x.len(),
                #[inline(always)]
                |r, run| {
                    for (k, v) in x[r].iter_mut().enumerate() {
                        *v *= run.at(k);
                    }
                },
            )
        },
    )
}

/// `a ← x + a ⊙ mask` on one thread (`a + x` without a mask), where element k of the slice
/// has mask index `base + k`: a residual connection after dropout, in one pass.
pub(super) fn add_masked(a: &mut [f32], x: &[f32], m: Option<Mask>, base: u64) {
    match m {
        Some(m) => simd(
            #[inline(always)]
            || {
                m.runs(
                    base,
                    a.len(),
                    #[inline(always)]
                    |r, run| {
                        let x = &x[r.clone()];
                        for (k, (a, &x)) in a[r].iter_mut().zip(x).enumerate() {
                            *a = x + *a * run.at(k);
                        }
                    },
                )
            },
        ),
        None => simd(
            #[inline(always)]
            || a.iter_mut().zip(x).for_each(|(a, &x)| *a += x),
        ),
    }
}

/// `x ⊙ mask` as a new buffer.
pub(super) fn masked(x: &[f32], m: Mask) -> Vec<f32> {
    const CHUNK: usize = 16384;
    // SAFETY: `write_masked` writes every element of the chunk.
    let (out, _) = unsafe {
        par_written(x.len(), CHUNK, |d, o| {
            write_masked(d, &x[o..o + d.len()], m, o as u64)
        })
    };
    out
}

/// `dst = src ⊙ mask` on one thread, where element k has mask index `base + k`; writes
/// every element of `dst` (as long as `src`).
pub(super) fn write_masked(
    dst: &mut [std::mem::MaybeUninit<f32>],
    src: &[f32],
    m: Mask,
    base: u64,
) {
    assert_eq!(dst.len(), src.len(), "write_masked lengths");
    simd(
        #[inline(always)]
        || {
            m.runs(
                base,
                dst.len(),
                #[inline(always)]
                |r, run| {
                    let src = &src[r.clone()];
                    for (k, (d, &x)) in dst[r].iter_mut().zip(src).enumerate() {
                        d.write(x * run.at(k));
                    }
                },
            )
        },
    )
}

/// Inverted dropout with the hashed mask of `m`.
pub fn dropout(x: &Tensor, m: Mask) -> Result<Tensor> {
    x.contiguous()?.apply_op1(Dropout(m))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The 32-bit runs give every element the mask value of its 64-bit index, on both sides of
    /// a multiple of 2³² and from any start.
    #[test]
    fn mask_runs_match_the_mask_of_each_index() {
        let m = Mask {
            seed: 0x1234_5678_9ABC_DEF0,
            p: 0.3,
        };
        let (thr, scale) = (m.threshold(), m.scale());
        for base in [0u64, 17, (1 << 32) - 40, (3 << 32) - 1, 5 << 32] {
            let n = 100;
            let mut got = vec![f32::NAN; n];
            let mut runs = 0;
            m.runs(base, n, |r, run| {
                runs += 1;
                for (k, g) in got[r].iter_mut().enumerate() {
                    *g = run.at(k);
                }
            });
            let want: Vec<f32> = (0..n as u64).map(|k| m.at(base + k, thr, scale)).collect();
            assert_eq!(got, want, "base {base}");
            let crosses = (base >> 32) != ((base + n as u64 - 1) >> 32);
            assert_eq!(runs, 1 + usize::from(crosses), "base {base}");
        }
    }
}
