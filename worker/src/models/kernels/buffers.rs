//! Output buffers filled in parallel without a zeroing pass first (each piece is written
//! once by its task), zeroed or copied buffers for the kernels' scratch space, and
//! transposed copies (the 8 × 8 register transpose the LSTM's relayouts also use).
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

/// `dst[c·dld + r] = src[r·sld + c]` for `r, c < 8`: one 8 × 8 block transposed, in
/// registers where the CPU has AVX (element by element, moving a step's gates between the
/// `[seq][4h]` and `[4h][seq]` layouts took 4–5 % of an LSTM forward).
#[inline(always)]
pub(super) fn transpose8(src: &[f32], sld: usize, dst: &mut [f32], dld: usize) {
    assert!(
        src.len() >= 7 * sld + 8 && dst.len() >= 7 * dld + 8,
        "transpose8 bounds"
    );
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx") {
        // SAFETY: AVX is present (checked above), and the assertion bounds the eight rows
        // read and the eight written; `dst` is borrowed mutably, so they do not overlap.
        return unsafe { transpose8_avx(src.as_ptr(), sld, dst.as_mut_ptr(), dld) };
    }
    for r in 0..8 {
        for c in 0..8 {
            dst[c * dld + r] = src[r * sld + c];
        }
    }
}

/// # Safety
/// AVX must be available; `src` must be readable at `r·sld + c` and `dst` writable at
/// `c·dld + r` for `r, c < 8`, without overlapping.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx")]
unsafe fn transpose8_avx(src: *const f32, sld: usize, dst: *mut f32, dld: usize) {
    use std::arch::x86_64::*;
    // SAFETY: the caller's bounds; the loads and stores are unaligned.
    unsafe {
        let r: [__m256; 8] = std::array::from_fn(|k| _mm256_loadu_ps(src.add(k * sld)));
        // Pairs of rows interleaved, then pairs of pairs, then the 128-bit halves swapped.
        let t0 = _mm256_unpacklo_ps(r[0], r[1]);
        let t1 = _mm256_unpackhi_ps(r[0], r[1]);
        let t2 = _mm256_unpacklo_ps(r[2], r[3]);
        let t3 = _mm256_unpackhi_ps(r[2], r[3]);
        let t4 = _mm256_unpacklo_ps(r[4], r[5]);
        let t5 = _mm256_unpackhi_ps(r[4], r[5]);
        let t6 = _mm256_unpacklo_ps(r[6], r[7]);
        let t7 = _mm256_unpackhi_ps(r[6], r[7]);
        let s0 = _mm256_shuffle_ps::<0x44>(t0, t2);
        let s1 = _mm256_shuffle_ps::<0xEE>(t0, t2);
        let s2 = _mm256_shuffle_ps::<0x44>(t1, t3);
        let s3 = _mm256_shuffle_ps::<0xEE>(t1, t3);
        let s4 = _mm256_shuffle_ps::<0x44>(t4, t6);
        let s5 = _mm256_shuffle_ps::<0xEE>(t4, t6);
        let s6 = _mm256_shuffle_ps::<0x44>(t5, t7);
        let s7 = _mm256_shuffle_ps::<0xEE>(t5, t7);
        let out = [
            _mm256_permute2f128_ps::<0x20>(s0, s4),
            _mm256_permute2f128_ps::<0x20>(s1, s5),
            _mm256_permute2f128_ps::<0x20>(s2, s6),
            _mm256_permute2f128_ps::<0x20>(s3, s7),
            _mm256_permute2f128_ps::<0x31>(s0, s4),
            _mm256_permute2f128_ps::<0x31>(s1, s5),
            _mm256_permute2f128_ps::<0x31>(s2, s6),
            _mm256_permute2f128_ps::<0x31>(s3, s7),
        ];
        for (c, v) in out.into_iter().enumerate() {
            _mm256_storeu_ps(dst.add(c * dld), v);
        }
    }
}

/// `src [rows, cols]` transposed into `[cols, rows]`, by the pool in bands of output rows:
/// 8 × 8 register transposes where both sides are multiples of 8 (the weights of every
/// model), else 32 × 32 tiles (one column at a time, every read was in another cache line).
pub(super) fn transposed(src: &[f32], rows: usize, cols: usize) -> Vec<f32> {
    assert_eq!(src.len(), rows * cols, "transposed: shape");
    let mut dst = zeroed(rows * cols);
    if rows.is_multiple_of(8) && cols.is_multiple_of(8) {
        dst.par_chunks_mut(8 * rows)
            .enumerate()
            .for_each(|(t, band)| {
                for r0 in (0..rows).step_by(8) {
                    transpose8(&src[r0 * cols + 8 * t..], cols, &mut band[r0..], rows);
                }
            });
        return dst;
    }
    const TILE: usize = 32;
    dst.par_chunks_mut(TILE * rows)
        .enumerate()
        .for_each(|(t, band)| {
            let c0 = t * TILE;
            for r0 in (0..rows).step_by(TILE) {
                for (c, out) in band.chunks_mut(rows).enumerate() {
                    for r in r0..rows.min(r0 + TILE) {
                        out[r] = src[r * cols + c0 + c];
                    }
                }
            }
        });
    dst
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The 8 × 8 block transposition (AVX where present) against its definition, with row
    /// strides other than 8 on both sides and nothing outside the block touched.
    #[test]
    fn transpose8_transposes_one_block() {
        let (sld, dld) = (11, 13);
        let src: Vec<f32> = (0..7 * sld + 8).map(|i| i as f32).collect();
        let mut dst = vec![-1f32; 7 * dld + 8];
        transpose8(&src, sld, &mut dst, dld);
        for (i, &v) in dst.iter().enumerate() {
            let (c, r) = (i / dld, i % dld);
            let want = if r < 8 { src[r * sld + c] } else { -1.0 };
            assert_eq!(v, want, "dst[{i}] (row {c}, column {r})");
        }
    }

    /// Both paths of `transposed` (8 × 8 registers, 32 × 32 tiles) against the definition.
    #[test]
    fn transposed_transposes() {
        for (rows, cols) in [(16, 40), (2048, 512), (37, 29), (8, 12), (1, 1)] {
            let src: Vec<f32> = (0..rows * cols).map(|i| i as f32).collect();
            let t = transposed(&src, rows, cols);
            for c in 0..cols {
                for r in 0..rows {
                    assert_eq!(
                        t[c * rows + r],
                        src[r * cols + c],
                        "{rows} x {cols}: ({r}, {c})"
                    );
                }
            }
        }
    }
}
