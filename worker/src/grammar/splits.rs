//! Train/test splits of D (docs/spec/LANGUAGE.md §8): the seeded random split (15 % of each category)
//! and the systematic split with its two presets, defined by the code's string rules.

use super::descriptions::{descriptions, DescrId};
use crate::rng::{mix_seed, Seeded, Source};
use groundlab_shared::spec::{DescrCategory, SplitSpec, SystematicPreset};

/// A named test set (`random`, or the systematic `1` … `5`).
#[derive(Clone, Debug, PartialEq)]
pub struct TestSet {
    pub name: String,
    pub ids: Vec<DescrId>,
}

#[derive(Clone, Debug, PartialEq)]
pub struct Split {
    /// Training descriptions, in id order.
    pub train: Vec<DescrId>,
    pub tests: Vec<TestSet>,
}

impl Split {
    pub fn new(spec: SplitSpec) -> Split {
        match spec {
            SplitSpec::Random { seed } => random(seed),
            SplitSpec::Systematic { preset } => systematic(preset),
        }
    }

    /// Every description in some test set, in id order, without repeats.
    pub fn test_union(&self) -> Vec<DescrId> {
        let mut v: Vec<DescrId> = self
            .tests
            .iter()
            .flat_map(|t| t.ids.iter().copied())
            .collect();
        v.sort_unstable();
        v.dedup();
        v
    }
}

fn random(seed: u64) -> Split {
    let d = descriptions();
    let mut test = Vec::new();
    for (k, cat) in DescrCategory::ALL.into_iter().enumerate() {
        let mut ids: Vec<DescrId> = d.of_category(cat).collect();
        let n = ids.len() * 15 / 100;
        let mut rng = Seeded::new(mix_seed(seed, 0x5311_7000 + k as u64), 0);
        // Partial Fisher–Yates: the first n entries are a uniform sample without replacement.
        for i in 0..n {
            let j = i + rng.index(ids.len() - i);
            ids.swap(i, j);
        }
        test.extend_from_slice(&ids[..n]);
    }
    test.sort_unstable();
    let train = (0..d.len() as DescrId)
        .filter(|i| test.binary_search(i).is_err())
        .collect();
    Split {
        train,
        tests: vec![TestSet {
            name: "random".into(),
            ids: test,
        }],
    }
}

/// One systematic rule: what it removes from train, and which of those form its test set.
struct Rule {
    removed: fn(&str, &[&str], SystematicPreset) -> bool,
    test: fn(&str, &[&str], SystematicPreset) -> bool,
}

fn has_word(w: &[&str], x: &str) -> bool {
    w.contains(&x)
}

const PLANT_TYPES: [&str; 10] = [
    "cactus",
    "carnivorous",
    "flower",
    "tree",
    "bush",
    "grass",
    "algae",
    "tea",
    "rose",
    "bonsai",
];

const RULES: [Rule; 5] = [
    Rule {
        removed: |s, _, p| match p {
            SystematicPreset::Code => ["blue cat", "red door", "green algae"]
                .iter()
                .any(|x| s.contains(x)),
            SystematicPreset::Paper => ["red cat", "blue door", "green cactus"]
                .iter()
                .any(|x| s.contains(x)),
        },
        test: |s, _, p| {
            let excluded = match p {
                SystematicPreset::Code => "grow green algae",
                SystematicPreset::Paper => "grow green cactus",
            };
            !s.contains("was") && !s.contains(excluded)
        },
    },
    Rule {
        removed: |s, w, _| {
            PLANT_TYPES.iter().any(|t| has_word(w, t))
                && s.contains("grow")
                && !s.contains("most")
                && !s.contains(" of")
        },
        test: |s, _, _| !s.contains("was"),
    },
    Rule {
        removed: |s, _, p| match p {
            SystematicPreset::Code => s.contains("bottom most"),
            SystematicPreset::Paper => s.contains("right of"),
        },
        test: |_, w, _| w[0] != "was" && w.get(2) != Some(&"was"),
    },
    Rule {
        removed: |s, _, _| s.contains("was left of"),
        test: |_, w, _| w[0] != "was",
    },
    Rule {
        removed: |s, _, _| s.contains("was grasp"),
        test: |s, _, _| !s.contains("most") && !s.contains(" of"),
    },
];

fn systematic(preset: SystematicPreset) -> Split {
    let d = descriptions();
    let mut removed_any = vec![false; d.len()];
    let mut tests: Vec<TestSet> = (1..=5)
        .map(|k| TestSet {
            name: k.to_string(),
            ids: Vec::new(),
        })
        .collect();
    for (id, desc) in d.all().iter().enumerate() {
        let s = desc.text.as_str();
        let w: Vec<&str> = s.split(' ').collect();
        for (rule, test) in RULES.iter().zip(tests.iter_mut()) {
            if (rule.removed)(s, &w, preset) {
                removed_any[id] = true;
                if (rule.test)(s, &w, preset) {
                    test.ids.push(id as DescrId);
                }
            }
        }
    }
    let train = (0..d.len())
        .filter(|&i| !removed_any[i])
        .map(|i| i as DescrId)
        .collect();
    Split { train, tests }
}

/// How many descriptions each systematic rule removes (for `dataset info` and the tests).
pub fn systematic_removed_counts(preset: SystematicPreset) -> [usize; 5] {
    let d = descriptions();
    let mut n = [0; 5];
    for desc in d.all() {
        let w: Vec<&str> = desc.text.split(' ').collect();
        for (k, rule) in RULES.iter().enumerate() {
            n[k] += (rule.removed)(&desc.text, &w, preset) as usize;
        }
    }
    n
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sizes(s: &Split) -> Vec<usize> {
        s.tests.iter().map(|t| t.ids.len()).collect()
    }

    #[test]
    fn random_split_sizes_per_category_and_seeding() {
        let s = Split::new(SplitSpec::Random { seed: 7 });
        let d = descriptions();
        let per = |c| {
            s.tests[0]
                .ids
                .iter()
                .filter(|&&i| d.get(i).category == c)
                .count()
        };
        assert_eq!(per(DescrCategory::Basic), 22);
        assert_eq!(per(DescrCategory::Spatial), 23);
        assert_eq!(per(DescrCategory::Temporal), 97);
        assert_eq!(per(DescrCategory::SpatioTemporal), 257);
        assert_eq!(s.train.len(), 2273);
        assert_eq!(s, Split::new(SplitSpec::Random { seed: 7 }));
        assert_ne!(s, Split::new(SplitSpec::Random { seed: 8 }));
    }

    #[test]
    fn systematic_code_preset() {
        let s = Split::new(SplitSpec::Systematic {
            preset: SystematicPreset::Code,
        });
        assert_eq!(
            systematic_removed_counts(SystematicPreset::Code),
            [16, 80, 12, 228, 464]
        );
        assert_eq!(sizes(&s), vec![7, 40, 6, 114, 152]);
        assert_eq!(s.train.len(), 1917);
        assert_eq!(s.test_union().len(), 319);
        let d = descriptions();
        let names = |k: usize| -> Vec<&str> {
            s.tests[k]
                .ids
                .iter()
                .map(|&i| d.get(i).text.as_str())
                .collect()
        };
        assert_eq!(
            names(0),
            vec![
                "grasp blue cat",
                "grasp green algae",
                "grasp red door",
                "grow blue cat",
                "shake blue cat",
                "shake green algae",
                "shake red door"
            ]
        );
        let mut t3 = names(2);
        t3.sort();
        assert_eq!(
            t3,
            vec![
                "grasp bottom most thing",
                "grasp was bottom most thing",
                "grow bottom most thing",
                "grow was bottom most thing",
                "shake bottom most thing",
                "shake was bottom most thing",
            ]
        );
        for t in &s.tests {
            assert!(t.ids.iter().all(|i| s.train.binary_search(i).is_err()));
        }
    }

    #[test]
    fn systematic_paper_preset() {
        let s = Split::new(SplitSpec::Systematic {
            preset: SystematicPreset::Paper,
        });
        assert_eq!(
            systematic_removed_counts(SystematicPreset::Paper),
            [16, 80, 456, 228, 464]
        );
        assert_eq!(sizes(&s), vec![7, 40, 114, 114, 152]);
        assert_eq!(s.train.len(), 1547);
        assert_eq!(s.test_union().len(), 427);
    }
}
