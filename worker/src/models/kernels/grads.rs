//! Parameter gradients that a kernel's backward hands straight to the gradient store, past
//! candle's accumulation.
//!
//! Why: candle's backward gives every tensor a gradient by zeroing a buffer of its size and
//! adding each contribution into it, one single-threaded pass each, while the other threads
//! sleep. For a parameter a kernel op reads, that is a zeroed buffer and an add for the
//! variable, and for the encoder layer's packed parameters (and the LSTM's `[W_hh | b]`) a
//! third and fourth pass through the concatenation that packed them: the passes took 3–4 %
//! of a Transformer step and 6–8 % of an LSTM-flat step. Inside [`backward`] the kernels
//! give a variable's gradient here instead, and [`backward`] puts it in the store: the same
//! numbers (`0 + g` is `g`, but for the sign of a zero, which Adam's moments do not keep),
//! without the passes.
//!
//! A model's forward builds the graph for one or the other: the encoder layer and the LSTM
//! read their variables outside candle's graph when [`set_direct`] is on (the default), and
//! their backward then refuses to run outside [`backward`], which would drop those
//! gradients; `set_direct(false)` builds the graph candle alone can differentiate.
//!
//! The list is per thread. A `Tensor::backward` that rayon runs on a thread inside another
//! step's [`backward`] (a whole job stolen while a kernel waits for its loop) would give its
//! linear layers' gradients to that list: train through [`backward`] only.

use candle_core::backprop::GradStore;
use candle_core::{Result, Tensor};
use std::cell::RefCell;
use std::sync::atomic::{AtomicBool, Ordering};

static DIRECT: AtomicBool = AtomicBool::new(true);

thread_local! {
    /// `(variable, gradient)` in the order the kernels' backward passes gave them, in the
    /// innermost [`backward`] running on this thread; `None` outside one.
    static GIVEN: RefCell<Option<Vec<(Tensor, Tensor)>>> = const { RefCell::new(None) };
}

/// Turns handing parameter gradients straight to the store on or off (for the benchmark's
/// A/B and for a graph that `Tensor::backward` alone must differentiate). It takes effect
/// at the next forward pass.
pub fn set_direct(on: bool) {
    DIRECT.store(on, Ordering::Relaxed);
}

/// Whether a forward pass builds the graph whose parameter gradients [`backward`] collects.
fn direct() -> bool {
    DIRECT.load(Ordering::Relaxed)
}

/// `loss.backward()`, with the gradients the kernels hand over put in the store. A
/// variable given more than one gradient gets their sum, added in the order they came (as
/// candle adds them).
pub fn backward(loss: &Tensor) -> Result<GradStore> {
    /// Puts back the state of an enclosing `backward` on this thread, also when this one
    /// fails or panics. There can be one: while a kernel of a step waits for its parallel
    /// loop, rayon may run another step's whole backward on the waiting thread (work
    /// stealing), and that one starts and ends inside the wait.
    struct Enclosing(Option<Vec<(Tensor, Tensor)>>);
    impl Drop for Enclosing {
        fn drop(&mut self) {
            GIVEN.set(self.0.take());
        }
    }
    let enclosing = Enclosing(GIVEN.replace(Some(Vec::new())));
    let grads = loss.backward();
    let given = GIVEN.take().unwrap_or_default();
    drop(enclosing);
    let mut grads = grads?;
    for (var, g) in given {
        let g = match grads.remove(&var) {
            Some(before) => before.add(&g)?,
            None => g,
        };
        grads.insert(&var, g);
    }
    Ok(grads)
}

/// From a kernel's backward: `g`, the gradient of its input `p`. A variable's, inside
/// [`backward`] and with [`direct`] on, is kept for the store (`None`: candle has nothing
/// to add); any other is returned for candle to route.
pub(super) fn give(p: &Tensor, g: Tensor) -> Option<Tensor> {
    if !direct() || !p.is_variable() {
        return Some(g);
    }
    GIVEN.with_borrow_mut(|given| match given {
        Some(given) => {
            given.push((p.clone(), g));
            None
        }
        None => Some(g),
    })
}

/// From a kernel's backward: `g`, the gradient of variable `var`, which the op read outside
/// candle's graph (see the module's notes); an error outside [`backward`], where it would
/// be lost.
pub(super) fn give_read(op: &str, var: &Tensor, g: Tensor) -> Result<()> {
    GIVEN.with_borrow_mut(|given| match given {
        Some(given) => {
            given.push((var.clone(), g));
            Ok(())
        }
        None => candle_core::bail!(
            "{op}: its parameters' gradients come from `kernels::backward` (`Tensor::backward` would drop them; `kernels::set_direct(false)` builds a graph it can differentiate)"
        ),
    })
}

/// Whether an op may read all of `params` outside candle's graph: [`direct`] is on and
/// each is a variable (which [`backward`] can put in the store).
pub(super) fn reads_directly(params: &[&Tensor]) -> bool {
    direct() && params.iter().all(|p| p.is_variable())
}
