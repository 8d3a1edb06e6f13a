//! The measurement behind the kernels' row-blocked GEMMs (`kernels::row_block`): on the
//! models' shapes, gemm's own split of one product between the pool's threads against the
//! product cut into blocks of rows, each block one single-threaded gemm call, the blocks
//! shared out by the pool. Rounds alternate the variants; the medians' ratios are printed.
//!
//! `cargo run --release -p groundlab-worker --example gemm_row_blocks [-- ROUNDS]`
#[path = "common/strided.rs"]
mod strided;

use rayon::prelude::*;
use std::time::Instant;
use strided::{product, span};

/// Row-major `c [m, n] = a [m, k] · b [k, n]`.
fn dense(
    c: &mut [f32],
    a: &[f32],
    b: &[f32],
    (m, n, k): (usize, usize, usize),
    par: gemm::Parallelism,
) {
    assert!(a.len() == span(m, k, (k, 1)) && b.len() == span(k, n, (n, 1)));
    product(c, (m, n, k), a, (k, 1), b, (n, 1), par);
}

fn main() {
    let rounds: usize = std::env::args()
        .nth(1)
        .map_or(9, |s| s.parse().expect("ROUNDS"));
    let threads = rayon::current_num_threads();
    // UT 256/4/8 at B = 64 (8,256 tokens): the input projection, the FF and output
    // projections, `d x` of the input projection, the weight gradients; TFT at B = 512
    // (79,872 tokens).
    let shapes = [
        (8256, 768, 256),
        (8256, 256, 256),
        (8256, 256, 768),
        (768, 256, 8256),
        (256, 256, 8256),
        (79872, 768, 256),
        (79872, 256, 256),
    ];
    let blocks = [128usize, 256, 512, 1024];
    println!("{threads} threads, {rounds} rounds; GFLOP/s of gemm's own split, then time ratios (own split / row blocks; > 1: blocks faster)");
    for (m, n, k) in shapes {
        let a = vec![0.5f32; m * k];
        let b = vec![0.25f32; k * n];
        let mut c = vec![0f32; m * n];
        let reps = ((1e10 / (2.0 * (m * n * k) as f64)) as usize).clamp(3, 200);
        let mut times = vec![Vec::new(); 1 + blocks.len()];
        for _ in 0..rounds {
            for (v, t) in times.iter_mut().enumerate() {
                let start = Instant::now();
                for _ in 0..reps {
                    if v == 0 {
                        dense(&mut c, &a, &b, (m, n, k), gemm::Parallelism::Rayon(threads));
                    } else {
                        let r = blocks[v - 1].min(m.div_ceil(2).next_multiple_of(16));
                        c.par_chunks_mut(r * n)
                            .zip(a.par_chunks(r * k))
                            .for_each(|(c, a)| {
                                dense(c, a, &b, (a.len() / k, n, k), gemm::Parallelism::None)
                            });
                    }
                }
                t.push(start.elapsed().as_secs_f64() / reps as f64);
            }
        }
        let med: Vec<f64> = times
            .iter_mut()
            .map(|t| {
                t.sort_by(f64::total_cmp);
                t[t.len() / 2]
            })
            .collect();
        let ratios: Vec<String> = blocks
            .iter()
            .zip(&med[1..])
            .map(|(r, t)| format!("{r} rows {:.2}", med[0] / t))
            .collect();
        println!(
            "[{m} x {k}] · [{k} x {n}]: own split {:.1} GFLOP/s; {}",
            2.0 * (m * n * k) as f64 / med[0] / 1e9,
            ratios.join(", ")
        );
    }
}
