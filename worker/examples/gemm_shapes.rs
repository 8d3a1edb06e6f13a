//! The GEMM rate of this build's `gemm` kernels on the products the models' steps make, each
//! with the operand layout and thread count the kernels give it: the attention's per-head
//! products (strided views into the packed projection, one thread: they run inside a loop
//! over heads and sequences that the pool shares out), the LSTM recurrence's feature-major
//! products (16 sequences a chunk, one thread), and the token-wise and weight-gradient
//! products (the pool). Build it with and without the worker's `avx512` feature to compare
//! the two instruction sets shape by shape:
//!
//! `cargo run --release -p groundlab-worker --example gemm_shapes [-- ROUNDS]` and the same
//! with `--no-default-features` (another `CARGO_TARGET_DIR` keeps both builds).
#![allow(unsafe_code)]

use std::time::Instant;

/// One product `c [m, n] = a [m, k] · b [k, n]` with its strides (row, column) for each
/// operand, as the kernels' views give them.
struct Shape {
    what: &'static str,
    m: usize,
    n: usize,
    k: usize,
    /// `a`'s row and column strides, `b`'s.
    a: (usize, usize),
    b: (usize, usize),
    threads: usize,
}

/// Floats a strided operand spans.
fn span(rows: usize, cols: usize, (rs, cs): (usize, usize)) -> usize {
    (rows - 1) * rs + (cols - 1) * cs + 1
}

fn run(s: &Shape, c: &mut [f32], a: &[f32], b: &[f32]) {
    let par = if s.threads > 1 {
        gemm::Parallelism::Rayon(s.threads)
    } else {
        gemm::Parallelism::None
    };
    // SAFETY: `a` and `b` span every element their strides reach (`span`), `c` is a dense
    // `[m, n]` buffer borrowed mutably, so it aliases neither input.
    unsafe {
        gemm::gemm(
            s.m,
            s.n,
            s.k,
            c.as_mut_ptr(),
            1,
            s.n as isize,
            false,
            a.as_ptr(),
            s.a.1 as isize,
            s.a.0 as isize,
            b.as_ptr(),
            s.b.1 as isize,
            s.b.0 as isize,
            0.0,
            1.0,
            false,
            false,
            false,
            par,
        );
    }
}

fn main() {
    let rounds: usize = std::env::args()
        .nth(1)
        .map_or(7, |s| s.parse().expect("ROUNDS"));
    let pool = rayon::current_num_threads();
    let row = |k: usize| (k, 1);
    let col = |m: usize| (1, m);
    // UT 256/4/8 (129 tokens, dh 32) and TFT 256/4/4 (39 tokens, dh 64): q, k, v are
    // column blocks of the packed `[l, 3h]` projection (row stride 768).
    let shapes = [
        Shape {
            what: "UT scores q·kᵀ (129 tokens, dh 32)",
            m: 129,
            n: 129,
            k: 32,
            a: (768, 1),
            b: (1, 768),
            threads: 1,
        },
        Shape {
            what: "UT probabilities · v",
            m: 129,
            n: 32,
            k: 129,
            a: row(129),
            b: (768, 1),
            threads: 1,
        },
        Shape {
            what: "TFT scores q·kᵀ (39 tokens, dh 64)",
            m: 39,
            n: 39,
            k: 64,
            a: (768, 1),
            b: (1, 768),
            threads: 1,
        },
        Shape {
            what: "TFT probabilities · v",
            m: 39,
            n: 64,
            k: 39,
            a: row(39),
            b: (768, 1),
            threads: 1,
        },
        Shape {
            what: "LSTM-flat 512 recurrence W_hh · h (16 sequences)",
            m: 2048,
            n: 16,
            k: 512,
            a: row(512),
            b: row(16),
            threads: 1,
        },
        Shape {
            what: "LSTM-flat 512 recurrence backward W_hhᵀ · d",
            m: 512,
            n: 16,
            k: 2048,
            a: col(512),
            b: row(16),
            threads: 1,
        },
        Shape {
            what: "the same recurrence, 32 sequences",
            m: 2048,
            n: 32,
            k: 512,
            a: row(512),
            b: row(32),
            threads: 1,
        },
        Shape {
            what: "its backward, 32 sequences",
            m: 512,
            n: 32,
            k: 2048,
            a: col(512),
            b: row(32),
            threads: 1,
        },
        Shape {
            what: "the same recurrence, 64 sequences",
            m: 2048,
            n: 64,
            k: 512,
            a: row(512),
            b: row(64),
            threads: 1,
        },
        Shape {
            what: "UT B64 input projection",
            m: 8256,
            n: 768,
            k: 256,
            a: row(256),
            b: row(768),
            threads: pool,
        },
        Shape {
            what: "UT B64 feed-forward",
            m: 8256,
            n: 256,
            k: 256,
            a: row(256),
            b: row(256),
            threads: pool,
        },
        Shape {
            what: "UT B64 input projection's weight gradient",
            m: 768,
            n: 256,
            k: 8256,
            a: col(768),
            b: row(256),
            threads: pool,
        },
        Shape {
            what: "TFT B512 input projection",
            m: 79872,
            n: 768,
            k: 256,
            a: row(256),
            b: row(768),
            threads: pool,
        },
        Shape {
            what: "LSTM-flat B512 input projection",
            m: 15360,
            n: 2048,
            k: 512,
            a: row(512),
            b: row(2048),
            threads: pool,
        },
    ];
    println!(
        "kernels {}, pool {pool}, {rounds} rounds: median GFLOP/s per shape",
        groundlab_worker::models::kernels::isa()
    );
    for s in &shapes {
        let a = vec![0.5f32; span(s.m, s.k, s.a)];
        let b = vec![0.25f32; span(s.k, s.n, s.b)];
        let mut c = vec![0f32; s.m * s.n];
        let flop = 2.0 * (s.m * s.n * s.k) as f64;
        let reps = ((2e9 / flop) as usize).clamp(3, 100_000);
        let mut rates: Vec<f64> = (0..rounds)
            .map(|_| {
                let t = Instant::now();
                for _ in 0..reps {
                    run(s, &mut c, &a, &b);
                }
                flop * reps as f64 / t.elapsed().as_secs_f64() / 1e9
            })
            .collect();
        rates.sort_by(f64::total_cmp);
        println!(
            "{:<50} [{} x {}] · [{} x {}], {} thread(s): {:.1}",
            s.what,
            s.m,
            s.k,
            s.k,
            s.n,
            s.threads,
            rates[rates.len() / 2]
        );
    }
}
