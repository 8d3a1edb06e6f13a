//! The report's third step, shared by both formats: the analysis laid out as one document
//! (headings, paragraphs, warnings, figures, tables of text cells). `markdown.rs` and
//! `html.rs` each render it; neither decides what the report says.

use super::analyse::{configs, groups, set_title, Analysis};
use super::collect::ReportData;
use super::figure::{svg_bars, svg_curves};
use crate::query::{self, ALWAYS_TRUE};
use anyhow::Result;
use groundlab_shared::spec::{DescrCategory, TestSet};
use std::collections::BTreeMap;

pub struct Doc {
    pub title: String,
    pub blocks: Vec<Block>,
}

pub enum Block {
    Heading(String),
    Para(String),
    Warnings(Vec<String>),
    /// An SVG figure, also written beside the report as `file`.
    Figure {
        file: String,
        title: String,
        svg: String,
    },
    Table(Table),
}

pub struct Table {
    pub caption: Option<String>,
    /// An HTML class (`matrix` for the pairwise tests).
    pub class: Option<&'static str>,
    pub header: Vec<String>,
    /// Each row: its label (a header cell), if any, and its cells.
    pub rows: Vec<(Option<String>, Vec<String>)>,
}

impl Table {
    fn new(header: Vec<String>) -> Table {
        Table {
            caption: None,
            class: None,
            header,
            rows: Vec::new(),
        }
    }
}

/// Hedges' g with its 95 % interval, or a dash where it is undefined.
fn fmt_g(g: Option<f64>, n_a: usize, n_b: usize) -> String {
    match g {
        Some(g) => {
            let (lo, hi) = crate::stats::hedges_g_ci(g, n_a, n_b);
            format!("{g:.2} [{lo:.2}, {hi:.2}]")
        }
        None => "–".into(),
    }
}

/// A pairwise test's p: Holm-adjusted, or "sequential" where it decided adaptive seeds
/// (the Adaptive seeds section gives its looks).
fn fmt_test_p(t: &super::analyse::Test) -> String {
    if t.p_holm.is_none() && t.result.is_ok() {
        "sequential".into()
    } else {
        fmt_p(t.p_holm)
    }
}

fn fmt_p(p: Option<f64>) -> String {
    match p {
        Some(p) if p < 1e-3 => format!("{p:.2e}"),
        Some(p) => format!("{p:.3}"),
        None => "undefined".into(),
    }
}

fn fmt_summary(xs: &[f64]) -> String {
    let s = query::summarize(xs);
    format!(
        "{:.3}{} ({})",
        s.mean,
        s.sd.map(|x| format!(" ± {x:.3}")).unwrap_or_default(),
        s.n
    )
}

/// Mean ± sd (n) per configuration and group, and last the F1 of answering "true" to every
/// pair of the same test sets (`chance`, group → F1).
fn results_table(
    d: &BTreeMap<String, BTreeMap<String, Vec<f64>>>,
    chance: Option<&BTreeMap<String, f64>>,
) -> Table {
    let groups = groups(d);
    let mut t = Table::new(
        std::iter::once("configuration".to_string())
            .chain(groups.iter().cloned())
            .collect(),
    );
    for c in configs(d) {
        let cells = groups
            .iter()
            .map(|g| d[c].get(g).map_or("–".into(), |xs| fmt_summary(xs)))
            .collect();
        t.rows.push((Some(c.clone()), cells));
    }
    if let Some(chance) = chance {
        let cells = groups
            .iter()
            .map(|g| chance.get(g).map_or("–".into(), |x| format!("{x:.3}")))
            .collect();
        t.rows.push((Some(ALWAYS_TRUE.to_string()), cells));
    }
    t
}

/// A pruned sweep's decisions: what was compared where, what went on, and what it saved.
fn pruning_blocks(d: &ReportData) -> Vec<Block> {
    let mut out = Vec::new();
    let first = &d.decisions[0];
    let configs: std::collections::BTreeSet<(&str, &str)> = d
        .decisions
        .iter()
        .map(|x| (x.sweep.as_str(), x.config.as_str()))
        .collect();
    let stopped: std::collections::BTreeSet<(&str, &str)> = d
        .decisions
        .iter()
        .filter(|x| x.decision == "pruned")
        .map(|x| (x.sweep.as_str(), x.config.as_str()))
        .collect();
    let (trained, asked) = d.steps;
    let share = if asked > 0 {
        format!(
            " The jobs trained {trained} of the {asked} steps their specs ask for ({:.0} %).",
            100.0 * trained as f64 / asked as f64
        )
    } else {
        String::new()
    };
    out.push(Block::Para(format!(
        "Runs were compared at rungs by {} on {} (each configuration's score is the mean over its seeds; configurations are compared only with those of the same group). Of {} configurations compared, {} stopped at a rung and {} went on.{share} A stopped configuration has no result: the tables and tests of this report hold only runs trained to their end, so its architecture's numbers are those of the configurations the rule kept.",
        first.method,
        first.metric,
        configs.len(),
        stopped.len(),
        configs.len() - stopped.len(),
    )));
    out.push(Block::Para(evidence_sentence(&d.decisions)));
    let mut t = Table::new(
        [
            "rung (step)",
            "configuration",
            "score",
            "rank",
            "compared when decided",
            "decision",
            "outside the top: against the lowest promoted",
        ]
        .map(String::from)
        .into(),
    );
    for x in &d.decisions {
        let decision = if x.tie() {
            "promoted (a tie)".to_string()
        } else {
            x.decision.clone()
        };
        let against = if x.rank <= x.quota {
            "–".to_string()
        } else {
            query::against(x, &d.decisions)
        };
        t.rows.push((
            None,
            vec![
                x.rung.to_string(),
                x.config.clone(),
                format!("{:.4}", x.score),
                x.rank.to_string(),
                x.cohort.to_string(),
                decision,
                against,
            ],
        ));
    }
    out.push(Block::Table(t));
    out
}

/// What the seeds said about the stops: with `evidence`, the rule it acted on and the ties it
/// promoted; without, how many stops the seeds do not bear out at the conventional 5 %.
fn evidence_sentence(decisions: &[crate::store::DecisionRow]) -> String {
    let stopped: Vec<_> = decisions
        .iter()
        .filter(|x| x.decision == "pruned")
        .collect();
    let ties = decisions.iter().filter(|x| x.tie()).count();
    // Borne out: shown worse than a bar that had itself learned something.
    let shown = |x: &&crate::store::DecisionRow, alpha: f64| {
        crate::prune::shown_worse(x.p_worse, x.bar_p_learned, alpha)
    };
    match decisions.iter().find_map(|x| x.evidence) {
        Some(alpha) => format!(
            "With evidence = {alpha}, a configuration outside the rule's top stopped only where a one-sided Welch test of its seeds' scores against those of the lowest configuration the rule promoted at that rung (the bar) found it worse at level {alpha}, and the bar had learned something (its seeds' training loss below the constant predictor's, one-sided t-test at the same level). {}; {} of the {} stopped rest on such tests (a stop decided before the grid set `evidence` may not).",
            match ties {
                0 => "No configuration went on as a tie".to_string(),
                1 => "1 configuration went on as a tie".to_string(),
                t => format!("{t} configurations went on as ties"),
            },
            stopped.iter().filter(|x| shown(x, alpha)).count(),
            stopped.len(),
        ),
        None => {
            // A stop with no bar was not tested (no top there, or stored before the tests
            // were): it is neither borne out nor shown to rest on noise.
            let stopped: Vec<_> = stopped.into_iter().filter(|x| x.bar.is_some()).collect();
            let weak = stopped.iter().filter(|x| !shown(x, 0.05)).count();
            if stopped.is_empty() {
                "No stop was tested against the configurations promoted at its rung.".into()
            } else if weak == 0 {
                format!(
                    "{} borne out by the seeds: a one-sided Welch test of the stopped configuration's seeds against those of the lowest promoted one at its rung (the bar) finds it worse at p < 0.05, and the bar had learned something there (its training loss below the constant predictor's at p < 0.05).",
                    match stopped.len() {
                        1 => "The one stop is".to_string(),
                        n => format!("Each of the {n} stops is"),
                    }
                )
            } else {
                format!(
                    "**{weak} of the {} stop(s) rest on rank alone**: the seeds do not show the stopped configuration worse than the lowest promoted one at its rung (one-sided Welch, p ≥ 0.05, or not testable), or that one had itself learned nothing yet (its training loss not below the constant predictor's at p < 0.05). Where it stopped, the ranking was within the seeds' noise or measured only nearness to chance, and the rule may have stopped the configuration the search would have selected. `evidence = 0.05` in the grid's [prune] table stops only on evidence and trains such configurations on.",
                    stopped.len()
                )
            }
        }
    }
}

/// Adaptive seeds: how many each configuration needed and why it stopped, and each
/// comparison's looks with the boundary it was held to.
fn seeds_blocks(design: &crate::adaptive::Design, r: &crate::adaptive::Replay) -> Vec<Block> {
    use crate::adaptive::Next;
    let mut out = Vec::new();
    let run: u32 = r.groups.values().map(|g| g.seeds).sum();
    let most = r.groups.len() as u32 * design.max;
    let decided = r.comparisons.iter().filter(|s| s.decided.is_some()).count();
    let futile = r.comparisons.iter().filter(|s| s.dropped()).count();
    let futility = match design.futility {
        Some(g) => format!(
            " A comparison stopped asking for seeds once its conditional power fell below {g}: the chance, were the difference to stay at the size its seeds estimate at that look, that the test at {} seeds a side would decide it (current-trend stochastic curtailment: Lan, Simon & Halperin 1982; Lan & Wittes 1988; computed against the fixed-sample critical value at the whole α, which overstates that chance). The rule is non-binding: a futile comparison is still judged at every look, so it removes chances to decide and never adds one; α holds, and what it costs is power. {futile} comparison{} dropped as futile.",
            design.max,
            if futile == 1 { " was" } else { "s were" }
        ),
        None => String::new(),
    };
    out.push(Block::Para(format!(
        "Seeds were run in rounds ({}). After each round every undecided comparison was tested again (a look); a comparison is decided when its Welch p at a look is at most its boundary: the nominal level that spends its share of α by that look's information fraction, 1 / (1/n_A + 1/n_B) over its value at {} seeds a side (Lan & DeMets 1983; the last look, at the maximum, spends what is left). Shares start at α / m over the m comparisons and pass in equal parts to the others when one is decided (Holm's procedure in graphical form, which holds for group-sequential tests: Maurer & Bretz 2013). So the chance of any decision where nothing differs is held at α = {} over all looks and comparisons (up to the approximations docs/adaptive-seeds.md names; simulated, it came out below α). {} round{}{}: {decided} of {} comparisons decided; {run} seeds run of the {most} the design allowed ({:.0} %). The intervals below are fixed-sample ones on every run of the pair: after stopping early they cover a little less than 95 % and the effect is a little overstated; docs/adaptive-seeds.md says more.{futility}",
        design.describe(),
        design.max,
        design.alpha,
        r.rounds,
        if r.rounds == 1 { "" } else { "s" },
        if matches!(r.next, Next::Run(_)) { " so far (a round is running)" } else { "" },
        r.comparisons.len(),
        100.0 * run as f64 / most.max(1) as f64,
    )));
    let mut t = Table::new(
        ["configuration", "seeds", "with a result", "why it stopped"]
            .map(String::from)
            .into(),
    );
    for (g, s) in &r.groups {
        t.rows.push((
            None,
            vec![
                g.clone(),
                s.seeds.to_string(),
                s.results.to_string(),
                s.why(),
            ],
        ));
    }
    out.push(Block::Table(t));
    if r.comparisons.is_empty() {
        out.push(Block::Para(format!(
            "No comparison ({} family) applies to these configurations and test sets: every configuration ran its {} first seeds.",
            design.family.name(),
            design.min
        )));
        return out;
    }
    let mut t = Table::new(
        [
            "test set",
            "group",
            "A",
            "B",
            "looks: n A/B, p vs boundary",
            "decision",
            "A − B [95 % CI], all runs",
            "Hedges' g [95 % CI]",
        ]
        .map(String::from)
        .into(),
    );
    for s in &r.comparisons {
        let c = &s.comparison;
        let looks: Vec<String> = s
            .looks
            .iter()
            .map(|l| match (&l.welch, l.boundary_p) {
                (Ok(w), Some(b)) => format!(
                    "{}/{}: {} {} {}{}",
                    w.n_a,
                    w.n_b,
                    fmt_p(Some(w.p)),
                    if w.p <= b { "≤" } else { ">" },
                    fmt_p(Some(b)),
                    match l.cp {
                        Some(cp) => format!(", conditional power {:.0} %", 100.0 * cp),
                        None => String::new(),
                    }
                ),
                (Ok(w), None) => format!("{}/{}: {} (not judged)", w.n_a, w.n_b, fmt_p(Some(w.p))),
                (Err(e), _) => format!("not testable ({})", e.0),
            })
            .collect();
        let decision = match s.decided {
            Some(k) => format!(
                "decided at look {} (round {}), share of α {:.4}: {}",
                k + 1,
                s.looks[k].round,
                s.looks[k].alpha,
                s.verdict(design.alpha).explained()
            ),
            None => match s.futile {
                Some(k) => format!(
                    "futile at look {} (round {}), conditional power {:.0} % at {} seeds a side: {}",
                    k + 1,
                    s.looks[k].round,
                    100.0 * s.looks[k].cp.unwrap_or(0.0),
                    design.max,
                    s.verdict(design.alpha).explained()
                ),
                None => format!("undecided: {}", s.verdict(design.alpha).explained()),
            },
        };
        let (diff, g) = match &s.last {
            Ok(w) => (
                format!(
                    "{:.3} [{:.3}, {:.3}] (n {}/{})",
                    w.diff, w.ci95.0, w.ci95.1, w.n_a, w.n_b
                ),
                fmt_g(w.hedges_g.as_ref().ok().copied(), w.n_a, w.n_b),
            ),
            Err(e) => (format!("not testable ({})", e.0), "–".into()),
        };
        t.rows.push((
            None,
            vec![
                c.set.clone(),
                c.group.clone(),
                c.a.clone(),
                c.b.clone(),
                looks.join("; "),
                decision,
                diff,
                g,
            ],
        ));
    }
    out.push(Block::Table(t));
    out
}

/// Lays the report out. Figures are drawn here (their SVG text is part of the document).
pub fn layout(d: &ReportData, a: &Analysis) -> Result<Doc> {
    let mut blocks = Vec::new();
    let title = format!(
        "groundlab report: {}",
        if d.scope.is_empty() {
            d.sweep.as_deref().unwrap_or("all sweeps")
        } else {
            &d.scope
        }
    );
    blocks.push(Block::Para(format!("{} runs from {}; F1 of each run's final evaluation. Groups are macro F1 per category (NaN counted as 0), or per systematic set. Tests: two-sided Welch t-tests, Holm–Bonferroni adjusted across all {} pairwise comparisons of this report; effect size Hedges' g. The last row of each table, \"{ALWAYS_TRUE}\", is the F1 of answering true to every pair of the same test sets: the level a run must beat (a run that always answers false scores 0).", a.runs, d.source, a.tests.len())));

    blocks.push(Block::Heading("Summary".into()));
    for s in a.summary() {
        blocks.push(Block::Para(s));
    }

    if !a.warnings.is_empty() {
        blocks.push(Block::Heading("Warnings".into()));
        blocks.push(Block::Warnings(a.warnings.clone()));
    }

    // A pipeline's choice of configurations, with its rule.
    if !d.selections.is_empty() {
        blocks.push(Block::Heading("Selected configurations".into()));
        let mut rules: Vec<(&str, &str, &str)> = d
            .selections
            .iter()
            .map(|s| (s.sweep.as_str(), s.source.as_str(), s.rule.as_str()))
            .collect();
        rules.dedup();
        for (sw, src, rule) in rules {
            blocks.push(Block::Para(format!(
                "{sw}: chosen from {src} by the rule: {rule}."
            )));
        }
        let mut t = Table::new(
            ["sweep", "architecture", "configuration", "score", "n"]
                .map(String::from)
                .into(),
        );
        for s in &d.selections {
            t.rows.push((
                None,
                vec![
                    s.sweep.clone(),
                    s.arch.clone(),
                    s.config.clone(),
                    format!("{:.4}", s.score),
                    s.n.to_string(),
                ],
            ));
        }
        blocks.push(Block::Table(t));
    }

    if !d.decisions.is_empty() {
        blocks.push(Block::Heading("Pruning".into()));
        blocks.extend(pruning_blocks(d));
    }

    if let Some((design, r)) = &a.seeds {
        blocks.push(Block::Heading("Adaptive seeds".into()));
        blocks.extend(seeds_blocks(design, r));
    }

    // Figures and tables per test set; systematic sets share one figure.
    let mut figures = 0;
    let mut figure = |name: &str,
                      title: &str,
                      data: &BTreeMap<String, BTreeMap<String, Vec<f64>>>,
                      chance: Option<&BTreeMap<String, f64>>|
     -> Result<Block> {
        figures += 1;
        Ok(Block::Figure {
            file: format!("figure_{figures}_{name}.svg"),
            title: title.to_string(),
            svg: svg_bars(data, chance)?,
        })
    };
    for set in &a.sets {
        if a.systematic.contains(set) {
            continue;
        }
        let t = set_title(set);
        let chance = d.chance.get(set.as_str());
        blocks.push(Block::Heading(t.clone()));
        blocks.push(figure(set, &t, &a.data[set], chance)?);
        blocks.push(Block::Table(results_table(&a.data[set], chance)));
    }
    if !a.systematic.is_empty() {
        let t = "Systematic split: the five test sets".to_string();
        let mut merged: BTreeMap<String, BTreeMap<String, Vec<f64>>> = BTreeMap::new();
        let mut merged_chance: BTreeMap<String, f64> = BTreeMap::new();
        for s in &a.systematic {
            if let Some(c) = d.chance.get(s.as_str()) {
                merged_chance.extend(c.iter().map(|(k, v)| (k.clone(), *v)));
            }
            for (c, g) in &a.data[s] {
                for (k, v) in g {
                    merged
                        .entry(c.clone())
                        .or_default()
                        .insert(k.clone(), v.clone());
                }
            }
        }
        blocks.push(Block::Heading(t.clone()));
        blocks.push(figure("systematic", &t, &merged, Some(&merged_chance))?);
        blocks.push(Block::Table(results_table(&merged, Some(&merged_chance))));
    }

    // Learning curves from the stored training curves and evaluations.
    if !a.loss_curves.is_empty() {
        blocks.push(Block::Heading("Learning curves".into()));
        blocks.push(Block::Para(
            "Training loss (the mean BCE of each logging window), mean ± sd over each configuration's runs; ln 2 ≈ 0.693 is the constant predictor's at half the pairs positive.".into(),
        ));
        blocks.push(Block::Figure {
            file: "figure_learning_loss.svg".into(),
            title: "Learning curves: training loss".into(),
            svg: svg_curves(&a.loss_curves, "training step", "training loss")?,
        });
        if !a.f1_curves.is_empty() {
            blocks.push(Block::Figure {
                file: "figure_learning_f1.svg".into(),
                title: "Learning curves: F1 on the random split's held-out descriptions (mean over categories)".into(),
                svg: svg_curves(&a.f1_curves, "training step", "F1 (mean over categories)")?,
            });
        }
    }

    blocks.push(Block::Heading("Pairwise tests".into()));
    blocks.push(Block::Para(
        "Each cell: the Holm-adjusted p of the row against the column, Hedges' g with its 95 % interval, and the verdict at the report's α (n.s.: not significant, with the runs per group that 80 % power to detect the observed difference would need).".into(),
    ));
    if a.seeds.is_some() {
        blocks.push(Block::Para(
            "These runs' seeds were added until comparisons were decided: a cell marked \"sequential\" is such a comparison, with the decision of the Adaptive seeds section (its fixed-sample p would not hold). The other cells' p-values are fixed-sample ones on runs whose number the design chose, and are approximate.".into(),
        ));
    }
    for set in &a.sets {
        let m = &a.data[set];
        let configs = configs(m);
        if configs.len() < 2 {
            continue;
        }
        for g in &groups(m) {
            let mut t = Table::new(
                std::iter::once(String::new())
                    .chain(configs[1..].iter().map(|c| c.to_string()))
                    .collect(),
            );
            t.caption = Some(format!("{set} / {g}"));
            t.class = Some("matrix");
            for (i, r) in configs[..configs.len() - 1].iter().enumerate() {
                let cells = configs[1..]
                    .iter()
                    .enumerate()
                    .map(|(j, c)| {
                        if j < i {
                            return String::new();
                        }
                        match a.find(set, g, r, c) {
                            Some(t) => match &t.result {
                                Ok(w) => {
                                    let sign = if &t.a == *r { 1.0 } else { -1.0 };
                                    let gtxt = fmt_g(
                                        w.hedges_g.as_ref().ok().map(|g| sign * g),
                                        w.n_a,
                                        w.n_b,
                                    );
                                    // The verdict is of t.a against t.b: read for the row.
                                    let v = match &t.verdict {
                                        crate::verdict::Verdict::Significant { a_greater } => {
                                            if *a_greater == (sign > 0.0) {
                                                "row > column".to_string()
                                            } else {
                                                "row < column".to_string()
                                            }
                                        }
                                        crate::verdict::Verdict::NotSignificant(p) => {
                                            match p.n_for_80 {
                                                Some(n) => format!("n.s.; 80 % power: n ≈ {n}"),
                                                None => "n.s.".into(),
                                            }
                                        }
                                        other => other.word(),
                                    };
                                    format!("{}, g {gtxt}: {v}", fmt_test_p(t))
                                }
                                Err(e) => format!("not testable ({})", e.0),
                            },
                            None => "–".into(),
                        }
                    })
                    .collect();
                t.rows.push((Some(r.to_string()), cells));
            }
            blocks.push(Block::Table(t));
        }
    }

    blocks.push(Block::Heading("The paper's comparisons".into()));
    if a.comparisons.is_empty() {
        blocks.push(Block::Para(
            "None of the paper's comparisons apply to the architectures and test sets here.".into(),
        ));
    } else {
        let mut table = Table::new(
            [
                "test set",
                "group",
                "A",
                "B",
                "mean A",
                "mean B",
                "A − B [95 % CI]",
                "p (Holm)",
                "Hedges' g [95 % CI]",
                "claim",
                "verdict",
            ]
            .map(String::from)
            .into(),
        );
        for c in &a.comparisons {
            let Some(t) = a.find(&c.set, &c.group, &c.a, &c.b) else {
                continue;
            };
            let (set, g, x, y) = (c.set.clone(), c.group.clone(), c.a.clone(), c.b.clone());
            let cells = match &t.result {
                Ok(w) => {
                    let s = if t.a == c.a { 1.0 } else { -1.0 };
                    let (ma, mb) = if s > 0.0 {
                        (w.mean_a, w.mean_b)
                    } else {
                        (w.mean_b, w.mean_a)
                    };
                    let (lo, hi) = if s > 0.0 {
                        w.ci95
                    } else {
                        (-w.ci95.1, -w.ci95.0)
                    };
                    vec![
                        set,
                        g,
                        x,
                        y,
                        format!("{ma:.3}"),
                        format!("{mb:.3}"),
                        format!("{:.3} [{lo:.3}, {hi:.3}]", s * w.diff),
                        fmt_test_p(t),
                        fmt_g(w.hedges_g.as_ref().ok().map(|g| s * g), w.n_a, w.n_b),
                        c.claim.to_string(),
                        c.verdict.explained(),
                    ]
                }
                Err(_) => vec![
                    set,
                    g,
                    x,
                    y,
                    "".into(),
                    "".into(),
                    "".into(),
                    "".into(),
                    "".into(),
                    c.claim.to_string(),
                    c.verdict.explained(),
                ],
            };
            table.rows.push((None, cells));
        }
        blocks.push(Block::Table(table));
    }

    blocks.push(Block::Heading(
        "The paper's numbers (10 seeds) beside ours".into(),
    ));
    let mut numbers = Table::new(["what", "paper", "ours"].map(String::from).into());
    let pooled = |set: &str, archs: &[&str], g: &str| {
        let xs = a.pooled(set, archs, g);
        if xs.is_empty() {
            return "not in this sweep".to_string();
        }
        let s = query::summarize(&xs);
        format!(
            "{:.3}{} (n = {})",
            s.mean,
            s.sd.map(|d| format!(" ± {d:.3}")).unwrap_or_default(),
            s.n
        )
    };
    let tr = [
        "transformer_ut",
        "transformer_ut_wa",
        "transformer_tft",
        "transformer_tft_wa",
    ];
    let sft = ["transformer_sft", "transformer_sft_wa"];
    let lstm = ["lstm_flat", "lstm_factored"];
    for (what, paper, archs, g) in [
        (
            "random split, UT/TFT ± WA, basic",
            "1.00 ± 0.003",
            &tr[..],
            DescrCategory::Basic,
        ),
        (
            "random split, UT/TFT ± WA, spatial",
            "0.96 ± 0.020",
            &tr[..],
            DescrCategory::Spatial,
        ),
        (
            "random split, UT/TFT ± WA, temporal",
            "0.96 ± 0.009",
            &tr[..],
            DescrCategory::Temporal,
        ),
        (
            "random split, UT/TFT ± WA, spatio-temporal",
            "0.89 ± 0.027",
            &tr[..],
            DescrCategory::SpatioTemporal,
        ),
        (
            "random split, SFT ± WA, spatio-temporal",
            "0.75 ± 0.020",
            &sft[..],
            DescrCategory::SpatioTemporal,
        ),
        (
            "random split, LSTMs, spatio-temporal",
            "0.80 ± 0.019",
            &lstm[..],
            DescrCategory::SpatioTemporal,
        ),
    ] {
        numbers.rows.push((
            None,
            vec![
                what.to_string(),
                paper.to_string(),
                pooled(&TestSet::Random.name(), archs, g.name()),
            ],
        ));
    }
    for (set, paper) in [
        ("3", "−0.14 / −0.15 / −0.20"),
        ("5", "+0.71 / +0.45 / +0.52"),
    ] {
        let ours = ["ut", "sft", "tft"]
            .map(|m| {
                a.set_delta(
                    set,
                    &format!("transformer_{m}_wa"),
                    &format!("transformer_{m}"),
                )
                .map_or("not in this sweep".into(), |x| format!("{x:+.2}"))
            })
            .join(" / ");
        numbers.rows.push((
            None,
            vec![
                format!("systematic split {set}: WA − non-WA (UT / SFT / TFT)"),
                paper.to_string(),
                ours,
            ],
        ));
    }
    blocks.push(Block::Table(numbers));
    Ok(Doc { title, blocks })
}
