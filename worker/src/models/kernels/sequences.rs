//! The token sequences a Transformer attends over, assembled from the encoded objects, body
//! and words in one parallel pass, with the backward that hands each part its gradient.
//!
//! Why: as candle ops the assembly is a concatenation, a permutation, a broadcast and a
//! second concatenation (SFT's: a broadcast over time, a concatenation, a permutation),
//! each a single-threaded strided copy, and candle's backward of them
//! narrows, adds every piece to a zeroed tensor and sums the broadcast, again on one thread
//! while the pool waits: the candle form alone, forward and backward at the shapes of a
//! B = 64 step, took ≈ 90 ms (TFT 256/4/4) and ≈ 65–85 ms (UT 256/4/8) on the 2-core
//! machine, against steps of ≈ 750 and ≈ 680 ms. Here the forward is one copy and the
//! backward one pass per part, both over the pool.

use super::*;
use std::mem::MaybeUninit;

/// How the parts are laid out (docs/spec/MODELS.md §4, §5.1–5.3). Tokens of a sample at time t are
/// numbered k: the objects `0..N`, the body `N`, the tail's rows `N + 1 ..` (the same at
/// every t).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Assembly {
    /// `transformer_ut`: one sequence per sample, `[objects (t·N + i), body (t), tail]`,
    /// `[B, T·N + T + R, h]`.
    Joint,
    /// `transformer_tft`: one sequence per sample and entity (objects, then the body),
    /// `[entity's T steps, tail]`, `[B·(N + 1), T + R, h]`; the tail is shared by the
    /// sample's entities.
    PerEntity,
    /// `transformer_sft` as coded: one sequence per sample and token over time,
    /// `[B·(N + 1 + R), T, h]`; a tail token is the same at every step.
    PerToken,
    /// `transformer_sft`, the paper's variant: one sequence per sample and step over its
    /// tokens, `[B·T, N + 1 + R, h]`.
    PerStep,
}

#[derive(Clone, Copy)]
pub(super) struct Dims {
    b: usize,
    t: usize,
    n: usize,
    r: usize,
    pub h: usize,
}

/// Where an output row comes from.
#[derive(Clone, Copy)]
enum Src {
    /// Row of `o [B, T, N, h]`.
    Obj(usize),
    /// Row of `bd [B, T, 1, h]`.
    Body(usize),
    /// Row of `tail [B, R, h]`.
    Tail(usize),
}

impl Dims {
    fn e(&self) -> usize {
        self.n + 1
    }
    /// Tokens per sample and step.
    fn k(&self) -> usize {
        self.e() + self.r
    }
    /// The dimensions of objects `o`, body `bd` and tail `tail` of the same samples, or an
    /// error naming `op` and the shapes.
    pub(super) fn of(o: &[usize], bd: &[usize], tail: &[usize], op: &str) -> Result<Dims> {
        dims(o, bd, tail).ok_or_else(|| {
            candle_core::Error::Msg(format!(
                "{op}: objects {o:?}, body {bd:?}, tail {tail:?} (want [B,T,N,h], [B,T,1,h], [B,R,h], none empty)"
            ))
        })
    }
    /// Sequences and their length.
    pub(super) fn out(&self, how: Assembly) -> (usize, usize) {
        match how {
            Assembly::Joint => (self.b, self.t * self.e() + self.r),
            Assembly::PerEntity => (self.b * self.e(), self.t + self.r),
            Assembly::PerToken => (self.b * self.k(), self.t),
            Assembly::PerStep => (self.b * self.t, self.k()),
        }
    }
    /// Token `k` of sample `b` at step `t`.
    fn token(&self, b: usize, t: usize, k: usize) -> Src {
        if k < self.n {
            Src::Obj((b * self.t + t) * self.n + k)
        } else if k == self.n {
            Src::Body(b * self.t + t)
        } else {
            Src::Tail(b * self.r + k - self.e())
        }
    }
    /// The source of position `j` of output sequence `s`.
    fn source(&self, how: Assembly, s: usize, j: usize) -> Src {
        let (t, n, e) = (self.t, self.n, self.e());
        match how {
            Assembly::Joint if j < t * n => self.token(s, j / n, j % n),
            Assembly::Joint if j < t * e => self.token(s, j - t * n, n),
            Assembly::Joint => Src::Tail(s * self.r + j - t * e),
            Assembly::PerEntity if j < t => self.token(s / e, j, s % e),
            Assembly::PerEntity => Src::Tail((s / e) * self.r + j - t),
            Assembly::PerToken => self.token(s / self.k(), j, s % self.k()),
            Assembly::PerStep => self.token(s / t, s % t, j),
        }
    }
    /// The output row of token `k ≤ N` (an object or the body) of sample `b` at step `t`:
    /// each is copied exactly once.
    fn row_of(&self, how: Assembly, b: usize, t: usize, k: usize) -> usize {
        let (_, len) = self.out(how);
        match how {
            Assembly::Joint if k < self.n => b * len + t * self.n + k,
            Assembly::Joint => b * len + self.t * self.n + t,
            Assembly::PerEntity => (b * self.e() + k) * len + t,
            Assembly::PerToken => (b * self.k() + k) * len + t,
            Assembly::PerStep => (b * self.t + t) * len + k,
        }
    }
    /// The output rows that copy tail row `r` of sample `b`, in the order their gradients
    /// are summed.
    fn tail_rows(&self, how: Assembly, b: usize, r: usize) -> impl Iterator<Item = usize> {
        let (_, len) = self.out(how);
        let d = *self;
        let copies = match how {
            Assembly::Joint => 1,
            Assembly::PerEntity => d.e(),
            Assembly::PerToken | Assembly::PerStep => d.t,
        };
        (0..copies).map(move |c| match how {
            Assembly::Joint => b * len + d.t * d.e() + r,
            Assembly::PerEntity => (b * d.e() + c) * len + d.t + r,
            Assembly::PerToken => (b * d.k() + d.e() + r) * len + c,
            Assembly::PerStep => (b * d.t + c) * len + d.e() + r,
        })
    }
}

/// `dst = src` (equal lengths), for fresh memory.
fn put(dst: &mut [MaybeUninit<f32>], src: &[f32]) {
    assert_eq!(dst.len(), src.len(), "sequence row lengths");
    // SAFETY: equal lengths, and `dst` (fresh memory, borrowed mutably) cannot overlap `src`.
    unsafe { std::ptr::copy_nonoverlapping(src.as_ptr(), dst.as_mut_ptr().cast(), src.len()) }
}

/// `which`: the row block of `o` and `bd` that holds each sample's trace (`None`: sample b's
/// own, block b).
fn forward(
    (o, bd, tail): (&[f32], &[f32], &[f32]),
    which: Option<&[u32]>,
    d: Dims,
    how: Assembly,
) -> Vec<f32> {
    let (seqs, len) = d.out(how);
    let h = d.h;
    // Sample b's object and body rows are blocks of T·N and T rows.
    let (ob, tb) = (d.t * d.n, d.t);
    let trace = |i: usize, block: usize| match which {
        Some(w) => w[i / block] as usize * block + i % block,
        None => i,
    };
    let per = len * h;
    fn row(x: &[f32], i: usize, h: usize) -> &[f32] {
        &x[i * h..(i + 1) * h]
    }
    // SAFETY: each sequence's `len` rows of `h` floats are all written (one `put` per row),
    // and `rows_written` hands out whole sequences.
    let (y, _) = unsafe {
        rows_written(seqs * per, per, |dst, first| {
            for (k, seq) in dst.chunks_mut(per).enumerate() {
                for (j, out) in seq.chunks_mut(h).enumerate() {
                    let src = match d.source(how, first + k, j) {
                        Src::Obj(i) => row(o, trace(i, ob), h),
                        Src::Body(i) => row(bd, trace(i, tb), h),
                        Src::Tail(i) => row(tail, i, h),
                    };
                    put(out, src);
                }
            }
        })
    };
    y
}

/// The gradients of the three parts from that of the sequences, `g`.
pub(super) fn backward(g: &[f32], d: Dims, how: Assembly) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let h = d.h;
    let row = |i: usize| &g[i * h..(i + 1) * h];
    // Per sample, so that every part is written in whole samples by the pool.
    let (ob, tb, rb) = (d.t * d.n * h, d.t * h, d.r * h);
    // SAFETY: each closure writes every row of the samples it is given: objects and body
    // rows are copied from the one output row that holds them; a tail row is the first of
    // its copies, then the others added in `tail_rows` order (the same whatever the threads).
    unsafe {
        let (dobj, _) = rows_written(d.b * ob, ob, |dst, first| {
            for (k, x) in dst.chunks_mut(ob).enumerate() {
                for (i, x) in x.chunks_mut(h).enumerate() {
                    let (t, obj) = (i / d.n, i % d.n);
                    put(x, row(d.row_of(how, first + k, t, obj)));
                }
            }
        });
        let (dbody, _) = rows_written(d.b * tb, tb, |dst, first| {
            for (k, x) in dst.chunks_mut(tb).enumerate() {
                for (t, x) in x.chunks_mut(h).enumerate() {
                    put(x, row(d.row_of(how, first + k, t, d.n)));
                }
            }
        });
        let (dtail, _) = rows_written(d.b * rb, rb, |dst, first| {
            for (k, x) in dst.chunks_mut(rb).enumerate() {
                for (r, x) in x.chunks_mut(h).enumerate() {
                    let mut rows = d.tail_rows(how, first + k, r);
                    put(
                        x,
                        row(rows.next().expect("a tail row is copied at least once")),
                    );
                    // SAFETY: `put` wrote every element of `x` just above.
                    let x = &mut *(x as *mut [MaybeUninit<f32>] as *mut [f32]);
                    for i in rows {
                        let src = row(i);
                        simd(
                            #[inline(always)]
                            || x.iter_mut().zip(src).for_each(|(a, &v)| *a += v),
                        );
                    }
                }
            }
        });
        (dobj, dbody, dtail)
    }
}

/// The sequences, laid out as `how` says, of the parts (objects, body, tail: storage and
/// layout each) a custom op `op` was given, and the parts' dimensions.
pub(super) fn assembled(
    [(os, ol), (bs, bl), (ts, tl)]: [(&CpuStorage, &Layout); 3],
    how: Assembly,
    op: &str,
) -> Result<(Vec<f32>, Dims)> {
    let d = Dims::of(ol.dims(), bl.dims(), tl.dims(), op)?;
    let parts = (
        cpu_f32(os, ol, op)?,
        cpu_f32(bs, bl, op)?,
        cpu_f32(ts, tl, op)?,
    );
    Ok((forward(parts, None, d, how), d))
}

/// The sequences' count and length for parts of these shapes, as [`sequences`] lays them
/// out (`None` for shapes it refuses).
pub fn sequence_shape(
    o: &[usize],
    bd: &[usize],
    tail: &[usize],
    how: Assembly,
) -> Option<(usize, usize)> {
    dims(o, bd, tail).map(|d| d.out(how))
}

struct Sequences(Assembly);

fn dims(o: &[usize], bd: &[usize], tail: &[usize]) -> Option<Dims> {
    let d = gathered_dims(o, bd, tail)?;
    (o[0] == d.b).then_some(d)
}

/// As `dims`, with as many traces in `o` and `bd` as they like (at least one).
fn gathered_dims(o: &[usize], bd: &[usize], tail: &[usize]) -> Option<Dims> {
    let (&[u, t, n, h], &[u2, t2, 1, h2], &[b, r, h3]) = (o, bd, tail) else {
        return None;
    };
    // Every part non-empty (the tail holds at least the query).
    let sizes_ok = [u, b, t, n, r, h].iter().all(|&x| x > 0);
    (sizes_ok && u == u2 && t == t2 && h == h2 && h == h3).then_some(Dims { b, t, n, r, h })
}

impl CustomOp3 for Sequences {
    fn name(&self) -> &'static str {
        "groundlab-sequences"
    }

    fn cpu_fwd(
        &self,
        os: &CpuStorage,
        ol: &Layout,
        bs: &CpuStorage,
        bl: &Layout,
        ts: &CpuStorage,
        tl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (y, d) = assembled([(os, ol), (bs, bl), (ts, tl)], self.0, self.name())?;
        let (seqs, len) = d.out(self.0);
        Ok((CpuStorage::F32(y), Shape::from((seqs, len, d.h))))
    }

    fn bwd(
        &self,
        o: &Tensor,
        bd: &Tensor,
        tail: &Tensor,
        _res: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let d = dims(o.dims(), bd.dims(), tail.dims())
            .ok_or_else(|| candle_core::Error::Msg("groundlab-sequences: shapes".into()))?;
        let (dobj, dbody, dtail) = with_data(g, |g| backward(g, d, self.0))?;
        Ok((
            Some(tensor(dobj, o)?),
            Some(tensor(dbody, bd)?),
            Some(tensor(dtail, tail)?),
        ))
    }
}

/// The attended sequences, laid out as `how` says, from the objects `[B, T, N, h]`, the
/// body `[B, T, 1, h]` and the tail `[B, R, h]` (a sample's words and the query).
pub fn sequences(o: &Tensor, bd: &Tensor, tail: &Tensor, how: Assembly) -> Result<Tensor> {
    o.contiguous()?
        .apply_op3(&bd.contiguous()?, &tail.contiguous()?, Sequences(how))
}

/// The same sequences for samples that share traces: `o [U, T, N, h]` and `bd [U, T, 1, h]`
/// hold each distinct trace once, `which[b] < U` names sample b's, `tail [B, R, h]`. For
/// inference: the result records no graph (no gradient reaches the parts). Evaluation pairs
/// many descriptions with each trace; this lets their trace-side work be done once per trace.
pub fn gathered_sequences(
    o: &Tensor,
    bd: &Tensor,
    which: &[u32],
    tail: &Tensor,
    how: Assembly,
) -> Result<Tensor> {
    const NAME: &str = "groundlab-gathered-sequences";
    let d = gathered_dims(o.dims(), bd.dims(), tail.dims())
        .filter(|d| d.b == which.len())
        .ok_or_else(|| {
            candle_core::Error::Msg(format!(
                "{NAME}: objects {:?}, body {:?}, tail {:?}, {} samples (want [U,T,N,h], \
                 [U,T,1,h], [B,R,h], B samples, none empty)",
                o.dims(),
                bd.dims(),
                tail.dims(),
                which.len()
            ))
        })?;
    let u = o.dim(0)?;
    if let Some(&w) = which.iter().find(|&&w| w as usize >= u) {
        candle_core::bail!("{NAME}: sample's trace {w} of {u}");
    }
    let (o, bd, tail) = (o.contiguous()?, bd.contiguous()?, tail.contiguous()?);
    let y = with_data(&o, |o| {
        with_data(&bd, |bd| {
            with_data(&tail, |tail| forward((o, bd, tail), Some(which), d, how))
        })
    })???;
    let (seqs, len) = d.out(how);
    Tensor::from_vec(y, (seqs, len, d.h), tail.device())
}

/// The rows that the first layer's sequences start with, once per distinct trace, in the
/// layouts that start each sequence with its trace's rows and end it in the pair's tail:
/// `Joint` (UT: the trace's T·(N + 1) tokens) and `PerEntity` (TFT: the entity's T steps).
/// The SFT layouts interleave the tail with the trace (`PerStep`) or hold no trace rows in
/// some sequences (`PerToken`).
pub struct TracePrefix {
    /// `[U', len, w]`: the prefixes' rows (U' = U traces, or U · (N + 1) entity traces).
    pub(super) rows: Vec<f32>,
    pub(super) len: usize,
    /// Floats a row (`w`).
    pub(super) width: usize,
    /// Per sequence of the gathered layout, the prefix it starts with.
    pub(super) src: Vec<u32>,
    /// Sequences a sample (pair) has: sequence s is pair s / per_pair's.
    pub(super) per_pair: usize,
}

/// Whether [`trace_prefix`] gives prefixes (on unless a benchmark turned it off).
static TRACE_PREFIX: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(true);

/// Turns the trace prefixes off and on again, for the benchmark to compare the shared-trace
/// forward with and without the first layer grouped by trace in one process, step by step
/// (as `set_row_blocks`).
pub fn set_trace_prefix(on: bool) {
    TRACE_PREFIX.store(on, std::sync::atomic::Ordering::Relaxed);
}

/// The prefixes of the sequences `gathered_sequences(o, bd, which, tail, how)` assembles, from
/// the same `o [U, T, N, w]` and `bd [U, T, 1, w]` (in practice the first layer's
/// projections of the trace rows), or `None` for a layout whose sequences do not start with
/// their trace's rows.
pub fn trace_prefix(
    o: &Tensor,
    bd: &Tensor,
    which: &[u32],
    how: Assembly,
) -> Result<Option<TracePrefix>> {
    const NAME: &str = "groundlab-trace-prefix";
    let (&[u, t, n, w], &[u2, t2, 1, w2]) = (o.dims(), bd.dims()) else {
        candle_core::bail!("{NAME}: objects {:?}, body {:?}", o.dims(), bd.dims());
    };
    if u != u2 || t != t2 || w != w2 || [u, t, n, w].contains(&0) {
        candle_core::bail!("{NAME}: objects {:?}, body {:?}", o.dims(), bd.dims());
    }
    if let Some(&x) = which.iter().find(|&&x| x as usize >= u) {
        candle_core::bail!("{NAME}: sample's trace {x} of {u}");
    }
    if !TRACE_PREFIX.load(std::sync::atomic::Ordering::Relaxed) {
        return Ok(None);
    }
    let e = n + 1;
    let (len, k) = match how {
        Assembly::Joint => (t * e, 1),
        Assembly::PerEntity => (t, e),
        Assembly::PerStep | Assembly::PerToken => return Ok(None),
    };
    let (o, bd) = (o.contiguous()?, bd.contiguous()?);
    let rows = with_data(&o, |o| {
        with_data(&bd, |bd| {
            let mut rows = Vec::with_capacity(u * e * t * w);
            for ui in 0..u {
                if how == Assembly::Joint {
                    rows.extend_from_slice(&o[ui * t * n * w..(ui + 1) * t * n * w]);
                    rows.extend_from_slice(&bd[ui * t * w..(ui + 1) * t * w]);
                    continue;
                }
                for ent in 0..e {
                    for ti in 0..t {
                        let step = ui * t + ti;
                        rows.extend_from_slice(if ent < n {
                            &o[(step * n + ent) * w..][..w]
                        } else {
                            &bd[step * w..][..w]
                        });
                    }
                }
            }
            rows
        })
    })??;
    let src = (0..which.len() * k)
        .map(|s| which[s / k] * k as u32 + (s % k) as u32)
        .collect();
    Ok(Some(TracePrefix {
        rows,
        len,
        width: w,
        src,
        per_pair: k,
    }))
}
