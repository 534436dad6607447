//! Points of the vehicle frame in a camera's image, by the WOD calibration: the camera-to-vehicle
//! extrinsic (Waymo's camera frame: x forward, y left, z up), then the pinhole with the
//! intrinsics [f_u, f_v, c_u, c_v, k1, k2, p1, p2, k3] and their radial and tangential distortion
//! (the Brown-Conrady model OpenCV uses). Rolling shutter is ignored: it shifts a static point by
//! the ego motion during the readout, a fraction of a pixel at the trajectory's distances. For
//! drawing trajectories over the front camera (`ogd eval`).

use crate::frame::CameraCalibration;
use crate::{DataError, Result};

/// Points nearer than this in front of the camera (m) are not projected: they would land far
/// outside the image, or behind it.
const NEAR: f64 = 0.5;

/// Continuous pixel coordinates (u right, v down; pixel (i, j) covers [i, i+1) x [j, j+1)) of the
/// vehicle-frame point `p` (m), or None when it is not in front of the camera. Points outside the
/// image are returned too: a drawn line clips them.
pub fn project(cal: &CameraCalibration, p: [f64; 3]) -> Result<Option<[f64; 2]>> {
    let bad = |message: String| DataError::BadInput { what: format!("calibration of camera {}", cal.name.name()), message };
    if cal.extrinsic.len() != 16 {
        return Err(bad(format!("extrinsic has {} values, expected a 4x4 matrix (16)", cal.extrinsic.len())));
    }
    if cal.intrinsic.len() < 4 {
        return Err(bad(format!("intrinsic has {} values, expected [f_u, f_v, c_u, c_v, k1, k2, p1, p2, k3]", cal.intrinsic.len())));
    }
    let e = &cal.extrinsic;
    // Vehicle to camera: the extrinsic's rotation transposed, applied to p minus its translation.
    let d = [p[0] - e[3], p[1] - e[7], p[2] - e[11]];
    let c: Vec<f64> = (0..3).map(|j| e[j] * d[0] + e[4 + j] * d[1] + e[8 + j] * d[2]).collect();
    if c[0] < NEAR {
        return Ok(None);
    }
    // Normalized image coordinates (right, down), then distortion.
    let (x, y) = (-c[1] / c[0], -c[2] / c[0]);
    let k = |i: usize| cal.intrinsic.get(i).copied().unwrap_or(0.0);
    let (k1, k2, p1, p2, k3) = (k(4), k(5), k(6), k(7), k(8));
    let r2 = x * x + y * y;
    let radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3));
    let xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x);
    let yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y;
    Ok(Some([k(0) * xd + k(2), k(1) * yd + k(3)]))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synth::{camera_rig, render, Hazard, Object, ObjectKind, Scene};
    use crate::frame::Intent;

    /// The synthetic renderer (which casts a ray per pixel and never uses the calibration) draws the
    /// stop line and the stop sign where their points project.
    #[test]
    fn projected_points_land_on_what_the_renderer_drew_there() {
        let sign = Object { s: 15.0, e: -2.75, length: 0.1, width: 0.9, base: 1.4, height: 2.3, color: [210, 30, 30], kind: ObjectKind::StopSign };
        let scene = Scene { curvature: 0.0, speed_limit: 11.0, speed: 8.0, accel: 0.0, hazard: Hazard::StopLine { s: 15.0 }, objects: vec![sign], intent: Intent::GoStraight };
        let rig = camera_rig(320, 192);
        let (cam, cal) = (rig[0], rig[0].calibration());
        let img = render(&scene, &cam);
        let pixel = |p: [f64; 3]| -> [u8; 3] {
            let [u, v] = project(&cal, p).unwrap().expect("in front of the camera");
            let i = (v.floor() as usize * 320 + u.floor() as usize) * 3;
            [img[i], img[i + 1], img[i + 2]]
        };
        // On the stop line (the road's centre, 15 m ahead), and on the sign's face (2.75 m right,
        // 1.85 m up): white, and red.
        assert!(pixel([15.0, 0.0, 0.0]).iter().all(|&c| c > 200), "{:?}", pixel([15.0, 0.0, 0.0]));
        let red = pixel([15.0 - 0.06, -2.75, 1.85]);
        assert!(red[0] > 150 && red[1] < 60 && red[2] < 60, "{red:?}");
        // The horizon: far points ahead converge to the principal point's row, at the image centre.
        let [u, v] = project(&cal, [1e6, 0.0, 1.6]).unwrap().unwrap();
        assert!((u - 160.0).abs() < 1e-3 && (v - 96.0).abs() < 1e-3, "{u} {v}");
        // Behind the camera: nothing; the left camera sees a point to the left at its centre.
        assert!(project(&cal, [-5.0, 0.0, 0.0]).unwrap().is_none());
        let left = rig[1].calibration();
        let p = [rig[1].position[0] + 10.0 * rig[1].yaw.cos(), rig[1].position[1] + 10.0 * rig[1].yaw.sin(), 1.6];
        let [u, v] = project(&left, p).unwrap().unwrap();
        assert!((u - 160.0).abs() < 1e-6 && (v - 96.0).abs() < 1e-6, "{u} {v}");
    }

    #[test]
    fn distortion_moves_points_outward_and_bad_calibrations_are_named() {
        let mut cal = camera_rig(320, 192)[0].calibration();
        let p = [10.0, -3.0, 0.0];
        let [u0, v0] = project(&cal, p).unwrap().unwrap();
        cal.intrinsic[4] = 0.1; // k1 > 0: barrel the other way, points move away from the centre
        let [u1, v1] = project(&cal, p).unwrap().unwrap();
        assert!(u1 - 160.0 > u0 - 160.0 && v1 - 96.0 > v0 - 96.0, "({u0}, {v0}) -> ({u1}, {v1})");
        cal.extrinsic.truncate(12);
        let e = project(&cal, p).unwrap_err().to_string();
        assert!(e.contains("extrinsic has 12 values") && e.contains("FRONT"), "{e}");
    }
}
