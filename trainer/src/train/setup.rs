//! What every stage loads before its loop: the dtype, the input options, the reasoning set split into
//! train and held out (a stable hash of the frame name), the tokenizer for a model folder, the model
//! (whole, or with its layers left for ZeRO-3 to read per rank), and a sample's tensors.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{ensure, Context};
use ogd_data::inputs::InputOptions;
use ogd_data::reasoning::ReasoningRecord;
use ogd_data::sample::StudentSample;
use ogd_data::tokenizer::ChatTokenizer;
use ogd_models::internvl::InternVl;
use tch::{Device, Kind, Tensor};

use crate::config::{DataSection, DistillJob};

/// bf16 on CUDA when `parallel.bf16.enabled`, else f32 (CPU runs are f32).
pub fn kind_of(job: &DistillJob, device: Device) -> Kind {
    if device.is_cuda() && job.parallel.bf16.enabled { Kind::BFloat16 } else { Kind::Float }
}

pub fn input_options(d: &DataSection) -> InputOptions {
    InputOptions {
        cameras: d.cameras.iter().filter_map(|c| ogd_data::frame::CameraName::parse(c)).collect(),
        dynamic: d.dynamic_tiles,
        max_tiles: d.max_tiles,
    }
}

/// Whether frame `name` is held out (a stable hash, so every run and rank agrees).
pub fn is_held_out(name: &str, fraction: f64) -> bool {
    (fnv1a(name.bytes()) % 10_000) as f64 / 10_000.0 < fraction
}

/// FNV-1a, for stable choices and fingerprints (not for security).
pub fn fnv1a(bytes: impl IntoIterator<Item = u8>) -> u64 {
    bytes.into_iter().fold(0xcbf2_9ce4_8422_2325u64, |h, b| (h ^ b as u64).wrapping_mul(0x100_0000_01b3))
}

/// The reasoning set split into (train, held out).
pub fn split_set(d: &DataSection) -> anyhow::Result<(Vec<ReasoningRecord>, Vec<ReasoningRecord>)> {
    let all = ogd_data::reasoning::read_set(&d.reasoning).with_context(|| format!("reading the reasoning set {}", d.reasoning.display()))?;
    ensure!(!all.is_empty(), "data.reasoning: {} has no records (make it with `ogd data reflect`)", d.reasoning.display());
    let (eval, train): (Vec<_>, Vec<_>) = all.into_iter().partition(|r| is_held_out(&r.frame, d.eval_fraction));
    ensure!(!train.is_empty(), "data.eval_fraction {} leaves no training frames", d.eval_fraction);
    Ok((train, eval))
}

pub fn tokenizer_path(job: &DistillJob, model: &Path) -> PathBuf {
    job.model.tokenizer.clone().unwrap_or_else(|| model.join("tokenizer.json"))
}

/// The tokenizer at `path` for the model folder `model`: its prompts expand each image tile to the
/// `<IMG_CONTEXT>` count of that model's config.json.
pub fn load_tokenizer(path: &Path, model: &Path) -> anyhow::Result<Arc<ChatTokenizer>> {
    let tok = ChatTokenizer::from_file(path).with_context(|| format!("loading the tokenizer {} (model.tokenizer; by default tokenizer.json in the model's folder)", path.display()))?;
    Ok(Arc::new(for_model(tok, model)?))
}

/// `tok` with the image-token count per tile of the model folder `model`.
pub fn for_model(tok: ChatTokenizer, model: &Path) -> anyhow::Result<ChatTokenizer> {
    let cfg = ogd_models::internvl::InternVlConfig::from_file(&model.join("config.json")).with_context(|| format!("reading the model config of {}", model.display()))?;
    Ok(tok.with_tokens_per_tile(cfg.image_tokens_per_tile() as usize))
}

pub fn load_model(dir: &Path, kind: Kind, device: Device, tok: &ChatTokenizer) -> anyhow::Result<InternVl> {
    Ok(load_model_with(dir, kind, device, tok, false)?.0)
}

/// [`load_model`], and its checkpoint; `without_layers` leaves the LLM's decoder layers unread
/// (skeletons) for ZeRO-3 to read each rank's slice of (`Student::new`).
pub fn load_model_with(dir: &Path, kind: Kind, device: Device, tok: &ChatTokenizer, without_layers: bool) -> anyhow::Result<(InternVl, Arc<ogd_checkpoints::safetensors::Checkpoint>)> {
    let load = if without_layers { InternVl::load_without_layers } else { InternVl::load };
    let (m, ckpt) = load(dir, kind, device).with_context(|| format!("loading the model {}", dir.display()))?;
    ensure!(
        m.cfg.image_token_id == tok.img_context as i64,
        "{}: image_token_id {} differs from the tokenizer's <IMG_CONTEXT> id {}",
        dir.display(),
        m.cfg.image_token_id,
        tok.img_context
    );
    ensure!(tok.vocab_size() as i64 <= m.cfg.llm.vocab_size, "{}: the tokenizer has {} tokens, the model's vocabulary only {}", dir.display(), tok.vocab_size(), m.cfg.llm.vocab_size);
    Ok((m, ckpt))
}

/// [1, S] ids and [N, 3, H, W] tiles of a sample on `device`.
pub fn model_inputs(s: &StudentSample, kind: Kind, device: Device) -> anyhow::Result<(Tensor, Tensor)> {
    let ids: Vec<i64> = s.prompt_ids.iter().chain(&s.answer_ids).copied().collect();
    // One sample pads nothing: any image token id will do.
    packed(&[(ids, &s.inputs)], 0, kind, device)
}

/// A packed micro-batch's inputs on `device`: the samples' ids as one [B, T] batch, each right-padded
/// to the longest by an id that is not `image_token` (`embed` fills those with image features; causal
/// attention keeps the padding from every real token), and all their tiles in order [N, 3, H, W].
pub fn packed(samples: &[(Vec<i64>, &ogd_data::inputs::ModelInputs)], image_token: i64, kind: Kind, device: Device) -> anyhow::Result<(Tensor, Tensor)> {
    let longest = samples.iter().map(|(ids, _)| ids.len()).max().unwrap_or(0);
    let pad = if image_token == 0 { 1 } else { 0 };
    let mut ids = Vec::with_capacity(samples.len() * longest);
    for (row, _) in samples {
        ids.extend_from_slice(row);
        ids.extend(std::iter::repeat_n(pad, longest - row.len()));
    }
    let ids = Tensor::f_from_slice(&ids)?.f_view([samples.len() as i64, longest as i64])?.f_to_device(device)?;
    let mut px = samples.iter().map(|(_, inputs)| tiles(inputs, kind, device)).collect::<anyhow::Result<Vec<_>>>()?;
    let px = if px.len() == 1 { px.remove(0) } else { Tensor::f_cat(&px, 0)? };
    Ok((ids, px))
}

/// A frame's camera tiles [N, 3, H, W] as `kind` on `device`.
pub fn tiles(inputs: &ogd_data::inputs::ModelInputs, kind: Kind, device: Device) -> anyhow::Result<Tensor> {
    let n = inputs.num_tiles() as i64;
    let side = ((inputs.pixel_values.len() as i64 / (3 * n.max(1))) as f64).sqrt() as i64;
    pixels(&inputs.pixel_values, n, side, kind, device)
}

static COPY_PIXELS: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

/// [`pixels`] to a GPU through a host tensor of their own first (the way before 2026-12-25, for
/// `bench decoder --copy-pixels`'s comparison), not read in place.
pub fn set_copy_pixels(on: bool) {
    COPY_PIXELS.store(on, std::sync::atomic::Ordering::Relaxed);
}

/// `n` tiles of `side` x `side` f32 pixels (CHW, in order) as a tensor of `kind` on `device`: on a GPU
/// copied in f32 and converted there rather than by one host thread (part of the 3.4 ms a batch-1
/// prediction's inputs took on an H200); both round to nearest even, so the values are the same. The
/// copy reads `flat` in place (a frame's five tiles are 12 MB: a host copy of them first was part of
/// the 8.1 ms its inputs took on an H100, 2026-12-25).
pub fn pixels(flat: &[f32], n: i64, side: i64, kind: Kind, device: Device) -> anyhow::Result<Tensor> {
    let size = [n, 3, side, side];
    anyhow::ensure!(flat.len() as i64 == size.iter().product::<i64>(), "{} pixel values for {n} tiles of 3 x {side} x {side}", flat.len());
    if device.is_cuda() && !COPY_PIXELS.load(std::sync::atomic::Ordering::Relaxed) {
        // SAFETY: `flat` holds exactly the view's n x 3 x side x side f32 values (checked above) and
        // outlives the view, which lives only for the blocking copy to the device: that copy has read
        // the host memory when it returns.
        let view = unsafe { Tensor::f_from_blob(flat.as_ptr().cast(), &size, &[], Kind::Float, Device::Cpu)? };
        return Ok(view.f_to_device(device)?.f_to_kind(kind)?);
    }
    let px = Tensor::f_from_slice(flat)?.f_view(size)?;
    Ok(if device.is_cuda() { px.f_to_device(device)?.f_to_kind(kind)? } else { px.f_to_kind(kind)? })
}
