//! The instantaneous grammar evaluated on one scene (docs/spec/LANGUAGE.md §4–§5): every predicate
//! sentence, plus the helper sentences the temporal logic can use (§6.3: `N R of M` and
//! `N R most` with N a type or `furniture`, M any noun but `thing` / `living thing`).
//! Predicates and relations are computed once per step as 3-bit object masks; sentence
//! truth is then a mask test, with no strings involved.

use super::bits::Bits;
use super::descriptions::PRED_STRIDE;
use super::sentence::*;
use crate::env::{Category, ObjType, World, N_OBJECTS, N_TYPES};
use std::sync::OnceLock;

pub type PredBits = Bits<15>;
/// 33 subjects × a 192-bit block (148 used: 4 × 36 `R of M`, then 4 `R most`).
pub type HelperBits = Bits<99>;
pub const HELPER_STRIDE: usize = 192;
pub const N_SUBJECTS: usize = 33;
/// Subject 32 is the word `furniture`; subjects 0..32 are the type nouns.
pub const SUBJECT_FURNITURE: usize = 32;
/// Referents M of helper sentences.
pub const N_REFERENTS: usize = 36;

/// Noun of helper referent `m` (types, then animal, plant, furniture, supply).
pub fn referent_noun(m: usize) -> u8 {
    if m < 32 {
        m as u8
    } else {
        m as u8 + 2
    }
}

pub fn subject_noun(s: usize) -> u8 {
    if s == SUBJECT_FURNITURE {
        FURNITURE
    } else {
        s as u8
    }
}

/// The sentences true in one scene.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Inst {
    /// Present-form predicate sentences, index `pred · 320 + THING_A index`.
    pub pred: PredBits,
    pub helper: HelperBits,
    /// Per predicate, the subjects that are targets of past references (§6.1 step 1): the
    /// type nouns of the objects that satisfy it, and `furniture` if one of them is furniture.
    pub targets: [u64; 3],
}

struct Tables {
    /// Per one-hot type: the nouns containing it.
    nouns_of_type: [u64; N_TYPES],
    /// Per one-hot type: its noun index.
    noun_of_type: [u8; N_TYPES],
}

fn tables() -> &'static Tables {
    static T: OnceLock<Tables> = OnceLock::new();
    T.get_or_init(|| Tables {
        nouns_of_type: std::array::from_fn(|t| nouns_of_type(ObjType(t as u8))),
        noun_of_type: std::array::from_fn(|t| type_noun(ObjType(t as u8))),
    })
}

/// Per-step object masks: which objects each noun denotes, satisfy each predicate, etc.
struct Facts {
    noun_mask: [u8; N_NOUNS],
    first: [u8; N_NOUNS],
    colour_mask: [u8; 3],
    /// `rel[R][j]`: objects o with R(o, object j).
    rel: [[u8; N_OBJECTS]; 4],
    most: [u8; 4],
}

impl Facts {
    fn of(w: &World) -> Facts {
        let t = tables();
        let mut noun_mask = [0u8; N_NOUNS];
        let mut colour_mask = [0u8; 3];
        for (i, o) in w.objects.iter().enumerate() {
            let mut ns = t.nouns_of_type[o.kind.index()];
            while ns != 0 {
                noun_mask[ns.trailing_zeros() as usize] |= 1 << i;
                ns &= ns - 1;
            }
            colour_mask[o.colour.index()] |= 1 << i;
        }
        let first = noun_mask.map(|m| m.trailing_zeros() as u8);
        let mut rel = [[0u8; N_OBJECTS]; 4];
        let mut most = [0u8; 4];
        for r in RELS {
            for (o, ob) in w.objects.iter().enumerate() {
                for (j, oj) in w.objects.iter().enumerate() {
                    if r.holds(ob.pos, oj.pos) {
                        rel[r as usize][j] |= 1 << o;
                    }
                }
                let beats_all = w.objects.iter().all(|e| r.at_least(ob.pos, e.pos))
                    && r.at_least(ob.pos, w.agent);
                if beats_all {
                    most[r as usize] |= 1 << o;
                }
            }
        }
        Facts {
            noun_mask,
            first,
            colour_mask,
            rel,
            most,
        }
    }

    /// Objects x such that `x R of N` holds (N's first object as referent).
    #[inline]
    fn rel_of(&self, r: Rel, noun: u8) -> u8 {
        let m = self.noun_mask[noun as usize];
        if m == 0 {
            0
        } else {
            self.rel[r as usize][self.first[noun as usize] as usize]
        }
    }
}

/// Evaluates the instantaneous grammar on the scene.
pub fn instant(w: &World) -> Inst {
    let f = Facts::of(w);
    let t = tables();
    let mut inst = Inst::default();
    let held: [u8; 3] = std::array::from_fn(|p| {
        w.objects.iter().enumerate().fold(0u8, |m, (i, o)| {
            let on = [o.grasped, o.grow, o.shake][p];
            m | (on as u8) << i
        })
    });
    for (p, &h) in held.iter().enumerate() {
        if h == 0 {
            continue;
        }
        let base = p * PRED_STRIDE;
        for n in 0..N_NOUNS {
            let hn = h & f.noun_mask[n];
            if hn != 0 {
                inst.pred.set(base + Obj::Noun(n as u8).index());
                for c in 0..3 {
                    if hn & f.colour_mask[c] != 0 {
                        inst.pred.set(base + 38 + c * 38 + n);
                    }
                }
            }
        }
        for r in RELS {
            for n in 0..N_NOUNS as u8 {
                if h & f.rel_of(r, n) != 0 {
                    inst.pred.set(
                        base + Obj::RelOf {
                            rel: r,
                            noun: n,
                            past: false,
                        }
                        .index(),
                    );
                }
            }
            if h & f.most[r as usize] != 0 {
                inst.pred.set(
                    base + Obj::Most {
                        rel: r,
                        past: false,
                    }
                    .index(),
                );
            }
        }
        for (i, o) in w.objects.iter().enumerate() {
            if h >> i & 1 == 1 {
                inst.targets[p] |= 1 << t.noun_of_type[o.kind.index()];
                if o.kind.category() == Category::Furniture {
                    inst.targets[p] |= 1 << SUBJECT_FURNITURE;
                }
            }
        }
    }
    let mut subjects = 0u64;
    for o in &w.objects {
        subjects |= 1 << t.noun_of_type[o.kind.index()];
        if o.kind.category() == Category::Furniture {
            subjects |= 1 << SUBJECT_FURNITURE;
        }
    }
    while subjects != 0 {
        let s = subjects.trailing_zeros() as usize;
        subjects &= subjects - 1;
        let ms = f.noun_mask[subject_noun(s) as usize];
        let base = s * HELPER_STRIDE;
        for r in RELS {
            for m in 0..N_REFERENTS {
                if ms & f.rel_of(r, referent_noun(m)) != 0 {
                    inst.helper.set(base + r as usize * N_REFERENTS + m);
                }
            }
            if ms & f.most[r as usize] != 0 {
                inst.helper.set(base + 4 * N_REFERENTS + r as usize);
            }
        }
    }
    inst
}

/// The text of a global helper index.
pub fn helper_text(global: usize) -> String {
    let (s, l) = (global / HELPER_STRIDE, global % HELPER_STRIDE);
    let subj = NOUNS[subject_noun(s) as usize];
    if l < 4 * N_REFERENTS {
        let (r, m) = (RELS[l / N_REFERENTS], l % N_REFERENTS);
        format!(
            "{subj} {} of {}",
            r.name(),
            NOUNS[referent_noun(m) as usize]
        )
    } else {
        format!("{subj} {} most", RELS[l - 4 * N_REFERENTS].name())
    }
}

/// The text of a global present-form predicate index.
pub fn pred_text(global: usize) -> String {
    let (p, i) = (global / PRED_STRIDE, global % PRED_STRIDE);
    Sentence {
        was: false,
        pred: PREDS[p],
        obj: Obj::from_thing_a(i),
    }
    .text()
}

impl Inst {
    /// All sentences as text, sorted (for tests and debugging).
    pub fn texts(&self) -> Vec<String> {
        let mut v: Vec<String> = self.pred.ones().map(pred_text).collect();
        v.extend(self.helper.ones().map(helper_text));
        v.sort();
        v
    }
}
