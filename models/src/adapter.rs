//! One LoRA adapter on one linear layer and its dropout: scaling * B(A(dropout(x))), the masks keyed by
//! the scope a trainer opens ([`dropout_scope`]) and the adapter's module path, so the layer loop's
//! recompute replays them. A leaf: `crate::nn::Linear` holds an adapter, `crate::lora` puts them on
//! a model and saves them in PEFT's format.

use ogd_ops::rng::Key;
use tch::Tensor;

use crate::{ModelError, Result};

/// One adapter on one linear layer.
pub struct Lora {
    /// [r, in]
    pub a: Tensor,
    /// [out, r]
    pub b: Tensor,
    pub scaling: f64,
    pub dropout: f64,
    /// Dropout is applied only while training.
    pub training: bool,
    /// Whether `scaling * B A` is currently added into the layer's weight.
    pub merged: bool,
    /// This adapter's dropout stream under the current [`dropout_scope`]: its module path, hashed.
    pub stream: Key,
}

impl Lora {
    /// `scaling` and `dropout` as `crate::lora::LoraConfig` gives them; `path`: the layer's module path.
    pub fn new(a: Tensor, b: Tensor, scaling: f64, dropout: f64, path: &str, training: bool) -> Lora {
        Lora { a, b, scaling, dropout, training, merged: false, stream: Key(0).fold_str(path) }
    }

    /// scaling * B(A(dropout(x))).
    pub fn delta(&self, x: &Tensor) -> Result<Tensor> {
        let x = if self.training && self.dropout > 0.0 && !NO_DROPOUT.with(|c| c.get()) {
            // The mask is a function of (scope key, adapter): the layer loop's recompute in backward
            // runs under the same key and so replays the forward's mask exactly.
            let scope = DROPOUT_KEY.with(|k| k.get()).ok_or_else(|| ModelError::Input("LoRA dropout is on but no dropout scope is set: run training through lora::dropout_scope (the layer loop sets one per layer)".into()))?;
            ogd_ops::rng::dropout(x, self.dropout, Key(scope.0 ^ self.stream.0))?
        } else {
            x.shallow_clone()
        };
        Ok(x.f_linear::<Tensor>(&self.a, None)?.f_linear::<Tensor>(&self.b, None)? * self.scaling)
    }
}

thread_local! {
    static DROPOUT_KEY: std::cell::Cell<Option<Key>> = const { std::cell::Cell::new(None) };
    static NO_DROPOUT: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

/// Run `f` with every adapter's dropout off: what a trainer's held-out losses and reports (greedy
/// decoding) run under in the middle of training, where the adapters are in training mode.
pub fn without_dropout<R>(f: impl FnOnce() -> R) -> R {
    let prev = NO_DROPOUT.with(|c| c.replace(true));
    struct Restore(bool);
    impl Drop for Restore {
        fn drop(&mut self) {
            NO_DROPOUT.with(|c| c.set(self.0));
        }
    }
    let _restore = Restore(prev);
    f()
}

/// Run `f` with LoRA dropout masks drawn from `key` (combined with each adapter's stream). A trainer
/// opens one scope per micro-batch (key = seed, step, micro-batch); the layer loop folds in the layer
/// index for each layer pass, in forward and in the backward recompute alike.
pub fn dropout_scope<R>(key: Key, f: impl FnOnce() -> R) -> R {
    let prev = DROPOUT_KEY.with(|k| k.replace(Some(key)));
    struct Restore(Option<Key>);
    impl Drop for Restore {
        fn drop(&mut self) {
            DROPOUT_KEY.with(|k| k.set(self.0));
        }
    }
    let _restore = Restore(prev);
    f()
}

/// The scope key in force, if any (the layer loop derives per-layer keys from it).
pub fn current_dropout_key() -> Option<Key> {
    DROPOUT_KEY.with(|k| k.get())
}
