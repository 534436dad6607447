//! The fused decode step's linears at a few rows by our kernel (kernels/gemv.cu; the step's default at
//! batch 1, `--decode-cublas` for cuBLAS's): `x W^T (+ bias) (+ residual)` for x of at most
//! [`MAX_ROWS`] rows, reading each weight once with
//! several 16-byte loads in flight per thread, on libtorch's current stream (so inside the step's CUDA
//! graph). Sums in f32, one rounding to bf16, as cuBLAS's GEMMs, in another order: the two agree within
//! a bf16 rounding (doctor's `decode-gemv-kernel`). Elsewhere [`linear_composite`], libtorch's GEMMs.

use tch::{Device, Kind, Tensor};

use crate::{OpsError, Result};

/// The most rows of x the kernel takes (GEMV_MAX_M).
pub const MAX_ROWS: i64 = 4;
/// Rows of W a block takes (GEMV_ROWS).
const BLOCK_ROWS: i64 = 4;

/// `x` [m, k] times `w` [n, k] transposed, plus `bias` [n] and `residual` [m, n] where given: the
/// kernel on CUDA for bf16 with m <= [`MAX_ROWS`], k a multiple of 8 and 16-byte aligned operands,
/// else [`linear_composite`].
pub fn linear(x: &Tensor, w: &Tensor, bias: Option<&Tensor>, residual: Option<&Tensor>) -> Result<Tensor> {
    let (m, k, n) = shapes(x, w, bias, residual)?;
    match x.device() {
        Device::Cuda(ordinal) if m >= 1 && m <= MAX_ROWS && k % 8 == 0 && n > 0 && applies(x, w, bias, residual) => gemv_cuda(x, w, bias, residual, (m, k, n), ordinal),
        _ => linear_composite(x, w, bias, residual),
    }
}

/// What [`linear`] computes, by libtorch: `addmm` into the residual or the bias, else `mm`.
pub fn linear_composite(x: &Tensor, w: &Tensor, bias: Option<&Tensor>, residual: Option<&Tensor>) -> Result<Tensor> {
    shapes(x, w, bias, residual)?;
    let wt = w.f_transpose(0, 1)?;
    Ok(match (residual, bias) {
        (Some(r), None) => r.f_addmm(x, &wt)?,
        (Some(r), Some(b)) => r.f_addmm(x, &wt)?.f_add(b)?,
        (None, Some(b)) => b.f_addmm(x, &wt)?,
        (None, None) => x.f_mm(&wt)?,
    })
}

fn shapes(x: &Tensor, w: &Tensor, bias: Option<&Tensor>, residual: Option<&Tensor>) -> Result<(i64, i64, i64)> {
    let (m, k) = match x.size()[..] {
        [m, k] => (m, k),
        _ => return Err(OpsError::Tensor { name: "x", expected: "[m, k]".into(), found: format!("{:?}", x.size()) }),
    };
    let n = match w.size()[..] {
        [n, wk] if wk == k => n,
        _ => return Err(OpsError::Tensor { name: "w", expected: format!("[n, {k}]"), found: format!("{:?}", w.size()) }),
    };
    if let Some(b) = bias.filter(|b| b.size() != [n]) {
        return Err(OpsError::Tensor { name: "bias", expected: format!("[{n}]"), found: format!("{:?}", b.size()) });
    }
    if let Some(r) = residual.filter(|r| r.size() != [m, n]) {
        return Err(OpsError::Tensor { name: "residual", expected: format!("[{m}, {n}]"), found: format!("{:?}", r.size()) });
    }
    Ok((m, k, n))
}

fn applies(x: &Tensor, w: &Tensor, bias: Option<&Tensor>, residual: Option<&Tensor>) -> bool {
    let Device::Cuda(ordinal) = x.device() else { return false };
    [Some(x), Some(w), bias, residual].into_iter().flatten().all(|t| t.kind() == Kind::BFloat16 && t.device() == x.device())
        && crate::graph::current_stream(ordinal).is_some()
        && crate::cuda::driver_present()
}

fn gemv_cuda(x: &Tensor, w: &Tensor, bias: Option<&Tensor>, residual: Option<&Tensor>, (m, k, n): (i64, i64, i64), ordinal: usize) -> Result<Tensor> {
    use crate::cuda::{kernel_arg, Gpu};
    let gpu = Gpu::get(ordinal)?;
    let (x, w) = (x.f_contiguous()?, w.f_contiguous()?);
    let (bias, residual) = (bias.map(|b| b.f_contiguous()).transpose()?, residual.map(|r| r.f_contiguous()).transpose()?);
    let y = Tensor::f_empty([m, n], (Kind::BFloat16, x.device()))?;
    let (mut px, mut pw) = (kernel_arg(&gpu, "x", &x, Kind::BFloat16)?, kernel_arg(&gpu, "w", &w, Kind::BFloat16)?);
    if px % 16 != 0 || pw % 16 != 0 {
        return linear_composite(&x, &w, bias.as_ref(), residual.as_ref());
    }
    let mut pb = bias.as_ref().map(|b| kernel_arg(&gpu, "bias", b, Kind::BFloat16)).transpose()?.unwrap_or(0);
    let mut pr = residual.as_ref().map(|r| kernel_arg(&gpu, "residual", r, Kind::BFloat16)).transpose()?.unwrap_or(0);
    let mut py = kernel_arg(&gpu, "y", &y, Kind::BFloat16)?;
    let (mut mm, mut nn, mut kk) = (m as i32, n as i32, k as i32);
    let f = gpu.function("gemv", "gemv_bf16")?;
    let mut params: [*mut std::ffi::c_void; 8] = [
        (&mut px as *mut u64).cast(),
        (&mut pw as *mut u64).cast(),
        (&mut pb as *mut u64).cast(),
        (&mut pr as *mut u64).cast(),
        (&mut py as *mut u64).cast(),
        (&mut mm as *mut i32).cast(),
        (&mut nn as *mut i32).cast(),
        (&mut kk as *mut i32).cast(),
    ];
    let blocks = ((n + BLOCK_ROWS - 1) / BLOCK_ROWS) as u32;
    // SAFETY: the eight parameters match gemv_bf16's; x [m, k], w [n, k], bias [n] and residual [m, n]
    // (null where absent) are this function's contiguous bf16 borrows on this device, x and w 16-byte
    // aligned with k a multiple of 8; y [m, n] is returned.
    unsafe { crate::kernels::launch_on_torch_stream(&f, ordinal, (blocks, 1, 1), (128, 1, 1), &mut params, "launching gemv_bf16") }?;
    Ok(y)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::{normal, Key};

    /// Off CUDA it is libtorch's GEMMs with the bias and the residual added; wrong shapes are errors
    /// naming the operand.
    #[test]
    fn off_cuda_it_is_the_composite_and_checks_shapes() {
        let key = Key::new(4);
        let x = normal(key.fold(0), &[3, 16], Kind::Float, Device::Cpu).unwrap();
        let w = normal(key.fold(1), &[5, 16], Kind::Float, Device::Cpu).unwrap();
        let b = normal(key.fold(2), &[5], Kind::Float, Device::Cpu).unwrap();
        let r = normal(key.fold(3), &[3, 5], Kind::Float, Device::Cpu).unwrap();
        let want = x.matmul(&w.tr()) + &b + &r;
        let got = linear(&x, &w, Some(&b), Some(&r)).unwrap();
        assert!(f64::try_from((&got - &want).abs().max()).unwrap() < 1e-5);
        assert!(linear(&x, &w, None, None).unwrap().allclose(&x.matmul(&w.tr()), 1e-5, 1e-6, false));
        for (e, name) in [
            (linear(&x, &w.narrow(1, 0, 8), None, None).unwrap_err(), "w"),
            (linear(&x, &w, Some(&b.narrow(0, 0, 4)), None).unwrap_err(), "bias"),
            (linear(&x, &w, None, Some(&r.narrow(0, 0, 2))).unwrap_err(), "residual"),
            (linear(&x.reshape([3, 1, 16]), &w, None, None).unwrap_err(), "x"),
        ] {
            assert!(e.to_string().contains(name), "{e}");
        }
    }
}
