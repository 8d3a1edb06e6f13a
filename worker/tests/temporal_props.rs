//! Property tests of the temporal logic over bot episodes and random-action episodes.

use groundlab_worker::env::World;
use groundlab_worker::grammar::sentence::Sentence;
use groundlab_worker::grammar::{descriptions, DBits, Labeller};
use groundlab_worker::rng::{Seeded, Source};
use proptest::prelude::*;

/// Replays `actions` from a random scene, returning TRUE_t ∩ D for t = 1..
fn run(seed: u64, actions: &[[f64; 3]]) -> Vec<DBits> {
    let mut rng = Seeded::new(seed, 0);
    let mut w = World::random(&mut rng);
    let mut l = Labeller::new(&w);
    actions
        .iter()
        .map(|&a| {
            w.step(a, &mut rng);
            l.observe(&w);
            l.true_descriptions()
        })
        .collect()
}

fn bot_run(seed: u64) -> Vec<DBits> {
    let mut sets = Vec::new();
    groundlab_worker::episode::bot::play_with(seed, 0, None, &Default::default(), |_, l| {
        sets.push(l.true_descriptions())
    });
    sets
}

fn unprefixed(s: &Sentence) -> String {
    Sentence { was: false, ..*s }.text()
}

fn check(sets: &[DBits]) -> Result<(), TestCaseError> {
    let d = descriptions();
    let mut seen = std::collections::HashSet::new();
    let mut was_seen = DBits::default();
    for (t, set) in sets.iter().enumerate() {
        for id in set.ones() {
            let s = d.get(id as u16).sentence;
            if s.was {
                let present = unprefixed(&s);
                prop_assert!(
                    seen.contains(&present),
                    "step {}: `{}` before `{present}` was ever true",
                    t + 1,
                    d.get(id as u16).text
                );
            }
        }
        // Past predicates are never removed.
        for id in was_seen.ones() {
            prop_assert!(
                set.get(id),
                "step {}: `{}` disappeared",
                t + 1,
                d.get(id as u16).text
            );
        }
        for id in set.ones() {
            let s = d.get(id as u16).sentence;
            if s.was {
                was_seen.set(id);
            }
            seen.insert(d.get(id as u16).text.clone());
        }
    }
    Ok(())
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 200, ..ProptestConfig::default() })]

    #[test]
    fn was_follows_its_present_form_on_random_actions(
        seed in any::<u64>(),
        actions in proptest::collection::vec(
            (-1.5f64..1.5, -1.5f64..1.5, prop_oneof![Just(-1.0), Just(1.0)]).prop_map(|(x, y, g)| [x, y, g]),
            1..40),
    ) {
        check(&run(seed, &actions))?;
    }

    #[test]
    fn was_follows_its_present_form_on_bot_episodes(seed in any::<u64>()) {
        check(&bot_run(seed))?;
    }

    /// A present predicate sentence `P …` without past references is true exactly when the
    /// scene makes it true now, e.g. `grasp thing` iff something is held.
    #[test]
    fn present_predicates_track_the_scene(seed in any::<u64>(), n in 1usize..30) {
        let mut rng = Seeded::new(seed, 1);
        let mut w = World::random(&mut rng);
        let mut l = Labeller::new(&w);
        let d = descriptions();
        let id = |s: &str| d.id(s).unwrap() as usize;
        for _ in 0..n {
            let a = [rng.range(-1.0, 1.0), rng.range(-1.0, 1.0), if rng.bernoulli(0.7) { 1.0 } else { -1.0 }];
            w.step(a, &mut rng);
            l.observe(&w);
            let set = l.true_descriptions();
            prop_assert_eq!(set.get(id("grasp thing")), w.objects.iter().any(|o| o.grasped));
            prop_assert_eq!(set.get(id("shake thing")), w.objects.iter().any(|o| o.shake));
            prop_assert_eq!(set.get(id("grow thing")), w.objects.iter().any(|o| o.grow));
            for o in &w.objects {
                if o.grasped {
                    let s = format!("grasp {} {}", o.colour, o.kind);
                    prop_assert!(set.get(id(&s)), "{} missing", s);
                }
            }
        }
    }
}
