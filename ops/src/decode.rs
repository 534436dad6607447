//! The fused decode step's RoPE and KV-cache write (kernels/decode.cu): q's heads of the step's
//! stacked projection rotated, k's rotated and v's copied into the caches at the step's slot, in one
//! launch on libtorch's current stream (inside the step's CUDA graph). [`rope_kv_composite`] is the same
//! in tensor ops (`x cos + roll(x, d/2) sin'`, two `index_copy_`): the path everywhere else, and what
//! the kernel is written to equal bit for bit (each product and the sum rounded as those ops round
//! them); doctor's `rope-kv-kernel` found the two equal bit for bit on an H100 (2026-12-24). And
//! [`attend_split`], the step's attention over the cache split over its slots (flash-decoding), two
//! launches where the two-GEMM path takes four.

use tch::{Device, Kind, Tensor};

use crate::{OpsError, Result};

/// The step's inputs: `y` [B, heads + 2 kv, d] (q's heads, then k's, then v's), the rotation's
/// `cos` and signed `sin` [B, d] at each sample's position, `slot` [1] (int64, on the device) and the
/// caches [B, kv, slots, d]. Returns q rotated, [B, heads, d]; writes the caches.
pub struct RopeKv<'a> {
    pub y: &'a Tensor,
    pub cos: &'a Tensor,
    pub sin_signed: &'a Tensor,
    pub slot: &'a Tensor,
    pub k_cache: &'a Tensor,
    pub v_cache: &'a Tensor,
    pub heads: i64,
    pub kv_heads: i64,
}

/// Whether [`rope_kv`] runs the kernel for tensors on `device` of `kind` (CUDA, bf16 or f32, and
/// libtorch's current stream reachable).
pub fn kernel_available(device: Device, kind: Kind) -> bool {
    match device {
        Device::Cuda(o) => matches!(kind, Kind::BFloat16 | Kind::Float) && crate::graph::current_stream(o).is_some() && crate::cuda::driver_present(),
        _ => false,
    }
}

/// The kernel where [`kernel_available`] and `kernel`, else [`rope_kv_composite`].
pub fn rope_kv(a: &RopeKv, kernel: bool) -> Result<Tensor> {
    if kernel && kernel_available(a.y.device(), a.y.kind()) {
        return rope_kv_cuda(a);
    }
    rope_kv_composite(a)
}

/// The tensor ops: the roll form of RoPE over q's and k's heads together, then the two cache writes.
pub fn rope_kv_composite(a: &RopeKv) -> Result<Tensor> {
    let (b, d) = (a.y.size()[0], a.y.size()[2]);
    let qk = a.y.f_narrow(1, 0, a.heads + a.kv_heads)?;
    let at = |t: &Tensor| -> Result<Tensor> { Ok(t.f_view([b, 1, d])?) };
    let qk = &qk * at(a.cos)? + qk.f_roll([d / 2].as_slice(), [-1i64].as_slice())? * at(a.sin_signed)?;
    let k = qk.f_narrow(1, a.heads, a.kv_heads)?.f_unsqueeze(2)?;
    let v = a.y.f_narrow(1, a.heads + a.kv_heads, a.kv_heads)?.f_unsqueeze(2)?;
    let _ = a.k_cache.shallow_clone().f_index_copy_(2, a.slot, &k)?;
    let _ = a.v_cache.shallow_clone().f_index_copy_(2, a.slot, &v)?;
    Ok(qk.f_narrow(1, 0, a.heads)?.f_contiguous()?)
}

fn rope_kv_cuda(a: &RopeKv) -> Result<Tensor> {
    use crate::cuda::{kernel_arg, Gpu};
    let Device::Cuda(ordinal) = a.y.device() else { return Err(OpsError::CudaUnavailable("rope_kv's kernel needs CUDA tensors".into())) };
    let gpu = Gpu::get(ordinal)?;
    let kind = a.y.kind();
    let (b, all, d) = (a.y.size()[0], a.y.size()[1], a.y.size()[2]);
    if all != a.heads + 2 * a.kv_heads {
        return Err(OpsError::Tensor { name: "y", expected: format!("[B, {} heads, d]", a.heads + 2 * a.kv_heads), found: format!("{:?}", a.y.size()) });
    }
    let slots = a.k_cache.size()[2];
    for (name, t) in [("k_cache", a.k_cache), ("v_cache", a.v_cache)] {
        if t.size() != [b, a.kv_heads, slots, d] {
            return Err(OpsError::Tensor { name, expected: format!("[{b}, {}, {slots}, {d}]", a.kv_heads), found: format!("{:?}", t.size()) });
        }
    }
    let (y, cos, sin) = (a.y.f_contiguous()?, a.cos.f_reshape([b, d])?.f_contiguous()?, a.sin_signed.f_reshape([b, d])?.f_contiguous()?);
    let q = Tensor::f_empty([b, a.heads, d], (kind, a.y.device()))?;
    let mut ptrs = [
        kernel_arg(&gpu, "y", &y, kind)?,
        kernel_arg(&gpu, "cos", &cos, kind)?,
        kernel_arg(&gpu, "sin_signed", &sin, kind)?,
        kernel_arg(&gpu, "slot", a.slot, Kind::Int64)?,
        kernel_arg(&gpu, "q", &q, kind)?,
        kernel_arg(&gpu, "k_cache", a.k_cache, kind)?,
        kernel_arg(&gpu, "v_cache", a.v_cache, kind)?,
    ];
    let (mut heads, mut kv, mut dd, mut sl) = (a.heads as i32, a.kv_heads as i32, d as i32, slots);
    let f = gpu.function("decode", if kind == Kind::BFloat16 { "decode_rope_kv_bf16" } else { "decode_rope_kv_f32" })?;
    let mut params: Vec<*mut std::ffi::c_void> = ptrs.iter_mut().map(|p| (p as *mut u64).cast()).collect();
    params.extend([(&mut heads as *mut i32).cast(), (&mut kv as *mut i32).cast(), (&mut dd as *mut i32).cast(), (&mut sl as *mut i64).cast()]);
    let threads = (d.clamp(32, 1024) as u32).div_ceil(32) * 32;
    // SAFETY: the eleven parameters match decode_rope_kv_*'s; every tensor is a contiguous `kind` (slot:
    // int64) tensor on this device of the shape checked above (y, cos, sin this function's borrows or
    // copies, q returned, the caches and slot the caller's).
    unsafe { crate::kernels::launch_on_torch_stream(&f, ordinal, (all as u32, b as u32, 1), (threads, 1, 1), &mut params, "launching decode_rope_kv") }?;
    Ok(q)
}

/// The slots each block of `decode_attention_split` takes (kernels/decode.cu's DECODE_CHUNK).
const SPLIT_CHUNK: i64 = 64;
/// The most query rows a kv head may have there (DECODE_MAX_G).
const SPLIT_MAX_G: i64 = 8;
/// The most splits `decode_attention_combine` takes (DECODE_MAX_SPLITS): 16,384 slots.
const SPLIT_MAX_SPLITS: i64 = 256;

/// Attention of `q` [bh, g, d] over every slot of `k`, `v` [bh, slots, d] under `mask` (additive,
/// f32, [bh, g, slots]) split over the slots (kernels/decode.cu `decode_attention_split`, then
/// `decode_attention_combine`): o [bh, g, d]. The probabilities stay f32, so it agrees with two GEMMs
/// that round them to bf16 within a bf16 rounding. None where the kernel does not apply (not CUDA
/// bf16, d not 64 or 128, more than 8 query rows a kv head, more than 16,384 slots): the caller's
/// other path.
pub fn attend_split(q: &Tensor, k: &Tensor, v: &Tensor, mask: &Tensor) -> Result<Option<Tensor>> {
    use crate::cuda::{kernel_arg, Gpu};
    let (bh, g, d) = match q.size()[..] {
        [bh, g, d] => (bh, g, d),
        _ => return Err(OpsError::Tensor { name: "q", expected: "[bh, g, d]".into(), found: format!("{:?}", q.size()) }),
    };
    let slots = k.size().get(1).copied().unwrap_or(0);
    for (name, t, want) in [("k", k, vec![bh, slots, d]), ("v", v, vec![bh, slots, d]), ("mask", mask, vec![bh, g, slots])] {
        if t.size() != want {
            return Err(OpsError::Tensor { name, expected: format!("{want:?}"), found: format!("{:?}", t.size()) });
        }
    }
    let Device::Cuda(ordinal) = q.device() else { return Ok(None) };
    let splits = (slots + SPLIT_CHUNK - 1) / SPLIT_CHUNK;
    let name = match d {
        64 => "decode_attention_split_d64",
        128 => "decode_attention_split_d128",
        _ => return Ok(None),
    };
    if q.kind() != Kind::BFloat16 || g > SPLIT_MAX_G || slots == 0 || splits > SPLIT_MAX_SPLITS || !kernel_available(q.device(), q.kind()) {
        return Ok(None);
    }
    let gpu = Gpu::get(ordinal)?;
    let (q, k, v, mask) = (q.f_contiguous()?, k.f_contiguous()?, v.f_contiguous()?, mask.f_contiguous()?);
    let opts = (Kind::Float, q.device());
    let (m, l, acc) = (Tensor::f_empty([bh, splits, g], opts)?, Tensor::f_empty([bh, splits, g], opts)?, Tensor::f_empty([bh, splits, g, d], opts)?);
    let o = Tensor::f_empty([bh, g, d], (Kind::BFloat16, q.device()))?;
    let mut ptrs = [
        kernel_arg(&gpu, "q", &q, Kind::BFloat16)?,
        kernel_arg(&gpu, "k", &k, Kind::BFloat16)?,
        kernel_arg(&gpu, "v", &v, Kind::BFloat16)?,
        kernel_arg(&gpu, "mask", &mask, Kind::Float)?,
        kernel_arg(&gpu, "part_m", &m, Kind::Float)?,
        kernel_arg(&gpu, "part_l", &l, Kind::Float)?,
        kernel_arg(&gpu, "part_acc", &acc, Kind::Float)?,
    ];
    // Each lane's slice of a k or v row is one 4- or 8-byte load.
    if ptrs[1] % 16 != 0 || ptrs[2] % 16 != 0 {
        return Ok(None);
    }
    let (mut gg, mut dd, mut sl, mut sp, mut scale) = (g as i32, d as i32, slots as i32, splits as i32, 1.0f32 / (d as f32).sqrt());
    let split = gpu.function("decode", name)?;
    let mut params: Vec<*mut std::ffi::c_void> = ptrs.iter_mut().map(|p| (p as *mut u64).cast()).collect();
    params.extend([(&mut gg as *mut i32).cast(), (&mut sl as *mut i32).cast(), (&mut sp as *mut i32).cast(), (&mut scale as *mut f32).cast()]);
    // SAFETY: the eleven parameters match decode_attention_split_d*'s (d as its name says); q, k, v,
    // mask are this function's contiguous borrows or copies of the shapes checked above, the partials
    // its own, all on this device.
    unsafe { crate::kernels::launch_on_torch_stream(&split, ordinal, (splits as u32, bh as u32, 1), (128, 1, 1), &mut params, "launching decode_attention_split") }?;
    let mut ptrs2 = [ptrs[4], ptrs[5], ptrs[6], kernel_arg(&gpu, "o", &o, Kind::BFloat16)?];
    let combine = gpu.function("decode", "decode_attention_combine")?;
    let mut params2: Vec<*mut std::ffi::c_void> = ptrs2.iter_mut().map(|p| (p as *mut u64).cast()).collect();
    params2.extend([(&mut gg as *mut i32).cast(), (&mut dd as *mut i32).cast(), (&mut sp as *mut i32).cast()]);
    // SAFETY: the seven parameters match decode_attention_combine's; the partials were written by the
    // launch before on the same stream, o is returned.
    unsafe { crate::kernels::launch_on_torch_stream(&combine, ordinal, (g as u32, bh as u32, 1), (d as u32, 1, 1), &mut params2, "launching decode_attention_combine") }?;
    Ok(Some(o))
}

/// Threads a block of `decode_softmax_bf16` (a row each).
const SOFTMAX_THREADS: u32 = 256;

/// softmax(x, -1) rounded to bf16, for `x` f32 [.., cols] contiguous on CUDA, by one launch
/// (kernels/decode.cu `decode_softmax_bf16`): what `x.softmax(-1, Float).to_kind(BFloat16)` gives
/// within a bf16 rounding. None where it does not apply (not a contiguous f32 CUDA tensor).
pub fn softmax_rows_bf16(x: &Tensor) -> Result<Option<Tensor>> {
    use crate::cuda::{kernel_arg, Gpu};
    let Device::Cuda(ordinal) = x.device() else { return Ok(None) };
    let size = x.size();
    let Some(&cols) = size.last() else { return Ok(None) };
    if x.kind() != Kind::Float || !x.is_contiguous() || cols == 0 || cols > i32::MAX as i64 || !kernel_available(x.device(), Kind::BFloat16) {
        return Ok(None);
    }
    let rows = x.numel() as i64 / cols;
    if rows == 0 || rows > u32::MAX as i64 {
        return Ok(None);
    }
    let gpu = Gpu::get(ordinal)?;
    let y = Tensor::f_empty(size.as_slice(), (Kind::BFloat16, x.device()))?;
    let mut ptrs = [kernel_arg(&gpu, "x", x, Kind::Float)?, kernel_arg(&gpu, "y", &y, Kind::BFloat16)?];
    let mut c = cols as i32;
    let f = gpu.function("decode", "decode_softmax_bf16")?;
    let mut params: Vec<*mut std::ffi::c_void> = ptrs.iter_mut().map(|p| (p as *mut u64).cast()).collect();
    params.push((&mut c as *mut i32).cast());
    // SAFETY: the three parameters match decode_softmax_bf16's; x is the caller's contiguous f32 tensor
    // of rows x cols, y this function's bf16 tensor of the same shape, both on this device.
    unsafe { crate::kernels::launch_on_torch_stream(&f, ordinal, (rows as u32, 1, 1), (SOFTMAX_THREADS, 1, 1), &mut params, "launching decode_softmax_bf16") }?;
    Ok(Some(y))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::{normal, Key};

    /// The composite rotates q's and k's heads by the roll form, writes k and v at the slot and
    /// nowhere else, and off CUDA is what `rope_kv` runs.
    #[test]
    fn the_composite_rotates_and_writes_the_slot() {
        let (b, heads, kv, d, slots) = (2i64, 4i64, 2i64, 8i64, 5i64);
        let y = normal(Key::new(1), &[b, heads + 2 * kv, d], Kind::Float, Device::Cpu).unwrap();
        let cos = normal(Key::new(2), &[b, d], Kind::Float, Device::Cpu).unwrap();
        let sin = normal(Key::new(3), &[b, d], Kind::Float, Device::Cpu).unwrap();
        let slot = Tensor::from_slice(&[3i64]);
        let (kc, vc) = (Tensor::zeros([b, kv, slots, d], (Kind::Float, Device::Cpu)), Tensor::zeros([b, kv, slots, d], (Kind::Float, Device::Cpu)));
        let a = RopeKv { y: &y, cos: &cos, sin_signed: &sin, slot: &slot, k_cache: &kc, v_cache: &vc, heads, kv_heads: kv };
        let q = rope_kv(&a, true).unwrap();
        let rot = |x: &Tensor, bi: i64| -> Tensor { x * cos.get(bi) + x.roll([d / 2].as_slice(), [-1i64].as_slice()) * sin.get(bi) };
        for bi in 0..b {
            assert!(q.get(bi).get(1).equal(&rot(&y.get(bi).get(1), bi)), "q head 1 of sample {bi}");
            assert!(kc.get(bi).get(1).get(3).equal(&rot(&y.get(bi).get(heads + 1), bi)), "k head 1 of sample {bi}");
            assert!(vc.get(bi).get(0).get(3).equal(&y.get(bi).get(heads + kv)), "v head 0 of sample {bi}");
        }
        assert_eq!(f64::try_from(kc.narrow(2, 0, 3).abs().sum(Kind::Float)).unwrap(), 0.0, "only the slot is written");
        assert!(!kernel_available(Device::Cpu, Kind::Float));
    }
}
