//! The object catalogue (docs/spec/ENVIRONMENT.md §3) and the colour boxes (§5.1): 32 types whose
//! one-hot index is their alphabetical rank, 4 disjoint categories plus `living thing`.

use std::fmt;

pub const N_TYPES: usize = 32;

/// Type names in one-hot order (alphabetical).
pub const TYPE_NAMES: [&str; N_TYPES] = [
    "algae",
    "bonsai",
    "bush",
    "cactus",
    "carnivorous",
    "carpet",
    "cat",
    "chair",
    "chameleon",
    "cow",
    "cupboard",
    "desk",
    "dog",
    "door",
    "flower",
    "fly",
    "food",
    "grass",
    "human",
    "lamp",
    "lion",
    "mouse",
    "parrot",
    "pig",
    "rose",
    "sink",
    "sofa",
    "table",
    "tea",
    "tree",
    "water",
    "window",
];

/// An object type; the wrapped value is its one-hot index.
#[derive(Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Debug)]
pub struct ObjType(pub u8);

#[derive(Clone, Copy, PartialEq, Eq, Hash, Debug)]
pub enum Category {
    Animal,
    Plant,
    Furniture,
    Supply,
}

/// The five category keys the scene sampler draws from, in the code's order.
#[derive(Clone, Copy, PartialEq, Eq, Debug)]
pub enum CategoryKey {
    Animal,
    Plant,
    Furniture,
    LivingThing,
    Supply,
}

pub const CATEGORY_KEYS: [CategoryKey; 5] = [
    CategoryKey::Animal,
    CategoryKey::Plant,
    CategoryKey::Furniture,
    CategoryKey::LivingThing,
    CategoryKey::Supply,
];

impl ObjType {
    pub fn from_name(name: &str) -> Option<ObjType> {
        TYPE_NAMES
            .iter()
            .position(|&n| n == name)
            .map(|i| ObjType(i as u8))
    }

    pub fn name(self) -> &'static str {
        TYPE_NAMES[self.0 as usize]
    }

    pub fn index(self) -> usize {
        self.0 as usize
    }

    pub fn category(self) -> Category {
        match self.name() {
            "dog" | "cat" | "chameleon" | "human" | "fly" | "parrot" | "mouse" | "lion" | "pig"
            | "cow" => Category::Animal,
            "cactus" | "carnivorous" | "flower" | "tree" | "bush" | "grass" | "algae" | "tea"
            | "rose" | "bonsai" => Category::Plant,
            "food" | "water" => Category::Supply,
            _ => Category::Furniture,
        }
    }

    pub fn is_animal(self) -> bool {
        self.category() == Category::Animal
    }

    pub fn is_living(self) -> bool {
        matches!(self.category(), Category::Animal | Category::Plant)
    }

    /// Whether a supply `s` makes an object of this type grow on contact (§3).
    pub fn grows_from(self, s: ObjType) -> bool {
        match self.category() {
            Category::Animal => s.category() == Category::Supply,
            Category::Plant => s.name() == "water",
            _ => false,
        }
    }

    pub fn all() -> impl Iterator<Item = ObjType> {
        (0..N_TYPES as u8).map(ObjType)
    }
}

impl fmt::Display for ObjType {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl CategoryKey {
    pub fn contains(self, t: ObjType) -> bool {
        match self {
            CategoryKey::Animal => t.category() == Category::Animal,
            CategoryKey::Plant => t.category() == Category::Plant,
            CategoryKey::Furniture => t.category() == Category::Furniture,
            CategoryKey::LivingThing => t.is_living(),
            CategoryKey::Supply => t.category() == Category::Supply,
        }
    }

    pub fn members(self) -> Vec<ObjType> {
        ObjType::all().filter(|&t| self.contains(t)).collect()
    }
}

#[derive(Clone, Copy, PartialEq, Eq, Hash, Debug, PartialOrd, Ord)]
pub enum Colour {
    Red,
    Blue,
    Green,
}

pub const COLOURS: [Colour; 3] = [Colour::Red, Colour::Blue, Colour::Green];

impl Colour {
    pub fn name(self) -> &'static str {
        match self {
            Colour::Red => "red",
            Colour::Blue => "blue",
            Colour::Green => "green",
        }
    }

    pub fn from_name(s: &str) -> Option<Colour> {
        COLOURS.into_iter().find(|c| c.name() == s)
    }

    pub fn index(self) -> usize {
        self as usize
    }

    /// The RGB boxes `[light, dark]`, each `[[r_lo, r_hi], [g_lo, g_hi], [b_lo, b_hi]]`.
    /// Light red's blue channel is sampled as G ± 0.05 (see [`sample_rgb`]); its box here is
    /// the one the colour test uses.
    pub fn boxes(self) -> [[[f64; 2]; 3]; 2] {
        match self {
            Colour::Blue => [
                [[0.3, 0.5], [0.7, 0.8], [0.9, 1.0]],
                [[0.0, 0.2], [0.0, 0.2], [0.8, 0.9]],
            ],
            Colour::Green => [
                [[0.4, 0.6], [0.8, 1.0], [0.4, 0.5]],
                [[0.0, 0.1], [0.4, 0.6], [0.0, 0.1]],
            ],
            Colour::Red => [
                [[0.9, 1.0], [0.4, 0.6], [0.35, 0.65]],
                [[0.5, 0.7], [0.0, 0.1], [0.0, 0.1]],
            ],
        }
    }

    /// The colour whose light or dark box (closed) holds `rgb` (docs/spec/LANGUAGE.md §3.2).
    pub fn of_rgb(rgb: [f64; 3]) -> Option<Colour> {
        COLOURS.into_iter().find(|c| {
            c.boxes()
                .iter()
                .any(|b| (0..3).all(|k| b[k][0] <= rgb[k] && rgb[k] <= b[k][1]))
        })
    }
}

impl fmt::Display for Colour {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// Draws a shade uniformly, then an RGB uniformly in the (colour, shade) box (§5.1 steps 4–5).
pub fn sample_rgb(colour: Colour, src: &mut impl crate::rng::Source) -> [f64; 3] {
    let dark = src.bernoulli(0.5);
    let b = colour.boxes()[dark as usize];
    let r = src.range(b[0][0], b[0][1]);
    let g = src.range(b[1][0], b[1][1]);
    let bl = if colour == Colour::Red && !dark {
        g + src.range(-0.05, 0.05)
    } else {
        src.range(b[2][0], b[2][1])
    };
    [r, g, bl]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn categories_have_the_spec_sizes() {
        let count = |c| ObjType::all().filter(|t| t.category() == c).count();
        assert_eq!(count(Category::Animal), 10);
        assert_eq!(count(Category::Plant), 10);
        assert_eq!(count(Category::Furniture), 10);
        assert_eq!(count(Category::Supply), 2);
        assert_eq!(CategoryKey::LivingThing.members().len(), 20);
        let mut sorted = TYPE_NAMES;
        sorted.sort();
        assert_eq!(sorted, TYPE_NAMES, "one-hot index is the alphabetical rank");
    }

    #[test]
    fn sampled_rgb_has_its_colour() {
        let mut src = crate::rng::Seeded::new(1, 0);
        for _ in 0..2000 {
            for c in COLOURS {
                assert_eq!(Colour::of_rgb(sample_rgb(c, &mut src)), Some(c));
            }
        }
    }

    #[test]
    fn growth_rules() {
        let t = |n| ObjType::from_name(n).unwrap();
        assert!(t("dog").grows_from(t("food")) && t("dog").grows_from(t("water")));
        assert!(t("rose").grows_from(t("water")) && !t("rose").grows_from(t("food")));
        assert!(!t("sofa").grows_from(t("water")) && !t("water").grows_from(t("water")));
    }
}
