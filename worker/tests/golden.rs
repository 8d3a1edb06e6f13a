//! Replays the 40 golden episodes recorded from the authors' environment and compares every
//! step: agent, gripper, object positions, sizes and flags, and the true description set.

use groundlab_worker::episode::replay::{initial_world, parse_line, replay, RecordedEpisode};
use groundlab_worker::grammar::instant;

fn golden() -> Vec<(usize, RecordedEpisode)> {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../fixtures/golden_traces.jsonl"
    );
    let text = std::fs::read_to_string(path).expect("fixtures/golden_traces.jsonl");
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| (i + 1, parse_line(l, i + 1).unwrap()))
        .collect()
}

fn close(a: f64, b: f64) -> bool {
    a == b || (a - b).abs() <= 1e-12
}

#[test]
fn all_golden_episodes_replay_exactly() {
    let eps = golden();
    assert_eq!(eps.len(), 40);
    let mut steps = 0;
    for (line, rec) in &eps {
        let out = replay(rec, *line).unwrap();
        assert_eq!(out.steps.len(), rec.steps.len());
        for (got, want) in out.steps.iter().zip(&rec.steps) {
            let ctx = format!("episode {} t {}", rec.episode, want.t);
            let wa = want.agent.unwrap();
            assert!(
                close(got.agent[0], wa[0]) && close(got.agent[1], wa[1]),
                "{ctx}: agent {:?} vs {wa:?}",
                got.agent
            );
            assert_eq!(got.gripper, want.gripper.unwrap(), "{ctx}: gripper");
            for (i, (g, w)) in got
                .objects
                .iter()
                .zip(want.objects.as_ref().unwrap())
                .enumerate()
            {
                assert!(
                    close(g.x, w.x) && close(g.y, w.y),
                    "{ctx}: object {i} at ({}, {}) vs ({}, {})",
                    g.x,
                    g.y,
                    w.x,
                    w.y
                );
                assert!(
                    close(g.size, w.size),
                    "{ctx}: object {i} size {} vs {}",
                    g.size,
                    w.size
                );
                assert_eq!(
                    (g.grasped, g.grow, g.shake),
                    (w.grasped.unwrap(), w.grow.unwrap(), w.shake.unwrap()),
                    "{ctx}: object {i} flags (grasped, grow, shake)"
                );
            }
            let mut want_d = want.true_d.clone().unwrap();
            want_d.sort();
            if got.true_d != want_d {
                let missing: Vec<_> = want_d.iter().filter(|s| !got.true_d.contains(s)).collect();
                let extra: Vec<_> = got.true_d.iter().filter(|s| !want_d.contains(s)).collect();
                panic!("{ctx}: true descriptions differ\n missing {missing:?}\n extra {extra:?}");
            }
            steps += 1;
        }
    }
    assert_eq!(steps, 40 * 30);
}

/// The reset scene's instantaneous sentences: ours are the recorded full set restricted to
/// the helper families the temporal logic reads (docs/spec/LANGUAGE.md §6.3).
#[test]
fn initial_instantaneous_sets_match_on_the_families_we_keep() {
    let types: Vec<&str> = groundlab_worker::env::TYPE_NAMES.to_vec();
    let kept = |s: &str| {
        let w: Vec<&str> = s.split(' ').collect();
        let subj_ok = types.contains(&w[0]) || w[0] == "furniture";
        let of_form =
            w.len() == 4 && w[2] == "of" && w[3] != "thing" && !s.ends_with("living thing");
        let most_form = w.len() == 3 && w[2] == "most";
        let pred = ["grasp", "grow", "shake"].contains(&w[0]);
        pred || (subj_ok && (of_form || most_form))
    };
    for (line, rec) in golden() {
        let world = initial_world(&rec, line).unwrap();
        let ours = instant(&world).texts();
        let mut want: Vec<String> = rec
            .initial_instant
            .clone()
            .unwrap()
            .into_iter()
            .filter(|s| kept(s))
            .collect();
        want.sort();
        assert_eq!(ours, want, "episode {}", rec.episode);
    }
}
