//! Adaptive seeds on simulated studies: how many seeds the design spends, how often it
//! decides each comparison, and how often it decides one where nothing differs, beside a
//! fixed number of seeds tested once with Holm (the same code with min = max). The F1 of a
//! run is drawn from a normal with the paper's per-architecture mean and sd on the random
//! split's spatio-temporal group (docs/spec/EXPERIMENTS.md §8); no model is trained, so
//! this measures the statistics, not the machine. Prints a table and one JSON line per
//! scenario. The rows with `futility` drop a comparison whose conditional power falls under
//! that level (`[seeds] adaptive = { …, futility = γ }`).
//!
//! `cargo bench -p groundlab-coordinator --bench adaptive_seeds` (`SEEDS_STUDIES`, default
//! 1000 studies per scenario and design).

use groundlab_coordinator::adaptive::{replay, Design, Family, Runs, Slot};
use groundlab_coordinator::sequential::Spending;
use rand_chacha::rand_core::{RngCore, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::collections::BTreeMap;

const MAX: u32 = 20;

/// A standard normal (Box–Muller) from a ChaCha8 stream.
fn normal(rng: &mut ChaCha8Rng) -> f64 {
    let u = |r: &mut ChaCha8Rng| (r.next_u64() >> 11) as f64 / (1u64 << 53) as f64;
    let (a, b) = (u(rng).max(1e-300), u(rng));
    (-2.0 * a.ln()).sqrt() * (2.0 * std::f64::consts::PI * b).cos()
}

/// One study: every architecture's `MAX` runs drawn at once (a design reads only the
/// slots it asks for).
fn study(arms: &[(&str, f64, f64)], rng: &mut ChaCha8Rng) -> Runs {
    arms.iter()
        .map(|&(arch, mean, sd)| {
            let slots = (0..MAX)
                .map(|k| {
                    let x = mean + sd * normal(rng);
                    let m = BTreeMap::from([(
                        ("random".to_string(), "spatio-temporal".to_string()),
                        x,
                    )]);
                    (k, Slot::Result(m))
                })
                .collect();
            (arch.to_string(), slots)
        })
        .collect()
}

fn design(min: u32, max: u32, spending: Spending) -> Design {
    Design {
        min,
        max,
        step: 1,
        family: Family::Paper,
        spending,
        alpha: 0.05,
        futility: None,
    }
}

fn futile(d: Design, gamma: f64) -> Design {
    Design {
        futility: Some(gamma),
        ..d
    }
}

fn main() {
    let studies: usize = std::env::var("SEEDS_STUDIES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(1000);
    // The paper's spatio-temporal F1 on the random split (mean, sd over 10 seeds). UT-WA's
    // is not printed; the paper finds it below UT's (p = 2.38e-10): 0.84 is assumed.
    let paper = [
        ("lstm_factored", 0.80, 0.019),
        ("lstm_flat", 0.80, 0.019),
        ("transformer_ut", 0.89, 0.027),
        ("transformer_ut_wa", 0.84, 0.027),
        ("transformer_sft", 0.75, 0.020),
        ("transformer_sft_wa", 0.75, 0.020),
        ("transformer_tft", 0.89, 0.027),
        ("transformer_tft_wa", 0.89, 0.027),
    ];
    // Every comparison's true difference is 0.
    let null: Vec<(&str, f64, f64)> = paper.iter().map(|&(a, _, _)| (a, 0.85, 0.025)).collect();
    // Transformers ahead of LSTMs by a fifth of the paper's margin: a small effect.
    let small: Vec<(&str, f64, f64)> = paper
        .iter()
        .map(|&(a, m, s)| {
            let m = if a.starts_with("lstm") { 0.872 } else { m };
            (a, m, s)
        })
        .collect();
    let designs = [
        ("adaptive 3–20, Pocock", design(3, MAX, Spending::Pocock)),
        (
            "adaptive 3–20, O'Brien–Fleming",
            design(3, MAX, Spending::OBrienFleming),
        ),
        (
            "adaptive 3–20, Pocock, futility 0.1",
            futile(design(3, MAX, Spending::Pocock), 0.1),
        ),
        (
            "adaptive 3–20, Pocock, futility 0.2",
            futile(design(3, MAX, Spending::Pocock), 0.2),
        ),
        (
            "fixed 10 (the paper), Holm",
            design(10, 10, Spending::Pocock),
        ),
        ("fixed 20, Holm", design(MAX, MAX, Spending::Pocock)),
    ];
    println!(
        "{:<22} {:<38} {:>12} {:>14} {:>16} {:>10}",
        "scenario", "design", "seeds/study", "decided (all)", "any decided", "ms/study"
    );
    for (name, arms) in [
        ("paper's effects", paper.to_vec()),
        ("small effect", small),
        ("no difference", null),
    ] {
        for (label, d) in &designs {
            // The same studies for every design: one stream per scenario.
            let mut rng = ChaCha8Rng::seed_from_u64(0x5eed_5eed);
            let (mut seeds, mut decided, mut any, mut comparisons) = (0u64, 0u64, 0u64, 0u64);
            let mut per_arch: BTreeMap<String, u64> = BTreeMap::new();
            let t0 = std::time::Instant::now();
            for _ in 0..studies {
                let r = replay(d, &study(&arms, &mut rng));
                for (g, s) in &r.groups {
                    seeds += u64::from(s.seeds);
                    *per_arch.entry(g.clone()).or_default() += u64::from(s.seeds);
                }
                let k = r.comparisons.iter().filter(|s| s.decided.is_some()).count() as u64;
                decided += k;
                comparisons += r.comparisons.len() as u64;
                any += u64::from(k > 0);
            }
            let ms = t0.elapsed().as_secs_f64() * 1e3 / studies as f64;
            let n = studies as f64;
            println!(
                "{name:<22} {label:<38} {:>12.1} {:>13.1} % {:>15.1} % {ms:>10.2}",
                seeds as f64 / n,
                100.0 * decided as f64 / comparisons.max(1) as f64,
                100.0 * any as f64 / n
            );
            let per: BTreeMap<String, f64> = per_arch
                .into_iter()
                .map(|(g, s)| (g, s as f64 / n))
                .collect();
            println!(
                "{}",
                serde_json::json!({
                    "bench": "adaptive_seeds", "scenario": name, "design": label,
                    "studies": studies, "comparisons": comparisons / studies as u64,
                    "seeds_per_study": seeds as f64 / n,
                    "decided_share": decided as f64 / comparisons.max(1) as f64,
                    "any_decided_share": any as f64 / n,
                    "seeds_per_arch": per, "ms_per_study": ms,
                })
            );
        }
    }
}
