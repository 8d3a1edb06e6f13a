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

/// The table and mask of one `(x + pe) ⊙ mask`, for x in rows of h.
pub(super) struct AddPositions {
    /// The table's rows, `[period, h]`.
    pe: Vec<f32>,
    /// Rows of x in a row of the table's axis: row r of x has position `(r / inner) % period`.
    inner: usize,
    period: usize,
    pub(super) mask: Option<Mask>,
}

impl AddPositions {
    /// The table `pe [P, h]` and mask for an x of dims `x` (rows of h, a whole number of
    /// periods of `inner` rows), or an error naming `op` and the shapes.
    pub(super) fn new(
        pe: &Tensor,
        inner: usize,
        mask: Option<Mask>,
        x: &[usize],
        op: &str,
    ) -> Result<AddPositions> {
        let (period, h) = pe.dims2()?;
        let rows = x.iter().product::<usize>() / h.max(1);
        if h == 0 || inner == 0 || x.last() != Some(&h) || !rows.is_multiple_of(inner * period) {
            candle_core::bail!(
                "{op}: x {x:?}, table {:?}, {inner} rows a position",
                pe.dims()
            );
        }
        Ok(AddPositions {
            pe: with_data(pe, |p| p.to_vec())?,
            inner,
            period,
            mask,
        })
    }

    fn h(&self) -> usize {
        self.pe.len() / self.period
    }

    /// The table's row for row `r` of x.
    fn row(&self, r: usize) -> &[f32] {
        let (h, pos) = (self.h(), (r / self.inner) % self.period);
        &self.pe[pos * h..(pos + 1) * h]
    }

    /// `dst = (x + pe) ⊙ mask` for the rows of x from element `off` (a whole number of rows).
    fn write(&self, dst: &mut [std::mem::MaybeUninit<f32>], x: &[f32], off: usize) {
        let h = self.h();
        let r0 = off / h;
        for (k, (d, x)) in dst.chunks_mut(h).zip(x.chunks(h)).enumerate() {
            let pe = self.row(r0 + k);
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

    /// `y ← (y + pe) ⊙ mask` in place, in parallel: the same f32 add and mask as [`write`]
    /// (element indices, the mask's, count from the start of `y` whatever the chunking).
    ///
    /// [`write`]: AddPositions::write
    pub(super) fn add_in_place(&self, y: &mut [f32]) {
        let h = self.h();
        let chunk = rows_per_task(h) * h;
        y.par_chunks_mut(chunk).enumerate().for_each(|(c, y)| {
            let off = c * chunk;
            for (k, row) in y.chunks_mut(h).enumerate() {
                let pe = self.row(off / h + k);
                simd(
                    #[inline(always)]
                    || row.iter_mut().zip(pe).for_each(|(v, &p)| *v += p),
                );
            }
            if let Some(m) = self.mask {
                mask_from(y, m, off as u64);
            }
        });
    }
}

impl CustomOp1 for AddPositions {
    fn name(&self) -> &'static str {
        "groundlab-add-positions"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = cpu_f32(s, l, self.name())?;
        // Whole rows a task, about 16k floats.
        let chunk = rows_per_task(self.h()) * self.h();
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
    let op = AddPositions::new(pe, inner, mask, x.dims(), "groundlab-add-positions")?;
    x.contiguous()?.apply_op1(op)
}
