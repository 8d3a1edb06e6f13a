//! The report's second step, pure: from the collected data to the numbers it reports — the
//! F1 of each configuration per test set and group, one Holm family of pairwise Welch
//! tests, the warnings, and which of the paper's comparisons this data can answer. No
//! database, no text formatting; unit-tested on data written by hand.

use super::collect::ReportData;
use crate::query::FinalRow;
use crate::stats::{self, Welch};
use crate::store::JobStatus;
use groundlab_shared::spec::{Arch, DescrCategory, TestSet};
use std::collections::{BTreeMap, BTreeSet};
use std::str::FromStr;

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
}

/// One of the paper's comparisons this data can answer: A against B on a set's group.
pub struct Comparison {
    pub set: String,
    pub group: String,
    pub a: String,
    pub b: String,
    /// The paper's claim.
    pub claim: &'static str,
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
}

pub fn arch_rank(label: &str) -> usize {
    let arch = label.split(' ').next().unwrap_or(label);
    Arch::from_str(arch)
        .ok()
        .and_then(|a| Arch::ALL.iter().position(|x| *x == a))
        .unwrap_or(usize::MAX)
}

pub fn group_rank(g: &str) -> (usize, String) {
    match DescrCategory::ALL.iter().position(|c| c.name() == g) {
        Some(i) => (i, String::new()),
        None => (10, g.to_string()),
    }
}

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

/// Labels configurations by architecture when each has one, else by arch and condition.
fn label_rows(rows: &[FinalRow]) -> BTreeMap<String, String> {
    let mut configs: BTreeMap<String, std::collections::BTreeSet<String>> = BTreeMap::new();
    let cfg = |r: &FinalRow| format!("{}/{}/{} lr {:e}", r.hidden, r.layers, r.heads, r.lr);
    for r in rows {
        configs.entry(r.arch.clone()).or_default().insert(cfg(r));
    }
    rows.iter()
        .map(|r| {
            let label = if configs[&r.arch].len() == 1 {
                r.arch.clone()
            } else {
                format!("{} {}", r.arch, cfg(r))
            };
            (r.job_id.clone(), label)
        })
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

pub fn analyse(d: &ReportData) -> Analysis {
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
    let comparisons = paper_comparisons(&data)
        .into_iter()
        .map(|(set, group, a, b, claim)| Comparison {
            set,
            group,
            a,
            b,
            claim,
        })
        .collect();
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
    }
}

impl Analysis {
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

/// The paper's comparisons that this data can answer: (set, group, a, b, why).
fn paper_comparisons(data: &Data) -> Vec<(String, String, String, String, &'static str)> {
    let has = |set: &str, c: &str| data.get(set).is_some_and(|m| m.contains_key(c));
    let mut out = Vec::new();
    let st = DescrCategory::SpatioTemporal.name().to_string();
    let random = TestSet::Random.name();
    let random = random.as_str();
    let mut push = |set: &str, group: String, a: &str, b: &str, why: &'static str| {
        if has(set, a) && has(set, b) {
            out.push((set.to_string(), group, a.to_string(), b.to_string(), why));
        }
    };
    push(
        random,
        st.clone(),
        "transformer_ut",
        "transformer_ut_wa",
        "paper: UT-WA is worse than UT on spatio-temporal (p = 2.38e-10)",
    );
    for s in ["3", "4", "5"] {
        for (x, y) in [
            ("transformer_ut_wa", "transformer_ut"),
            ("transformer_sft_wa", "transformer_sft"),
            ("transformer_tft_wa", "transformer_tft"),
        ] {
            push(
                s,
                s.to_string(),
                x,
                y,
                "paper: WA vs non-WA on systematic splits 3–5 (p < 1e-4)",
            );
        }
    }
    for x in ["transformer_ut", "transformer_tft"] {
        push(
            random,
            st.clone(),
            x,
            "transformer_sft",
            "paper: UT/TFT beat SFT on spatio-temporal",
        );
    }
    for x in ["transformer_ut", "transformer_tft"] {
        for y in ["lstm_flat", "lstm_factored"] {
            push(
                random,
                st.clone(),
                x,
                y,
                "paper: Transformers beat LSTMs on spatio-temporal",
            );
        }
    }
    out
}

#[cfg(test)]
mod tests;
