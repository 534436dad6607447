//! `ogd train-decoder`: the RealNum-Decoder stage (paper section 3.4). The decoder reads each frame's
//! tiles, intent, past states and reasoning and regresses its 20 expert waypoints under the
//! worst-axis loss; the step loop is the students' ([`super::run_stage`]). Held-out frames are scored
//! before and after training: RFS against their raters (rated frames) and ADE against the best rater
//! (or the expert trajectory where there are no raters).
//!
//! With `decoder.waypoints = "text"` (the paper's text-based waypoints ablation) the same backbone
//! and [STATE] token are followed by the waypoints written as tokens ([`waypoints_text`]), trained
//! by cross-entropy under teacher forcing, generated greedily and parsed back; a frame whose text
//! does not parse as 20 waypoints is predicted by the constant-velocity baseline, and counted.

use super::setup;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{ensure, Context};
use ogd_checkpoints::safetensors::Checkpoint;
use ogd_data::reasoning::ReasoningRecord;
use ogd_data::sample::{decoder_sample, DecoderSample};
use ogd_data::tokenizer::ChatTokenizer;
use ogd_data::verbalize::{parse_waypoints_text, waypoints_text};
use ogd_models::layer_loop::{self, LayerStore, Resident};
use ogd_models::realnum::RealNumDecoder;
use ogd_ops::rfs::{ade, best_rated, rfs_frame, RaterSet, RfsFrame, Tally, Trajectory};
use ogd_ops::worst_axis::{worst_axis, WorstAxisConfig};
use ogd_parallel::data_parallel::DataParallel;
use ogd_parallel::optimizer::{FlatAdamW, Gated};
use tch::{Device, Kind, Tensor};

use super::{open_run_dir, pin_threads, run_stage, RunPlan, Stage, TrainSet};
use crate::config::{DecoderJob, WaypointOutput};
use crate::logging::RunLog;

/// The decoder being trained, and where it came from (its untrained tensors are copied from there).
pub struct DecoderStage {
    pub model: RealNumDecoder,
    source_dir: PathBuf,
    /// The checkpoint the backbone came from (a complete save copies its untrained tensors); None for a
    /// model built in memory (`ogd bench decoder`), which cannot be saved whole.
    source: Option<Arc<Checkpoint>>,
    loss: WorstAxisConfig,
    train_llm: bool,
    checkpoint_activations: bool,
    reasoning: bool,
    train_vision: bool,
    /// `decoder.graph_attention`: the attention kernels a captured prediction is built with.
    graph_attention: ogd_ops::memory::Attention,
    /// The constant-velocity baseline on the held-out frames (summary keys `*_constant_velocity`).
    baseline: serde_json::Map<String, serde_json::Value>,
    /// `decoder.waypoints = "text"`: the waypoints written and read as tokens.
    text: Option<TextWaypoints>,
    /// The LLM's layers stay where they were loaded; the store is gated so that, with the optimizer
    /// on the host, layer i's fetch waits for its overlapped AdamW update ([`Self::overlap_updates`]).
    pub store: std::cell::RefCell<Gated<dyn LayerStore>>,
    /// Whether the optimizer's update runs behind the next forward ([`Self::overlap_updates`]): only
    /// then does [`Stage::prepare`] embed a step's prompts ahead.
    overlapped: bool,
    /// [`Stage::prepare`]'s frozen prompts of this step's micro-batches, each under its frames' ids.
    prepared: std::cell::RefCell<Vec<Prepared>>,
}

/// A micro-batch's inputs with its prompt embedded (the frozen vision tower and token embeddings).
struct Prepared {
    key: String,
    prompt: Tensor,
    past: Tensor,
}

/// The text-based waypoints ablation: the tokenizer that writes each frame's target and reads the
/// generated text, and the most tokens generated per frame.
pub struct TextWaypoints {
    pub tok: Arc<ChatTokenizer>,
    pub max_new: usize,
}

/// A frame's predicted waypoints, and whether they came from the decoder (text waypoints: false
/// when the generated text did not parse and the constant-velocity baseline stands in).
pub struct Prediction {
    pub waypoints: Trajectory,
    pub parsed: bool,
}

/// The constant-velocity extrapolation of a frame: the last past velocity held for 5 s (ego frame,
/// origin at t = 0), the baseline any decoder must beat.
pub fn constant_velocity(s: &DecoderSample) -> Trajectory {
    let [_, _, vx, vy, _, _] = s.inputs.past[15];
    std::array::from_fn(|k| {
        let t = 0.25 * (k + 1) as f64;
        [vx as f64 * t, vy as f64 * t]
    })
}

/// RFS and ADE of the constant-velocity baseline over the held-out frames, keys suffixed
/// `_constant_velocity`.
fn constant_velocity_report(held_out: &[DecoderSample]) -> anyhow::Result<serde_json::Map<String, serde_json::Value>> {
    let mut m = held_out_report(held_out, |s| Ok(constant_velocity(s)))?;
    m.remove("rated_frames");
    Ok(m.into_iter().map(|(k, v)| (format!("{k}_constant_velocity"), v)).collect())
}

/// The scores of `predict` over the held-out frames (`scores_json`'s, with their 95% intervals) and
/// each frame's (`frames`: frame, rfs, ade, ade_3s), so that runs on the same frames can be compared
/// frame by frame (scripts/reference/table2.py's paired bootstrap).
fn held_out_report(held_out: &[DecoderSample], mut predict: impl FnMut(&DecoderSample) -> anyhow::Result<Trajectory>) -> anyhow::Result<serde_json::Map<String, serde_json::Value>> {
    let mut tally = Tally::default();
    let mut frames = Vec::with_capacity(held_out.len());
    for s in held_out {
        let (rfs, ade) = score(&predict(s)?, s)?;
        tally.add(rfs, ade, None);
        frames.push(serde_json::json!({"frame": s.id, "rfs": rfs, "ade": ade.map(|a| a.ade_5s), "ade_3s": ade.map(|a| a.ade_3s)}));
    }
    let mut m = scores_json(&tally, false);
    m.insert("frames".into(), frames.into());
    Ok(m)
}

/// The 95% percentile-bootstrap interval of the mean of `v`: 2000 resamples from a fixed seed, so the
/// same frames give the same interval on every run. None below 2 values.
pub fn bootstrap_ci95(v: &[f64]) -> Option<[f64; 2]> {
    if v.len() < 2 {
        return None;
    }
    let mut rng = ogd_data::synth::Rng::new(0xB007_5742);
    let n = v.len() as u64;
    let mut means: Vec<f64> = (0..2000).map(|_| (0..n).map(|_| v[(rng.next_u64() % n) as usize]).sum::<f64>() / n as f64).collect();
    means.sort_by(f64::total_cmp);
    Some([means[50], means[1949]])
}

/// [1, S] prompt ids, [N, 3, H, W] tiles, [1, 16, 6] past states of a sample on `device`.
fn inputs(s: &DecoderSample, kind: Kind, device: Device) -> anyhow::Result<(Tensor, Tensor, Tensor)> {
    // One frame pads nothing: any image token id will do.
    packed_inputs(&[s], 0, kind, device)
}

/// [`inputs`] of a micro-batch of frames ([`setup::packed`]), with their pasts [B, 16, 6].
/// A micro-batch's frames by id, what [`Stage::prepare`]'s work is found under.
fn frames_key(items: &[&DecoderSample]) -> String {
    items.iter().map(|s| s.id.as_str()).collect::<Vec<_>>().join("\u{1f}")
}

fn packed_inputs(items: &[&DecoderSample], image_token: i64, kind: Kind, device: Device) -> anyhow::Result<(Tensor, Tensor, Tensor)> {
    let rows: Vec<_> = items.iter().map(|s| (s.prompt_ids.clone(), &s.inputs)).collect();
    let (ids, px) = setup::packed(&rows, image_token, kind, device)?;
    let past: Vec<f32> = items.iter().flat_map(|s| s.inputs.past.iter().flatten().copied()).collect();
    let past = Tensor::f_from_slice(&past)?.f_view([items.len() as i64, 16, 6])?.f_to_kind(kind)?.f_to_device(device)?;
    Ok((ids, px, past))
}

/// Where a prompt's `<IMG_CONTEXT>` tokens are.
fn image_positions(s: &DecoderSample, image_token: i64) -> Vec<i64> {
    s.prompt_ids.iter().enumerate().filter(|(_, &t)| t == image_token).map(|(i, _)| i as i64).collect()
}

/// [`DecoderStage::graphed`]: the captured prediction and the buffers it reads, filled per frame.
pub struct GraphedPredict<'a> {
    stage: &'a DecoderStage,
    graph: ogd_ops::graph::CudaGraph,
    ids: Tensor,
    px: Tensor,
    past: Tensor,
    image: Vec<i64>,
    /// The image tokens' positions on the card: the graph reads them at each replay, so they live as
    /// long as it does (dropped, their block went back to the allocator and was overwritten: the
    /// replay's index_copy_ then read stray indices, H200 2026-12-25).
    _positions: Tensor,
    out: Tensor,
}

impl GraphedPredict<'_> {
    /// The waypoints [1, 20, 2] (f32, on the device) of `s`, which must have the captured frame's
    /// layout; the returned tensor is the graph's output buffer, overwritten by the next call.
    pub fn predict(&self, s: &DecoderSample) -> anyhow::Result<Tensor> {
        let (ids, px, past) = inputs(s, self.px.kind(), self.ids.device())?;
        let image = image_positions(s, self.stage.model.backbone.cfg.image_token_id);
        anyhow::ensure!(
            ids.size() == self.ids.size() && px.size() == self.px.size() && image == self.image,
            "frame {:?}: {} prompt tokens and {} tiles, images at other positions than the captured frame's ({} tokens, {} tiles): a graph replays one layout",
            s.id,
            ids.size()[1],
            px.size()[0],
            self.ids.size()[1],
            self.px.size()[0]
        );
        self.ids.shallow_clone().f_copy_(&ids)?;
        self.px.shallow_clone().f_copy_(&px)?;
        self.past.shallow_clone().f_copy_(&past)?;
        self.graph.replay()?;
        Ok(self.out.shallow_clone())
    }
}

/// The expert trajectory of a sample (f64).
fn future(s: &DecoderSample) -> anyhow::Result<Trajectory> {
    let f = s.expert()?;
    Ok(std::array::from_fn(|k| [f[k][0] as f64, f[k][1] as f64]))
}

/// How a predicted trajectory scores on its frame: RFS against the raters (official rules, one
/// candidate of weight 1) when the frame is rated, and ADE against the best rater there, against the
/// expert trajectory elsewhere (None on a frame with neither).
pub fn score(pred: &Trajectory, s: &DecoderSample) -> anyhow::Result<(Option<f64>, Option<ogd_ops::rfs::Ade>)> {
    if s.inputs.raters.is_empty() {
        return Ok((None, s.inputs.future.is_some().then(|| future(s)).transpose()?.map(|f| ade(pred, &f))));
    }
    let trajs: Vec<Vec<[f64; 2]>> = s.inputs.raters.iter().map(|r| r.points.iter().map(|p| [p[0] as f64, p[1] as f64]).collect()).collect();
    let labels: Vec<f64> = s.inputs.raters.iter().map(|r| r.score as f64).collect();
    let raters = RaterSet::new(&trajs, &labels).with_context(|| format!("frame {:?}: rater trajectories", s.id))?;
    let frame = RfsFrame::new(vec![*pred], vec![1.0], raters.clone(), s.inputs.init_speed() as f64).with_context(|| format!("frame {:?}", s.id))?;
    Ok((Some(rfs_frame(&frame).rfs), Some(ade(pred, best_rated(&raters)))))
}

/// What ADE measures a frame against: its best-rated rater trajectory (RFS's rater set: padded or cut
/// to 20 points), else the expert trajectory; None with neither.
pub fn reference(s: &DecoderSample) -> anyhow::Result<Option<Trajectory>> {
    if s.inputs.raters.is_empty() {
        return s.inputs.future.is_some().then(|| future(s)).transpose();
    }
    let trajs: Vec<Vec<[f64; 2]>> = s.inputs.raters.iter().map(|r| r.points.iter().map(|p| [p[0] as f64, p[1] as f64]).collect()).collect();
    let labels: Vec<f64> = s.inputs.raters.iter().map(|r| r.score as f64).collect();
    let raters = RaterSet::new(&trajs, &labels).with_context(|| format!("frame {:?}: rater trajectories", s.id))?;
    Ok(Some(*best_rated(&raters)))
}

/// A tally as the decoder's reports give it: `rfs` (frame mean over the rated frames), `ade`, `ade_3s`,
/// `rated_frames`; with `clusters`, the challenge's headline too: `rfs_per_cluster`,
/// `rfs_over_clusters`, `unclustered_frames`.
pub fn scores_json(t: &Tally, clusters: bool) -> serde_json::Map<String, serde_json::Value> {
    let mut m = serde_json::Map::new();
    if let Some(r) = t.frame_mean() {
        m.insert("rfs".into(), r.into());
    }
    if let Some(a) = t.ade_mean() {
        m.insert("ade".into(), a.ade_5s.into());
        m.insert("ade_3s".into(), a.ade_3s.into());
    }
    // 95% intervals of the means over frames: how far a difference between runs can be noise.
    if let Some(ci) = bootstrap_ci95(t.rfs_values()) {
        m.insert("rfs_ci95".into(), ci.to_vec().into());
    }
    if let Some(ci) = bootstrap_ci95(&t.ade_values().iter().map(|a| a.ade_5s).collect::<Vec<_>>()) {
        m.insert("ade_ci95".into(), ci.to_vec().into());
    }
    m.insert("rated_frames".into(), t.rated().into());
    if clusters {
        m.insert("rfs_per_cluster".into(), serde_json::to_value(t.per_cluster_mean()).expect("a map of numbers"));
        m.insert("rfs_over_clusters".into(), t.mean_over_clusters().into());
        m.insert("unclustered_frames".into(), t.unclustered.into());
    }
    m
}

impl DecoderStage {
    pub fn new(job: &DecoderJob, model: RealNumDecoder, source: Option<Arc<Checkpoint>>) -> anyhow::Result<DecoderStage> {
        let mut stage = DecoderStage {
            model,
            source_dir: job.model.decoder.clone(),
            source,
            loss: job.loss.clone(),
            train_llm: job.decoder.train_llm,
            checkpoint_activations: job.decoder.checkpoint_activations,
            reasoning: job.decoder.reasoning,
            train_vision: job.decoder.train_vision,
            graph_attention: job.decoder.graph_attention,
            baseline: Default::default(),
            text: None,
            store: std::cell::RefCell::new(Gated { gate: Arc::default(), waited: Default::default(), inner: Box::new(Resident) }),
            overlapped: false,
            prepared: Default::default(),
        };
        for (_, t) in stage.parameters()? {
            let _ = t.set_requires_grad(true);
        }
        if job.decoder.fp8_vision {
            stage.fp8_vision()?;
        }
        Ok(stage)
    }

    /// `decoder.fp8_vision`: the frozen vision tower's linears stored FP8, in place (again: nothing
    /// more). Returns how many.
    pub fn fp8_vision(&mut self) -> anyhow::Result<usize> {
        anyhow::ensure!(!self.train_vision, "decoder.fp8_vision: the vision tower trains (decoder.train_vision = true); FP8 is for a frozen one");
        let n = self.model.backbone.vision_model.set_fp8().context("decoder.fp8_vision")?;
        tracing::info!(linears = n, "the vision tower's linears stored FP8 (decoder.fp8_vision)");
        Ok(n)
    }

    /// A sample's image tokens as the LLM reads them (the projector's output, [tiles, tokens, H]),
    /// without a gradient: what `decoder.fp8_vision` changes.
    pub fn image_tokens(&self, s: &DecoderSample) -> anyhow::Result<Tensor> {
        let lm = &self.model.backbone.language_model;
        let (_, px, _) = inputs(s, lm.embed_tokens.kind(), lm.embed_tokens.device())?;
        Ok(tch::no_grad(|| self.model.backbone.image_embeddings(&px))?)
    }

    /// `decoder.waypoints = "text"`: write and read the waypoints as tokens of `tok`. Call before
    /// [`Self::parameters`].
    pub fn text_waypoints(&mut self, job: &DecoderJob, tok: Arc<ChatTokenizer>) {
        if job.decoder.waypoints == WaypointOutput::Text {
            self.text = Some(TextWaypoints { tok, max_new: job.decoder.max_new_tokens });
        }
    }

    /// The trainable tensors: the head (text waypoints: its [STATE] encoder alone), with `train_llm`
    /// the LLM's layers and final norm, with `train_vision` the vision tower and projector. The token
    /// embeddings stay frozen.
    pub fn parameters(&self) -> anyhow::Result<Vec<(String, Tensor)>> {
        let mut p = self.model.head_parameters();
        if self.text.is_some() {
            p.retain(|(n, _)| n.starts_with("state_encoder."));
        }
        if self.train_llm {
            p.extend(self.model.llm_parameters());
        }
        if self.train_vision {
            p.extend(self.model.backbone.vision_parameters()?);
        }
        Ok(p)
    }

    /// Let `opt` step overlapped with the next forward (host buffers, unpartitioned: the optimizer
    /// module's docs): the head's tensors and LLM layer 0's wait before the [STATE] and [ACTION]
    /// rows are built, which is after the frozen vision tower has run; layer i's at its fetch; the
    /// final norm at the last layer's. The head's GRU, used last, updates first with the rest of the
    /// head: earlier than needed costs nothing, and keeps the flat buffer's order (checkpoints). A
    /// trained vision tower runs before any gate: then the step stays synchronous.
    pub fn overlap_updates(&mut self, opt: &mut FlatAdamW) -> bool {
        if self.train_vision {
            return false;
        }
        let first_use = |name: &str| -> usize {
            if let Some(rest) = name.strip_prefix("language_model.model.layers.") {
                return rest.split('.').next().and_then(|i| i.parse().ok()).unwrap_or(usize::MAX);
            }
            if name.starts_with("language_model.") {
                return usize::MAX;
            }
            0
        };
        self.overlapped = opt.pipeline(self.store.borrow().gate.clone(), self.model.backbone.language_model.layers.len(), first_use);
        self.overlapped
    }

    /// What a complete save writes over the source backbone's tensors (module-tree names).
    fn trained_backbone(&self) -> anyhow::Result<Vec<(String, Tensor)>> {
        let mut t = if self.train_llm { self.model.llm_parameters() } else { Vec::new() };
        if self.train_vision {
            t.extend(self.model.backbone.vision_parameters()?);
        }
        Ok(t)
    }

    /// Waypoints [1, 20, 2] of a sample from the GRU head, without a graph.
    pub fn predict(&self, s: &DecoderSample) -> anyhow::Result<Tensor> {
        let lm = &self.model.backbone.language_model;
        let (ids, px, past) = ogd_ops::phases::phase("inputs", || inputs(s, lm.embed_tokens.kind(), lm.embed_tokens.device()))?;
        Ok(tch::no_grad(|| self.model.forward(&ids, Some(&px), &past))?)
    }

    /// `decoder.graph_attention` for the graphs captured after (a bench's comparison).
    pub fn set_graph_attention(&mut self, a: ogd_ops::memory::Attention) {
        self.graph_attention = a;
    }

    /// Batch-1 predictions of frames laid out as `s` (its prompt length, image positions and tiles)
    /// replayed from a CUDA graph of [`RealNumDecoder::forward_at`]: one launch for the whole decoder
    /// (vision, every layer, the GRU's 20 steps) where the eager prediction launches each op. The
    /// first prediction runs eagerly, which checks the layout (image tokens against tiles).
    pub fn graphed(&self, s: &DecoderSample) -> anyhow::Result<GraphedPredict<'_>> {
        let lm = &self.model.backbone.language_model;
        let (kind, dev) = (lm.embed_tokens.kind(), lm.embed_tokens.device());
        let Device::Cuda(ordinal) = dev else { anyhow::bail!("a graphed prediction needs the decoder on a CUDA device (it is on {dev:?})") };
        let _ = self.predict(s).with_context(|| format!("frame {:?}: the eager prediction before capture", s.id))?;
        let (ids, px, past) = inputs(s, kind, dev)?;
        let image = image_positions(s, self.model.backbone.cfg.image_token_id);
        let positions = Tensor::f_from_slice(&image)?.f_to_device(dev)?;
        let out = Tensor::f_zeros([1, ogd_models::realnum::HORIZON, 2], (Kind::Float, dev))?;
        let mut graph = ogd_ops::graph::CudaGraph::new(ordinal)?;
        // The kernels are chosen at capture, under decoder.graph_attention: a shape-planned kernel
        // (cuDNN's) is planned once here, not per replay.
        self.graph_attention.scoped(|| {
            graph.capture(2, || {
                let wp = tch::no_grad(|| self.model.forward_at(&ids, &px, &positions, &past)).map_err(|e| ogd_ops::OpsError::Graph(format!("the decoder's prediction: {e}")))?;
                out.shallow_clone().f_copy_(&wp)?;
                Ok(())
            })
        })??;
        Ok(GraphedPredict { stage: self, graph, ids, px, past, image, _positions: positions, out })
    }

    /// A frame's waypoints: from the GRU head, or (text waypoints) generated and parsed.
    pub fn predict_frame(&self, s: &DecoderSample) -> anyhow::Result<Prediction> {
        let Some(text) = &self.text else {
            return Ok(Prediction { waypoints: ogd_ops::worst_axis::tensor_to_trajectories(&self.predict(s)?)?[0], parsed: true });
        };
        let out = self.generate_text(s, text)?;
        Ok(match parse_waypoints_text(&out) {
            Some(w) => Prediction { waypoints: w, parsed: true },
            None => {
                tracing::debug!(frame = %s.id, text = %out, "generated waypoints do not parse");
                Prediction { waypoints: constant_velocity(s), parsed: false }
            }
        })
    }

    /// Greedy text after the prompt and [STATE] (a placeholder id stands for [STATE] in the prompt
    /// given to generation; its embedding is the state encoder's), up to `<|im_end|>`.
    fn generate_text(&self, s: &DecoderSample, text: &TextWaypoints) -> anyhow::Result<String> {
        let lm = &self.model.backbone.language_model;
        let (ids, px, past) = inputs(s, lm.embed_tokens.kind(), lm.embed_tokens.device())?;
        let mut prompt = s.prompt_ids.clone();
        prompt.push(text.tok.im_end as i64);
        let n = ids.size()[1];
        let out = tch::no_grad(|| {
            lm.generate_embedded(std::slice::from_ref(&prompt), text.max_new, text.tok.im_end as i64, ogd_models::qwen2::Sampling::Greedy, &|padded: &Tensor| -> ogd_models::Result<Tensor> {
                let e = self.model.backbone.embed(&padded.f_narrow(1, 0, n)?, Some(&px))?;
                let state = self.model.state_encoder.forward(&past)?.f_to_kind(e.kind())?.f_unsqueeze(1)?;
                Ok(Tensor::f_cat(&[e, state], 1)?)
            })
        })?;
        let ids: Vec<u32> = out[0].iter().map(|&t| t as u32).collect();
        Ok(text.tok.decode(&ids, true)?.trim().to_string())
    }

    /// `seq()` through the backbone's layers, then `head` of the last layer's output: the loss and a
    /// detached measure, each divided by the normalizer already. With `train`, backward too (through
    /// the checkpointed layer loop under `checkpoint_activations`); without, no graph.
    fn pass(&self, id: &str, train: bool, seq: impl Fn() -> anyhow::Result<Tensor>, head: impl Fn(&Tensor) -> anyhow::Result<(Tensor, Tensor)>) -> anyhow::Result<Vec<f64>> {
        let lm = &self.model.backbone.language_model;
        let run = || -> anyhow::Result<(Tensor, Tensor)> {
            let mut store = self.store.borrow_mut();
            // [STATE] and [ACTION] read the head's trainable tensors, which update with layer 0's.
            let waited = store.gate.wait(0);
            store.waited += waited;
            let seq = seq()?;
            if train && self.checkpoint_activations {
                // Layer inputs only; each layer recomputed in backward (module docs of layer_loop).
                let (out, saved) = layer_loop::forward(lm, &mut *store, &seq)?;
                let (l, a) = head(&out)?;
                l.backward();
                let g = layer_loop::backward(lm, &mut *store, &saved, &out.grad())?;
                (&seq * g).sum(Kind::Float).backward();
                return Ok((l.detach(), a));
            }
            let (l, a) = head(&layer_loop::run(lm, &mut *store, &seq)?)?;
            if train {
                l.backward();
            }
            Ok((l.detach(), a))
        };
        let (l, a) = if train { run()? } else { tch::no_grad(run)? };
        let (l, a) = (f64::try_from(&l)?, f64::try_from(&a)?);
        ensure!(l.is_finite(), "the loss is {l} for frame {id:?}");
        Ok(vec![l, a])
    }

    /// Text waypoints under teacher forcing: the prompt, [STATE], then the target tokens but the last;
    /// [STATE] predicts the first target token and each target token the next. Cross-entropy (mean
    /// over the frame's target tokens) and the argmax accuracy, each divided by `normalizer`.
    fn text_loss(&self, item: &DecoderSample, text: &TextWaypoints, normalizer: f64, train: bool) -> anyhow::Result<Vec<f64>> {
        let lm = &self.model.backbone.language_model;
        let (kind, device) = (lm.embed_tokens.kind(), lm.embed_tokens.device());
        let (ids, px, past) = inputs(item, kind, device)?;
        let target = self.text_target(item, text)?;
        let t = target.len() as i64;
        let target = Tensor::f_from_slice(&target)?.f_to_device(device)?;
        let prompt = if train && self.train_vision { self.model.backbone.embed(&ids, Some(&px))? } else { tch::no_grad(|| self.model.backbone.embed(&ids, Some(&px)))? };
        let forced = tch::no_grad(|| lm.embed(&target.narrow(0, 0, t - 1).view([1, t - 1])))?;
        let s = prompt.size()[1];
        let seq = || -> anyhow::Result<Tensor> {
            let state = self.model.state_encoder.forward(&past)?.to_kind(kind).unsqueeze(1);
            Ok(Tensor::cat(&[prompt.shallow_clone(), state, forced.shallow_clone()], 1))
        };
        self.pass(&item.id, train, seq, |out| {
            let (_, logits) = lm.head(&out.narrow(1, s, t))?;
            let logits = logits.view([t, -1]).to_kind(Kind::Float);
            let l = logits.cross_entropy_for_logits(&target) / normalizer;
            let acc = (logits.argmax(-1, false).eq_tensor(&target).to_kind(Kind::Float).mean(Kind::Float) / normalizer).detach();
            Ok((l, acc))
        })
    }

    /// Text waypoints: the frame's target tokens (its expert waypoints as text, then `<|im_end|>`).
    fn text_target(&self, item: &DecoderSample, text: &TextWaypoints) -> anyhow::Result<Vec<i64>> {
        let mut t: Vec<i64> = text.tok.encode(&waypoints_text(&future(item)?))?.into_iter().map(i64::from).collect();
        t.push(text.tok.im_end as i64);
        Ok(t)
    }

    /// The worst-axis loss and ADE of a micro-batch of frames, summed over them and divided by
    /// `normalizer`, in one forward: each frame's [prompt, STATE, ACTION] right-padded (zero
    /// embeddings) to the longest, so every [ACTION] follows its own prompt, as alone; causal attention
    /// keeps the padding after it from it, and each frame's waypoints come from its own [ACTION] row.
    fn frames_loss(&self, items: &[&DecoderSample], normalizer: f64, train: bool) -> anyhow::Result<Vec<f64>> {
        ensure!(!items.is_empty(), "an empty micro-batch");
        let lm = &self.model.backbone.language_model;
        let (kind, device) = (lm.embed_tokens.kind(), lm.embed_tokens.device());
        let b = items.len() as i64;
        let lens: Vec<i64> = items.iter().map(|s| s.prompt_ids.len() as i64).collect();
        let futures = items.iter().map(|s| future(s)).collect::<anyhow::Result<Vec<_>>>()?;
        let target = ogd_ops::worst_axis::trajectories_to_tensor(&futures, Kind::Float)?.to_device(device);
        let v0 = Tensor::from_slice(&items.iter().map(|s| s.inputs.init_speed()).collect::<Vec<_>>()).to_device(device);
        let key = frames_key(items);
        // The step's micro-batches come in the order they were prepared.
        let ready = {
            let mut p = self.prepared.borrow_mut();
            if p.first().is_some_and(|x| x.key == key) { Some(p.remove(0)) } else { None }
        };
        let (prompt, past) = match ready {
            Some(p) => (p.prompt, p.past),
            None => {
                let (ids, px, past) = packed_inputs(items, self.model.backbone.cfg.image_token_id, kind, device)?;
                // The token embeddings are frozen, and the vision tower and projector unless
                // `train_vision`: then the prompt has no graph; [STATE] and [ACTION] do.
                let prompt = if train && self.train_vision { self.model.backbone.embed(&ids, Some(&px))? } else { tch::no_grad(|| self.model.backbone.embed(&ids, Some(&px)))? };
                (prompt, past)
            }
        };
        let longest = lens.iter().copied().max().unwrap_or(0);
        let seq = || -> anyhow::Result<Tensor> {
            let h = prompt.size()[2];
            let state = self.model.state_encoder.forward(&past)?.to_kind(kind).unsqueeze(1);
            let action = self.model.action_query.view([1, 1, h]).expand([b, 1, h], false);
            if lens.iter().all(|&l| l == longest) {
                return Ok(Tensor::cat(&[prompt.shallow_clone(), state, action], 1));
            }
            let rows = (0..b)
                .map(|i| {
                    let pad = Tensor::zeros([longest - lens[i as usize], h], (kind, device));
                    Tensor::cat(&[prompt.get(i).narrow(0, 0, lens[i as usize]), state.get(i), action.get(i), pad], 0)
                })
                .collect::<Vec<_>>();
            Ok(Tensor::stack(&rows, 0))
        };
        // Each frame's [ACTION] row: right after its prompt and [STATE].
        let last = Tensor::from_slice(&lens.iter().map(|l| l + 1).collect::<Vec<_>>()).to_device(device);
        let ids_named = items.iter().map(|s| s.id.as_str()).collect::<Vec<_>>().join(", ");
        let frames = b as f64;
        self.pass(&ids_named, train, seq, |out| {
            let wp = self.model.waypoints_at(out, &last)?;
            // worst_axis and the ADE below are means over the frames: times their count, a sum.
            let l = worst_axis(&self.loss, &wp, &target, &v0)? * frames / normalizer;
            let a = ((&wp - &target).square().sum_dim_intlist([-1i64].as_slice(), false, Kind::Float).sqrt().mean(Kind::Float) * frames / normalizer).detach();
            Ok((l, a))
        })
    }
}

impl Stage for DecoderStage {
    type Item = DecoderSample;

    fn name(&self) -> &'static str {
        "decoder"
    }

    /// The worst-axis loss and ADE (5 s) against the expert trajectory, each a mean over frames;
    /// text waypoints: the cross-entropy of the waypoint tokens and the share of them the model
    /// predicts (teacher-forced argmax).
    fn parts(&self) -> &'static [&'static str] {
        if self.text.is_some() {
            &["loss", "token_accuracy"]
        } else {
            &["loss", "ade"]
        }
    }

    fn unit(&self) -> &'static str {
        "frames"
    }

    fn weight(&self, _: &DecoderSample) -> f64 {
        1.0
    }

    /// With the update overlapped (RealNum waypoints, a frozen vision tower): every micro-batch's
    /// prompt embedded (the tower's forward) before the first [STATE] row waits for the head's
    /// update. Otherwise nothing: each micro-batch embeds its own.
    fn prepare(&self, micro_batches: &[Vec<&DecoderSample>]) -> anyhow::Result<()> {
        let mut ready = self.prepared.borrow_mut();
        ready.clear();
        if !self.overlapped || self.text.is_some() || self.train_vision {
            return Ok(());
        }
        let lm = &self.model.backbone.language_model;
        let (kind, device) = (lm.embed_tokens.kind(), lm.embed_tokens.device());
        for items in micro_batches.iter().filter(|m| !m.is_empty()) {
            let (ids, px, past) = packed_inputs(items, self.model.backbone.cfg.image_token_id, kind, device)?;
            let prompt = tch::no_grad(|| self.model.backbone.embed(&ids, Some(&px)))?;
            ready.push(Prepared { key: frames_key(items), prompt, past });
        }
        Ok(())
    }

    /// RealNum waypoints: the micro-batch's frames as one forward ([`DecoderStage::frames_loss`]);
    /// text waypoints: one frame at a time, each under its own dropout key.
    fn loss(&self, items: &[&DecoderSample], normalizer: f64, train: bool) -> anyhow::Result<Vec<f64>> {
        let Some(text) = &self.text else { return self.frames_loss(items, normalizer, train) };
        let mut sum = vec![0.0; self.parts().len()];
        for (j, item) in items.iter().enumerate() {
            super::add(&mut sum, &ogd_models::lora::row_scope(j, || self.text_loss(item, text, normalizer, train))?);
        }
        Ok(sum)
    }

    /// RFS over the rated held-out frames, ADE over them all ([`score`]).
    fn report(&self, held_out: &[DecoderSample]) -> anyhow::Result<serde_json::Map<String, serde_json::Value>> {
        if held_out.is_empty() {
            return Ok(Default::default());
        }
        let mut parsed = 0usize;
        let mut m = held_out_report(held_out, |s| {
            let pred = self.predict_frame(s)?;
            parsed += usize::from(pred.parsed);
            Ok(pred.waypoints)
        })?;
        if self.text.is_some() {
            // Frames whose generated text parsed as 20 waypoints (the others count as constant velocity).
            m.insert("parsed_fraction".into(), (parsed as f64 / held_out.len() as f64).into());
        }
        Ok(m)
    }

    /// The head in a checkpoint (for people to look at: a resume reads the optimizer's master
    /// weights); the whole decoder folder, loadable by `RealNumDecoder::load`, at the end.
    fn save(&mut self, dir: &Path, complete: bool) -> anyhow::Result<()> {
        if complete {
            let source = self.source.as_ref().context("a decoder built in memory has no source checkpoint to save beside")?;
            self.model.save(&dir.join("decoder"), &self.source_dir, source, &self.trained_backbone()?)?;
            let tok = self.source_dir.join("tokenizer.json");
            if tok.exists() {
                std::fs::copy(&tok, dir.join("decoder/tokenizer.json")).with_context(|| format!("copying {}", tok.display()))?;
            }
            return Ok(());
        }
        ogd_models::realnum::save_head(dir, &self.model.cfg, &self.model.head_parameters())?;
        Ok(())
    }

    fn summary(&self) -> serde_json::Map<String, serde_json::Value> {
        let mut m = self.baseline.clone();
        m.insert("train_llm".into(), self.train_llm.into());
        m.insert("reasoning".into(), self.reasoning.into());
        m.insert("train_vision".into(), self.train_vision.into());
        m.insert("waypoints".into(), if self.text.is_some() { "text" } else { "gru" }.into());
        m
    }
}

/// A sample the decoder can train and be scored on: one with the expert trajectory.
fn trainable(s: DecoderSample) -> ogd_data::Result<DecoderSample> {
    s.expert()?;
    Ok(s)
}

/// `ogd train-decoder`.
pub fn train_decoder(job: &DecoderJob, log: &RunLog, restart: bool) -> anyhow::Result<PathBuf> {
    let world = ogd_parallel::World::from_env()?;
    let dp = std::rc::Rc::new(DataParallel::new(&world, job.run.device.resolve("run.device")?, job.parallel.timeout())?);
    let device = dp.device;
    let kind = if device.is_cuda() && job.parallel.bf16.enabled { Kind::BFloat16 } else { Kind::Float };
    let threads = pin_threads(&job.run, world.local_world_size);
    let run_dir = job.run.dir();
    open_run_dir(&run_dir, job, log, dp.is_main(), restart)?;
    let _span = tracing::info_span!("train_decoder", rank = dp.rank, run = %run_dir.display()).entered();

    let dir = &job.model.decoder;
    let tok = setup::load_tokenizer(&job.model.tokenizer.clone().unwrap_or_else(|| dir.join("tokenizer.json")), dir)?;
    let opts = setup::input_options(&job.data);
    let (train_set, eval_set) = setup::split_set(&job.data)?;
    let (model, source) = RealNumDecoder::load(dir, kind, device).with_context(|| format!("loading the decoder {} (model.decoder; `ogd model init-decoder` makes one)", dir.display()))?;
    ensure!(model.backbone.cfg.image_token_id == tok.img_context as i64, "{}: image_token_id {} differs from the tokenizer's <IMG_CONTEXT> id {}", dir.display(), model.backbone.cfg.image_token_id, tok.img_context);
    let mut stage = DecoderStage::new(job, model, Some(source))?;
    stage.text_waypoints(job, tok.clone());
    // `offload_optimizer`: master weights, moments and the gradient accumulator in host memory.
    let mut opt = job.parallel.zero_optimization.plan().optimizer(stage.parameters()?, &(&job.optimizer).into(), device, &dp)?;
    // With host buffers, unpartitioned, AdamW steps behind the next step's forward (optim module docs).
    stage.overlap_updates(&mut opt);
    tracing::info!(trainable = opt.numel(), train_llm = job.decoder.train_llm, train = train_set.len(), held_out = eval_set.len(), ranks = dp.world_size, device = ?device, dtype = ?kind, "decoder ready");

    let with_reasoning = job.decoder.reasoning;
    let make = |records: &[ReasoningRecord], i: usize| trainable(decoder_sample(&records[i], &tok, &opts, with_reasoning)?);
    let held_out: Vec<DecoderSample> = {
        let _s = tracing::info_span!("load_held_out").entered();
        (0..eval_set.len()).map(|i| make(&eval_set, i)).collect::<Result<_, _>>()?
    };
    stage.baseline = constant_velocity_report(&held_out)?;
    let records = Arc::new(train_set);
    let (set, names, tk, op) = (records.clone(), records.clone(), tok.clone(), opts.clone());
    let train = TrainSet {
        len: records.len(),
        make: Arc::new(move |i| trainable(decoder_sample(&set[i], &tk, &op, with_reasoning)?)),
        name: Arc::new(move |i| format!("frame {}", names[i].frame)),
    };
    let plan = RunPlan { job: &job.job(), eval_every: job.decoder.eval_every, save_every: job.decoder.save_every, prefetch: job.data.prefetch, threads, train, held_out, opt, dp, base: job.model.decoder.clone() };
    run_stage(stage, plan, &run_dir, restart)
}

#[cfg(test)]
mod tests {
    use super::*;
    use ogd_data::inputs::ModelInputs;

    /// A micro-batch of frames with prompts of different lengths (right-padded, one forward) gives the
    /// loss, ADE and gradients of the same frames one by one, checkpointed and not.
    /// The tiny decoder (f32, CPU, random weights) and a maker of its frames: frame k with `text`
    /// prompt tokens before its one tile.
    fn tiny_stage() -> (DecoderStage, impl Fn(usize, usize) -> DecoderSample) {
        use ogd_checkpoints::weights::{Source, Weights};
        use ogd_models::internvl::{InternVl, InternVlConfig, Layout};
        use ogd_models::realnum::{RealNumConfig, RealNumDecoder};
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
        let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(root.join("jobs/tiny/student-config.json")).unwrap()).unwrap();
        let cfg = InternVlConfig::from_value(&v, Path::new("tiny")).unwrap();
        let w = Weights::new(Source::Random { seed: 0, std: 0.1 }, Kind::Float, Device::Cpu).with_renamer(Layout::Original.renamer());
        let backbone = InternVl::new(&w, cfg.clone(), Layout::Original).unwrap();
        let head = Weights::new(Source::Random { seed: 1, std: 0.1 }, Kind::Float, Device::Cpu);
        let model = RealNumDecoder::new(backbone, RealNumConfig::from_file(&root.join("jobs/tiny/realnum-config.json")).unwrap(), &head).unwrap();
        let stage = DecoderStage::new(&DecoderJob::default(), model, None).unwrap();
        let side = cfg.vision.image_size.get();
        let frame = move |k: usize, text: usize| -> DecoderSample {
            let v = 5.0 + k as f32;
            let mut ids: Vec<i64> = (0..text as i64).map(|i| 7 + (i * 13 + k as i64) % 200).collect();
            ids.push(151_665 % cfg.llm.vocab_size);
            ids.extend(std::iter::repeat_n(cfg.image_token_id, cfg.image_tokens_per_tile() as usize));
            ids.push(151_666 % cfg.llm.vocab_size);
            let pixels = Vec::try_from(ogd_ops::rng::normal(ogd_ops::rng::Key::new(k as u64), &[3 * side * side], Kind::Float, Device::Cpu).unwrap()).unwrap();
            DecoderSample {
                id: format!("f{k}"),
                inputs: ModelInputs { name: "t".into(), pixel_values: pixels, tiles_per_camera: vec![1], past: std::array::from_fn(|t| [(t as f32 - 15.0) * v / 4.0, 0.1, v, 0.0, 0.0, 0.0]), intent: ogd_data::frame::Intent::GoStraight, future: Some(std::array::from_fn(|j| [v / 4.0 * (j + 1) as f32, 0.05 * j as f32])), raters: vec![] },
                prompt_ids: ids,
            }
        };
        (stage, frame)
    }

    /// The optimizer on the host (as `offload_optimizer` keeps it), stepping layer by layer behind
    /// the next step's forward with every micro-batch's prompt embedded first (`prepare`), trains
    /// the decoder bit for bit as the synchronous step does: every layer waits for its update.
    #[test]
    fn the_overlapped_host_update_trains_as_the_synchronous_one() {
        let cfg = ogd_parallel::optimizer::AdamWConfig { betas: [0.9, 0.999], eps: 1e-8, weight_decay: 0.01, grad_clip: Some(1.0) };
        let train = |overlap: bool| -> (Vec<f64>, Vec<Tensor>) {
            let (mut stage, frame) = tiny_stage();
            let mut opt = FlatAdamW::new(stage.parameters().unwrap(), &cfg, Device::Cpu).unwrap();
            if overlap {
                assert!(stage.overlap_updates(&mut opt), "the head, the layers and the norm are in the order of use");
                // Layer 0's gate opens with the head (all of it) and layer 0 updated, layer i's with
                // layer i's tensors too, the last with the final norm: every value before its first read.
                let size = |p: Vec<(String, Tensor)>| p.iter().map(|(_, t)| t.numel() as i64).sum::<i64>();
                let head = size(stage.model.head_parameters());
                let layer = |i: usize| size(stage.model.backbone.language_model.layers[i].weights());
                let n = stage.model.backbone.language_model.layers.len();
                let mut want: Vec<i64> = (0..n).scan(head, |end, i| { *end += layer(i); Some(*end) }).collect();
                want[n - 1] = opt.numel();
                assert_eq!(opt.pipeline_ends(), Some(want.as_slice()));
            }
            let frames: Vec<DecoderSample> = (0..4).map(|k| frame(k, 3 + 4 * k)).collect();
            let mut losses = Vec::new();
            for _ in 0..3 {
                let groups: Vec<Vec<&DecoderSample>> = frames.chunks(2).map(|g| g.iter().collect()).collect();
                // As the step loop: a no-op unless the update is overlapped.
                stage.prepare(&groups).unwrap();
                assert_eq!(stage.prepared.borrow().len(), if overlap { 2 } else { 0 });
                for g in &groups {
                    losses.push(stage.loss(g, 4.0, true).unwrap()[0]);
                    opt.accumulate().unwrap();
                }
                opt.clip().unwrap();
                opt.step(1e-2).unwrap();
            }
            opt.finish().unwrap();
            assert!(stage.prepared.borrow().is_empty(), "every prepared prompt was used");
            (losses, stage.parameters().unwrap().into_iter().map(|(_, t)| t.detach().copy()).collect())
        };
        let (l0, p0) = train(false);
        let (l1, p1) = train(true);
        assert_eq!(l0, l1, "the losses of every micro-batch");
        assert!(l0[4] != l0[0], "the steps trained");
        for (a, b) in p0.iter().zip(&p1) {
            assert!(a.equal(b), "a trained tensor differs");
        }
    }

    #[test]
    fn a_packed_micro_batch_of_frames_equals_them_one_by_one() {
        let (mut stage, frame) = tiny_stage();
        let (a, b) = (frame(0, 3), frame(1, 11));
        let grads = |stage: &mut DecoderStage| -> Vec<Tensor> {
            stage.parameters().unwrap().into_iter().map(|(_, mut t)| {
                let g = if t.grad().defined() { t.grad().copy() } else { t.zeros_like() };
                t.zero_grad();
                g
            }).collect()
        };
        for ckpt in [true, false] {
            stage.checkpoint_activations = ckpt;
            let la = stage.loss(&[&a], 2.0, true).unwrap();
            let lb = stage.loss(&[&b], 2.0, true).unwrap();
            let alone = grads(&mut stage);
            let lp = stage.loss(&[&a, &b], 2.0, true).unwrap();
            let packed = grads(&mut stage);
            for k in 0..2 {
                let want = la[k] + lb[k];
                assert!((lp[k] - want).abs() <= 1e-5 * want.abs() && want > 0.0, "checkpointed {ckpt}, part {k}: packed {} against {want}", lp[k]);
            }
            let mut nonzero = 0;
            for (x, y) in packed.iter().zip(&alone) {
                let scale = f64::try_from(y.abs().max()).unwrap();
                nonzero += usize::from(scale > 0.0);
                assert!(f64::try_from((x - y).abs().max()).unwrap() <= 1e-4 * scale.max(1e-12), "checkpointed {ckpt}: a gradient differs");
            }
            assert!(nonzero > 0);
        }
    }

    #[test]
    fn bootstrap_intervals_hold_the_mean_and_repeat() {
        let v: Vec<f64> = (0..200).map(|i| (i % 10) as f64).collect();
        let [lo, hi] = bootstrap_ci95(&v).unwrap();
        // Mean 4.5, sd 2.87: the interval is about 4.5 +- 1.96 * 2.87 / sqrt(200) = 4.5 +- 0.40.
        assert!(lo < 4.5 && hi > 4.5 && (hi - lo - 0.8).abs() < 0.15, "[{lo}, {hi}]");
        assert_eq!(bootstrap_ci95(&v), Some([lo, hi]), "seeded: the same interval every time");
        assert_eq!(bootstrap_ci95(&[1.0]), None);
    }
}
