//! The worst-axis loss of the paper (section 3.3), which trains the waypoint decoder.
//!
//! For sample b and waypoint t, with e = pred - target split into a longitudinal and a lateral part:
//! L0[b,t] = max(|e_lat| / tau_lat[b,t], |e_lng| / tau_lng[b,t]); the loss is the mean over the 20
//! waypoints and the batch. Its subgradient gives, at each (b, t), only the winning axis
//! sign(e_axis) / (tau_axis * 20 * B) along that axis's unit vector; a tie goes to the lateral axis.
//!
//! Choices the paper leaves open (docs/losses.md explains them), all in [`WorstAxisConfig`]:
//! - tolerances at every step: anchored at the RFS thresholds at 3 s and 5 s; before 3 s proportional
//!   to t with a floor (so early, nearly-exact steps do not dominate); linear from 3 s to 5 s;
//! - speed scaling by the same s(v0) as RFS;
//! - axes: `ego` (x longitudinal, y lateral) or `path` (the target's local heading, as RFS does it).
//!
//! Three implementations agree: [`worst_axis_cpu`] (f64 reference, loss and gradient),
//! [`worst_axis_tch`] (tch ops, any device, autograd), and the CUDA kernel in `kernels/worst_axis.cu`
//! used by [`worst_axis`] for CUDA tensors, whose gradient reaches tch autograd through `autograd.cpp`.

use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor};

use crate::rfs::{local_heading, speed_scale, Trajectory, HORIZONS, STEPS, TAU_LAT, TAU_LNG};
use crate::cuda::{Gpu, TensorSlice};
use crate::{OpsError, Result};
use cudarc::driver::{DeviceRepr, LaunchConfig, PushKernelArg};

/// Which axes the error is split along.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Axes {
    /// Ego frame: x longitudinal, y lateral.
    Ego,
    /// The target trajectory's local heading at each step (as RFS measures raters).
    Path,
}

/// The loss's tolerances and axes (`[loss]` of the decoder job).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct WorstAxisConfig {
    pub axes: Axes,
    /// Scale tolerances by s(v0), the RFS speed scale.
    pub speed_scaling: bool,
    /// Lateral and longitudinal tolerance at 3 s and 5 s (metres), the RFS thresholds by default.
    pub tau_lat: [f64; 2],
    pub tau_lng: [f64; 2],
    /// Before 3 s the tolerance is tau_3s * max(t / 3 s, floor).
    pub floor: f64,
    /// Per-dataset rescaling of every tolerance (the paper's "per-dataset scaling").
    pub scale: f64,
}

impl Default for WorstAxisConfig {
    fn default() -> Self {
        WorstAxisConfig { axes: Axes::Ego, speed_scaling: true, tau_lat: TAU_LAT, tau_lng: TAU_LNG, floor: 0.25, scale: 1.0 }
    }
}

/// Tolerances at the 20 steps before speed scaling: (lateral, longitudinal).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TauTable {
    pub lat: [f64; STEPS],
    pub lng: [f64; STEPS],
}

impl WorstAxisConfig {
    /// Check the values, naming the key under `prefix` (e.g. "loss").
    pub fn validate(&self, prefix: &str) -> std::result::Result<(), (String, String)> {
        let pos = |k: &str, v: f64| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err((format!("{prefix}.{k}"), format!("{v}: expected a finite number > 0")))
            }
        };
        pos("tau_lat[0]", self.tau_lat[0])?;
        pos("tau_lat[1]", self.tau_lat[1])?;
        pos("tau_lng[0]", self.tau_lng[0])?;
        pos("tau_lng[1]", self.tau_lng[1])?;
        pos("scale", self.scale)?;
        if !(self.floor > 0.0 && self.floor <= 1.0) {
            return Err((format!("{prefix}.floor"), format!("{}: expected a number in (0, 1]", self.floor)));
        }
        Ok(())
    }

    pub fn tau_table(&self) -> TauTable {
        let at = |anchors: [f64; 2], k: usize| -> f64 {
            let t = (k + 1) as f64 / 4.0;
            let tau = if k <= HORIZONS[0] {
                anchors[0] * (t / 3.0).max(self.floor)
            } else {
                anchors[0] + (anchors[1] - anchors[0]) * (t - 3.0) / 2.0
            };
            tau * self.scale
        };
        TauTable { lat: std::array::from_fn(|k| at(self.tau_lat, k)), lng: std::array::from_fn(|k| at(self.tau_lng, k)) }
    }
}

/// Unit (longitudinal, lateral) vectors of the error at each step of `target`.
fn axes_of(axes: Axes, target: &Trajectory) -> [([f64; 2], [f64; 2]); STEPS] {
    match axes {
        Axes::Ego => [([1.0, 0.0], [0.0, 1.0]); STEPS],
        Axes::Path => local_heading(target).map(|u| (u, [-u[1], u[0]])),
    }
}

/// The f64 reference: loss and its gradient with respect to `pred`.
pub fn worst_axis_cpu(cfg: &WorstAxisConfig, pred: &[Trajectory], target: &[Trajectory], init_speed: &[f64]) -> (f64, Vec<Trajectory>) {
    assert!(pred.len() == target.len() && pred.len() == init_speed.len(), "batch sizes differ");
    let tau = cfg.tau_table();
    let b = pred.len();
    let norm = (STEPS * b) as f64;
    let mut loss = 0.0;
    let mut grad = vec![[[0.0; 2]; STEPS]; b];
    for i in 0..b {
        let s = if cfg.speed_scaling { speed_scale(init_speed[i]) } else { 1.0 };
        let ax = axes_of(cfg.axes, &target[i]);
        for t in 0..STEPS {
            let e = [pred[i][t][0] - target[i][t][0], pred[i][t][1] - target[i][t][1]];
            let (u_lng, u_lat) = ax[t];
            let e_lng = e[0] * u_lng[0] + e[1] * u_lng[1];
            let e_lat = e[0] * u_lat[0] + e[1] * u_lat[1];
            let (tl, tg) = (tau.lat[t] * s, tau.lng[t] * s);
            let (r_lat, r_lng) = (e_lat.abs() / tl, e_lng.abs() / tg);
            let (r, sign, tau_w, u) = if r_lat >= r_lng { (r_lat, sign0(e_lat), tl, u_lat) } else { (r_lng, sign0(e_lng), tg, u_lng) };
            loss += r;
            let g = sign / (tau_w * norm);
            grad[i][t] = [g * u[0], g * u[1]];
        }
    }
    (loss / norm, grad)
}

/// sign with sign(0) = 0: the subgradient of |x| that torch uses.
fn sign0(x: f64) -> f64 {
    if x > 0.0 {
        1.0
    } else if x < 0.0 {
        -1.0
    } else {
        0.0
    }
}

pub(crate) fn check_shapes(pred: &Tensor, target: &Tensor, init_speed: &Tensor) -> Result<i64> {
    let size = pred.size();
    if size.len() != 3 || size[1] != STEPS as i64 || size[2] != 2 {
        return Err(OpsError::Tensor { name: "pred", expected: "[B, 20, 2]".into(), found: format!("{size:?}") });
    }
    if target.size() != size {
        return Err(OpsError::Tensor { name: "target", expected: format!("{size:?} like pred"), found: format!("{:?}", target.size()) });
    }
    if init_speed.size() != [size[0]] {
        return Err(OpsError::Tensor { name: "init_speed", expected: format!("[{}]", size[0]), found: format!("{:?}", init_speed.size()) });
    }
    for (name, t) in [("target", target), ("init_speed", init_speed)] {
        if t.kind() != pred.kind() || t.device() != pred.device() {
            return Err(OpsError::Tensor {
                name,
                expected: format!("{:?} on {:?} like pred", pred.kind(), pred.device()),
                found: format!("{:?} on {:?}", t.kind(), t.device()),
            });
        }
    }
    if !matches!(pred.kind(), Kind::Float | Kind::Double) {
        return Err(OpsError::Tensor { name: "pred", expected: "f32 or f64".into(), found: format!("{:?}", pred.kind()) });
    }
    Ok(size[0])
}

/// Speed scale s(v0) of each sample as a tensor op ([B] -> [B]).
fn speed_scale_tch(v0: &Tensor) -> Result<Tensor> {
    use crate::rfs::{SCALE_MAX, SCALE_MIN, SPEED_HI, SPEED_LO};
    Ok(((v0 - SPEED_LO) * ((SCALE_MAX - SCALE_MIN) / (SPEED_HI - SPEED_LO)) + SCALE_MIN).f_clamp(SCALE_MIN, SCALE_MAX)?)
}

/// Unit longitudinal vectors [B, 20, 2] of `target`'s local heading, with the exact-zero carry.
pub fn local_heading_tch(target: &Tensor) -> Result<Tensor> {
    let zero = target.f_narrow(1, 0, 1)?.f_zeros_like()?;
    let prev = Tensor::f_cat(&[&zero, &target.f_narrow(1, 0, STEPS as i64 - 1)?], 1)?;
    let d = target - prev; // [B, 20, 2]
    let mut carried: Vec<Tensor> = Vec::with_capacity(STEPS);
    let mut last = Tensor::f_from_slice(&[1.0f64, 0.0])?.f_to_kind(target.kind())?.f_to_device(target.device())?.f_expand([d.size()[0], 2], false)?;
    for t in 0..STEPS as i64 {
        let dt = d.f_select(1, t)?;
        let zero_len = dt.f_square()?.f_sum_dim_intlist([-1i64].as_slice(), true, None)?.f_eq(0.0)?;
        last = last.f_where_self(&zero_len, &dt)?;
        carried.push(last.shallow_clone());
    }
    let d = Tensor::f_stack(&carried, 1)?;
    let n = d.f_square()?.f_sum_dim_intlist([-1i64].as_slice(), true, None)?.f_sqrt()?;
    Ok(d / n)
}

/// The tch composite: runs on any device, differentiable by autograd. pred, target [B, 20, 2],
/// init_speed [B], all f32 or all f64.
pub fn worst_axis_tch(cfg: &WorstAxisConfig, pred: &Tensor, target: &Tensor, init_speed: &Tensor) -> Result<Tensor> {
    check_shapes(pred, target, init_speed)?;
    let tau = cfg.tau_table();
    let opts = (pred.kind(), pred.device());
    let s = if cfg.speed_scaling { speed_scale_tch(init_speed)? } else { init_speed.f_ones_like()? }.f_unsqueeze(1)?;
    let tau_lat = Tensor::f_from_slice(&tau.lat)?.f_to_kind(opts.0)?.f_to_device(opts.1)?.f_unsqueeze(0)? * &s;
    let tau_lng = Tensor::f_from_slice(&tau.lng)?.f_to_kind(opts.0)?.f_to_device(opts.1)?.f_unsqueeze(0)? * &s;
    let e = pred - target;
    let (e_lng, e_lat) = match cfg.axes {
        Axes::Ego => (e.f_select(2, 0)?, e.f_select(2, 1)?),
        Axes::Path => {
            let u = local_heading_tch(&target.f_detach()?)?;
            let (ux, uy) = (u.f_select(2, 0)?, u.f_select(2, 1)?);
            let (ex, ey) = (e.f_select(2, 0)?, e.f_select(2, 1)?);
            (&ex * &ux + &ey * &uy, &ey * &ux - &ex * &uy)
        }
    };
    let r_lat = e_lat.f_abs()? / tau_lat;
    let r_lng = e_lng.f_abs()? / tau_lng;
    // where() rather than maximum(): a tie sends the whole gradient to the lateral axis.
    let l0 = r_lat.f_where_self(&r_lat.f_ge_tensor(&r_lng)?, &r_lng)?;
    Ok(l0.f_mean(pred.kind())?)
}

/// The loss for any device: the CUDA kernel for CUDA tensors, the tch composite elsewhere.
pub fn worst_axis(cfg: &WorstAxisConfig, pred: &Tensor, target: &Tensor, init_speed: &Tensor) -> Result<Tensor> {
    match pred.device() {
        Device::Cuda(_) => worst_axis_cuda(cfg, pred, target, init_speed),
        _ => worst_axis_tch(cfg, pred, target, init_speed),
    }
}

/// Trajectories as a [B, 20, 2] tensor of `kind`.
pub fn trajectories_to_tensor(t: &[Trajectory], kind: Kind) -> Result<Tensor> {
    let flat: Vec<f64> = t.iter().flatten().flatten().copied().collect();
    Ok(Tensor::f_from_slice(&flat)?.f_reshape([t.len() as i64, STEPS as i64, 2])?.f_to_kind(kind)?)
}

/// A [B, 20, 2] tensor back to trajectories (f64).
pub fn tensor_to_trajectories(t: &Tensor) -> Result<Vec<Trajectory>> {
    let v = Vec::<f64>::try_from(t.f_to_device(Device::Cpu)?.f_to_kind(Kind::Double)?.f_flatten(0, -1)?)?;
    Ok(v.chunks_exact(2 * STEPS).map(|c| std::array::from_fn(|k| [c[2 * k], c[2 * k + 1]])).collect())
}

// The CUDA launcher (kernels/worst_axis.cu), beside the reference above.

/// Tolerances as the kernel's `struct Tau`.
#[repr(C)]
#[derive(Clone, Copy)]
struct TauArg {
    lat: [f64; STEPS],
    lng: [f64; STEPS],
}

// SAFETY: plain old data with the layout of the kernel's struct Tau.
unsafe impl DeviceRepr for TauArg {}

static POINTS_PER_THREAD: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(2);

/// Waypoints each thread of the f32 kernel takes per iteration: 2 (`worst_axis_f32_x2`, the default:
/// one 16-byte access per array for two points) or 1 (`worst_axis_f32`, the comparison). f64 takes 1.
pub fn set_points_per_thread(n: usize) {
    POINTS_PER_THREAD.store(if n >= 2 { 2 } else { 1 }, std::sync::atomic::Ordering::Relaxed);
}

/// [`set_points_per_thread`]'s current value.
pub fn points_per_thread() -> usize {
    POINTS_PER_THREAD.load(std::sync::atomic::Ordering::Relaxed)
}

/// Loss and gradient in one launch of `worst_axis_f32`/`_f32_x2`/`_f64`; the gradient reaches autograd
/// through [`crate::kernels::attach_grad`] (in backward one more launch, which scales it in place by the
/// upstream scalar and returns at once when that is 1).
pub fn worst_axis_cuda(cfg: &WorstAxisConfig, pred: &Tensor, target: &Tensor, init_speed: &Tensor) -> Result<Tensor> {
    let (loss, grad) = worst_axis_cuda_raw(cfg, pred, target, init_speed)?;
    if pred.requires_grad() {
        crate::kernels::attach_grad(pred, &loss, &grad)
    } else {
        Ok(loss)
    }
}

/// The kernel alone: (loss as a 0-dim tensor, d loss / d pred).
pub fn worst_axis_cuda_raw(cfg: &WorstAxisConfig, pred: &Tensor, target: &Tensor, init_speed: &Tensor) -> Result<(Tensor, Tensor)> {
    let b = check_shapes(pred, target, init_speed)?;
    let Device::Cuda(ordinal) = pred.device() else {
        return Err(OpsError::Tensor { name: "pred", expected: "a CUDA tensor".into(), found: format!("{:?}", pred.device()) });
    };
    let gpu = Gpu::get(ordinal)?;
    let kind = pred.kind();
    let per = if kind == Kind::Float { points_per_thread() } else { 1 };
    let function = match (kind, per) {
        (Kind::Float, 2) => "worst_axis_f32_x2",
        (Kind::Float, _) => "worst_axis_f32",
        _ => "worst_axis_f64",
    };
    let f = gpu.function("worst_axis", function)?;
    let (pred_c, target_c, v0_c) = (pred.f_detach()?.f_contiguous()?, target.f_detach()?.f_contiguous()?, init_speed.f_detach()?.f_contiguous()?);
    let n = b as usize * STEPS;
    let grid = crate::kernels::grid_for(&gpu, &f, n / per)?;
    let grad = pred_c.f_empty_like()?;
    let loss = Tensor::f_empty([], (kind, pred.device()))?;
    let partials = Tensor::f_empty([grid as i64], (Kind::Double, pred.device()))?;
    let tau = cfg.tau_table();
    let tau = TauArg { lat: tau.lat, lng: tau.lng };
    let (path, speed) = (i32::from(cfg.axes == Axes::Path), i32::from(cfg.speed_scaling));
    crate::kernels::with_ticket(ordinal, |ticket| {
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
        let cfg = LaunchConfig { grid_dim: (grid, 1, 1), block_dim: (crate::kernels::THREADS, 1, 1), shared_mem_bytes: 0 };
        // SAFETY: arguments match the kernel's signature; every buffer is a live tensor of the
        // right size and kind on this device, ordered by torch's stream.
        unsafe { launch.launch(cfg) }.map_err(OpsError::driver("launching worst_axis"))?;
        Ok(())
    })?;
    Ok((loss, grad))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Deterministic pseudo-random numbers (no extra crate): SplitMix64 in [-1, 1).
    pub(crate) struct Rng(u64);
    impl Rng {
        pub(crate) fn new(seed: u64) -> Rng {
            Rng(seed)
        }
        pub(crate) fn next(&mut self) -> f64 {
            self.0 = self.0.wrapping_add(0x9E3779B97F4A7C15);
            let mut z = self.0;
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58476D1CE4E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D049BB133111EB);
            z ^= z >> 31;
            (z >> 11) as f64 / (1u64 << 52) as f64 - 1.0
        }
    }

    pub(crate) fn batch(rng: &mut Rng, b: usize) -> (Vec<Trajectory>, Vec<Trajectory>, Vec<f64>) {
        let mut pred = Vec::new();
        let mut target = Vec::new();
        let mut v0 = Vec::new();
        for i in 0..b {
            let speed = 6.0 * (rng.next() + 1.0);
            let curve = 0.05 * rng.next();
            let mut tgt = [[0.0; 2]; STEPS];
            let (mut x, mut y, mut h) = (0.0, 0.0, 0.0f64);
            #[allow(clippy::needless_range_loop)] // t is also the time step
            for t in 0..STEPS {
                // Every 5th sample stands still for its first steps: exercises the zero carry.
                let v = if i % 5 == 0 && t < 4 { 0.0 } else { speed * 0.25 };
                h += curve;
                x += v * h.cos();
                y += v * h.sin();
                tgt[t] = [x, y];
            }
            let p = tgt.map(|[x, y]| [x + 2.0 * rng.next(), y + 0.8 * rng.next()]);
            pred.push(p);
            target.push(tgt);
            v0.push(speed);
        }
        (pred, target, v0)
    }

    fn all_configs() -> Vec<WorstAxisConfig> {
        let mut v = Vec::new();
        for axes in [Axes::Ego, Axes::Path] {
            for speed_scaling in [true, false] {
                v.push(WorstAxisConfig { axes, speed_scaling, ..Default::default() });
            }
        }
        v.push(WorstAxisConfig { floor: 1.0, scale: 0.5, tau_lat: [0.7, 1.1], ..Default::default() });
        v
    }

    #[test]
    fn tau_schedule_hits_the_rfs_anchors() {
        let tau = WorstAxisConfig::default().tau_table();
        assert_eq!((tau.lat[11], tau.lng[11]), (1.0, 4.0));
        assert!((tau.lat[19] - 1.8).abs() < 1e-15 && (tau.lng[19] - 7.2).abs() < 1e-15);
        assert_eq!(tau.lat[0], 0.25); // floor: 0.25 s / 3 s < 0.25
        assert!((tau.lat[5] - 0.5).abs() < 1e-15); // 1.5 s: proportional
        assert!(tau.lat.windows(2).all(|w| w[0] <= w[1]));
    }

    #[test]
    fn tch_matches_reference_in_f64_and_f32() {
        let mut rng = Rng::new(7);
        let (pred, target, v0) = batch(&mut rng, 64);
        // The f32 path is compared with the reference on the same f32-rounded inputs.
        let round = |t: &[Trajectory]| -> Vec<Trajectory> { t.iter().map(|t| t.map(|p| p.map(|v| v as f32 as f64))).collect() };
        let (pred32, target32) = (round(&pred), round(&target));
        let v0_32: Vec<f64> = v0.iter().map(|v| *v as f32 as f64).collect();
        for cfg in all_configs() {
            for (kind, tol) in [(Kind::Double, 1e-9), (Kind::Float, 1e-5)] {
                let (pred, target, v0) = if kind == Kind::Float { (&pred32, &target32, &v0_32) } else { (&pred, &target, &v0) };
                let (want, want_grad) = worst_axis_cpu(&cfg, pred, target, v0);
                let p = trajectories_to_tensor(pred, kind).unwrap().set_requires_grad(true);
                let t = trajectories_to_tensor(target, kind).unwrap();
                let v = Tensor::from_slice(v0).to_kind(kind);
                let loss = worst_axis_tch(&cfg, &p, &t, &v).unwrap();
                let got = loss.double_value(&[]);
                assert!((got - want).abs() <= tol * want.abs(), "{cfg:?} {kind:?}: {got} vs {want}");
                loss.backward();
                let g = tensor_to_trajectories(&p.grad()).unwrap();
                let gmax = want_grad.iter().flatten().flatten().fold(0.0f64, |m, v| m.max(v.abs()));
                for (a, b) in g.iter().flatten().flatten().zip(want_grad.iter().flatten().flatten()) {
                    assert!((a - b).abs() <= tol * gmax, "{cfg:?} {kind:?}: grad {a} vs {b}");
                }
            }
        }
    }

    #[test]
    fn gradient_matches_finite_differences() {
        let mut rng = Rng::new(11);
        let (pred, target, v0) = batch(&mut rng, 6);
        for cfg in all_configs() {
            let (_, grad) = worst_axis_cpu(&cfg, &pred, &target, &v0);
            let h = 1e-7;
            for i in 0..pred.len() {
                for t in 0..STEPS {
                    for c in 0..2 {
                        let mut plus = pred.clone();
                        let mut minus = pred.clone();
                        plus[i][t][c] += h;
                        minus[i][t][c] -= h;
                        let fd = (worst_axis_cpu(&cfg, &plus, &target, &v0).0 - worst_axis_cpu(&cfg, &minus, &target, &v0).0) / (2.0 * h);
                        // Random points are almost surely away from ties and kinks.
                        assert!((fd - grad[i][t][c]).abs() < 1e-6 * (1.0 + grad[i][t][c].abs()), "{cfg:?} [{i},{t},{c}]: fd {fd} vs {}", grad[i][t][c]);
                    }
                }
            }
        }
    }

    #[test]
    fn ties_go_to_the_lateral_axis() {
        let cfg = WorstAxisConfig { speed_scaling: false, ..Default::default() };
        let tau = cfg.tau_table();
        let target = [[[0.0; 2]; STEPS]];
        // |e_lng| / tau_lng == |e_lat| / tau_lat exactly at every step (powers of two keep it exact).
        let pred = [std::array::from_fn(|t| [tau.lng[t] * 0.5, tau.lat[t] * 0.5])];
        let (_, g) = worst_axis_cpu(&cfg, &pred, &target, &[0.0]);
        assert!(g[0].iter().all(|[gx, gy]| *gx == 0.0 && *gy > 0.0), "{g:?}");
        let p = trajectories_to_tensor(&pred, Kind::Double).unwrap().set_requires_grad(true);
        let loss = worst_axis_tch(&cfg, &p, &trajectories_to_tensor(&target, Kind::Double).unwrap(), &Tensor::from_slice(&[0.0f64])).unwrap();
        loss.backward();
        let gt = tensor_to_trajectories(&p.grad()).unwrap();
        for (a, b) in gt[0].iter().flatten().zip(g[0].iter().flatten()) {
            assert!((a - b).abs() <= 1e-15 * b.abs(), "{a} vs {b}");
        }
    }

    #[test]
    fn shape_errors_name_the_tensor() {
        let cfg = WorstAxisConfig::default();
        let p = Tensor::zeros([4, 19, 2], (Kind::Float, Device::Cpu));
        let e = worst_axis_tch(&cfg, &p, &p, &Tensor::zeros([4], (Kind::Float, Device::Cpu))).unwrap_err().to_string();
        assert!(e.contains("pred") && e.contains("[B, 20, 2]"), "{e}");
    }
}
