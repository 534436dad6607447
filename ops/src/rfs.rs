//! The Waymo Rater Feedback Score, exactly as the official metric computes it (f64 on the CPU), and ADE.
//!
//! Steps follow `shared/specs/rfs-and-losses.md`: the rater set is padded or truncated to three, each
//! rater trajectory to 20 points; the local heading of each rater at each step, with the exact-zero
//! carry; speed-scaled thresholds at 3 s and 5 s; per horizon the best rater's score, then the mean of
//! the two horizons; the floor of 4 only outside every trust region; candidates weighted by their
//! probability. [`RaterSet`] holds steps 1 and 2 so the CUDA kernel can take the same padded arrays.

use thiserror::Error;

// The metric's constants live in `crate::metric` (a leaf, which the kernels' compiler reads too).
pub use crate::metric::*;

pub type Trajectory = [[f64; 2]; STEPS];

/// What is wrong with a frame, by field (the caller adds the frame id).
#[derive(Debug, Clone, PartialEq, Error)]
pub enum FrameError {
    #[error("field `{field}`: {message}")]
    Field { field: &'static str, message: String },
}

fn field_err(field: &'static str, message: impl Into<String>) -> FrameError {
    FrameError::Field { field, message: message.into() }
}

/// The speed scale of the thresholds: clip(0.5 + 0.5 (v0 - 1.4) / (11 - 1.4), 0.5, 1).
pub fn speed_scale(v0: f64) -> f64 {
    (SCALE_MIN + (SCALE_MAX - SCALE_MIN) * (v0 - SPEED_LO) / (SPEED_HI - SPEED_LO)).clamp(SCALE_MIN, SCALE_MAX)
}

/// Unit longitudinal direction of `traj` at each step: the displacement into the waypoint from the
/// previous one (from the origin at step 0); an exactly-zero displacement takes the previous step's
/// direction, and (1, 0) at step 0.
pub fn local_heading(traj: &Trajectory) -> [[f64; 2]; STEPS] {
    let mut u = [[0.0; 2]; STEPS];
    let mut prev = [0.0, 0.0];
    let mut d_prev = [1.0, 0.0];
    for t in 0..STEPS {
        let d = [traj[t][0] - prev[0], traj[t][1] - prev[1]];
        let n = (d[0] * d[0] + d[1] * d[1]).sqrt();
        let d = if n == 0.0 { d_prev } else { d };
        let n = (d[0] * d[0] + d[1] * d[1]).sqrt();
        u[t] = [d[0] / n, d[1] / n];
        d_prev = d;
        prev = traj[t];
    }
    u
}

/// Steps 1 and 2: exactly three raters of 20 points with labels and local headings.
#[derive(Debug, Clone, PartialEq)]
pub struct RaterSet {
    pub traj: [Trajectory; RATERS],
    pub labels: [f64; RATERS],
    pub heading: [[[f64; 2]; STEPS]; RATERS],
}

impl RaterSet {
    /// Keep the first three raters in file order, repeating the last to make three; truncate or pad
    /// each trajectory to 20 points by repeating its last point. Unrated input is an error.
    pub fn new(raters: &[Vec<[f64; 2]>], labels: &[f64]) -> Result<RaterSet, FrameError> {
        if raters.is_empty() {
            return Err(field_err("rater_trajectories", "no rater trajectories: the frame is not rated"));
        }
        if labels.len() != raters.len() {
            return Err(field_err(
                "rater_labels",
                format!("{} labels for {} rater trajectories", labels.len(), raters.len()),
            ));
        }
        for (p, &l) in labels.iter().enumerate() {
            if !(0.0..=10.0).contains(&l) {
                return Err(field_err("rater_labels", format!("label {p} is {l}: expected a score in [0, 10] (-1 means unrated)")));
            }
        }
        let mut traj = [[[0.0; 2]; STEPS]; RATERS];
        let mut lab = [0.0; RATERS];
        for r in 0..RATERS {
            let p = r.min(raters.len() - 1);
            let src = &raters[p];
            if src.is_empty() {
                return Err(field_err("rater_trajectories", format!("rater {p} has an empty trajectory")));
            }
            for t in 0..STEPS {
                let q = src[t.min(src.len() - 1)];
                if !q[0].is_finite() || !q[1].is_finite() {
                    return Err(field_err("rater_trajectories", format!("rater {p} point {t} is not finite: {q:?}")));
                }
                traj[r][t] = q;
            }
            lab[r] = labels[p];
        }
        let heading = traj.map(|t| local_heading(&t));
        Ok(RaterSet { traj, labels: lab, heading })
    }
}

/// One frame to score.
#[derive(Debug, Clone)]
pub struct RfsFrame {
    pub candidates: Vec<Trajectory>,
    /// Weight of each candidate (the challenge submits one with weight 1).
    pub probs: Vec<f64>,
    pub raters: RaterSet,
    /// Speed at t = 0: the norm of the last past state's velocity.
    pub init_speed: f64,
}

impl RfsFrame {
    pub fn new(candidates: Vec<Trajectory>, probs: Vec<f64>, raters: RaterSet, init_speed: f64) -> Result<Self, FrameError> {
        if candidates.is_empty() {
            return Err(field_err("inference_trajectories", "no candidate trajectory"));
        }
        if probs.len() != candidates.len() {
            return Err(field_err("inference_probs", format!("{} weights for {} candidates", probs.len(), candidates.len())));
        }
        if let Some(p) = probs.iter().find(|p| !p.is_finite() || **p < 0.0) {
            return Err(field_err("inference_probs", format!("weight {p}: expected a finite number >= 0")));
        }
        for (i, c) in candidates.iter().enumerate() {
            if c.iter().flatten().any(|v| !v.is_finite()) {
                return Err(field_err("inference_trajectories", format!("candidate {i} has a non-finite coordinate")));
            }
        }
        if !init_speed.is_finite() || init_speed < 0.0 {
            return Err(field_err("init_speed", format!("{init_speed}: expected a finite speed >= 0")));
        }
        Ok(RfsFrame { candidates, probs, raters, init_speed })
    }
}

/// The score of one frame.
#[derive(Debug, Clone, PartialEq)]
pub struct RfsScore {
    /// sum over candidates of prob * score (not normalised).
    pub rfs: f64,
    pub per_candidate: Vec<f64>,
    /// Whether each candidate lies inside some rater's trust region at both horizons.
    pub inside: Vec<bool>,
}

/// Steps 3 to 8 for one frame.
#[allow(clippy::needless_range_loop)] // rater index p as in the spec
pub fn rfs_frame(frame: &RfsFrame) -> RfsScore {
    let s = speed_scale(frame.init_speed);
    let tau_lat = TAU_LAT.map(|t| t * s);
    let tau_lng = TAU_LNG.map(|t| t * s);
    let r = &frame.raters;
    let mut per_candidate = Vec::with_capacity(frame.candidates.len());
    let mut inside = Vec::with_capacity(frame.candidates.len());
    for cand in &frame.candidates {
        let mut d = [[0.0f64; 2]; RATERS];
        for p in 0..RATERS {
            for (k, &t) in HORIZONS.iter().enumerate() {
                let e = [cand[t][0] - r.traj[p][t][0], cand[t][1] - r.traj[p][t][1]];
                let u = r.heading[p][t];
                let lng = (e[0] * u[0] + e[1] * u[1]).abs();
                let lat = (-e[0] * u[1] + e[1] * u[0]).abs();
                d[p][k] = (lng / tau_lng[k]).max(lat / tau_lat[k]);
            }
        }
        let within = (0..RATERS).any(|p| d[p][0] <= 1.0 && d[p][1] <= 1.0);
        let best = |k: usize| {
            (0..RATERS).map(|p| r.labels[p] * SCORE_BASE.powf((d[p][k] - 1.0).max(0.0))).fold(f64::NEG_INFINITY, f64::max)
        };
        // The mean of the two horizons, summed then halved as numpy's mean does.
        let mut score = (best(0) + best(1)) / 2.0;
        if !within {
            score = score.max(FLOOR);
        }
        per_candidate.push(score);
        inside.push(within);
    }
    let rfs = per_candidate.iter().zip(&frame.probs).map(|(s, p)| s * p).sum();
    RfsScore { rfs, per_candidate, inside }
}

/// Average displacement errors of a trajectory against a reference.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ade {
    /// Mean Euclidean error over steps 0..=11 (t up to 3 s).
    pub ade_3s: f64,
    /// Mean over all 20 steps (t up to 5 s); the plain ADE.
    pub ade_5s: f64,
}

pub fn ade(pred: &Trajectory, reference: &Trajectory) -> Ade {
    let err: Vec<f64> = pred.iter().zip(reference).map(|(p, q)| ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2)).sqrt()).collect();
    Ade { ade_3s: err[..=11].iter().sum::<f64>() / 12.0, ade_5s: err.iter().sum::<f64>() / STEPS as f64 }
}

/// The reference of ADE on a rated frame: the rater trajectory with the highest label (the first
/// among equals), padded or truncated to 20 points like the raters of RFS.
pub fn best_rated(raters: &RaterSet) -> &Trajectory {
    let mut best = 0;
    for p in 1..RATERS {
        if raters.labels[p] > raters.labels[best] {
            best = p;
        }
    }
    &raters.traj[best]
}

/// Scores of many frames, aggregated as a report gives them: the frame mean of RFS over the rated
/// frames, the challenge's headline (the mean RFS per scenario cluster, then the unweighted mean over
/// clusters), and the mean ADE at 3 s and 5 s over the frames that have a reference.
#[derive(Debug, Clone, Default)]
pub struct Tally {
    rfs: Vec<f64>,
    by_cluster: std::collections::BTreeMap<String, Vec<f64>>,
    /// Rated frames without a cluster.
    pub unclustered: usize,
    ade: Vec<Ade>,
}

fn mean(v: impl Iterator<Item = f64>) -> Option<f64> {
    let (s, n) = v.fold((0.0, 0usize), |(s, n), x| (s + x, n + 1));
    (n > 0).then(|| s / n as f64)
}

impl Tally {
    /// One frame: its RFS (rated frames), its ADE (frames with a reference), its cluster.
    pub fn add(&mut self, rfs: Option<f64>, ade: Option<Ade>, cluster: Option<&str>) {
        if let Some(r) = rfs {
            self.rfs.push(r);
            match cluster {
                Some(c) => self.by_cluster.entry(c.to_string()).or_default().push(r),
                None => self.unclustered += 1,
            }
        }
        self.ade.extend(ade);
    }

    pub fn rated(&self) -> usize {
        self.rfs.len()
    }

    /// The RFS of each rated frame, in the order added.
    pub fn rfs_values(&self) -> &[f64] {
        &self.rfs
    }

    /// The ADE of each frame with a reference, in the order added.
    pub fn ade_values(&self) -> &[Ade] {
        &self.ade
    }

    pub fn frame_mean(&self) -> Option<f64> {
        mean(self.rfs.iter().copied())
    }

    pub fn per_cluster_mean(&self) -> std::collections::BTreeMap<String, f64> {
        self.by_cluster.iter().filter_map(|(k, v)| mean(v.iter().copied()).map(|m| (k.clone(), m))).collect()
    }

    pub fn mean_over_clusters(&self) -> Option<f64> {
        mean(self.per_cluster_mean().into_values())
    }

    /// Mean ADE over the frames that have one (None without any).
    pub fn ade_mean(&self) -> Option<Ade> {
        Some(Ade { ade_3s: mean(self.ade.iter().map(|a| a.ade_3s))?, ade_5s: mean(self.ade.iter().map(|a| a.ade_5s))? })
    }
}

// The CUDA launcher (kernels/rfs.cu), beside the reference above.

/// RFS of many frames on the GPU (one thread per frame). Candidates are padded to the largest count
/// with weight 0; the padded entries are dropped from the result.
pub fn rfs_batch_cuda(frames: &[RfsFrame], ordinal: usize) -> crate::Result<Vec<RfsScore>> {
    use crate::cuda::{Gpu, TensorSlice};
    use crate::OpsError;
    use cudarc::driver::{LaunchConfig, PushKernelArg};
    use tch::{Device, Kind, Tensor};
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
    let up = |v: &[f64]| -> crate::Result<Tensor> { Ok(Tensor::f_from_slice(v)?.f_to_device(dev)?) };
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
        let grid = crate::kernels::grid_for(&gpu, &f, nf)?;
        let cfg = LaunchConfig { grid_dim: (grid, 1, 1), block_dim: (crate::kernels::THREADS, 1, 1), shared_mem_bytes: 0 };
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tally_means_by_frame_and_by_cluster() {
        let mut t = Tally::default();
        let a = |x: f64| Some(Ade { ade_3s: x, ade_5s: 2.0 * x });
        t.add(Some(10.0), a(1.0), Some("cut_in"));
        t.add(Some(4.0), a(3.0), Some("cut_in"));
        t.add(Some(6.0), None, Some("others"));
        t.add(None, a(5.0), None);
        t.add(Some(8.0), None, None);
        assert_eq!((t.rated(), t.unclustered), (4, 1));
        assert_eq!(t.frame_mean(), Some(7.0));
        assert_eq!(t.per_cluster_mean().into_iter().collect::<Vec<_>>(), vec![("cut_in".to_string(), 7.0), ("others".to_string(), 6.0)]);
        assert_eq!(t.mean_over_clusters(), Some(6.5));
        assert_eq!(t.ade_mean(), Some(Ade { ade_3s: 3.0, ade_5s: 6.0 }));
        assert_eq!(Tally::default().frame_mean(), None);
    }

    fn straight(step: f64) -> Vec<[f64; 2]> {
        (1..=STEPS).map(|t| [step * t as f64, 0.0]).collect()
    }

    fn to_traj(v: &[[f64; 2]]) -> Trajectory {
        let mut t = [[0.0; 2]; STEPS];
        t.copy_from_slice(&v[..STEPS]);
        t
    }

    fn score(cand: Trajectory, raters: &[Vec<[f64; 2]>], labels: &[f64], v0: f64) -> RfsScore {
        let set = RaterSet::new(raters, labels).unwrap();
        rfs_frame(&RfsFrame::new(vec![cand], vec![1.0], set, v0).unwrap())
    }

    // Reference values of the official code, from the spec.
    #[test]
    fn exact_match_scores_the_label() {
        let r = straight(2.0);
        let s = score(to_traj(&r), std::slice::from_ref(&r), &[10.0], 8.0);
        assert_eq!(s.rfs, 10.0);
        assert_eq!(s.inside, vec![true]);
    }

    #[test]
    fn stationary_rater_lateral_offsets() {
        let r = vec![[0.0, 0.0]; STEPS];
        let off = |y: f64| [[0.0, y]; STEPS];
        assert_eq!(score(off(0.49), std::slice::from_ref(&r), &[10.0], 0.0).rfs, 10.0);
        let s = score(off(0.51), std::slice::from_ref(&r), &[10.0], 0.0);
        assert!((s.rfs - 9.77496293010718).abs() < 1e-12, "{}", s.rfs);
    }

    #[test]
    fn far_from_every_rater_scores_the_floor() {
        let r = straight(2.0);
        let far = to_traj(&r).map(|[x, y]| [x, y + 30.0]);
        let s = score(far, &[r.clone(), straight(1.0)], &[10.0, 6.0], 8.0);
        assert_eq!(s.rfs, 4.0);
        assert_eq!(s.inside, vec![false]);
    }

    #[test]
    fn no_floor_inside_a_low_rated_region() {
        let r = straight(2.0);
        let s = score(to_traj(&r), std::slice::from_ref(&r), &[2.0], 8.0);
        assert_eq!((s.rfs, s.inside[0]), (2.0, true));
    }

    #[test]
    fn rater_set_pads_and_truncates() {
        let long: Vec<[f64; 2]> = (1..=21).map(|t| [t as f64, 0.0]).collect();
        let short: Vec<[f64; 2]> = vec![[1.0, 1.0], [2.0, 2.0]];
        let set = RaterSet::new(&[long, short], &[7.0, 3.0]).unwrap();
        assert_eq!(set.labels, [7.0, 3.0, 3.0]);
        assert_eq!(set.traj[0][19], [20.0, 0.0]);
        assert_eq!(set.traj[1][19], [2.0, 2.0]);
        assert_eq!(set.traj[2], set.traj[1]);
        let four: Vec<Vec<[f64; 2]>> = (0..4).map(|i| straight(i as f64 + 1.0)).collect();
        assert_eq!(RaterSet::new(&four, &[1.0, 2.0, 3.0, 4.0]).unwrap().labels, [1.0, 2.0, 3.0]);
    }

    #[test]
    fn heading_carries_exact_zero() {
        let mut t = [[0.0; 2]; STEPS];
        // Stays at the origin for two steps, moves left, then stops.
        for (i, p) in t.iter_mut().enumerate() {
            *p = if i < 2 { [0.0, 0.0] } else if i < 5 { [0.0, (i - 1) as f64] } else { [0.0, 3.0] };
        }
        let u = local_heading(&t);
        assert_eq!(u[0], [1.0, 0.0]);
        assert_eq!(u[1], [1.0, 0.0]);
        assert_eq!(u[2], [0.0, 1.0]);
        assert_eq!(u[19], [0.0, 1.0]);
    }

    #[test]
    fn single_candidate_scores_stay_in_range() {
        // A deterministic sweep of offsets, speeds and labels.
        let r = straight(1.5);
        for i in 0..200 {
            let (dx, dy) = ((i % 17) as f64 * 0.7 - 5.0, (i % 13) as f64 * 0.3 - 2.0);
            let cand = to_traj(&r).map(|[x, y]| [x + dx, y + dy]);
            let s = score(cand, &[r.clone(), straight(0.5)], &[(i % 11) as f64, 5.0], (i % 15) as f64);
            assert!((0.0..=10.0).contains(&s.rfs), "{}", s.rfs);
        }
    }

    #[test]
    fn weighted_candidates_are_summed() {
        let r = straight(2.0);
        let set = RaterSet::new(std::slice::from_ref(&r), &[8.0]).unwrap();
        let far = to_traj(&r).map(|[x, y]| [x, y + 30.0]);
        let s = rfs_frame(&RfsFrame::new(vec![to_traj(&r), far], vec![0.75, 0.25], set, 5.0).unwrap());
        assert_eq!(s.per_candidate, vec![8.0, 4.0]);
        assert_eq!(s.rfs, 0.75 * 8.0 + 0.25 * 4.0);
    }

    #[test]
    fn errors_name_the_field() {
        assert!(RaterSet::new(&[], &[]).unwrap_err().to_string().contains("rater_trajectories"));
        assert!(RaterSet::new(&[straight(1.0)], &[-1.0]).unwrap_err().to_string().contains("unrated"));
        assert!(RaterSet::new(&[vec![]], &[5.0]).unwrap_err().to_string().contains("empty"));
        let set = RaterSet::new(&[straight(1.0)], &[5.0]).unwrap();
        let mut nan = to_traj(&straight(1.0));
        nan[3][1] = f64::NAN;
        let e = RfsFrame::new(vec![nan], vec![1.0], set, 1.0).unwrap_err().to_string();
        assert!(e.contains("inference_trajectories"), "{e}");
    }

    #[test]
    fn ade_against_best_rater() {
        let set = RaterSet::new(&[straight(1.0), straight(2.0)], &[3.0, 9.0]).unwrap();
        assert_eq!(best_rated(&set), &to_traj(&straight(2.0)));
        let pred = to_traj(&straight(2.0)).map(|[x, y]| [x, y + 0.5]);
        let a = ade(&pred, best_rated(&set));
        assert!((a.ade_3s - 0.5).abs() < 1e-15 && (a.ade_5s - 0.5).abs() < 1e-15);
    }
}
