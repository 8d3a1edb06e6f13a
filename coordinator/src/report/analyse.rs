//! The report's second step, pure: from the collected data to the numbers it reports — the
//! F1 of each configuration per test set and group, one Holm family of pairwise Welch
//! tests, the warnings, and which of the paper's comparisons this data can answer. No
//! database, no text formatting; unit-tested on data written by hand.

use super::collect::ReportData;
use crate::query::FinalRow;
use crate::stats::{self, Welch};
use crate::store::JobStatus;
use crate::verdict::{self, Verdict};
use groundlab_shared::spec::{DescrCategory, TestSet};
use std::collections::{BTreeMap, BTreeSet};

/// Test set → configuration → group → the final F1 of each run.
pub type Data = BTreeMap<String, BTreeMap<String, BTreeMap<String, Vec<f64>>>>;

/// One pairwise test: configurations `a` and `b` on a test set's group.
pub struct Test {
    pub set: String,
    pub group: String,
    pub a: String,
    pub b: String,
    pub result: Result<Welch, stats::Undefined>,
    /// Holm-adjusted over every test of the report.
    pub p_holm: Option<f64>,
    /// A against B at the report's α (no claim: A > B, A < B, …).
    pub verdict: Verdict,
}

/// One of the paper's comparisons this data can answer: A against B on a set's group.
pub struct Comparison {
    /// Which pair, where, and what the paper found.
    pub paper: crate::claims::PaperComparison,
    /// The decision on these data.
    pub verdict: Verdict,
}

/// A comparison reads as the paper's: `c.set`, `c.a`, `c.claim`, `c.direction`.
impl std::ops::Deref for Comparison {
    type Target = crate::claims::PaperComparison;
    fn deref(&self) -> &Self::Target {
        &self.paper
    }
}

/// A configuration against the always-true predictor on one test set's group.
pub struct ChanceCheck {
    pub set: String,
    pub config: String,
    pub group: String,
    pub mean: f64,
    pub chance: f64,
    pub n: usize,
    /// One-sided p of the one-sample t-test of the runs' F1 against the chance F1
    /// (mean > chance), or why there is none.
    pub p_above: Result<f64, stats::Undefined>,
}

/// What the report shows, as numbers.
pub struct Analysis {
    pub data: Data,
    /// Test sets in the report's order (random, systematic, obs, hard negatives).
    pub sets: Vec<String>,
    /// The systematic split's test sets (`1`…`5`), which share one figure.
    pub systematic: Vec<String>,
    pub runs: usize,
    pub tests: Vec<Test>,
    pub warnings: Vec<String>,
    pub comparisons: Vec<Comparison>,
    /// Every configuration's groups against the chance level, where it is known.
    pub chance: Vec<ChanceCheck>,
    /// The significance level of every verdict.
    pub alpha: f64,
    /// Runs that collapsed, of all runs.
    pub collapsed_runs: usize,
    /// Per configuration, the training loss by step: mean ± sd over its runs.
    pub loss_curves: Vec<(String, Curve)>,
    /// (steps, batch size, jobs) of the runs.
    pub budgets: Vec<(i64, i64, i64)>,
    /// Per configuration, the random split's F1 (mean over its groups) at each evaluation,
    /// mean ± sd over runs; empty unless some configuration was evaluated more than once.
    pub f1_curves: Vec<(String, Curve)>,
    /// A sweep with adaptive seeds: its design and its rounds, replayed. The comparisons
    /// that decided the seeds take their verdicts from it.
    pub seeds: Option<(crate::adaptive::Design, crate::adaptive::Replay)>,
}

/// (step, mean, sd over runs — 0 for one run) points.
pub type Curve = Vec<(f64, f64, f64)>;

/// Config label → step → one value per run, as curves.
fn curves_of(m: BTreeMap<String, BTreeMap<i64, Vec<f64>>>) -> Vec<(String, Curve)> {
    let mut out: Vec<(String, Curve)> = m
        .into_iter()
        .map(|(c, steps)| {
            let pts = steps
                .into_iter()
                .map(|(s, xs)| {
                    let q = crate::query::summarize(&xs);
                    (s as f64, q.mean, q.sd.unwrap_or(0.0))
                })
                .collect();
            (c, pts)
        })
        .collect();
    out.sort_by_key(|(c, _)| (arch_rank(c), c.clone()));
    out
}

pub use crate::claims::{arch_rank, group_rank};

/// Where a test set goes in the report: random, the systematic sets, new observations,
/// then the hard-negative controls in the same order; names this build does not know last.
pub fn set_rank(s: &str) -> (usize, String) {
    fn rank(t: &TestSet) -> usize {
        match t {
            TestSet::Random => 0,
            TestSet::Systematic(_) => 10,
            TestSet::Obs => 20,
            TestSet::Hard(base) => 100 + rank(base),
        }
    }
    (s.parse().map_or(1000, |t| rank(&t)), s.to_string())
}

pub fn set_title(s: &str) -> String {
    match s.parse::<TestSet>() {
        Ok(TestSet::Random) => "Random split: held-out descriptions".into(),
        Ok(TestSet::Obs) => "New observations (training descriptions, fresh traces)".into(),
        Ok(TestSet::Hard(base)) => format!("Hard negatives on test set {base}"),
        Ok(TestSet::Systematic(k)) => format!("Systematic split, test set {k}"),
        Err(_) => format!("Test set {s}"),
    }
}

/// Each job's configuration label ([`crate::query::config_labels`]).
fn label_rows(rows: &[FinalRow]) -> BTreeMap<String, String> {
    let key = |r: &FinalRow| (r.arch.clone(), r.hidden, r.layers, r.heads, r.lr.to_bits());
    let labels = crate::query::config_labels(rows.iter().map(key));
    rows.iter()
        .map(|r| (r.job_id.clone(), labels[&key(r)].clone()))
        .collect()
}

/// The configurations of a test set's data, in the report's order.
pub fn configs(m: &BTreeMap<String, BTreeMap<String, Vec<f64>>>) -> Vec<&String> {
    let mut configs: Vec<&String> = m.keys().collect();
    configs.sort_by_key(|c| (arch_rank(c), c.to_string()));
    configs
}

/// The groups (categories, or systematic sets) of a test set's data, in the report's order.
pub fn groups(m: &BTreeMap<String, BTreeMap<String, Vec<f64>>>) -> Vec<String> {
    let mut groups: Vec<String> = m.values().flat_map(|g| g.keys().cloned()).collect();
    groups.sort_by_key(|g| group_rank(g));
    groups.dedup();
    groups
}

/// The analysis at significance level `alpha` (every verdict and chance check uses it).
pub fn analyse(d: &ReportData, alpha: f64) -> Analysis {
    let labels = label_rows(&d.rows);
    let mut data: Data = BTreeMap::new();
    let mut collapsed: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    for r in &d.rows {
        let l = labels[&r.job_id].clone();
        data.entry(r.test_set.clone())
            .or_default()
            .entry(l.clone())
            .or_default()
            .entry(r.category.clone())
            .or_default()
            .push(r.f1);
        if r.status == JobStatus::Collapsed.as_str() {
            collapsed.entry(l).or_default().insert(r.job_id.clone());
        }
    }
    let mut sets: Vec<String> = data.keys().cloned().collect();
    sets.sort_by_key(|s| set_rank(s));
    let systematic = sets
        .iter()
        .filter(|s| matches!(s.parse(), Ok(TestSet::Systematic(_))))
        .cloned()
        .collect();

    // Pairwise tests, one Holm family.
    let mut tests = Vec::new();
    for set in &sets {
        let m = &data[set];
        let configs = configs(m);
        for g in &groups(m) {
            for i in 0..configs.len() {
                for j in i + 1..configs.len() {
                    let (Some(x), Some(y)) = (m[configs[i]].get(g), m[configs[j]].get(g)) else {
                        continue;
                    };
                    tests.push(Test {
                        set: set.clone(),
                        group: g.clone(),
                        a: configs[i].clone(),
                        b: configs[j].clone(),
                        result: stats::welch(x, y),
                        p_holm: None,
                        verdict: Verdict::NotTestable(String::new()),
                    });
                }
            }
        }
    }
    let adj = stats::holm(
        &tests
            .iter()
            .map(|t| t.result.as_ref().ok().map(|w| w.p))
            .collect::<Vec<_>>(),
    );
    for (t, p) in tests.iter_mut().zip(adj) {
        t.p_holm = p;
        t.verdict = verdict::judge(&t.result, p, None, alpha);
    }

    let mut warnings = Vec::new();
    for set in &sets {
        for (c, groups) in &data[set] {
            let n = groups.values().map(Vec::len).max().unwrap_or(0);
            if n < 5 {
                warnings.push(format!(
                    "{c} on {set}: n = {n} < 5 runs; tests have little power"
                ));
            }
        }
    }
    warnings.sort();
    warnings.dedup();
    for (c, jobs) in &collapsed {
        warnings.push(format!("{c}: {} run(s) collapsed (predict no positive on any test description; counted as F1 0)", jobs.len()));
    }
    let find = |set: &str, g: &str, x: &str, y: &str| {
        tests.iter().find(|t| {
            t.set == set && t.group == g && ((t.a == x && t.b == y) || (t.a == y && t.b == x))
        })
    };
    let has = |set: &str, c: &str| data.get(set).is_some_and(|m| m.contains_key(c));
    let mut comparisons: Vec<Comparison> = crate::claims::paper_comparisons(has)
        .into_iter()
        .filter_map(|paper| {
            let t = find(&paper.set, &paper.group, &paper.a, &paper.b)?;
            // The test may hold the pair the other way round: the claim is about A − B.
            let flipped = t.a != paper.a;
            let result = t.result.clone().map(|w| if flipped { flip(&w) } else { w });
            let verdict = verdict::judge(&result, t.p_holm, paper.direction, alpha);
            Some(Comparison { paper, verdict })
        })
        .collect();
    let mut chance = Vec::new();
    for set in &sets {
        let Some(levels) = d.chance.get(set) else {
            continue;
        };
        for (config, gs) in &data[set] {
            let mut low = Vec::new();
            for (g, xs) in gs {
                let Some(&c) = levels.get(g) else { continue };
                let mean = stats::mean(xs);
                chance.push(ChanceCheck {
                    set: set.clone(),
                    config: config.clone(),
                    group: g.clone(),
                    mean,
                    chance: c,
                    n: xs.len(),
                    p_above: stats::one_sample(xs, c).map(|(_, _, _, p)| p),
                });
                if mean <= c {
                    low.push((g.clone(), mean, c));
                }
            }
            if !low.is_empty() {
                low.sort_by_key(|(g, _, _)| group_rank(g));
                let parts: Vec<String> = low
                    .iter()
                    .map(|(g, m, c)| format!("{g} {m:.3} ≤ {c:.3}"))
                    .collect();
                warnings.push(format!(
                    "{config} on {set}: mean F1 at or below the chance level (the F1 of answering true to every pair) in {}",
                    parts.join(", ")
                ));
            }
        }
    }
    let seeds = d
        .seeds
        .as_ref()
        .map(|(design, runs)| (*design, crate::adaptive::replay(design, runs)));
    if let Some((design, r)) = &seeds {
        sequential_verdicts(design, r, &mut tests, &mut comparisons);
    }
    let collapsed_runs = collapsed.values().map(BTreeSet::len).sum();
    let mut losses: BTreeMap<String, BTreeMap<i64, Vec<f64>>> = BTreeMap::new();
    for p in &d.curves {
        if let Some(l) = labels.get(&p.job_id) {
            losses
                .entry(l.clone())
                .or_default()
                .entry(p.step)
                .or_default()
                .push(p.loss);
        }
    }
    // The random split's categories, averaged per run and evaluation.
    let random = TestSet::Random.name();
    let mut per_run: BTreeMap<(String, i64), Vec<f64>> = BTreeMap::new();
    for p in d.evals.iter().filter(|p| p.test_set == random) {
        if DescrCategory::ALL.iter().any(|c| c.name() == p.category) {
            per_run
                .entry((p.job_id.clone(), p.step))
                .or_default()
                .push(p.f1);
        }
    }
    let mut f1s: BTreeMap<String, BTreeMap<i64, Vec<f64>>> = BTreeMap::new();
    for ((job, step), xs) in per_run {
        if let Some(l) = labels.get(&job) {
            f1s.entry(l.clone())
                .or_default()
                .entry(step)
                .or_default()
                .push(stats::mean(&xs));
        }
    }
    let f1_curves = if f1s.values().any(|s| s.len() > 1) {
        curves_of(f1s)
    } else {
        Vec::new()
    };
    let runs = d
        .rows
        .iter()
        .map(|r| &r.job_id)
        .collect::<BTreeSet<_>>()
        .len();
    Analysis {
        data,
        sets,
        systematic,
        runs,
        tests,
        warnings,
        comparisons,
        chance,
        alpha,
        collapsed_runs,
        loss_curves: curves_of(losses),
        f1_curves,
        budgets: d.budgets.clone(),
        seeds,
    }
}

/// The tests and paper comparisons that decided adaptive seeds take the sequential
/// decision; their fixed-sample Holm p is dropped (it does not hold for seeds added until
/// a test is decisive: the report shows each look's p and boundary instead).
fn sequential_verdicts(
    design: &crate::adaptive::Design,
    r: &crate::adaptive::Replay,
    tests: &mut [Test],
    comparisons: &mut [Comparison],
) {
    let find = |set: &str, g: &str, x: &str, y: &str| {
        r.comparisons.iter().find(|s| {
            let c = &s.comparison;
            c.set == set && c.group == g && ((c.a == x && c.b == y) || (c.a == y && c.b == x))
        })
    };
    for t in tests.iter_mut() {
        if let Some(s) = find(&t.set, &t.group, &t.a, &t.b) {
            // A pairwise test has no claim: A > B, A < B or not significant.
            t.verdict = oriented(s, &t.a, None).verdict(design.alpha);
            t.p_holm = None;
        }
    }
    for c in comparisons.iter_mut() {
        if let Some(s) = find(&c.set, &c.group, &c.a, &c.b) {
            c.verdict = oriented(s, &c.a, c.direction).verdict(design.alpha);
        }
    }
}

/// `s` read as `a` against the other, judged against `claim`.
fn oriented(
    s: &crate::adaptive::Sequential,
    a: &str,
    claim: Option<verdict::Claim>,
) -> crate::adaptive::Sequential {
    let mut s = s.clone();
    if s.comparison.a != a {
        std::mem::swap(&mut s.comparison.a, &mut s.comparison.b);
        for l in &mut s.looks {
            l.welch = l.welch.clone().map(|w| flip(&w));
        }
        s.last = s.last.clone().map(|w| flip(&w));
    }
    s.comparison.claim = claim;
    s
}

/// `w` with its groups swapped (B against A).
fn flip(w: &Welch) -> Welch {
    Welch {
        n_a: w.n_b,
        n_b: w.n_a,
        mean_a: w.mean_b,
        mean_b: w.mean_a,
        sd_a: w.sd_b,
        sd_b: w.sd_a,
        diff: -w.diff,
        t: -w.t,
        df: w.df,
        p: w.p,
        ci95: (-w.ci95.1, -w.ci95.0),
        hedges_g: w.hedges_g.clone().map(|g| -g),
    }
}

impl Analysis {
    /// The report's opening: a few sentences built from the numbers — what beat chance and
    /// what did not, how the paper's comparisons came out, collapsed runs and why they are
    /// likely, and the budget the paper's numbers need.
    pub fn summary(&self) -> Vec<String> {
        let mut out = Vec::new();
        let alpha = self.alpha;
        for set in &self.sets {
            let checks: Vec<&ChanceCheck> = self.chance.iter().filter(|c| &c.set == set).collect();
            if checks.is_empty() || self.systematic.contains(set) {
                continue;
            }
            let mut configs: Vec<&String> = checks.iter().map(|c| &c.config).collect();
            configs.sort_by_key(|c| (arch_rank(c), c.to_string()));
            configs.dedup();
            let mut beat = Vec::new();
            let mut unsure = Vec::new();
            let mut below = Vec::new();
            for c in configs {
                let mine: Vec<&&ChanceCheck> = checks.iter().filter(|x| &x.config == c).collect();
                let low: Vec<String> = mine
                    .iter()
                    .filter(|x| x.mean <= x.chance)
                    .map(|x| format!("{} ({:.3} ≤ {:.3})", x.group, x.mean, x.chance))
                    .collect();
                let worst_p = mine
                    .iter()
                    .map(|x| x.p_above.as_ref().copied().unwrap_or(1.0))
                    .fold(0.0, f64::max);
                let n = mine.iter().map(|x| x.n).min().unwrap_or(0);
                if !low.is_empty() {
                    below.push(format!("{c} on {}", low.join(", ")));
                } else if worst_p < alpha {
                    beat.push(format!("{c} (one-sided p ≤ {worst_p:.2e}, n = {n})"));
                } else {
                    unsure.push(format!("{c} (n = {n}; largest one-sided p {worst_p:.3})"));
                }
            }
            let title = set_title(set);
            if !beat.is_empty() {
                out.push(format!(
                    "{title}: {} beat the always-true predictor in every group (one-sample t-tests of the runs' F1 against its F1, α = {alpha}).",
                    beat.join("; ")
                ));
            }
            if !unsure.is_empty() {
                out.push(format!(
                    "{title}: {} score above the always-true predictor in every group by their means, but not significantly at this n.",
                    unsure.join("; ")
                ));
            }
            if !below.is_empty() {
                out.push(format!(
                    "{title}: at or below the chance level — {}.",
                    below.join("; ")
                ));
            }
        }
        if self.comparisons.is_empty() {
            out.push(
                "None of the paper's comparisons apply to the architectures and test sets here."
                    .into(),
            );
        } else {
            let count =
                |f: fn(&Verdict) -> bool| self.comparisons.iter().filter(|c| f(&c.verdict)).count();
            let rep = count(|v| matches!(v, Verdict::Reproduced));
            let opp = count(|v| matches!(v, Verdict::Opposite));
            let ns = count(|v| matches!(v, Verdict::NotSignificant(_)));
            let sig = count(|v| matches!(v, Verdict::Significant { .. }));
            let nt = count(|v| matches!(v, Verdict::NotTestable(_)));
            let mut s = format!(
                "The paper's comparisons that these architectures and test sets allow ({}): {rep} reproduced, {opp} opposite, {ns} not significant, {nt} not testable",
                self.comparisons.len()
            );
            if sig > 0 {
                s.push_str(&format!(
                    ", {sig} significant where the paper gives no direction"
                ));
            }
            s.push('.');
            let powers: Vec<&verdict::Power> = self
                .comparisons
                .iter()
                .filter_map(|c| match &c.verdict {
                    Verdict::NotSignificant(p) => Some(p),
                    _ => None,
                })
                .collect();
            if let Some(best) = powers
                .iter()
                .map(|p| p.power)
                .filter(|p| p.is_finite())
                .reduce(f64::max)
            {
                let most = powers.iter().filter_map(|p| p.n_for_80).max();
                s.push_str(&format!(
                    " The non-significant ones had power ≤ {best:.2} to detect the paper's effects{}.",
                    most.map(|n| format!("; 80 % power would need up to n ≈ {n} runs per group at the observed spread"))
                        .unwrap_or_default()
                ));
            }
            if nt == self.comparisons.len() {
                s.push_str(" None is testable here: each group needs n ≥ 2 runs with some spread.");
            }
            out.push(s);
        }
        if self.collapsed_runs > 0 {
            out.push(format!(
                "{} of {} runs collapsed: they predict no positive on any test description and count as F1 0. {}",
                self.collapsed_runs,
                self.runs,
                crate::query::COLLAPSE_HINT
            ));
        }
        let ours: Vec<String> = self
            .budgets
            .iter()
            .map(|(s, b, n)| {
                let share = (*s as f64 * *b as f64) / (150_000.0 * 512.0) * 100.0;
                format!(
                    "{s} steps × {b} ({share:.2} % of the paper's pairs{})",
                    if self.budgets.len() > 1 {
                        format!(", {n} runs")
                    } else {
                        String::new()
                    }
                )
            })
            .collect();
        out.push(format!(
            "The paper's numbers come from 150,000 steps × 512 pairs per run and 10 seeds{}; runs on a smaller budget say what learns, not whether the paper's numbers hold.",
            if ours.is_empty() {
                String::new()
            } else {
                format!("; these runs had {}", ours.join("; "))
            }
        ));
        out
    }

    /// The test of `x` against `y` (either way round) on a set's group.
    pub fn find(&self, set: &str, g: &str, x: &str, y: &str) -> Option<&Test> {
        self.tests.iter().find(|t| {
            t.set == set && t.group == g && ((t.a == x && t.b == y) || (t.a == y && t.b == x))
        })
    }

    /// Every run's F1 on a set's group, pooled over the configurations of `archs`.
    pub fn pooled(&self, set: &str, archs: &[&str], g: &str) -> Vec<f64> {
        self.data
            .get(set)
            .map(|m| {
                m.iter()
                    .filter(|(c, _)| archs.iter().any(|a| c.split(' ').next() == Some(*a)))
                    .filter_map(|(_, gs)| gs.get(g))
                    .flatten()
                    .copied()
                    .collect()
            })
            .unwrap_or_default()
    }

    /// Mean F1 of configuration `x` minus that of `y` on systematic set `set` as a whole.
    pub fn set_delta(&self, set: &str, x: &str, y: &str) -> Option<f64> {
        let get = |c: &str| {
            self.data
                .get(set)
                .and_then(|m| m.get(c))
                .and_then(|g| g.get(set))
                .map(|v| stats::mean(v))
        };
        Some(get(x)? - get(y)?)
    }
}

#[cfg(test)]
mod tests;
