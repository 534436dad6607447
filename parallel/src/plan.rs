//! How a run spreads its model and its optimizer over the ranks and the memories: a [`Plan`] built once
//! from the job's `[parallel.zero_optimization]` and applied here, so no stage or bench re-derives it.
//!
//! The order of wrapping, in one place (as torchtitan's `parallelize`):
//! 1. the frozen layer weights' store ([`Plan::layer_store`]): resident on the device, in pinned host
//!    memory fetched per layer (`offload_param`, which wins over stage 3), or partitioned over the
//!    ranks and gathered per layer (ZeRO-3, [`crate::zero3`]);
//! 2. the update gate around that store ([`crate::optimizer::Gated`]), which the stage holds, so a
//!    layer's fetch waits for an overlapped optimizer step's write of that layer;
//! 3. the optimizer ([`Plan::optimizer`]): one flat f32 buffer on its device (the host under
//!    `offload_optimizer`), reductions in buckets of `reduce_bucket_size`, its state partitioned over
//!    the ranks from stage 1 and its gradients reduce-scattered from stage 2;
//! 4. whether a host-side step overlaps the next forward (`FlatAdamW::pipeline`): the stage's call,
//!    as only it knows which layer first reads each trainable tensor.

use std::rc::Rc;

use ogd_checkpoints::safetensors::Checkpoint;
use ogd_models::layer_loop::{LayerStack, LayerStore, Resident};
use tch::{Device, Tensor};

use crate::data_parallel::DataParallel;
use crate::offload::HostOffload;
use crate::optimizer::{AdamWConfig, FlatAdamW};
pub use crate::stage::ZeroStage;
use crate::zero3::ShardedLayers;
use crate::{ParallelError, Result};

/// Where the frozen layer weights live between their turns.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LayerPlacement {
    /// On the compute device, whole.
    Resident,
    /// In pinned host memory, each layer fetched for its turn (`offload_param`).
    Host,
    /// A 1/N slice on each rank, gathered for the layer's turn (ZeRO-3).
    Partitioned,
}

/// The job's `[parallel.zero_optimization]`, as the engine acts on it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Plan {
    pub stage: ZeroStage,
    /// `offload_param.device = "cpu"`.
    pub offload_param: bool,
    /// `offload_optimizer.device = "cpu"`.
    pub offload_optimizer: bool,
    /// Gradient values per reduction call (`reduce_bucket_size`).
    pub reduce_bucket: u64,
}

/// What [`Plan::layer_store`] built: the store and the bytes of layer weights it keeps on this
/// rank's device between uses ([`Plan::layers`] says where the rest are).
pub struct LayerStoreOf {
    pub store: Box<dyn LayerStore>,
    pub device_bytes: u64,
}

impl Plan {
    pub fn layers(&self) -> LayerPlacement {
        if self.offload_param {
            LayerPlacement::Host
        } else if self.stage.partitions_weights() {
            LayerPlacement::Partitioned
        } else {
            LayerPlacement::Resident
        }
    }

    /// Whether each rank reads only its slice of the layer weights from the checkpoint (ZeRO-3
    /// without the offload): the model is then built with its layers left unread.
    pub fn reads_layer_slices(&self) -> bool {
        self.layers() == LayerPlacement::Partitioned
    }

    /// Where the optimizer state (master weights, moments, the gradient accumulator) lives: host
    /// memory under `offload_optimizer`, else the compute device.
    pub fn optimizer_device(&self, compute: Device) -> Device {
        if self.offload_optimizer {
            Device::Cpu
        } else {
            compute
        }
    }

    /// Step 1: the store for `stack`'s frozen layer weights. ZeRO-3 partitions them over `dp`;
    /// `from` (a checkpoint and the key of layer i's weight) is where each rank reads its slice when
    /// the layers were left unread ([`Plan::reads_layer_slices`]).
    pub fn layer_store<S: LayerStack>(&self, stack: &S, dp: Option<&Rc<DataParallel>>, device: Device, from: Option<(&Checkpoint, &dyn Fn(usize, &str) -> String)>) -> Result<LayerStoreOf> {
        let gib = ogd_ops::memory::gib;
        let (store, device_bytes): (Box<dyn LayerStore>, u64) = match self.layers() {
            LayerPlacement::Host => {
                let o = HostOffload::new(stack, device)?;
                tracing::info!(gib = gib(o.host_bytes()), "layer weights offloaded to host memory");
                (Box::new(o), 0)
            }
            LayerPlacement::Partitioned => {
                let dp = dp.ok_or_else(|| ParallelError::Partition("ZeRO-3 needs the run's rank group".into()))?;
                let s = match from {
                    Some((ckpt, key)) => ShardedLayers::from_checkpoint(stack, ckpt, key, dp.clone(), device)?,
                    None => ShardedLayers::new(stack, dp.clone(), device)?,
                };
                tracing::info!(gib = gib(s.shard_bytes()), of = gib(ogd_models::layer_loop::weight_bytes(stack)), ranks = dp.world_size, "layer weights partitioned over the ranks (ZeRO-3){}", if from.is_some() { ", each rank reading only its slice from the checkpoint" } else { "" });
                let b = s.shard_bytes();
                (Box::new(s), b)
            }
            LayerPlacement::Resident => (Box::new(Resident), ogd_models::layer_loop::weight_bytes(stack)),
        };
        Ok(LayerStoreOf { store, device_bytes })
    }

    /// Step 3: the flat AdamW over `params` (the trainable tensors, in the order the model uses
    /// them), its buffers on [`Plan::optimizer_device`], reducing in buckets, partitioned over `dp`
    /// from stage 1. Call before loading a checkpoint into it.
    pub fn optimizer(&self, params: Vec<(String, Tensor)>, cfg: &AdamWConfig, compute: Device, dp: &Rc<DataParallel>) -> Result<FlatAdamW> {
        let mut opt = FlatAdamW::new(params, cfg, self.optimizer_device(compute))?;
        opt.reduce_in_buckets(self.reduce_bucket);
        opt.partition(dp, self.stage)?;
        Ok(opt)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn placement_and_devices_follow_the_plan() {
        let plan = |stage: u8, offload_param: bool| Plan { stage: ZeroStage::from_number(stage).unwrap(), offload_param, offload_optimizer: false, reduce_bucket: 1 };
        assert_eq!(plan(3, false).layers(), LayerPlacement::Partitioned);
        assert_eq!(plan(3, true).layers(), LayerPlacement::Host, "offload_param wins over stage 3");
        assert_eq!(plan(2, false).layers(), LayerPlacement::Resident);
        assert!(plan(3, false).reads_layer_slices() && !plan(3, true).reads_layer_slices());
        let off = Plan { offload_optimizer: true, ..plan(0, false) };
        assert_eq!((off.optimizer_device(Device::Cuda(0)), plan(0, false).optimizer_device(Device::Cuda(0))), (Device::Cpu, Device::Cuda(0)));
    }
}
