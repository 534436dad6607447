//! ZeRO stage 3 for the frozen base (DeepSpeed's parameter partitioning): every rank keeps 1/N of each
//! layer's weights, one flat buffer per layer padded to a multiple of N ranks; the layer loop's
//! `fetch(i)` all-gathers layer i and points the model's weight tensors into the gathered buffer,
//! `release(i)` drops it. A rank holds its shards plus one gathered layer at a time (two during a
//! backward recompute), instead of every layer.
//!
//! The LoRA adapters and the projection stay whole on every rank (their gradients are summed over
//! ranks as in stage 0): they are a fraction of a percent of the model. Embeddings, the final norm
//! and the head stay whole too: they run outside the layer loop.
//!
//! Every rank must call `fetch` for the same layers in the same order (each is a collective): the
//! training loop gives every rank the same number of passes per step (docs/architecture.md).

use std::rc::Rc;

use ogd_models::layer_loop::{LayerStack, LayerStore};
use ogd_models::ModelError;
use tch::{Device, Kind, Tensor};

use crate::data_parallel::DataParallel;
use crate::Result;

/// Each weight starts at a multiple of this many elements of the flat buffer, so the views handed to
/// the model keep the alignment cuBLAS's fast kernels want (128 bytes in bf16).
const ALIGN: i64 = 64;

struct Layer {
    /// The model's weight tensors (handles share them), their shapes and offsets in the flat buffer.
    weights: Vec<(Tensor, Vec<i64>, i64)>,
    /// This rank's slice of the padded flat buffer.
    shard: Tensor,
    gathered: bool,
}

/// Layer weights partitioned over the ranks of `dp`, gathered per layer (one thread: the rank group
/// is not `Send`).
pub struct ShardedLayers {
    dp: Rc<DataParallel>,
    device: Device,
    kind: Kind,
    layers: Vec<Layer>,
}

fn store_err(layer: usize) -> impl Fn(crate::ParallelError) -> ModelError {
    move |e| ModelError::Store { layer, message: format!("ZeRO-3: {e}") }
}

impl ShardedLayers {
    /// Keeps this rank's 1/N of each layer of `stack` on `device` and frees the rest (every rank
    /// loaded the same weights; each keeps its slice).
    pub fn new<S: LayerStack>(stack: &S, dp: Rc<DataParallel>, device: Device) -> Result<ShardedLayers> {
        let n = dp.world_size as i64;
        let mut kind = None;
        let mut layers = Vec::with_capacity(stack.num_layers());
        for i in 0..stack.num_layers() {
            let mut weights = Vec::new();
            let mut pieces = Vec::new();
            let mut offset = 0;
            for (name, mut handle) in stack.layer_weights(i) {
                let k = *kind.get_or_insert(handle.kind());
                if handle.kind() != k {
                    return Err(crate::ParallelError::Partition(format!("one dtype per model: layer {i} `{name}` is {:?}, the others {k:?}", handle.kind())));
                }
                let numel = handle.numel() as i64;
                pieces.push(handle.f_detach()?.f_reshape([-1])?.f_to_device(device)?);
                weights.push((handle.shallow_clone(), handle.size(), offset));
                let gap = (numel + ALIGN - 1) / ALIGN * ALIGN - numel;
                if gap > 0 {
                    pieces.push(Tensor::f_zeros([gap], (k, device))?);
                }
                offset += numel + gap;
                handle.f_set_data(&Tensor::f_empty([0], (k, device))?)?;
            }
            let per_rank = (offset + n - 1) / n;
            let padded = per_rank * n;
            if padded > offset {
                pieces.push(Tensor::f_zeros([padded - offset], (kind.unwrap_or(Kind::Float), device))?);
            }
            let flat = Tensor::f_cat(&pieces, 0)?;
            let shard = flat.f_narrow(0, dp.rank as i64 * per_rank, per_rank)?.f_contiguous()?.f_detach_copy()?;
            layers.push(Layer { weights, shard, gathered: false });
        }
        Ok(ShardedLayers { dp, device, kind: kind.unwrap_or(Kind::Float), layers })
    }

    /// Bytes of layer weights this rank holds between uses (its shards).
    pub fn shard_bytes(&self) -> u64 {
        self.layers.iter().map(|l| (l.shard.numel() * l.shard.kind().elt_size_in_bytes()) as u64).sum()
    }
}

impl LayerStore for ShardedLayers {
    fn fetch(&mut self, i: usize) -> ogd_models::Result<()> {
        let dp = self.dp.clone();
        let layer = self.layers.get_mut(i).ok_or(ModelError::Store { layer: i, message: "no such layer".into() })?;
        if !layer.gathered {
            let full = dp.all_gather(&layer.shard).map_err(store_err(i))?;
            let full = full.f_reshape([-1]).map_err(|e| store_err(i)(e.into()))?;
            for (w, size, off) in layer.weights.iter_mut() {
                let numel: i64 = size.iter().product();
                let view = full.f_narrow(0, *off, numel).and_then(|v| v.f_view(size.as_slice())).map_err(|e| store_err(i)(e.into()))?;
                w.f_set_data(&view).map_err(|e| store_err(i)(e.into()))?;
            }
            layer.gathered = true;
        }
        Ok(())
    }

    fn release(&mut self, i: usize) -> ogd_models::Result<()> {
        let layer = self.layers.get_mut(i).ok_or(ModelError::Store { layer: i, message: "no such layer".into() })?;
        for (w, _, _) in layer.weights.iter_mut() {
            let empty = Tensor::f_empty([0], (self.kind, self.device)).map_err(|e| store_err(i)(e.into()))?;
            w.f_set_data(&empty).map_err(|e| store_err(i)(e.into()))?;
        }
        layer.gathered = false;
        Ok(())
    }

    fn collective(&self) -> bool {
        self.dp.world_size > 1
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::offload::tests::{step, tiny};
    use ogd_models::layer_loop::{LayerStack, Resident};

    /// Partitioned weights (one rank here: the transport is the identity; tests/tests/distill.rs runs
    /// 2 MPI ranks) leave the model's tensors empty between uses, and the loop gives the logits and
    /// LoRA gradients of the resident model.
    #[test]
    fn sharded_loop_equals_resident() {
        let mut m = tiny();
        let (logits, grads) = step(&mut m, &mut Resident);
        let total = ogd_models::layer_loop::weight_bytes(&m);
        let dp = Rc::new(DataParallel::new(&crate::World::single(), Device::Cpu, std::time::Duration::from_secs(1)).unwrap());
        let mut store = ShardedLayers::new(&m, dp, Device::Cpu).unwrap();
        // The whole of every layer (one rank), plus at most the alignment padding of each weight.
        let weights = (0..m.num_layers()).map(|i| m.layer_weights(i).len()).sum::<usize>() as u64;
        assert!(store.shard_bytes() >= total && store.shard_bytes() < total + weights * ALIGN as u64 * 4, "{} of {total}", store.shard_bytes());
        assert_eq!(m.layers[1].mlp.down_proj.weight.numel(), 0, "weights are gathered only for their layer's turn");
        let (logits2, grads2) = step(&mut m, &mut store);
        assert_eq!(m.layers[0].self_attn.q_proj.weight.numel(), 0);
        assert!(logits.equal(&logits2));
        assert_eq!(grads.len(), grads2.len());
        for (a, b) in grads.iter().zip(&grads2) {
            assert!(a.equal(b));
        }
    }
}
