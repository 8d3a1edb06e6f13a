//! The string-level temporal logic of docs/spec/LANGUAGE.md §6.1, with every quirk of §6.2, run on
//! interned indices. Sentence families map onto separate bitsets:
//!
//! | family (string form)                     | where it lives        |
//! |------------------------------------------|-----------------------|
//! | `P …` (instantaneous)                    | `Inst::pred`          |
//! | helpers `N R of M`, `N R most`           | `Inst::helper`        |
//! | `P thing was R of X`, `P was R most thing` (REF) | `RefBits`     |
//! | `was N R of M`, `was N R most` (NEWC)    | `buf_was_helper`      |
//! | `was P …` (NEWP of a predicate sentence) | `buf_was_pred`        |
//! | `was P thing was …` (NEWP of a REF)      | `buf_was_ref`         |
//!
//! BUF is the union of the four `buf_*` sets; its insertion order never affects truth.

use super::bits::Bits;
use super::descriptions::{descriptions, DBits, PRED_STRIDE, REF_STRIDE};
use super::instant::{HelperBits, Inst, PredBits, HELPER_STRIDE, N_REFERENTS};
use super::sentence::*;
use crate::env::ObjType;
use std::sync::OnceLock;

pub type RefBits = Bits<9>;

#[derive(Clone, Debug, Default, PartialEq)]
pub struct Temporal {
    prev_pred: PredBits,
    prev_helper: HelperBits,
    prev_ref: RefBits,
    buf_was_helper: HelperBits,
    buf_was_pred: PredBits,
    buf_was_ref: RefBits,
    buf_ref: RefBits,
}

/// Per helper-block offset, the REF sentences (within one predicate's 192-bit block) that a
/// buffered `was o …` entry yields, expansions included (§6.1 step 2).
fn ref_map() -> &'static [[u64; 3]; HELPER_STRIDE] {
    static M: OnceLock<[[u64; 3]; HELPER_STRIDE]> = OnceLock::new();
    M.get_or_init(|| {
        let mut map = [[0u64; 3]; HELPER_STRIDE];
        for (l, slot) in map.iter_mut().enumerate().take(4 * N_REFERENTS + 4) {
            let mut b = Bits::<3>::default();
            if l < 4 * N_REFERENTS {
                let rel = RELS[l / N_REFERENTS];
                let x = super::instant::referent_noun(l % N_REFERENTS);
                let mut nouns = vec![x, THING];
                if x < 32 {
                    let t = ObjType::from_name(NOUNS[x as usize]).expect("type");
                    nouns
                        .extend((ANIMAL..=SUPPLY).filter(|&c| noun_types(c) >> t.index() & 1 == 1));
                    if t.is_living() {
                        nouns.push(LIVING_THING);
                    }
                }
                for noun in nouns {
                    b.set(
                        Obj::RelOf {
                            rel,
                            noun,
                            past: true,
                        }
                        .index(),
                    );
                }
            } else {
                b.set(
                    Obj::Most {
                        rel: RELS[l - 4 * N_REFERENTS],
                        past: true,
                    }
                    .index(),
                );
            }
            *slot = b.0;
        }
        map
    })
}

fn block<const W: usize>(stride: usize, p: usize) -> Bits<W> {
    let mut b = Bits::<W>::default();
    for i in p * stride..(p + 1) * stride {
        b.set(i);
    }
    b
}

fn pred_blocks() -> &'static [PredBits; 3] {
    static B: OnceLock<[PredBits; 3]> = OnceLock::new();
    B.get_or_init(|| std::array::from_fn(|p| block(PRED_STRIDE, p)))
}

fn ref_blocks() -> &'static [RefBits; 3] {
    static B: OnceLock<[RefBits; 3]> = OnceLock::new();
    B.get_or_init(|| std::array::from_fn(|p| block(REF_STRIDE, p)))
}

impl Temporal {
    /// Starts with PREV = INST_0 (the reset scene) and an empty buffer.
    pub fn new(inst0: &Inst) -> Temporal {
        Temporal {
            prev_pred: inst0.pred,
            prev_helper: inst0.helper,
            ..Default::default()
        }
    }

    /// One step of §6.1 given INST_t.
    pub fn step(&mut self, inst: &Inst) {
        let map = ref_map();
        // 2. Past references, from BUF as it stood at the end of the previous step.
        let mut refs = RefBits::default();
        for (p, &targets) in inst.targets.iter().enumerate() {
            let mut ts = targets;
            while ts != 0 {
                let s = ts.trailing_zeros() as usize;
                ts &= ts - 1;
                let words = s * HELPER_STRIDE / 64;
                for g in self
                    .buf_was_helper
                    .ones_in_words(words, words + HELPER_STRIDE / 64)
                {
                    let m = map[g - s * HELPER_STRIDE];
                    for (k, w) in m.iter().enumerate() {
                        refs.0[p * REF_STRIDE / 64 + k] |= w;
                    }
                }
            }
        }
        // 4. Predicates absent from the whole present scene are consumed.
        let (pb, rb) = (pred_blocks(), ref_blocks());
        let mut newp_pred = PredBits::default();
        let mut newp_ref = RefBits::default();
        for p in 0..3 {
            let present = !inst.pred.and(&pb[p]).is_empty() || !refs.and(&rb[p]).is_empty();
            if !present {
                newp_pred.or(&self.prev_pred.and(&pb[p]));
                newp_ref.or(&self.prev_ref.or_with(&refs).and(&rb[p]));
            }
        }
        // 5. Configuration changes: helpers true at t−1 and false now.
        let newc = self.prev_helper.and_not(&inst.helper);
        // 6. Buffer update; `was e` ∈ NEWP removes a present-form REF e.
        self.buf_was_helper.or(&newc);
        self.buf_was_pred.or(&newp_pred);
        self.buf_was_ref.or(&newp_ref);
        self.buf_ref.or(&refs);
        self.buf_ref = self.buf_ref.and_not(&newp_ref);
        // 7. PREV := PRESENT.
        self.prev_pred = inst.pred;
        self.prev_helper = inst.helper;
        self.prev_ref = refs;
    }

    /// TRUE_t ∩ D = (PRESENT ∪ BUF) ∩ D.
    pub fn true_descriptions(&self) -> DBits {
        let d = descriptions();
        let mut out = DBits::default();
        for (bits, was) in [(&self.prev_pred, false), (&self.buf_was_pred, true)] {
            for g in bits.ones() {
                if let Some(id) = d.pred_id(was, g) {
                    out.set(id as usize);
                }
            }
        }
        for (bits, was) in [
            (&self.prev_ref, false),
            (&self.buf_ref, false),
            (&self.buf_was_ref, true),
        ] {
            for g in bits.ones() {
                if let Some(id) = d.ref_id(was, g) {
                    out.set(id as usize);
                }
            }
        }
        out
    }
}

impl<const W: usize> Bits<W> {
    fn or_with(&self, o: &Self) -> Self {
        Bits(std::array::from_fn(|k| self.0[k] | o.0[k]))
    }
}
