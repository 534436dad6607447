//! The reasoning set: one JSON line per frame, the teacher's reflective reasoning for it.
//!
//! `{"frame", "shard", "offset", "intent", "waypoints_text", "reasoning", "teacher", "prompt_version"}`.
//! Lines are appended with one write each and synced in batches; a crash can leave at most a torn last
//! line (no newline), which the reader ignores and the writer cuts off before appending, so the set is
//! never unreadable and a resumed run skips the frames already present.

use std::collections::HashSet;
use std::fs::{File, OpenOptions};
use std::io::{Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::frame::{E2eFrame, Intent};
use crate::synth::{Hazard, ObjectKind, Scene};
use crate::verbalize::verbalize;
use crate::{DataError, Result};

/// The prompt version of the template teacher (bump when its text changes).
pub const TEMPLATE_PROMPT_VERSION: &str = "template-v1";

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReasoningRecord {
    /// The frame's context.name.
    pub frame: String,
    /// The shard file and record offset the frame came from.
    pub shard: String,
    pub offset: u64,
    pub intent: String,
    /// The verbalized expert trajectory that guided the teacher.
    pub waypoints_text: String,
    pub reasoning: String,
    pub teacher: String,
    pub prompt_version: String,
}

/// Read the complete lines of a reasoning set. A torn last line (no newline) is ignored; a complete
/// line that does not parse is an error naming the file and line.
pub fn read_set(path: &Path) -> Result<Vec<ReasoningRecord>> {
    match std::fs::read(path) {
        Ok(bytes) => Ok(parse_set(&bytes, path)?.0),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(Vec::new()),
        Err(e) => Err(DataError::io(path, e)),
    }
}

/// The records of the complete lines of `bytes`, and the length of those lines.
fn parse_set(bytes: &[u8], path: &Path) -> Result<(Vec<ReasoningRecord>, u64)> {
    let complete = bytes.iter().rposition(|&b| b == b'\n').map(|i| i + 1).unwrap_or(0);
    let mut out = Vec::new();
    for (n, line) in bytes[..complete].split(|&b| b == b'\n').filter(|l| !l.is_empty()).enumerate() {
        let rec = serde_json::from_slice(line).map_err(|e| DataError::BadInput {
            what: format!("{}: line {}", path.display(), n + 1),
            message: format!("not a reasoning record: {e}"),
        })?;
        out.push(rec);
    }
    Ok((out, complete as u64))
}

/// Appends records; knows which frames are present, so a resumed run skips them.
pub struct SetWriter {
    path: PathBuf,
    file: File,
    present: HashSet<String>,
    unsynced: usize,
}

impl SetWriter {
    /// Open (or create) `path`, cutting off a torn last line.
    pub fn open(path: &Path) -> Result<SetWriter> {
        let mut file = OpenOptions::new().create(true).read(true).write(true).truncate(false).open(path).map_err(|e| DataError::io(path, e))?;
        let mut bytes = Vec::new();
        std::io::Read::read_to_end(&mut file, &mut bytes).map_err(|e| DataError::io(path, e))?;
        let (existing, keep) = parse_set(&bytes, path)?;
        if keep < bytes.len() as u64 {
            tracing::warn!("{}: cutting a torn last line of {} bytes", path.display(), bytes.len() as u64 - keep);
            file.set_len(keep).map_err(|e| DataError::io(path, e))?;
        }
        file.seek(SeekFrom::End(0)).map_err(|e| DataError::io(path, e))?;
        let present = existing.into_iter().map(|r| r.frame).collect();
        Ok(SetWriter { path: path.to_path_buf(), file, present, unsynced: 0 })
    }

    pub fn contains(&self, frame: &str) -> bool {
        self.present.contains(frame)
    }

    pub fn len(&self) -> usize {
        self.present.len()
    }

    pub fn is_empty(&self) -> bool {
        self.present.is_empty()
    }

    /// Append one record as one write of one line.
    pub fn append(&mut self, rec: &ReasoningRecord) -> Result<()> {
        let mut line = serde_json::to_string(rec).expect("serializable");
        line.push('\n');
        self.file.write_all(line.as_bytes()).map_err(|e| DataError::io(&self.path, e))?;
        self.present.insert(rec.frame.clone());
        self.unsynced += 1;
        if self.unsynced >= 64 {
            self.sync()?;
        }
        Ok(())
    }

    pub fn sync(&mut self) -> Result<()> {
        self.file.sync_data().map_err(|e| DataError::io(&self.path, e))?;
        self.unsynced = 0;
        Ok(())
    }
}

impl Drop for SetWriter {
    fn drop(&mut self) {
        let _ = self.file.sync_data();
    }
}

/// The expert's future as 20 waypoints, if the frame has it.
pub fn expert_waypoints(frame: &E2eFrame) -> Option<[[f64; 2]; 20]> {
    (frame.future.pos_x.len() == 20 && frame.future.pos_y.len() == 20)
        .then(|| std::array::from_fn(|i| [frame.future.pos_x[i] as f64, frame.future.pos_y[i] as f64]))
}

/// The ego speed at t = 0 (the last past state), m/s.
pub fn speed_of(frame: &E2eFrame) -> f64 {
    match (frame.past.vel_x.last(), frame.past.vel_y.last()) {
        (Some(&x), Some(&y)) => (x as f64).hypot(y as f64),
        _ => 0.0,
    }
}

fn intent_words(i: Intent) -> &'static str {
    match i {
        Intent::GoStraight => "continue straight",
        Intent::GoLeft => "follow the road to the left",
        Intent::GoRight => "follow the road to the right",
        Intent::Unknown => "follow the road",
    }
}

/// Which template teacher writes the reasoning.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TemplateStyle {
    /// Outcome-guided, three rounds: observe, reflect on the expert's outcome, decide (the verbalized
    /// expert trajectory).
    Reflective,
    /// The paper's "standard reasoning" ablation: one round from the scene alone (observe, decide),
    /// with no access to the expert's trajectory.
    SingleRound,
}

impl TemplateStyle {
    pub fn teacher(self) -> &'static str {
        match self {
            TemplateStyle::Reflective => "template",
            TemplateStyle::SingleRound => "template-single",
        }
    }
    pub fn prompt_version(self) -> &'static str {
        match self {
            TemplateStyle::Reflective => TEMPLATE_PROMPT_VERSION,
            TemplateStyle::SingleRound => "template-single-v1",
        }
    }
}

/// The template teacher's reasoning from the synthetic world's scene facts: reflective, three rounds
/// ending in the verbalized expert trajectory `waypoints_text`, or single-round from the scene alone.
pub fn template_reasoning(frame: &E2eFrame, scene: &Scene, waypoints_text: &str, style: TemplateStyle) -> String {
    let v = speed_of(frame);
    let road = match scene.curvature {
        k if k > 0.006 => "a two-lane road curving left",
        k if k < -0.006 => "a two-lane road curving right",
        k if k.abs() > 0.002 => "a two-lane road with a gentle bend",
        _ => "a straight two-lane road",
    };
    let oncoming = scene.objects.iter().filter(|o| o.kind == ObjectKind::Vehicle && o.e > 1.0).count();
    let mut observe = format!("I am driving at {v:.1} m/s on {road}; the limit here is about {:.0} m/s.", scene.speed_limit);
    let (ahead, reflect) = match scene.hazard {
        Hazard::Free => (
            "My lane ahead is clear.".to_string(),
            "Nothing in my lane constrains me, so the expert keeps to the lane and settles at the speed limit.".to_string(),
        ),
        Hazard::StopLine { s } => (
            format!("There is a stop sign and a stop line about {s:.0} m ahead in my lane."),
            "The stop line requires a full stop before it, so the expert brakes smoothly and comes to rest short of the line.".to_string(),
        ),
        Hazard::Pedestrian { s } => (
            format!("A pedestrian is crossing my lane about {s:.0} m ahead."),
            "The pedestrian has the right of way and is in my path, so the expert slows down and stops before reaching them.".to_string(),
        ),
        Hazard::Lead { s, speed } => (
            format!("A vehicle is ahead in my lane, about {s:.0} m away, moving at roughly {speed:.1} m/s."),
            format!(
                "The lead vehicle is slower than me ({speed:.1} vs {v:.1} m/s), so the expert eases off to keep a safe following gap instead of closing in."
            ),
        ),
        Hazard::Light { s, red } => {
            // The single-round teacher reads the lamp without the outcome to check it by: far away it
            // sometimes reads it wrong, and its decision follows what it read.
            let seen = if style == TemplateStyle::SingleRound && misreads_light(&frame.name, s) { !red } else { red };
            (
                format!("There is a traffic light over a stop line about {s:.0} m ahead; the light is {}.", if seen { "red" } else { "green" }),
                if red {
                    "The light is red, so the expert brakes smoothly and stops short of the line.".to_string()
                } else {
                    "The light is green, so the expert drives through and settles at the speed limit.".to_string()
                },
            )
        }
    };
    let seen_red = match scene.hazard {
        Hazard::Light { s, red } => Some(if style == TemplateStyle::SingleRound && misreads_light(&frame.name, s) { !red } else { red }),
        _ => None,
    };
    observe.push(' ');
    observe.push_str(&ahead);
    if oncoming > 0 {
        observe.push_str(&format!(" {oncoming} oncoming vehicle{} in the other lane do{} not affect my lane.", if oncoming > 1 { "s" } else { "" }, if oncoming > 1 { "" } else { "es" }));
    }
    if style == TemplateStyle::SingleRound {
        // What a driver would decide from the scene alone, without the expert's outcome.
        let decision = match scene.hazard {
            Hazard::Free => "keep my lane and hold my speed",
            Hazard::StopLine { .. } => "slow down and stop at the line",
            Hazard::Pedestrian { .. } => "slow down for the pedestrian",
            Hazard::Lead { .. } => "follow the vehicle ahead",
            Hazard::Light { .. } if seen_red == Some(true) => "slow down and stop at the red light",
            Hazard::Light { .. } => "drive through on green and hold my speed",
        };
        return format!("Observation: {observe} My route is to {}.\nDecision: {decision}.", intent_words(frame.intent()));
    }
    format!(
        "Observation: {observe} My route is to {}.\nReflection: {reflect}\nDecision: {waypoints_text}.",
        intent_words(frame.intent())
    )
}

/// The scene of a synthetic frame, regenerated from its name (`synth-<seed hex>-<index>`).
pub fn synthetic_scene(frame_name: &str) -> Option<Scene> {
    let rest = frame_name.strip_prefix("synth-")?;
    let (world, rest) = match rest.strip_prefix("signals-") {
        Some(r) => (crate::synth::World::Signals, r),
        None => (crate::synth::World::Plain, rest),
    };
    let (seed, index) = rest.split_once('-')?;
    let seed = u64::from_str_radix(seed, 16).ok()?;
    let index: u64 = index.parse().ok()?;
    Some(crate::synth::scene_of(seed, index, world))
}

/// Whether the single-round teacher, with no expert outcome to check against, misreads the light of
/// `frame_name` at `distance` m: never within 25 m, then more often the farther the lamp (a third of
/// the way at 45 m, up to a half), by a hash of the frame's name so the same frame is misread on every
/// run. A light's state is what the outcome settles: the reflective teacher never misreads it.
pub fn misreads_light(frame_name: &str, distance: f64) -> bool {
    let p = ((distance - 25.0) / 60.0).clamp(0.0, 0.5);
    // FNV-1a of the name, mixed by the world's SplitMix64 (FNV alone leaves the high bits of similar
    // names alike).
    let h = frame_name.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| (h ^ b as u64).wrapping_mul(0x100_0000_01b3));
    crate::synth::Rng::new(h).uniform(0.0, 1.0) < p
}

/// A reasoning record for `frame` by the template teacher; None when the frame has no expert future.
pub fn template_record(frame: &E2eFrame, shard: &Path, offset: u64, style: TemplateStyle) -> Result<Option<ReasoningRecord>> {
    let Some(wp) = expert_waypoints(frame) else { return Ok(None) };
    let scene = synthetic_scene(&frame.name).ok_or_else(|| DataError::BadInput {
        what: format!("{}: frame {:?} at offset {offset}", shard.display(), frame.name),
        message: "the template teacher knows only frames of the synthetic world (ogd data synth); real frames need a model teacher".into(),
    })?;
    let text = verbalize(&wp, speed_of(frame));
    Ok(Some(ReasoningRecord {
        frame: frame.name.clone(),
        shard: shard.display().to_string(),
        offset,
        intent: frame.intent().name().to_string(),
        reasoning: template_reasoning(frame, &scene, &text, style),
        waypoints_text: text,
        teacher: style.teacher().into(),
        prompt_version: style.prompt_version().into(),
    }))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synth::{synth_frame, SynthOptions};

    /// The path `name` in a fresh folder of the test's own, removed with the returned guard.
    fn tmp(name: &str) -> (tempfile::TempDir, PathBuf) {
        let dir = tempfile::Builder::new().prefix("ogd-reasoning-").tempdir().unwrap();
        let p = dir.path().join(name);
        (dir, p)
    }

    fn rec(i: u32) -> ReasoningRecord {
        ReasoningRecord {
            frame: format!("f{i}"),
            shard: "s".into(),
            offset: i as u64,
            intent: "GO_STRAIGHT".into(),
            waypoints_text: "go straight 10 m".into(),
            reasoning: "r\n\"quoted\"".into(),
            teacher: "template".into(),
            prompt_version: TEMPLATE_PROMPT_VERSION.into(),
        }
    }

    #[test]
    fn torn_line_is_ignored_then_cut_and_frames_resume() {
        let (_dir, p) = tmp("torn");
        {
            let mut w = SetWriter::open(&p).unwrap();
            w.append(&rec(0)).unwrap();
            w.append(&rec(1)).unwrap();
        }
        // A crash in the middle of the third write.
        let mut f = OpenOptions::new().append(true).open(&p).unwrap();
        f.write_all(br#"{"frame": "f2", "sha"#).unwrap();
        drop(f);
        assert_eq!(read_set(&p).unwrap(), vec![rec(0), rec(1)]);
        let mut w = SetWriter::open(&p).unwrap();
        assert!(w.contains("f1") && !w.contains("f2"));
        w.append(&rec(2)).unwrap();
        drop(w);
        assert_eq!(read_set(&p).unwrap(), vec![rec(0), rec(1), rec(2)]);
        std::fs::write(&p, "{\"frame\": 3}\n").unwrap();
        let e = read_set(&p).unwrap_err().to_string();
        assert!(e.contains("line 1"), "{e}");
    }

    #[test]
    fn template_teacher_reflects_the_scene() {
        let opts = SynthOptions { seed: 2, width: 32, height: 32, jpeg_quality: 80, rated: false, world: crate::synth::World::Plain };
        let mut kinds = HashSet::new();
        for i in 0..40 {
            let (frame, scene) = synth_frame(&opts, i);
            assert_eq!(synthetic_scene(&frame.name).as_ref(), Some(&scene));
            let r = template_record(&frame, Path::new("shard"), 0, TemplateStyle::Reflective).unwrap().unwrap();
            let want = match scene.hazard {
                Hazard::Free => "clear",
                Hazard::StopLine { .. } => "stop line",
                Hazard::Pedestrian { .. } => "pedestrian",
                Hazard::Lead { .. } => "lead vehicle",
                Hazard::Light { .. } => "traffic light",
            };
            assert!(r.reasoning.contains(want), "{}", r.reasoning);
            assert!(r.reasoning.ends_with(&format!("Decision: {}.", r.waypoints_text)));
            // The single-round teacher sees the same scene but not the expert: no reflection, and no
            // word of the expert trajectory in its decision.
            let single = template_record(&frame, Path::new("shard"), 0, TemplateStyle::SingleRound).unwrap().unwrap();
            assert_eq!(single.reasoning.lines().next(), r.reasoning.lines().next(), "the same observation");
            assert!(!single.reasoning.contains("Reflection:") && !single.reasoning.contains(&r.waypoints_text), "{}", single.reasoning);
            assert_eq!((single.teacher.as_str(), single.prompt_version.as_str()), ("template-single", "template-single-v1"));
            kinds.insert(want);
        }
        assert_eq!(kinds.len(), 4);
    }

    #[test]
    fn in_the_signals_world_only_the_single_round_teacher_misreads_far_lights() {
        let opts = SynthOptions { seed: 3, width: 32, height: 32, jpeg_quality: 80, rated: false, world: crate::synth::World::Signals };
        let (mut lights, mut misread) = (0, 0);
        for i in 0..200 {
            let (frame, scene) = synth_frame(&opts, i);
            assert!(frame.name.starts_with("synth-signals-"), "{}", frame.name);
            assert_eq!(synthetic_scene(&frame.name).as_ref(), Some(&scene), "the scene regenerates from the name");
            let Hazard::Light { s, red } = scene.hazard else { continue };
            lights += 1;
            let said = |style| {
                let r = template_record(&frame, Path::new("shard"), 0, style).unwrap().unwrap().reasoning;
                assert!(r.contains("the light is red") != r.contains("the light is green"), "{r}");
                r.contains("the light is red")
            };
            assert_eq!(said(TemplateStyle::Reflective), red, "the outcome-guided teacher reads every light right");
            let single = said(TemplateStyle::SingleRound);
            assert_eq!(single != red, misreads_light(&frame.name, s));
            if single != red {
                assert!(s > 25.0, "a light {s:.0} m ahead misread");
                misread += 1;
            }
        }
        assert!(lights > 70 && misread > 5 && misread < lights / 3, "{misread} of {lights} lights misread");
    }
}
