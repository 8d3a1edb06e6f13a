//! The Temporal Playground world (docs/spec/ENVIRONMENT.md §1–§9): constants, scenes, the exact order
//! of operations inside a step, grasp/release, growth, the animal random walk, and the
//! grasp/grow/shake predicates. No tensors and no language here.

pub mod catalogue;
mod world;

pub use catalogue::{Category, CategoryKey, Colour, ObjType, COLOURS, N_TYPES, TYPE_NAMES};
pub use world::{dist, Object, ObjectSpec, World};

/// Objects per scene.
pub const N_OBJECTS: usize = 3;
/// Features per object observation: 32-way type one-hot, x, y, size, r, g, b, grasped.
pub const OBJ_FEATURES: usize = 39;
/// Features of the body observation: x, y, gripper.
pub const BODY_FEATURES: usize = 3;
pub const STEP_SIZE: f64 = 0.15;
pub const AGENT_SIZE: f64 = 0.05;
pub const SIZE_MIN: f64 = 0.2;
pub const SIZE_MAX_INIT: f64 = 0.3;
pub const GROWTH: f64 = 0.0075;
pub const SIZE_CAP: f64 = 0.3 + 0.0075;
pub const MIN_DIST: f64 = 0.6;
pub const CLIP: f64 = 1.2;
pub const ANIMAL_MOVE_P: f64 = 0.5;
pub const ANIMAL_DRIFT: f64 = 0.1;
pub const ANIMAL_NOISE: f64 = 0.04;
/// Snapshots in the shake window (5 differences).
pub const SHAKE_WINDOW: usize = 6;
pub const SHAKE_MIN: f64 = 0.04 * STEP_SIZE;
