//! The GEMM rate of this build's `gemm` kernels on the products the models' steps make, each
//! with the operand layout and thread count the kernels give it: the attention's per-head
//! products (strided views into the packed projection, one thread: they run inside a loop
//! over heads and sequences that the pool shares out), the LSTM recurrence's feature-major
//! products (16 to 64 sequences a group, one thread), and the token-wise and weight-gradient
//! products (the pool; a tall `x · Wᵀ` reads a dense copy of `Wᵀ`, and a row block of one
//! is timed both ways; a weight gradient in gemm's own split and in the row blocks the
//! kernels give it on AVX-512, one or two a thread). Build it with and without the worker's
//! `avx512` feature to compare the two instruction sets shape by shape:
//!
//! `cargo run --release -p groundlab-worker --example gemm_shapes [-- ROUNDS]` and the same
//! with `--no-default-features` (another `CARGO_TARGET_DIR` keeps both builds).
#[path = "common/strided.rs"]
mod strided;

use rayon::prelude::*;
use std::time::Instant;
use strided::{product, span};

/// One product `[m, k] · [k, n]` with the strides (row, column) of each operand, as the
/// kernels' views give them, and the threads it runs on.
struct Shape {
    what: &'static str,
    mnk: (usize, usize, usize),
    a: (usize, usize),
    b: (usize, usize),
    threads: usize,
    /// Row blocks, each a single-threaded product, shared out by the pool (1: one product).
    blocks: usize,
}

fn shape(
    what: &'static str,
    mnk: (usize, usize, usize),
    a: (usize, usize),
    b: (usize, usize),
    threads: usize,
) -> Shape {
    Shape {
        what,
        mnk,
        a,
        b,
        threads,
        blocks: 1,
    }
}

/// `s` in `blocks` row blocks, each a single-threaded product shared out by the pool, as the
/// kernels split products under 1,024 rows on AVX-512.
fn in_blocks(s: Shape, blocks: usize) -> Shape {
    Shape { blocks, ..s }
}

fn main() {
    let rounds: usize = std::env::args()
        .nth(1)
        .map_or(7, |s| s.parse().expect("ROUNDS"));
    let pool = rayon::current_num_threads();
    // A dense row-major operand of `k` columns, and the transpose of one of `m` columns.
    let r = |k: usize| (k, 1);
    let c = |m: usize| (1, m);
    // UT 256/4/8 (129 tokens, dh 32) and TFT 256/4/4 (39 tokens, dh 64): q, k, v are
    // column blocks of the packed `[l, 3h]` projection (row stride 768).
    let (q, kt, v) = ((768, 1), (1, 768), (768, 1));
    // One product a line: a table.
    #[rustfmt::skip]
    let shapes = [
        shape("UT scores q·kᵀ (129 tokens, dh 32)", (129, 129, 32), q, kt, 1),
        shape("UT probabilities · v", (129, 32, 129), r(129), v, 1),
        shape("TFT scores q·kᵀ (39 tokens, dh 64)", (39, 39, 64), q, kt, 1),
        shape("TFT probabilities · v", (39, 64, 39), r(39), v, 1),
        shape("LSTM-flat 512 W_hh · h, 16 sequences", (2048, 16, 512), r(512), r(16), 1),
        shape("its backward W_hhᵀ · d, 16 sequences", (512, 16, 2048), c(512), r(16), 1),
        shape("LSTM-flat 512 W_hh · h, 32 sequences", (2048, 32, 512), r(512), r(32), 1),
        shape("its backward W_hhᵀ · d, 32 sequences", (512, 32, 2048), c(512), r(32), 1),
        shape("LSTM-flat 512 W_hh · h, 64 sequences", (2048, 64, 512), r(512), r(64), 1),
        shape("UT B64 input projection", (8256, 768, 256), r(256), r(768), pool),
        shape("its 464-row block, Wᵀ a dense copy", (464, 768, 256), r(256), r(768), 1),
        shape("its 464-row block, W through a view", (464, 768, 256), r(256), c(256), 1),
        shape("UT B64 feed-forward", (8256, 256, 256), r(256), r(256), pool),
        shape("UT B64 its weight gradient", (768, 256, 8256), c(768), r(256), pool),
        in_blocks(shape("  the same in 4 row blocks", (768, 256, 8256), c(768), r(256), pool), 4),
        shape("TFT B64 feed-forward weight gradient", (256, 256, 9984), c(256), r(256), pool),
        in_blocks(shape("  the same in 2 row blocks", (256, 256, 9984), c(256), r(256), pool), 2),
        shape("TFT B512 input projection weight gradient", (768, 256, 79872), c(768), r(256), pool),
        in_blocks(shape("  the same in 4 row blocks", (768, 256, 79872), c(768), r(256), pool), 4),
        shape("TFT B512 input projection", (79872, 768, 256), r(256), r(768), pool),
        shape("LSTM-flat B512 input projection", (15360, 2048, 512), r(512), r(2048), pool),
    ];
    println!(
        "kernels {}, pool {pool}, {rounds} rounds: median GFLOP/s per shape",
        groundlab_worker::models::kernels::isa()
    );
    for s in &shapes {
        let (m, n, k) = s.mnk;
        let a = vec![0.5f32; span(m, k, s.a)];
        let b = vec![0.25f32; span(k, n, s.b)];
        let mut c = vec![0f32; m * n];
        let par = if s.threads > 1 {
            gemm::Parallelism::Rayon(s.threads)
        } else {
            gemm::Parallelism::None
        };
        let flop = 2.0 * (m * n * k) as f64;
        let reps = ((2e9 / flop) as usize).clamp(3, 100_000);
        let mut rates: Vec<f64> = (0..rounds)
            .map(|_| {
                let t = Instant::now();
                for _ in 0..reps {
                    if s.blocks > 1 {
                        // Row blocks of `a` (its rows `s.a.0` floats apart) and of `c`.
                        let rows = m.div_ceil(s.blocks);
                        c.par_chunks_mut(rows * n).enumerate().for_each(|(i, cb)| {
                            let mb = (cb.len() / n, n, k);
                            let none = gemm::Parallelism::None;
                            product(cb, mb, &a[i * rows * s.a.0..], s.a, &b, s.b, none);
                        });
                    } else {
                        product(&mut c, s.mnk, &a, s.a, &b, s.b, par);
                    }
                }
                flop * reps as f64 / t.elapsed().as_secs_f64() / 1e9
            })
            .collect();
        rates.sort_by(f64::total_cmp);
        println!(
            "{:<50} [{m} x {k}] · [{k} x {n}], {} thread(s){}: {:.1}",
            s.what,
            s.threads,
            if s.blocks > 1 {
                format!(", {} blocks", s.blocks)
            } else {
                String::new()
            },
            rates[rates.len() / 2]
        );
    }
}
