//! A layer's frozen weights as one flat buffer, the layout both layer stores use (ZeRO-3's gathered
//! layers, the offload's host and device buffers): where each weight sits ([`place`]), pointing the
//! model's weight tensors into such a buffer for the layer's turn ([`point_into`]) and emptying them
//! between turns ([`empty`]). The model code never knows: the stores swap the tensors' data.

use ogd_models::layer_loop::LayerStack;
use tch::{Device, Kind, Tensor};

use crate::Result;

/// Each weight starts at a multiple of this many elements of the flat buffer, so the views handed to
/// the model keep the alignment cuBLAS's fast kernels want (128 bytes in bf16).
pub(crate) const ALIGN: i64 = 64;

/// A weight's place in its layer's flat buffer: name, handle, shape, offset.
pub(crate) type Placed = (String, Tensor, Vec<i64>, i64);

/// Where each weight of layer `i` of `stack` sits in the layer's flat buffer, and the length of each
/// rank's slice of it (the buffer padded to a multiple of `ranks`).
pub(crate) fn place<S: LayerStack>(stack: &S, i: usize, ranks: i64, kind: &mut Option<Kind>) -> Result<(Vec<Placed>, i64)> {
    let mut placed = Vec::new();
    let mut offset = 0;
    for (name, handle) in stack.layer_weights(i) {
        let k = *kind.get_or_insert(handle.kind());
        if handle.kind() != k {
            return Err(crate::ParallelError::Partition(format!("one dtype per model: layer {i} `{name}` is {:?}, the others {k:?}", handle.kind())));
        }
        let numel = handle.numel() as i64;
        let size = handle.size();
        placed.push((name, handle, size, offset));
        offset = (offset + numel + ALIGN - 1) / ALIGN * ALIGN;
    }
    Ok((placed, (offset + ranks - 1) / ranks))
}

/// A layer's weight tensors as the stores keep them: the handle (shares the model's tensor), its
/// shape, its offset in the flat buffer.
pub(crate) type Slot = (Tensor, Vec<i64>, i64);

/// The layer's weights as slots, each emptied: from now on they hold data only during their turns.
pub(crate) fn slots(placed: Vec<Placed>, kind: Kind, device: Device) -> std::result::Result<Vec<Slot>, tch::TchError> {
    let mut weights: Vec<Slot> = placed.into_iter().map(|(_, handle, size, offset)| (handle, size, offset)).collect();
    empty(&mut weights, kind, device)?;
    Ok(weights)
}

/// Point each weight at its place in `flat` (a flat buffer of the layer, or longer).
pub(crate) fn point_into(weights: &mut [Slot], flat: &Tensor) -> std::result::Result<(), tch::TchError> {
    for (w, size, off) in weights.iter_mut() {
        let numel: i64 = size.iter().product();
        w.f_set_data(&flat.f_narrow(0, *off, numel)?.f_view(size.as_slice())?)?;
    }
    Ok(())
}

/// Leave each weight empty (no memory) until its layer's next turn.
pub(crate) fn empty(weights: &mut [Slot], kind: Kind, device: Device) -> std::result::Result<(), tch::TchError> {
    for (w, _, _) in weights.iter_mut() {
        w.f_set_data(&Tensor::f_empty([0], (kind, device))?)?;
    }
    Ok(())
}
