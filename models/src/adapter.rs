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
    /// [`Lora::add_to`] adds the delta inside B's GEMM (`addmm`: the scale on A's small output, the
    /// sum in the GEMM's epilogue) instead of as two passes over the layer's whole output (a scale,
    /// then an add). On by default; `crate::lora::set_fused_add` switches a model's adapters.
    pub fused_add: bool,
    /// The layer and its adapter run as one autograd node (`ogd_ops::kernels::lora_linear`): the
    /// adapter's input gradient added inside the base's GEMM instead of autograd's separate sum. Off
    /// by default (`lora.fused_backward`, `--fused-lora-backward`); only where the base is frozen.
    pub fused_backward: bool,
    /// The layer's frozen weight is FP8 (e4m3fn, `lora.fp8_base`, `crate::lora::set_fp8_base`): its
    /// per-row scales and how the input gradient is computed. Only with `fused_backward` (the node
    /// that runs the FP8 GEMMs).
    pub base_fp8: Option<BaseFp8>,
}

/// The scales of an FP8 frozen weight and which of its GEMMs are FP8.
pub struct BaseFp8 {
    /// [out] f32: row i of the weight is `q[i] * scale[i]`.
    pub scale: Tensor,
    pub gemms: ogd_ops::kernels::Fp8Gemms,
}

impl Lora {
    /// `scaling` and `dropout` as `crate::lora::LoraConfig` gives them; `path`: the layer's module path.
    pub fn new(a: Tensor, b: Tensor, scaling: f64, dropout: f64, path: &str, training: bool) -> Lora {
        Lora { a, b, scaling, dropout, training, merged: false, stream: Key(0).fold_str(path), fused_add: true, fused_backward: false, base_fp8: None }
    }

    /// scaling * B(A(dropout(x))).
    pub fn delta(&self, x: &Tensor) -> Result<Tensor> {
        Ok(self.dropped(x)?.f_linear::<Tensor>(&self.a, None)?.f_linear::<Tensor>(&self.b, None)? * self.scaling)
    }

    /// y + scaling * B(A(dropout(x))): `y` the base layer's output for `x`. Fused ([`Lora::fused_add`]):
    /// dropout's 1 / (1 - p) and the scaling go on A's [tokens, r] output rather than over x (one pass
    /// over x fewer: x is 18,944 wide at down_proj) and B's GEMM adds into `y` (one pass over the
    /// output, rounded once); else [`Lora::delta`] and an add.
    pub fn add_to(&self, y: &Tensor, x: &Tensor) -> Result<Tensor> {
        if !self.fused_add {
            return Ok(y + self.delta(x)?);
        }
        let shape = y.size();
        let (r, out) = (self.a.size()[0], shape[shape.len() - 1]);
        let (kept, keep_scale) = match self.dropout_keys()? {
            Some(keys) => (ogd_ops::rng::kept(x, self.dropout, &keys)?, 1.0 / (1.0 - self.dropout)),
            None => (x.shallow_clone(), 1.0),
        };
        let xa = kept.f_linear::<Tensor>(&self.a, None)?.f_mul_scalar(self.scaling * keep_scale)?;
        Ok(y.f_reshape([-1, out])?.f_addmm(&xa.f_reshape([-1, r])?, &self.b.f_transpose(0, 1)?)?.f_view(shape.as_slice())?)
    }

    /// The base linear (`w`, `bias`) and this adapter on `x` as one autograd node
    /// ([`Lora::fused_backward`]); None where it does not apply (a base that trains), for the caller's
    /// composite.
    pub fn linear(&self, x: &Tensor, w: &Tensor, bias: Option<&Tensor>) -> Result<Option<Tensor>> {
        if !self.fused_backward || w.requires_grad() || bias.is_some_and(|b| b.requires_grad()) {
            return Ok(None);
        }
        let (keep, keep_scale) = match self.dropout_keys()? {
            Some(keys) => (ogd_ops::rng::keep_mask_rows(x, self.dropout, &keys)?, 1.0 / (1.0 - self.dropout)),
            None => (None, 1.0),
        };
        let fp8 = self.base_fp8.as_ref().map(|f| ogd_ops::kernels::Fp8Weight { scale: &f.scale, gemms: f.gemms });
        Ok(Some(ogd_ops::kernels::lora_linear(x, w, bias, &self.a, &self.b, keep.as_ref(), self.scaling * keep_scale, fp8)?))
    }

    /// `x` under this adapter's dropout (training, dropout on, not switched off).
    fn dropped(&self, x: &Tensor) -> Result<Tensor> {
        match self.dropout_keys()? {
            Some(keys) => Ok(ogd_ops::rng::dropout(x, self.dropout, &keys)?),
            None => Ok(x.shallow_clone()),
        }
    }

    /// The keys of this adapter's dropout masks (one, or one per row of a packed micro-batch), when
    /// dropout applies (training, p > 0, not switched off).
    fn dropout_keys(&self) -> Result<Option<Vec<Key>>> {
        if !self.training || self.dropout <= 0.0 || NO_DROPOUT.with(|c| c.get()) {
            return Ok(None);
        }
        // The mask is a function of (scope key, adapter): the layer loop's recompute in backward runs
        // under the same key and so replays the forward's mask exactly.
        let scope = current_dropout_keys().ok_or_else(|| ModelError::Input("LoRA dropout is on but no dropout scope is set: run training through lora::dropout_scope (the layer loop sets one per layer)".into()))?;
        Ok(Some(scope.iter().map(|k| Key(k.0 ^ self.stream.0)).collect()))
    }
}

thread_local! {
    static DROPOUT_KEYS: std::cell::RefCell<Option<Vec<Key>>> = const { std::cell::RefCell::new(None) };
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
    dropout_scope_rows(vec![key], f)
}

/// [`dropout_scope`] for a packed micro-batch: row b of every adapter's [B, ...] input draws its mask
/// from `keys[b]`, the key that sample's own scope would have had, so packing samples into one forward
/// keeps each one's masks (a row's mask is a function of its key and the element's offset in the row,
/// so right-padding a sample does not move its mask either).
pub fn dropout_scope_rows<R>(keys: Vec<Key>, f: impl FnOnce() -> R) -> R {
    let prev = DROPOUT_KEYS.with(|k| k.replace(Some(keys)));
    struct Restore(Option<Vec<Key>>);
    impl Drop for Restore {
        fn drop(&mut self) {
            DROPOUT_KEYS.with(|k| *k.borrow_mut() = self.0.take());
        }
    }
    let _restore = Restore(prev);
    f()
}

/// Run `f` under row `j`'s key alone of a packed scope ([`dropout_scope_rows`]): a trainer stage that
/// runs a micro-batch's samples one at a time gives sample j the masks it would have had packed. With
/// one key or no scope, `f` runs under the scope as it is.
pub fn row_scope<R>(j: usize, f: impl FnOnce() -> R) -> R {
    // A row past the scope's keys runs under the packed scope, whose row check then refuses it.
    match current_dropout_keys() {
        Some(keys) if keys.len() > 1 && j < keys.len() => dropout_scope(keys[j], f),
        _ => f(),
    }
}

/// The scope's keys in force, if any (the layer loop derives per-layer keys from them).
pub fn current_dropout_keys() -> Option<Vec<Key>> {
    DROPOUT_KEYS.with(|k| k.borrow().clone())
}

#[cfg(test)]
mod tests {
    use super::*;
    use ogd_ops::kernels::Fp8Gemms;
    use tch::{Device, Kind};

    /// The layer and its adapter as one autograd node (`fused_backward`) give the composite's output
    /// and the same gradients for x, A and B (W frozen, with and without a bias), without dropout,
    /// with one key, and with a packed micro-batch's per-row keys.
    #[test]
    fn the_fused_backward_equals_the_composite() {
        let key = Key::new(5);
        let x = ogd_ops::rng::normal(key.fold(0), &[2, 5, 12], Kind::Float, Device::Cpu).unwrap().set_requires_grad(true);
        let w = ogd_ops::rng::normal(key.fold(1), &[7, 12], Kind::Float, Device::Cpu).unwrap();
        let bias = ogd_ops::rng::normal(key.fold(5), &[7], Kind::Float, Device::Cpu).unwrap();
        let a = ogd_ops::rng::normal(key.fold(2), &[4, 12], Kind::Float, Device::Cpu).unwrap().set_requires_grad(true);
        let b = ogd_ops::rng::normal(key.fold(3), &[7, 4], Kind::Float, Device::Cpu).unwrap().set_requires_grad(true);
        let g = ogd_ops::rng::normal(key.fold(4), &[2, 5, 7], Kind::Float, Device::Cpu).unwrap();
        for (dropout, keys) in [(0.0, vec![key.fold(9)]), (0.3, vec![key.fold(9)]), (0.3, vec![key.fold(9), key.fold(10)])] {
            for with_bias in [false, true] {
                let run = |fused: bool| -> Vec<Tensor> {
                    let mut l = Lora::new(a.shallow_clone(), b.shallow_clone(), 0.5, dropout, "layers.0.q_proj", true);
                    l.fused_backward = fused;
                    let bias = with_bias.then(|| bias.shallow_clone());
                    let y = dropout_scope_rows(keys.clone(), || -> Result<Tensor> {
                        match l.linear(&x, &w, bias.as_ref())? {
                            Some(y) => Ok(y),
                            None => l.add_to(&x.linear(&w, bias.as_ref()), &x),
                        }
                    })
                    .unwrap();
                    (&y * &g).sum(Kind::Float).backward();
                    let out = vec![y.detach(), x.grad().copy(), a.grad().copy(), b.grad().copy()];
                    for t in [&x, &a, &b] {
                        t.shallow_clone().zero_grad();
                    }
                    out
                };
                let (fused, composite) = (run(true), run(false));
                for (what, f, c) in ["output", "dx", "dA", "dB"].iter().zip(&fused).zip(&composite).map(|((w, f), c)| (w, f, c)) {
                    let gap = f64::try_from((f - c).abs().max()).unwrap() / f64::try_from(c.abs().max()).unwrap();
                    assert!(gap < 1e-6, "dropout {dropout}, {} keys, bias {with_bias}: {what} differs by {gap:.1e}", keys.len());
                }
            }
        }
        // A base that trains is left to the composite.
        let l = Lora { fused_backward: true, ..Lora::new(a.shallow_clone(), b.shallow_clone(), 0.5, 0.0, "p", true) };
        assert!(l.linear(&x, &w.copy().set_requires_grad(true), None).unwrap().is_none());
    }

    /// With an FP8 base weight the node is the GEMMs of the quantized operands: its output is x's
    /// row-wise quantization times W's, dequantized (`weights`: x itself), plus the adapter; its dx
    /// (`all`) that of dy times W's scales quantized per row against W's e4m3 values, or (`forward`,
    /// `weights`) dy against W dequantized; dA and dB as the bf16 node's (they do not touch W). And it
    /// stays near the exact layer (e4m3's 2^-4 steps).
    #[test]
    fn the_fp8_base_node_is_the_gemms_of_its_quantized_operands() {
        use ogd_ops::fp8::{dequantize, quantize_rows};
        let key = Key::new(8);
        let x = ogd_ops::rng::normal(key.fold(0), &[2, 5, 32], Kind::Float, Device::Cpu).unwrap().set_requires_grad(true);
        let w = ogd_ops::rng::normal(key.fold(1), &[48, 32], Kind::Float, Device::Cpu).unwrap();
        let bias = ogd_ops::rng::normal(key.fold(5), &[48], Kind::Float, Device::Cpu).unwrap();
        let a = ogd_ops::rng::normal(key.fold(2), &[4, 32], Kind::Float, Device::Cpu).unwrap().set_requires_grad(true);
        let b = ogd_ops::rng::normal(key.fold(3), &[48, 4], Kind::Float, Device::Cpu).unwrap().set_requires_grad(true);
        let g = ogd_ops::rng::normal(key.fold(4), &[2, 5, 48], Kind::Float, Device::Cpu).unwrap();
        let (wq, ws) = quantize_rows(&w, None).unwrap();
        let grads = |y: &Tensor| -> Vec<Tensor> {
            (y * &g).sum(Kind::Float).backward();
            let out = vec![y.detach(), x.grad().copy(), a.grad().copy(), b.grad().copy()];
            for t in [&x, &a, &b] {
                t.shallow_clone().zero_grad();
            }
            out
        };
        let rel = |p: &Tensor, q: &Tensor| f64::try_from((p - q).abs().max()).unwrap() / f64::try_from(q.abs().max()).unwrap();
        let exact = {
            let l = Lora { fused_backward: true, ..Lora::new(a.shallow_clone(), b.shallow_clone(), 0.5, 0.0, "p", true) };
            grads(&l.linear(&x, &w, Some(&bias)).unwrap().unwrap())
        };
        for gemms in [Fp8Gemms::None, Fp8Gemms::Forward, Fp8Gemms::All] {
            let l = Lora { fused_backward: true, base_fp8: Some(BaseFp8 { scale: ws.shallow_clone(), gemms }), ..Lora::new(a.shallow_clone(), b.shallow_clone(), 0.5, 0.0, "p", true) };
            let ours = grads(&l.linear(&x, &wq, Some(&bias)).unwrap().unwrap());
            let x2 = x.detach().reshape([-1, 32]);
            let (xq, xs) = quantize_rows(&x2, None).unwrap();
            let wd = dequantize(&wq, &ws, Kind::Float).unwrap();
            let lora_y = x2.matmul(&a.detach().tr()).matmul(&b.detach().tr()) * 0.5;
            let x_used = if gemms == Fp8Gemms::None { x2.shallow_clone() } else { dequantize(&xq, &xs, Kind::Float).unwrap() };
            let y = (x_used.matmul(&wd.tr()) + &bias + &lora_y).reshape([2, 5, 48]);
            let dy = g.reshape([-1, 48]);
            let lora_dx = dy.matmul(&b.detach()).matmul(&a.detach()) * 0.5;
            let base_dx = if gemms == Fp8Gemms::All {
                let (dq, ds) = quantize_rows(&dy, Some(&ws)).unwrap();
                dequantize(&dq, &ds, Kind::Float).unwrap().matmul(&wq.to_kind(Kind::Float))
            } else {
                dy.matmul(&wd)
            };
            let dx = (base_dx + lora_dx).reshape([2, 5, 32]);
            assert!(rel(&ours[0], &y) < 1e-6, "output: {:.1e}", rel(&ours[0], &y));
            assert!(rel(&ours[1], &dx) < 1e-6, "dx ({gemms:?}): {:.1e}", rel(&ours[1], &dx));
            for i in 2..4 {
                assert!(rel(&ours[i], &exact[i]) < 1e-6, "d{} as the bf16 node's", ["A", "B"][i - 2]);
            }
            for (i, what) in ["output", "dx"].iter().enumerate() {
                let gap = rel(&ours[i], &exact[i]);
                assert!(gap > 1e-5 && gap < 0.1, "{what} ({gemms:?}): {gap:.1e} from the exact layer, expected e4m3's rounding");
            }
        }
    }

    /// The fused add (dropout's scale on A's output, B's GEMM adding into the base output) gives the
    /// separate passes' output and the same gradients for x, A and B, on 3-D inputs, with dropout on
    /// (the same keyed mask, so some of x's gradient is zero in both).
    #[test]
    fn the_fused_add_equals_the_separate_passes() {
        let key = Key::new(3);
        let x = ogd_ops::rng::normal(key.fold(0), &[2, 5, 12], Kind::Float, Device::Cpu).unwrap().set_requires_grad(true);
        let w = ogd_ops::rng::normal(key.fold(1), &[7, 12], Kind::Float, Device::Cpu).unwrap();
        let a = ogd_ops::rng::normal(key.fold(2), &[4, 12], Kind::Float, Device::Cpu).unwrap().set_requires_grad(true);
        let b = ogd_ops::rng::normal(key.fold(3), &[7, 4], Kind::Float, Device::Cpu).unwrap().set_requires_grad(true);
        let g = ogd_ops::rng::normal(key.fold(4), &[2, 5, 7], Kind::Float, Device::Cpu).unwrap();
        let run = |fused: bool| -> Vec<Tensor> {
            let mut l = Lora::new(a.shallow_clone(), b.shallow_clone(), 0.5, 0.3, "layers.0.q_proj", true);
            l.fused_add = fused;
            let y = dropout_scope(key.fold(9), || l.add_to(&x.linear::<Tensor>(&w, None), &x)).unwrap();
            (&y * &g).sum(Kind::Float).backward();
            let out = vec![y.detach(), x.grad().copy(), a.grad().copy(), b.grad().copy()];
            for t in [&x, &a, &b] {
                t.shallow_clone().zero_grad();
            }
            out
        };
        let (fused, separate) = (run(true), run(false));
        for (what, f, s) in ["output", "dx", "dA", "dB"].iter().zip(&fused).zip(&separate).map(|((w, f), s)| (w, f, s)) {
            let gap = f64::try_from((f - s).abs().max()).unwrap() / f64::try_from(s.abs().max()).unwrap();
            assert!(gap < 1e-6, "{what}: fused differs by {gap:.1e}");
        }
    }
}
