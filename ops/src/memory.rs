//! GPU memory as PyTorch's caching allocator counts it (the numbers `torch.cuda.max_memory_allocated`
//! and friends report), so ogd's benchmarks and metrics compare like with like against PyTorch scripts.

use std::ffi::c_char;

use crate::{OpsError, Result};

extern "C" {
    fn ogd_cuda_memory_stats(device: i32, reset: i32, out: *mut i64, error: *mut *mut c_char) -> i32;
    fn ogd_set_deterministic(on: i32, warn_only: i32, error: *mut *mut c_char) -> i32;
    fn ogd_deterministic() -> i32;
    fn free(ptr: *mut std::ffi::c_void);
}

/// libtorch's deterministic algorithms, strict (`torch.use_deterministic_algorithms(True)`): on a GPU
/// SDPA then leaves out cuDNN attention (whose backward is nondeterministic) and runs the flash or
/// memory-efficient backward in their deterministic mode, so two runs from the same state give the
/// same gradients bit for bit; an op without a deterministic kernel is an error naming it. (With
/// `warn_only` cuDNN attention stays in and only warns: measured on an H200, 2026-12-21.) Also sets
/// `CUBLAS_WORKSPACE_CONFIG` (cuBLAS's reproducibility condition) when unset; call it before the
/// first CUDA matmul.
pub fn set_deterministic(on: bool) -> Result<()> {
    if on && std::env::var_os("CUBLAS_WORKSPACE_CONFIG").is_none() {
        std::env::set_var("CUBLAS_WORKSPACE_CONFIG", ":4096:8");
    }
    let mut error: *mut c_char = std::ptr::null_mut();
    // SAFETY: `error` is set only on failure.
    if unsafe { ogd_set_deterministic(on as i32, 0, &mut error) } != 0 {
        // SAFETY: on failure `error` is a NUL-terminated string from strdup.
        let msg = unsafe {
            let m = std::ffi::CStr::from_ptr(error).to_string_lossy().into_owned();
            free(error.cast());
            m
        };
        return Err(OpsError::Tensor { name: "deterministic algorithms", expected: "libtorch to accept the switch".into(), found: msg });
    }
    Ok(())
}

/// Whether libtorch's deterministic algorithms are on.
pub fn deterministic() -> bool {
    // SAFETY: reads a flag of libtorch's global context.
    unsafe { ogd_deterministic() != 0 }
}

/// Bytes held by tensors (`allocated`) and by the allocator's cache (`reserved`) on one device.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub struct MemoryStats {
    pub allocated: u64,
    pub peak_allocated: u64,
    pub reserved: u64,
    pub peak_reserved: u64,
}

/// `reset`: first return the cached free blocks to the driver and start a new peak.
fn call(device: usize, reset: bool) -> Result<MemoryStats> {
    let mut out = [0i64; 4];
    let mut error: *mut c_char = std::ptr::null_mut();
    // SAFETY: `out` has the four slots the shim writes; `error` is set only on failure.
    let rc = unsafe { ogd_cuda_memory_stats(device as i32, reset as i32, out.as_mut_ptr(), &mut error) };
    if rc != 0 {
        // SAFETY: on failure `error` is a NUL-terminated string from strdup.
        let msg = unsafe {
            let m = std::ffi::CStr::from_ptr(error).to_string_lossy().into_owned();
            free(error.cast());
            m
        };
        return Err(OpsError::CudaUnavailable(format!("no CUDA allocator statistics: {msg}")));
    }
    let b = |v: i64| v.max(0) as u64;
    Ok(MemoryStats { allocated: b(out[0]), peak_allocated: b(out[1]), reserved: b(out[2]), peak_reserved: b(out[3]) })
}

/// The counters of CUDA device `device` now.
pub fn cuda_memory(device: usize) -> Result<MemoryStats> {
    call(device, false)
}

/// Return the allocator's cached free blocks to the driver (`torch.cuda.empty_cache`), then start a
/// new peak: what a benchmark does after building a model it has since moved off the device.
pub fn empty_cache_and_reset_peak(device: usize) -> Result<MemoryStats> {
    call(device, true)
}

/// Bytes as GiB, for reports.
pub fn gib(bytes: u64) -> f64 {
    bytes as f64 / (1u64 << 30) as f64
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_deterministic_switch_reaches_libtorch() {
        assert!(!super::deterministic());
        super::set_deterministic(true).unwrap();
        assert!(super::deterministic());
        assert_eq!(std::env::var("CUBLAS_WORKSPACE_CONFIG").as_deref(), Ok(":4096:8"));
        super::set_deterministic(false).unwrap();
        assert!(!super::deterministic());
    }
}
