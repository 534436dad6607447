//! TensorBoard event files of a run: every number of metrics.jsonl as a scalar, under `<run>/tb/`.
//!
//! The format is TFRecord framing (ogd-data's writer) around `tensorflow.Event` protos: a first event
//! with `file_version = "brain.Event:2"`, then one event per metrics line with its `wall_time`, `step`
//! and a `Summary` of `(tag, simple_value)` pairs, the tags being metrics.jsonl's keys. The file is
//! derived from metrics.jsonl: a resumed run rebuilds it from the lines it kept (those of steps up to
//! its checkpoint) and appends from there, so TensorBoard never sees a step twice.

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::Context;
use ogd_data::proto::Writer;
use ogd_data::tfrecord::TfRecordWriter;

/// Keys of a metrics line that are not scalars to plot: the x axis and the clock.
const NOT_SCALARS: &[&str] = &["step", "time"];
const FILE_NAME: &str = "events.out.tfevents.ogd";

pub struct EventLog {
    file: std::fs::File,
    path: PathBuf,
}

impl EventLog {
    /// `<run_dir>/tb/events.out.tfevents.ogd` written afresh with `lines` (metrics.jsonl's), then open
    /// for appending. Written beside and renamed, so a kill leaves the previous file whole.
    pub fn rebuild(run_dir: &Path, lines: &[serde_json::Value]) -> anyhow::Result<EventLog> {
        let dir = run_dir.join("tb");
        std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
        let path = dir.join(FILE_NAME);
        let tmp = dir.join(format!("{FILE_NAME}.partial"));
        let now = unix_now();
        let mut bytes = record(&file_version(lines.first().and_then(wall_time).unwrap_or(now)));
        for l in lines {
            if let Some(e) = event(l, now) {
                bytes.extend(record(&e));
            }
        }
        std::fs::write(&tmp, &bytes).with_context(|| format!("writing {}", tmp.display()))?;
        std::fs::rename(&tmp, &path).with_context(|| format!("moving {} to {}", tmp.display(), path.display()))?;
        let file = std::fs::OpenOptions::new().append(true).open(&path).with_context(|| format!("opening {}", path.display()))?;
        Ok(EventLog { file, path })
    }

    /// Appends the scalars of one metrics line (one write: a kill leaves whole records or a torn last
    /// one, which TensorBoard's reader stops before).
    pub fn line(&mut self, v: &serde_json::Value) -> anyhow::Result<()> {
        if let Some(e) = event(v, unix_now()) {
            self.file.write_all(&record(&e)).with_context(|| format!("appending to {}", self.path.display()))?;
        }
        Ok(())
    }
}

pub fn unix_now() -> f64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0.0, |d| d.as_secs_f64())
}

fn wall_time(v: &serde_json::Value) -> Option<f64> {
    v["time"].as_f64()
}

fn record(event: &Writer) -> Vec<u8> {
    let mut w = TfRecordWriter::new(Vec::new());
    w.write(&event.buf).expect("writing to memory");
    w.finish().expect("writing to memory")
}

/// Event fields (tensorflow/core/util/event.proto): wall_time = 1, step = 2, file_version = 3, summary = 5.
fn file_version(wall: f64) -> Writer {
    let mut e = Writer::default();
    e.unpacked_doubles(1, &[wall]);
    e.bytes(3, b"brain.Event:2");
    e
}

/// The event of one metrics line: its numbers as `Summary.Value { tag = 1, simple_value = 2 }`; None
/// for a line without a step or without numbers.
fn event(v: &serde_json::Value, default_wall: f64) -> Option<Writer> {
    let obj = v.as_object()?;
    let step = obj.get("step")?.as_u64()?;
    let mut summary = Writer::default();
    let mut any = false;
    for (k, x) in obj {
        let Some(x) = x.as_f64().filter(|_| !NOT_SCALARS.contains(&k.as_str())) else { continue };
        let mut value = Writer::default();
        value.bytes(1, k.as_bytes());
        value.float(2, x as f32);
        summary.message(1, value);
        any = true;
    }
    if !any {
        return None;
    }
    let mut e = Writer::default();
    e.unpacked_doubles(1, &[wall_time(v).unwrap_or(default_wall)]);
    e.int(2, step as i64);
    e.message(5, summary);
    Some(e)
}

#[cfg(test)]
mod tests {
    use super::*;
    use ogd_data::proto::{Reader, I32, I64, LEN, VARINT};

    /// (wall_time, step, [(tag, value)]) of an event, read back by ogd-data's wire reader.
    fn parse(bytes: &[u8]) -> (f64, i64, Vec<(String, f32)>) {
        let mut r = Reader::new(bytes, "Event");
        let (mut wall, mut step, mut values) = (0.0, 0, Vec::new());
        while let Some((n, w)) = r.tag().unwrap() {
            match (n, w) {
                (1, I64) => wall = f64::from_bits(r.fixed64("wall_time").unwrap()),
                (2, VARINT) => step = r.varint("step").unwrap() as i64,
                (5, LEN) => {
                    let mut s = r.message("summary").unwrap();
                    while let Some((1, LEN)) = s.tag().unwrap() {
                        let mut v = s.message("value").unwrap();
                        let (mut tag, mut x) = (String::new(), f32::NAN);
                        while let Some((n, w)) = v.tag().unwrap() {
                            match (n, w) {
                                (1, LEN) => tag = v.string("tag").unwrap(),
                                (2, I32) => x = f32::from_bits(v.fixed32("simple_value").unwrap()),
                                _ => v.skip(n, w).unwrap(),
                            }
                        }
                        values.push((tag, x));
                    }
                }
                _ => r.skip(n, w).unwrap(),
            }
        }
        (wall, step, values)
    }

    #[test]
    fn a_metrics_line_is_one_event_of_its_numbers() {
        let line = serde_json::json!({"step": 7, "time": 1.5e9, "loss": 0.25, "lr": 1e-4, "peak_gib": null, "phase": "x"});
        let (wall, step, values) = parse(&event(&line, 0.0).unwrap().buf);
        assert_eq!((wall, step), (1.5e9, 7));
        assert_eq!(values, vec![("loss".to_string(), 0.25), ("lr".to_string(), 1e-4)]);
        assert!(event(&serde_json::json!({"step": 1, "peak_gib": null}), 0.0).is_none());
        assert!(event(&serde_json::json!({"loss": 1.0}), 0.0).is_none(), "no step, no event");
    }

    #[test]
    fn a_rebuilt_log_holds_the_kept_lines_once() {
        let dir = std::env::temp_dir().join(format!("ogd-tb-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let lines: Vec<_> = (1..=3).map(|s| serde_json::json!({"step": s, "loss": s as f64})).collect();
        let mut log = EventLog::rebuild(&dir, &lines).unwrap();
        log.line(&serde_json::json!({"step": 4, "loss": 4.0})).unwrap();
        // A resume from step 2 rebuilds from the lines it kept.
        let mut log = EventLog::rebuild(&dir, &lines[..2]).unwrap();
        log.line(&serde_json::json!({"step": 3, "loss": 30.0})).unwrap();
        let bytes = std::fs::read(dir.join("tb").join(FILE_NAME)).unwrap();
        let mut r = ogd_data::tfrecord::TfRecordReader::new(&bytes[..], Path::new("tb"));
        let mut events = Vec::new();
        while let Some(rec) = r.next_record().unwrap() {
            events.push(parse(&rec.data));
        }
        assert_eq!(events.len(), 4, "file_version, then steps 1, 2, 3");
        let steps: Vec<_> = events[1..].iter().map(|e| (e.1, e.2[0].1)).collect();
        assert_eq!(steps, vec![(1, 1.0), (2, 2.0), (3, 30.0)]);
        let _ = std::fs::remove_dir_all(&dir);
    }
}
