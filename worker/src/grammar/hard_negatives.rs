//! The hard-negative rule of the control experiment (docs/spec/LANGUAGE.md §10, [INFER]): a trace
//! where description W is false is a *hard* negative for W when (a) some scene object
//! matches W's noun phrase (the object noun with its colour, or the referent noun of a
//! `thing R of N` form; `R most thing` names `thing`, which every object matches), or (b) the
//! trace's true descriptions include one with W's predicate word and W's tense (leading `was`).

use super::descriptions::{descriptions, DBits, DescrId};
use super::sentence::{noun_types, Obj};
use crate::env::{Colour, ObjType, N_OBJECTS};
use std::sync::OnceLock;

/// Per (predicate, leading `was`), the descriptions that share them.
fn families() -> &'static [[DBits; 2]; 3] {
    static F: OnceLock<[[DBits; 2]; 3]> = OnceLock::new();
    F.get_or_init(|| {
        let mut f = [[DBits::default(); 2]; 3];
        for (id, d) in descriptions().all().iter().enumerate() {
            f[d.sentence.pred as usize][d.sentence.was as usize].set(id);
        }
        f
    })
}

/// Whether a trace with these objects and these (final) true descriptions is a hard negative
/// for `w`. A trace where `w` is true is never a negative.
pub fn is_hard_negative(
    w: DescrId,
    objects: &[(ObjType, Colour); N_OBJECTS],
    labels: &DBits,
) -> bool {
    if labels.get(w as usize) {
        return false;
    }
    let s = descriptions().get(w).sentence;
    let (noun, colour) = match s.obj {
        Obj::Noun(n) => (n, None),
        Obj::Coloured(c, n) => (n, Some(c)),
        Obj::RelOf { noun, .. } => (noun, None),
        Obj::Most { .. } => (super::sentence::THING, None),
    };
    let mask = noun_types(noun);
    let object_match = objects
        .iter()
        .any(|&(t, c)| mask >> t.index() & 1 == 1 && colour.is_none_or(|x| x == c));
    let family = &families()[s.pred as usize][s.was as usize];
    object_match || !labels.and(family).is_empty()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rule_cases() {
        let d = descriptions();
        let t = |n| ObjType::from_name(n).unwrap();
        let scene = [
            (t("dog"), Colour::Red),
            (t("sofa"), Colour::Blue),
            (t("water"), Colour::Green),
        ];
        let none = DBits::default();
        let id = |s| d.id(s).unwrap();
        assert!(is_hard_negative(id("grasp red dog"), &scene, &none));
        assert!(!is_hard_negative(id("grasp blue dog"), &scene, &none));
        assert!(is_hard_negative(
            id("grasp thing left of sofa"),
            &scene,
            &none
        ));
        assert!(!is_hard_negative(
            id("grasp thing left of cat"),
            &scene,
            &none
        ));
        let mut labels = DBits::default();
        labels.set(id("was grasp blue cat") as usize);
        assert!(is_hard_negative(id("was grasp red cat"), &scene, &labels));
        assert!(
            !is_hard_negative(id("grasp red cat"), &scene, &labels),
            "tense differs"
        );
        assert!(
            !is_hard_negative(id("was grasp blue cat"), &scene, &labels),
            "true: not a negative"
        );
    }
}
