//! The language of the Temporal Playground (docs/spec/LANGUAGE.md): vocabulary and encoding, the
//! instantaneous grammar, the temporal logic, the description set D, the splits and the
//! hard-negative rule. Pure and deterministic; no tensors.

pub mod bits;
pub mod descriptions;
pub mod hard_negatives;
pub mod instant;
pub mod sentence;
pub mod splits;
pub mod temporal;
pub mod vocab;

pub use descriptions::{descriptions, DBits, DescrId, Description, DescriptionSet, N_DESCRIPTIONS};
pub use instant::{instant, Inst};
pub use splits::{Split, TestSet};
pub use temporal::Temporal;
pub use vocab::Vocab;

use crate::env::World;

/// Follows one episode: feed it the world after the reset and after every step, and it
/// answers which descriptions of D are true now.
#[derive(Clone, Debug)]
pub struct Labeller {
    temporal: Temporal,
}

impl Labeller {
    pub fn new(reset: &World) -> Labeller {
        Labeller {
            temporal: Temporal::new(&instant(reset)),
        }
    }

    pub fn observe(&mut self, world: &World) {
        self.temporal.step(&instant(world));
    }

    pub fn true_descriptions(&self) -> DBits {
        self.temporal.true_descriptions()
    }
}
