//! The analysis on data written by hand: no database, no files.

use super::*;

/// A final-evaluation row of job `job` (architecture `arch`) on `set`/`category`.
fn row(job: &str, arch: &str, set: &str, category: &str, f1: f64, status: &str) -> FinalRow {
    FinalRow {
        job_id: job.into(),
        sweep: "s".into(),
        arch: arch.into(),
        hidden: 64,
        layers: 1,
        heads: 4,
        lr: 1e-4,
        split: "random".into(),
        seed_slot: 0,
        condition: 0,
        status: status.into(),
        test_set: set.into(),
        category: category.into(),
        f1,
    }
}

/// UT and LSTM, `n` seeds each, on the random split's spatio-temporal and basic groups.
fn two_archs(n: usize, ut: &[f64], lstm: &[f64]) -> ReportData {
    let mut rows = Vec::new();
    for k in 0..n {
        for (arch, xs) in [("transformer_ut", ut), ("lstm_flat", lstm)] {
            let job = format!("{arch}-{k}");
            rows.push(row(
                &job,
                arch,
                "random",
                "spatio-temporal",
                xs[k],
                "completed",
            ));
            rows.push(row(&job, arch, "random", "basic", 0.5, "completed"));
        }
    }
    ReportData {
        rows,
        ..Default::default()
    }
}

#[test]
fn one_holm_family_over_every_pairwise_test() {
    let d = two_archs(
        5,
        &[0.9, 0.88, 0.91, 0.87, 0.9],
        &[0.6, 0.62, 0.58, 0.61, 0.6],
    );
    let a = analyse(&d, 0.05);
    assert_eq!(a.runs, 10);
    assert_eq!(a.sets, ["random"]);
    // One test per group (basic, spatio-temporal), each UT against LSTM.
    assert_eq!(a.tests.len(), 2);
    let st = a
        .find("random", "spatio-temporal", "lstm_flat", "transformer_ut")
        .expect("either order finds it");
    let w = st.result.as_ref().unwrap();
    assert_eq!((w.n_a, w.n_b), (5, 5));
    // The basic group has zero variance in both: undefined, left out of the family, so
    // Holm over one p-value is the p-value itself.
    let basic = a
        .find("random", "basic", "transformer_ut", "lstm_flat")
        .unwrap();
    assert!(basic.result.is_err());
    assert_eq!(st.p_holm, Some(w.p));
    assert!(a.warnings.is_empty(), "{:?}", a.warnings);
}

#[test]
fn holm_adjusts_each_p_value_upwards_across_sets() {
    let mut d = two_archs(5, &[0.9, 0.8, 0.91, 0.7, 0.9], &[0.6, 0.7, 0.58, 0.75, 0.6]);
    // The same runs also on new observations, so the family has two defined tests.
    let obs: Vec<FinalRow> = d
        .rows
        .iter()
        .filter(|r| r.category == "spatio-temporal")
        .map(|r| FinalRow {
            test_set: "obs".into(),
            f1: r.f1 * 0.9,
            ..r.clone()
        })
        .collect();
    d.rows.extend(obs);
    let a = analyse(&d, 0.05);
    assert_eq!(a.sets, ["random", "obs"], "the report's order");
    let defined: Vec<&Test> = a.tests.iter().filter(|t| t.result.is_ok()).collect();
    assert_eq!(defined.len(), 2);
    for t in defined {
        let p = t.result.as_ref().unwrap().p;
        assert!(t.p_holm.unwrap() >= p && t.p_holm.unwrap() <= 1.0);
    }
}

#[test]
fn warnings_name_small_groups_and_collapsed_runs() {
    let mut d = two_archs(2, &[0.9, 0.8], &[0.0, 0.6]);
    for r in d.rows.iter_mut().filter(|r| r.job_id == "lstm_flat-0") {
        r.status = "collapsed".into();
    }
    let a = analyse(&d, 0.05);
    assert!(a
        .warnings
        .contains(&"lstm_flat on random: n = 2 < 5 runs; tests have little power".to_string()));
    assert!(a
        .warnings
        .iter()
        .any(|w| w.starts_with("lstm_flat: 1 run(s) collapsed")));
}

#[test]
fn only_the_papers_comparisons_this_data_can_answer() {
    let a = analyse(&two_archs(5, &[0.9; 5], &[0.6; 5]), 0.05);
    let claims: Vec<(&str, &str, &str)> = a
        .comparisons
        .iter()
        .map(|c| (c.a.as_str(), c.b.as_str(), c.claim))
        .collect();
    assert_eq!(
        claims,
        [(
            "transformer_ut",
            "lstm_flat",
            "paper: Transformers beat LSTMs on spatio-temporal"
        )]
    );
    let none = analyse(
        &ReportData {
            rows: vec![row("j", "lstm_flat", "random", "basic", 0.5, "completed")],
            ..Default::default()
        },
        0.05,
    );
    assert!(none.comparisons.is_empty());
}

#[test]
fn configurations_are_labelled_by_condition_only_where_an_arch_has_several() {
    let mut d = two_archs(1, &[0.9], &[0.6]);
    let mut wide = row(
        "ut-wide",
        "transformer_ut",
        "random",
        "basic",
        0.7,
        "completed",
    );
    wide.hidden = 256;
    d.rows.push(wide);
    let a = analyse(&d, 0.05);
    let labels: Vec<&String> = a.data["random"].keys().collect();
    assert!(labels.contains(&&"lstm_flat".to_string()), "{labels:?}");
    assert!(
        labels.contains(&&"transformer_ut 256/1/4 lr 1e-4".to_string()),
        "{labels:?}"
    );
    assert_eq!(a.pooled("random", &["transformer_ut"], "basic").len(), 2);
}

#[test]
fn the_papers_comparisons_get_verdicts_and_the_summary_says_them() {
    let ut = [0.9, 0.88, 0.91, 0.87, 0.9];
    let lstm = [0.6, 0.62, 0.58, 0.61, 0.6];
    let a = analyse(&two_archs(5, &ut, &lstm), 0.05);
    assert_eq!(a.comparisons.len(), 1);
    assert_eq!(a.comparisons[0].verdict, Verdict::Reproduced);
    // The other way round: the paper's direction is not ours.
    let b = analyse(&two_archs(5, &lstm, &ut), 0.05);
    assert_eq!(b.comparisons[0].verdict, Verdict::Opposite);
    let s = b.summary().join("\n");
    assert!(
        s.contains("(1): 0 reproduced, 1 opposite, 0 not significant, 0 not testable"),
        "{s}"
    );
    // Two runs a side that overlap: not significant, with the power for the paper's +0.09.
    let c = analyse(&two_archs(2, &[0.30, 0.36], &[0.33, 0.28]), 0.05);
    match &c.comparisons[0].verdict {
        Verdict::NotSignificant(p) => {
            assert!(p.effect_is_papers && (p.effect - 0.09).abs() < 1e-12);
            assert!(p.power < 0.5 && p.n_for_80.is_some(), "{p:?}");
        }
        v => panic!("{v:?}"),
    }
    let s = c.summary().join("\n");
    assert!(
        s.contains("1 not significant") && s.contains("power ≤ 0."),
        "{s}"
    );
    // One run a side: not testable, and the summary says why.
    let d = analyse(&two_archs(1, &[0.3], &[0.2]), 0.05);
    assert!(matches!(d.comparisons[0].verdict, Verdict::NotTestable(_)));
    assert!(d.summary().join("\n").contains("None is testable here"));
    // α is the caller's: the same data at α = 1e-30 are not significant.
    let strict = analyse(&two_archs(5, &ut, &lstm), 1e-30);
    assert!(matches!(
        strict.comparisons[0].verdict,
        Verdict::NotSignificant(_)
    ));
}

#[test]
fn groups_at_or_below_chance_are_flagged_and_the_summary_says_what_beat_it() {
    let mut d = two_archs(3, &[0.9, 0.88, 0.91], &[0.10, 0.12, 0.11]);
    d.chance = BTreeMap::from([(
        "random".to_string(),
        BTreeMap::from([
            ("basic".to_string(), 0.18),
            ("spatio-temporal".to_string(), 0.16),
        ]),
    )]);
    // basic is 0.5 for every run of both (two_archs): above 0.18, but zero variance.
    let a = analyse(&d, 0.05);
    assert!(
        a.warnings.iter().any(|w| w.starts_with(
            "lstm_flat on random: mean F1 at or below the chance level (the F1 of answering true to every pair) in spatio-temporal 0.110 ≤ 0.160"
        )),
        "{:?}",
        a.warnings
    );
    let s = a.summary().join("\n");
    assert!(
        s.contains("at or below the chance level — lstm_flat on spatio-temporal (0.110 ≤ 0.160)"),
        "{s}"
    );
    // UT's basic runs have no spread: above chance by the mean, no test.
    assert!(s.contains("transformer_ut (n = 3"), "{s}");
    assert!(s.contains("150,000 steps × 512"), "{s}");
    let mut d2 = two_archs(2, &[0.3, 0.4], &[0.2, 0.1]);
    d2.budgets = vec![(3000, 64, 4)];
    let s = analyse(&d2, 0.05).summary().join("\n");
    assert!(
        s.contains("these runs had 3000 steps × 64 (0.25 % of the paper's pairs)"),
        "{s}"
    );
}

/// A sweep with adaptive seeds: the comparison that decided the seeds takes the sequential
/// verdict, not the fixed-sample one, and its fixed-sample Holm p is dropped.
#[test]
fn adaptive_seeds_give_the_comparisons_their_sequential_verdicts() {
    use crate::adaptive::{Design, Family, Next, Slot};
    let ut = [0.66, 0.70, 0.79];
    let lstm = [0.50, 0.52, 0.58];
    let mut d = two_archs(3, &ut, &lstm);
    let mut runs: crate::adaptive::Runs = BTreeMap::new();
    for (arch, xs) in [("transformer_ut", &ut), ("lstm_flat", &lstm)] {
        let slots = xs
            .iter()
            .enumerate()
            .map(|(k, &x)| {
                let m = BTreeMap::from([
                    (("random".to_string(), "spatio-temporal".to_string()), x),
                    (("random".to_string(), "basic".to_string()), 0.5),
                ]);
                (k as u32, Slot::Result(m))
            })
            .collect();
        runs.insert(arch.to_string(), slots);
    }
    let design = Design {
        min: 3,
        max: 10,
        step: 1,
        family: Family::Paper,
        spending: crate::sequential::Spending::Pocock,
        alpha: 0.05,
        futility: None,
    };
    // Fixed-sample: significant in the paper's direction.
    let fixed = analyse(&d, 0.05);
    assert_eq!(fixed.comparisons.len(), 1);
    assert_eq!(fixed.comparisons[0].verdict, Verdict::Reproduced);
    let p = fixed.tests.iter().find_map(|t| t.p_holm).unwrap();
    d.seeds = Some((design, runs));
    let a = analyse(&d, 0.05);
    let (_, r) = a.seeds.as_ref().unwrap();
    let bound = r.comparisons[0].looks[0].boundary_p.unwrap();
    // Pocock-type spending by 3 of 10 seeds a side spends 0.0208 of 0.05: p is over it.
    assert!(bound < p && p < 0.05, "p {p} boundary {bound}");
    assert_eq!(
        r.next,
        Next::Run(BTreeMap::from([
            ("lstm_flat".into(), 4),
            ("transformer_ut".into(), 4)
        ]))
    );
    assert!(matches!(
        a.comparisons[0].verdict,
        Verdict::NotSignificant(_)
    ));
    let st = a
        .find("random", "spatio-temporal", "transformer_ut", "lstm_flat")
        .unwrap();
    assert_eq!(st.p_holm, None);
    assert!(matches!(st.verdict, Verdict::NotSignificant(_)));
    // The summary counts the sequential verdict.
    assert!(
        a.summary().iter().any(|l| l.contains("0 reproduced")),
        "{:?}",
        a.summary()
    );
}
