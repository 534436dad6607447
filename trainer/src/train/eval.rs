//! `ogd eval`: predictions (`ogd predict`'s predictions.jsonl) scored against the frames of the job's
//! reasoning set: RFS by the official rules (frame mean, and per scenario cluster with `--clusters`),
//! ADE@3s and ADE@5s, the error at each of the 20 horizons, a per-intent breakdown, beside the
//! constant-velocity baseline. Writes `metrics.json`, `report.md` with PNG plots, and `cases.json` (the
//! same frames in `ogd score`'s format, so the metric can be recomputed from it alone).

use super::setup;
use std::collections::{BTreeMap, HashMap};
use std::path::PathBuf;

use anyhow::{ensure, Context};
use ogd_data::camera::project;
use ogd_data::frame::{CameraCalibration, CameraName};
use ogd_data::reasoning::read_set;
use ogd_data::sample::{record_frame, DecoderSample};
use ogd_ops::rfs::{Tally, Trajectory, STEPS};

use super::decoder::{constant_velocity, reference, score, scores_json};
use super::predict::{cluster_of, read_clusters, read_predictions};
use crate::config::DecoderJob;
use crate::plot::{Bars, Canvas, Chart, Line, BLACK, BLUE, GREEN, GREY, ORANGE};

#[derive(clap::Args, Debug)]
pub struct EvalArgs {
    /// `ogd predict`'s predictions.jsonl (one frame and its 20 waypoints per line).
    #[arg(long)]
    pub predictions: PathBuf,
    /// Output folder: metrics.json, report.md, cases.json and the plots.
    #[arg(long)]
    pub out: PathBuf,
    /// Scenario clusters (as `ogd predict --clusters`): adds the challenge's per-cluster headline.
    #[arg(long)]
    pub clusters: Option<PathBuf>,
    /// Frames drawn in report.md: in bird's-eye view, and over their front camera.
    #[arg(long, default_value_t = 4)]
    pub plots: usize,
}

/// One scored frame.
struct Scored {
    sample: DecoderSample,
    pred: Trajectory,
    rfs: Option<f64>,
    /// Displacement from the reference (best rater, else expert) at each step; None without one.
    err: Option<[f64; STEPS]>,
    /// The constant-velocity baseline of the frame, and its displacement from the same reference.
    cv: Trajectory,
    cv_err: Option<[f64; STEPS]>,
    /// The front camera's JPEG and calibration (the frames that are drawn).
    front: Option<(Vec<u8>, CameraCalibration)>,
}

/// The trajectories of `lines` (vehicle frame, on the ground) drawn over the front camera's picture,
/// enlarged to at least 480 pixels wide; a line is cut where it passes behind the camera.
fn front_camera_plot(jpeg: &[u8], cal: &CameraCalibration, lines: &[(Vec<[f64; 2]>, i64, crate::plot::Rgb)], what: &str) -> anyhow::Result<Canvas> {
    let img = ogd_data::image::decode_jpeg(jpeg, what)?;
    let scale = 480usize.div_ceil(img.width as usize).max(1);
    let mut c = Canvas::over_image(img.width as usize, img.height as usize, &img.data, scale);
    // The calibration is of the image as stored: scale its pixel units if the JPEG was resized.
    let mut cal = cal.clone();
    if cal.width > 0 && cal.width as u32 != img.width && cal.intrinsic.len() >= 4 {
        let (sx, sy) = (img.width as f64 / cal.width as f64, img.height as f64 / cal.height.max(1) as f64);
        for (i, s) in [sx, sy, sx, sy].into_iter().enumerate() {
            cal.intrinsic[i] *= s;
        }
    }
    for (pts, w, col) in lines {
        let mut run: Vec<[f64; 2]> = Vec::new();
        for p in pts {
            match project(&cal, [p[0], p[1], 0.0]).with_context(|| what.to_string())? {
                Some(uv) => run.push(uv),
                None => {
                    c.line(&run, *w, *col);
                    run.clear();
                }
            }
        }
        c.line(&run, *w, *col);
    }
    Ok(c)
}

fn errors(pred: &Trajectory, reference: &Option<Trajectory>) -> Option<[f64; STEPS]> {
    reference.as_ref().map(|r| std::array::from_fn(|k| (pred[k][0] - r[k][0]).hypot(pred[k][1] - r[k][1])))
}

fn mean_by_step(rows: &[[f64; STEPS]]) -> Option<[f64; STEPS]> {
    (!rows.is_empty()).then(|| std::array::from_fn(|k| rows.iter().map(|r| r[k]).sum::<f64>() / rows.len() as f64))
}

/// `ogd eval --config DECODER_JOB.toml --predictions FILE --out DIR`.
pub fn eval(job: &DecoderJob, a: &EvalArgs) -> anyhow::Result<()> {
    let _span = tracing::info_span!("eval", out = %a.out.display()).entered();
    let opts = setup::input_options(&job.data);
    let clusters = a.clusters.as_deref().map(read_clusters).transpose()?;
    let records = read_set(&job.data.reasoning).with_context(|| format!("reading the reasoning set {} (data.reasoning)", job.data.reasoning.display()))?;
    let read = read_predictions(&a.predictions, false)?;
    let unparsed = read.iter().filter(|p| !p.1.parsed).count();
    let preds: HashMap<String, Trajectory> = read.into_iter().map(|(f, p)| (f, p.waypoints)).collect();
    ensure!(!preds.is_empty(), "{}: no predictions", a.predictions.display());
    let by_frame: HashMap<&str, &ogd_data::reasoning::ReasoningRecord> = records.iter().map(|r| (r.frame.as_str(), r)).collect();
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;

    // Frames in the reasoning set's order; a prediction for a frame the set lacks is an error.
    if let Some(f) = preds.keys().find(|f| !by_frame.contains_key(f.as_str())) {
        anyhow::bail!("{}: frame {f:?} is not in data.reasoning ({})", a.predictions.display(), job.data.reasoning.display());
    }
    let mut scored = Vec::new();
    let (mut all, mut cv, mut by_intent) = (Tally::default(), Tally::default(), BTreeMap::<String, Tally>::new());
    let mut cases = Vec::new();
    for rec in records.iter().filter(|r| preds.contains_key(&r.frame)) {
        let frame = record_frame(rec)?;
        let inputs = ogd_data::inputs::frame_inputs(&frame, &opts).with_context(|| format!("frame {} of {}", rec.frame, job.data.reasoning.display()))?;
        let front = (scored.len() < a.plots).then(|| frame.camera(CameraName::FRONT).and_then(|(img, cal)| Some((img.image.clone(), cal?.clone())))).flatten();
        let sample = DecoderSample { id: rec.frame.clone(), inputs, prompt_ids: Vec::new() };
        let pred = preds[&rec.frame];
        let (rfs, ade) = score(&pred, &sample)?;
        let cluster = clusters.as_ref().and_then(|c| cluster_of(c, &rec.frame));
        all.add(rfs, ade, cluster);
        by_intent.entry(format!("{:?}", sample.inputs.intent)).or_default().add(rfs, ade, None);
        let cv_pred = constant_velocity(&sample);
        let (cv_rfs, cv_ade) = score(&cv_pred, &sample)?;
        cv.add(cv_rfs, cv_ade, cluster);
        if !sample.inputs.raters.is_empty() {
            let raters: Vec<Vec<[f32; 2]>> = sample.inputs.raters.iter().map(|r| r.points.clone()).collect();
            let labels: Vec<f32> = sample.inputs.raters.iter().map(|r| r.score).collect();
            let mut case = serde_json::json!({"id": rec.frame, "init_speed": sample.inputs.init_speed() as f64, "inference_trajectories": [pred.to_vec()], "inference_probs": [1.0], "rater_trajectories": raters, "rater_labels": labels});
            if let Some(c) = cluster {
                case["cluster"] = c.into();
            }
            cases.push(case);
        }
        let reference = reference(&sample)?;
        let (err, cv_err) = (errors(&pred, &reference), errors(&cv_pred, &reference));
        scored.push(Scored { sample, pred, rfs, err, cv: cv_pred, cv_err, front });
    }
    let missing = records.len() - scored.len();

    let err_rows: Vec<[f64; STEPS]> = scored.iter().filter_map(|s| s.err).collect();
    let cv_rows: Vec<[f64; STEPS]> = scored.iter().filter_map(|s| s.cv_err).collect();
    let by_step = mean_by_step(&err_rows);
    let cv_by_step = mean_by_step(&cv_rows);
    let mut metrics = scores_json(&all, clusters.is_some());
    metrics.insert("frames".into(), scored.len().into());
    metrics.insert("frames_without_prediction".into(), missing.into());
    // Text waypoints: frames whose generated text did not parse (predicted by constant velocity).
    metrics.insert("unparsed_frames".into(), unparsed.into());
    metrics.insert("constant_velocity".into(), scores_json(&cv, clusters.is_some()).into());
    metrics.insert("error_by_step".into(), serde_json::to_value(by_step.map(|a| a.to_vec()))?);
    metrics.insert("per_intent".into(), by_intent.iter().map(|(k, t)| (k.clone(), serde_json::Value::Object(scores_json(t, false)))).collect::<serde_json::Map<_, _>>().into());
    std::fs::write(a.out.join("metrics.json"), serde_json::to_string_pretty(&metrics)?)?;
    std::fs::write(a.out.join("cases.json"), serde_json::to_string(&cases)?)?;

    // Plots: error by horizon (decoder, constant velocity), the RFS histogram, frames in bird's-eye view.
    let mut figures = Vec::new();
    if let (Some(e), Some(c)) = (by_step, cv_by_step) {
        let pts = |v: &[f64; STEPS]| -> Vec<[f64; 2]> { (0..STEPS).map(|k| [0.25 * (k + 1) as f64, v[k]]).collect() };
        let top = e.iter().chain(c.iter()).fold(0f64, |m, v| m.max(*v)) * 1.05;
        let mut chart = Chart::new(format!("Mean displacement error by horizon ({} frames)", err_rows.len()), "horizon (s)", "mean displacement error (m)");
        (chart.x, chart.y) = (Some((0.0, 5.0)), Some((0.0, top.max(1e-3))));
        chart.lines.push(Line { dots: true, ..Line::new("decoder", pts(&e), BLUE) });
        chart.lines.push(Line { dots: true, ..Line::new("constant velocity", pts(&c), GREY) });
        chart.draw()?.save(&a.out.join("error_by_horizon.png"))?;
        figures.push("![error by horizon](error_by_horizon.png)\n\nMean displacement error from the reference at each of the 20 horizons (0.25 s to 5 s): the decoder beside the constant-velocity baseline.".to_string());
    }
    let rfs: Vec<f64> = scored.iter().filter_map(|s| s.rfs).collect();
    if !rfs.is_empty() {
        let mut bins = [0usize; 10];
        for r in &rfs {
            bins[((r.floor() as i64).clamp(0, 9)) as usize] += 1;
        }
        let top = *bins.iter().max().unwrap_or(&1) as f64;
        let mut chart = Chart::new(format!("RFS of the {} rated frames", rfs.len()), "RFS (bins of 1)", "frames");
        (chart.x, chart.y) = (Some((0.0, 10.0)), Some((0.0, top * 1.1)));
        chart.bars.push(Bars { label: "decoder".into(), bins: bins.iter().enumerate().map(|(i, &n)| (i as f64 + 0.1, i as f64 + 0.9, n as f64)).collect(), color: BLUE });
        chart.draw()?.save(&a.out.join("rfs_histogram.png"))?;
        figures.push(format!("![RFS histogram](rfs_histogram.png)\n\nRFS of the {} rated frames, in bins of 1 from 0 to 10.", rfs.len()));
    }
    if a.plots > 0 {
        std::fs::create_dir_all(a.out.join("frames"))?;
    }
    // The paths of a frame's plots: (legend name, line width, colour).
    const PATHS: [(&str, i64, crate::plot::Rgb); 4] = [("raters", 1, GREEN), ("expert", 2, BLACK), ("constant velocity", 1, GREY), ("predicted", 2, ORANGE)];
    for s in scored.iter().take(a.plots) {
        let mut lines: Vec<(usize, Vec<[f64; 2]>)> = Vec::new();
        // Every path starts at the ego car (the vehicle frame's origin).
        let from_ego = |t: &[[f64; 2]]| -> Vec<[f64; 2]> { std::iter::once([0.0, 0.0]).chain(t.iter().copied()).collect() };
        for r in &s.sample.inputs.raters {
            let t: Vec<[f64; 2]> = r.points.iter().map(|p| [p[0] as f64, p[1] as f64]).collect();
            lines.push((0, from_ego(&t)));
        }
        if let Some(f) = s.sample.inputs.future {
            let t: Vec<[f64; 2]> = f.iter().map(|p| [p[0] as f64, p[1] as f64]).collect();
            lines.push((1, from_ego(&t)));
        }
        lines.push((2, from_ego(&s.cv)));
        lines.push((3, from_ego(&s.pred)));
        let present: Vec<(&str, crate::plot::Rgb)> = PATHS.iter().enumerate().filter(|(i, _)| lines.iter().any(|l| l.0 == *i)).map(|(_, p)| (p.0, p.2)).collect();
        let stem = s.sample.id.replace(['/', ' '], "_");
        let score = s.rfs.map_or("unrated".to_string(), |r| format!("RFS {r:.2}"));
        if let Some((jpeg, cal)) = &s.front {
            let name = format!("frames/{stem}-front.png");
            let drawn: Vec<_> = lines.iter().map(|(i, pts)| (pts.clone(), PATHS[*i].1, PATHS[*i].2)).collect();
            let mut c = front_camera_plot(jpeg, cal, &drawn, &format!("frame {} front camera", s.sample.id))?;
            c.legend(&format!("{} ({score})", s.sample.id), &present)?;
            c.save(&a.out.join(&name))?;
            figures.push(format!("![{} front camera]({name})\n\n`{}` ({score}) over its front camera, drawn on the ground plane by the camera's calibration.", s.sample.id, s.sample.id));
        }
        // Bird's-eye view: forward (x) up, left (y) to the left, equal scale on both axes.
        let bev: Vec<(usize, Vec<[f64; 2]>)> = lines.iter().map(|(i, pts)| (*i, pts.iter().map(|p| [-p[1], p[0]]).collect())).collect();
        let (mut lo, mut hi) = ([f64::MAX; 2], [f64::MIN; 2]);
        for p in bev.iter().flat_map(|l| l.1.iter()) {
            for d in 0..2 {
                lo[d] = lo[d].min(p[d]);
                hi[d] = hi[d].max(p[d]);
            }
        }
        let half = ((hi[0] - lo[0]).max(hi[1] - lo[1]) / 2.0).max(1.0) * 1.1;
        let c = [(lo[0] + hi[0]) / 2.0, (lo[1] + hi[1]) / 2.0];
        let mut chart = Chart::new(format!("{} ({score}, intent {:?})", s.sample.id, s.sample.inputs.intent), "right (m)", "forward (m)");
        // The plot area square: the canvas's extra width is the y axis' label area.
        chart.size = (480 + 50, 480);
        (chart.x, chart.y) = (Some((c[0] - half, c[0] + half)), Some((c[1] - half, c[1] + half)));
        let mut labelled = [false; 4];
        for (i, pts) in &bev {
            // One legend entry per kind of path (the raters share one).
            let label = if std::mem::replace(&mut labelled[*i], true) { String::new() } else { PATHS[*i].0.to_string() };
            chart.lines.push(Line { width: PATHS[*i].1 as u32, ..Line::new(label, pts.clone(), PATHS[*i].2) });
        }
        let name = format!("frames/{stem}.png");
        chart.draw()?.save(&a.out.join(&name))?;
        figures.push(format!("![{}]({name})\n\n`{}` ({score}, intent {:?}) in bird's-eye view, forward up.", s.sample.id, s.sample.id, s.sample.inputs.intent));
    }

    let mut md = String::from("# ogd eval\n\n");
    md.push_str(&format!("Predictions `{}` against `{}`: {} frames ({} without a prediction).\n\n", a.predictions.display(), job.data.reasoning.display(), scored.len(), missing));
    md.push_str("| | RFS | ADE@3s (m) | ADE@5s (m) | rated frames |\n|---|---|---|---|---|\n");
    let row = |name: &str, t: &Tally| {
        let a = t.ade_mean();
        format!(
            "| {name} | {} | {} | {} | {} |\n",
            t.frame_mean().map_or("-".into(), |v| format!("{v:.3}")),
            a.map_or("-".into(), |a| format!("{:.3}", a.ade_3s)),
            a.map_or("-".into(), |a| format!("{:.3}", a.ade_5s)),
            t.rated()
        )
    };
    md.push_str(&row("decoder", &all));
    md.push_str(&row("constant velocity", &cv));
    for (k, t) in &by_intent {
        md.push_str(&row(&format!("decoder, intent {k}"), t));
    }
    if clusters.is_some() {
        md.push_str(&format!("\nMean RFS over scenario clusters (the challenge's headline): {:.3}\n", all.mean_over_clusters().unwrap_or(f64::NAN)));
    }
    md.push_str("\nRFS by the official rules (one candidate of weight 1); ADE against the best-rated rater trajectory, or the expert's where a frame has no raters. `cases.json` holds the rated frames in `ogd score --cases` format.\n\n");
    for f in figures {
        md.push_str(&f);
        md.push_str("\n\n");
    }
    std::fs::write(a.out.join("report.md"), md)?;
    tracing::info!(frames = scored.len(), metrics = %serde_json::Value::Object(metrics), "wrote {}", a.out.join("report.md").display());
    println!("{}", a.out.join("report.md").display());
    Ok(())
}
