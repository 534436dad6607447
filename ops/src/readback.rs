//! Device values read on the host without waiting for the whole stream: an event recorded on
//! libtorch's current stream, and page-locked memory a copy lands in behind the work before it (the
//! running batch reads a step's token ids while the card runs the next step).

use tch::{Device, Kind, Tensor};

use crate::cuda::Gpu;
use crate::{OpsError, Result};

/// A point in libtorch's current stream that the host can wait for without waiting for what was
/// queued after it (a blocking copy to the host waits for the whole stream): the running batch
/// reads a step's token ids while the card runs the next step.
pub struct StreamEvent {
    event: cudarc::driver::sys::CUevent,
}

// SAFETY: a CUevent handle may be waited on and destroyed from any host thread.
unsafe impl Send for StreamEvent {}

impl StreamEvent {
    /// Recorded now on torch's current stream of device `ordinal`.
    pub fn record(ordinal: usize) -> Result<StreamEvent> {
        let gpu = Gpu::get(ordinal)?;
        gpu.context().bind_to_thread().map_err(OpsError::driver("binding the device's context"))?;
        let stream = crate::graph::current_stream(ordinal).unwrap_or(std::ptr::null_mut());
        let event = cudarc::driver::result::event::create(cudarc::driver::sys::CUevent_flags::CU_EVENT_DISABLE_TIMING).map_err(OpsError::driver("creating an event"))?;
        let out = StreamEvent { event };
        // SAFETY: a live event and the stream libtorch queues on.
        unsafe { cudarc::driver::result::event::record(out.event, stream) }.map_err(OpsError::driver("recording an event"))?;
        Ok(out)
    }

    /// Block until the work queued before the event has run.
    pub fn wait(&self) -> Result<()> {
        // SAFETY: a live event.
        unsafe { cudarc::driver::result::event::synchronize(self.event) }.map_err(OpsError::driver("waiting for an event"))
    }
}

impl Drop for StreamEvent {
    fn drop(&mut self) {
        // SAFETY: created by `record`, destroyed once.
        let _ = unsafe { cudarc::driver::result::event::destroy(self.event) };
    }
}

/// Page-locked host memory that a device tensor's values are copied into on torch's stream without
/// the host waiting (the running batch's token ids, read while the next step runs). Allocated by the
/// driver, not libtorch's caching host allocator, whose blocks still waited on at the process's exit
/// abort it ("driver shutting down").
pub struct HostReadback {
    ptr: *mut std::ffi::c_void,
    len: usize,
    ready: Option<StreamEvent>,
}

// SAFETY: the buffer is owned by this value alone; its copy is waited for before it is read or freed.
unsafe impl Send for HostReadback {}

impl HostReadback {
    /// Room for `len` i64 values, for device `ordinal`.
    pub fn new(ordinal: usize, len: usize) -> Result<HostReadback> {
        let gpu = Gpu::get(ordinal)?;
        gpu.context().bind_to_thread().map_err(OpsError::driver("binding the device's context"))?;
        // SAFETY: a fresh allocation of len * 8 bytes (at least one), owned and freed by this value.
        let ptr = unsafe { cudarc::driver::result::malloc_host(len.max(1) * 8, 0) }.map_err(OpsError::driver("allocating page-locked host memory"))?;
        Ok(HostReadback { ptr, len, ready: None })
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Queue the copy of `src` (contiguous i64, `len` values, on device `ordinal`) on torch's current
    /// stream, behind what is queued there, then an event to wait for.
    pub fn read_async(&mut self, ordinal: usize, src: &Tensor) -> Result<()> {
        if src.kind() != Kind::Int64 || src.numel() != self.len || !src.is_contiguous() || src.device() != Device::Cuda(ordinal) {
            return Err(OpsError::Shape(format!("a host readback of {} i64 values from cuda:{ordinal} was given a {:?} tensor of {} values on {:?}", self.len, src.kind(), src.numel(), src.device())));
        }
        self.wait()?;
        let stream = crate::graph::current_stream(ordinal).unwrap_or(std::ptr::null_mut());
        // SAFETY: `ptr` holds `len` i64 values and `src` as many on the device; the copy is waited for
        // (`wait`) before the buffer is read, reused or freed.
        unsafe {
            let dst = std::slice::from_raw_parts_mut(self.ptr as *mut i64, self.len);
            cudarc::driver::result::memcpy_dtoh_async(dst, src.data_ptr() as cudarc::driver::sys::CUdeviceptr, stream)
        }
        .map_err(OpsError::driver("queueing a copy to the host"))?;
        self.ready = Some(StreamEvent::record(ordinal)?);
        Ok(())
    }

    /// Block until the last queued copy has landed.
    pub fn wait(&mut self) -> Result<()> {
        if let Some(e) = self.ready.take() {
            e.wait()?;
        }
        Ok(())
    }

    /// The values, once the copy has landed.
    pub fn values(&mut self) -> Result<Vec<i64>> {
        self.wait()?;
        // SAFETY: `len` i64 values the landed copy wrote.
        Ok(unsafe { std::slice::from_raw_parts(self.ptr as *const i64, self.len) }.to_vec())
    }
}

impl Drop for HostReadback {
    fn drop(&mut self) {
        let _ = self.wait();
        // SAFETY: from malloc_host, freed once, no copy in flight.
        let _ = unsafe { cudarc::driver::result::free_host(self.ptr) };
    }
}
