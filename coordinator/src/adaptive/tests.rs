//! Adaptive seeds on constructed data: where it stops, what it adds, the bound it never
//! passes, and the error rate it keeps.

use super::*;

const SET: &str = "random";
const ST: &str = "spatio-temporal";

fn design(min: u32, max: u32, step: u32, family: Family) -> Design {
    Design {
        min,
        max,
        step,
        family,
        spending: Spending::Pocock,
        alpha: 0.05,
        futility: None,
    }
}

/// Groups whose slot i scored `values[i]` on the random set's spatio-temporal group (all
/// slots given have ended).
fn runs(groups: &[(&str, &[f64])]) -> Runs {
    groups
        .iter()
        .map(|(g, xs)| {
            let slots = xs
                .iter()
                .enumerate()
                .map(|(i, &x)| {
                    let m = BTreeMap::from([((SET.to_string(), ST.to_string()), x)]);
                    (i as u32, Slot::Result(m))
                })
                .collect();
            (g.to_string(), slots)
        })
        .collect()
}

/// Values around `mean` with a fixed spread that does not look like a trend.
fn around(mean: f64, spread: f64, n: usize) -> Vec<f64> {
    const PATTERN: [f64; 7] = [0.3, -0.9, 0.6, -0.2, 1.0, -0.7, -0.1];
    (0..n).map(|i| mean + spread * PATTERN[i % 7]).collect()
}

#[test]
fn a_clear_difference_stops_every_group_at_min() {
    let d = design(3, 20, 1, Family::All);
    let r = replay(
        &d,
        &runs(&[("a", &around(0.9, 0.01, 20)), ("b", &around(0.5, 0.01, 20))]),
    );
    assert_eq!(r.next, Next::Done);
    assert_eq!(r.rounds, 1);
    assert_eq!(r.comparisons.len(), 1);
    let s = &r.comparisons[0];
    assert_eq!(s.decided, Some(0));
    let look = &s.looks[0];
    // Pocock-type spending at 3 of 20 seeds a side (fraction 0.15): α ln(1 + (e − 1) 0.15).
    let spent = 0.05 * (1.0 + (std::f64::consts::E - 1.0) * 0.15).ln();
    assert!((look.boundary_p.unwrap() - spent).abs() < 1e-6, "{look:?}");
    for g in ["a", "b"] {
        assert_eq!(r.groups[g].seeds, 3);
        assert_eq!(r.groups[g].stop, Stop::Decisive { round: 1 });
    }
    assert!(matches!(
        s.verdict(0.05),
        Verdict::Significant { a_greater: true }
    ));
}

#[test]
fn no_difference_adds_seeds_round_by_round_up_to_max_and_no_further() {
    let d = design(3, 8, 2, Family::All);
    let same = around(0.7, 0.05, 20);
    let mut other = same.clone();
    other.rotate_left(1);
    let all = runs(&[("a", &same), ("b", &other)]);
    let r = replay(&d, &all);
    assert_eq!(r.next, Next::Done);
    let s = &r.comparisons[0];
    assert_eq!(s.decided, None);
    // Looks at 3, 5, 7 and 8 seeds a side: 8 is the maximum, never passed.
    let ns: Vec<usize> = s
        .looks
        .iter()
        .map(|l| l.welch.as_ref().unwrap().n_a)
        .collect();
    assert_eq!(ns, [3, 5, 7, 8]);
    assert_eq!(r.rounds, 4);
    for g in ["a", "b"] {
        assert_eq!(r.groups[g].seeds, 8);
        assert_eq!(r.groups[g].stop, Stop::Max { undecided: 1 });
    }
    // The boundaries spend all of α (one comparison: all of 0.05) by the last look.
    let c: Vec<f64> = s
        .looks
        .iter()
        .map(|l| crate::sequential::norm_quantile(1.0 - l.boundary_p.unwrap() / 2.0))
        .collect();
    let info: Vec<f64> = s.looks.iter().map(|l| l.info).collect();
    let total = crate::sequential::crossing_probability(&c, &info);
    assert!((total - 0.05).abs() < 5e-4, "{total} {c:?}");
    assert!(matches!(s.verdict(0.05), Verdict::NotSignificant(_)));

    // With only the first 5 slots run, the replay asks for slots up to 7.
    let mut part = all.clone();
    for slots in part.values_mut() {
        slots.retain(|&k, _| k < 5);
    }
    let r = replay(&d, &part);
    assert_eq!(r.rounds, 2);
    assert_eq!(
        r.next,
        Next::Run(BTreeMap::from([("a".into(), 7), ("b".into(), 7)]))
    );
    assert!(r.groups.values().all(|g| g.stop == Stop::Running));
}

#[test]
fn only_the_groups_of_undecided_comparisons_get_more_seeds() {
    // a is far above b and c, which are alike: a–b and a–c are decided at once, b–c never.
    let d = design(3, 6, 1, Family::All);
    let b = around(0.6, 0.04, 20);
    let mut c = b.clone();
    c.rotate_left(2);
    let r = replay(
        &d,
        &runs(&[("a", &around(0.95, 0.005, 20)), ("b", &b), ("c", &c)]),
    );
    assert_eq!(r.next, Next::Done);
    assert_eq!(r.groups["a"].seeds, 3);
    assert_eq!(r.groups["a"].stop, Stop::Decisive { round: 1 });
    for g in ["b", "c"] {
        assert_eq!(r.groups[g].seeds, 6);
        assert_eq!(r.groups[g].stop, Stop::Max { undecided: 1 });
    }
    let bc = r
        .comparisons
        .iter()
        .find(|s| s.comparison.a == "b" && s.comparison.b == "c")
        .unwrap();
    assert_eq!(bc.looks.len(), 4);
    // a–b was looked at once: it was decided before b's seeds grew.
    assert!(r
        .comparisons
        .iter()
        .filter(|s| s.comparison.a == "a")
        .all(|s| s.looks.len() == 1));
}

#[test]
fn a_p_value_under_alpha_but_over_the_boundary_is_not_decisive_yet() {
    // One comparison; its first look's p lies between Pocock's first boundary and α.
    let d = design(3, 20, 1, Family::All);
    let a = [0.62, 0.70, 0.79, 0.75, 0.71, 0.80, 0.77, 0.69];
    let b = [0.45, 0.52, 0.58, 0.50, 0.55, 0.57, 0.49, 0.53];
    let r = replay(&d, &runs(&[("a", &a[..3]), ("b", &b[..3])]));
    let s = &r.comparisons[0];
    let look = &s.looks[0];
    let p = look.welch.as_ref().unwrap().p;
    let bound = look.boundary_p.unwrap();
    assert!(bound < p && p < 0.05, "p {p}, boundary {bound}");
    assert_eq!(s.decided, None);
    assert_eq!(
        r.next,
        Next::Run(BTreeMap::from([("a".into(), 4), ("b".into(), 4)]))
    );
}

/// One look at the maximum (min = max): the design is the fixed-sample Holm procedure, its
/// boundaries α / r exactly, and its decisions Holm's, also where a share passed on decides.
#[test]
fn with_one_look_the_design_is_holms_procedure() {
    let d = design(4, 4, 1, Family::All);
    let base = [0.50, 0.53, 0.47, 0.51];
    let noise = [0.02, -0.01, 0.03, -0.02];
    // Three test-set groups of one pair, shifted by different amounts.
    let shifts = [("g1", 0.10), ("g2", 0.044), ("g3", 0.01)];
    let mut rs: Runs = BTreeMap::new();
    for (g, add) in [("a", true), ("b", false)] {
        let slots = (0..4)
            .map(|i| {
                let m = shifts
                    .iter()
                    .map(|(grp, s)| {
                        let x = if add { base[i] + noise[i] + s } else { base[i] };
                        ((SET.to_string(), grp.to_string()), x)
                    })
                    .collect();
                (i as u32, Slot::Result(m))
            })
            .collect();
        rs.insert(g.to_string(), slots);
    }
    let r = replay(&d, &rs);
    assert_eq!(r.comparisons.len(), 3);
    let ps: Vec<Option<f64>> = r
        .comparisons
        .iter()
        .map(|s| Some(s.looks[0].welch.as_ref().unwrap().p))
        .collect();
    let holm = stats::holm(&ps);
    for (s, h) in r.comparisons.iter().zip(&holm) {
        assert_eq!(
            s.decided.is_some(),
            h.unwrap() < 0.05,
            "{:?} holm {h:?}",
            ps
        );
    }
    // The data exercise the step-down: one p over α/3 that Holm still rejects.
    let recycled = ps
        .iter()
        .zip(&holm)
        .any(|(p, h)| p.unwrap() > 0.05 / 3.0 && h.unwrap() < 0.05);
    assert!(recycled, "{ps:?}");
    assert!(r.comparisons.iter().any(|s| s.decided.is_none()), "{ps:?}");
}

#[test]
fn runs_without_a_result_count_as_ended_and_add_nothing() {
    let d = design(3, 4, 1, Family::All);
    let mut rs = runs(&[("a", &around(0.7, 0.05, 4)), ("b", &around(0.7, 0.05, 4))]);
    rs.get_mut("a").unwrap().insert(1, Slot::NoResult);
    let r = replay(&d, &rs);
    assert_eq!(r.next, Next::Done);
    assert_eq!(r.groups["a"].seeds, 4);
    assert_eq!(r.groups["a"].results, 3);
    let ns: Vec<(usize, usize)> = r.comparisons[0]
        .looks
        .iter()
        .map(|l| {
            let w = l.welch.as_ref().unwrap();
            (w.n_a, w.n_b)
        })
        .collect();
    assert_eq!(ns, [(2, 3), (3, 4)]);
}

#[test]
fn the_paper_family_takes_the_papers_comparisons_and_directions() {
    let d = design(3, 5, 1, Family::Paper);
    let r = replay(
        &d,
        &runs(&[
            ("transformer_ut", &around(0.9, 0.01, 5)),
            ("transformer_sft", &around(0.75, 0.01, 5)),
            ("lstm_flat", &around(0.80, 0.01, 5)),
            ("transformer_ut_wa", &around(0.6, 0.01, 5)),
        ]),
    );
    // UT vs UT-WA, UT vs SFT, UT vs LSTM-flat: SFT against LSTM is no claim of the paper.
    assert_eq!(r.comparisons.len(), 3, "{:?}", r.comparisons);
    assert!(r
        .comparisons
        .iter()
        .all(|s| s.comparison.a == "transformer_ut"));
    assert!(r
        .comparisons
        .iter()
        .all(|s| s.verdict(0.05) == Verdict::Reproduced));
    assert_eq!(r.groups["lstm_flat"].seeds, 3);
}

/// Under no difference at all, the chance that any comparison is ever declared
/// significant stays at α: 400 constructed studies of three alike groups (three
/// comparisons), 3 to 8 seeds, Pocock-type spending and Holm. Without the corrections the
/// same studies reject far more often.
/// A small deterministic generator (xorshift64*) of standard normals (Box–Muller).
fn normals(seed: u64) -> impl FnMut() -> f64 {
    let mut state = seed;
    let mut uniform = move || {
        state ^= state >> 12;
        state ^= state << 25;
        state ^= state >> 27;
        (state.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 11) as f64 / (1u64 << 53) as f64
    };
    move || {
        let (u, v) = (uniform().max(1e-300), uniform());
        (-2.0 * u.ln()).sqrt() * (2.0 * std::f64::consts::PI * v).cos()
    }
}

#[test]
fn the_familywise_error_stays_at_alpha_when_nothing_differs() {
    let mut normal = normals(0x9E37_79B9_7F4A_7C15);
    let d = design(3, 8, 1, Family::All);
    let studies = 400;
    let (mut corrected, mut naive) = (0, 0);
    for _ in 0..studies {
        let gs: Vec<Vec<f64>> = (0..3)
            .map(|_| (0..8).map(|_| 0.7 + 0.05 * normal()).collect())
            .collect();
        let r = replay(&d, &runs(&[("a", &gs[0]), ("b", &gs[1]), ("c", &gs[2])]));
        if r.comparisons.iter().any(|s| s.decided.is_some()) {
            corrected += 1;
        }
        // The uncorrected reading: any look of any comparison with p < α.
        if r.comparisons.iter().any(|s| {
            s.looks
                .iter()
                .any(|l| l.welch.as_ref().is_ok_and(|w| w.p < 0.05))
        }) {
            naive += 1;
        }
    }
    let rate = corrected as f64 / studies as f64;
    eprintln!(
        "familywise error {rate} corrected, {} naive",
        naive as f64 / studies as f64
    );
    // Binomial sd at 0.05 over 400 studies is 0.011: 0.05 + 3 sd.
    assert!(rate <= 0.083, "familywise error {rate}");
    assert!(naive as f64 / studies as f64 > 0.12, "naive {naive}");
}

fn with_futility(d: Design, gamma: f64) -> Design {
    Design {
        futility: Some(gamma),
        ..d
    }
}

#[test]
fn with_futility_a_comparison_going_nowhere_stops_before_max() {
    let same = around(0.7, 0.05, 20);
    let mut other = same.clone();
    other.rotate_left(1);
    let all = runs(&[("a", &same), ("b", &other)]);
    let d = with_futility(design(3, 8, 2, Family::All), 0.1);
    let r = replay(&d, &all);
    assert_eq!(r.next, Next::Done);
    let s = &r.comparisons[0];
    assert_eq!(s.decided, None);
    let k = s.futile.expect("dropped as futile");
    let look = &s.looks[k];
    // Its conditional power, recomputed from the look: z of its p, fraction n/2 over 8/2,
    // the fixed-sample critical value at the whole α.
    let w = look.welch.as_ref().unwrap();
    let t = look.info / 4.0;
    let c = crate::sequential::norm_quantile(0.975);
    let cp = crate::sequential::conditional_power(crate::sequential::z_of_p(w.p), t, c);
    assert!(
        (look.cp.unwrap() - cp).abs() < 1e-12 && cp < 0.1,
        "{look:?}"
    );
    // Every earlier look was above the level, and none after it was made.
    assert!(s.looks[..k].iter().all(|l| l.cp.unwrap() >= 0.1));
    assert_eq!(s.looks.len(), k + 1);
    for g in ["a", "b"] {
        let gs = &r.groups[g];
        assert!(gs.seeds < 8, "{gs:?}");
        assert_eq!(
            gs.stop,
            Stop::Futile {
                round: look.round,
                futile: 1,
                decided: 0
            }
        );
        assert_eq!(
            gs.why(),
            format!("its 1 comparison futile (round {})", look.round)
        );
    }
    assert!(d.describe().contains("below 0.1 is dropped as futile"));
    // The same runs without the rule grow to the maximum (the test above).
    let r = replay(&design(3, 8, 2, Family::All), &all);
    assert!(r.groups.values().all(|g| g.seeds == 8));

    // A clear difference is decided at the first look, the rule or not.
    let clear = runs(&[("a", &around(0.9, 0.01, 20)), ("b", &around(0.5, 0.01, 20))]);
    let r = replay(&d, &clear);
    assert_eq!(r.comparisons[0].decided, Some(0));
    assert_eq!(r.comparisons[0].futile, None);
    assert!(r
        .groups
        .values()
        .all(|g| g.stop == Stop::Decisive { round: 1 }));
}

/// A futile comparison asks for no seeds, but the others it shares a group with still do: a
/// group goes on while any of its comparisons is open.
#[test]
fn a_futile_comparison_does_not_stop_a_group_another_comparison_needs() {
    let d = with_futility(design(3, 10, 1, Family::All), 0.2);
    let base = around(0.7, 0.05, 20);
    let mut b = base.clone();
    b.rotate_left(2);
    // c sits a little above a and b: not decided at 3 seeds, promising.
    let c: Vec<f64> = base.iter().map(|x| x + 0.06).collect();
    let r = replay(&d, &runs(&[("a", &base), ("b", &b), ("c", &c)]));
    let ab = r
        .comparisons
        .iter()
        .find(|s| s.comparison.a == "a" && s.comparison.b == "b")
        .unwrap();
    assert!(ab.futile.is_some(), "{ab:?}");
    for s in &r.comparisons {
        assert!(s.decided.is_some() || s.futile.is_some(), "{s:?}");
    }
    // a and b went on past the look where their own comparison was dropped, for c's sake.
    let dropped_at = ab.looks[ab.futile.unwrap()].info * 2.0;
    let grew = r.groups["a"].seeds as f64 > dropped_at || r.groups["b"].seeds as f64 > dropped_at;
    assert!(grew, "{:?} {:?}", r.groups, ab.looks);
}

/// The rule removes chances to reject and nothing else: over studies where nothing differs
/// the familywise error stays at α and fewer seeds are run; over studies with a real
/// difference of 1.5 sd the rule decides nearly as often as without it.
#[test]
fn futility_keeps_the_error_at_alpha_and_saves_seeds_for_a_little_power() {
    let mut normal = normals(0x2545_F491_4F6C_DD1D);
    let plain = design(3, 12, 1, Family::All);
    let rule = with_futility(plain, 0.1);
    let studies = 300;
    let (mut err, mut err_plain, mut seeds, mut seeds_plain) = (0, 0, 0u32, 0u32);
    let (mut power, mut power_plain) = (0, 0);
    for _ in 0..studies {
        let null: Vec<Vec<f64>> = (0..2)
            .map(|_| (0..12).map(|_| 0.7 + 0.05 * normal()).collect())
            .collect();
        let data = runs(&[("a", &null[0]), ("b", &null[1])]);
        let (r, rp) = (replay(&rule, &data), replay(&plain, &data));
        err += usize::from(r.comparisons[0].decided.is_some());
        err_plain += usize::from(rp.comparisons[0].decided.is_some());
        seeds += r.seeds().values().sum::<u32>();
        seeds_plain += rp.seeds().values().sum::<u32>();
        let a: Vec<f64> = (0..12).map(|_| 0.775 + 0.05 * normal()).collect();
        let b: Vec<f64> = (0..12).map(|_| 0.7 + 0.05 * normal()).collect();
        let data = runs(&[("a", &a), ("b", &b)]);
        power += usize::from(replay(&rule, &data).comparisons[0].decided.is_some());
        power_plain += usize::from(replay(&plain, &data).comparisons[0].decided.is_some());
    }
    let n = studies as f64;
    let (rate, rate_plain) = (err as f64 / n, err_plain as f64 / n);
    let saved = 1.0 - seeds as f64 / seeds_plain as f64;
    let (pw, pw_plain) = (power as f64 / n, power_plain as f64 / n);
    eprintln!(
        "error {rate} (without the rule {rate_plain}); seeds saved under H0 {saved:.3}; power {pw} (without {pw_plain})"
    );
    assert!(err <= err_plain, "non-binding: never more rejections");
    // Binomial sd at 0.05 over 300 studies is 0.0126: 0.05 + 3 sd.
    assert!(rate <= 0.088, "{rate}");
    assert!(saved > 0.2, "seeds saved under H0: {saved}");
    assert!(
        pw >= pw_plain - 0.15 && pw_plain > 0.5,
        "power {pw} vs {pw_plain}"
    );
}
