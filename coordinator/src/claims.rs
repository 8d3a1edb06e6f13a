//! The comparisons the paper makes between architectures (docs/spec/EXPERIMENTS.md §7.5,
//! §8): which pairs, on which test set and group, in which direction and, where it says,
//! by how much. The report judges them; adaptive seeds decide how many runs they need.

use crate::verdict::Claim;
use groundlab_shared::spec::{Arch, DescrCategory, TestSet};
use std::str::FromStr;

/// One comparison the paper makes: A against B on a test set's group.
#[derive(Clone, Debug, PartialEq)]
pub struct PaperComparison {
    pub set: String,
    pub group: String,
    pub a: String,
    pub b: String,
    /// The claim in words.
    pub claim: &'static str,
    /// What the paper found for A − B (`None`: it gives no direction).
    pub direction: Option<Claim>,
}

/// The paper's comparisons that data with configurations `has(set, config)` can answer,
/// with the direction and, where the paper gives the numbers (docs/spec/EXPERIMENTS.md
/// §7.5, §8), the size it found.
pub fn paper_comparisons(has: impl Fn(&str, &str) -> bool) -> Vec<PaperComparison> {
    let mut out = Vec::new();
    let st = DescrCategory::SpatioTemporal.name().to_string();
    let random = TestSet::Random.name();
    let random = random.as_str();
    let mut push =
        |set: &str, group: String, a: &str, b: &str, why: &'static str, c: Option<Claim>| {
            if has(set, a) && has(set, b) {
                out.push(PaperComparison {
                    set: set.to_string(),
                    group,
                    a: a.to_string(),
                    b: b.to_string(),
                    claim: why,
                    direction: c,
                });
            }
        };
    let greater = |effect: Option<f64>| {
        Some(Claim {
            a_greater: effect.is_none_or(|e| e > 0.0),
            effect,
        })
    };
    push(
        random,
        st.clone(),
        "transformer_ut",
        "transformer_ut_wa",
        "paper: UT-WA is worse than UT on spatio-temporal (p = 2.38e-10)",
        greater(None),
    );
    // WA − non-WA: split 3 −0.14 / −0.15 / −0.20, split 5 +0.71 / +0.45 / +0.52 (UT / SFT /
    // TFT); split 4 significant, its direction not given.
    for (s, effects) in [
        ("3", Some([-0.14, -0.15, -0.20])),
        ("4", None),
        ("5", Some([0.71, 0.45, 0.52])),
    ] {
        for (k, (x, y)) in [
            ("transformer_ut_wa", "transformer_ut"),
            ("transformer_sft_wa", "transformer_sft"),
            ("transformer_tft_wa", "transformer_tft"),
        ]
        .into_iter()
        .enumerate()
        {
            let claim = effects.map(|e| Claim {
                a_greater: e[k] > 0.0,
                effect: Some(e[k]),
            });
            push(
                s,
                s.to_string(),
                x,
                y,
                "paper: WA vs non-WA on systematic splits 3–5 (p < 1e-4)",
                claim,
            );
        }
    }
    // Random split, spatio-temporal: UT/TFT ± WA 0.89, SFT 0.75, LSTMs 0.80.
    for x in ["transformer_ut", "transformer_tft"] {
        push(
            random,
            st.clone(),
            x,
            "transformer_sft",
            "paper: UT/TFT beat SFT on spatio-temporal",
            greater(Some(0.89 - 0.75)),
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
                greater(Some(0.89 - 0.80)),
            );
        }
    }
    out
}

/// Where a configuration label (`transformer_ut`, `lstm_flat 64/1/4 lr 1e-4`) goes in the
/// paper's order of architectures; labels of no known architecture last.
pub fn arch_rank(label: &str) -> usize {
    let arch = label.split(' ').next().unwrap_or(label);
    Arch::from_str(arch)
        .ok()
        .and_then(|a| Arch::ALL.iter().position(|x| *x == a))
        .unwrap_or(usize::MAX)
}

/// Where a group goes: the four categories in the paper's order, then others by name.
pub fn group_rank(g: &str) -> (usize, String) {
    match DescrCategory::ALL.iter().position(|c| c.name() == g) {
        Some(i) => (i, String::new()),
        None => (10, g.to_string()),
    }
}
