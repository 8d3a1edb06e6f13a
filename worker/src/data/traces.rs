//! A set of traces in compact form: per trace the static object features (type one-hot and
//! RGB) once, and per step only what changes (x, y, size, grasped; the body). Expanded to the
//! models' `objs [T, 3, 39]` / `body [T, 1, 3]` on demand.

use crate::env::{N_OBJECTS, OBJ_FEATURES};
use crate::episode::bot::Episode;
use crate::grammar::{DBits, N_DESCRIPTIONS};

/// Static features per object: 32-way type one-hot, then r, g, b.
pub const STATIC: usize = 35;
/// Per-step features per object: x, y, size, grasped (±1).
pub const DYNAMIC: usize = 4;
/// Bytes of one packed label row (bit d of byte d/8, least significant bit first).
pub const LABEL_BYTES: usize = N_DESCRIPTIONS.div_ceil(8);

#[derive(Clone, Debug, Default, PartialEq)]
pub struct Traces {
    pub n: usize,
    pub t: usize,
    /// `[n, t, 3]`
    pub body: Vec<f32>,
    /// `[n, 3, 35]`
    pub obj_static: Vec<f32>,
    /// `[n, t, 3, 4]`
    pub obj_dyn: Vec<f32>,
    /// `[n, LABEL_BYTES]`: the descriptions true at the last step.
    pub labels: Vec<u8>,
    /// `[n]`: 0 grasp, 1 grow, 2 shake.
    pub scenario: Vec<u8>,
    /// `[n]`: 1 when the scenario ended in the present tense.
    pub present: Vec<u8>,
    /// `[n]`: the bot episode each trace is (episode i of the dataset's seed).
    pub episode: Vec<u32>,
    /// `[n, 3]`: type index and colour index per object (for the hard-negative rule).
    pub kinds: Vec<u8>,
    pub colours: Vec<u8>,
}

impl Traces {
    pub fn with_capacity(n: usize, t: usize) -> Traces {
        Traces {
            n: 0,
            t,
            body: Vec::with_capacity(n * t * 3),
            obj_static: Vec::with_capacity(n * N_OBJECTS * STATIC),
            obj_dyn: Vec::with_capacity(n * t * N_OBJECTS * DYNAMIC),
            labels: Vec::with_capacity(n * LABEL_BYTES),
            scenario: Vec::with_capacity(n),
            present: Vec::with_capacity(n),
            episode: Vec::with_capacity(n),
            kinds: Vec::with_capacity(n * N_OBJECTS),
            colours: Vec::with_capacity(n * N_OBJECTS),
        }
    }

    pub fn push(&mut self, e: &Episode, index: u32) {
        let frames = e.recorded();
        assert_eq!(frames.len(), self.t, "trace length");
        for f in frames {
            self.body
                .extend([f.agent[0] as f32, f.agent[1] as f32, f.gripper as f32]);
            for o in &f.objects {
                self.obj_dyn.extend([
                    o.pos[0] as f32,
                    o.pos[1] as f32,
                    o.size as f32,
                    if o.grasped { 1.0 } else { -1.0 },
                ]);
            }
        }
        for o in &e.objects {
            let mut s = [0f32; STATIC];
            s[o.kind.index()] = 1.0;
            for k in 0..3 {
                s[32 + k] = o.rgb[k] as f32;
            }
            self.obj_static.extend_from_slice(&s);
            self.kinds.push(o.kind.0);
            self.colours.push(o.colour.index() as u8);
        }
        self.labels.extend(pack(&e.labels));
        self.scenario.push(e.scenario as u8);
        self.present.push(e.present as u8);
        self.episode.push(index);
        self.n += 1;
    }

    #[inline]
    pub fn label(&self, trace: usize, d: usize) -> bool {
        self.labels[trace * LABEL_BYTES + d / 8] >> (d % 8) & 1 == 1
    }

    pub fn labels_of(&self, trace: usize) -> DBits {
        let row = &self.labels[trace * LABEL_BYTES..(trace + 1) * LABEL_BYTES];
        let mut b = DBits::default();
        for d in 0..N_DESCRIPTIONS {
            if row[d / 8] >> (d % 8) & 1 == 1 {
                b.set(d);
            }
        }
        b
    }

    /// Writes trace `i` as the models see it: `objs [t, 3, 39]` and `body [t, 1, 3]`.
    #[inline]
    pub fn expand_into(&self, i: usize, objs: &mut [f32], body: &mut [f32]) {
        let t = self.t;
        body.copy_from_slice(&self.body[i * t * 3..(i + 1) * t * 3]);
        let st = &self.obj_static[i * N_OBJECTS * STATIC..(i + 1) * N_OBJECTS * STATIC];
        let dy = &self.obj_dyn[i * t * N_OBJECTS * DYNAMIC..(i + 1) * t * N_OBJECTS * DYNAMIC];
        for step in 0..t {
            for o in 0..N_OBJECTS {
                let out = &mut objs[(step * N_OBJECTS + o) * OBJ_FEATURES..][..OBJ_FEATURES];
                let s = &st[o * STATIC..(o + 1) * STATIC];
                let d = &dy[(step * N_OBJECTS + o) * DYNAMIC..][..DYNAMIC];
                out[..32].copy_from_slice(&s[..32]);
                out[32..35].copy_from_slice(&d[..3]);
                out[35..38].copy_from_slice(&s[32..35]);
                out[38] = d[3];
            }
        }
    }

    /// Per description, the traces where it is true (in trace order).
    pub fn positives(&self) -> Vec<Vec<u32>> {
        let mut pos = vec![Vec::new(); N_DESCRIPTIONS];
        for i in 0..self.n {
            let row = &self.labels[i * LABEL_BYTES..(i + 1) * LABEL_BYTES];
            for (k, &byte) in row.iter().enumerate() {
                let mut b = byte;
                while b != 0 {
                    let bit = b.trailing_zeros() as usize;
                    b &= b - 1;
                    pos[k * 8 + bit].push(i as u32);
                }
            }
        }
        pos
    }
}

pub fn pack(labels: &DBits) -> [u8; LABEL_BYTES] {
    let mut row = [0u8; LABEL_BYTES];
    for d in labels.ones() {
        row[d / 8] |= 1 << (d % 8);
    }
    row
}
