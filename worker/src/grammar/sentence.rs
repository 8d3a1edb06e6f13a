//! Structured sentences (docs/spec/LANGUAGE.md §3–§5, §7): nouns, predicates, relations, their
//! rendering to the grammar's exact word order, and the dense indices that the per-step
//! evaluation and the temporal logic use instead of strings.

use crate::env::{Category, Colour, ObjType, COLOURS, N_TYPES};

/// Nouns in the grammar's enumeration order: 32 types, then the generic nouns.
pub const NOUNS: [&str; N_NOUNS] = [
    "dog",
    "cat",
    "chameleon",
    "human",
    "fly",
    "parrot",
    "mouse",
    "lion",
    "pig",
    "cow",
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
    "door",
    "chair",
    "desk",
    "lamp",
    "table",
    "cupboard",
    "sink",
    "window",
    "sofa",
    "carpet",
    "food",
    "water",
    "thing",
    "living thing",
    "animal",
    "plant",
    "furniture",
    "supply",
];
pub const N_NOUNS: usize = 38;
pub const THING: u8 = 32;
pub const LIVING_THING: u8 = 33;
pub const ANIMAL: u8 = 34;
pub const PLANT: u8 = 35;
pub const FURNITURE: u8 = 36;
pub const SUPPLY: u8 = 37;

#[derive(Clone, Copy, PartialEq, Eq, Hash, Debug, PartialOrd, Ord)]
pub enum Pred {
    Grasp,
    Grow,
    Shake,
}
pub const PREDS: [Pred; 3] = [Pred::Grasp, Pred::Grow, Pred::Shake];

impl Pred {
    pub fn name(self) -> &'static str {
        ["grasp", "grow", "shake"][self as usize]
    }
}

/// One-to-one (`R of N`) and one-to-all (`R most`) relation words.
#[derive(Clone, Copy, PartialEq, Eq, Hash, Debug, PartialOrd, Ord)]
pub enum Rel {
    Left,
    Right,
    Top,
    Bottom,
}
pub const RELS: [Rel; 4] = [Rel::Left, Rel::Right, Rel::Top, Rel::Bottom];

impl Rel {
    pub fn name(self) -> &'static str {
        ["left", "right", "top", "bottom"][self as usize]
    }

    /// `R(a, b)` for one-to-one relations (strict, docs/spec/LANGUAGE.md §4.2).
    #[inline]
    pub fn holds(self, a: [f64; 2], b: [f64; 2]) -> bool {
        match self {
            Rel::Left => a[0] < b[0],
            Rel::Right => a[0] > b[0],
            Rel::Top => a[1] > b[1],
            Rel::Bottom => a[1] < b[1],
        }
    }

    /// `a` is at least as far in this direction as `b` (ties allowed, §4.3).
    #[inline]
    pub fn at_least(self, a: [f64; 2], b: [f64; 2]) -> bool {
        match self {
            Rel::Left => a[0] <= b[0],
            Rel::Right => a[0] >= b[0],
            Rel::Top => a[1] >= b[1],
            Rel::Bottom => a[1] <= b[1],
        }
    }
}

/// The object phrase of a predicate sentence (`THING_A`), with the past-reference forms that
/// only the temporal logic produces (`thing was R of N`, `was R most thing`).
#[derive(Clone, Copy, PartialEq, Eq, Hash, Debug)]
pub enum Obj {
    Noun(u8),
    Coloured(Colour, u8),
    RelOf { rel: Rel, noun: u8, past: bool },
    Most { rel: Rel, past: bool },
}

#[derive(Clone, Copy, PartialEq, Eq, Hash, Debug)]
pub struct Sentence {
    /// A leading `was` (past predicate).
    pub was: bool,
    pub pred: Pred,
    pub obj: Obj,
}

/// Present-form `THING_A` phrases: 38 nouns, 114 coloured nouns, 152 `thing R of N`, 4 `R most thing`.
pub const N_THING_A: usize = 308;
/// Past-reference phrases: 152 `thing was R of N`, 4 `was R most thing`.
pub const N_PAST_REF: usize = 156;

impl Obj {
    /// Dense index of a present form in `0..N_THING_A`, or of a past-reference form in
    /// `0..N_PAST_REF` (distinguished by [`Obj::is_past_ref`]).
    pub fn index(self) -> usize {
        match self {
            Obj::Noun(n) => n as usize,
            Obj::Coloured(c, n) => 38 + c.index() * 38 + n as usize,
            Obj::RelOf {
                rel,
                noun,
                past: false,
            } => 152 + rel as usize * 38 + noun as usize,
            Obj::Most { rel, past: false } => 304 + rel as usize,
            Obj::RelOf {
                rel,
                noun,
                past: true,
            } => rel as usize * 38 + noun as usize,
            Obj::Most { rel, past: true } => 152 + rel as usize,
        }
    }

    pub fn is_past_ref(self) -> bool {
        matches!(
            self,
            Obj::RelOf { past: true, .. } | Obj::Most { past: true, .. }
        )
    }

    pub fn from_thing_a(i: usize) -> Obj {
        match i {
            0..38 => Obj::Noun(i as u8),
            38..152 => Obj::Coloured(COLOURS[(i - 38) / 38], ((i - 38) % 38) as u8),
            152..304 => Obj::RelOf {
                rel: RELS[(i - 152) / 38],
                noun: ((i - 152) % 38) as u8,
                past: false,
            },
            _ => Obj::Most {
                rel: RELS[i - 304],
                past: false,
            },
        }
    }

    pub fn from_past_ref(i: usize) -> Obj {
        if i < 152 {
            Obj::RelOf {
                rel: RELS[i / 38],
                noun: (i % 38) as u8,
                past: true,
            }
        } else {
            Obj::Most {
                rel: RELS[i - 152],
                past: true,
            }
        }
    }

    pub fn is_relational(self) -> bool {
        matches!(self, Obj::RelOf { .. } | Obj::Most { .. })
    }
}

impl Sentence {
    pub fn text(&self) -> String {
        let mut s = String::new();
        if self.was {
            s.push_str("was ");
        }
        s.push_str(self.pred.name());
        s.push(' ');
        match self.obj {
            Obj::Noun(n) => s.push_str(NOUNS[n as usize]),
            Obj::Coloured(c, n) => {
                s.push_str(c.name());
                s.push(' ');
                s.push_str(NOUNS[n as usize]);
            }
            Obj::RelOf { rel, noun, past } => {
                s.push_str("thing ");
                if past {
                    s.push_str("was ");
                }
                s.push_str(rel.name());
                s.push_str(" of ");
                s.push_str(NOUNS[noun as usize]);
            }
            Obj::Most { rel, past } => {
                if past {
                    s.push_str("was ");
                }
                s.push_str(rel.name());
                s.push_str(" most thing");
            }
        }
        s
    }

    /// "spatial": `of` or `most` among the words; "temporal": `grow`, `shake` or `was`
    /// (docs/spec/LANGUAGE.md §7.2).
    pub fn is_spatial(&self) -> bool {
        self.obj.is_relational()
    }

    pub fn is_temporal(&self) -> bool {
        self.was || self.obj.is_past_ref() || self.pred != Pred::Grasp
    }
}

/// The object types a noun denotes, as a bit mask over one-hot indices.
pub fn noun_types(n: u8) -> u32 {
    let by = |f: &dyn Fn(ObjType) -> bool| {
        ObjType::all()
            .filter(|&t| f(t))
            .fold(0u32, |m, t| m | 1 << t.index())
    };
    match n {
        0..32 => {
            1 << ObjType::from_name(NOUNS[n as usize])
                .expect("type noun")
                .index()
        }
        THING => u32::MAX,
        LIVING_THING => by(&|t| t.is_living()),
        ANIMAL => by(&|t| t.category() == Category::Animal),
        PLANT => by(&|t| t.category() == Category::Plant),
        FURNITURE => by(&|t| t.category() == Category::Furniture),
        SUPPLY => by(&|t| t.category() == Category::Supply),
        _ => unreachable!("noun index {n}"),
    }
}

/// The noun index of a type word.
pub fn type_noun(t: ObjType) -> u8 {
    NOUNS
        .iter()
        .position(|&n| n == t.name())
        .expect("every type is a noun") as u8
}

/// Nouns that contain type `t`, as a mask over noun indices.
pub fn nouns_of_type(t: ObjType) -> u64 {
    (0..N_NOUNS as u8)
        .filter(|&n| noun_types(n) >> t.index() & 1 == 1)
        .fold(0, |m, n| m | 1 << n)
}

/// The "growable" rule of D (docs/spec/LANGUAGE.md §7.1 step 3): `grow N` / `grow C N` are dropped
/// when N is a furniture or supply type, or the word `furniture` or `supply`.
pub fn grow_noun_allowed(n: u8) -> bool {
    match n {
        FURNITURE | SUPPLY => false,
        0..32 => ObjType::from_name(NOUNS[n as usize]).is_some_and(|t| t.is_living()),
        _ => true,
    }
}

const _: () = assert!(N_TYPES == 32);
