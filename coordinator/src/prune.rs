//! Pruning: which configurations of a sweep go on past a rung (a grid's `[prune]` table).
//!
//! Pure logic, no store and no processes: the dispatcher (local workers) and the Slurm
//! loop feed it the rung reports and carry out what it decides.
//!
//! * **Configurations, not jobs.** The seeds of one configuration (the jobs that differ
//!   only in their seed slot) are judged together: a configuration's score at a rung is the
//!   mean of its seeds' metrics, known once every seed has reported there, and a
//!   promotion sends all its seeds on.
//! * **Compared within a group.** Configurations are ranked only against those that share
//!   the `within` keys (by default the architecture and the split): a search selects each
//!   architecture's best configuration, so one architecture must not starve another.
//! * **ASHA** (asynchronous successive halving, Li et al., "A System for Massively Parallel
//!   Hyperparameter Tuning", MLSys 2020, Algorithm 2): at each rung the top ⌊n · keep⌋ of the
//!   n configurations that have reported there are promotable, the rest wait; a
//!   configuration is promoted as soon as it enters that top, so nothing waits for a rung
//!   to fill. With a finite grid the top of a small cohort can be empty (⌊2 / 3⌋ = 0), which
//!   would leave no configuration to train to the end: once a rung's cohort is complete (no
//!   configuration of the group can still arrive there), at least its best is promoted.
//! * **Median** (the median stopping rule of Golovin et al., "Google Vizier", KDD 2017, at
//!   the rungs): a configuration goes on if its score is at least the median of the scores
//!   reported at that rung so far.
//!
//! * **Evidence** (`evidence = α`, off by default): a rank alone decides nothing where the
//!   configurations' seeds overlap, and early in training they often do (every curve still
//!   at chance). With `evidence`, a configuration outside the rule's top is stopped only
//!   where a one-sided Welch test of its seeds' metrics against those of the lowest
//!   configuration the rule promotes (the bar) finds it worse at level α; otherwise it is
//!   promoted with the top, as a tie. Nor does a bar that has learned nothing yet (its
//!   seeds' training loss not shown below the constant predictor's, `H(positive_ratio)`,
//!   at level α) stop anything: configurations that all still sit at chance differ in how
//!   near the constant predictor they are — a bigger model's loss at chance is higher —
//!   which says nothing of what they will learn. The racing idea of Maron & Moore ("Hoeffding
//!   races", NIPS 1993) and Birattari et al. ("A racing algorithm for configuring
//!   metaheuristics", GECCO 2002) applied at ASHA's rungs. Without `evidence` the test is
//!   still made and stored with each stopped configuration, so that `status` and the
//!   report say which stops the seeds bore out.
//!
//! Nothing is final while the sweep runs: a configuration stopped at a rung is promoted
//! later if the rule comes to rank it high enough (more configurations reporting lowers the
//! median and widens ASHA's top), and a later run of the grid can promote it too.

use std::collections::HashMap;

/// The rule that promotes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Method {
    Asha,
    Median,
}

impl Method {
    pub fn name(self) -> &'static str {
        match self {
            Method::Asha => "asha",
            Method::Median => "median",
        }
    }
}

/// What a rung compares.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Metric {
    /// The mean of the rung evaluation's F1 per group (per category on the random split).
    MeanCategoryF1,
    /// The training loss before the rung (lower is better).
    Loss,
    /// One category's F1 at the rung evaluation.
    F1(String),
}

impl Metric {
    pub fn parse(s: &str) -> Result<Metric, String> {
        match s {
            "mean_category_f1" => Ok(Metric::MeanCategoryF1),
            "loss" => Ok(Metric::Loss),
            _ => match s.strip_prefix("f1:") {
                Some(c) => {
                    let known = groundlab_shared::spec::DescrCategory::ALL;
                    if known.iter().any(|k| k.name() == c) {
                        Ok(Metric::F1(c.to_string()))
                    } else {
                        Err(format!(
                            "`{s}`: unknown category `{c}` (expected one of {})",
                            known.map(|k| k.name()).join(", ")
                        ))
                    }
                }
                None => Err(format!(
                    "`{s}`: expected mean_category_f1, loss or f1:<category>"
                )),
            },
        }
    }

    pub fn name(&self) -> String {
        match self {
            Metric::MeanCategoryF1 => "mean_category_f1".into(),
            Metric::Loss => "loss".into(),
            Metric::F1(c) => format!("f1:{c}"),
        }
    }

    /// Whether a larger value is better.
    pub fn higher_is_better(&self) -> bool {
        !matches!(self, Metric::Loss)
    }

    /// The metric's value in a rung report (a category the evaluation lacks scores 0, as
    /// an F1 of NaN does in the report).
    pub fn of(&self, r: &groundlab_shared::run::RungReport) -> f64 {
        match self {
            Metric::MeanCategoryF1 => r.mean_f1,
            Metric::Loss => r.loss,
            Metric::F1(c) => r.by_group.get(c).copied().unwrap_or(0.0),
        }
    }
}

/// The keys configurations share to be compared with each other.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Within {
    Arch,
    Split,
}

/// A validated `[prune]` table.
#[derive(Clone, Debug, PartialEq)]
pub struct PruneConfig {
    pub method: Method,
    /// Strictly increasing steps, each below every job's last step.
    pub rungs: Vec<usize>,
    /// The fraction ASHA promotes at each rung (1/η).
    pub keep: f64,
    pub metric: Metric,
    /// M of the rung evaluation (capped at each job's own `eval.test_size`).
    pub test_size: usize,
    pub within: Vec<Within>,
    /// `evidence = α`: stop a configuration only where the seeds show it worse than the
    /// bar (see the module's documentation); `None`: by rank alone.
    pub evidence: Option<f64>,
}

impl PruneConfig {
    /// ⌊n · keep⌋, read so that `keep = 0.33` means a third: a keep within 5 % of 1/η for
    /// a whole η is taken as 1/η (⌊3 · 0.33⌋ would be 0).
    pub fn quota(&self, n: usize) -> usize {
        let eta = 1.0 / self.keep;
        let keep = if (eta - eta.round()).abs() < 0.05 * eta.round() {
            1.0 / eta.round()
        } else {
            self.keep
        };
        (n as f64 * keep + 1e-9).floor() as usize
    }

    /// The steps a configuration trains if it stops at rung `k` (`None`: trains to the
    /// end, `steps`).
    pub fn steps_until(&self, k: Option<usize>, steps: usize) -> usize {
        k.map_or(steps, |k| self.rungs[k].min(steps))
    }

    /// How many of `n` configurations of one group reach each rung and the end if ASHA (or
    /// the median rule) promotes as it is expected to: ASHA ⌊n · keep⌋ (at least one),
    /// the median rule half (rounded up). For estimates; the sweep's own count depends
    /// on the scores.
    pub fn expected_survivors(&self, n: usize) -> Vec<usize> {
        let mut out = vec![n];
        let mut m = n;
        for _ in &self.rungs {
            m = match self.method {
                Method::Asha => self.quota(m).max(1).min(m),
                Method::Median => m.div_ceil(2),
            };
            out.push(m);
        }
        out
    }
}

/// One decision, as the store keeps it.
#[derive(Clone, Debug, PartialEq)]
pub struct Decision {
    pub config: String,
    /// The rung's step.
    pub rung: usize,
    /// The metric's mean over the configuration's seeds.
    pub score: f64,
    /// 1 = best of the `cohort` configurations compared at this rung.
    pub rank: usize,
    pub cohort: usize,
    /// How many the rule promotes there now (ASHA's quota; for the median rule, how many
    /// scored at least the median).
    pub quota: usize,
    pub promoted: bool,
    pub jobs: Vec<String>,
    /// For a configuration outside the rule's top: the bar it was tested against (the
    /// lowest configuration the rule promotes there).
    pub bar: Option<String>,
    /// The one-sided Welch p that this configuration's seeds score worse than the bar's
    /// (`None`: inside the top, or not testable: fewer than 2 seeds, or no variance).
    pub p_worse: Option<f64>,
    /// The grid's `evidence` level, which the decision acted on (`None`: by rank alone).
    pub evidence: Option<f64>,
    /// With a bar: the one-sided p that the bar's seeds' training loss at the rung is below
    /// the constant predictor's (that the bar has learned anything; `None`: not testable).
    pub bar_p_learned: Option<f64>,
}

impl Decision {
    /// Promoted from outside the rule's top: the seeds did not show it worse than the bar.
    pub fn tie(&self) -> bool {
        self.promoted && self.rank > self.quota
    }
}

/// Where a job goes next.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Next {
    /// Train to this rung's step, report there.
    Rung(usize),
    /// Train to the end.
    End,
    /// Stopped at a rung: its configuration waits for a promotion.
    Wait,
}

#[derive(Debug)]
struct Config {
    label: String,
    group: usize,
    jobs: Vec<String>,
    /// `scores[k][s]`: seed `s`'s metric at rung `k` (higher is better: a loss is negated).
    scores: Vec<Vec<Option<f64>>>,
    /// `losses[k][s]`: seed `s`'s training loss at rung `k`.
    losses: Vec<Vec<Option<f64>>>,
    /// The training loss of the constant predictor at the configuration's positive ratio.
    chance_loss: f64,
    promoted: Vec<bool>,
    /// A seed ended without reaching the rungs it still had (a failed run, an error): the
    /// configuration cannot be compared any more.
    out: bool,
}

impl Config {
    /// The mean over the seeds at rung `k`, once every seed has reported there.
    fn score(&self, k: usize) -> Option<f64> {
        self.seeds(k)
            .map(|v| v.iter().sum::<f64>() / v.len() as f64)
    }

    /// Every seed's metric at rung `k`, once all have reported there.
    fn seeds(&self, k: usize) -> Option<Vec<f64>> {
        self.scores[k].iter().copied().collect()
    }

    /// The one-sided p that the seeds' training loss at rung `k` is below the constant
    /// predictor's (`None`: not every seed there, or not testable).
    fn p_learned(&self, k: usize) -> Option<f64> {
        let losses: Vec<f64> = self.losses[k].iter().copied().collect::<Option<_>>()?;
        crate::stats::one_sample(&losses, self.chance_loss)
            .ok()
            .map(|(_, _, _, p_above)| 1.0 - p_above)
    }
}

/// The pruning state of one sweep.
#[derive(Debug)]
pub struct Pruner {
    cfg: PruneConfig,
    configs: Vec<Config>,
    /// Job id → (configuration, seed index).
    jobs: HashMap<String, (usize, usize)>,
    groups: usize,
}

/// One job as the pruner needs it: its id, the key its configuration has (the jobs of one
/// configuration share it) with a label for people, the key of its group, and the training
/// loss of the constant predictor at its positive ratio ([`chance_loss`]).
#[derive(Clone, Debug)]
pub struct PrunedJob {
    pub id: String,
    pub config_key: String,
    pub config_label: String,
    pub group_key: String,
    pub chance_loss: f64,
}

/// The evidence `evidence = alpha` asks for to stop a configuration: its seeds shown worse
/// than the bar's (`p_worse`) and the bar shown to have learned something (`bar_p_learned`),
/// both at `alpha`. An untestable p (`None`) is no evidence. The one definition behind the
/// rule, `status` and the report.
pub fn shown_worse(p_worse: Option<f64>, bar_p_learned: Option<f64>, alpha: f64) -> bool {
    let shown = |p: Option<f64>| p.is_some_and(|p| p < alpha);
    shown(p_worse) && shown(bar_p_learned)
}

/// The mean binary cross-entropy of the constant predictor on pairs that are positive with
/// probability `p`: H(p) = −p ln p − (1 − p) ln(1 − p) nats (ln 2 at half the pairs
/// positive). A training loss not below it has learned nothing.
pub fn chance_loss(p: f64) -> f64 {
    let h = |x: f64| if x > 0.0 { -x * x.ln() } else { 0.0 };
    h(p) + h(1.0 - p)
}

impl Pruner {
    pub fn new(cfg: PruneConfig, jobs: &[PrunedJob]) -> Pruner {
        let mut configs: Vec<Config> = Vec::new();
        let mut by_key: HashMap<&str, usize> = HashMap::new();
        let mut groups: HashMap<&str, usize> = HashMap::new();
        let mut of_job = HashMap::new();
        let rungs = cfg.rungs.len();
        for j in jobs {
            let ng = groups.len();
            let group = *groups.entry(j.group_key.as_str()).or_insert(ng);
            let c = *by_key.entry(j.config_key.as_str()).or_insert_with(|| {
                // Labels name configurations in the store: two may not share one.
                let same = configs
                    .iter()
                    .filter(|c| c.label.split(" #").next() == Some(j.config_label.as_str()))
                    .count();
                let label = match same {
                    0 => j.config_label.clone(),
                    n => format!("{} #{}", j.config_label, n + 1),
                };
                configs.push(Config {
                    label,
                    group,
                    jobs: Vec::new(),
                    scores: vec![Vec::new(); rungs],
                    losses: vec![Vec::new(); rungs],
                    chance_loss: j.chance_loss,
                    promoted: vec![false; rungs],
                    out: false,
                });
                configs.len() - 1
            });
            let cf = &mut configs[c];
            of_job.insert(j.id.clone(), (c, cf.jobs.len()));
            cf.jobs.push(j.id.clone());
            for s in cf.scores.iter_mut().chain(&mut cf.losses) {
                s.push(None);
            }
        }
        Pruner {
            cfg,
            configs,
            jobs: of_job,
            groups: groups.len(),
        }
    }

    pub fn config(&self) -> &PruneConfig {
        &self.cfg
    }

    fn rung_index(&self, step: usize) -> Option<usize> {
        self.cfg.rungs.iter().position(|&r| r == step)
    }

    /// A job's metric and training loss at the rung at `rung_step` (a rung this grid does
    /// not have is ignored). Returns whether it was new.
    pub fn record(&mut self, job: &str, rung_step: usize, metric: f64, loss: f64) -> bool {
        let (Some(&(c, s)), Some(k)) = (self.jobs.get(job), self.rung_index(rung_step)) else {
            return false;
        };
        let v = if self.cfg.metric.higher_is_better() {
            metric
        } else {
            -metric
        };
        self.configs[c].losses[k][s] = Some(loss);
        let slot = &mut self.configs[c].scores[k][s];
        let new = slot.is_none();
        *slot = Some(v);
        new
    }

    /// A stored promotion (a restart): the configuration went on past this rung.
    pub fn restore_promotion(&mut self, config_label: &str, rung_step: usize) {
        if let Some(k) = self.rung_index(rung_step) {
            for c in self.configs.iter_mut().filter(|c| c.label == config_label) {
                c.promoted[k] = true;
            }
        }
    }

    /// A job ended before its configuration's rungs were behind it (a failed run, an error):
    /// the configuration leaves the comparisons, which may complete a cohort.
    pub fn job_out(&mut self, job: &str) {
        if let Some(&(c, _)) = self.jobs.get(job) {
            self.configs[c].out = true;
        }
    }

    /// The rungs a job has reported at (its level).
    fn level(&self, c: usize, s: usize) -> usize {
        self.configs[c]
            .scores
            .iter()
            .take_while(|k| k[s].is_some())
            .count()
    }

    /// Where `job` goes next. A job this pruner does not know trains to the end.
    pub fn next(&self, job: &str) -> Next {
        let Some(&(c, s)) = self.jobs.get(job) else {
            return Next::End;
        };
        let level = self.level(c, s);
        if level == 0 {
            Next::Rung(self.cfg.rungs[0])
        } else if !self.configs[c].promoted[level - 1] {
            Next::Wait
        } else if level < self.cfg.rungs.len() {
            Next::Rung(self.cfg.rungs[level])
        } else {
            Next::End
        }
    }

    /// Where `job`'s next order stops: its next rung, with the rung evaluation's M (the
    /// grid's, capped at the job's own `eval.test_size`); `None` to train to the end.
    pub fn stop_for(
        &self,
        job: &str,
        spec: &groundlab_shared::run::RunSpec,
    ) -> Option<groundlab_shared::run::StopAt> {
        match self.next(job) {
            Next::Rung(step) => Some(groundlab_shared::run::StopAt {
                step,
                test_size: self.cfg.test_size.min(spec.eval.test_size),
            }),
            Next::End | Next::Wait => None,
        }
    }

    /// The configurations of group `g` compared at rung `k`: (configuration, score), best
    /// first (ties: grid order).
    fn cohort(&self, g: usize, k: usize) -> Vec<(usize, f64)> {
        let mut v: Vec<(usize, f64)> = (0..self.configs.len())
            .filter(|&c| self.configs[c].group == g && !self.configs[c].out)
            .filter_map(|c| self.configs[c].score(k).map(|s| (c, s)))
            .collect();
        v.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
        v
    }

    /// How many of `cohort` (best first) the rule promotes at rung `k`, `complete` when no
    /// configuration of the group can still arrive there.
    fn quota(&self, cohort: &[(usize, f64)], complete: bool) -> usize {
        let n = cohort.len();
        let q = match self.cfg.method {
            Method::Asha => self.cfg.quota(n),
            Method::Median => {
                let mut s: Vec<f64> = cohort.iter().map(|x| x.1).collect();
                s.sort_by(f64::total_cmp);
                let med = if n == 0 {
                    f64::NAN
                } else if n % 2 == 1 {
                    s[n / 2]
                } else {
                    (s[n / 2 - 1] + s[n / 2]) / 2.0
                };
                cohort.iter().filter(|x| x.1 >= med).count()
            }
        };
        if complete && n > 0 {
            q.max(1)
        } else {
            q
        }
    }

    /// Whether rung `k` of group `g` is complete: every configuration of the group has
    /// reported there, is out, or stopped for good below it (at a complete rung, not
    /// promoted).
    fn complete(&self, g: usize, k: usize, below: &[bool]) -> bool {
        self.configs
            .iter()
            .filter(|c| c.group == g && !c.out)
            .all(|c| {
                c.score(k).is_some()
                    || (0..k).any(|j| below[j] && c.score(j).is_some() && !c.promoted[j])
            })
    }

    /// Every promotion the rule makes now, applied. The promoted configurations' jobs go on
    /// ([`Pruner::next`] says where to).
    pub fn decide(&mut self) -> Vec<Decision> {
        let mut out = Vec::new();
        for g in 0..self.groups {
            let mut complete = Vec::new();
            for k in 0..self.cfg.rungs.len() {
                let done = self.complete(g, k, &complete);
                complete.push(done);
                let cohort = self.cohort(g, k);
                let quota = self.quota(&cohort, done);
                for rank in 0..cohort.len() {
                    let c = cohort[rank].0;
                    if self.configs[c].promoted[k] || (rank >= quota && self.cfg.evidence.is_none())
                    {
                        continue;
                    }
                    let d = self.decision(k, &cohort, rank, quota, true);
                    // Inside the top, or (with `evidence`) not shown worse than a bar that has
                    // learned something.
                    let goes_on = rank < quota
                        || self.cfg.evidence.is_some_and(|alpha| {
                            d.bar.is_some() && !shown_worse(d.p_worse, d.bar_p_learned, alpha)
                        });
                    if goes_on {
                        self.configs[c].promoted[k] = true;
                        out.push(d);
                    }
                }
            }
        }
        out
    }

    /// The decision on the configuration at `rank` (0-based) of `cohort` at rung `k`, where
    /// the rule's top is `quota`: outside it, with its test against the bar.
    fn decision(
        &self,
        k: usize,
        cohort: &[(usize, f64)],
        rank: usize,
        quota: usize,
        promoted: bool,
    ) -> Decision {
        let (c, score) = cohort[rank];
        let cf = &self.configs[c];
        let bar = (rank >= quota && quota > 0).then(|| cohort[quota - 1].0);
        // Scores are oriented so that higher is better (a loss negated): "worse than the
        // bar" is "the bar's mean is greater".
        let p_worse = bar.and_then(|b| {
            let (Some(mine), Some(theirs)) = (cf.seeds(k), self.configs[b].seeds(k)) else {
                return None;
            };
            crate::stats::welch(&theirs, &mine)
                .ok()
                .map(|w| w.p_greater())
        });
        Decision {
            config: cf.label.clone(),
            rung: self.cfg.rungs[k],
            score: if self.cfg.metric.higher_is_better() {
                score
            } else {
                -score
            },
            rank: rank + 1,
            cohort: cohort.len(),
            quota,
            promoted,
            jobs: cf.jobs.clone(),
            bar: bar.map(|b| self.configs[b].label.clone()),
            p_worse,
            evidence: self.cfg.evidence,
            bar_p_learned: bar.and_then(|b| self.configs[b].p_learned(k)),
        }
    }

    /// The configurations stopped at a rung (for the store when the sweep ends): each at
    /// the last rung all its seeds reached, with its rank there.
    pub fn stopped(&self) -> Vec<Decision> {
        let mut out = Vec::new();
        for g in 0..self.groups {
            let mut complete = Vec::new();
            for k in 0..self.cfg.rungs.len() {
                let done = self.complete(g, k, &complete);
                complete.push(done);
                let cohort = self.cohort(g, k);
                let quota = self.quota(&cohort, done);
                for (rank, &(c, _)) in cohort.iter().enumerate() {
                    let cf = &self.configs[c];
                    let last = k + 1 == self.cfg.rungs.len() || cf.score(k + 1).is_none();
                    if !cf.promoted[k] && last {
                        out.push(self.decision(k, &cohort, rank, quota, false));
                    }
                }
            }
        }
        out
    }

    /// Jobs waiting at a rung ([`Next::Wait`]).
    pub fn waiting(&self) -> impl Iterator<Item = &str> + '_ {
        self.jobs
            .keys()
            .filter(|j| self.next(j) == Next::Wait)
            .map(String::as_str)
    }
}

#[cfg(test)]
mod tests;
