//! GPU memory as PyTorch's caching allocator counts it (the numbers `torch.cuda.max_memory_allocated`
//! and friends report), so ogd's benchmarks and metrics compare like with like against PyTorch scripts.

use std::ffi::c_char;

use crate::{OpsError, Result};

extern "C" {
    fn ogd_cuda_memory_stats(device: i32, reset: i32, out: *mut i64, error: *mut *mut c_char) -> i32;
    fn free(ptr: *mut std::ffi::c_void);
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
