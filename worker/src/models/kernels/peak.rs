//! The cores' multiply-add ceiling: the FLOP rate of fused multiply-adds held in registers,
//! on the widest vector unit the CPU has, per thread count. No f32 arithmetic on the
//! machine runs faster, so a step's GEMM FLOPs over it is a floor under the step's time.
//!
//! Why each choice: the probe measures the *CPU's* widest FMA (AVX-512 where it has
//! AVX-512F, whatever this build's kernels use), because a probe that ran AVX2 on an AVX-512
//! Xeon read 226 GFLOP/s where candle's own GEMM did 277–313, and every floor computed from it
//! was too high. The number of independent accumulators that covers an FMA's latency on all
//! of a core's FMA pipes differs by core (Zen 2: 5 cycles × 2 pipes; Skylake-SP: 4 × 2), so
//! several are tried and the best is kept. And a peak is never reported below the GEMM
//! yardstick (a real GEMM cannot outrun the cores): a probe that reads below it missed an
//! instruction set, and says so.
#![allow(unsafe_code)]

use std::time::Instant;

/// A vector instruction set with fused multiply-adds.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FmaIsa {
    /// 16 f32 lanes (zmm registers, 32 of them).
    Avx512,
    /// 8 f32 lanes (ymm registers, 16 of them).
    Avx2Fma,
    /// One chain of 8 scalar `mul_add`s the compiler may vectorise for the baseline target.
    Scalar,
}

impl FmaIsa {
    pub fn name(self) -> &'static str {
        match self {
            FmaIsa::Avx512 => "avx512",
            FmaIsa::Avx2Fma => "avx2+fma",
            FmaIsa::Scalar => "scalar",
        }
    }

    pub fn lanes(self) -> usize {
        match self {
            FmaIsa::Avx512 => 16,
            FmaIsa::Avx2Fma => 8,
            FmaIsa::Scalar => 8,
        }
    }

    /// The accumulator counts tried: from 8 (4-cycle latency × 2 pipes) up to what the
    /// register file holds beside the two constants.
    fn chain_counts(self) -> &'static [usize] {
        match self {
            FmaIsa::Avx512 => &[8, 12, 16, 24],
            FmaIsa::Avx2Fma => &[8, 10, 12, 14],
            FmaIsa::Scalar => &[1],
        }
    }
}

/// The vector FMA instruction sets this CPU runs, widest first; the scalar chains where it
/// has none.
pub fn fma_isas() -> Vec<FmaIsa> {
    let mut out = Vec::new();
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            out.push(FmaIsa::Avx512);
        }
        if std::arch::is_x86_feature_detected!("fma") && std::arch::is_x86_feature_detected!("avx")
        {
            out.push(FmaIsa::Avx2Fma);
        }
    }
    if out.is_empty() {
        out.push(FmaIsa::Scalar);
    }
    out
}

/// `iters` rounds of `chains` independent FMAs on `isa`'s vectors; returns a value that
/// depends on every one of them, so that none is optimised away.
pub fn fma_chains(isa: FmaIsa, chains: usize, iters: u64) -> f32 {
    macro_rules! by_count {
        ($f:ident) => {
            match chains {
                8 => $f::<8>(iters),
                10 => $f::<10>(iters),
                12 => $f::<12>(iters),
                14 => $f::<14>(iters),
                16 => $f::<16>(iters),
                24 => $f::<24>(iters),
                n => panic!("no FMA probe with {n} chains"),
            }
        };
    }
    match isa {
        #[cfg(target_arch = "x86_64")]
        FmaIsa::Avx512 => {
            assert!(std::arch::is_x86_feature_detected!("avx512f"));
            // SAFETY: AVX-512F was detected just above.
            unsafe { by_count!(chains_avx512) }
        }
        #[cfg(target_arch = "x86_64")]
        FmaIsa::Avx2Fma => {
            assert!(
                std::arch::is_x86_feature_detected!("fma")
                    && std::arch::is_x86_feature_detected!("avx")
            );
            // SAFETY: AVX and FMA were detected just above.
            unsafe { by_count!(chains_avx2) }
        }
        #[cfg(not(target_arch = "x86_64"))]
        FmaIsa::Avx512 | FmaIsa::Avx2Fma => panic!("no x86 vector unit on this CPU"),
        FmaIsa::Scalar => {
            assert_eq!(chains, 1, "the scalar probe is one chain of 8 lanes");
            chains_scalar(iters)
        }
    }
}

/// The constants of every chain: `acc ← acc · A + B` stays finite and changes every round.
const A: f32 = 0.999_999;
const B: f32 = 1e-7;

/// What `fma_chains` returns, computed one lane at a time with `f32::mul_add` (one rounding,
/// as the FMA instructions): the unit tests' reference.
pub fn fma_chains_reference(isa: FmaIsa, chains: usize, iters: u64) -> f32 {
    let lanes = isa.lanes();
    let mut acc = 0f32;
    for _ in 0..iters {
        acc = acc.mul_add(A, B);
    }
    // Every lane of every chain holds the same value; the sum runs chain by chain, then lane
    // by lane, as the vector code adds them.
    let mut per_lane = 0f32;
    for _ in 0..chains {
        per_lane += acc;
    }
    let mut total = 0f32;
    for _ in 0..lanes {
        total += per_lane;
    }
    total
}

fn chains_scalar(iters: u64) -> f32 {
    let mut acc = [0f32; 8];
    for _ in 0..iters {
        for a in acc.iter_mut() {
            *a = a.mul_add(A, B);
        }
    }
    let mut total = 0f32;
    for a in acc {
        total += a;
    }
    total
}

/// One vector width's chains: `N` accumulators of `$lanes` lanes, `acc ← acc · A + B` with
/// one FMA each, then the sum of every chain and lane in the order the reference adds them.
macro_rules! vector_chains {
    ($name:ident, $feature:literal, $lanes:literal, $set1:ident, $zero:ident, $fma:ident,
     $add:ident, $store:ident) => {
        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = $feature)]
        unsafe fn $name<const N: usize>(iters: u64) -> f32 {
            use std::arch::x86_64::*;
            let (a, b) = ($set1(A), $set1(B));
            let mut acc = [$zero(); N];
            for _ in 0..iters {
                for r in acc.iter_mut() {
                    *r = $fma(*r, a, b);
                }
            }
            let mut sum = $zero();
            for r in acc {
                sum = $add(sum, r);
            }
            let mut out = [0f32; $lanes];
            $store(out.as_mut_ptr(), sum);
            let mut total = 0f32;
            for x in out {
                total += x;
            }
            total
        }
    };
}

vector_chains!(
    chains_avx2,
    "avx,fma",
    8,
    _mm256_set1_ps,
    _mm256_setzero_ps,
    _mm256_fmadd_ps,
    _mm256_add_ps,
    _mm256_storeu_ps
);
vector_chains!(
    chains_avx512,
    "avx512f",
    16,
    _mm512_set1_ps,
    _mm512_setzero_ps,
    _mm512_fmadd_ps,
    _mm512_add_ps,
    _mm512_storeu_ps
);

/// GFLOP/s of `threads` threads each running `fma_chains(isa, chains, ·)` for about
/// `flop_per_thread` FLOP; the best of `trials` (the VM's good moments).
pub fn fma_rate(
    isa: FmaIsa,
    chains: usize,
    threads: usize,
    flop_per_thread: f64,
    trials: usize,
) -> f64 {
    let flop_per_iter = (chains * isa.lanes() * 2) as f64;
    let iters = (flop_per_thread / flop_per_iter).max(1.0) as u64;
    let mut best = 0f64;
    for _ in 0..trials.max(1) {
        let t = Instant::now();
        let sums: Vec<f32> = std::thread::scope(|s| {
            let hs: Vec<_> = (0..threads.max(1))
                .map(|_| s.spawn(move || fma_chains(isa, chains, iters)))
                .collect();
            hs.into_iter()
                .map(|h| h.join().expect("an FMA probe thread panicked"))
                .collect()
        });
        let secs = t.elapsed().as_secs_f64();
        std::hint::black_box(sums);
        best = best.max(threads.max(1) as f64 * iters as f64 * flop_per_iter / secs / 1e9);
    }
    best
}

/// One instruction set's reading: the best accumulator count on one thread, and the rate at
/// each thread count with it.
#[derive(Clone, Debug, serde::Serialize)]
pub struct IsaPeak {
    pub isa: &'static str,
    pub chains: usize,
    /// (threads, GFLOP/s) for 1, 2, 4, … and the count asked for; one thread first.
    pub by_threads: Vec<(usize, f64)>,
}

/// Measures every FMA instruction set of this CPU ([`fma_isas`]) at 1, 2, 4, … up to
/// `threads`.
pub fn probe(threads: usize, flop_per_thread: f64, trials: usize) -> Vec<IsaPeak> {
    let mut counts: Vec<usize> = std::iter::successors(Some(1usize), |n| Some(n * 2))
        .take_while(|&n| n < threads)
        .collect();
    counts.push(threads.max(1));
    fma_isas()
        .into_iter()
        .map(|isa| {
            let (chains, one) = isa
                .chain_counts()
                .iter()
                .map(|&c| (c, fma_rate(isa, c, 1, flop_per_thread, trials)))
                .fold((0, 0f64), |b, x| if x.1 > b.1 { x } else { b });
            let by_threads = counts
                .iter()
                .map(|&n| {
                    let r = if n == 1 {
                        one
                    } else {
                        fma_rate(isa, chains, n, flop_per_thread, trials)
                    };
                    (n, r)
                })
                .collect();
            IsaPeak {
                isa: isa.name(),
                chains,
                by_threads,
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Each probe computes what one-rounding scalar arithmetic computes, bit for bit: the
    /// intrinsics are FMAs over every chain and lane, not something cheaper.
    #[test]
    fn every_fma_probe_computes_its_reference() {
        let mut isas = fma_isas();
        if !isas.contains(&FmaIsa::Scalar) {
            isas.push(FmaIsa::Scalar);
        }
        for isa in isas {
            for &c in isa.chain_counts() {
                assert_eq!(
                    fma_chains(isa, c, 1_000).to_bits(),
                    fma_chains_reference(isa, c, 1_000).to_bits(),
                    "{} with {c} chains",
                    isa.name()
                );
            }
        }
        if !fma_isas().contains(&FmaIsa::Avx512) {
            eprintln!("note: this CPU has no AVX-512F: the AVX-512 probe is not run here");
        }
    }

    /// The probe measures every vector FMA set the CPU reports, widest first, at 1, 2, 4, …
    /// threads and the count asked for; the scalar chains only on a CPU without one.
    #[test]
    fn the_probe_measures_every_vector_isa_of_the_cpu() {
        let mut want = Vec::new();
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx512f") {
                want.push("avx512");
            }
            if std::arch::is_x86_feature_detected!("fma") {
                want.push("avx2+fma");
            }
        }
        if want.is_empty() {
            want.push("scalar");
        }
        let got = probe(3, 1e6, 1);
        assert_eq!(got.iter().map(|p| p.isa).collect::<Vec<_>>(), want);
        for p in &got {
            let threads: Vec<usize> = p.by_threads.iter().map(|t| t.0).collect();
            assert_eq!(threads, [1, 2, 3], "{}", p.isa);
            assert!(p.by_threads.iter().all(|t| t.1 > 0.0), "{p:?}");
        }
    }
}
