//! The positional encoding added to a Transformer's input tokens and the dropout after it,
//! in one pass: `(x + pe[position of the row]) ⊙ mask`.
//!
//! As candle ops this was a broadcast add on the calling thread and a dropout after it, and
//! backward zeroed and added four token-sized buffers, one of them the gradient of the
//! constant table, broadcast to every token, that nothing reads. Here the add runs in the
//! dropout's parallel pass and the table gets no gradient. The numbers are those of the two
//! ops: the same f32 add, then the same multiply by the same mask value.
#![allow(unsafe_code)]

use super::*;

static FUSED_POSITIONS: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(true);

/// Turns this op off (the add and the dropout run as before, as two ops) and on again, for
/// the benchmark to compare both in one process. Both give the same numbers, bit for bit.
pub fn set_fused_positions(on: bool) {
    FUSED_POSITIONS.store(on, std::sync::atomic::Ordering::Relaxed);
}

/// Whether [`add_positions`] runs (see [`set_fused_positions`]).
pub fn fused_positions() -> bool {
    FUSED_POSITIONS.load(std::sync::atomic::Ordering::Relaxed)
}

struct AddPositions {
    /// The table's rows, `[period, h]`.
    pe: Vec<f32>,
    /// Rows of x in a row of the table's axis: row r of x has position `(r / inner) % period`.
    inner: usize,
    period: usize,
    mask: Option<Mask>,
}

impl AddPositions {
    /// `dst = (x + pe) ⊙ mask` for the rows of x from element `off` (a whole number of rows).
    fn write(&self, dst: &mut [std::mem::MaybeUninit<f32>], x: &[f32], off: usize) {
        let h = self.pe.len() / self.period;
        let r0 = off / h;
        for (k, (d, x)) in dst.chunks_mut(h).zip(x.chunks(h)).enumerate() {
            let pos = ((r0 + k) / self.inner) % self.period;
            let pe = &self.pe[pos * h..(pos + 1) * h];
            simd(
                #[inline(always)]
                || {
                    for ((d, &x), &p) in d.iter_mut().zip(x).zip(pe) {
                        d.write(x + p);
                    }
                },
            );
        }
        if let Some(m) = self.mask {
            // SAFETY: every element of `dst` was written just above.
            let sums = unsafe { &mut *(dst as *mut [std::mem::MaybeUninit<f32>] as *mut [f32]) };
            mask_from(sums, m, off as u64);
        }
    }
}

impl CustomOp1 for AddPositions {
    fn name(&self) -> &'static str {
        "groundlab-add-positions"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = cpu_f32(s, l, self.name())?;
        let h = self.pe.len() / self.period;
        // Whole rows a task, about 16k floats.
        let chunk = (16384 / h).max(1) * h;
        // SAFETY: `write` writes every element of each chunk.
        let (y, _) =
            unsafe { par_written(x.len(), chunk, |d, o| self.write(d, &x[o..o + d.len()], o)) };
        Ok((CpuStorage::F32(y), l.shape().clone()))
    }

    fn bwd(&self, _arg: &Tensor, _res: &Tensor, g: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(match self.mask {
            Some(m) => tensor(with_data(g, |g| masked(g, m))?, g)?,
            None => g.clone(),
        }))
    }
}

/// `(x + pe) ⊙ mask` (inverted dropout with `mask`, none in eval mode) for x in rows of h
/// and the table `pe [P, h]`: row r of x gets the table's row `(r / inner) % P` (x `[.., P,
/// .., h]` with `inner` rows between its table axis and its last). `pe` is a constant: it
/// gets no gradient.
pub fn add_positions(x: &Tensor, pe: &Tensor, inner: usize, mask: Option<Mask>) -> Result<Tensor> {
    let (period, h) = pe.dims2()?;
    let rows = x.elem_count() / h.max(1);
    if h == 0 || inner == 0 || x.dims().last() != Some(&h) || !rows.is_multiple_of(inner * period) {
        candle_core::bail!(
            "groundlab-add-positions: x {:?}, table {:?}, {inner} rows a position",
            x.dims(),
            pe.dims()
        );
    }
    let pe = with_data(pe, |p| p.to_vec())?;
    x.contiguous()?.apply_op1(AddPositions {
        pe,
        inner,
        period,
        mask,
    })
}
