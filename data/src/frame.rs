//! WOD-E2E messages (`waymo.open_dataset`, proto2): E2EDFrame in both directions, and the challenge
//! submission out. Field numbers from shared/specs/waymo-e2e.md; only what the stages use is kept,
//! everything else is skipped whatever its wire type.

use crate::proto::{Reader, WireResult, Writer, LEN};

/// The route command of a frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Intent {
    Unknown = 0,
    GoStraight = 1,
    GoLeft = 2,
    GoRight = 3,
}

impl Intent {
    pub fn from_i64(v: i64) -> Intent {
        match v {
            1 => Intent::GoStraight,
            2 => Intent::GoLeft,
            3 => Intent::GoRight,
            _ => Intent::Unknown,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Intent::Unknown => "UNKNOWN",
            Intent::GoStraight => "GO_STRAIGHT",
            Intent::GoLeft => "GO_LEFT",
            Intent::GoRight => "GO_RIGHT",
        }
    }
}

/// CameraName enum value.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct CameraName(pub i32);

impl CameraName {
    pub const FRONT: CameraName = CameraName(1);
    pub const FRONT_LEFT: CameraName = CameraName(2);
    pub const FRONT_RIGHT: CameraName = CameraName(3);
    pub const SIDE_LEFT: CameraName = CameraName(4);
    pub const SIDE_RIGHT: CameraName = CameraName(5);
    pub const REAR_LEFT: CameraName = CameraName(6);
    pub const REAR: CameraName = CameraName(7);
    pub const REAR_RIGHT: CameraName = CameraName(8);
    const NAMES: [&'static str; 9] =
        ["UNKNOWN", "FRONT", "FRONT_LEFT", "FRONT_RIGHT", "SIDE_LEFT", "SIDE_RIGHT", "REAR_LEFT", "REAR", "REAR_RIGHT"];

    /// The enum's name ("FRONT", ...), or "CAMERA_<n>" for a value the schema does not know.
    pub fn name(self) -> String {
        usize::try_from(self.0).ok().and_then(|i| Self::NAMES.get(i)).map(|s| s.to_string()).unwrap_or_else(|| format!("CAMERA_{}", self.0))
    }

    pub fn parse(s: &str) -> Option<CameraName> {
        Self::NAMES.iter().position(|n| *n == s).map(|i| CameraName(i as i32))
    }
}

/// EgoTrajectoryStates: positions (and for the past, velocities and accelerations) per step.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct EgoStates {
    pub pos_x: Vec<f32>,
    pub pos_y: Vec<f32>,
    pub pos_z: Vec<f32>,
    pub vel_x: Vec<f32>,
    pub vel_y: Vec<f32>,
    pub accel_x: Vec<f32>,
    pub accel_y: Vec<f32>,
    /// Rater label of a preference trajectory (valid in [0, 10]; -1 or absent: not rated).
    pub preference_score: Option<f32>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct CameraCalibration {
    pub name: CameraName,
    /// [f_u, f_v, c_u, c_v, k1, k2, p1, p2, k3].
    pub intrinsic: Vec<f64>,
    /// Camera to vehicle, 4x4 row-major.
    pub extrinsic: Vec<f64>,
    pub width: i32,
    pub height: i32,
}

#[derive(Debug, Clone, PartialEq)]
pub struct CameraImage {
    pub name: CameraName,
    /// JPEG bytes.
    pub image: Vec<u8>,
}

/// One E2EDFrame.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct E2eFrame {
    /// context.name: the unique frame id submissions refer to.
    pub name: String,
    pub timestamp_micros: i64,
    pub calibrations: Vec<CameraCalibration>,
    pub images: Vec<CameraImage>,
    /// 20 future positions at 4 Hz (empty in the test split).
    pub future: EgoStates,
    /// 16 past states, oldest first.
    pub past: EgoStates,
    pub intent: Option<Intent>,
    /// Rated trajectories (up to 3, often 21 points).
    pub preference: Vec<EgoStates>,
}

impl E2eFrame {
    pub fn intent(&self) -> Intent {
        self.intent.unwrap_or(Intent::Unknown)
    }

    /// The image of camera `name` with its calibration, matched by name, not by list position.
    pub fn camera(&self, name: CameraName) -> Option<(&CameraImage, Option<&CameraCalibration>)> {
        let img = self.images.iter().find(|i| i.name == name)?;
        Some((img, self.calibrations.iter().find(|c| c.name == name)))
    }

    pub fn decode(bytes: &[u8]) -> WireResult<E2eFrame> {
        let mut r = Reader::new(bytes, "E2EDFrame");
        let mut f = E2eFrame::default();
        while let Some((n, w)) = r.tag()? {
            match n {
                1 => {
                    r.expect(w, LEN, "frame")?;
                    decode_frame(&mut r.message("frame")?, &mut f)?;
                }
                5 => {
                    r.expect(w, LEN, "future_states")?;
                    f.future = decode_states(&mut r.message("future_states")?)?;
                }
                6 => {
                    r.expect(w, LEN, "past_states")?;
                    f.past = decode_states(&mut r.message("past_states")?)?;
                }
                7 => f.intent = Some(Intent::from_i64(r.int(w, "intent")?)),
                8 => {
                    r.expect(w, LEN, "preference_trajectories")?;
                    f.preference.push(decode_states(&mut r.message("preference_trajectories")?)?);
                }
                _ => r.skip(n, w)?,
            }
        }
        Ok(f)
    }

    pub fn encode(&self) -> Vec<u8> {
        let mut frame = Writer::default();
        let mut ctx = Writer::default();
        ctx.bytes(1, self.name.as_bytes());
        for c in &self.calibrations {
            let mut m = Writer::default();
            m.int(1, c.name.0 as i64);
            m.unpacked_doubles(2, &c.intrinsic); // not packed in the proto2 schema
            let mut ext = Writer::default();
            ext.unpacked_doubles(1, &c.extrinsic);
            m.message(3, ext);
            m.int(4, c.width as i64);
            m.int(5, c.height as i64);
            ctx.message(2, m);
        }
        frame.message(1, ctx);
        frame.int(2, self.timestamp_micros);
        for img in &self.images {
            let mut m = Writer::default();
            m.int(1, img.name.0 as i64);
            m.bytes(2, &img.image);
            frame.message(4, m);
        }
        let mut out = Writer::default();
        out.message(1, frame);
        out.message(5, encode_states(&self.future));
        out.message(6, encode_states(&self.past));
        if let Some(i) = self.intent {
            out.int(7, i as i64);
        }
        for p in &self.preference {
            out.message(8, encode_states(p));
        }
        out.buf
    }
}

fn decode_frame(r: &mut Reader, f: &mut E2eFrame) -> WireResult<()> {
    while let Some((n, w)) = r.tag()? {
        match n {
            1 => {
                r.expect(w, LEN, "context")?;
                let mut c = r.message("context")?;
                while let Some((n, w)) = c.tag()? {
                    match n {
                        1 => {
                            c.expect(w, LEN, "name")?;
                            f.name = c.string("name")?;
                        }
                        2 => {
                            c.expect(w, LEN, "camera_calibrations")?;
                            f.calibrations.push(decode_calibration(&mut c.message("camera_calibrations")?)?);
                        }
                        _ => c.skip(n, w)?,
                    }
                }
            }
            2 => f.timestamp_micros = r.int(w, "timestamp_micros")?,
            4 => {
                r.expect(w, LEN, "images")?;
                let mut m = r.message("images")?;
                let mut img = CameraImage { name: CameraName(0), image: Vec::new() };
                while let Some((n, w)) = m.tag()? {
                    match n {
                        1 => img.name = CameraName(m.int(w, "name")? as i32),
                        2 => {
                            m.expect(w, LEN, "image")?;
                            img.image = m.bytes("image")?.to_vec();
                        }
                        _ => m.skip(n, w)?,
                    }
                }
                f.images.push(img);
            }
            _ => r.skip(n, w)?,
        }
    }
    Ok(())
}

fn decode_calibration(m: &mut Reader) -> WireResult<CameraCalibration> {
    let mut c = CameraCalibration { name: CameraName(0), intrinsic: Vec::new(), extrinsic: Vec::new(), width: 0, height: 0 };
    while let Some((n, w)) = m.tag()? {
        match n {
            1 => c.name = CameraName(m.int(w, "name")? as i32),
            2 => m.doubles(w, "intrinsic", &mut c.intrinsic)?,
            3 => {
                m.expect(w, LEN, "extrinsic")?;
                let mut t = m.message("extrinsic")?;
                while let Some((n, w)) = t.tag()? {
                    if n == 1 {
                        t.doubles(w, "transform", &mut c.extrinsic)?;
                    } else {
                        t.skip(n, w)?;
                    }
                }
            }
            4 => c.width = m.int(w, "width")? as i32,
            5 => c.height = m.int(w, "height")? as i32,
            _ => m.skip(n, w)?,
        }
    }
    Ok(c)
}

fn decode_states(m: &mut Reader) -> WireResult<EgoStates> {
    let mut s = EgoStates::default();
    while let Some((n, w)) = m.tag()? {
        match n {
            1 => m.floats(w, "pos_x", &mut s.pos_x)?,
            2 => m.floats(w, "pos_y", &mut s.pos_y)?,
            3 => m.floats(w, "pos_z", &mut s.pos_z)?,
            4 => m.floats(w, "vel_x", &mut s.vel_x)?,
            5 => m.floats(w, "vel_y", &mut s.vel_y)?,
            6 => m.floats(w, "accel_x", &mut s.accel_x)?,
            7 => m.floats(w, "accel_y", &mut s.accel_y)?,
            8 => {
                let mut v = Vec::new();
                m.floats(w, "preference_score", &mut v)?;
                s.preference_score = v.last().copied();
            }
            _ => m.skip(n, w)?,
        }
    }
    Ok(s)
}

fn encode_states(s: &EgoStates) -> Writer {
    let mut w = Writer::default();
    w.packed_floats(1, &s.pos_x);
    w.packed_floats(2, &s.pos_y);
    w.packed_floats(3, &s.pos_z);
    w.packed_floats(4, &s.vel_x);
    w.packed_floats(5, &s.vel_y);
    w.packed_floats(6, &s.accel_x);
    w.packed_floats(7, &s.accel_y);
    if let Some(p) = s.preference_score {
        w.float(8, p);
    }
    w
}

/// One frame's predicted trajectory for the challenge.
#[derive(Debug, Clone, PartialEq)]
pub struct FramePrediction {
    pub frame_name: String,
    pub pos_x: [f32; 20],
    pub pos_y: [f32; 20],
}

/// E2EDChallengeSubmission (written in parts, then archived, by the predict stage).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Submission {
    pub predictions: Vec<FramePrediction>,
    pub account_name: String,
    pub unique_method_name: String,
    pub authors: Vec<String>,
    pub affiliation: String,
    pub description: String,
    pub method_link: String,
    pub uses_public_model_pretraining: bool,
    /// e.g. "9B".
    pub num_model_parameters: String,
    pub public_model_names: Vec<String>,
}

impl Submission {
    pub fn encode(&self) -> Vec<u8> {
        let mut w = Writer::default();
        for p in &self.predictions {
            let mut traj = Writer::default();
            traj.packed_floats(1, &p.pos_x);
            traj.packed_floats(2, &p.pos_y);
            let mut m = Writer::default();
            m.bytes(1, p.frame_name.as_bytes());
            m.message(2, traj);
            w.message(1, m);
        }
        w.int(2, 1); // E2ED_SUBMISSION
        w.bytes(3, self.account_name.as_bytes());
        w.bytes(4, self.unique_method_name.as_bytes());
        for a in &self.authors {
            w.bytes(5, a.as_bytes());
        }
        w.bytes(6, self.affiliation.as_bytes());
        w.bytes(7, self.description.as_bytes());
        w.bytes(8, self.method_link.as_bytes());
        w.int(11, self.uses_public_model_pretraining as i64);
        w.bytes(12, self.num_model_parameters.as_bytes());
        for n in &self.public_model_names {
            w.bytes(13, n.as_bytes());
        }
        w.buf
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::proto::I64;

    /// A frame encoded by hand the other way round: unpacked floats, packed doubles, unknown fields of
    /// every wire type (varint, 64-bit, bytes, group, 32-bit) at several levels, images before
    /// calibrations and in another order.
    #[test]
    fn decodes_hand_encoded_bytes_with_unknown_fields() {
        let mut ctx = Writer::default();
        ctx.bytes(1, b"seg-0001");
        ctx.int(3, 77); // unused field
        let mut cal = Writer::default();
        cal.int(1, 2);
        // packed intrinsics (the schema says unpacked: both must decode)
        cal.tag(2, LEN);
        cal.varint(16);
        cal.buf.extend_from_slice(&1000.5f64.to_le_bytes());
        cal.buf.extend_from_slice(&900.25f64.to_le_bytes());
        cal.int(4, 640);
        cal.int(5, 480);
        cal.tag(9, 3); // unknown group with content
        cal.int(1, 5);
        cal.tag(9, 4);
        ctx.message(2, cal);
        let mut frame = Writer::default();
        frame.message(1, ctx);
        frame.tag(5, 1); // lidar placeholder as fixed64
        frame.buf.extend_from_slice(&0u64.to_le_bytes());
        let mut img = Writer::default();
        img.bytes(2, b"\xFF\xD8jpeg");
        img.int(1, 2);
        img.tag(5, I64);
        img.buf.extend_from_slice(&1.5f64.to_le_bytes());
        frame.message(4, img);
        let mut past = Writer::default();
        for v in [1.0f32, 2.0, 3.0] {
            past.float(1, v); // unpacked
        }
        past.packed_floats(4, &[0.5, 0.25]);
        past.tag(15, 5);
        past.buf.extend_from_slice(&7u32.to_le_bytes());
        let mut top = Writer::default();
        top.message(1, frame);
        top.message(6, past);
        top.int(7, 2);
        top.bytes(99, b"future extension");
        let mut pref = Writer::default();
        pref.packed_floats(1, &[4.0]);
        pref.float(8, 7.5);
        top.message(8, pref);

        let f = E2eFrame::decode(&top.buf).unwrap();
        assert_eq!(f.name, "seg-0001");
        assert_eq!(f.intent(), Intent::GoLeft);
        assert_eq!(f.past.pos_x, vec![1.0, 2.0, 3.0]);
        assert_eq!(f.past.vel_x, vec![0.5, 0.25]);
        assert_eq!(f.preference[0].preference_score, Some(7.5));
        let (image, cal) = f.camera(CameraName::FRONT_LEFT).unwrap();
        assert_eq!(image.image, b"\xFF\xD8jpeg");
        let cal = cal.unwrap();
        assert_eq!((cal.width, cal.height, cal.intrinsic.clone()), (640, 480, vec![1000.5, 900.25]));
        assert_eq!(CameraName::FRONT_LEFT.name(), "FRONT_LEFT");
    }

    #[test]
    fn encode_decode_round_trip() {
        let f = E2eFrame {
            name: "x".into(),
            timestamp_micros: 1_700_000_000_000_000,
            calibrations: vec![CameraCalibration { name: CameraName::FRONT, intrinsic: vec![1.0; 9], extrinsic: vec![0.0; 16], width: 8, height: 4 }],
            images: vec![CameraImage { name: CameraName::FRONT, image: vec![1, 2, 3] }],
            future: EgoStates { pos_x: vec![1.0; 20], pos_y: vec![0.5; 20], ..Default::default() },
            past: EgoStates { pos_x: vec![-1.0; 16], vel_x: vec![3.0; 16], ..Default::default() },
            intent: Some(Intent::GoRight),
            preference: vec![EgoStates { pos_x: vec![2.0; 21], pos_y: vec![0.0; 21], preference_score: Some(9.0), ..Default::default() }],
        };
        assert_eq!(E2eFrame::decode(&f.encode()).unwrap(), f);
    }

    #[test]
    fn submission_encodes_the_schema_fields() {
        let sub = Submission {
            predictions: vec![FramePrediction { frame_name: "seg-1".into(), pos_x: [1.5; 20], pos_y: [-0.5; 20] }],
            account_name: "a@b".into(),
            unique_method_name: "ogd".into(),
            authors: vec!["x".into(), "y".into()],
            num_model_parameters: "9B".into(),
            uses_public_model_pretraining: true,
            ..Default::default()
        };
        let bytes = sub.encode();
        let mut r = Reader::new(&bytes, "E2EDChallengeSubmission");
        let (mut names, mut xs, mut authors, mut kind, mut params) = (Vec::new(), Vec::new(), 0, 0, String::new());
        while let Some((n, w)) = r.tag().unwrap() {
            match n {
                1 => {
                    let mut p = r.message("predictions").unwrap();
                    while let Some((n, w)) = p.tag().unwrap() {
                        match n {
                            1 => names.push(p.string("frame_name").unwrap()),
                            2 => {
                                let mut t = p.message("trajectory").unwrap();
                                while let Some((n, w)) = t.tag().unwrap() {
                                    if n == 1 { t.floats(w, "pos_x", &mut xs).unwrap() } else { t.skip(n, w).unwrap() }
                                }
                            }
                            _ => p.skip(n, w).unwrap(),
                        }
                    }
                }
                2 => kind = r.int(w, "submission_type").unwrap(),
                5 => { r.string("authors").unwrap(); authors += 1 }
                12 => params = r.string("num_model_parameters").unwrap(),
                _ => r.skip(n, w).unwrap(),
            }
        }
        assert_eq!((names, xs, authors, kind, params.as_str()), (vec!["seg-1".to_string()], vec![1.5f32; 20], 2, 1, "9B"));
    }

    #[test]
    fn truncated_message_names_the_field() {
        let mut top = Writer::default();
        let mut past = Writer::default();
        past.packed_floats(1, &[1.0, 2.0]);
        top.message(6, past);
        let n = top.buf.len();
        let e = E2eFrame::decode(&top.buf[..n - 2]).unwrap_err();
        assert!(e.field.starts_with("E2EDFrame"), "{e}");
    }
}
