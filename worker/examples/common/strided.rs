//! The one `gemm` call the GEMM examples time: `c [m, n] = a [m, k] · b [k, n]`, `c` dense
//! and row-major, `a` and `b` through their (row, column) strides, as the kernels' views
//! give them.
#![allow(unsafe_code)]

/// Floats a `rows × cols` operand with strides `(rs, cs)` spans.
pub fn span(rows: usize, cols: usize, (rs, cs): (usize, usize)) -> usize {
    (rows - 1) * rs + (cols - 1) * cs + 1
}

/// `c = a · b`; panics unless every slice holds what its shape and strides reach.
pub fn product(
    c: &mut [f32],
    (m, n, k): (usize, usize, usize),
    a: &[f32],
    a_strides: (usize, usize),
    b: &[f32],
    b_strides: (usize, usize),
    par: gemm::Parallelism,
) {
    assert!(
        c.len() == m * n && a.len() >= span(m, k, a_strides) && b.len() >= span(k, n, b_strides)
    );
    // SAFETY: `a` and `b` span every element their strides reach (asserted above), and `c`
    // is a dense `[m, n]` buffer borrowed mutably, so it aliases neither input.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            c.as_mut_ptr(),
            1,
            n as isize,
            false,
            a.as_ptr(),
            a_strides.1 as isize,
            a_strides.0 as isize,
            b.as_ptr(),
            b_strides.1 as isize,
            b_strides.0 as isize,
            0.0,
            1.0,
            false,
            false,
            false,
            par,
        );
    }
}
