//! Output buffers filled in parallel without a zeroing pass first (each piece is written
//! once by its task), and zeroed or copied buffers for the kernels' scratch space.
#![allow(unsafe_code)]

use super::*;

/// Elements below which a buffer is filled on the calling thread.
const PAR_FILL: usize = 1 << 16;

/// A new buffer of `n` floats whose `chunk`-sized pieces `fill(piece, offset)` initialises
/// in parallel, and what each call returned, in chunk order.
///
/// # Safety
/// `fill` must write every element of the piece it is given.
pub(super) unsafe fn par_written<R: Send>(
    n: usize,
    chunk: usize,
    fill: impl Fn(&mut [std::mem::MaybeUninit<f32>], usize) -> R + Sync,
) -> (Vec<f32>, Vec<R>) {
    let mut v = Vec::with_capacity(n);
    let out = v.spare_capacity_mut()[..n]
        .par_chunks_mut(chunk.max(1))
        .enumerate()
        .map(|(c, s)| fill(s, c * chunk))
        .collect();
    // SAFETY: the first n elements were each written by `fill` above (the caller's promise).
    unsafe { v.set_len(n) };
    (v, out)
}

/// A new buffer of `n` floats in rows of `width`, written by `fill(rows, first row)` for
/// blocks of whole rows, by the pool (row kernels whose output was zeroed first wrote it
/// twice); with what each call returned, in row order.
///
/// # Safety
/// `fill` must write every element of the rows it is given.
pub(super) unsafe fn rows_written<R: Send>(
    n: usize,
    width: usize,
    fill: impl Fn(&mut [std::mem::MaybeUninit<f32>], usize) -> R + Sync,
) -> (Vec<f32>, Vec<R>) {
    assert!(
        width > 0 && n.is_multiple_of(width),
        "rows_written: {n} floats in rows of {width}"
    );
    let block = rows_per_task(width) * width;
    // SAFETY: the caller's promise, passed on.
    unsafe { par_written(n, block, |s, o| fill(s, o / width)) }
}

/// A zeroed buffer of `n` floats, filled by the pool when it is large: zeroing a fresh
/// output on the calling thread, between two parallel kernels, left the other core idle.
pub(super) fn zeroed(n: usize) -> Vec<f32> {
    if n < PAR_FILL {
        return vec![0f32; n];
    }
    // SAFETY: writes exactly the chunk's elements (all-zero bytes are 0.0).
    unsafe {
        par_written(n, PAR_FILL, |s, _| {
            std::ptr::write_bytes(s.as_mut_ptr(), 0, s.len())
        })
    }
    .0
}

/// A copy of `x`, made by the pool when it is large (as [`zeroed`]).
pub(super) fn copied(x: &[f32]) -> Vec<f32> {
    if x.len() < PAR_FILL {
        return x.to_vec();
    }
    // SAFETY: `src` and the chunk have the same length and do not overlap (the chunk is
    // fresh memory); this writes every element of the chunk.
    unsafe {
        par_written(x.len(), PAR_FILL, |s, o| {
            let src = &x[o..o + s.len()];
            std::ptr::copy_nonoverlapping(src.as_ptr(), s.as_mut_ptr().cast(), s.len())
        })
    }
    .0
}
