//! A frame as the models take it: camera tiles, the 16 past states, the intent, the 20 future waypoints
//! and the rated trajectories.

use crate::frame::{CameraName, E2eFrame, Intent};
use crate::image::{decode_jpeg, tiles};
use crate::{DataError, Result};

/// Which cameras, and how each becomes tiles.
#[derive(Debug, Clone, PartialEq)]
pub struct InputOptions {
    /// In prompt order. The paper's five by default.
    pub cameras: Vec<CameraName>,
    /// InternVL dynamic tiling (up to `max_tiles` + thumbnail) instead of one 448 tile per camera.
    pub dynamic: bool,
    pub max_tiles: u32,
}

impl Default for InputOptions {
    fn default() -> Self {
        InputOptions {
            cameras: vec![CameraName::FRONT, CameraName::FRONT_LEFT, CameraName::FRONT_RIGHT, CameraName::SIDE_LEFT, CameraName::SIDE_RIGHT],
            dynamic: false,
            max_tiles: 12,
        }
    }
}

/// A rated trajectory: its points (as given, often 21) and label.
#[derive(Debug, Clone, PartialEq)]
pub struct RatedTrajectory {
    pub points: Vec<[f32; 2]>,
    pub score: f32,
}

#[derive(Debug, Clone, PartialEq)]
pub struct ModelInputs {
    pub name: String,
    /// [N, 3, 448, 448] normalised tiles, cameras in `InputOptions::cameras` order.
    pub pixel_values: Vec<f32>,
    /// Tiles of each camera (1 each unless dynamic tiling).
    pub tiles_per_camera: Vec<usize>,
    /// (x, y, vx, vy, ax, ay) for t = -3.75 .. 0 s.
    pub past: [[f32; 6]; 16],
    pub intent: Intent,
    /// Absent in the test split.
    pub future: Option<[[f32; 2]; 20]>,
    /// Only labels in [0, 10] (unrated ones are dropped).
    pub raters: Vec<RatedTrajectory>,
}

impl ModelInputs {
    pub fn num_tiles(&self) -> usize {
        self.tiles_per_camera.iter().sum()
    }

    /// Speed at t = 0: the norm of the last past velocity (what RFS scales its thresholds by).
    pub fn init_speed(&self) -> f32 {
        let [_, _, vx, vy, _, _] = self.past[15];
        vx.hypot(vy)
    }
}

fn bad(frame: &str, field: &str, message: String) -> DataError {
    DataError::BadInput { what: format!("frame {frame:?}: {field}"), message }
}

/// Turn a decoded frame into model inputs, checking what the models rely on.
pub fn frame_inputs(frame: &E2eFrame, opts: &InputOptions) -> Result<ModelInputs> {
    let p = &frame.past;
    for (field, v) in [("pos_x", &p.pos_x), ("pos_y", &p.pos_y), ("vel_x", &p.vel_x), ("vel_y", &p.vel_y), ("accel_x", &p.accel_x), ("accel_y", &p.accel_y)] {
        if v.len() != 16 {
            return Err(bad(&frame.name, &format!("past_states.{field}"), format!("{} values, expected 16", v.len())));
        }
    }
    let past = std::array::from_fn(|i| [p.pos_x[i], p.pos_y[i], p.vel_x[i], p.vel_y[i], p.accel_x[i], p.accel_y[i]]);
    let future = match (frame.future.pos_x.len(), frame.future.pos_y.len()) {
        (0, 0) => None,
        (20, 20) => Some(std::array::from_fn(|i| [frame.future.pos_x[i], frame.future.pos_y[i]])),
        (x, y) => return Err(bad(&frame.name, "future_states", format!("{x} x and {y} y positions, expected 20 each (or none)"))),
    };
    let raters = frame
        .preference
        .iter()
        .filter_map(|t| t.preference_score.filter(|s| (0.0..=10.0).contains(s)).map(|s| (t, s)))
        .map(|(t, score)| RatedTrajectory { points: t.pos_x.iter().zip(&t.pos_y).map(|(&x, &y)| [x, y]).collect(), score })
        .collect();
    let mut pixel_values = Vec::new();
    let mut tiles_per_camera = Vec::with_capacity(opts.cameras.len());
    for &cam in &opts.cameras {
        let (img, _) = frame.camera(cam).ok_or_else(|| bad(&frame.name, "images", format!("no image from camera {}", cam.name())))?;
        let rgb = decode_jpeg(&img.image, &format!("frame {:?} camera {}", frame.name, cam.name()))?;
        let (n, t) = tiles(&rgb, opts.dynamic, opts.max_tiles);
        pixel_values.extend_from_slice(&t);
        tiles_per_camera.push(n);
    }
    Ok(ModelInputs { name: frame.name.clone(), pixel_values, tiles_per_camera, past, intent: frame.intent(), future, raters })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synth::{synth_frame, SynthOptions};

    #[test]
    fn synthetic_frame_to_inputs() {
        let opts = SynthOptions { seed: 1, width: 120, height: 90, jpeg_quality: 90, rated: true, world: crate::synth::World::Plain };
        let (frame, scene) = synth_frame(&opts, 3);
        let inp = frame_inputs(&frame, &InputOptions::default()).unwrap();
        assert_eq!(inp.tiles_per_camera, vec![1; 5]);
        assert_eq!(inp.pixel_values.len(), 5 * 3 * 448 * 448);
        assert!((inp.init_speed() as f64 - scene.speed).abs() < 1e-3);
        assert_eq!(inp.raters.len(), 3);
        assert!(inp.future.is_some());
        // Normalised values stay within what (0..1 - mean) / std allows.
        assert!(inp.pixel_values.iter().all(|v| (-2.2..=2.7).contains(v)));
        let mut missing = frame.clone();
        missing.images.retain(|i| i.name != CameraName::SIDE_LEFT);
        let e = frame_inputs(&missing, &InputOptions::default()).unwrap_err().to_string();
        assert!(e.contains(&frame.name) && e.contains("SIDE_LEFT"), "{e}");
    }
}
