//! `ogd predict`: a trained RealNum decoder over every frame of a reasoning set (the student's, from
//! `ogd reason`): the 20 waypoints per frame as JSON lines (resumable: frames already written are
//! skipped), the challenge submission (`E2EDChallengeSubmission`, binary protobuf) built from them,
//! and RFS / ADE where the frames allow (rated frames; frames with the expert trajectory), with the
//! challenge's per-cluster headline when `--clusters` names the scenario clusters.

use super::setup;
use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{ensure, Context};
use indicatif::{ProgressBar, ProgressStyle};
use ogd_data::frame::{FramePrediction, Submission};
use ogd_data::reasoning::read_set;
use ogd_data::sample::decoder_sample;
use ogd_models::realnum::RealNumDecoder;
use ogd_ops::rfs::Trajectory;
use serde::{Deserialize, Serialize};
use tch::Kind;

use super::decoder::{score, scores_json, DecoderStage, Prediction};
use crate::config::DecoderJob;

#[derive(clap::Args, Debug)]
pub struct PredictArgs {
    /// Output folder: predictions.jsonl, submission.binproto, scores.json.
    #[arg(long)]
    pub out: PathBuf,
    /// The submission's unique_method_name.
    #[arg(long, default_value = "ogd")]
    pub method_name: String,
    /// The submission's account_name (the challenge site's account).
    #[arg(long, default_value = "")]
    pub account_name: String,
    /// The submission's authors (repeatable).
    #[arg(long = "author")]
    pub authors: Vec<String>,
    #[arg(long, default_value = "")]
    pub affiliation: String,
    /// The submission's num_model_parameters (student + decoder in the paper: 9B).
    #[arg(long, default_value = "9B")]
    pub num_model_parameters: String,
    /// Scenario clusters, a JSON object from frame name (or its sequence: the name up to its last '-')
    /// to cluster, for the challenge's headline (mean RFS per cluster, then over clusters).
    #[arg(long)]
    pub clusters: Option<PathBuf>,
}

/// The cluster map of `--clusters`.
pub(crate) fn read_clusters(path: &Path) -> anyhow::Result<HashMap<String, String>> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading --clusters {}", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("--clusters {}: expected a JSON object of name -> cluster name", path.display()))
}

/// A frame's cluster: by its own name, else by its sequence's.
pub(crate) fn cluster_of<'a>(clusters: &'a HashMap<String, String>, frame: &str) -> Option<&'a str> {
    clusters.get(frame).or_else(|| frame.rsplit_once('-').and_then(|(seq, _)| clusters.get(seq))).map(String::as_str)
}

/// One line of predictions.jsonl.
#[derive(Serialize, Deserialize)]
struct Predicted {
    frame: String,
    /// (x, y) at t = 0.25 .. 5 s, metres, ego frame.
    waypoints: Vec<[f64; 2]>,
    /// Text waypoints only: false where the generated text did not parse and the constant-velocity
    /// baseline stands in (absent: the decoder's own waypoints).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    parsed: Option<bool>,
}

fn line(frame: &str, p: &Prediction) -> String {
    serde_json::to_string(&Predicted { frame: frame.into(), waypoints: p.waypoints.to_vec(), parsed: (!p.parsed).then_some(false) }).expect("serializable") + "\n"
}

/// The predictions a previous (killed) run wrote, by frame. With `repair`, the file is cut back to its
/// last complete line (a kill mid-write leaves a torn one; its frame is predicted again); without
/// (readers such as `ogd eval`), a torn line is skipped and the file left as it is, and a missing
/// file is an error.
pub(crate) fn read_predictions(path: &Path, repair: bool) -> anyhow::Result<Vec<(String, Prediction)>> {
    let text = match std::fs::read_to_string(path) {
        Ok(t) => t,
        Err(_) if repair => return Ok(Vec::new()),
        Err(e) => return Err(anyhow::anyhow!("reading {}: {e}", path.display())),
    };
    let complete = &text[..text.rfind('\n').map_or(0, |i| i + 1)];
    let mut out = Vec::new();
    for (i, l) in complete.lines().enumerate() {
        let p: Predicted = serde_json::from_str(l).with_context(|| format!("{} line {}: not a prediction", path.display(), i + 1))?;
        let t: Trajectory = p.waypoints.try_into().map_err(|w: Vec<[f64; 2]>| anyhow::anyhow!("{} line {}: {} waypoints, expected 20", path.display(), i + 1, w.len()))?;
        out.push((p.frame, Prediction { waypoints: t, parsed: p.parsed.unwrap_or(true) }));
    }
    if complete.len() < text.len() && repair {
        tracing::warn!("{}: cutting a torn last line of {} bytes", path.display(), text.len() - complete.len());
        std::fs::OpenOptions::new().write(true).open(path).and_then(|f| f.set_len(complete.len() as u64)).with_context(|| format!("truncating {}", path.display()))?;
    }
    Ok(out)
}

/// `ogd predict --config DECODER_JOB.toml --out DIR`: the job's `model.decoder` over every frame of
/// its `data.reasoning`.
pub fn predict(job: &DecoderJob, a: &PredictArgs) -> anyhow::Result<()> {
    let _span = tracing::info_span!("predict", out = %a.out.display()).entered();
    let device = job.run.device.resolve("run.device")?;
    let kind = if device.is_cuda() && job.parallel.bf16.enabled { Kind::BFloat16 } else { Kind::Float };
    super::pin_threads(&job.run, 1);
    let dir = &job.model.decoder;
    let tok = setup::load_tokenizer(&job.model.tokenizer.clone().unwrap_or_else(|| dir.join("tokenizer.json")), dir)?;
    let opts = setup::input_options(&job.data);
    let (model, source) = RealNumDecoder::load(dir, kind, device).with_context(|| format!("loading the decoder {} (model.decoder)", dir.display()))?;
    let mut stage = DecoderStage::new(job, model, Some(source))?;
    stage.text_waypoints(job, tok.clone());
    let clusters = a.clusters.as_deref().map(read_clusters).transpose()?;
    let records = read_set(&job.data.reasoning).with_context(|| format!("reading the reasoning set {} (data.reasoning)", job.data.reasoning.display()))?;
    ensure!(!records.is_empty(), "data.reasoning: {} has no records", job.data.reasoning.display());
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;

    let path = a.out.join("predictions.jsonl");
    let mut done: HashMap<String, Prediction> = read_predictions(&path, true)?.into_iter().collect();
    let mut file = std::fs::OpenOptions::new().create(true).append(true).open(&path).with_context(|| format!("opening {}", path.display()))?;
    let bar = ProgressBar::new(records.len() as u64);
    bar.set_style(ProgressStyle::with_template("predict [{bar:30}] {pos}/{len} frames {per_sec} eta {eta}").expect("template").progress_chars("=> "));
    let (mut tally, mut predicted) = (ogd_ops::rfs::Tally::default(), 0usize);
    for rec in &records {
        bar.inc(1);
        let s = decoder_sample(rec, &tok, &opts, job.decoder.reasoning).with_context(|| format!("frame {} of {}", rec.frame, job.data.reasoning.display()))?;
        if !done.contains_key(&rec.frame) {
            let p = stage.predict_frame(&s)?;
            file.write_all(line(&rec.frame, &p).as_bytes()).with_context(|| format!("writing {}", path.display()))?;
            done.insert(rec.frame.clone(), p);
            predicted += 1;
        }
        let pred = done[&rec.frame].waypoints;
        let (rfs, ade) = score(&pred, &s)?;
        tally.add(rfs, ade, clusters.as_ref().and_then(|c| cluster_of(c, &rec.frame)));
    }
    file.sync_data()?;
    bar.finish_and_clear();

    let predictions = records
        .iter()
        .map(|r| {
            let t = &done[&r.frame].waypoints;
            FramePrediction { frame_name: r.frame.clone(), pos_x: std::array::from_fn(|k| t[k][0] as f32), pos_y: std::array::from_fn(|k| t[k][1] as f32) }
        })
        .collect();
    let submission = Submission {
        predictions,
        account_name: a.account_name.clone(),
        unique_method_name: a.method_name.clone(),
        authors: a.authors.clone(),
        affiliation: a.affiliation.clone(),
        description: "Outcome-guided distillation: a distilled InternVL3 student's reasoning, turned into waypoints by a RealNum decoder (ogd).".into(),
        num_model_parameters: a.num_model_parameters.clone(),
        uses_public_model_pretraining: true,
        public_model_names: vec!["InternVL3".into()],
        ..Default::default()
    };
    let sub = a.out.join("submission.binproto");
    let wrote_sub = write_if_changed(&sub, &submission.encode())?;
    let mut report = scores_json(&tally, clusters.is_some());
    report.insert("frames".into(), records.len().into());
    if job.decoder.waypoints == crate::config::WaypointOutput::Text {
        report.insert("unparsed_frames".into(), done.values().filter(|p| !p.parsed).count().into());
    }
    let wrote_scores = write_if_changed(&a.out.join("scores.json"), serde_json::to_string_pretty(&report)?.as_bytes())?;
    if predicted == 0 && !wrote_sub && !wrote_scores {
        tracing::info!(frames = records.len(), "predictions in {} complete: nothing to do", a.out.display());
        return Ok(());
    }
    tracing::info!(frames = records.len(), predicted, scores = %serde_json::Value::Object(report), "wrote {} and {}", path.display(), sub.display());
    Ok(())
}

/// Write `bytes` to `path` whole or not at all (beside, then renamed), unless the file holds them
/// already: a finished predict run again writes nothing. Whether it wrote.
fn write_if_changed(path: &std::path::Path, bytes: &[u8]) -> anyhow::Result<bool> {
    if std::fs::read(path).is_ok_and(|old| old == bytes) {
        return Ok(false);
    }
    let tmp = path.with_extension("partial");
    std::fs::write(&tmp, bytes).with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("moving {} to {}", tmp.display(), path.display()))?;
    Ok(true)
}
