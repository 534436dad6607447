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
//!
//! On GPUs the gathers run on a communicator of their own stream (`DataParallel::gather_group`) into
//! two device buffers (`pipeline`): `fetch(i)` waits (on the GPU) for layer i's gather and queues the
//! next layer's, which then runs while layer i computes. Every rank queues the same gathers in the same
//! order, since they all run the same sweep.

use std::rc::Rc;

use ogd_checkpoints::safetensors::Checkpoint;
use ogd_models::layer_loop::{LayerStack, LayerStore};
use ogd_models::ModelError;
use tch::{Device, Kind, Tensor};

use crate::data_parallel::DataParallel;
use crate::flat::{empty, place, point_into, slots, Placed, Slot};
use crate::pipeline::{next_layer, Pipeline};
use crate::Result;

struct Layer {
    /// The model's weight tensors (handles share them), their shapes and offsets in the flat buffer.
    weights: Vec<Slot>,
    /// This rank's slice of the padded flat buffer.
    shard: Tensor,
    gathered: bool,
}

/// Queue the all-gather of `shard` (every rank's) into the front of `dst` on the gather communicator.
fn gather_into(g: &crate::nccl::NcclGroup, shard: &Tensor, dst: &Tensor) -> Result<()> {
    let send = shard.f_view_dtype(Kind::Uint8)?.f_reshape([-1])?;
    let bytes = send.numel() as i64 * g.world_size() as i64;
    let mut recv = dst.f_view_dtype(Kind::Uint8)?.f_narrow(0, 0, bytes)?;
    g.all_gather_bytes(&send, &mut recv)
}

/// Layer weights partitioned over the ranks of `dp`, gathered per layer (one thread: the rank group
/// is not `Send`).
pub struct ShardedLayers {
    dp: Rc<DataParallel>,
    device: Device,
    kind: Kind,
    layers: Vec<Layer>,
    /// On GPUs with a gather communicator: the two buffers the gathered layers go to (layer i in i % 2).
    pipe: Option<Pipeline>,
}

fn store_err(layer: usize) -> impl Fn(crate::ParallelError) -> ModelError {
    move |e| ModelError::Store { layer, message: format!("ZeRO-3: {e}") }
}

impl ShardedLayers {
    /// Keeps this rank's 1/N of each layer of `stack` on `device` and frees the rest (every rank
    /// loaded the same weights; each keeps its slice).
    pub fn new<S: LayerStack>(stack: &S, dp: Rc<DataParallel>, device: Device) -> Result<ShardedLayers> {
        let (rank, ranks) = (dp.rank as i64, dp.world_size as i64);
        Self::partition(stack, dp, device, |_, placed, per_rank, k| {
            let mut pieces = Vec::new();
            let mut at = 0;
            for (_, handle, _, offset) in placed {
                if *offset > at {
                    pieces.push(Tensor::f_zeros([offset - at], (k, device))?);
                }
                pieces.push(handle.f_detach()?.f_reshape([-1])?.f_to_device(device)?);
                at = offset + handle.numel() as i64;
            }
            if per_rank * ranks > at {
                pieces.push(Tensor::f_zeros([per_rank * ranks - at], (k, device))?);
            }
            Ok(Tensor::f_cat(&pieces, 0)?.f_narrow(0, rank * per_rank, per_rank)?.f_contiguous()?.f_detach_copy()?)
        })
    }

    /// The same partition read straight from the checkpoint: this rank's slice of each layer's flat
    /// buffer comes from the stored bytes of the weights it overlaps (`Checkpoint::load_flat`), so
    /// the whole layer is never in this rank's memory. `stack`'s layer weights need only their
    /// shapes (skeletons: `InternVl::load_without_layers`); `key(i, name)` is the stored name of
    /// layer i's weight `name`.
    pub fn from_checkpoint<S: LayerStack>(stack: &S, ckpt: &Checkpoint, key: impl Fn(usize, &str) -> String, dp: Rc<DataParallel>, device: Device) -> Result<ShardedLayers> {
        let rank = dp.rank as i64;
        Self::partition(stack, dp, device, |i, placed, per_rank, k| {
            let (lo, hi) = (rank * per_rank, (rank + 1) * per_rank);
            let mut pieces = Vec::new();
            let mut at = lo;
            for (name, _, size, offset) in placed {
                let (a, b) = (*offset.max(&lo), (offset + size.iter().product::<i64>()).min(hi));
                if a < b {
                    if a > at {
                        pieces.push(Tensor::f_zeros([a - at], (k, device))?);
                    }
                    pieces.push(ckpt.load_flat(&key(i, name), a - offset, b - a, k, device).map_err(|e| crate::ParallelError::Partition(format!("layer {i} `{name}`: {e}")))?);
                    at = b;
                }
            }
            if hi > at {
                pieces.push(Tensor::f_zeros([hi - at], (k, device))?);
            }
            Ok(Tensor::f_cat(&pieces, 0)?)
        })
    }

    /// The one layer loop of both constructors: `shard(i, placed, per_rank, kind)` gives this rank's
    /// slice of layer i; the model's weight tensors are then emptied, to be pointed into the gathered
    /// buffer by `fetch`.
    fn partition<S: LayerStack>(stack: &S, dp: Rc<DataParallel>, device: Device, mut shard: impl FnMut(usize, &[Placed], i64, Kind) -> Result<Tensor>) -> Result<ShardedLayers> {
        let mut kind = None;
        let mut layers = Vec::with_capacity(stack.num_layers());
        for i in 0..stack.num_layers() {
            let (placed, per_rank) = place(stack, i, dp.world_size as i64, &mut kind)?;
            let k = kind.unwrap_or(Kind::Float);
            let shard = shard(i, &placed, per_rank, k)?;
            layers.push(Layer { weights: slots(placed, k, device)?, shard, gathered: false });
        }
        let kind = kind.unwrap_or(Kind::Float);
        let pipe = match (device, dp.gather_group()) {
            (Device::Cuda(d), Some(g)) => {
                let most = layers.iter().map(|l| l.shard.numel() as i64).max().unwrap_or(0) * dp.world_size as i64;
                Some(Pipeline::new(d, g.stream().clone(), most, kind)?)
            }
            _ => None,
        };
        Ok(ShardedLayers { dp, device, kind, layers, pipe })
    }

    /// Bytes of layer weights this rank holds between uses (its shards).
    pub fn shard_bytes(&self) -> u64 {
        self.layers.iter().map(|l| (l.shard.numel() * l.shard.kind().elt_size_in_bytes()) as u64).sum()
    }
}

impl LayerStore for ShardedLayers {
    fn fetch(&mut self, i: usize) -> ogd_models::Result<()> {
        let dp = self.dp.clone();
        let n = self.layers.len();
        if i >= n {
            return Err(ModelError::Store { layer: i, message: "no such layer".into() });
        }
        if !self.layers[i].gathered {
            let full = match (self.pipe.as_mut(), dp.gather_group()) {
                (Some(p), Some(g)) => {
                    let layers = &self.layers;
                    p.fill(i, i % 2, |dst, _| gather_into(g, &layers[i].shard, dst)).map_err(store_err(i))?;
                    let full = p.take(i % 2).map_err(store_err(i))?;
                    if let Some(j) = next_layer(p.last, i, n) {
                        p.fill(j, j % 2, |dst, _| gather_into(g, &layers[j].shard, dst)).map_err(store_err(i))?;
                    }
                    p.last = Some(i);
                    full
                }
                _ => dp.all_gather(&self.layers[i].shard).map_err(store_err(i))?,
            };
            let layer = &mut self.layers[i];
            let full = full.f_reshape([-1]).map_err(|e| store_err(i)(e.into()))?;
            point_into(&mut layer.weights, &full).map_err(|e| store_err(i)(e.into()))?;
            layer.gathered = true;
        }
        Ok(())
    }

    fn release(&mut self, i: usize) -> ogd_models::Result<()> {
        let layer = self.layers.get_mut(i).ok_or(ModelError::Store { layer: i, message: "no such layer".into() })?;
        empty(&mut layer.weights, self.kind, self.device).map_err(|e| store_err(i)(e.into()))?;
        layer.gathered = false;
        if let Some(p) = self.pipe.as_mut() {
            p.done(i % 2).map_err(store_err(i))?;
        }
        Ok(())
    }

    fn collective(&self) -> bool {
        self.dp.world_size > 1
    }

    fn time_stalls(&mut self) {
        if let Some(p) = self.pipe.as_mut() {
            p.time_stalls();
        }
    }

    fn stalled_seconds(&mut self) -> ogd_models::Result<f64> {
        self.pipe.as_mut().map_or(Ok(0.0), |p| p.stalled_seconds().map_err(store_err(0)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::offload::tests::{step, tiny};
    use ogd_models::layer_loop::{LayerStack, Resident};

    /// Partitioned weights (one rank here: the transport is the identity; tests/tests/e2e/distill.rs runs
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
        assert!(store.shard_bytes() >= total && store.shard_bytes() < total + weights * crate::flat::ALIGN as u64 * 4, "{} of {total}", store.shard_bytes());
        assert_eq!(m.layers[1].mlp.down_proj.weight.numel(), 0, "weights are gathered only for their layer's turn");
        let (logits2, grads2) = step(&mut m, &mut store);
        assert_eq!(m.layers[0].self_attn.q_proj.weight.numel(), 0);
        assert!(logits.equal(&logits2));
        assert_eq!(grads.len(), grads2.len());
        for (a, b) in grads.iter().zip(&grads2) {
            assert!(a.equal(b));
        }
    }

    /// Two ranks (threads over the TCP group): each reads only its slice of every layer from the
    /// checkpoint, into a model whose layers were never loaded, and holds what slicing the loaded
    /// model gives, bit for bit; the gathered loop then gives the resident model's logits and
    /// LoRA gradients.
    #[test]
    fn each_rank_reads_its_slice_from_the_checkpoint() {
        use crate::offload::tests::tiny_from;
        use crate::{Launcher, World};
        let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
        let ranks: Vec<_> = (0..2)
            .map(|rank| {
                std::thread::spawn(move || {
                    let world = World { rank, world_size: 2, local_rank: rank, local_world_size: 2, node_rank: 0, launcher: Launcher::Torchrun };
                    let dp = Rc::new(DataParallel::over_tcp(&world, "127.0.0.1", port, Device::Cpu, std::time::Duration::from_secs(30)).unwrap());
                    let (mut full, _) = tiny_from(false);
                    let total = ogd_models::layer_loop::weight_bytes(&full);
                    let (logits, grads) = step(&mut full, &mut Resident);
                    let by_slicing = ShardedLayers::new(&tiny_from(false).0, dp.clone(), Device::Cpu).unwrap();
                    let (mut bare, ckpt) = tiny_from(true);
                    // Skeletons: one stored zero broadcast to the weight's shape.
                    let w = &bare.layers[1].mlp.down_proj.weight;
                    assert!(w.stride().iter().all(|&s| s == 0) && w.numel() > 1, "{:?}", w.stride());
                    let mut store = ShardedLayers::from_checkpoint(&bare, &ckpt, |i, n| format!("model.layers.{i}.{n}"), dp, Device::Cpu).unwrap();
                    for (a, b) in store.layers.iter().zip(&by_slicing.layers) {
                        assert!(a.shard.equal(&b.shard), "rank {rank}: the slice read differs from the slice cut");
                    }
                    assert!(store.shard_bytes() * 2 >= total && store.shard_bytes() < total * 11 / 20, "rank {rank}: {} of {total} bytes", store.shard_bytes());
                    let (logits2, grads2) = step(&mut bare, &mut store);
                    assert!(logits.equal(&logits2), "rank {rank}: logits");
                    assert!(grads.len() == grads2.len() && grads.iter().zip(&grads2).all(|(a, b)| a.allclose(b, 1e-6, 1e-7, false)), "rank {rank}: LoRA gradients");
                })
            })
            .collect();
        for h in ranks {
            h.join().unwrap();
        }
    }
}
