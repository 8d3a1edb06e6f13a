//! The description set D (docs/spec/LANGUAGE.md §7): 2,672 sentences in four categories, numbered by
//! their rank in byte order of the text (the order `worker descriptions` prints). Built once.

use super::bits::Bits;
use super::sentence::*;
use groundlab_shared::spec::DescrCategory;
use std::collections::HashMap;
use std::sync::OnceLock;

/// Index of a description in sorted order.
pub type DescrId = u16;
pub const N_DESCRIPTIONS: usize = 2672;
/// A set of descriptions.
pub type DBits = Bits<42>;
const NONE: u16 = u16::MAX;

#[derive(Clone, Debug)]
pub struct Description {
    pub text: String,
    pub sentence: Sentence,
    pub category: DescrCategory,
}

/// Stride of one predicate's block in the present-form predicate bitset.
pub const PRED_STRIDE: usize = 320;
/// Stride of one predicate's block in the past-reference bitset.
pub const REF_STRIDE: usize = 192;

pub struct DescriptionSet {
    list: Vec<Description>,
    by_text: HashMap<String, DescrId>,
    /// Global present-form index (pred · 320 + THING_A index) → D id, for `P …` and `was P …`.
    pred_to_d: [Vec<u16>; 2],
    /// Global past-reference index (pred · 192 + index) → D id, for `P … was …` and `was P … was …`.
    ref_to_d: [Vec<u16>; 2],
}

pub fn descriptions() -> &'static DescriptionSet {
    static SET: OnceLock<DescriptionSet> = OnceLock::new();
    SET.get_or_init(DescriptionSet::build)
}

fn category(s: &Sentence) -> DescrCategory {
    match (s.is_spatial(), s.is_temporal()) {
        (false, false) => DescrCategory::Basic,
        (true, false) => DescrCategory::Spatial,
        (false, true) => DescrCategory::Temporal,
        (true, true) => DescrCategory::SpatioTemporal,
    }
}

impl DescriptionSet {
    fn build() -> DescriptionSet {
        let mut sentences = Vec::with_capacity(N_DESCRIPTIONS);
        for pred in PREDS {
            for i in 0..N_THING_A {
                let obj = Obj::from_thing_a(i);
                let dropped = pred == Pred::Grow
                    && matches!(obj, Obj::Noun(n) | Obj::Coloured(_, n) if !grow_noun_allowed(n));
                if !dropped {
                    sentences.extend([false, true].map(|was| Sentence { was, pred, obj }));
                }
            }
            for i in 0..N_PAST_REF {
                let obj = Obj::from_past_ref(i);
                sentences.extend([false, true].map(|was| Sentence { was, pred, obj }));
            }
        }
        let mut list: Vec<Description> = sentences
            .into_iter()
            .map(|sentence| Description {
                text: sentence.text(),
                category: category(&sentence),
                sentence,
            })
            .collect();
        list.sort_by(|a, b| a.text.cmp(&b.text));
        assert_eq!(list.len(), N_DESCRIPTIONS);
        let mut pred_to_d = [vec![NONE; 3 * PRED_STRIDE], vec![NONE; 3 * PRED_STRIDE]];
        let mut ref_to_d = [vec![NONE; 3 * REF_STRIDE], vec![NONE; 3 * REF_STRIDE]];
        let mut by_text = HashMap::with_capacity(N_DESCRIPTIONS);
        for (id, d) in list.iter().enumerate() {
            let s = d.sentence;
            let p = s.pred as usize;
            if s.obj.is_past_ref() {
                ref_to_d[s.was as usize][p * REF_STRIDE + s.obj.index()] = id as u16;
            } else {
                pred_to_d[s.was as usize][p * PRED_STRIDE + s.obj.index()] = id as u16;
            }
            by_text.insert(d.text.clone(), id as DescrId);
        }
        DescriptionSet {
            list,
            by_text,
            pred_to_d,
            ref_to_d,
        }
    }

    pub fn len(&self) -> usize {
        self.list.len()
    }

    pub fn is_empty(&self) -> bool {
        self.list.is_empty()
    }

    pub fn all(&self) -> &[Description] {
        &self.list
    }

    pub fn get(&self, id: DescrId) -> &Description {
        &self.list[id as usize]
    }

    pub fn id(&self, text: &str) -> Option<DescrId> {
        self.by_text.get(text).copied()
    }

    pub fn of_category(&self, c: DescrCategory) -> impl Iterator<Item = DescrId> + '_ {
        (0..self.list.len() as u16).filter(move |&i| self.list[i as usize].category == c)
    }

    /// D id of a present-form predicate sentence (`was` prefixed or not), if it is in D.
    #[inline]
    pub fn pred_id(&self, was: bool, global: usize) -> Option<DescrId> {
        Some(self.pred_to_d[was as usize][global]).filter(|&i| i != NONE)
    }

    /// D id of a past-reference sentence (`was` prefixed or not).
    #[inline]
    pub fn ref_id(&self, was: bool, global: usize) -> Option<DescrId> {
        Some(self.ref_to_d[was as usize][global]).filter(|&i| i != NONE)
    }

    pub fn texts<'a>(&'a self, set: &'a DBits) -> impl Iterator<Item = &'a str> + 'a {
        set.ones().map(|i| self.list[i].text.as_str())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counts_per_category() {
        let d = descriptions();
        assert_eq!(d.len(), 2672);
        let n = |c| d.of_category(c).count();
        assert_eq!(n(DescrCategory::Basic), 152);
        assert_eq!(n(DescrCategory::Spatial), 156);
        assert_eq!(n(DescrCategory::Temporal), 648);
        assert_eq!(n(DescrCategory::SpatioTemporal), 1716);
    }

    #[test]
    fn category_rule_on_words_and_known_sentences() {
        let d = descriptions();
        for desc in d.all() {
            let w: Vec<&str> = desc.text.split(' ').collect();
            let spatial = w.contains(&"of") || w.contains(&"most");
            let temporal = w.contains(&"grow") || w.contains(&"shake") || w.contains(&"was");
            assert_eq!(desc.sentence.is_spatial(), spatial, "{}", desc.text);
            assert_eq!(desc.sentence.is_temporal(), temporal, "{}", desc.text);
            assert!((2..=8).contains(&w.len()));
        }
        for (text, cat) in [
            ("grasp red dog", DescrCategory::Basic),
            ("grasp left most thing", DescrCategory::Spatial),
            ("grow living thing", DescrCategory::Temporal),
            (
                "was grasp thing was left of living thing",
                DescrCategory::SpatioTemporal,
            ),
            ("grow thing left of sofa", DescrCategory::SpatioTemporal),
            ("shake was bottom most thing", DescrCategory::SpatioTemporal),
        ] {
            let id = d.id(text).unwrap_or_else(|| panic!("{text} missing"));
            assert_eq!(d.get(id).category, cat, "{text}");
        }
        for absent in [
            "grow sofa",
            "grow red furniture",
            "grasp thing right most",
            "dog left of cat",
        ] {
            assert!(d.id(absent).is_none(), "{absent}");
        }
        let max = d.all().iter().map(|x| x.text.split(' ').count()).max();
        assert_eq!(max, Some(8));
    }

    #[test]
    fn ids_are_sorted_order() {
        let d = descriptions();
        assert!(d.all().windows(2).all(|w| w[0].text < w[1].text));
    }
}
