//! CUDA graphs: a fixed sequence of tch ops captured once and replayed with one launch, through
//! libtorch's `at::cuda::CUDAGraph` (csrc/graph.cpp). What the fast decode step
//! (`ogd_models::decode`) replays per token, so a token costs one launch instead of a thousand.
//!
//! A captured sequence reads and writes the same tensors at every replay: its inputs are buffers the
//! caller fills in place (`copy_`) before replaying, and what the ops allocate while captured comes
//! from the graph's private memory pool, kept until the graph is dropped.

#[cfg_attr(not(ogd_cuda_graph), allow(unused_imports))]
use std::ffi::{c_char, c_void};

use crate::{OpsError, Result};

#[cfg(ogd_cuda_graph)]
extern "C" {
    fn ogd_graph_new(device: i32, error: *mut *mut c_char) -> *mut c_void;
    fn ogd_graph_enter(g: *mut c_void, error: *mut *mut c_char) -> i32;
    fn ogd_graph_exit(g: *mut c_void, error: *mut *mut c_char) -> i32;
    fn ogd_graph_capture_begin(g: *mut c_void, error: *mut *mut c_char) -> i32;
    fn ogd_graph_capture_end(g: *mut c_void, error: *mut *mut c_char) -> i32;
    fn ogd_graph_replay(g: *mut c_void, error: *mut *mut c_char) -> i32;
    fn ogd_graph_free(g: *mut c_void);
}

#[cfg(ogd_cuda_graph)]
extern "C" {
    fn free(ptr: *mut c_void);
    fn ogd_current_stream(device: i32) -> *mut c_void;
}

/// libtorch's current stream on `device` as a driver handle, for a kernel of ours that must be ordered
/// with torch's ops and join a graph being captured (the capture runs on a side stream); None where the
/// graph shim was not built (then torch's ops run on the legacy default stream, which a null handle names).
pub fn current_stream(device: usize) -> Option<cudarc::driver::sys::CUstream> {
    #[cfg(ogd_cuda_graph)]
    {
        // SAFETY: reads libtorch's thread-local current stream; no memory is touched.
        Some(unsafe { ogd_current_stream(device as i32) } as cudarc::driver::sys::CUstream)
    }
    #[cfg(not(ogd_cuda_graph))]
    {
        let _ = device;
        None
    }
}

/// One captured graph on one device.
#[cfg_attr(not(ogd_cuda_graph), allow(dead_code))]
pub struct CudaGraph {
    handle: *mut c_void,
    captured: bool,
}

// SAFETY: the graph owns its libtorch object and is used by one thread at a time (replay takes
// `&self`, but `CudaGraph` is not `Sync`); a CUDA graph may be replayed from any host thread, on that
// thread's current stream (the server moves its model, and a running batch's graph, to its worker).
unsafe impl Send for CudaGraph {}

#[cfg(ogd_cuda_graph)]
fn check(rc: i32, error: *mut c_char, what: &str) -> Result<()> {
    if rc == 0 {
        return Ok(());
    }
    // SAFETY: on failure the shim sets `error` to a NUL-terminated string from strdup.
    let msg = unsafe {
        let m = if error.is_null() { "unknown error".to_string() } else { std::ffi::CStr::from_ptr(error).to_string_lossy().into_owned() };
        if !error.is_null() {
            free(error.cast());
        }
        m
    };
    Err(OpsError::Graph(format!("{what}: {msg}")))
}

impl CudaGraph {
    /// A graph for CUDA device `device`, not yet captured.
    pub fn new(device: usize) -> Result<CudaGraph> {
        if !crate::cuda::driver_present() {
            return Err(OpsError::CudaUnavailable("CUDA graphs need a CUDA driver".into()));
        }
        #[cfg(ogd_cuda_graph)]
        {
            let mut error: *mut c_char = std::ptr::null_mut();
            // SAFETY: the shim returns a heap object owned by the new CudaGraph, or null with `error` set.
            let handle = unsafe { ogd_graph_new(device as i32, &mut error) };
            if handle.is_null() {
                check(-1, error, "creation")?;
            }
            Ok(CudaGraph { handle, captured: false })
        }
        #[cfg(not(ogd_cuda_graph))]
        {
            let _ = device;
            Err(OpsError::CudaUnavailable("this build has no CUDA graphs (ops/build.rs found no CUDA runtime headers)".into()))
        }
    }

    /// Run `warmup` (eagerly, `warmups` times) and then `f` under capture, both on a side stream as
    /// CUDA graphs require, then return to torch's stream. `f` is recorded, not run: after this call
    /// nothing of it has happened until [`Self::replay`]. The warm-up lets every op allocate its
    /// workspaces (cuBLAS, attention) for the side stream before capture.
    pub fn capture(&mut self, warmups: usize, mut f: impl FnMut() -> Result<()>) -> Result<()> {
        #[cfg(ogd_cuda_graph)]
        {
            if self.captured {
                return Err(OpsError::Graph("captured twice".into()));
            }
            let mut error: *mut c_char = std::ptr::null_mut();
            // SAFETY: `handle` is live; each call reports failure through `error`.
            check(unsafe { ogd_graph_enter(self.handle, &mut error) }, error, "enter")?;
            let body = (|| -> Result<()> {
                for _ in 0..warmups {
                    f()?;
                }
                let mut error: *mut c_char = std::ptr::null_mut();
                check(unsafe { ogd_graph_capture_begin(self.handle, &mut error) }, error, "capture begin")?;
                let captured = f();
                let mut error: *mut c_char = std::ptr::null_mut();
                let ended = check(unsafe { ogd_graph_capture_end(self.handle, &mut error) }, error, "capture end");
                captured?;
                ended
            })();
            let mut error: *mut c_char = std::ptr::null_mut();
            let exited = check(unsafe { ogd_graph_exit(self.handle, &mut error) }, error, "exit");
            body?;
            exited?;
            self.captured = true;
            Ok(())
        }
        #[cfg(not(ogd_cuda_graph))]
        {
            let _ = (warmups, &mut f);
            Err(OpsError::CudaUnavailable("this build has no CUDA graphs".into()))
        }
    }

    /// Launch the captured work on torch's current stream.
    pub fn replay(&self) -> Result<()> {
        #[cfg(ogd_cuda_graph)]
        {
            if !self.captured {
                return Err(OpsError::Graph("replayed before capture".into()));
            }
            let mut error: *mut c_char = std::ptr::null_mut();
            // SAFETY: `handle` is live and captured.
            check(unsafe { ogd_graph_replay(self.handle, &mut error) }, error, "replay")
        }
        #[cfg(not(ogd_cuda_graph))]
        Err(OpsError::CudaUnavailable("this build has no CUDA graphs".into()))
    }
}

impl Drop for CudaGraph {
    fn drop(&mut self) {
        #[cfg(ogd_cuda_graph)]
        // SAFETY: `handle` came from ogd_graph_new and is freed once.
        unsafe {
            ogd_graph_free(self.handle)
        };
    }
}

/// Whether this build can capture CUDA graphs (the shim was compiled in).
pub fn available() -> bool {
    cfg!(ogd_cuda_graph)
}

#[cfg(test)]
mod tests {
    /// The build has the shim (scripts/bootstrap.sh installs the CUDA headers it needs), so the GPU
    /// binary built the same way can capture graphs; without a driver, asking for one is a clear error.
    #[test]
    fn the_shim_is_built_and_needs_a_driver() {
        assert!(super::available(), "ops/build.rs left the CUDA graph shim out: no CUDA runtime headers (pip install nvidia-cuda-crt)");
        if !crate::cuda::driver_present() {
            let e = super::CudaGraph::new(0).err().expect("no driver, no graph").to_string();
            assert!(e.contains("CUDA driver"), "{e}");
        }
    }
}
