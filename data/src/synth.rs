//! A synthetic driving world: seeded, deterministic frames written as real WOD-E2E records.
//!
//! Each frame is a scene on a two-lane road of constant curvature: lane lines, maybe a stop line, a lead
//! vehicle, a crossing pedestrian, oncoming traffic. The ego's future follows from what is ahead
//! (a stop line or a pedestrian: stop before it; a slower lead car: close to a following gap at its
//! speed; else: cruise towards the speed limit), so the cameras decide the future: a model can only
//! predict it from the images (and the reasoning about them). Cameras are pinholes rendered by ray
//! casting against the ground and the objects' boxes, then JPEG-encoded. The validation split carries
//! three rated trajectories per frame: the expert's (10), a cautious variant, and one that ignores the
//! scene.

use crate::frame::{CameraCalibration, CameraImage, CameraName, E2eFrame, EgoStates, Intent};

/// Past states, oldest first, at 4 Hz ending at t = 0.
pub const PAST: usize = 16;
/// Future waypoints at t = 0.25 ... 5 s.
pub const FUTURE: usize = 20;
const DT: f64 = 0.25;
pub const LANE_WIDTH: f64 = 3.7;
/// Gap to keep behind a lead vehicle's rear, and before a stop line.
const FOLLOW_GAP: f64 = 8.0;
const STOP_MARGIN: f64 = 1.5;

/// SplitMix64: the world's only source of randomness, so a seed fixes every frame.
#[derive(Clone)]
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Rng {
        Rng(seed ^ 0x5DEE_CE66_D1CE_4E5B)
    }
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Uniform in [lo, hi).
    pub fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * ((self.next_u64() >> 11) as f64 / (1u64 << 53) as f64)
    }
    pub fn chance(&mut self, p: f64) -> bool {
        self.uniform(0.0, 1.0) < p
    }
}

/// What decides the ego's future in a scene.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Hazard {
    /// Nothing ahead: cruise towards the speed limit.
    Free,
    /// A stop line at this arc length: stop before it.
    StopLine { s: f64 },
    /// A pedestrian crossing the ego lane at this arc length: stop before it.
    Pedestrian { s: f64 },
    /// A slower vehicle ahead: follow it.
    Lead { s: f64, speed: f64 },
    /// A traffic light over a stop line at this arc length (the signals world): red, stop before the
    /// line; green, drive on. Its lamp is a few pixels at the rig's sizes: a fact the cameras barely
    /// show and the reasoning states.
    Light { s: f64, red: bool },
}

impl Hazard {
    /// What the expert plans for: a red light is a stop line, a green one nothing.
    pub fn effective(self) -> Hazard {
        match self {
            Hazard::Light { s, red: true } => Hazard::StopLine { s },
            Hazard::Light { red: false, .. } => Hazard::Free,
            h => h,
        }
    }
}

/// Which synthetic world: the plain one, or the one with traffic lights (`ogd data synth --world
/// signals`; docs/data.md), where half the frames meet a light whose state decides the future.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum World {
    #[default]
    Plain,
    Signals,
}

impl World {
    /// The prefix of its frames' names (`synth-<seed>-<index>`, `synth-signals-<seed>-<index>`), from
    /// which the scene is regenerated.
    pub fn name_prefix(self) -> &'static str {
        match self {
            World::Plain => "synth-",
            World::Signals => "synth-signals-",
        }
    }
}

/// A box standing on the road, in road coordinates (arc length s, lateral offset e; left positive).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Object {
    pub s: f64,
    pub e: f64,
    pub length: f64,
    pub width: f64,
    /// Bottom and top above the ground (a sign floats on its post).
    pub base: f64,
    pub height: f64,
    pub color: [u8; 3],
    pub kind: ObjectKind,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ObjectKind {
    Vehicle,
    Pedestrian,
    /// The red sign beside a stop line.
    StopSign,
    /// A traffic light's pole and lamp.
    Signal,
}

/// Everything the world knows of one frame: the teacher's "scene facts".
#[derive(Debug, Clone, PartialEq)]
pub struct Scene {
    /// Road curvature (1/m, left positive).
    pub curvature: f64,
    pub speed_limit: f64,
    pub speed: f64,
    pub accel: f64,
    pub hazard: Hazard,
    pub objects: Vec<Object>,
    pub intent: Intent,
}

/// A point of the ego lane's centre at arc length s: (x, y, heading).
pub fn lane_point(curvature: f64, s: f64) -> (f64, f64, f64) {
    road_point(curvature, s, 0.0)
}

/// A point at arc length s and lateral offset e of the road whose ego-lane centre starts at the origin
/// heading +x.
pub fn road_point(k: f64, s: f64, e: f64) -> (f64, f64, f64) {
    let h = k * s;
    let (x, y) = if k.abs() < 1e-9 { (s, 0.0) } else { (h.sin() / k, (1.0 - h.cos()) / k) };
    (x - e * h.sin(), y + e * h.cos(), h)
}

/// Road coordinates (s, e) of a ground point (inverse of `road_point`).
fn road_coords(k: f64, x: f64, y: f64) -> (f64, f64) {
    if k.abs() < 1e-9 {
        return (x, y);
    }
    let r = 1.0 / k;
    // Centre of the lane circle at (0, r); e grows to the left.
    let (dx, dy) = (x, y - r);
    let dist = (dx * dx + dy * dy).sqrt();
    let e = if k > 0.0 { r - dist } else { dist + r };
    let angle = if k > 0.0 { dx.atan2(-dy) } else { dx.atan2(dy) };
    (angle * r.abs(), e)
}

impl Scene {
    pub fn random(rng: &mut Rng) -> Scene {
        Self::random_in(rng, World::Plain)
    }

    /// A random scene of `world`. The signals world draws the plain world's scene first, then turns
    /// a free road or a stop line (half the frames) into a traffic light with draws of its own, so
    /// its other frames are the plain world's.
    pub fn random_in(rng: &mut Rng, world: World) -> Scene {
        let mut scene = Self::random_plain(rng);
        if world == World::Signals && matches!(scene.hazard, Hazard::Free | Hazard::StopLine { .. }) {
            let near = scene.speed * scene.speed / (2.0 * 4.5) + STOP_MARGIN + 3.0;
            let s = match scene.hazard {
                Hazard::StopLine { s } => s,
                _ => rng.uniform(near.max(10.0), near.max(10.0) + 35.0),
            };
            let red = rng.chance(0.5);
            scene.objects.retain(|o| o.kind != ObjectKind::StopSign);
            let (e, lamp) = (-LANE_WIDTH / 2.0 - 0.9, if red { [235, 25, 25] } else { [25, 215, 60] });
            scene.objects.push(Object { s, e, length: 0.2, width: 0.2, base: 0.0, height: 4.0, color: [80, 80, 85], kind: ObjectKind::Signal });
            scene.objects.push(Object { s, e, length: 0.5, width: 0.5, base: 4.0, height: 4.6, color: lamp, kind: ObjectKind::Signal });
            scene.hazard = Hazard::Light { s, red };
        }
        scene
    }

    fn random_plain(rng: &mut Rng) -> Scene {
        let curvature = if rng.chance(0.4) { 0.0 } else { rng.uniform(-1.0, 1.0) * 0.02 };
        let speed_limit = [8.0, 11.0, 14.0, 17.0][(rng.next_u64() % 4) as usize];
        let speed = rng.uniform(0.3, 1.05) * speed_limit;
        let accel = rng.uniform(-0.5, 0.5);
        let mut objects = Vec::new();
        // Hazards start far enough ahead to stop for comfortably (at most 4.5 m/s^2).
        let near = speed * speed / (2.0 * 4.5) + STOP_MARGIN + 3.0;
        let hazard = match rng.next_u64() % 4 {
            0 => Hazard::Free,
            1 => {
                let s = rng.uniform(near.max(10.0), near.max(10.0) + 35.0);
                let half = LANE_WIDTH / 2.0;
                objects.push(Object { s, e: -half - 0.9, length: 0.1, width: 0.9, base: 1.4, height: 2.3, color: [210, 30, 30], kind: ObjectKind::StopSign });
                Hazard::StopLine { s }
            }
            2 => {
                let s = rng.uniform(near.max(10.0), near.max(10.0) + 30.0);
                objects.push(Object { s, e: rng.uniform(-1.0, 1.0), length: 0.5, width: 0.6, base: 0.0, height: 1.75, color: [200, 60, 40], kind: ObjectKind::Pedestrian });
                Hazard::Pedestrian { s }
            }
            _ => {
                let s = rng.uniform(FOLLOW_GAP + speed + 6.0, FOLLOW_GAP + speed + 40.0);
                let lead_speed = speed * rng.uniform(0.2, 0.8);
                let color = [[30, 60, 160], [170, 170, 180], [40, 120, 60]][(rng.next_u64() % 3) as usize];
                objects.push(Object { s, e: 0.0, length: 4.5, width: 1.9, base: 0.0, height: 1.5, color, kind: ObjectKind::Vehicle });
                Hazard::Lead { s, speed: lead_speed }
            }
        };
        // Oncoming traffic in the other lane: seen, but it does not change the plan.
        for _ in 0..(rng.next_u64() % 3) {
            objects.push(Object { s: rng.uniform(10.0, 70.0), e: LANE_WIDTH, length: 4.5, width: 1.9, base: 0.0, height: 1.5, color: [120, 120, 120], kind: ObjectKind::Vehicle });
        }
        let intent = if curvature > 0.006 {
            Intent::GoLeft
        } else if curvature < -0.006 {
            Intent::GoRight
        } else {
            Intent::GoStraight
        };
        Scene { curvature, speed_limit, speed, accel, hazard, objects, intent }
    }

    /// Arc lengths of the ego over the future (t = 0.25 .. 5 s) under the expert's plan.
    pub fn expert_arc(&self) -> [f64; FUTURE] {
        self.plan_arc(self.hazard, 1.0)
    }

    /// A plan with the target stop point or following gap scaled by `caution` (>1: earlier, slower).
    fn plan_arc(&self, hazard: Hazard, caution: f64) -> [f64; FUTURE] {
        let hazard = hazard.effective();
        let mut s = 0.0;
        let mut v = self.speed;
        let mut out = [0.0; FUTURE];
        let mut lead_s = match hazard {
            Hazard::Lead { s, .. } => s,
            _ => 0.0,
        };
        for slot in out.iter_mut() {
            let a = match hazard {
                Hazard::Free => (0.6 * (self.speed_limit / caution - v)).clamp(-2.0, 1.5),
                Hazard::StopLine { s: stop } | Hazard::Pedestrian { s: stop } => {
                    let room = (stop - STOP_MARGIN * caution - s).max(0.05);
                    if v < 0.05 && room < 1.0 {
                        0.0
                    } else {
                        -(v * v) / (2.0 * room)
                    }
                }
                Hazard::Lead { speed, .. } => {
                    let gap = lead_s - 0.5 * 4.5 - s;
                    let want = FOLLOW_GAP * caution + 1.0 * v;
                    (0.8 * (speed - v) + 0.4 * (gap - want)).clamp(-6.0, 1.5)
                }
                Hazard::Light { .. } => unreachable!("effective() maps a light to a stop line or a free road"),
            };
            let a = a.clamp(-8.0, 2.0);
            let v_next = (v + a * DT).max(0.0);
            s += 0.5 * (v + v_next) * DT;
            v = v_next;
            if let Hazard::Lead { speed, .. } = hazard {
                lead_s += speed * DT;
            }
            *slot = s;
        }
        out
    }

    /// The ego's past: constant acceleration `accel` backwards from (speed, t = 0) along the lane.
    pub fn past_states(&self) -> EgoStates {
        let mut st = EgoStates::default();
        for i in 0..PAST {
            let t = -((PAST - 1 - i) as f64) * DT;
            // Speed cannot go negative in the past: clamp the acceleration's effect.
            let v = (self.speed + self.accel * t).max(0.0);
            let s = self.speed * t + 0.5 * self.accel * t * t;
            let (x, y, h) = lane_point(self.curvature, s);
            st.pos_x.push(x as f32);
            st.pos_y.push(y as f32);
            st.pos_z.push(0.0);
            st.vel_x.push((v * h.cos()) as f32);
            st.vel_y.push((v * h.sin()) as f32);
            let a_lat = v * v * self.curvature;
            st.accel_x.push((self.accel * h.cos() - a_lat * h.sin()) as f32);
            st.accel_y.push((self.accel * h.sin() + a_lat * h.cos()) as f32);
        }
        st
    }

    fn states_of(&self, arc: &[f64; FUTURE], e: f64) -> EgoStates {
        let mut st = EgoStates::default();
        for &s in arc {
            let (x, y, _) = road_point(self.curvature, s, e);
            st.pos_x.push(x as f32);
            st.pos_y.push(y as f32);
        }
        st
    }

    pub fn future_states(&self) -> EgoStates {
        self.states_of(&self.expert_arc(), 0.0)
    }

    /// Three rated trajectories (21 points, as the real raters often give): expert, cautious, careless.
    pub fn rated_trajectories(&self, rng: &mut Rng) -> Vec<EgoStates> {
        let extend = |arc: [f64; FUTURE]| -> Vec<f64> {
            let mut v = arc.to_vec();
            v.push(arc[FUTURE - 1] + (arc[FUTURE - 1] - arc[FUTURE - 2]));
            v
        };
        let to_states = |arc: &[f64], e: f64, score: f32| {
            let mut st = EgoStates::default();
            for &s in arc {
                let (x, y, _) = road_point(self.curvature, s, e);
                st.pos_x.push(x as f32);
                st.pos_y.push(y as f32);
            }
            st.preference_score = Some(score);
            st
        };
        let expert = extend(self.expert_arc());
        let cautious = extend(self.plan_arc(self.hazard, 1.6));
        // Careless: drives on as if nothing were ahead, drifting in the lane.
        let careless = extend(self.plan_arc(Hazard::Free, 1.0));
        let careless_label = if self.hazard.effective() == Hazard::Free { 6.0 } else { rng.uniform(1.0, 3.0) as f32 };
        vec![
            to_states(&expert, 0.0, 10.0),
            to_states(&cautious, rng.uniform(-0.3, 0.3), rng.uniform(6.0, 8.0) as f32),
            to_states(&careless, rng.uniform(-0.8, 0.8), careless_label),
        ]
    }
}

/// One camera of the rig: mounting and intrinsics.
#[derive(Debug, Clone, Copy)]
pub struct Camera {
    pub name: CameraName,
    /// Yaw from the vehicle's +x axis (left positive), radians.
    pub yaw: f64,
    pub width: u32,
    pub height: u32,
    /// Horizontal field of view, radians.
    pub fov: f64,
    /// Mounting point in the vehicle frame (m).
    pub position: [f64; 3],
}

impl Camera {
    fn focal(&self) -> f64 {
        0.5 * self.width as f64 / (0.5 * self.fov).tan()
    }

    /// WOD calibration: intrinsics [f_u, f_v, c_u, c_v, k1, k2, p1, p2, k3], camera-to-vehicle extrinsic.
    pub fn calibration(&self) -> CameraCalibration {
        let f = self.focal();
        let (c, s) = (self.yaw.cos(), self.yaw.sin());
        // Waymo's camera frame: x forward, y left, z up; the extrinsic rotates it by the yaw.
        let extrinsic = vec![c, -s, 0.0, self.position[0], s, c, 0.0, self.position[1], 0.0, 0.0, 1.0, self.position[2], 0.0, 0.0, 0.0, 1.0];
        CameraCalibration {
            name: self.name,
            intrinsic: vec![f, f, self.width as f64 / 2.0, self.height as f64 / 2.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            extrinsic,
            width: self.width as i32,
            height: self.height as i32,
        }
    }
}

/// The paper's five cameras at `width` x `height`.
pub fn camera_rig(width: u32, height: u32) -> Vec<Camera> {
    let deg = std::f64::consts::PI / 180.0;
    [
        (CameraName::FRONT, 0.0, 1.9, 0.0),
        (CameraName::FRONT_LEFT, 45.0, 1.7, 0.5),
        (CameraName::FRONT_RIGHT, -45.0, 1.7, -0.5),
        (CameraName::SIDE_LEFT, 90.0, 1.2, 0.9),
        (CameraName::SIDE_RIGHT, -90.0, 1.2, -0.9),
    ]
    .into_iter()
    .map(|(name, yaw, x, y)| Camera { name, yaw: yaw * deg, width, height, fov: 70.0 * deg, position: [x, y, 1.6] })
    .collect()
}

/// Render `scene` from `cam` as RGB8, row-major.
pub fn render(scene: &Scene, cam: &Camera) -> Vec<u8> {
    let (w, h) = (cam.width as usize, cam.height as usize);
    let f = cam.focal();
    let (cy, sy) = (cam.yaw.cos(), cam.yaw.sin());
    let k = scene.curvature;
    let stop = match scene.hazard {
        Hazard::StopLine { s } | Hazard::Light { s, .. } => Some(s),
        _ => None,
    };
    // Object boxes in the vehicle frame: centre, heading, half sizes.
    let boxes: Vec<(Object, [f64; 2], f64)> = scene
        .objects
        .iter()
        .map(|o| {
            let (x, y, hd) = road_point(k, o.s, o.e);
            (*o, [x, y], hd)
        })
        .collect();
    let mut img = vec![0u8; w * h * 3];
    for v in 0..h {
        for u in 0..w {
            // Ray in the camera frame (x right, y down, z forward), then in the vehicle frame.
            let (rx, ry) = ((u as f64 + 0.5 - w as f64 / 2.0) / f, (v as f64 + 0.5 - h as f64 / 2.0) / f);
            // forward (cos, sin), right (sin, -cos), down (0, 0, -1)
            let d = [cy + rx * sy, sy - rx * cy, -ry];
            let o = cam.position;
            // Nearest object hit (slab test in each box's own frame).
            let mut best_t = f64::INFINITY;
            let mut color = None;
            for (obj, c, hd) in &boxes {
                let (ch, sh) = (hd.cos(), hd.sin());
                let rel = [o[0] - c[0], o[1] - c[1], o[2]];
                let lo = [rel[0] * ch + rel[1] * sh, -rel[0] * sh + rel[1] * ch, rel[2]];
                let ld = [d[0] * ch + d[1] * sh, -d[0] * sh + d[1] * ch, d[2]];
                let half = [obj.length / 2.0, obj.width / 2.0];
                let (mut t0, mut t1) = (0.0f64, f64::INFINITY);
                let mut face = 0;
                for (axis, (min, max)) in [(-half[0], half[0]), (-half[1], half[1]), (obj.base, obj.height)].into_iter().enumerate() {
                    if ld[axis].abs() < 1e-12 {
                        if lo[axis] < min || lo[axis] > max {
                            t0 = f64::INFINITY;
                        }
                        continue;
                    }
                    let (a, b) = ((min - lo[axis]) / ld[axis], (max - lo[axis]) / ld[axis]);
                    let (a, b) = if a < b { (a, b) } else { (b, a) };
                    if a > t0 {
                        t0 = a;
                        face = axis;
                    }
                    t1 = t1.min(b);
                }
                if t0 <= t1 && t0 > 0.0 && t0 < best_t {
                    best_t = t0;
                    let shade = [0.85, 0.7, 1.0][face];
                    // Windows on vehicles: a darker band in the upper part.
                    let z = o[2] + t0 * d[2];
                    let dark = obj.kind == ObjectKind::Vehicle && z > 0.55 * obj.height && z < 0.9 * obj.height;
                    let s = if dark { shade * 0.35 } else { shade };
                    color = Some(obj.color.map(|c| (c as f64 * s) as u8));
                }
            }
            let px = if let Some(c) = color {
                c
            } else if d[2] < -1e-9 {
                let t = o[2] / -d[2];
                let (gx, gy) = (o[0] + t * d[0], o[1] + t * d[1]);
                ground_color(k, gx, gy, stop, t)
            } else {
                let sky = (-ry).clamp(0.0, 1.0);
                [(150.0 - 60.0 * sky) as u8, (185.0 - 50.0 * sky) as u8, (230.0 - 20.0 * sky) as u8]
            };
            img[(v * w + u) * 3..(v * w + u) * 3 + 3].copy_from_slice(&px);
        }
    }
    img
}

fn ground_color(k: f64, x: f64, y: f64, stop: Option<f64>, dist: f64) -> [u8; 3] {
    let (s, e) = road_coords(k, x, y);
    let half = LANE_WIDTH / 2.0;
    let fog = (dist / 120.0).min(1.0);
    let mix = |c: [f64; 3]| -> [u8; 3] { std::array::from_fn(|i| (c[i] * (1.0 - fog) + 170.0 * fog) as u8) };
    if s < -10.0 || e < -half - 0.3 || e > LANE_WIDTH + half + 0.3 {
        return mix([90.0, 130.0, 70.0]); // grass
    }
    let line = 0.15;
    let white = [235.0, 235.0, 235.0];
    if (e + half).abs() < line || (e - LANE_WIDTH - half).abs() < line {
        return mix(white); // solid edges
    }
    if (e - half).abs() < line && s.rem_euclid(9.0) < 3.0 {
        return mix([230.0, 190.0, 40.0]); // dashed yellow centre line
    }
    if let Some(st) = stop {
        // Wider than a real stop line (0.3-0.6 m) so that it spans pixels at the rig's small sizes.
        if (s - st).abs() < 0.6 && e.abs() < half {
            return mix(white); // stop line across the ego lane
        }
    }
    if e < -half || e > LANE_WIDTH + half {
        return mix([150.0, 140.0, 120.0]); // shoulder
    }
    mix([70.0, 70.0, 75.0]) // asphalt
}

fn frame_rng(seed: u64, index: u64) -> Rng {
    Rng::new(seed.wrapping_mul(0x1000_0000_01B3).wrapping_add(index))
}

/// The scene of frame `index` of world `seed` (what `synth_frame` renders), without rendering it.
pub fn scene_of(seed: u64, index: u64, world: World) -> Scene {
    Scene::random_in(&mut frame_rng(seed, index), world)
}

/// Options of `ogd data synth`.
#[derive(Debug, Clone, Copy)]
pub struct SynthOptions {
    pub seed: u64,
    pub width: u32,
    pub height: u32,
    pub jpeg_quality: u8,
    /// The validation split has rated trajectories.
    pub rated: bool,
    pub world: World,
}

/// Frame `index` of the world of `opts.seed`: the same for the same (seed, index), whatever else is
/// generated.
pub fn synth_frame(opts: &SynthOptions, index: u64) -> (E2eFrame, Scene) {
    let mut rng = frame_rng(opts.seed, index);
    let scene = Scene::random_in(&mut rng, opts.world);
    let rig = camera_rig(opts.width, opts.height);
    let mut images = Vec::with_capacity(rig.len());
    for cam in &rig {
        let rgb = render(&scene, cam);
        let mut jpeg = Vec::new();
        jpeg_encoder::Encoder::new(&mut jpeg, opts.jpeg_quality)
            .encode(&rgb, cam.width as u16, cam.height as u16, jpeg_encoder::ColorType::Rgb)
            .expect("encoding an in-memory RGB image");
        images.push(CameraImage { name: cam.name, image: jpeg });
    }
    let preference = if opts.rated { scene.rated_trajectories(&mut rng) } else { Vec::new() };
    let frame = E2eFrame {
        name: format!("{}{:016x}-{index:06}", opts.world.name_prefix(), opts.seed),
        timestamp_micros: 1_700_000_000_000_000 + index as i64 * 250_000,
        calibrations: rig.iter().map(Camera::calibration).collect(),
        images,
        future: scene.future_states(),
        past: scene.past_states(),
        intent: Some(scene.intent),
        preference,
    };
    (frame, scene)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn road_coordinates_invert() {
        for k in [0.0, 0.015, -0.02] {
            for (s, e) in [(5.0, 0.0), (30.0, 1.2), (60.0, -1.5), (12.0, 3.7)] {
                let (x, y, _) = road_point(k, s, e);
                let (s2, e2) = road_coords(k, x, y);
                assert!((s - s2).abs() < 1e-9 && (e - e2).abs() < 1e-9, "k {k}: ({s}, {e}) -> ({s2}, {e2})");
            }
        }
    }

    #[test]
    fn stopping_scenes_stop_before_the_hazard() {
        let mut rng = Rng::new(3);
        let mut seen = 0;
        for _ in 0..400 {
            let sc = Scene::random(&mut rng);
            let arc = sc.expert_arc();
            assert!(arc.windows(2).all(|w| w[1] >= w[0] - 1e-12), "never reverses");
            match sc.hazard {
                Hazard::StopLine { s } | Hazard::Pedestrian { s } => {
                    assert!(arc[FUTURE - 1] <= s, "{sc:?}: ends at {} past {s}", arc[FUTURE - 1]);
                    seen += 1;
                }
                Hazard::Lead { s, speed } => {
                    for (i, a) in arc.iter().enumerate() {
                        assert!(*a < s + speed * DT * (i + 1) as f64 - 2.25, "runs into the lead car");
                    }
                }
                Hazard::Free => assert!(arc[FUTURE - 1] > 0.0),
                Hazard::Light { .. } => unreachable!("the plain world has no lights"),
            }
        }
        assert!(seen > 100);
    }

    #[test]
    fn the_signals_world_stops_at_red_and_keeps_the_plain_world_s_other_frames() {
        let (mut red, mut green) = (0, 0);
        for i in 0..400 {
            let (plain, sig) = (scene_of(4, i, World::Plain), scene_of(4, i, World::Signals));
            match sig.hazard {
                Hazard::Light { s, red: r } => {
                    assert!(matches!(plain.hazard, Hazard::Free | Hazard::StopLine { .. }), "{plain:?}");
                    let arc = sig.expert_arc();
                    if r {
                        assert!(arc[FUTURE - 1] <= s, "stops before the line at {s}: {arc:?}");
                        red += 1;
                    } else {
                        assert_eq!(arc, sig.plan_arc(Hazard::Free, 1.0), "green: drives on");
                        green += 1;
                    }
                    assert_eq!(sig.objects.iter().filter(|o| o.kind == ObjectKind::Signal).count(), 2, "pole and lamp");
                    assert!(!sig.objects.iter().any(|o| o.kind == ObjectKind::StopSign));
                }
                _ => assert_eq!(sig, plain, "frame {i}: not a light, the plain world's scene"),
            }
        }
        assert!(red > 60 && green > 60, "{red} red, {green} green of 400");
        // The lamp's colour is in the front camera's picture: red and green lamps render differently.
        let light = |red: bool| (0..400).map(|i| scene_of(4, i, World::Signals)).find(|s| matches!(s.hazard, Hazard::Light { s: d, red: r } if r == red && d < 30.0)).unwrap();
        let cam = camera_rig(240, 240)[0];
        let lamp_px = |sc: &Scene, c: [u8; 3]| render(sc, &cam).chunks(3).filter(|p| p.iter().zip(c).all(|(a, b)| (*a as i32 - b as i32).abs() < 40)).count();
        assert!(lamp_px(&light(true), [235, 25, 25]) > 0 && lamp_px(&light(false), [25, 215, 60]) > 0);
    }

    #[test]
    fn past_is_kinematically_consistent() {
        let sc = Scene::random(&mut Rng::new(9));
        let p = sc.past_states();
        assert_eq!(p.pos_x.len(), PAST);
        assert!(p.pos_x[PAST - 1].abs() < 1e-6 && p.pos_y[PAST - 1].abs() < 1e-6, "ends at the origin");
        // Finite differences of positions match the velocities (within the step's curvature error).
        for i in 1..PAST {
            let vx = (p.pos_x[i] - p.pos_x[i - 1]) as f64 / DT;
            let mid = 0.5 * (p.vel_x[i] + p.vel_x[i - 1]) as f64;
            assert!((vx - mid).abs() < 0.1 + 0.05 * mid.abs(), "step {i}: {vx} vs {mid}");
        }
    }

    #[test]
    fn frames_are_deterministic_and_show_the_stop_line() {
        let opts = SynthOptions { seed: 5, width: 96, height: 64, jpeg_quality: 90, rated: true, world: World::Plain };
        let (a, _) = synth_frame(&opts, 7);
        let (b, _) = synth_frame(&opts, 7);
        assert_eq!(a, b);
        assert_eq!(a.preference.len(), 3);
        assert_eq!(a.images.len(), 5);
        // A straight road with a stop line 15 m ahead: the front camera sees white across the lane.
        let sign = Object { s: 15.0, e: -2.75, length: 0.1, width: 0.9, base: 1.4, height: 2.3, color: [210, 30, 30], kind: ObjectKind::StopSign };
        let sc = Scene { curvature: 0.0, speed_limit: 11.0, speed: 8.0, accel: 0.0, hazard: Hazard::StopLine { s: 15.0 }, objects: vec![sign], intent: Intent::GoStraight };
        let cam = camera_rig(160, 96)[0];
        let with = render(&sc, &cam);
        let without = render(&Scene { hazard: Hazard::Free, objects: vec![], ..sc.clone() }, &cam);
        let white = |img: &[u8]| img.chunks(3).filter(|p| p.iter().all(|&c| c > 200)).count();
        let red = |img: &[u8]| img.chunks(3).filter(|p| p[0] > 150 && p[1] < 60 && p[2] < 60).count();
        assert!(white(&with) > white(&without) + 20, "stop line: {} vs {} white pixels", white(&with), white(&without));
        assert!(red(&with) > 10 && red(&without) == 0, "stop sign: {} red pixels", red(&with));
    }
}
