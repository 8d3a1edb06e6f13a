use super::catalogue::{sample_rgb, Colour, ObjType, CATEGORY_KEYS};
use super::*;
use crate::rng::Source;

/// A (position, size) snapshot, taken at the end of each object update.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
struct Snap {
    pos: [f64; 2],
    size: f64,
}

/// One scene object.
#[derive(Clone, Debug, PartialEq)]
pub struct Object {
    pub kind: ObjType,
    pub colour: Colour,
    pub rgb: [f64; 3],
    pub pos: [f64; 2],
    pub size: f64,
    pub grasped: bool,
    pub grow: bool,
    pub shake: bool,
    /// Animals only: the fixed random-walk direction (a unit axis vector or zero).
    pub direction: Option<[f64; 2]>,
    /// The last `SHAKE_WINDOW` snapshots, oldest first (the code keeps 10; only 6 are read).
    history: [Snap; SHAKE_WINDOW],
    n_snaps: usize,
}

/// A fully specified object, as recorded in a golden trace or built by a scenario.
#[derive(Clone, Debug, PartialEq)]
pub struct ObjectSpec {
    pub kind: ObjType,
    pub colour: Colour,
    pub rgb: [f64; 3],
    pub pos: [f64; 2],
    pub size: f64,
    pub direction: Option<[f64; 2]>,
}

impl Object {
    fn new(s: ObjectSpec) -> Object {
        Object {
            kind: s.kind,
            colour: s.colour,
            rgb: s.rgb,
            pos: s.pos,
            size: s.size,
            grasped: false,
            grow: false,
            shake: false,
            direction: s.direction,
            history: [Snap::default(); SHAKE_WINDOW],
            n_snaps: 0,
        }
    }

    fn push_snap(&mut self) {
        let snap = Snap {
            pos: self.pos,
            size: self.size,
        };
        if self.n_snaps < SHAKE_WINDOW {
            self.history[self.n_snaps] = snap;
            self.n_snaps += 1;
        } else {
            self.history.rotate_left(1);
            self.history[SHAKE_WINDOW - 1] = snap;
        }
    }

    /// OSC over the x or y coordinates of the last 6 snapshots (§7.3).
    fn oscillates(&self) -> bool {
        if self.n_snaps < SHAKE_WINDOW {
            return false;
        }
        (0..2).any(|axis| {
            let d: [f64; 5] =
                std::array::from_fn(|j| self.history[j + 1].pos[axis] - self.history[j].pos[axis]);
            let s0 = d[0] > 0.0;
            d.iter().all(|&x| x != 0.0 && x.abs() > SHAKE_MIN)
                && d.iter()
                    .enumerate()
                    .all(|(j, &x)| (x > 0.0) == (s0 == (j % 2 == 0)))
        })
    }
}

/// The world state: the agent, its gripper and the objects, in scene order.
#[derive(Clone, Debug, PartialEq)]
pub struct World {
    pub agent: [f64; 2],
    /// +1 closed, −1 open: the level set by the last action.
    pub gripper: f64,
    pub objects: [Object; N_OBJECTS],
    /// "Some object is currently grasped", carried across steps as the code does.
    held: bool,
}

fn clip(v: f64) -> f64 {
    v.clamp(-CLIP, CLIP)
}

/// Euclidean distance, as the code's `np.linalg.norm` of the difference.
pub fn dist(a: [f64; 2], b: [f64; 2]) -> f64 {
    let (dx, dy) = (a[0] - b[0], a[1] - b[1]);
    (dx * dx + dy * dy).sqrt()
}

impl World {
    /// A scene from fully specified objects, followed by the reset update (§5.3, last
    /// paragraph): every object takes its first snapshot with the gripper open at (0, 0).
    pub fn from_objects(objects: [ObjectSpec; N_OBJECTS]) -> World {
        let mut w = World {
            agent: [0.0, 0.0],
            gripper: -1.0,
            objects: objects.map(Object::new),
            held: false,
        };
        let mut held = false;
        for i in 0..N_OBJECTS {
            w.update(i, &mut held);
        }
        w.held = held;
        w
    }

    /// The default fully random scene (§5.1–§5.2), positions by the rejection quirk.
    pub fn random(src: &mut impl Source) -> World {
        let specs: [ObjectSpec; N_OBJECTS] = std::array::from_fn(|_| random_object(src, None));
        World::from_objects(place(specs, src))
    }

    /// A scene with requested types (`None`: a default random object; colours uniform),
    /// positions by the rejection quirk (§5.3).
    pub fn with_types(types: [Option<ObjType>; N_OBJECTS], src: &mut impl Source) -> World {
        let specs = types.map(|t| random_object(src, t));
        World::from_objects(place(specs, src))
    }

    pub fn held_object(&self) -> Option<usize> {
        self.objects.iter().position(|o| o.grasped)
    }

    /// One environment step (§6.2), drawing the animals' random walk from `src`.
    pub fn step(&mut self, action: [f64; 3], src: &mut impl Source) {
        let a = action.map(|v| v.clamp(-1.0, 1.0));
        self.agent = [
            clip(self.agent[0] + STEP_SIZE * a[0]),
            clip(self.agent[1] + STEP_SIZE * a[1]),
        ];
        self.gripper = if a[2] > 0.0 { 1.0 } else { -1.0 };
        let mut held = self.held;
        for i in 0..N_OBJECTS {
            self.update(i, &mut held);
            let o = &mut self.objects[i];
            if let (Some(dir), false) = (o.direction, o.grasped) {
                if src.uniform() > ANIMAL_MOVE_P {
                    let (u1, u2) = (src.uniform(), src.uniform());
                    let noise = [
                        -ANIMAL_NOISE + 2.0 * ANIMAL_NOISE * u1,
                        -ANIMAL_NOISE + 2.0 * ANIMAL_NOISE * u2,
                    ];
                    o.pos = [
                        clip(o.pos[0] + ANIMAL_DRIFT * dir[0] + noise[0]),
                        clip(o.pos[1] + ANIMAL_DRIFT * dir[1] + noise[1]),
                    ];
                }
            }
        }
        self.held = held;
    }

    /// UPDATE(object i) of §6.2: growth, grasp/release, follow the hand, flags, snapshot.
    fn update(&mut self, i: usize, held: &mut bool) {
        let kind = self.objects[i].kind;
        if kind.is_living() {
            for s in 0..N_OBJECTS {
                let (sp, ss, sk) = (
                    self.objects[s].pos,
                    self.objects[s].size,
                    self.objects[s].kind,
                );
                let o = &mut self.objects[i];
                if kind.grows_from(sk) && dist(sp, o.pos) < (o.size + ss) / 2.0 {
                    o.size = (o.size + GROWTH).min(SIZE_CAP);
                }
            }
        }
        let closed = self.gripper > 0.0;
        let agent = self.agent;
        let o = &mut self.objects[i];
        if dist(o.pos, agent) < (o.size + AGENT_SIZE) / 2.0 {
            if *held {
                if o.grasped && !closed {
                    o.grasped = false;
                    *held = false;
                }
            } else if closed {
                o.grasped = true;
                *held = true;
            }
        }
        if o.grasped {
            o.pos = [clip(agent[0]), clip(agent[1])];
        }
        if o.n_snaps > 0 {
            o.grow = o.history[o.n_snaps - 1].size < o.size;
            o.shake = o.oscillates();
        }
        o.push_snap();
    }

    /// The body observation `[x, y, gripper]` (§4.1).
    pub fn body_features(&self) -> [f64; BODY_FEATURES] {
        [self.agent[0], self.agent[1], self.gripper]
    }

    /// The 39-value observation of object `i` (§4.2).
    pub fn object_features(&self, i: usize) -> [f64; OBJ_FEATURES] {
        let o = &self.objects[i];
        let mut f = [0.0; OBJ_FEATURES];
        f[o.kind.index()] = 1.0;
        f[32] = o.pos[0];
        f[33] = o.pos[1];
        f[34] = o.size;
        f[35..38].copy_from_slice(&o.rgb);
        f[38] = if o.grasped { 1.0 } else { -1.0 };
        f
    }
}

/// §5.1 steps 1–8 for one object; `kind` fixes the type (a requested object).
fn random_object(src: &mut impl Source, kind: Option<ObjType>) -> ObjectSpec {
    let colour = COLOURS[src.index(3)];
    let kind = kind.unwrap_or_else(|| {
        let key = CATEGORY_KEYS[src.index(CATEGORY_KEYS.len())];
        let t = ObjType(src.index(N_TYPES) as u8);
        if key.contains(t) {
            t
        } else {
            let members = key.members();
            members[src.index(members.len())]
        }
    });
    let rgb = sample_rgb(colour, src);
    let size = src.range(SIZE_MIN, SIZE_MAX_INIT);
    let pos = [src.range(-1.0, 1.0), src.range(-1.0, 1.0)];
    let direction = kind.is_animal().then(|| {
        if src.bernoulli(0.5) {
            [[-1.0, 0.0], [1.0, 0.0], [0.0, -1.0], [0.0, 1.0]][src.index(4)]
        } else {
            [0.0, 0.0]
        }
    });
    ObjectSpec {
        kind,
        colour,
        rgb,
        pos,
        size,
        direction,
    }
}

/// §5.2: object i is redrawn until it is ≥ 0.6 from the current position of every object,
/// itself (its provisional point) included.
fn place(mut specs: [ObjectSpec; N_OBJECTS], src: &mut impl Source) -> [ObjectSpec; N_OBJECTS] {
    for i in 0..N_OBJECTS {
        loop {
            let cand = [src.range(-1.0, 1.0), src.range(-1.0, 1.0)];
            if specs.iter().all(|s| dist(cand, s.pos) >= MIN_DIST) {
                specs[i].pos = cand;
                break;
            }
        }
    }
    specs
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::{Replay, Seeded};

    fn obj(name: &str, pos: [f64; 2], size: f64) -> ObjectSpec {
        let kind = ObjType::from_name(name).unwrap();
        ObjectSpec {
            kind,
            colour: Colour::Red,
            rgb: [0.6, 0.05, 0.05],
            pos,
            size,
            direction: kind.is_animal().then_some([0.0, 0.0]),
        }
    }

    #[test]
    fn random_scenes_respect_the_distance_rule() {
        let mut src = Seeded::new(3, 0);
        for _ in 0..500 {
            let w = World::random(&mut src);
            for i in 0..3 {
                for j in 0..i {
                    assert!(dist(w.objects[i].pos, w.objects[j].pos) >= MIN_DIST);
                }
                let o = &w.objects[i];
                assert!((SIZE_MIN..SIZE_MAX_INIT).contains(&o.size));
                assert_eq!(Colour::of_rgb(o.rgb), Some(o.colour));
                assert!(!o.grow && !o.shake && !o.grasped);
            }
        }
    }

    #[test]
    fn grasp_follow_and_failed_release_quirk() {
        let mut w = World::from_objects([
            obj("chair", [0.0, 0.0], 0.25),
            obj("door", [0.9, 0.9], 0.25),
            obj("sofa", [-0.9, 0.9], 0.25),
        ]);
        let mut none = Replay::new(vec![]);
        w.step([0.0, 0.0, 1.0], &mut none);
        assert!(w.objects[0].grasped);
        w.step([1.0, 1.0, 1.0], &mut none);
        assert_eq!(w.objects[0].pos, w.agent);
        // Opening the gripper during a long move does not release (§6.3 quirk) ...
        w.step([1.0, 1.0, -1.0], &mut none);
        assert!(w.objects[0].grasped);
        assert_eq!(w.object_features(0)[38], 1.0);
        assert_eq!(w.body_features()[2], -1.0);
        // ... a zero move does.
        w.step([0.0, 0.0, -1.0], &mut none);
        assert!(!w.objects[0].grasped);
    }

    #[test]
    fn shake_has_a_one_step_lag() {
        let mut w = World::from_objects([
            obj("chair", [0.0, 0.0], 0.25),
            obj("door", [0.9, 0.9], 0.25),
            obj("sofa", [-0.9, 0.9], 0.25),
        ]);
        let mut none = Replay::new(vec![]);
        w.step([0.0, 0.0, 1.0], &mut none); // step 1: grasp
        let mut first = None;
        for t in 2..=12 {
            let a = if t % 2 == 0 { 0.5 } else { -0.5 };
            w.step([a, 0.0, 1.0], &mut none);
            if w.objects[0].shake && first.is_none() {
                first = Some(t);
            }
        }
        assert_eq!(first, Some(7));
        w.step([0.0, 0.0, 1.0], &mut none); // step 13: stop; still true
        assert!(w.objects[0].shake);
        w.step([0.0, 0.0, 1.0], &mut none);
        assert!(!w.objects[0].shake);
    }

    #[test]
    fn growth_needs_contact_and_caps() {
        let mut w = World::from_objects([
            obj("rose", [0.0, 0.5], 0.2),
            obj("water", [0.0, 0.0], 0.2),
            obj("food", [-0.9, -0.9], 0.2),
        ]);
        let mut none = Replay::new(vec![]);
        w.step([0.0, 0.0, 1.0], &mut none); // grasp the water
        assert!(w.objects[1].grasped);
        let mut grew = 0;
        for _ in 0..25 {
            let dy = (w.objects[0].pos[1] - w.agent[1]) / STEP_SIZE;
            w.step([0.0, dy.clamp(-1.0, 1.0), 1.0], &mut none);
            grew += w.objects[0].grow as usize;
        }
        assert_eq!(
            grew, 15,
            "0.2 → 0.3075 takes ceil(0.1075 / 0.0075) = 15 increments, capped"
        );
        assert!((w.objects[0].size - SIZE_CAP).abs() < 1e-12);
        assert!(!w.objects[0].grow);
    }
}
