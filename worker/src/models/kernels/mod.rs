//! Fused CPU kernels with hand-written backward passes: the linear layer (bias and ReLU
//! around the GEMM), LayerNorm, dropout (and the positional encoding added before it), a
//! Transformer's input tokens (two projections, the positions and dropout between them), the
//! attention core, a whole Transformer encoder layer (and a stack of them as one op), the
//! assembly of a Transformer's token sequences, an LSTM layer (input projection and
//! recurrence), and Adam's update in place. Their parameters' gradients go straight to the
//! gradient store (`grads.rs`): train through [`backward`], not `Tensor::backward`.
//!
//! Why: candle runs every elementwise op, broadcast and reduction as its own single-threaded
//! pass with a fresh output tensor, and its backward adds up the gradients of a tensor used
//! twice in yet more passes. A Transformer step was two thirds such passes and one third GEMM.
//! Each op here reads its inputs once, works on row blocks in parallel (rayon, the pool candle
//! uses), calls the GEMM of the `gemm` crate (the one candle uses) on strided views instead
//! of copying heads or time steps out, and keeps for backward only what backward needs (the
//! encoder layer 8 h floats per token and, in training, the attention softmax; the LSTM its
//! gates and cells). Each op of `models/ops.rs` runs one of these or its composite form
//! (candle's primitives, for other devices and for `GROUNDLAB_KERNELS=composite`);
//! `worker/tests/kernels.rs` checks every op against candle primitives, output and gradients.
//!
//! Dropout masks come from a counter-based hash of (seed, element index) so that backward
//! regenerates them instead of storing them, and so that any chunking gives the same mask.
#![allow(unsafe_code)]

use candle_core::{
    CpuStorage, CustomOp1, CustomOp2, CustomOp3, Layout, Result, Shape, Storage, Tensor,
};
use rayon::prelude::*;
use std::ops::Range;

mod buffers;
mod data;
mod dropout;
mod matmul;
pub mod peak;
mod simd;

use buffers::*;
pub use data::applies;
use data::*;
use dropout::*;
pub use dropout::{dropout, keep, Mask};
use matmul::*;
pub use matmul::{
    gemm_flops, record_gemms, recorded_gemms, set_dense_weights, set_row_blocks, set_thread_blocks,
    GemmCall, Replay,
};
use simd::*;
pub use simd::{exp, isa};

mod adam;
mod attention;
mod encoder;
mod grads;
mod last_attention;
mod linear;
mod lstm;
mod norm;
mod positions;
mod sequences;
mod tokens;

pub use adam::adam_update;
pub use attention::{attention, attention_mask_index};
pub use encoder::{
    encoder_layer, encoder_layer_grouped, encoder_layer_projected, encoder_stack,
    encoder_stack_over, keep_softmax, set_stack_over_sequences, EncoderParams, LayerMasks, Rows,
    KEPT_SOFTMAX_MAX,
};
pub use grads::{backward, set_direct};
pub use linear::linear;
pub use lstm::lstm_layer;
pub use norm::layer_norm;
pub use positions::{add_positions, fused_positions, set_fused_positions};
pub use sequences::{
    gathered_sequences, sequence_shape, sequences, set_trace_prefix, trace_prefix, Assembly,
    TracePrefix,
};
pub use tokens::{set_fused_tokens, tokens, Layer, Positions};

/// Runs `f` on a thread of the pool the kernels share their loops out on.
///
/// Why: a parallel loop started from a thread outside the pool is injected into it, and the
/// caller sleeps until a pool thread has run it, so every loop costs a wake-up each way
/// (futex calls, which on a virtual machine are interrupts between vCPUs: 7–9 % of a UT
/// step's samples went to waking threads). Started from a pool thread, the same loop is
/// split in place, the caller working on its share while the other threads steal the rest.
/// The kernels split their work by shape alone, so where the loops start changes no bit.
pub fn on_pool<R: Send>(f: impl FnOnce() -> R + Send) -> R {
    if rayon::current_thread_index().is_some() {
        f()
    } else {
        rayon::scope(|_| f())
    }
}
