//! The promotion rules on hand-worked examples.

use super::*;

fn cfg(method: Method, rungs: &[usize], keep: f64) -> PruneConfig {
    PruneConfig {
        method,
        rungs: rungs.to_vec(),
        keep,
        metric: Metric::MeanCategoryF1,
        test_size: 100,
        within: vec![Within::Arch],
        evidence: None,
    }
}

/// `configs` configurations of `seeds` seeds each, in group `g{i % groups}`; job ids
/// `c{config}s{seed}`.
fn jobs(configs: usize, seeds: usize, groups: usize) -> Vec<PrunedJob> {
    let mut v = Vec::new();
    for c in 0..configs {
        for s in 0..seeds {
            v.push(PrunedJob {
                id: format!("c{c}s{s}"),
                config_key: format!("key{c}"),
                config_label: format!("c{c}"),
                group_key: format!("g{}", c % groups),
                chance_loss: std::f64::consts::LN_2,
            });
        }
    }
    v
}

fn promoted(d: &[Decision]) -> Vec<String> {
    d.iter()
        .filter(|d| d.promoted)
        .map(|d| d.config.clone())
        .collect()
}

fn report(p: &mut Pruner, job: &str, rung: usize, v: f64) -> Vec<String> {
    assert!(p.record(job, rung, v, v));
    promoted(&p.decide())
}

#[test]
fn asha_promotes_the_top_third_as_soon_as_a_configuration_enters_it() {
    let mut p = Pruner::new(cfg(Method::Asha, &[10, 30], 0.33), &jobs(9, 1, 1));
    assert_eq!(p.next("c0s0"), Next::Rung(10));
    // ⌊1/3⌋ = ⌊2/3⌋ = 0: nothing yet; at 3 reports the best of them goes on.
    assert!(report(&mut p, "c0s0", 10, 0.5).is_empty());
    assert_eq!(p.next("c0s0"), Next::Wait);
    assert!(report(&mut p, "c1s0", 10, 0.9).is_empty());
    assert_eq!(report(&mut p, "c2s0", 10, 0.1), ["c1"]);
    assert_eq!(p.next("c1s0"), Next::Rung(30));
    // A new best enters the top 1 of 4: promoted too (c1 stays promoted: ASHA never
    // takes a promotion back).
    assert_eq!(report(&mut p, "c3s0", 10, 0.95), ["c3"]);
    assert!(report(&mut p, "c4s0", 10, 0.2).is_empty());
    // 6 reports: the top 2 are c3 and c1, both promoted already.
    assert!(report(&mut p, "c5s0", 10, 0.3).is_empty());
    // 7: the top 2 are c3 and c6.
    assert_eq!(report(&mut p, "c6s0", 10, 0.92), ["c6"]);
    assert!(report(&mut p, "c7s0", 10, 0.0).is_empty());
    // 9: the top 3 are c3, c6, c1: all promoted; the rung is complete.
    assert!(report(&mut p, "c8s0", 10, 0.6).is_empty());
    // Rung 30: 1 and 2 reports promote nothing; the third completes the cohort of 3.
    assert!(report(&mut p, "c1s0", 30, 0.7).is_empty());
    assert!(report(&mut p, "c3s0", 30, 0.8).is_empty());
    let d = p.decide();
    assert!(d.is_empty());
    assert!(p.record("c6s0", 30, 0.75, 0.75));
    let d = p.decide();
    assert_eq!(promoted(&d), ["c3"]);
    assert_eq!(
        (d[0].rung, d[0].rank, d[0].cohort, d[0].quota, d[0].score),
        (30, 1, 3, 1, 0.8)
    );
    assert_eq!(p.next("c3s0"), Next::End);
    assert_eq!(p.next("c6s0"), Next::Wait);
    // The sweep ends: the six stopped at rung 10 and the two at rung 30, with their ranks.
    let mut stopped: Vec<(String, usize, usize)> = p
        .stopped()
        .into_iter()
        .map(|d| (d.config, d.rung, d.rank))
        .collect();
    stopped.sort();
    assert_eq!(
        stopped,
        [
            ("c0".into(), 10, 5),
            ("c1".into(), 30, 3),
            ("c2".into(), 10, 8),
            ("c4".into(), 10, 7),
            ("c5".into(), 10, 6),
            ("c6".into(), 30, 2),
            ("c7".into(), 10, 9),
            ("c8".into(), 10, 4),
        ]
    );
    let mut waiting: Vec<&str> = p.waiting().collect();
    waiting.sort();
    assert_eq!(waiting.len(), 8);
}

#[test]
fn a_complete_cohort_promotes_its_best_even_when_the_quota_is_zero() {
    let mut p = Pruner::new(cfg(Method::Asha, &[10], 1.0 / 3.0), &jobs(2, 1, 1));
    assert!(report(&mut p, "c0s0", 10, 0.4).is_empty());
    // ⌊2/3⌋ = 0, but nothing else can arrive: the better one trains to the end.
    assert_eq!(report(&mut p, "c1s0", 10, 0.6), ["c1"]);
    assert_eq!(p.next("c1s0"), Next::End);
}

#[test]
fn the_seeds_of_a_configuration_are_judged_together_by_their_mean() {
    let mut p = Pruner::new(cfg(Method::Asha, &[10], 0.5), &jobs(2, 2, 1));
    // c0: 0.9 and 0.1 (mean 0.5); c1: 0.6 and 0.6. Nothing is decided on part of a
    // configuration's seeds.
    assert!(report(&mut p, "c0s0", 10, 0.9).is_empty());
    assert!(report(&mut p, "c1s0", 10, 0.6).is_empty());
    assert!(report(&mut p, "c0s1", 10, 0.1).is_empty());
    // c0 alone reported: ⌊1 · 0.5⌋ = 0. c1 completes the cohort: ⌊2 · 0.5⌋ = 1, c1.
    assert_eq!(report(&mut p, "c1s1", 10, 0.6), ["c1"]);
    assert_eq!(p.next("c1s0"), Next::End);
    assert_eq!(p.next("c1s1"), Next::End);
    assert_eq!(p.next("c0s1"), Next::Wait);
}

#[test]
fn the_median_rule_promotes_what_reaches_the_median_so_far_and_revisits() {
    let mut p = Pruner::new(cfg(Method::Median, &[10], 0.0), &jobs(6, 1, 1));
    assert_eq!(report(&mut p, "c0s0", 10, 0.5), ["c0"]);
    // Median of {0.5, 0.3} is 0.4.
    assert!(report(&mut p, "c1s0", 10, 0.3).is_empty());
    assert_eq!(report(&mut p, "c2s0", 10, 0.7), ["c2"]);
    assert!(report(&mut p, "c3s0", 10, 0.1).is_empty());
    // {0.05, 0.1, 0.3, 0.5, 0.7}: the median falls to 0.3, and c1 goes on after all.
    assert_eq!(report(&mut p, "c4s0", 10, 0.05), ["c1"]);
    assert!(report(&mut p, "c5s0", 10, 0.02).is_empty());
}

#[test]
fn a_loss_is_better_lower_and_groups_are_ranked_apart() {
    let mut c = cfg(Method::Asha, &[10], 0.5);
    c.metric = Metric::Loss;
    // Four configurations in two groups (c0, c2 in g0; c1, c3 in g1).
    let mut p = Pruner::new(c, &jobs(4, 1, 2));
    assert!(report(&mut p, "c0s0", 10, 0.30).is_empty());
    assert!(report(&mut p, "c1s0", 10, 0.90).is_empty());
    let d = {
        p.record("c2s0", 10, 0.20, 0.20);
        p.decide()
    };
    assert_eq!(promoted(&d), ["c2"]);
    assert_eq!(d[0].score, 0.20, "the store keeps the loss itself");
    // g1's best is worse than anything in g0, and still goes on.
    assert_eq!(report(&mut p, "c3s0", 10, 0.95), ["c1"]);
}

#[test]
fn a_configuration_that_drops_out_leaves_the_cohort_complete() {
    let mut p = Pruner::new(cfg(Method::Asha, &[10], 1.0 / 3.0), &jobs(3, 1, 1));
    assert!(report(&mut p, "c0s0", 10, 0.4).is_empty());
    assert!(report(&mut p, "c1s0", 10, 0.5).is_empty());
    // c2 fails before the rung: the two others are all there will be.
    p.job_out("c2s0");
    assert_eq!(promoted(&p.decide()), ["c1"]);
}

#[test]
fn restored_promotions_are_kept_and_reports_of_other_rungs_ignored() {
    let mut p = Pruner::new(cfg(Method::Asha, &[10, 20], 1.0 / 3.0), &jobs(3, 1, 1));
    for (j, v) in [("c0s0", 0.1), ("c1s0", 0.2), ("c2s0", 0.3)] {
        assert!(p.record(j, 10, v, v));
    }
    // An earlier run promoted c0 (with fewer configurations, or another rule).
    p.restore_promotion("c0", 10);
    assert!(
        !p.record("c0s0", 15, 0.9, 0.9),
        "15 is not a rung of this grid"
    );
    assert_eq!(p.next("c0s0"), Next::Rung(20));
    assert_eq!(promoted(&p.decide()), ["c2"]);
}

#[test]
fn keep_reads_a_rounded_third_as_a_third() {
    let q = |keep: f64, n: usize| cfg(Method::Asha, &[1], keep).quota(n);
    assert_eq!((q(0.33, 3), q(0.33, 9), q(0.33, 2)), (1, 3, 0));
    assert_eq!((q(0.25, 4), q(0.25, 7)), (1, 1));
    assert_eq!((q(0.4, 5), q(0.4, 2)), (2, 0));
    assert_eq!((q(0.5, 3), q(1.0, 3)), (1, 3));
    let c = cfg(Method::Asha, &[5, 20], 1.0 / 3.0);
    assert_eq!(c.expected_survivors(9), [9, 3, 1]);
    assert_eq!(c.expected_survivors(2), [2, 1, 1]);
    assert_eq!(
        cfg(Method::Median, &[5, 20], 0.0).expected_survivors(5),
        [5, 3, 2]
    );
}

/// Every seed of configurations `c{i}` reports `scores[i]` at rung `rung`, with a training
/// loss that has left chance (0.5 + 0.01 · seed, against ln 2); the decisions after the
/// last report.
fn report_all(p: &mut Pruner, rung: usize, scores: &[&[f64]]) -> Vec<Decision> {
    report_losses(p, rung, scores, |_, s| 0.5 + 0.01 * s as f64)
}

/// [`report_all`] with the training loss of seed `s` of configuration `c` given by `loss`
/// (`None` in `loss`'s place: the metric is the loss).
fn report_losses(
    p: &mut Pruner,
    rung: usize,
    scores: &[&[f64]],
    loss: impl Fn(usize, usize) -> f64,
) -> Vec<Decision> {
    let mut d = Vec::new();
    for (c, seeds) in scores.iter().enumerate() {
        for (s, &v) in seeds.iter().enumerate() {
            assert!(p.record(&format!("c{c}s{s}"), rung, v, loss(c, s)));
            d.extend(p.decide());
        }
    }
    d
}

// Three configurations of three seeds at one rung, a third kept: c0 leads, c1 overlaps it
// (mean 0.49 against 0.50, sd 0.02 each: t = 0.61, df = 4, one-sided p = 0.29), c2 is far
// below (0.11).
const CLOSE: [&[f64]; 3] = [
    &[0.50, 0.52, 0.48],
    &[0.49, 0.51, 0.47],
    &[0.10, 0.12, 0.11],
];

#[test]
fn with_evidence_a_configuration_the_seeds_do_not_show_worse_goes_on_as_a_tie() {
    let mut c = cfg(Method::Asha, &[10], 1.0 / 3.0);
    c.evidence = Some(0.05);
    let mut p = Pruner::new(c, &jobs(3, 3, 1));
    let d = report_all(&mut p, 10, &CLOSE);
    assert_eq!(promoted(&d), ["c0", "c1"]);
    let tie = &d[1];
    assert!(tie.tie() && !d[0].tie());
    assert_eq!(
        (tie.rank, tie.quota, tie.bar.as_deref()),
        (2, 1, Some("c0"))
    );
    let p1 = tie.p_worse.unwrap();
    assert!((p1 - 0.2862).abs() < 1e-3, "one-sided Welch p {p1}");
    assert_eq!(
        (d[0].bar.clone(), d[0].p_worse),
        (None, None),
        "inside the top: no test"
    );
    assert_eq!(p.next("c1s0"), Next::End);
    assert_eq!(p.next("c2s0"), Next::Wait);
    // c2 stops, on evidence: its test against c0 is stored with it.
    let s = p.stopped();
    assert_eq!(s.len(), 1);
    assert_eq!(
        (s[0].config.as_str(), s[0].bar.as_deref()),
        ("c2", Some("c0"))
    );
    assert!(s[0].p_worse.unwrap() < 1e-3 && s[0].evidence == Some(0.05));
}

#[test]
fn without_evidence_the_rank_decides_and_the_test_is_still_stored() {
    let mut p = Pruner::new(cfg(Method::Asha, &[10], 1.0 / 3.0), &jobs(3, 3, 1));
    assert_eq!(promoted(&report_all(&mut p, 10, &CLOSE)), ["c0"]);
    let mut s = p.stopped();
    s.sort_by(|a, b| a.config.cmp(&b.config));
    let got: Vec<(&str, bool)> = s
        .iter()
        .map(|d| (d.config.as_str(), d.p_worse.unwrap() < 0.05))
        .collect();
    // c1 stopped on rank alone (p 0.29): the report says so; c2's stop is borne out.
    assert_eq!(got, [("c1", false), ("c2", true)]);
    assert!(s
        .iter()
        .all(|d| d.evidence.is_none() && d.bar.as_deref() == Some("c0")));
}

#[test]
fn with_evidence_nothing_stops_where_no_test_can_be_made() {
    let mut c = cfg(Method::Asha, &[10, 20], 1.0 / 3.0);
    c.evidence = Some(0.05);
    // Every seed still at an F1 of 0 (all at chance): no variance, no test, no stop.
    let mut p = Pruner::new(c.clone(), &jobs(3, 2, 1));
    let d = report_all(&mut p, 10, &[&[0.0, 0.0], &[0.0, 0.0], &[0.0, 0.0]]);
    assert_eq!(promoted(&d), ["c0", "c1", "c2"]);
    assert!(d[1].tie() && d[1].p_worse.is_none() && d[1].bar.as_deref() == Some("c0"));
    assert_eq!(p.next("c2s1"), Next::Rung(20));
    // Before a cohort is complete its top may be empty (⌊2/3⌋ = 0): nothing to test
    // against, so nothing goes on as a tie either.
    let mut p = Pruner::new(c, &jobs(3, 2, 1));
    let d = report_all(&mut p, 10, &[&[0.5, 0.4], &[0.5, 0.4]]);
    assert!(d.is_empty(), "{d:?}");
}

#[test]
fn with_evidence_a_loss_is_tested_the_right_way_round() {
    let mut c = cfg(Method::Asha, &[10], 0.5);
    c.metric = Metric::Loss;
    c.evidence = Some(0.05);
    let mut p = Pruner::new(c, &jobs(2, 3, 1));
    // c1's loss is clearly higher: worse, so it stops; its score is kept as a loss.
    const LOSSES: [&[f64]; 2] = [&[0.60, 0.61, 0.59], &[0.69, 0.70, 0.695]];
    let d = report_losses(&mut p, 10, &LOSSES, |c, s| LOSSES[c][s]);
    assert_eq!(promoted(&d), ["c0"]);
    let s = p.stopped();
    assert_eq!(s[0].config, "c1");
    assert!((s[0].score - 0.695).abs() < 1e-12);
    assert!(s[0].p_worse.unwrap() < 0.01, "{:?}", s[0].p_worse);
    // The other way round, the better one would not be "worse" at all.
    let mut c = cfg(Method::Asha, &[10], 0.5);
    c.metric = Metric::Loss;
    let mut p = Pruner::new(c, &jobs(2, 3, 1));
    report_losses(&mut p, 10, &[LOSSES[1], LOSSES[0]], |c, s| LOSSES[1 - c][s]);
    assert_eq!(p.stopped()[0].config, "c0");
    assert!(p.stopped()[0].p_worse.unwrap() < 0.01);
}

#[test]
fn with_evidence_nothing_stops_against_a_bar_that_has_learned_nothing() {
    // The F1s say c2 is worse (p < 0.001), but every training loss is still above ln 2:
    // no configuration has learned anything, and the rank says only how near chance each
    // sits. With evidence c2 goes on; without, it stops and the report can say why that
    // stop means little.
    let at_chance = |_: usize, s: usize| 0.694 + 0.001 * s as f64;
    for evidence in [Some(0.05), None] {
        let mut c = cfg(Method::Asha, &[10], 1.0 / 3.0);
        c.evidence = evidence;
        let mut p = Pruner::new(c, &jobs(3, 3, 1));
        let d = report_losses(&mut p, 10, &CLOSE, at_chance);
        let went_on = promoted(&d);
        let stopped: Vec<String> = p.stopped().into_iter().map(|d| d.config).collect();
        if evidence.is_some() {
            assert_eq!(
                (went_on, stopped.len()),
                (vec!["c0".into(), "c1".into(), "c2".into()], 0)
            );
            let c2 = d.iter().find(|d| d.config == "c2").unwrap();
            assert!(c2.tie() && c2.p_worse.unwrap() < 1e-3);
            assert!(c2.bar_p_learned.unwrap() > 0.5, "{:?}", c2.bar_p_learned);
        } else {
            assert_eq!(
                (went_on, stopped),
                (vec!["c0".into()], vec!["c1".into(), "c2".into()])
            );
        }
    }
    // Once the bar's loss is below ln 2, the same F1s stop c2.
    let mut c = cfg(Method::Asha, &[10], 1.0 / 3.0);
    c.evidence = Some(0.05);
    let mut p = Pruner::new(c, &jobs(3, 3, 1));
    let d = report_losses(&mut p, 10, &CLOSE, |_, s| 0.60 + 0.001 * s as f64);
    assert_eq!(promoted(&d), ["c0", "c1"]);
    assert!(d[1].bar_p_learned.unwrap() < 1e-3);
}

#[test]
fn the_constant_predictors_loss_is_the_entropy_of_the_labels() {
    assert!((chance_loss(0.5) - std::f64::consts::LN_2).abs() < 1e-15);
    // p = 0.1 (the paper's): −0.1 ln 0.1 − 0.9 ln 0.9.
    assert!((chance_loss(0.1) - 0.325_082_973_391_448_2).abs() < 1e-12);
    assert_eq!((chance_loss(0.0), chance_loss(1.0)), (0.0, 0.0));
}
