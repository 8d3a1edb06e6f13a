//! Episodes per second on one thread: scripted bot + environment + language (instantaneous
//! grammar and temporal logic every step, labels at the end), per scenario and mixed.
//!
//! `cargo bench -p groundlab-worker --bench episodes [-- N]` (N episodes per row; default 20000).

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

use groundlab_shared::spec::Scenario;
use groundlab_worker::env::World;
use groundlab_worker::episode::bot::{play, BotConfig};
use groundlab_worker::grammar::{instant, Temporal};
use groundlab_worker::rng::{Seeded, Source};
use std::hint::black_box;
use std::time::Instant;

fn main() {
    groundlab_worker::alloc::keep_freed_memory();
    let n: u64 = std::env::args()
        .skip(1)
        .find_map(|a| a.parse().ok())
        .unwrap_or(20_000);
    let cfg = BotConfig::default();
    println!("episodes per row: {n}; T = {}; one thread", cfg.length);
    println!(
        "{:<28} {:>12} {:>14} {:>12}",
        "row", "episodes/s", "µs/episode", "µs/step"
    );
    let steps = (cfg.length - 1) as f64;
    let row = |name: &str, f: &mut dyn FnMut(u64) -> usize| {
        for s in 0..(n / 20).max(1) {
            black_box(f(s));
        }
        let t0 = Instant::now();
        let mut acc = 0usize;
        for s in 0..n {
            acc = acc.wrapping_add(f(s));
        }
        black_box(acc);
        let dt = t0.elapsed().as_secs_f64();
        println!(
            "{:<28} {:>12.0} {:>14.2} {:>12.3}",
            name,
            n as f64 / dt,
            dt / n as f64 * 1e6,
            dt / n as f64 / steps * 1e6
        );
    };
    row("mixed (bot+env+language)", &mut |s| {
        play(1, s, None, &cfg).labels.count()
    });
    for sc in Scenario::ALL {
        row(&format!("{} only", sc.name()), &mut |s| {
            play(2, s, Some(sc), &cfg).labels.count()
        });
    }
    // The language alone, on random-action worlds: the cost of one step's evaluation.
    row("env + language, random acts", &mut |s| {
        let mut rng = Seeded::new(3, s);
        let mut w = World::random(&mut rng);
        let mut tl = Temporal::new(&instant(&w));
        for _ in 0..cfg.length - 1 {
            let a = [
                rng.range(-1.0, 1.0),
                rng.range(-1.0, 1.0),
                rng.range(-1.0, 1.0),
            ];
            w.step(a, &mut rng);
            tl.step(&instant(&w));
        }
        tl.true_descriptions().count()
    });
    row("env only, random acts", &mut |s| {
        let mut rng = Seeded::new(3, s);
        let mut w = World::random(&mut rng);
        for _ in 0..cfg.length - 1 {
            let a = [
                rng.range(-1.0, 1.0),
                rng.range(-1.0, 1.0),
                rng.range(-1.0, 1.0),
            ];
            w.step(a, &mut rng);
        }
        w.objects.iter().filter(|o| o.grasped).count()
    });
}
