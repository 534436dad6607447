//! The layer loop with activation checkpointing: forward keeps only each layer's input (under no_grad);
//! backward recomputes one layer at a time with grad and pushes the incoming gradient through it with
//! `(y * g).sum().backward()` (tch seeds backward with ones, so a non-scalar output is weighted by `g`).
//! Parameter gradients (LoRA's) accumulate as in a plain backward; peak activation memory is one layer's.
//! The parallel crate drives the same loop, fetching and releasing each layer's weights around it.

use tch::Tensor;

use crate::Result;

/// A model body run as a sequence of layers.
pub trait LayerStack {
    /// What every layer shares (RoPE tables, masks), made once per forward.
    type Ctx;
    fn context(&self, x: &Tensor) -> Result<Self::Ctx>;
    fn num_layers(&self) -> usize;
    fn layer(&self, i: usize, x: &Tensor, ctx: &Self::Ctx) -> Result<Tensor>;
}

/// What forward kept for backward.
pub struct Saved<C> {
    /// The input of each layer, detached.
    pub inputs: Vec<Tensor>,
    pub ctx: C,
}

/// Run all layers without building a graph. Returns the output as a leaf that requires grad (attach
/// the head and the loss to it) and what backward needs.
pub fn forward<S: LayerStack>(stack: &S, x: &Tensor) -> Result<(Tensor, Saved<S::Ctx>)> {
    let ctx = stack.context(x)?;
    let mut inputs = Vec::with_capacity(stack.num_layers());
    let mut h = x.f_detach()?;
    for i in 0..stack.num_layers() {
        inputs.push(h.shallow_clone());
        h = tch::no_grad(|| stack.layer(i, &h, &ctx))?;
    }
    Ok((h.f_detach()?.set_requires_grad(true), Saved { inputs, ctx }))
}

/// Backward through all layers from `grad_out` (the gradient at the output), last layer first. Returns
/// the gradient at the input of layer 0.
pub fn backward<S: LayerStack>(stack: &S, saved: &Saved<S::Ctx>, grad_out: &Tensor) -> Result<Tensor> {
    let mut g = grad_out.f_detach()?;
    for i in (0..stack.num_layers()).rev() {
        let x = saved.inputs[i].f_detach()?.set_requires_grad(true);
        let y = stack.layer(i, &x, &saved.ctx)?;
        (y * &g).f_sum(g.kind())?.backward();
        g = x.grad().f_detach()?;
    }
    Ok(g)
}

impl LayerStack for crate::qwen2::Qwen2 {
    type Ctx = crate::qwen2::Rope;

    fn context(&self, x: &Tensor) -> Result<Self::Ctx> {
        crate::qwen2::Rope::new(&self.cfg, x.size()[1], x.kind(), x.device())
    }

    fn num_layers(&self) -> usize {
        self.layers.len()
    }

    fn layer(&self, i: usize, x: &Tensor, rope: &Self::Ctx) -> Result<Tensor> {
        self.layers[i].forward(x, rope)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::lora::{apply, LoraConfig, LoraTargets, Targets};
    use crate::qwen2::{Qwen2, Qwen2Config};
    use crate::test_util::{fixture, rel_err};
    use ogd_checkpoints::safetensors::Checkpoint;
    use ogd_checkpoints::weights::{Source, Weights};
    use std::sync::Arc;
    use tch::{Device, Kind};

    /// LoRA gradients through the checkpointed loop equal those of a plain backward.
    #[test]
    fn checkpointed_gradients_equal_plain_backward() {
        let dir = fixture("qwen2-tiny");
        let cfg = Qwen2Config::from_file(&dir.join("config.json")).unwrap();
        let ckpt = Arc::new(Checkpoint::open(&dir.join("model.safetensors")).unwrap());
        let mut m = Qwen2::new(&Weights::new(Source::Checkpoint(ckpt), Kind::Float, Device::Cpu), &cfg).unwrap();
        let lcfg = LoraConfig { r: 4, lora_alpha: 8.0, lora_dropout: 0.0, use_rslora: false, target_modules: Targets::Names(vec!["q_proj".into(), "down_proj".into()]) };
        apply(&mut m, &lcfg, 1).unwrap();
        // Non-zero B so that A's gradient is non-zero too.
        for (_, l) in m.linears_mut() {
            if let Some(a) = l.lora.as_mut() {
                a.b = (Tensor::randn(a.b.size(), (Kind::Float, Device::Cpu)) * 0.05).set_requires_grad(true);
            }
        }
        let ids = Tensor::from_slice(&[3i64, 17, 99, 5, 250, 8, 42, 7]).view([2, 4]);
        let weights = Tensor::randn([2, 4, cfg.vocab_size], (Kind::Float, Device::Cpu));
        let grads = |m: &mut Qwen2| -> Vec<Tensor> {
            m.linears_mut().into_iter().filter_map(|(_, l)| l.lora.as_ref().map(|a| vec![a.a.grad().copy(), a.b.grad().copy()])).flatten().collect()
        };
        let zero = |m: &mut Qwen2| {
            for (_, l) in m.linears_mut() {
                if let Some(a) = l.lora.as_mut() {
                    a.a.zero_grad();
                    a.b.zero_grad();
                }
            }
        };
        // Plain.
        let (_, logits) = m.forward(&ids).unwrap();
        (logits * &weights).sum(Kind::Float).backward();
        let plain = grads(&mut m);
        zero(&mut m);
        // Checkpointed: layers without a graph, head with one, then layer by layer backward.
        let embeds = m.embed(&ids).unwrap();
        let (out, saved) = forward(&m, &embeds).unwrap();
        assert_eq!(saved.inputs.len(), 3);
        let (_, logits) = m.head(&out).unwrap();
        (logits * &weights).sum(Kind::Float).backward();
        let g0 = backward(&m, &saved, &out.grad()).unwrap();
        assert_eq!(g0.size(), embeds.size());
        let ckpt = grads(&mut m);
        assert_eq!(plain.len(), ckpt.len());
        for (p, c) in plain.iter().zip(&ckpt) {
            assert!(f64::try_from(p.abs().max()).unwrap() > 0.0);
            let e = rel_err(c, p);
            assert!(e < 1e-5, "checkpointed gradient differs: {e:.2e}");
        }
    }
}
