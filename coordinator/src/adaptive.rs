//! Adaptive seeds: a stage that retrains chosen configurations runs seeds in rounds, and
//! after each round tests its comparisons again; a group (configuration) gets more seeds
//! only while one of its comparisons is undecided, and never more than `max`. Pure: the
//! decisions are a function of the runs' results, so the sweep, a resumed sweep and the
//! report all *replay* the same rounds from what the store holds.
//!
//! The sequential testing is corrected for twice over (docs/adaptive-seeds.md):
//! - **Across looks**, each comparison is a group-sequential test with Lan–DeMets α-spending
//!   ([`crate::sequential`]; Lan & DeMets, Biometrika 70, 1983): its information after a
//!   look is 1 / (1/n_a + 1/n_b), its fraction that over the information at `max` seeds a
//!   side, and a final look (both groups at `max`) spends all that is left. Its Welch
//!   p-value is compared with the nominal level of the boundary (the "significance level"
//!   approach, Jennison & Turnbull 2000, §3.8, for a t statistic).
//! - **Across comparisons**, Holm's procedure in its graphical form, which holds for group
//!   sequential tests (Maurer & Bretz, "Multiple testing in group sequential trials using
//!   graphical approaches", Stat. Biopharm. Res. 5, 2013): each comparison starts with
//!   α / m; when one is rejected its share passes in equal parts to those not rejected,
//!   whose latest looks are judged again at their larger level.
//!
//! With `futility = γ` a comparison also stops asking for seeds once its conditional power
//! under the current trend ([`crate::sequential::conditional_power`]) falls below γ: the
//! chance, if the effect stays at the size its seeds estimate now, that the test at `max`
//! seeds a side would reject. The rule is non-binding — a futile comparison is still judged
//! at every look and may still be decided (when another's share of α passes to it) — so it
//! can only remove chances to reject, and the familywise error stays at most α. It spends
//! power instead: an effect that is real but small at the first looks may be dropped.

use crate::claims::{self, arch_rank, group_rank};
use crate::sequential::{boundaries_at, conditional_power, nominal_p, z_of_p, Spending};
use crate::stats::{self, Undefined, Welch};
use crate::verdict::{self, Claim, Verdict};
use std::collections::{BTreeMap, BTreeSet};

/// Which comparisons decide the seeds.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Family {
    /// The paper's comparisons that the stage's architectures and test sets allow.
    Paper,
    /// Every pair of configurations on every test set's group.
    All,
}

impl Family {
    pub fn name(self) -> &'static str {
        match self {
            Family::Paper => "paper",
            Family::All => "all",
        }
    }
}

/// A grid's `[seeds] adaptive = { … }`, validated.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Design {
    /// Seeds every group runs first (≥ 2: a t-test needs two runs a side).
    pub min: u32,
    /// Seeds no group passes.
    pub max: u32,
    /// Seeds added to an undecided group per round.
    pub step: u32,
    pub family: Family,
    pub spending: Spending,
    /// The familywise level the comparisons are decided at.
    pub alpha: f64,
    /// Conditional power under which an undecided comparison stops asking for seeds (`None`:
    /// every undecided comparison grows to `max`).
    pub futility: Option<f64>,
}

impl Design {
    /// The design in one line, as the dry run and the report state it.
    pub fn describe(&self) -> String {
        format!(
            "adaptive seeds: {} to {} per configuration, {} more per round while a comparison is undecided ({} comparisons; {} α-spending, Holm across comparisons, α = {})",
            self.min,
            self.max,
            self.step,
            self.family.name(),
            match self.spending {
                Spending::Pocock => "Pocock-type",
                Spending::OBrienFleming => "O'Brien–Fleming-type",
            },
            self.alpha
        ) + &match self.futility {
            Some(f) => format!(
                "; a comparison whose conditional power at the maximum falls below {f} is dropped as futile"
            ),
            None => String::new(),
        }
    }
}

/// A seed slot of a group, as the store knows it.
#[derive(Clone, Debug, PartialEq)]
pub enum Slot {
    /// Not run yet, or running.
    Waiting,
    /// Ended without a result (an error after its retries): it adds nothing.
    NoResult,
    /// Its final F1 per (test set, group).
    Result(BTreeMap<(String, String), f64>),
}

/// Group label → seed slot → what is known; a slot not listed is [`Slot::Waiting`].
pub type Runs = BTreeMap<String, BTreeMap<u32, Slot>>;

/// One comparison the seeds are decided by: A against B on a test set's group.
#[derive(Clone, Debug, PartialEq)]
pub struct Comparison {
    pub set: String,
    pub group: String,
    pub a: String,
    pub b: String,
    /// The paper's claim, in words (empty for `all`).
    pub why: String,
    /// What the paper found (`None`: no direction, or not the paper's).
    pub claim: Option<Claim>,
}

/// One test of a comparison, after a round that changed its runs.
#[derive(Clone, Debug, PartialEq)]
pub struct Look {
    /// The round (1 = the first `min` seeds).
    pub round: usize,
    pub welch: Result<Welch, Undefined>,
    /// 1 / (1/n_a + 1/n_b).
    pub info: f64,
    /// The share of α it was last judged with, and the nominal two-sided p its boundary
    /// stood at then (`None`: no test at this look).
    pub alpha: f64,
    pub boundary_p: Option<f64>,
    /// Conditional power at `max` seeds a side under the current trend, where the design has
    /// a futility rule and the look had a test short of `max` seeds a side.
    pub cp: Option<f64>,
}

/// A comparison's sequence of looks and how it ended.
#[derive(Clone, Debug, PartialEq)]
pub struct Sequential {
    pub comparison: Comparison,
    pub looks: Vec<Look>,
    /// The look at which it was rejected (significant).
    pub decided: Option<usize>,
    /// The look at which its conditional power fell below the design's futility level: from
    /// then on it asks for no more seeds (it may still be decided).
    pub futile: Option<usize>,
    /// Its share of α now (0 once rejected: passed on).
    pub weight: f64,
    /// The test on every run at the end (for the estimate: its interval is the fixed-sample
    /// one, which after stopping early covers a little less than 95 %).
    pub last: Result<Welch, Undefined>,
}

impl Sequential {
    /// The decision, as the report's verdicts read: significant in the paper's direction
    /// (reproduced), the other, or not significant with the power the last look had.
    pub fn verdict(&self, alpha: f64) -> Verdict {
        match self.decided {
            Some(k) => verdict::judge(
                &self.looks[k].welch,
                Some(0.0),
                self.comparison.claim,
                alpha,
            ),
            None => {
                let tested = self.looks.iter().rev().find(|l| l.welch.is_ok());
                match tested.or(self.looks.last()) {
                    Some(l) => verdict::judge(&l.welch, Some(1.0), self.comparison.claim, alpha),
                    None => Verdict::NotTestable("no runs".into()),
                }
            }
        }
    }

    fn involves(&self, g: &str) -> bool {
        self.comparison.a == g || self.comparison.b == g
    }

    /// Whether it still asks for seeds: neither decided nor dropped as futile.
    fn open(&self) -> bool {
        self.decided.is_none() && self.futile.is_none()
    }

    /// Whether it ended dropped as futile (and was not decided after all).
    pub fn dropped(&self) -> bool {
        self.decided.is_none() && self.futile.is_some()
    }
}

/// Why a group ran as many seeds as it did.
#[derive(Clone, Debug, PartialEq)]
pub enum Stop {
    /// Every comparison it is in was decided, the last in this round.
    Decisive { round: usize },
    /// `max` reached with this many of its comparisons undecided.
    Max { undecided: usize },
    /// Every comparison it is in was decided (`decided` of them) or dropped as futile
    /// (`futile`), the last in this round.
    Futile {
        round: usize,
        futile: usize,
        decided: usize,
    },
    /// It is in no comparison: `min` seeds.
    NoComparison,
    /// Seeds of its current round have no result yet.
    Running,
}

#[derive(Clone, Debug, PartialEq)]
pub struct GroupSeeds {
    /// Seed slots allocated.
    pub seeds: u32,
    /// Of them, runs with a result.
    pub results: usize,
    pub stop: Stop,
}

impl GroupSeeds {
    pub fn why(&self) -> String {
        match &self.stop {
            Stop::Decisive { round } => format!("every comparison decided (round {round})"),
            Stop::Futile {
                round,
                futile,
                decided,
            } => {
                let s = |n: usize| if n == 1 { "" } else { "s" };
                match decided {
                    0 => format!(
                        "its {futile} comparison{} futile (round {round})",
                        s(*futile)
                    ),
                    d => format!(
                        "{futile} comparison{} futile, {d} decided (round {round})",
                        s(*futile)
                    ),
                }
            }
            Stop::Max { undecided } => format!(
                "the maximum, {undecided} comparison{} still undecided",
                if *undecided == 1 { "" } else { "s" }
            ),
            Stop::NoComparison => "in no comparison".into(),
            Stop::Running => "its next seeds are to run".into(),
        }
    }
}

/// What to do next.
#[derive(Clone, Debug, PartialEq)]
pub enum Next {
    /// Run every group's slots below its count (those without a result).
    Run(BTreeMap<String, u32>),
    /// Every group has stopped.
    Done,
}

/// The rounds so far, replayed.
#[derive(Clone, Debug, PartialEq)]
pub struct Replay {
    pub comparisons: Vec<Sequential>,
    pub groups: BTreeMap<String, GroupSeeds>,
    /// Rounds whose runs have all ended.
    pub rounds: usize,
    pub next: Next,
}

impl Replay {
    /// Seeds allocated to each group so far.
    pub fn seeds(&self) -> BTreeMap<String, u32> {
        self.groups
            .iter()
            .map(|(g, s)| (g.clone(), s.seeds))
            .collect()
    }
}

/// The comparisons of `family` that runs with results `data` (test set → configuration →
/// the groups it has) allow.
pub fn comparisons(
    family: Family,
    data: &BTreeMap<String, BTreeMap<String, BTreeSet<String>>>,
) -> Vec<Comparison> {
    match family {
        Family::Paper => {
            let has = |set: &str, c: &str| data.get(set).is_some_and(|m| m.contains_key(c));
            claims::paper_comparisons(has)
                .into_iter()
                .map(|p| Comparison {
                    set: p.set,
                    group: p.group,
                    a: p.a,
                    b: p.b,
                    why: p.claim.to_string(),
                    claim: p.direction,
                })
                .collect()
        }
        Family::All => {
            let mut out = Vec::new();
            for (set, configs) in data {
                let mut labels: Vec<&String> = configs.keys().collect();
                labels.sort_by_key(|c| (arch_rank(c), c.to_string()));
                let mut groups: Vec<&String> = configs.values().flatten().collect();
                groups.sort_by_key(|g| group_rank(g));
                groups.dedup();
                for g in groups {
                    for i in 0..labels.len() {
                        for j in i + 1..labels.len() {
                            if configs[labels[i]].contains(g) && configs[labels[j]].contains(g) {
                                out.push(Comparison {
                                    set: set.clone(),
                                    group: g.clone(),
                                    a: labels[i].clone(),
                                    b: labels[j].clone(),
                                    why: String::new(),
                                    claim: None,
                                });
                            }
                        }
                    }
                }
            }
            out
        }
    }
}

/// The F1s of `group`'s slots below `n` on (set, g), with results only.
fn values(runs: &Runs, group: &str, n: u32, set: &str, g: &str) -> Vec<f64> {
    let key = (set.to_string(), g.to_string());
    runs.get(group)
        .map(|slots| {
            slots
                .range(..n)
                .filter_map(|(_, s)| match s {
                    Slot::Result(m) => m.get(&key).copied(),
                    _ => None,
                })
                .collect()
        })
        .unwrap_or_default()
}

/// Replays the design on the runs known now: the rounds whose runs have ended, their looks
/// and decisions, and what to run next.
pub fn replay(design: &Design, runs: &Runs) -> Replay {
    let max = design.max;
    let mut n: BTreeMap<String, u32> = runs
        .keys()
        .map(|g| (g.clone(), design.min.min(max)))
        .collect();
    let mut seqs: Option<Vec<Sequential>> = None;
    let mut round = 0;
    loop {
        let waiting = n.iter().any(|(g, &k)| {
            (0..k).any(|s| matches!(runs[g].get(&s).unwrap_or(&Slot::Waiting), Slot::Waiting))
        });
        if waiting {
            let seqs = seqs.unwrap_or_default();
            let groups = group_states(runs, &n, &seqs, round, design, false);
            return Replay {
                comparisons: seqs,
                groups,
                rounds: round,
                next: Next::Run(n),
            };
        }
        round += 1;
        let seqs_now = seqs.get_or_insert_with(|| {
            let mut data: BTreeMap<String, BTreeMap<String, BTreeSet<String>>> = BTreeMap::new();
            for (g, slots) in runs {
                for (_, s) in slots.range(..n[g]) {
                    if let Slot::Result(m) = s {
                        for (set, grp) in m.keys() {
                            data.entry(set.clone())
                                .or_default()
                                .entry(g.clone())
                                .or_default()
                                .insert(grp.clone());
                        }
                    }
                }
            }
            let cs = comparisons(design.family, &data);
            let w = 1.0 / cs.len().max(1) as f64;
            cs.into_iter()
                .map(|c| Sequential {
                    comparison: c,
                    looks: Vec::new(),
                    decided: None,
                    futile: None,
                    weight: w,
                    last: Err(Undefined("no runs".into())),
                })
                .collect()
        });
        // New looks where a comparison's runs changed.
        for s in seqs_now.iter_mut() {
            let c = &s.comparison;
            let xa = values(runs, &c.a, n[&c.a], &c.set, &c.group);
            let xb = values(runs, &c.b, n[&c.b], &c.set, &c.group);
            s.last = stats::welch(&xa, &xb);
            if s.decided.is_some() || xa.is_empty() || xb.is_empty() {
                continue;
            }
            let info = 1.0 / (1.0 / xa.len() as f64 + 1.0 / xb.len() as f64);
            if s.looks.last().is_some_and(|l| l.info >= info) {
                continue;
            }
            s.looks.push(Look {
                round,
                welch: s.last.clone(),
                info,
                alpha: 0.0,
                boundary_p: None,
                cp: None,
            });
        }
        judge(design, seqs_now, &n);
        if let Some(gamma) = design.futility {
            futility(design, gamma, seqs_now, round);
        }
        let grow: Vec<String> = n
            .iter()
            .filter(|(g, &k)| k < max && seqs_now.iter().any(|s| s.open() && s.involves(g)))
            .map(|(g, _)| g.clone())
            .collect();
        if grow.is_empty() {
            let seqs = seqs.unwrap_or_default();
            let groups = group_states(runs, &n, &seqs, round, design, true);
            return Replay {
                comparisons: seqs,
                groups,
                rounds: round,
                next: Next::Done,
            };
        }
        for g in grow {
            let k = n.get_mut(&g).expect("a group");
            *k = (*k + design.step).min(max);
        }
    }
}

/// Marks futile the open comparisons whose look of this round has a conditional power at
/// `max` seeds a side under `gamma`. The critical value is the fixed-sample one at the whole
/// α: never above the final boundary the comparison would face (α-spending leaves the last
/// look at most what is left, and its share is at most α), so the power is overstated and
/// the rule drops only what even that overstated chance calls hopeless.
fn futility(design: &Design, gamma: f64, seqs: &mut [Sequential], round: usize) {
    let full = design.max as f64 / 2.0;
    let c = z_of_p(design.alpha);
    for s in seqs.iter_mut().filter(|s| s.open()) {
        let Some(k) = s.looks.len().checked_sub(1) else {
            continue;
        };
        let look = &mut s.looks[k];
        let Ok(w) = &look.welch else {
            continue;
        };
        let t = look.info / full;
        if look.round != round || t >= 1.0 {
            continue;
        }
        let cp = conditional_power(z_of_p(w.p), t, c);
        look.cp = Some(cp);
        if cp < gamma {
            s.futile = Some(k);
        }
    }
}

/// The graphical Holm procedure over the comparisons' latest looks: reject what crosses its
/// boundary at its current share of α, pass the shares on, repeat until nothing crosses.
/// Holm's graph passes a share in equal parts to every comparison not rejected, so those
/// always hold equal shares; rejecting every crossing one at once gives what one at a time
/// would (a p under α/r is under α/(r − 1) too).
fn judge(design: &Design, seqs: &mut [Sequential], n: &BTreeMap<String, u32>) {
    // Planned information: `max` seeds a side.
    let full = design.max as f64 / 2.0;
    // Comparisons with the same sizes share boundaries: (α, looks) → the last boundary.
    let mut cache: BTreeMap<Vec<u64>, f64> = BTreeMap::new();
    loop {
        let mut rejected = Vec::new();
        for (i, s) in seqs.iter_mut().enumerate() {
            if s.decided.is_some() || s.weight <= 0.0 {
                continue;
            }
            let c = &s.comparison;
            let at_max = n[&c.a] >= design.max && n[&c.b] >= design.max;
            // The looks that had a test: a look without one spends nothing.
            let tested: Vec<usize> = (0..s.looks.len())
                .filter(|&k| s.looks[k].welch.is_ok())
                .collect();
            let Some(&latest) = tested.last() else {
                continue;
            };
            // The last look there will be spends what is left.
            let closes = at_max && latest + 1 == s.looks.len();
            let info: Vec<f64> = tested.iter().map(|&k| s.looks[k].info).collect();
            let mut fractions: Vec<f64> = info.iter().map(|i| (i / full).min(1.0)).collect();
            if closes {
                *fractions.last_mut().expect("one look at least") = 1.0;
            }
            let alpha = design.alpha * s.weight;
            let key: Vec<u64> = std::iter::once(alpha.to_bits())
                .chain(info.iter().map(|x| x.to_bits()))
                .chain(fractions.iter().map(|x| x.to_bits()))
                .collect();
            let bound = *cache.entry(key).or_insert_with(|| {
                let c = boundaries_at(alpha, design.spending, &info, &fractions);
                nominal_p(*c.last().expect("one boundary a look"))
            });
            let look = &mut s.looks[latest];
            look.alpha = alpha;
            look.boundary_p = Some(bound);
            if look.welch.as_ref().is_ok_and(|w| w.p <= bound) {
                rejected.push((i, latest));
            }
        }
        if rejected.is_empty() {
            return;
        }
        let mut share = 0.0;
        for (i, k) in rejected {
            seqs[i].decided = Some(k);
            share += std::mem::replace(&mut seqs[i].weight, 0.0);
        }
        let open: Vec<usize> = (0..seqs.len())
            .filter(|&j| seqs[j].decided.is_none())
            .collect();
        for &j in &open {
            seqs[j].weight += share / open.len() as f64;
        }
    }
}

fn group_states(
    runs: &Runs,
    n: &BTreeMap<String, u32>,
    seqs: &[Sequential],
    round: usize,
    design: &Design,
    done: bool,
) -> BTreeMap<String, GroupSeeds> {
    n.iter()
        .map(|(g, &k)| {
            let results = runs[g]
                .range(..k)
                .filter(|(_, s)| matches!(s, Slot::Result(_)))
                .count();
            let mine: Vec<&Sequential> = seqs.iter().filter(|s| s.involves(g)).collect();
            let undecided = mine.iter().filter(|s| s.decided.is_none()).count();
            let open = mine.iter().filter(|s| s.open()).count();
            // The round of the last decision (or drop) among its comparisons.
            let last = mine
                .iter()
                .filter_map(|s| s.decided.or(s.futile).map(|d| s.looks[d].round))
                .max()
                .unwrap_or(round);
            let stop = if !done {
                Stop::Running
            } else if mine.is_empty() {
                Stop::NoComparison
            } else if undecided > 0 && open == 0 && k < design.max {
                Stop::Futile {
                    round: last,
                    futile: undecided,
                    decided: mine.len() - undecided,
                }
            } else if undecided == 0 {
                Stop::Decisive { round: last }
            } else {
                debug_assert!(k >= design.max);
                Stop::Max { undecided }
            };
            (
                g.clone(),
                GroupSeeds {
                    seeds: k,
                    results,
                    stop,
                },
            )
        })
        .collect()
}

#[cfg(test)]
mod tests;
