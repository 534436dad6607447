//! A run's metrics, written by rank 0: `metrics.jsonl` (one line per step and per held-out
//! evaluation, each (step, kind) once), the same numbers as TensorBoard scalars (`tb/`), and
//! `curves.png` (each loss part and the held-out ones against the step, the learning rate on a second
//! axis), redrawn at every save and at the end.

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::Context;

use crate::plot::{Chart, Line, GREY, PALETTE};
use crate::tensorboard::EventLog;

pub struct Metrics {
    /// None on the ranks other than 0: they log nothing.
    inner: Option<Inner>,
}

struct Inner {
    dir: PathBuf,
    file: std::fs::File,
    seen: std::collections::HashSet<(u64, bool)>,
    events: EventLog,
    /// Every line of the run so far (those kept from before a resume included), for the curves.
    history: Vec<serde_json::Value>,
}

/// (step, whether it is a held-out line) of a metrics line.
fn key(v: &serde_json::Value) -> Option<(u64, bool)> {
    let eval = v.as_object().is_some_and(|o| o.keys().any(|k| k.starts_with("eval_")));
    v["step"].as_u64().map(|s| (s, eval))
}

impl Metrics {
    /// The metrics of the run in `run_dir` at `step`: a fresh start (step 0, or `--restart`) starts
    /// them over; a resume keeps the lines up to `step` (later ones were logged by the run that died
    /// and are redone now) and appends. `main`: whether this rank writes.
    pub fn open(run_dir: &Path, step: u64, main: bool) -> anyhow::Result<Metrics> {
        if !main {
            return Ok(Metrics { inner: None });
        }
        let path = run_dir.join("metrics.jsonl");
        let kept: Vec<serde_json::Value> = if step == 0 {
            Vec::new()
        } else {
            std::fs::read_to_string(&path)
                .unwrap_or_default()
                .lines()
                .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
                .filter(|v| v["step"].as_u64().is_some_and(|s| s <= step))
                .collect()
        };
        let text: String = kept.iter().map(|v| format!("{v}\n")).collect();
        std::fs::write(&path, text).with_context(|| format!("writing {}", path.display()))?;
        let events = EventLog::rebuild(run_dir, &kept)?;
        let file = std::fs::OpenOptions::new().append(true).open(&path).with_context(|| format!("opening {}", path.display()))?;
        let seen = kept.iter().filter_map(key).collect();
        Ok(Metrics { inner: Some(Inner { dir: run_dir.to_path_buf(), file, seen, events, history: kept }) })
    }

    /// Logs one line (with the time), unless its (step, kind) is there already: a run resumed in its
    /// end phase (killed after the final held-out line, before summary.json) recomputes that line.
    pub fn line(&mut self, v: serde_json::Map<String, serde_json::Value>) -> anyhow::Result<()> {
        let Some(m) = self.inner.as_mut() else { return Ok(()) };
        let mut v = serde_json::Value::Object(v);
        if key(&v).is_some_and(|k| !m.seen.insert(k)) {
            return Ok(());
        }
        v["time"] = ((crate::tensorboard::unix_now() * 1000.0).round() / 1000.0).into();
        writeln!(m.file, "{v}").with_context(|| format!("appending to {}", m.dir.join("metrics.jsonl").display()))?;
        m.events.line(&v)?;
        m.history.push(v);
        Ok(())
    }

    /// Redraws `curves.png`. A plot that cannot be drawn is a warning: it never stops training.
    pub fn plot(&self, title: &str, parts: &[&str]) {
        let Some(m) = self.inner.as_ref() else { return };
        let path = m.dir.join("curves.png");
        if let Err(e) = curves(title, parts, &m.history).draw().and_then(|c| c.save(&path)) {
            tracing::warn!("could not draw {}: {e:#}", path.display());
        }
    }
}

/// The chart of `curves.png`: each loss part against the step (a line), its held-out value (dots on a
/// thinner line, the same colour), the learning rate at the right.
pub fn curves(title: &str, parts: &[&str], lines: &[serde_json::Value]) -> Chart {
    let series = |k: &str| -> Vec<[f64; 2]> { lines.iter().filter_map(|l| Some([l["step"].as_u64()? as f64, l.get(k)?.as_f64()?])).collect() };
    let mut chart = Chart::new(title, "step", "loss");
    chart.size = (800, 480);
    for (i, p) in parts.iter().enumerate() {
        let c = PALETTE[i % PALETTE.len()];
        chart.lines.push(Line::new(*p, series(p), c));
        let held_out = series(&format!("eval_{p}"));
        if !held_out.is_empty() {
            chart.lines.push(Line { width: 1, dots: true, ..Line::new(format!("held-out {p}"), held_out, c) });
        }
    }
    chart.y2 = Some(("learning rate".into(), vec![Line::new("learning rate", series("lr"), GREY)]));
    chart
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plot::tests::{dark, of_colour, round_trip};

    #[test]
    fn curves_show_every_part_its_held_out_value_and_the_learning_rate() {
        let lines: Vec<serde_json::Value> = (1..=20)
            .flat_map(|s| {
                let f = s as f64;
                let mut v = vec![serde_json::json!({"step": s, "loss": 5.0 / f, "logit": 3.0 / f, "lr": 1e-4 * (1.0 - f / 20.0)})];
                if s % 5 == 0 {
                    v.push(serde_json::json!({"step": s, "eval_loss": 6.0 / f, "eval_logit": 4.0 / f}));
                }
                v
            })
            .collect();
        let img = round_trip(&curves("distill: loss by step", &["loss", "logit"], &lines).draw().unwrap(), "curves");
        assert_eq!((img.0, img.1), (800, 480));
        assert!(dark(&img, 250..550, 0..30) > 100, "title");
        assert!(dark(&img, 80..700, 440..480) > 100, "step axis");
        assert!(dark(&img, 0..70, 40..420) > 100, "loss axis");
        assert!(dark(&img, 730..800, 40..420) > 100, "learning-rate axis");
        for (name, c) in [("loss", PALETTE[0]), ("logit", PALETTE[1]), ("learning rate", GREY)] {
            assert!(of_colour(&img, c) > 150, "{name} in its colour");
        }
    }

    #[test]
    fn a_resume_keeps_the_lines_up_to_its_step_and_logs_each_once() {
        let dir = std::env::temp_dir().join(format!("ogd-metrics-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let line = |s: u64, k: &str| serde_json::Map::from_iter([("step".to_string(), s.into()), (k.to_string(), 1.0.into())]);
        let mut m = Metrics::open(&dir, 0, true).unwrap();
        for s in 1..=4 {
            m.line(line(s, "loss")).unwrap();
        }
        m.line(line(2, "eval_loss")).unwrap();
        // Killed after step 4, resumed from the checkpoint of step 2.
        let mut m = Metrics::open(&dir, 2, true).unwrap();
        m.line(line(2, "eval_loss")).unwrap();
        m.line(line(3, "loss")).unwrap();
        m.plot("t", &["loss"]);
        let text = std::fs::read_to_string(dir.join("metrics.jsonl")).unwrap();
        let keys: Vec<(u64, bool)> = text.lines().map(|l| key(&serde_json::from_str(l).unwrap()).unwrap()).collect();
        assert_eq!(keys, vec![(1, false), (2, false), (2, true), (3, false)]);
        assert!(text.lines().all(|l| l.contains("\"time\":")));
        assert!(dir.join("curves.png").exists() && dir.join("tb/events.out.tfevents.ogd").exists());
        assert!(Metrics::open(&dir, 2, false).unwrap().inner.is_none(), "other ranks write nothing");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
