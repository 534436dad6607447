//! Launchers of our CUDA kernels (kernels/*.cu) on tch tensors: the worst-axis loss and RFS.

use std::collections::HashMap;
use std::ffi::c_char;
use std::sync::{Mutex, OnceLock};

use cudarc::driver::{DeviceRepr, LaunchConfig, PushKernelArg};
use tch::{Device, Kind, Tensor};

use crate::cuda::{Gpu, TensorSlice};
use crate::rfs::{RfsFrame, RfsScore, RATERS, STEPS};
use crate::worst_axis::{Axes, WorstAxisConfig};
use crate::{OpsError, Result};

extern "C" {
    fn ogd_attach_grad(
        input: *mut torch_sys::C_tensor,
        value: *mut torch_sys::C_tensor,
        grad: *mut torch_sys::C_tensor,
        error: *mut *mut c_char,
    ) -> *mut torch_sys::C_tensor;
    fn free(ptr: *mut std::ffi::c_void);
}

/// A tensor equal to `value` whose backward hands `input` the gradient `grad * grad_output`
/// (csrc/autograd.cpp): how a kernel that computes its own gradient joins tch autograd.
pub fn attach_grad(input: &Tensor, value: &Tensor, grad: &Tensor) -> Result<Tensor> {
    let mut error: *mut c_char = std::ptr::null_mut();
    // SAFETY: the three pointers are live tch tensors (at::Tensor*); the shim only reads them and
    // returns a new heap tensor, or null with a malloc'ed message.
    let out = unsafe { ogd_attach_grad(input.as_ptr() as *mut _, value.as_ptr() as *mut _, grad.as_ptr() as *mut _, &mut error) };
    if out.is_null() {
        // SAFETY: on failure `error` is a NUL-terminated string from strdup.
        let msg = unsafe {
            let m = std::ffi::CStr::from_ptr(error).to_string_lossy().into_owned();
            free(error.cast());
            m
        };
        return Err(OpsError::Torch(tch::TchError::Torch(msg)));
    }
    // SAFETY: `out` is a new at::Tensor* we now own.
    Ok(unsafe { Tensor::from_ptr(out) })
}

/// Tolerances as the kernel's `struct Tau`.
#[repr(C)]
#[derive(Clone, Copy)]
struct TauArg {
    lat: [f64; STEPS],
    lng: [f64; STEPS],
}

// SAFETY: plain old data with the layout of the kernel's struct Tau.
unsafe impl DeviceRepr for TauArg {}

const THREADS: u32 = 256;

/// Blocks for `n` elements: enough to fill the device, few enough that the per-block partial sums
/// stay small.
fn grid_for(gpu: &Gpu, n: usize) -> Result<u32> {
    let sms = gpu
        .context()
        .attribute(cudarc::driver::sys::CUdevice_attribute::CU_DEVICE_ATTRIBUTE_MULTIPROCESSOR_COUNT)
        .map_err(OpsError::driver("reading the multiprocessor count"))? as usize;
    Ok(n.div_ceil(THREADS as usize).clamp(1, sms.max(1) * 8) as u32)
}

/// The reduction ticket of each device: zeroed once; the kernel's last block resets it.
fn with_ticket<R>(ordinal: usize, f: impl FnOnce(&Tensor) -> Result<R>) -> Result<R> {
    static TICKETS: OnceLock<Mutex<HashMap<usize, Tensor>>> = OnceLock::new();
    let mut map = TICKETS.get_or_init(Default::default).lock().expect("ticket table poisoned");
    if let std::collections::hash_map::Entry::Vacant(e) = map.entry(ordinal) {
        e.insert(Tensor::f_zeros([1], (Kind::Int, Device::Cuda(ordinal)))?);
    }
    f(&map[&ordinal])
}

/// Loss and gradient in one launch of `worst_axis_f32`/`_f64`; the gradient reaches autograd
/// through [`attach_grad`] (one more kernel in backward: the gradient times the upstream scalar).
pub fn worst_axis_cuda(cfg: &WorstAxisConfig, pred: &Tensor, target: &Tensor, init_speed: &Tensor) -> Result<Tensor> {
    let (loss, grad) = worst_axis_cuda_raw(cfg, pred, target, init_speed)?;
    if pred.requires_grad() {
        attach_grad(pred, &loss, &grad)
    } else {
        Ok(loss)
    }
}

/// The kernel alone: (loss as a 0-dim tensor, d loss / d pred).
pub fn worst_axis_cuda_raw(cfg: &WorstAxisConfig, pred: &Tensor, target: &Tensor, init_speed: &Tensor) -> Result<(Tensor, Tensor)> {
    let b = crate::worst_axis::check_shapes(pred, target, init_speed)?;
    let Device::Cuda(ordinal) = pred.device() else {
        return Err(OpsError::Tensor { name: "pred", expected: "a CUDA tensor".into(), found: format!("{:?}", pred.device()) });
    };
    let gpu = Gpu::get(ordinal)?;
    let kind = pred.kind();
    let function = if kind == Kind::Float { "worst_axis_f32" } else { "worst_axis_f64" };
    let f = gpu.function("worst_axis", function)?;
    let (pred_c, target_c, v0_c) = (pred.f_detach()?.f_contiguous()?, target.f_detach()?.f_contiguous()?, init_speed.f_detach()?.f_contiguous()?);
    let n = b as usize * STEPS;
    let grid = grid_for(&gpu, n)?;
    let grad = pred_c.f_empty_like()?;
    let loss = Tensor::f_empty([], (kind, pred.device()))?;
    let partials = Tensor::f_empty([grid as i64], (Kind::Double, pred.device()))?;
    let tau = cfg.tau_table();
    let tau = TauArg { lat: tau.lat, lng: tau.lng };
    let (path, speed) = (i32::from(cfg.axes == Axes::Path), i32::from(cfg.speed_scaling));
    with_ticket(ordinal, |ticket| {
        // Data tensors in the loss's dtype (checked), then the f64 partials and the ticket.
        fn ptrs<T: tch::kind::Element>(gpu: &Gpu, data: [(&'static str, &Tensor); 5], partials: &Tensor, ticket: &Tensor) -> Result<Vec<u64>> {
            let mut v = Vec::with_capacity(7);
            for (name, t) in &data[..4] {
                v.push(TensorSlice::<T>::new(gpu, name, t)?.ptr());
            }
            v.push(TensorSlice::<f64>::new(gpu, "partials", partials)?.ptr());
            v.push(TensorSlice::<i32>::new(gpu, "ticket", ticket)?.ptr());
            v.push(TensorSlice::<T>::new(gpu, data[4].0, data[4].1)?.ptr());
            Ok(v)
        }
        let data = [("pred", &pred_c), ("target", &target_c), ("init_speed", &v0_c), ("grad", &grad), ("loss", &loss)];
        let ptrs = match kind {
            Kind::Float => ptrs::<f32>(&gpu, data, &partials, ticket)?,
            _ => ptrs::<f64>(&gpu, data, &partials, ticket)?,
        };
        let mut launch = gpu.stream().launch_builder(&f);
        for p in &ptrs {
            launch.arg(p);
        }
        launch.arg(&b).arg(&tau).arg(&path).arg(&speed);
        let cfg = LaunchConfig { grid_dim: (grid, 1, 1), block_dim: (THREADS, 1, 1), shared_mem_bytes: 0 };
        // SAFETY: arguments match the kernel's signature; every buffer is a live tensor of the
        // right size and kind on this device, ordered by torch's stream.
        unsafe { launch.launch(cfg) }.map_err(OpsError::driver("launching worst_axis"))?;
        Ok(())
    })?;
    Ok((loss, grad))
}

/// RFS of many frames on the GPU (one thread per frame). Candidates are padded to the largest count
/// with weight 0; the padded entries are dropped from the result.
pub fn rfs_batch_cuda(frames: &[RfsFrame], ordinal: usize) -> Result<Vec<RfsScore>> {
    if frames.is_empty() {
        return Ok(Vec::new());
    }
    let gpu = Gpu::get(ordinal)?;
    let f = gpu.function("rfs", "rfs_f64")?;
    let nf = frames.len();
    let ni = frames.iter().map(|fr| fr.candidates.len()).max().unwrap_or(1);
    let mut cand = vec![0.0f64; nf * ni * STEPS * 2];
    let mut prob = vec![0.0f64; nf * ni];
    let mut raters = vec![0.0f64; nf * RATERS * STEPS * 2];
    let mut labels = vec![0.0f64; nf * RATERS];
    let mut v0 = vec![0.0f64; nf];
    for (k, fr) in frames.iter().enumerate() {
        for (i, c) in fr.candidates.iter().enumerate() {
            let o = (k * ni + i) * STEPS * 2;
            cand[o..o + STEPS * 2].copy_from_slice(c.as_flattened());
            prob[k * ni + i] = fr.probs[i];
        }
        for p in 0..RATERS {
            let o = (k * RATERS + p) * STEPS * 2;
            raters[o..o + STEPS * 2].copy_from_slice(fr.raters.traj[p].as_flattened());
            labels[k * RATERS + p] = fr.raters.labels[p];
        }
        v0[k] = fr.init_speed;
    }
    let dev = Device::Cuda(ordinal);
    let up = |v: &[f64]| -> Result<Tensor> { Ok(Tensor::f_from_slice(v)?.f_to_device(dev)?) };
    let (cand_t, prob_t, raters_t, labels_t, v0_t) = (up(&cand)?, up(&prob)?, up(&raters)?, up(&labels)?, up(&v0)?);
    let score_t = Tensor::f_empty([(nf * ni) as i64], (Kind::Double, dev))?;
    let inside_t = Tensor::f_empty([(nf * ni) as i64], (Kind::Uint8, dev))?;
    let rfs_t = Tensor::f_empty([nf as i64], (Kind::Double, dev))?;
    {
        let ptrs = [
            TensorSlice::<f64>::new(&gpu, "candidates", &cand_t)?.ptr(),
            TensorSlice::<f64>::new(&gpu, "probs", &prob_t)?.ptr(),
            TensorSlice::<f64>::new(&gpu, "raters", &raters_t)?.ptr(),
            TensorSlice::<f64>::new(&gpu, "labels", &labels_t)?.ptr(),
            TensorSlice::<f64>::new(&gpu, "init_speed", &v0_t)?.ptr(),
            TensorSlice::<f64>::new(&gpu, "score", &score_t)?.ptr(),
            TensorSlice::<u8>::new(&gpu, "inside", &inside_t)?.ptr(),
            TensorSlice::<f64>::new(&gpu, "rfs", &rfs_t)?.ptr(),
        ];
        let (frames_arg, cands_arg) = (nf as i64, ni as i32);
        let mut launch = gpu.stream().launch_builder(&f);
        for p in &ptrs {
            launch.arg(p);
        }
        launch.arg(&frames_arg).arg(&cands_arg);
        let grid = grid_for(&gpu, nf)?;
        let cfg = LaunchConfig { grid_dim: (grid, 1, 1), block_dim: (THREADS, 1, 1), shared_mem_bytes: 0 };
        // SAFETY: arguments match rfs_f64; buffers are live tensors sized as the kernel indexes them.
        unsafe { launch.launch(cfg) }.map_err(OpsError::driver("launching rfs_f64"))?;
    }
    let score = Vec::<f64>::try_from(score_t.f_to_device(Device::Cpu)?)?;
    let inside = Vec::<u8>::try_from(inside_t.f_to_device(Device::Cpu)?)?;
    let rfs = Vec::<f64>::try_from(rfs_t.f_to_device(Device::Cpu)?)?;
    Ok(frames
        .iter()
        .enumerate()
        .map(|(k, fr)| {
            let n = fr.candidates.len();
            RfsScore {
                rfs: rfs[k],
                per_candidate: score[k * ni..k * ni + n].to_vec(),
                inside: inside[k * ni..k * ni + n].iter().map(|&b| b != 0).collect(),
            }
        })
        .collect())
}

/// [`crate::rng::keep_mask`] on device `ordinal`: one launch of `keyed_keep_mask` into a Bool tensor.
pub fn keep_mask_cuda(key: crate::rng::Key, start: i64, n: i64, p: f32, ordinal: usize) -> Result<Tensor> {
    let gpu = Gpu::get(ordinal)?;
    let f = gpu.function("keyed", "keyed_keep_mask")?;
    let keep = Tensor::f_empty([n], (Kind::Bool, Device::Cuda(ordinal)))?;
    if n == 0 {
        return Ok(keep);
    }
    let ptr = TensorSlice::<bool>::new(&gpu, "keep", &keep)?.ptr();
    let (k0, k1) = (key.0 as u32, (key.0 >> 32) as u32);
    let (lo, hi) = (crate::rng::UNIT_LO as f32, crate::rng::UNIT_HI as f32);
    let mut launch = gpu.stream().launch_builder(&f);
    launch.arg(&ptr).arg(&start).arg(&n).arg(&k0).arg(&k1).arg(&p).arg(&lo).arg(&hi);
    let cfg = LaunchConfig { grid_dim: (grid_for(&gpu, n as usize)?, 1, 1), block_dim: (THREADS, 1, 1), shared_mem_bytes: 0 };
    // SAFETY: arguments match keyed_keep_mask; `keep` holds n bytes on this device, alive past the
    // launch's queueing on torch's stream (the caller owns the returned tensor).
    unsafe { launch.launch(cfg) }.map_err(OpsError::driver("launching keyed_keep_mask"))?;
    Ok(keep)
}
