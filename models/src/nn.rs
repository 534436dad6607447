//! The building blocks shared by the models.

use ogd_checkpoints::weights::{Init, Weights};
use std::sync::atomic::{AtomicU8, Ordering};

use tch::{Kind, Tensor};

use crate::Result;

/// y = x W^T + b (+ a LoRA delta). `weight`: [out, in]; `bias`: [out].
pub struct Linear {
    pub weight: Tensor,
    /// The stored name `weight` was read from (empty for layers made in code): where a merged
    /// adapter is written back (`ogd export --merged`).
    pub key: String,
    pub bias: Option<Tensor>,
    /// An adapter on this layer (`crate::adapter`, put there by `crate::lora`), unless merged into `weight`.
    pub lora: Option<crate::adapter::Lora>,
    /// `weight` is stored FP8 (e4m3fn) with these per-output-row scales [out] (f32), by
    /// [`Linear::to_fp8`]: a frozen layer that takes no gradient, run by `ogd_ops::fp8::frozen_linear`.
    pub fp8_scale: Option<Tensor>,
}

impl Linear {
    /// `bias`: load `bias` [out] too.
    pub fn new(w: &Weights, in_dim: i64, out_dim: i64, bias: bool) -> Result<Linear> {
        let weight = w.get("weight", &[out_dim, in_dim], Init::Normal)?;
        let bias = if bias { Some(w.get("bias", &[out_dim], Init::Normal)?) } else { None };
        Ok(Linear { weight, key: w.key("weight"), bias, lora: None, fp8_scale: None })
    }

    /// Store the weight FP8 with one scale per output row, for the FP8 GEMM of a layer that takes no
    /// gradient (the frozen vision tower). `path` names the layer in errors: one with an adapter, a
    /// weight that trains, or sides that are not multiples of 16 (the FP8 GEMM's) cannot go FP8.
    pub fn to_fp8(&mut self, path: &str) -> Result<()> {
        if self.fp8_scale.is_some() {
            return Ok(());
        }
        let size = self.weight.size();
        if self.lora.is_some() || self.weight.requires_grad() {
            return Err(crate::ModelError::Input(format!("`{path}` trains (an adapter or a weight with a gradient): only frozen layers go FP8")));
        }
        if size.len() != 2 || size.iter().any(|d| d % 16 != 0) || !matches!(self.weight.kind(), Kind::BFloat16 | Kind::Float) || (self.weight.device().is_cuda() && self.weight.kind() != Kind::BFloat16) {
            return Err(crate::ModelError::Input(format!("`{path}` has a {:?} {size:?} weight; FP8 needs both sides multiples of 16 and bf16 (f32 too off CUDA)", self.weight.kind())));
        }
        let (q, scale) = ogd_ops::fp8::quantize_rows(&self.weight, None)?;
        self.weight = q;
        self.fp8_scale = Some(scale);
        Ok(())
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        if let Some(scale) = &self.fp8_scale {
            return Ok(ogd_ops::fp8::frozen_linear(x, &self.weight, scale, self.bias.as_ref())?);
        }
        // One node for the base GEMM and the adapter: no "lora" phase of its own (it holds the base's
        // GEMM too), so its time shows in the enclosing attention / MLP phase.
        if let Some(l) = self.lora.as_ref().filter(|l| !l.merged && l.fused_backward) {
            if let Some(y) = l.linear(x, &self.weight, self.bias.as_ref())? {
                return Ok(y);
            }
        }
        let y = x.f_linear(&self.weight, self.bias.as_ref())?;
        match &self.lora {
            Some(l) if !l.merged => ogd_ops::phases::phase("lora", || l.add_to(&y, x)),
            _ => Ok(y),
        }
    }
}

/// RMSNorm as Qwen2 and InternViT compute it: w * (x_f32 * rsqrt(mean(x_f32^2) + eps)).to(x dtype).
pub struct RmsNorm {
    pub weight: Tensor,
    pub eps: f64,
}

impl RmsNorm {
    pub fn new(w: &Weights, dim: i64, eps: f64) -> Result<RmsNorm> {
        Ok(RmsNorm { weight: w.get("weight", &[dim], Init::Ones)?, eps })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        ogd_ops::phases::phase("norm", || if fused_rms_norm_on(x.device()) { self.forward_fused(x) } else { self.forward_composite(x) })
    }

    /// Qwen2's own formula, op by op: the exact reference (transformers rounds in the same places).
    pub fn forward_composite(&self, x: &Tensor) -> Result<Tensor> {
        let kind = x.kind();
        let xf = x.f_to_kind(Kind::Float)?;
        let var = xf.f_square()?.f_mean_dim([-1i64].as_slice(), true, Kind::Float)?;
        let normed = (xf * (var + self.eps).f_rsqrt()?).f_to_kind(kind)?;
        Ok(self.weight.f_mul(&normed)?)
    }

    /// libtorch's `rms_norm` (one fused kernel each way on CUDA): the same formula with the weight
    /// applied before the one rounding to `x`'s dtype, so in bf16 it may differ from the composite in
    /// the last bit; in f32 they agree to rounding.
    pub fn forward_fused(&self, x: &Tensor) -> Result<Tensor> {
        let last = *x.size().last().unwrap_or(&0);
        Ok(x.f_rms_norm([last].as_slice(), Some(&self.weight), self.eps)?)
    }
}

/// A fused kernel's process-wide switch: unset (the default) fused on CUDA and the composite on the
/// CPU, where the parity tests hold ogd to transformers; `Some(on)` forces one. Set once, before the
/// first step, by the binary (from the job or the flags).
pub struct FusedSwitch(AtomicU8);

impl FusedSwitch {
    const AUTO: u8 = 0;
    const ON: u8 = 1;
    const OFF: u8 = 2;

    const fn new() -> FusedSwitch {
        FusedSwitch(AtomicU8::new(Self::AUTO))
    }

    pub fn set(&self, on: Option<bool>) {
        self.0.store(
            match on {
                None => Self::AUTO,
                Some(true) => Self::ON,
                Some(false) => Self::OFF,
            },
            Ordering::Relaxed,
        );
    }

    /// Whether the op over a tensor on `device` runs fused.
    pub fn on(&self, device: tch::Device) -> bool {
        match self.0.load(Ordering::Relaxed) {
            Self::ON => true,
            Self::OFF => false,
            _ => device.is_cuda(),
        }
    }
}

/// Which kernel every [`RmsNorm`] runs (`run.fused_norm`, `--fused-norm` / `--unfused-norm`):
/// libtorch's fused `rms_norm` on CUDA by default, where it made the distill step 8-12% faster and a
/// decode step 6-12% shorter on an H200 (docs/benchmarks.md, 2026-12-24), the op-by-op reference on
/// the CPU.
static FUSED_RMS_NORM: FusedSwitch = FusedSwitch::new();

/// Whether Qwen2's MLPs run SwiGLU as one kernel with its gradient (`ogd_ops::swiglu`,
/// `run.fused_swiglu`, `--fused-swiglu` / `--unfused-swiglu`) instead of autograd's `silu(g) * u`: by
/// default on CUDA, where it cut the distill step's peak by 6.7 GiB of 52.8 at 4 samples a forward on
/// an H200, its speed within the run-to-run spread (-1.6% to +1.6%; docs/benchmarks.md "Session 30").
static FUSED_SWIGLU: FusedSwitch = FusedSwitch::new();

/// See [`FUSED_RMS_NORM`].
pub fn set_fused_rms_norm(on: Option<bool>) {
    FUSED_RMS_NORM.set(on);
}

/// Whether an [`RmsNorm`] over a tensor on `device` runs fused.
pub fn fused_rms_norm_on(device: tch::Device) -> bool {
    FUSED_RMS_NORM.on(device)
}

/// See [`FUSED_SWIGLU`].
pub fn set_fused_swiglu(on: Option<bool>) {
    FUSED_SWIGLU.set(on);
}

/// Whether SwiGLU over a tensor on `device` runs as the one op.
pub fn fused_swiglu_on(device: tch::Device) -> bool {
    FUSED_SWIGLU.on(device)
}

/// Whether InternViT's residual adds its layer-scaled branch in one `addcmul` pass (x + ls * y,
/// rounded once; `--unfused-layer-scale` of the benches) instead of a multiply and an add, each a pass
/// over the tokens: on CUDA by default, the two ops (transformers' rounding) on the CPU.
static FUSED_LAYER_SCALE: FusedSwitch = FusedSwitch::new();

/// See [`FUSED_LAYER_SCALE`].
pub fn set_fused_layer_scale(on: Option<bool>) {
    FUSED_LAYER_SCALE.set(on);
}

/// Whether the layer-scaled residual over a tensor on `device` is the one pass.
pub fn fused_layer_scale_on(device: tch::Device) -> bool {
    FUSED_LAYER_SCALE.on(device)
}

/// Whether RoPE over a sequence that takes no gradient runs as one kernel (`ogd_ops::rope`, the same
/// bits as the composite; `--rope-seq-ops` of the benches: the composite): on CUDA by default.
static FUSED_ROPE_SEQ: FusedSwitch = FusedSwitch::new();

/// See [`FUSED_ROPE_SEQ`].
pub fn set_fused_rope_seq(on: Option<bool>) {
    FUSED_ROPE_SEQ.set(on);
}

/// Whether sequence RoPE over a tensor on `device` tries the kernel.
pub fn fused_rope_seq_on(device: tch::Device) -> bool {
    FUSED_ROPE_SEQ.on(device)
}

/// Whether RoPE over a sequence that takes a gradient (the training steps) runs as one autograd node
/// whose forward and backward are each one kernel (`ogd_ops::rope::apply_seq_grad`, the composite's
/// values and gradients bit for bit; `--rope-grad-ops` of the benches: autograd's composite): on CUDA
/// by default.
static FUSED_ROPE_GRAD: FusedSwitch = FusedSwitch::new();

/// See [`FUSED_ROPE_GRAD`].
pub fn set_fused_rope_grad(on: Option<bool>) {
    FUSED_ROPE_GRAD.set(on);
}

/// Whether sequence RoPE over a tensor on `device` that takes a gradient is the one node.
pub fn fused_rope_grad_on(device: tch::Device) -> bool {
    FUSED_ROPE_GRAD.on(device)
}

/// x + scale * y: [`FUSED_LAYER_SCALE`]'s one pass, or the multiply and the add.
pub fn add_scaled(x: &Tensor, scale: &Tensor, y: &Tensor) -> Result<Tensor> {
    if fused_layer_scale_on(x.device()) {
        return Ok(x.f_addcmul(scale, y)?);
    }
    Ok(x + scale * y)
}

/// silu(g) * u: [`FUSED_SWIGLU`]'s one op (h rounded once), or autograd's two.
pub fn swiglu(g: &Tensor, u: &Tensor) -> Result<Tensor> {
    if fused_swiglu_on(g.device()) {
        return Ok(ogd_ops::swiglu::swiglu(g, u)?);
    }
    Ok(g.f_silu()? * u)
}

#[cfg(test)]
mod tests {

    use super::*;
    use tch::Device;

    /// libtorch's fused rms_norm and the composite agree in f32 (values and gradients), and in bf16
    /// to one rounding.
    #[test]
    fn the_fused_rms_norm_equals_the_composite() {
        let key = ogd_ops::rng::Key::new(5);
        let norm = RmsNorm { weight: ogd_ops::rng::normal(key.fold(0), &[24], Kind::Float, Device::Cpu).unwrap().set_requires_grad(true), eps: 1e-6 };
        let x = ogd_ops::rng::normal(key.fold(1), &[3, 7, 24], Kind::Float, Device::Cpu).unwrap().set_requires_grad(true);
        let g = ogd_ops::rng::normal(key.fold(2), &[3, 7, 24], Kind::Float, Device::Cpu).unwrap();
        let run = |fused: bool| -> [Tensor; 3] {
            let y = if fused { norm.forward_fused(&x) } else { norm.forward_composite(&x) }.unwrap();
            (&y * &g).sum(Kind::Float).backward();
            let out = [y.detach(), x.grad().copy(), norm.weight.grad().copy()];
            x.shallow_clone().zero_grad();
            norm.weight.shallow_clone().zero_grad();
            out
        };
        let (f, c) = (run(true), run(false));
        for (what, a, b) in [("output", &f[0], &c[0]), ("dx", &f[1], &c[1]), ("dweight", &f[2], &c[2])] {
            let gap = f64::try_from((a - b).abs().max()).unwrap() / f64::try_from(b.abs().max()).unwrap();
            assert!(gap < 1e-5, "{what}: {gap:.1e}");
        }
        let xb = x.detach().to_kind(Kind::BFloat16);
        let nb = RmsNorm { weight: norm.weight.detach().to_kind(Kind::BFloat16), eps: 1e-6 };
        let (a, b) = (nb.forward_fused(&xb).unwrap().to_kind(Kind::Float), nb.forward_composite(&xb).unwrap().to_kind(Kind::Float));
        let gap = f64::try_from((&a - &b).abs().max()).unwrap() / f64::try_from(b.abs().max()).unwrap();
        assert!(gap < 2e-2, "bf16: {gap:.1e}");
    }
}
