//! The layer loop with activation checkpointing: forward keeps only each layer's input (under no_grad);
//! backward recomputes one layer at a time with grad and pushes the incoming gradient through it with
//! `(y * g).sum().backward()` (tch seeds backward with ones, so a non-scalar output is weighted by `g`).
//! Parameter gradients (LoRA's) accumulate as in a plain backward; peak activation memory is one layer's.
//!
//! Where the weights of a layer live between its uses is a [`LayerStore`]'s business: [`Resident`]
//! (all on the device), or the parallel crate's stores (pinned host memory for CPU offload, ZeRO-3
//! shards gathered on use). The loop calls `fetch(i)` before layer i runs, in forward and in the
//! backward recompute, and `release(i)` after; stores swap the data of the layer's weight tensors in
//! place, so the model code never knows. Checkpointing, offload and ZeRO-3 are one loop.

use tch::Tensor;

use crate::Result;

/// A model body run as a sequence of layers.
pub trait LayerStack {
    /// What every layer shares (RoPE tables, masks), made once per forward.
    type Ctx;
    fn context(&self, x: &Tensor) -> Result<Self::Ctx>;
    fn num_layers(&self) -> usize;
    fn layer(&self, i: usize, x: &Tensor, ctx: &Self::Ctx) -> Result<Tensor>;
    /// The frozen weights of layer i, as handles sharing the model's tensors (shallow clones): what
    /// a store moves. LoRA adapters are not among them (they stay resident and trainable).
    fn layer_weights(&self, i: usize) -> Vec<(String, Tensor)>;
}

/// Where layer weights live between uses.
pub trait LayerStore {
    /// Make layer i's weights usable on the compute device. A store may start fetching i+1 here.
    fn fetch(&mut self, i: usize) -> Result<()>;
    /// Layer i is done for now; its weights may leave the device.
    fn release(&mut self, i: usize) -> Result<()>;
    /// Whether `fetch` is a collective over ranks (ZeRO-3's gather): then every rank must run the
    /// same number of layer passes.
    fn collective(&self) -> bool {
        false
    }
    /// Keep up to `bytes` of layer weights on the device for good (the room a memory budget leaves);
    /// returns how many layers stay. Stores that move no weights keep none.
    fn keep_resident(&mut self, _bytes: u64) -> Result<usize> {
        Ok(0)
    }
    /// Bytes of layer weights that cross onto the device per pass over the layers (an offload's
    /// copies); none for stores that keep them there.
    fn streamed_bytes_per_pass(&self) -> u64 {
        0
    }
    /// Start timing how long the compute waits on this store's fetches: a copy or a gather still
    /// running when its layer's turn comes (what the overlap did not hide).
    fn time_stalls(&mut self) {}
    /// Seconds the compute waited on fetches since the last call (0 for a store that moves nothing,
    /// or whose fetches block the host instead: CPU tensors, MPI).
    fn stalled_seconds(&mut self) -> Result<f64> {
        Ok(0.0)
    }
}

/// Every weight stays where it was loaded (a single GPU that holds the model, or CPU).
pub struct Resident;

impl LayerStore for Resident {
    fn fetch(&mut self, _: usize) -> Result<()> {
        Ok(())
    }
    fn release(&mut self, _: usize) -> Result<()> {
        Ok(())
    }
}

/// What forward kept for backward.
pub struct Saved<C> {
    /// The input of each layer, detached.
    pub inputs: Vec<Tensor>,
    pub ctx: C,
}

/// Bytes of the frozen layer weights of `stack`, as its layers hold them now.
pub fn weight_bytes<S: LayerStack>(stack: &S) -> u64 {
    (0..stack.num_layers()).flat_map(|i| stack.layer_weights(i)).map(|(_, t)| (t.numel() * t.kind().elt_size_in_bytes()) as u64).sum()
}

/// The one layer loop: layer i's weights fetched from `store`, `f(i, h)` run under layer i's dropout
/// key, the weights released. Layer i runs under its own dropout key
/// (the caller's scope folded with i), so the backward recompute replays the forward's LoRA dropout
/// masks. Every pass over a decoder goes through here: the checkpointed
/// [`forward`] and [`backward`], a plain pass with a graph ([`run`]), and cached generation.
pub fn sweep(store: &mut (impl LayerStore + ?Sized), layers: std::ops::Range<usize>, reverse: bool, x: Tensor, mut f: impl FnMut(usize, &Tensor) -> Result<Tensor>) -> Result<Tensor> {
    let order: Box<dyn Iterator<Item = usize>> = if reverse { Box::new(layers.rev()) } else { Box::new(layers) };
    let keys = crate::lora::current_dropout_keys();
    let mut h = x;
    for i in order {
        ogd_ops::phases::phase("layer_fetch", || store.fetch(i))?;
        h = match &keys {
            Some(ks) => crate::lora::dropout_scope_rows(ks.iter().map(|k| k.fold(i as u64)).collect(), || f(i, &h))?,
            None => f(i, &h)?,
        };
        store.release(i)?;
    }
    Ok(h)
}

/// All layers with one autograd graph (no checkpointing): inference, and the reference the
/// checkpointed loop is tested against.
pub fn run<S: LayerStack>(stack: &S, store: &mut (impl LayerStore + ?Sized), x: &Tensor) -> Result<Tensor> {
    let ctx = stack.context(x)?;
    sweep(store, 0..stack.num_layers(), false, x.shallow_clone(), |i, h| stack.layer(i, h, &ctx))
}

/// Run all layers without building a graph. Returns the output as a leaf that requires grad (attach
/// the head and the loss to it) and what backward needs.
pub fn forward<S: LayerStack>(stack: &S, store: &mut (impl LayerStore + ?Sized), x: &Tensor) -> Result<(Tensor, Saved<S::Ctx>)> {
    let (out, saved, _) = forward_recomputing(stack, store, x, stack.num_layers())?;
    Ok((out, saved))
}

/// Selective recompute (Megatron's `recompute_num_layers`): layers `[0, recomputed)` run as in
/// [`forward`] (only their inputs kept, recomputed in [`backward`]), the rest with their graph (every
/// activation kept, no recompute). Returns the output, what backward needs, and the boundary: the
/// leaf (requiring grad) the kept layers start from, whose gradient after the loss's backward is the
/// one [`backward`] takes. With every layer recomputed the output is the boundary. Only for stores
/// that keep the weights in place (a kept layer's graph holds its weights past `release`).
pub fn forward_recomputing<S: LayerStack>(stack: &S, store: &mut (impl LayerStore + ?Sized), x: &Tensor, recomputed: usize) -> Result<(Tensor, Saved<S::Ctx>, Tensor)> {
    let n = stack.num_layers();
    let recomputed = recomputed.min(n);
    let ctx = stack.context(x)?;
    let mut inputs = Vec::with_capacity(recomputed);
    let h = sweep(store, 0..recomputed, false, x.f_detach()?, |i, h| {
        inputs.push(h.shallow_clone());
        tch::no_grad(|| stack.layer(i, h, &ctx))
    })?;
    let boundary = h.f_detach()?.set_requires_grad(true);
    let out = if recomputed == n { boundary.shallow_clone() } else { sweep(store, recomputed..n, false, boundary.shallow_clone(), |i, h| stack.layer(i, h, &ctx))? };
    Ok((out, Saved { inputs, ctx }, boundary))
}

/// Backward through the recomputed layers (all of them after [`forward`]) from `grad_out`, the
/// gradient at their output, last layer first. Returns the gradient at the input of layer 0.
pub fn backward<S: LayerStack>(stack: &S, store: &mut (impl LayerStore + ?Sized), saved: &Saved<S::Ctx>, grad_out: &Tensor) -> Result<Tensor> {
    // Here the value carried from layer to layer is the gradient; the layer's graph is gone after its
    // backward, so `sweep` releasing its weights right after is safe.
    sweep(store, 0..saved.inputs.len(), true, grad_out.f_detach()?, |i, g| {
        use ogd_ops::phases::phase;
        let x = saved.inputs[i].f_detach()?.set_requires_grad(true);
        let y = phase("recompute", || stack.layer(i, &x, &saved.ctx))?;
        phase("grad", || -> Result<()> {
            (y * g).f_sum(g.kind())?.backward();
            Ok(())
        })?;
        Ok(x.grad().f_detach()?)
    })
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

    /// LoRA gradients through the checkpointed loop equal those of a plain backward, with LoRA dropout
    /// off and on (the recompute replays the forward's masks).
    #[test]
    fn checkpointed_gradients_equal_plain_backward() {
        checkpointed_vs_plain(0.0);
        checkpointed_vs_plain(0.3);
    }

    fn checkpointed_vs_plain(dropout: f64) {
        let dir = fixture("qwen2-tiny");
        let cfg = Qwen2Config::from_file(&dir.join("config.json")).unwrap();
        let ckpt = Arc::new(Checkpoint::open(&dir.join("model.safetensors")).unwrap());
        let mut m = Qwen2::new(&Weights::new(Source::Checkpoint(ckpt), Kind::Float, Device::Cpu), &cfg).unwrap();
        let lcfg = LoraConfig { r: 4, lora_alpha: 8.0, lora_dropout: dropout, use_rslora: false, target_modules: Targets::Names(vec!["q_proj".into(), "down_proj".into()]) };
        apply(&mut m, &lcfg, 1).unwrap();
        let key = ogd_ops::rng::Key::new(5);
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
        let (_, logits) = crate::lora::dropout_scope(key, || m.forward(&ids)).unwrap();
        (logits * &weights).sum(Kind::Float).backward();
        let plain = grads(&mut m);
        zero(&mut m);
        // Checkpointed: layers without a graph, head with one, then layer by layer backward.
        let embeds = m.embed(&ids).unwrap();
        let (out, saved) = crate::lora::dropout_scope(key, || forward(&m, &mut Resident, &embeds)).unwrap();
        assert_eq!(saved.inputs.len(), 3);
        let (_, logits) = m.head(&out).unwrap();
        (logits * &weights).sum(Kind::Float).backward();
        let g0 = crate::lora::dropout_scope(key, || backward(&m, &mut Resident, &saved, &out.grad())).unwrap();
        assert_eq!(g0.size(), embeds.size());
        let ckpt = grads(&mut m);
        assert_eq!(plain.len(), ckpt.len());
        for (p, c) in plain.iter().zip(&ckpt) {
            assert!(f64::try_from(p.abs().max()).unwrap() > 0.0);
            let e = rel_err(c, p);
            assert!(e < 1e-5, "dropout {dropout}: checkpointed gradient differs: {e:.2e}");
        }
        // Selective: the first k layers recomputed, the rest keeping their graph; k = 0 is no
        // recompute at all (the boundary is the embeddings).
        for k in [0, 1, 2] {
            zero(&mut m);
            let (out, saved, boundary) = crate::lora::dropout_scope(key, || forward_recomputing(&m, &mut Resident, &embeds, k)).unwrap();
            assert_eq!(saved.inputs.len(), k);
            let (_, logits) = m.head(&out).unwrap();
            (logits * &weights).sum(Kind::Float).backward();
            let g0 = crate::lora::dropout_scope(key, || backward(&m, &mut Resident, &saved, &boundary.grad())).unwrap();
            assert_eq!(g0.size(), embeds.size());
            for (p, c) in plain.iter().zip(&grads(&mut m)) {
                let e = rel_err(c, p);
                assert!(e < 1e-5, "dropout {dropout}, {k} of 3 layers recomputed: gradient differs: {e:.2e}");
            }
        }
        if dropout > 0.0 {
            // The masks are really drawn: another key gives other gradients, and no key is an error.
            zero(&mut m);
            let (_, logits) = crate::lora::dropout_scope(key.fold(1), || m.forward(&ids)).unwrap();
            (logits * &weights).sum(Kind::Float).backward();
            let other = grads(&mut m);
            assert!(rel_err(&other[0], &plain[0]) > 1e-3, "another dropout key changes the gradient");
            let e = m.forward(&ids).err().expect("dropout without a scope is refused").to_string();
            assert!(e.contains("dropout scope"), "{e}");
        }
    }
}
