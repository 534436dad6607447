//! RoPE over a whole sequence in one launch (kernels/rope.cu): the prefill's and the batch-1 decoder
//! prediction's q and k rotated on their projections' layout, where the composite (`Rope::apply_seq`
//! in ogd-models: a roll, two multiplies over broadcast tables, an add) takes four launches a tensor.
//! The kernel rounds each product and the sum as the composite does, so the two agree bit for bit
//! (doctor's `rope-seq-kernel`). For tensors that take no gradient: the caller keeps the composite
//! (autograd's) for those that do.

use tch::{Device, Kind, Tensor};

use crate::Result;

/// x [B, S, heads, d] (contiguous bf16 on CUDA) rotated by `cos` and the signed sin `sin_signed`
/// ([S, d], or [B, 1, S, d] for per-sample positions, x's dtype): `x cos + roll(x, d/2) sin'`. None
/// where the kernel does not apply (another device or dtype, a gradient to keep, tables of another
/// layout, an odd d): the caller runs the composite then.
pub fn apply_seq(x: &Tensor, cos: &Tensor, sin_signed: &Tensor) -> Result<Option<Tensor>> {
    let Device::Cuda(ordinal) = x.device() else { return Ok(None) };
    let size = x.size();
    if size.len() != 4 || x.kind() != Kind::BFloat16 || x.requires_grad() || !x.is_contiguous() || !crate::cuda::driver_present() {
        return Ok(None);
    }
    let (b, s, heads, d) = (size[0], size[1], size[2], size[3]);
    let table = |t: &Tensor| -> Result<Option<Tensor>> {
        if t.kind() != Kind::BFloat16 || t.device() != x.device() {
            return Ok(None);
        }
        Ok(match t.size()[..] {
            [ts, td] if ts == s && td == d => Some(t.f_contiguous()?),
            [tb, 1, ts, td] if tb == b && ts == s && td == d => Some(t.f_contiguous()?.f_view([b, s, d])?),
            _ => None,
        })
    };
    let (Some(c), Some(sn)) = (table(cos)?, table(sin_signed)?) else { return Ok(None) };
    if d % 2 != 0 || c.size() != sn.size() {
        return Ok(None);
    }
    let per_sample = c.dim() == 3;
    let out = Tensor::f_empty(size.as_slice(), (Kind::BFloat16, x.device()))?;
    if x.numel() == 0 {
        return Ok(Some(out));
    }
    use crate::cuda::{kernel_arg, Gpu};
    let gpu = Gpu::get(ordinal)?;
    let mut ptrs = [kernel_arg(&gpu, "x", x, Kind::BFloat16)?, kernel_arg(&gpu, "cos", &c, Kind::BFloat16)?, kernel_arg(&gpu, "sin", &sn, Kind::BFloat16)?, kernel_arg(&gpu, "out", &out, Kind::BFloat16)?];
    let vec = d % 16 == 0 && ptrs.iter().all(|p| p % 16 == 0);
    let (mut rows, mut h, mut dd, mut seq, mut ps, mut v) = (b * s, heads as i32, d as i32, s, per_sample as i32, vec as i32);
    let f = gpu.function("rope", "rope_seq_bf16")?;
    let mut params: Vec<*mut std::ffi::c_void> = ptrs.iter_mut().map(|p| (p as *mut u64).cast()).collect();
    params.extend([(&mut rows as *mut i64).cast(), (&mut h as *mut i32).cast(), (&mut dd as *mut i32).cast(), (&mut seq as *mut i64).cast(), (&mut ps as *mut i32).cast(), (&mut v as *mut i32).cast()]);
    let items = (b * s * heads * d / if vec { 8 } else { 1 }) as usize;
    let grid = crate::kernels::grid_for(&gpu, &f, items)?;
    // SAFETY: the ten parameters match the kernel's; x, the tables (contiguous, [S or B x S, d]) and out
    // hold what the sizes say on this device, x and the tables borrowed, out returned.
    unsafe { crate::kernels::launch_on_torch_stream(&f, ordinal, (grid, 1, 1), (crate::kernels::THREADS, 1, 1), &mut params, "launching rope_seq_bf16") }?;
    Ok(Some(out))
}
