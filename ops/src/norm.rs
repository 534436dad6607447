//! RMSNorm of each row for inference by our kernel (kernels/rms_norm.cu): one block per row, launched
//! on libtorch's current stream so that it joins a CUDA graph being captured (the fused decode step's).
//! The formula and rounding are libtorch's fused `rms_norm` (f32 inside, the weight applied before
//! the one rounding); without CUDA, bf16 or the graph shim it is that op.

use tch::{Device, Kind, Tensor};

use crate::{OpsError, Result};

/// w * (x * rsqrt(mean(x^2, last dim) + eps)) for `x` [.., cols] and `w` [cols]; no gradient.
pub fn rms_norm_rows(x: &Tensor, w: &Tensor, eps: f64) -> Result<Tensor> {
    let cols = *x.size().last().ok_or(OpsError::Tensor { name: "x", expected: "at least one dimension".into(), found: "a scalar".into() })?;
    if w.size() != [cols] {
        return Err(OpsError::Tensor { name: "w", expected: format!("[{cols}]"), found: format!("{:?}", w.size()) });
    }
    match x.device() {
        Device::Cuda(ordinal) if x.kind() == Kind::BFloat16 && w.kind() == Kind::BFloat16 && crate::graph::current_stream(ordinal).is_some() && crate::cuda::driver_present() => rms_norm_cuda(x, w, eps, ordinal),
        _ => Ok(x.f_rms_norm([cols].as_slice(), Some(w), eps)?),
    }
}

fn rms_norm_cuda(x: &Tensor, w: &Tensor, eps: f64, ordinal: usize) -> Result<Tensor> {
    use crate::cuda::{kernel_arg, Gpu};
    let gpu = Gpu::get(ordinal)?;
    let (x, w) = (x.f_contiguous()?, w.f_contiguous()?);
    let cols = *x.size().last().unwrap_or(&0);
    let rows = if cols == 0 { 0 } else { x.numel() as i64 / cols };
    let y = Tensor::f_empty(x.size().as_slice(), (Kind::BFloat16, x.device()))?;
    if rows == 0 {
        return Ok(y);
    }
    let (mut px, mut pw, mut py) = (kernel_arg(&gpu, "x", &x, Kind::BFloat16)?, kernel_arg(&gpu, "w", &w, Kind::BFloat16)?, kernel_arg(&gpu, "y", &y, Kind::BFloat16)?);
    let vec = cols % 8 == 0 && [px, pw, py].iter().all(|p| p % 16 == 0);
    let per_thread = if vec { cols / 8 } else { cols };
    let threads = ((per_thread + 31) / 32 * 32).clamp(32, 1024) as u32;
    let (mut c, mut e, mut v) = (cols as i32, eps as f32, vec as i32);
    let f = gpu.function("rms_norm", "rms_norm_rows_bf16")?;
    let mut params: [*mut std::ffi::c_void; 6] = [
        (&mut px as *mut u64).cast(),
        (&mut pw as *mut u64).cast(),
        (&mut py as *mut u64).cast(),
        (&mut c as *mut i32).cast(),
        (&mut e as *mut f32).cast(),
        (&mut v as *mut i32).cast(),
    ];
    // SAFETY: the six parameters match rms_norm_rows_bf16's; x and w (this function's contiguous
    // borrows) and y (returned) hold rows x cols (cols) bf16 on this device.
    unsafe { crate::kernels::launch_on_torch_stream(&f, ordinal, (rows as u32, 1, 1), (threads, 1, 1), &mut params, "launching rms_norm_rows_bf16") }?;
    Ok(y)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Off CUDA it is libtorch's fused rms_norm; a weight of the wrong length is an error naming it.
    #[test]
    fn rms_norm_rows_is_libtorchs_off_cuda_and_checks_the_weight() {
        let x = crate::rng::normal(crate::rng::Key::new(1), &[3, 2, 16], Kind::Float, Device::Cpu).unwrap();
        let w = crate::rng::normal(crate::rng::Key::new(2), &[16], Kind::Float, Device::Cpu).unwrap();
        assert!(rms_norm_rows(&x, &w, 1e-6).unwrap().equal(&x.rms_norm([16i64].as_slice(), Some(&w), 1e-6)));
        let e = rms_norm_rows(&x, &w.narrow(0, 0, 8), 1e-6).unwrap_err().to_string();
        assert!(e.contains("w") && e.contains("[16]"), "{e}");
    }
}
