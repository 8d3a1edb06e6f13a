//! The scripted bot (docs/spec/ENVIRONMENT.md §10.1, [INFER]): grasp, grow and shake scenarios, each
//! ending with its predicate still true (present) or already over (past), driving the world
//! for one episode and recording the trace and its final true descriptions.
//!
//! Which observations a trace holds is [`TraceLayout`]: by default the reset observation
//! plus T − 1 steps, labelled after step T − 1, so every change behind a label is visible.
//!
//! Choices the spec leaves open, made here:
//! * the final approach to an object is one move onto its current position with the gripper
//!   closed (a separate close action after the move would let a walking animal slip out of
//!   reach); if a lower-index object is grasped instead, it is released and the bot retries;
//! * every prefix, carry target, shake length, contact time and release time is drawn from
//!   the episode's generator, so one seed gives one episode.

use crate::env::{
    dist, CategoryKey, ObjType, ObjectSpec, World, GROWTH, N_OBJECTS, OBJ_FEATURES, SIZE_CAP,
    STEP_SIZE,
};
use crate::grammar::{DBits, Labeller};
use crate::rng::{Seeded, Source};
use groundlab_shared::spec::{Scenario, TraceLayout};

/// Episode length T (observations per trace).
pub const T: usize = 30;

/// What varies how an episode is played.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BotConfig {
    pub length: usize,
    pub layout: TraceLayout,
}

impl Default for BotConfig {
    fn default() -> Self {
        BotConfig {
            length: T,
            layout: TraceLayout::default(),
        }
    }
}

/// The state of one object after a step, as recorded.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ObjFrame {
    pub pos: [f64; 2],
    pub size: f64,
    pub grasped: bool,
    pub grow: bool,
    pub shake: bool,
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Frame {
    pub agent: [f64; 2],
    pub gripper: f64,
    pub objects: [ObjFrame; N_OBJECTS],
}

impl Frame {
    pub fn of(w: &World) -> Frame {
        Frame {
            agent: w.agent,
            gripper: w.gripper,
            objects: std::array::from_fn(|i| {
                let o = &w.objects[i];
                ObjFrame {
                    pos: o.pos,
                    size: o.size,
                    grasped: o.grasped,
                    grow: o.grow,
                    shake: o.shake,
                }
            }),
        }
    }
}

/// One recorded episode.
#[derive(Clone, Debug, PartialEq)]
pub struct Episode {
    pub scenario: Scenario,
    pub present: bool,
    /// The object the scenario is about (grasped, shaken or grown).
    pub target: usize,
    /// The scene as reset (static attributes and initial positions).
    pub objects: [ObjectSpec; N_OBJECTS],
    /// Every state from the reset (frame 0) to the last step.
    pub frames: Vec<Frame>,
    /// `actions[k]` led from `frames[k]` to `frames[k + 1]`.
    pub actions: Vec<[f64; 3]>,
    /// The descriptions of D true at the last recorded step.
    pub labels: DBits,
    pub layout: TraceLayout,
}

impl Episode {
    /// The T frames the trace holds.
    pub fn recorded(&self) -> &[Frame] {
        match self.layout {
            TraceLayout::ResetPlusSteps => &self.frames,
            TraceLayout::StepsOnly => &self.frames[1..],
        }
    }

    /// Appends the trace's observations: `body [T, 1, 3]` and `objs [T, 3, 39]` (row-major f32).
    pub fn write_observations(&self, body: &mut Vec<f32>, objs: &mut Vec<f32>) {
        for f in self.recorded() {
            body.extend([f.agent[0] as f32, f.agent[1] as f32, f.gripper as f32]);
            for (o, spec) in f.objects.iter().zip(&self.objects) {
                let mut v = [0f32; OBJ_FEATURES];
                v[spec.kind.index()] = 1.0;
                v[32] = o.pos[0] as f32;
                v[33] = o.pos[1] as f32;
                v[34] = o.size as f32;
                for k in 0..3 {
                    v[35 + k] = spec.rgb[k] as f32;
                }
                v[38] = if o.grasped { 1.0 } else { -1.0 };
                objs.extend_from_slice(&v);
            }
        }
    }
}

/// Plays one episode from `seed`/`stream`. `scenario: None` draws one uniformly.
pub fn play(seed: u64, stream: u64, scenario: Option<Scenario>, cfg: &BotConfig) -> Episode {
    play_with(seed, stream, scenario, cfg, |_, _| {})
}

/// [`play`], calling `on_step` with the world and the labeller after every step.
pub fn play_with(
    seed: u64,
    stream: u64,
    scenario: Option<Scenario>,
    cfg: &BotConfig,
    mut on_step: impl FnMut(&World, &Labeller),
) -> Episode {
    let mut rng = Seeded::new(seed, stream);
    let scenario = scenario.unwrap_or_else(|| Scenario::ALL[rng.index(3)]);
    let present = rng.bernoulli(0.5);
    let (world, target, supply) = match scenario {
        Scenario::Grow => grow_scene(&mut rng),
        _ => {
            let w = World::random(&mut rng);
            let t = rng.index(N_OBJECTS);
            (w, t, None)
        }
    };
    let steps = match cfg.layout {
        TraceLayout::ResetPlusSteps => cfg.length - 1,
        TraceLayout::StepsOnly => cfg.length,
    };
    let objects = std::array::from_fn(|i| {
        let o = &world.objects[i];
        ObjectSpec {
            kind: o.kind,
            colour: o.colour,
            rgb: o.rgb,
            pos: o.pos,
            size: o.size,
            direction: o.direction,
        }
    });
    let mut bot = Bot::new(scenario, present, target, supply, steps, &mut rng);
    let mut world = world;
    let mut labeller = Labeller::new(&world);
    let mut frames = Vec::with_capacity(steps + 1);
    let mut actions = Vec::with_capacity(steps);
    frames.push(Frame::of(&world));
    for k in 1..=steps {
        let a = bot.act(&world, k, &mut rng);
        world.step(a, &mut rng);
        labeller.observe(&world);
        on_step(&world, &labeller);
        frames.push(Frame::of(&world));
        actions.push(a);
    }
    Episode {
        scenario,
        present,
        target,
        objects,
        frames,
        actions,
        labels: labeller.true_descriptions(),
        layout: cfg.layout,
    }
}

/// A target (animal or plant), a compatible supply and one random object, shuffled.
fn grow_scene(rng: &mut Seeded) -> (World, usize, Option<usize>) {
    let animal = rng.bernoulli(0.5);
    let key = if animal {
        CategoryKey::Animal
    } else {
        CategoryKey::Plant
    };
    let members = key.members();
    let target = members[rng.index(members.len())];
    let supply_name = if !animal || rng.bernoulli(0.5) {
        "water"
    } else {
        "food"
    };
    let supply = ObjType::from_name(supply_name).expect("supply type");
    let mut kinds = [Some(target), Some(supply), None];
    let mut roles = [0usize, 1, 2];
    for i in (1..N_OBJECTS).rev() {
        let j = rng.index(i + 1);
        kinds.swap(i, j);
        roles.swap(i, j);
    }
    let w = World::with_types(kinds, rng);
    let t = roles.iter().position(|&r| r == 0).expect("target placed");
    let s = roles.iter().position(|&r| r == 1).expect("supply placed");
    (w, t, Some(s))
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum Phase {
    /// Idle or wander with the gripper open until this step (inclusive).
    Prefix {
        until: usize,
        wander: bool,
    },
    /// Get the first object (the target, or the supply in grow) into the hand.
    Acquire,
    /// Carry the held object towards a point until arriving or the given step.
    Carry {
        to: [f64; 2],
        until: usize,
    },
    /// Hold still with the gripper closed until the given step (inclusive).
    Hold {
        until: usize,
    },
    /// Shake on `axis`, next move `a`, until the given step (inclusive).
    Shake {
        axis: usize,
        a: f64,
        until: usize,
    },
    /// Release with a zero move, then walk away in direction `dir`.
    Release {
        dir: [f64; 2],
    },
    Away {
        dir: [f64; 2],
    },
    /// Keep the held supply just outside contact with the target until step `start`.
    Approach {
        start: usize,
    },
    /// Keep the held supply on the target until the given step (inclusive).
    Track {
        until: usize,
    },
    /// Carry the held supply away from the target.
    Withdraw,
}

struct Bot {
    scenario: Scenario,
    present: bool,
    target: usize,
    supply: Option<usize>,
    steps: usize,
    phase: Phase,
    /// Grasp-past: the step of the release. Grow: the last step of contact.
    release_at: Option<usize>,
    grow_until: usize,
}

/// A move towards `p` (capped at one unit action per axis).
fn toward(agent: [f64; 2], p: [f64; 2], grip: f64) -> [f64; 3] {
    [
        ((p[0] - agent[0]) / STEP_SIZE).clamp(-1.0, 1.0),
        ((p[1] - agent[1]) / STEP_SIZE).clamp(-1.0, 1.0),
        grip,
    ]
}

fn random_dir(rng: &mut Seeded) -> [f64; 2] {
    let a = rng.range(0.0, std::f64::consts::TAU);
    [a.cos(), a.sin()]
}

/// `lo + U{0..=hi-lo}`, or `lo` when the range is empty.
fn between(rng: &mut Seeded, lo: usize, hi: usize) -> usize {
    if hi <= lo {
        lo
    } else {
        lo + rng.index(hi - lo + 1)
    }
}

impl Bot {
    fn new(
        scenario: Scenario,
        present: bool,
        target: usize,
        supply: Option<usize>,
        steps: usize,
        rng: &mut Seeded,
    ) -> Bot {
        let max_prefix = if scenario == Scenario::Grow { 4 } else { 8 };
        let until = rng.index(max_prefix + 1);
        let wander = rng.bernoulli(0.5);
        Bot {
            scenario,
            present,
            target,
            supply,
            steps,
            phase: Phase::Prefix { until, wander },
            release_at: None,
            grow_until: steps,
        }
    }

    fn act(&mut self, w: &World, k: usize, rng: &mut Seeded) -> [f64; 3] {
        // A step may pass through a few phase changes; each arm either acts or moves on.
        for _ in 0..8 {
            if let Some(a) = self.try_act(w, k, rng) {
                return a;
            }
        }
        [0.0, 0.0, w.gripper]
    }

    fn try_act(&mut self, w: &World, k: usize, rng: &mut Seeded) -> Option<[f64; 3]> {
        match self.phase {
            Phase::Prefix { until, wander } => {
                if k > until {
                    self.phase = Phase::Acquire;
                    return None;
                }
                let d = if wander { random_dir(rng) } else { [0.0, 0.0] };
                Some([d[0], d[1], -1.0])
            }
            Phase::Acquire => {
                let obj = self.supply.unwrap_or(self.target);
                match w.held_object() {
                    Some(h) if h == obj => {
                        self.plan(w, k, rng);
                        None
                    }
                    Some(_) => Some([0.0, 0.0, -1.0]),
                    None => {
                        let p = w.objects[obj].pos;
                        let a = toward(w.agent, p, -1.0);
                        let one_move = (p[0] - w.agent[0]).abs() <= STEP_SIZE
                            && (p[1] - w.agent[1]).abs() <= STEP_SIZE;
                        Some(if one_move { [a[0], a[1], 1.0] } else { a })
                    }
                }
            }
            Phase::Carry { to, until } => {
                if k > until || dist(w.agent, to) < 1e-9 {
                    self.phase = self.after_carry(k, rng);
                    return None;
                }
                Some(toward(w.agent, to, 1.0))
            }
            Phase::Hold { until } => {
                if k > until {
                    self.phase = self.after_hold(rng);
                    return None;
                }
                Some([0.0, 0.0, 1.0])
            }
            Phase::Shake { axis, a, until } => {
                if k > until {
                    self.phase = if self.present || rng.bernoulli(0.5) {
                        Phase::Hold { until: usize::MAX }
                    } else {
                        Phase::Release {
                            dir: random_dir(rng),
                        }
                    };
                    return None;
                }
                let mut act = [0.0, 0.0, 1.0];
                act[axis] = a;
                self.phase = Phase::Shake { axis, a: -a, until };
                Some(act)
            }
            Phase::Release { dir } => {
                self.phase = Phase::Away { dir };
                Some([0.0, 0.0, -1.0])
            }
            Phase::Away { dir } => {
                if w.held_object().is_some() {
                    return Some([0.0, 0.0, -1.0]);
                }
                // Turn back at the walls so the agent keeps moving.
                let mut d = dir;
                for (ax, v) in d.iter_mut().enumerate() {
                    if (w.agent[ax] + STEP_SIZE * *v).abs() > 1.0 {
                        *v = -*v;
                    }
                }
                self.phase = Phase::Away { dir: d };
                Some([d[0], d[1], -1.0])
            }
            Phase::Approach { start } => {
                if k >= start {
                    self.phase = Phase::Track {
                        until: self.grow_until,
                    };
                    return None;
                }
                let t = &w.objects[self.target];
                let s = &w.objects[self.supply.expect("grow has a supply")];
                let r = (t.size + s.size) / 2.0 + 0.06;
                let (dx, dy) = (w.agent[0] - t.pos[0], w.agent[1] - t.pos[1]);
                let norm = dx.hypot(dy);
                let u = if norm > 1e-9 {
                    [dx / norm, dy / norm]
                } else {
                    [1.0, 0.0]
                };
                let stage = [
                    (t.pos[0] + u[0] * r).clamp(-1.15, 1.15),
                    (t.pos[1] + u[1] * r).clamp(-1.15, 1.15),
                ];
                Some(toward(w.agent, stage, 1.0))
            }
            Phase::Track { until } => {
                if k > until {
                    self.phase = Phase::Withdraw;
                    return None;
                }
                Some(toward(w.agent, w.objects[self.target].pos, 1.0))
            }
            Phase::Withdraw => {
                let t = w.objects[self.target].pos;
                let away = [w.agent[0] - t[0], w.agent[1] - t[1]];
                let norm = away[0].hypot(away[1]).max(1e-9);
                let mut d = [away[0] / norm, away[1] / norm];
                for (ax, v) in d.iter_mut().enumerate() {
                    if (w.agent[ax] + STEP_SIZE * *v).abs() > 1.1 {
                        *v = 0.0;
                    }
                }
                if d == [0.0, 0.0] {
                    d = if t[1] > w.agent[1] {
                        [0.0, -1.0]
                    } else {
                        [0.0, 1.0]
                    };
                }
                Some([d[0], d[1], 1.0])
            }
        }
    }

    /// The timeline, decided once the first object is in the hand (before step `k`).
    fn plan(&mut self, w: &World, k: usize, rng: &mut Seeded) {
        let n = self.steps;
        let left = (n + 1).saturating_sub(k);
        let point = |rng: &mut Seeded, r: f64| [rng.range(-r, r), rng.range(-r, r)];
        self.phase = match self.scenario {
            Scenario::Grasp => {
                if !self.present {
                    self.release_at = Some(between(rng, k, n));
                }
                let until = self.release_at.map_or(n, |r| r.saturating_sub(1));
                Phase::Carry {
                    to: point(rng, 1.0),
                    until,
                }
            }
            Scenario::Shake => {
                // Present: ≥ 7 shake moves through the last step; past: ≥ 7 ending by n − 2.
                let need = if self.present { 7 } else { 9 };
                let spare = left.saturating_sub(need).min(8);
                let carry = if rng.bernoulli(0.5) {
                    rng.index(spare + 1)
                } else {
                    0
                };
                Phase::Carry {
                    to: point(rng, 0.9),
                    until: (k + carry).saturating_sub(1),
                }
            }
            Scenario::Grow => {
                let t = &w.objects[self.target];
                let s = &w.objects[self.supply.expect("grow has a supply")];
                let to_saturate = ((SIZE_CAP - t.size) / GROWTH).ceil().max(1.0) as usize;
                let gap = (dist(w.agent, t.pos) - (t.size + s.size) / 2.0).max(0.0);
                let earliest = k + (gap / STEP_SIZE).ceil() as usize + 1;
                let (start, until) = if self.present {
                    // Contact must begin late enough that the target still grows at the end,
                    // with a step of slack for the update order of target and supply.
                    let lo = earliest.max((n + 2).saturating_sub(to_saturate));
                    (between(rng, lo, n.saturating_sub(1)), n)
                } else {
                    let dur = if rng.bernoulli(0.3) {
                        to_saturate + 1
                    } else {
                        1 + rng.index(to_saturate.min(6))
                    };
                    let c = between(rng, earliest, n.saturating_sub(dur + 3));
                    (c, c + dur - 1)
                };
                self.grow_until = until;
                Phase::Approach { start }
            }
        };
    }

    fn after_carry(&mut self, k: usize, rng: &mut Seeded) -> Phase {
        let n = self.steps;
        match self.scenario {
            Scenario::Grasp => match self.release_at {
                Some(r) if k >= r => Phase::Release {
                    dir: random_dir(rng),
                },
                Some(r) => Phase::Hold { until: r - 1 },
                None => Phase::Hold { until: usize::MAX },
            },
            Scenario::Shake => {
                let axis = rng.index(2);
                let amp = rng.range(0.3, 1.0);
                let until = if self.present {
                    n
                } else {
                    let latest = n.saturating_sub(2);
                    (k + 6 + rng.index(6)).min(latest).max(k)
                };
                Phase::Shake {
                    axis,
                    a: amp,
                    until,
                }
            }
            Scenario::Grow => Phase::Hold { until: usize::MAX },
        }
    }

    fn after_hold(&mut self, rng: &mut Seeded) -> Phase {
        match self.scenario {
            Scenario::Grasp if self.release_at.is_some() => Phase::Release {
                dir: random_dir(rng),
            },
            _ => Phase::Hold { until: usize::MAX },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::grammar::descriptions;

    fn has(e: &Episode, text: &str) -> bool {
        e.labels.get(descriptions().id(text).unwrap() as usize)
    }

    #[test]
    fn same_seed_same_episode() {
        let cfg = BotConfig::default();
        for s in 0..20 {
            assert_eq!(play(5, s, None, &cfg), play(5, s, None, &cfg));
        }
        assert_ne!(play(5, 0, None, &cfg).frames, play(6, 0, None, &cfg).frames);
    }

    #[test]
    fn traces_have_t_observations_in_both_layouts() {
        for layout in [TraceLayout::ResetPlusSteps, TraceLayout::StepsOnly] {
            let cfg = BotConfig { length: T, layout };
            let e = play(1, 2, None, &cfg);
            assert_eq!(e.recorded().len(), T);
            let (mut b, mut o) = (Vec::new(), Vec::new());
            e.write_observations(&mut b, &mut o);
            assert_eq!((b.len(), o.len()), (T * 3, T * 3 * 39));
        }
    }

    /// The scenarios mostly do what they say: each (scenario, tense) reaches its intended
    /// final predicate in most episodes.
    #[test]
    fn scenarios_reach_their_goal() {
        let cfg = BotConfig::default();
        for sc in Scenario::ALL {
            let (mut present_ok, mut past_ok, mut n_present, mut n_past) = (0, 0, 0, 0);
            for s in 0..300 {
                let e = play(11, s, Some(sc), &cfg);
                let p = sc.name();
                if e.present {
                    n_present += 1;
                    present_ok += has(&e, &format!("{p} thing")) as usize;
                } else {
                    n_past += 1;
                    past_ok += (has(&e, &format!("was {p} thing"))
                        && !has(&e, &format!("{p} thing"))) as usize;
                }
            }
            let (fp, fq) = (
                present_ok as f64 / n_present as f64,
                past_ok as f64 / n_past as f64,
            );
            assert!(fp > 0.8, "{sc:?} present: {fp}");
            assert!(fq > 0.8, "{sc:?} past: {fq}");
        }
    }
}
