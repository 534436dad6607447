//! The student as the distillation step sees it (DESIGN.md, "the step that matters most"): frozen
//! vision tower and LLM base, LoRA on chosen LLM linears, a projection to the teacher's hidden size,
//! the decoder run through the checkpointed layer loop, and the chunked loss over the reasoning
//! tokens. The same pieces serve sft (hard labels) and cache-teacher (the teacher's forward).

use ogd_ops::phases::phase;
use std::path::Path;
use std::sync::Arc;

use anyhow::{ensure, Context};
use ogd_data::inputs::InputOptions;
use ogd_data::reasoning::ReasoningRecord;
use ogd_data::sample::{student_sample, StudentSample};
use ogd_data::teacher_cache::{TeacherCache, TeacherSample};
use ogd_data::tokenizer::ChatTokenizer;
use ogd_models::internvl::InternVl;
use ogd_models::layer_loop::{self, LayerStore};
use ogd_models::lora::{self, LoraConfig};
use ogd_ops::distill::{distill_loss, DistillWeights, TeacherTargets};
use tch::{Device, Kind, Tensor};

use ogd_parallel::optimizer::{FlatAdamW, Gated};
use super::setup::tiles;
use crate::config::{DistillJob, LoraSection, TrainMode};

pub fn lora_config(l: &LoraSection) -> LoraConfig {
    LoraConfig { r: l.r, lora_alpha: l.alpha, lora_dropout: l.dropout, use_rslora: l.use_rslora, target_modules: l.target_modules.clone() }
}

/// What the loader gives the loop: a sample and, when distilling, its teacher targets.
pub struct Item {
    pub sample: StudentSample,
    pub teacher: Option<TeacherSample>,
}

impl Item {
    pub fn loss_tokens(&self) -> usize {
        self.sample.answer_ids.len()
    }
}

/// The loader's work for one index into `records`.
pub fn make_item(records: &[ReasoningRecord], i: usize, tok: &ChatTokenizer, opts: &InputOptions, cache: Option<&TeacherCache>) -> ogd_data::Result<Item> {
    let rec = &records[i];
    let sample = student_sample(rec, tok, opts)?;
    let teacher = match cache {
        Some(c) => {
            let pos = c.position(&rec.frame).ok_or_else(|| ogd_data::DataError::BadInput {
                what: format!("frame {:?}", rec.frame),
                message: "is not in the teacher cache: run cache-teacher over this reasoning set first".into(),
            })?;
            let t = c.get(pos)?;
            let cached: Vec<i64> = Vec::<i64>::try_from(&t.tokens).map_err(|e: tch::TchError| ogd_data::DataError::BadInput { what: "teacher cache tokens".into(), message: e.to_string() })?;
            if cached != sample.answer_ids {
                return Err(ogd_data::DataError::BadInput {
                    what: format!("frame {:?}", rec.frame),
                    message: "the teacher cache holds other reasoning tokens than the reasoning set: the cache was made from another set or tokenizer".into(),
                });
            }
            Some(t)
        }
        None => None,
    };
    Ok(Item { sample, teacher })
}

/// Rows of `h` [1, S, H] at the positions that predict the answer tokens: P-1 .. P-1+m.
pub fn answer_rows(h: &Tensor, s: &StudentSample) -> Tensor {
    h.get(0).narrow(0, s.prompt_ids.len() as i64 - 1, s.answer_ids.len() as i64)
}

/// The student being trained.
pub struct Student {
    pub model: InternVl,
    /// [H_t, H_s] and [H_t]: the trainable map to the teacher's hidden size (distill mode, when the
    /// cache carries hidden states).
    pub projection: Option<(Tensor, Tensor)>,
    pub lora: LoraConfig,
    pub mode: TrainMode,
    pub weights: DistillWeights,
    pub chunk: i64,
    pub checkpoint_activations: bool,
    /// Of the checkpointed layers, how many (from the first) are recomputed in backward; the rest
    /// keep their activations (`distill.recompute_layers`; all by default).
    pub recompute_layers: usize,
    /// Where the LLM layers' frozen weights live (`parallel.zero_optimization.offload_param`): on the
    /// device, or in host memory, fetched per layer by the layer loop.
    /// Fetches wait on `gate` (the optimizer's overlapped step, [`Student::overlap_updates`]).
    pub store: std::cell::RefCell<Gated<dyn LayerStore>>,
    /// Bytes of LLM layer weights this rank keeps on its device between uses.
    pub layer_bytes: u64,
    /// The zero-redundancy stage, for the summary.
    pub zero_stage: ogd_parallel::ZeroStage,
    /// The base model's path, written into the adapter's PEFT config.
    pub base: String,
    /// Greedy decoding of held-out frames, compared with their reference reasoning (the report).
    pub greedy: Option<GreedyReport>,
}

/// What the student's held-out report decodes: the first `frames` held-out frames, up to `max_new` tokens.
pub struct GreedyReport {
    pub tok: Arc<ChatTokenizer>,
    pub frames: usize,
    pub max_new: usize,
}

/// Loss parts of one sample, summed over its tokens and divided by the normalizer.
#[derive(Default, Clone, Copy, Debug)]
pub struct Parts {
    pub total: f64,
    pub logit: f64,
    pub kl: f64,
    pub embed: f64,
}

impl Student {
    /// `dp`: the run's rank group, which ZeRO-3 (`parallel.zero_optimization.stage = 3`) partitions the
    /// layer weights over. `layers_from`: the checkpoint each ZeRO-3 rank reads its slice of the layers
    /// from, when `model`'s layers were left unread ([`load_model_with`]).
    pub fn new(job: &DistillJob, model: InternVl, teacher_hidden: Option<i64>, kind: Kind, device: Device, dp: Option<&std::rc::Rc<ogd_parallel::data_parallel::DataParallel>>, layers_from: Option<&ogd_checkpoints::safetensors::Checkpoint>) -> anyhow::Result<Student> {
        let mut model = model;
        let lcfg = lora_config(&job.lora);
        let adapted = lora::apply(&mut model, &lcfg, job.run.seed as i64).context("lora.target_modules")?;
        lora::set_fused_add(&mut model, job.lora.fused_add);
        lora::set_fused_backward(&mut model, job.lora.fused_backward);
        let fp8 = lora::set_fp8_base(&mut model, job.lora.fp8_base, &job.lora.fp8_modules).context("lora.fp8_base")?;
        tracing::info!(linears = adapted.len(), r = lcfg.r, fp8_base = job.lora.fp8_base.name(), fp8_linears = fp8, "LoRA on the student's LLM");
        let projection = match (job.distill.mode, teacher_hidden) {
            (TrainMode::Distill, Some(ht)) if job.distill.weights.embed > 0.0 => {
                let hs = model.cfg.llm.hidden_size;
                // Identity-like when the sizes agree, else a scaled normal (nn.Linear's scale), keyed by the seed.
                let key = ogd_ops::rng::Key::new(job.run.seed).fold_str("distill.projection");
                let w = if ht == hs { Tensor::eye(hs, (Kind::Float, device)) } else { ogd_ops::rng::normal(key, &[ht, hs], Kind::Float, device)? / (hs as f64).sqrt() };
                Some((w.to_kind(kind).set_requires_grad(true), Tensor::zeros([ht], (kind, device)).set_requires_grad(true)))
            }
            _ => None,
        };
        let key = |i: usize, n: &str| model.layer_key(i, n);
        let from = layers_from.map(|c| (c, &key as &dyn Fn(usize, &str) -> String));
        let layers = job.parallel.zero_optimization.plan().layer_store(&model.language_model, dp, device, from)?;
        Ok(Student {
            model,
            projection,
            lora: lcfg,
            mode: job.distill.mode,
            weights: job.distill.weights,
            chunk: job.distill.chunk_tokens,
            checkpoint_activations: job.distill.checkpoint_activations,
            recompute_layers: job.distill.recompute_layers.unwrap_or(usize::MAX),
            store: std::cell::RefCell::new(Gated { gate: Arc::default(), waited: Default::default(), inner: layers.store }),
            layer_bytes: layers.device_bytes,
            zero_stage: job.parallel.zero_optimization.stage,
            base: job.model.student.display().to_string(),
            greedy: None,
        })
    }

    /// Let `opt` step overlapped with the next forward: LoRA tensors of LLM layer i wait at layer i's
    /// fetch, the projection (used after the layers) at the last one's. Anything else trainable
    /// (LoRA on the vision tower, which runs first) counts as layer 0, which `pipeline` refuses
    /// after later layers: then the step stays synchronous.
    pub fn overlap_updates(&self, opt: &mut FlatAdamW) -> bool {
        let prefix = if self.model.layout == ogd_models::internvl::Layout::Original { "language_model.model.layers." } else { "model.language_model.layers." };
        let first_use = |name: &str| -> usize {
            if name.starts_with("projection.") {
                return usize::MAX;
            }
            name.strip_prefix(prefix).and_then(|r| r.split('.').next()).and_then(|i| i.parse().ok()).unwrap_or(0)
        };
        opt.pipeline(self.store.borrow().gate.clone(), self.model.language_model.layers.len(), first_use)
    }

    /// The trainable tensors (LoRA A/B, projection), by name.
    pub fn parameters(&mut self) -> Vec<(String, Tensor)> {
        let mut p = lora::parameters(&mut self.model);
        if let Some((w, b)) = &self.projection {
            p.push(("projection.weight".into(), w.shallow_clone()));
            p.push(("projection.bias".into(), b.shallow_clone()));
        }
        p
    }

    /// Loss of a micro-batch of items (`parallel.train_micro_batch_size_per_gpu`, one forward),
    /// summed over their answer tokens and divided by `normalizer`; with `train`, its gradients are
    /// accumulated into the parameters (the layer loop's checkpointed backward). Several items are
    /// right-padded to the longest and run as one [B, T] batch: attention is causal, so a sample's
    /// tokens never see the padding after it, and only the answer rows enter the loss, so the padding's
    /// rows get no gradient: the same loss as the items one by one, in larger GEMMs (LoRA dropout
    /// keyed per row, `lora::dropout_scope_rows`).
    pub fn loss(&self, items: &[&Item], normalizer: f64, train: bool) -> anyhow::Result<Parts> {
        ensure!(!items.is_empty(), "an empty micro-batch");
        let lm = &self.model.language_model;
        let kind = lm.embed_tokens.kind();
        let device = lm.embed_tokens.device();
        let rows: Vec<_> = items.iter().map(|it| (it.sample.prompt_ids.iter().chain(&it.sample.answer_ids).copied().collect(), &it.sample.inputs)).collect();
        let (ids, px) = super::setup::packed(&rows, self.model.cfg.image_token_id, kind, device)?;
        let embeds = phase("embed", || tch::no_grad(|| self.model.embed(&ids, Some(&px))))?;
        // The four loss parts, and for the checkpointed backward the last layer output and its inputs.
        type Pass = ([Tensor; 4], Option<(Tensor, layer_loop::Saved<ogd_models::qwen2::Rope>)>);
        let run = || -> anyhow::Result<Pass> {
            // Checkpointed: layer inputs only, recompute in backward; `distill.checkpoint_activations =
            // false` (when memory allows; not with offload): one graph through all layers.
            let mut store = self.store.borrow_mut();
            let (out, saved) = phase("forward", || -> anyhow::Result<_> {
                Ok(if train && self.checkpoint_activations {
                    // The first `recompute_layers` keep only their inputs; the rest their graph.
                    let (o, s, boundary) = layer_loop::forward_recomputing(lm, &mut *store, &embeds, self.recompute_layers)?;
                    (o, Some((s, boundary)))
                } else if !train {
                    // Evaluation goes through the store too (offloaded weights), without a graph.
                    (layer_loop::forward(lm, &mut *store, &embeds)?.0.detach(), None)
                } else {
                    // Through the store too: its fetch waits for the layer's overlapped AdamW update.
                    (layer_loop::run(lm, &mut *store, &embeds)?, None)
                })
            })?;
            let h = lm.norm.forward(&out)?;
            // Every item's answer rows, in order, as one [sum m, H]: the chunked loss sums over rows.
            let rows = items.iter().enumerate().map(|(b, it)| answer_rows(&h.narrow(0, b as i64, 1), &it.sample)).collect::<Vec<_>>();
            let h_r = if rows.len() == 1 { rows[0].shallow_clone() } else { Tensor::f_cat(&rows, 0)? };
            let answers: Vec<i64> = items.iter().flat_map(|it| it.sample.answer_ids.iter().copied()).collect();
            let labels = Tensor::from_slice(&answers).to_device(device);
            let head = lm.lm_head.as_ref().unwrap_or(&lm.embed_tokens);
            // One teacher target of every item, on the device, in item order; none when no item has
            // it; refused when only some do.
            let stacked = |what: &str, pick: &dyn Fn(&TeacherSample) -> Option<&Tensor>| -> anyhow::Result<Option<Tensor>> {
                let per: Vec<Option<&Tensor>> = items.iter().map(|it| it.teacher.as_ref().and_then(pick)).collect();
                if per.iter().all(Option::is_none) {
                    return Ok(None);
                }
                let per = per.into_iter().zip(items).map(|(t, it)| t.with_context(|| format!("frame {:?} has no teacher {what} in the cache, others of its micro-batch have", it.sample.id))).collect::<anyhow::Result<Vec<_>>>()?;
                let t = if let [one] = per[..] { one.shallow_clone() } else { Tensor::f_cat(&per, 0)? };
                Ok(Some(t.f_to_device(device)?))
            };
            let teacher_hidden = match self.mode {
                TrainMode::Distill if self.projection.is_some() => stacked("hidden states", &|t| Some(&t.hidden))?.map(|h| h.to_kind(kind)),
                _ => None,
            };
            let top_k = match self.mode {
                TrainMode::Distill if self.weights.kl > 0.0 => match (stacked("top-k ids", &|t| t.top_k.as_ref().map(|k| &k.0))?, stacked("top-k logits", &|t| t.top_k.as_ref().map(|k| &k.1))?) {
                    (Some(i), Some(l)) => Some((i, l)),
                    _ => None,
                },
                _ => None,
            };
            let es = match (&self.projection, &teacher_hidden) {
                (Some((w, b)), Some(_)) => Some(h_r.linear(w, Some(b))),
                _ => None,
            };
            let weights = if self.mode == TrainMode::Sft { DistillWeights { kl: 0.0, embed: 0.0, ..self.weights } } else { self.weights };
            let targets = TeacherTargets { tokens: &labels, hidden: teacher_hidden.as_ref(), top_k: top_k.as_ref().map(|(a, b)| (a, b)) };
            let l = phase("loss", || distill_loss(&h_r, head, es.as_ref(), &targets, &weights, self.chunk, normalizer))?;
            let values = [l.total.detach(), l.logit, l.kl, l.embed];
            if train {
                phase("backward", || l.total.backward());
                return Ok((values, saved.map(|(s, boundary)| (boundary.grad(), s))));
            }
            Ok((values, None))
        };
        let (values, back) = if train { run()? } else { tch::no_grad(run)? };
        if let Some((g, saved)) = back {
            let _ = phase("backward", || layer_loop::backward(lm, &mut *self.store.borrow_mut(), &saved, &g))?;
        }
        // Read last: a read waits for the device, so the whole backward is queued first.
        let [total, logit, kl, embed] = values.each_ref().map(|t| f64::try_from(t).unwrap_or(f64::NAN));
        ensure!(total.is_finite(), "the loss is {total} for frame(s) {:?}", items.iter().map(|it| it.sample.id.as_str()).collect::<Vec<_>>());
        Ok(Parts { total, logit, kl, embed })
    }

}

impl super::Stage for Student {
    type Item = Item;

    fn name(&self) -> &'static str {
        match self.mode {
            TrainMode::Sft => "sft",
            TrainMode::Distill => "distill",
        }
    }

    fn parts(&self) -> &'static [&'static str] {
        &["loss", "logit", "kl", "embed"]
    }

    fn unit(&self) -> &'static str {
        "tokens"
    }

    fn weight(&self, item: &Item) -> f64 {
        item.loss_tokens() as f64
    }

    fn sequence_tokens(&self, item: &Item) -> f64 {
        (item.sample.prompt_ids.len() + item.sample.answer_ids.len()) as f64
    }

    fn loss(&self, items: &[&Item], normalizer: f64, train: bool) -> anyhow::Result<Vec<f64>> {
        let p = Student::loss(self, items, normalizer, train)?;
        Ok(vec![p.total, p.logit, p.kl, p.embed])
    }

    /// When the layer store's fetch is a collective (ZeRO-3), every rank runs as many passes as the
    /// rank with the most.
    fn padding_passes(&self, done: usize, most: usize) -> usize {
        if self.store.borrow().collective() {
            most.saturating_sub(done)
        } else {
            0
        }
    }

    /// Normalizer = infinity: zero loss, zero gradient, but the layer gathers of the other ranks joined.
    fn weightless_pass(&self, item: &Item, train: bool) -> anyhow::Result<()> {
        Student::loss(self, &[item], f64::INFINITY, train).map(|_| ())
    }

    /// Greedy agreement with the reference reasoning on the first held-out frames.
    fn report(&self, held_out: &[Item]) -> anyhow::Result<serde_json::Map<String, serde_json::Value>> {
        let mut m = serde_json::Map::new();
        let Some(g) = &self.greedy else { return Ok(m) };
        let items = &held_out[..g.frames.min(held_out.len())];
        if items.is_empty() {
            return Ok(m);
        }
        let mut sum = 0.0;
        for it in items {
            let got = greedy(&self.model, &it.sample, &g.tok, g.max_new)?;
            // The reference is the answer up to its stop token (generation stops there too).
            let want = &it.sample.answer_ids;
            let end = want.iter().position(|&t| t == g.tok.im_end as i64).unwrap_or(want.len());
            sum += token_agreement(&got, &want[..end]);
        }
        m.insert("agreement".into(), (sum / items.len() as f64).into());
        Ok(m)
    }

    /// The adapter (PEFT format) and the projection, written now: the checkpoint's files, at once.
    fn save(&mut self, dir: &Path, _complete: bool) -> anyhow::Result<()> {
        self.checkpoint_files(dir)?(dir)
    }

    /// The adapter and the projection as host copies (the 8B student's adapter is ~140 MB: written
    /// behind the steps with the optimizer state, not while training waits).
    fn checkpoint_files(&mut self, _dir: &Path) -> anyhow::Result<super::DeferredFiles> {
        let adapter = lora::peft_tensors(&mut self.model, true)?;
        let host = |t: &Tensor| -> anyhow::Result<Tensor> { Ok(if t.device() == Device::Cpu { t.f_detach_copy()? } else { t.detach().f_to_device(Device::Cpu)? }) };
        let projection = match &self.projection {
            Some((w, b)) => Some((host(w)?, host(b)?)),
            None => None,
        };
        let (cfg, base) = (self.lora.clone(), self.base.clone());
        Ok(Box::new(move |dir: &Path| -> anyhow::Result<()> {
            lora::write_peft(&adapter, &cfg, &base, &dir.join("adapter"))?;
            if let Some((w, b)) = &projection {
                ogd_checkpoints::safetensors::save(&dir.join("projection.safetensors"), &[("weight", w), ("bias", b)], None)?;
            }
            Ok(())
        }))
    }

    fn summary(&self) -> serde_json::Map<String, serde_json::Value> {
        let mut m = serde_json::Map::new();
        m.insert("zero_stage".into(), self.zero_stage.number().into());
        m.insert("layer_weight_bytes_per_rank".into(), self.layer_bytes.into());
        m
    }

    fn fit_memory(&self, spare: u64) -> anyhow::Result<usize> {
        Ok(self.store.borrow_mut().keep_resident(spare)?)
    }
}

/// Greedy decoding after a sample's prompt, up to `max_new` tokens; the answer without its stop token.
pub fn greedy(model: &InternVl, s: &StudentSample, tok: &ChatTokenizer, max_new: usize) -> anyhow::Result<Vec<i64>> {
    Ok(greedy_batch(model, &[s], tok, max_new)?.into_iter().next().unwrap_or_default())
}

/// [`greedy`] for several samples decoded together (left-padded, as `Qwen2::generate` batches them),
/// by the model's decode path (`language_model.decode`).
pub fn greedy_batch(model: &InternVl, samples: &[&StudentSample], tok: &ChatTokenizer, max_new: usize) -> anyhow::Result<Vec<Vec<i64>>> {
    if samples.is_empty() {
        return Ok(Vec::new());
    }
    let lm = &model.language_model;
    let (kind, device) = (lm.embed_tokens.kind(), lm.embed_tokens.device());
    let px = samples.iter().map(|s| tiles(&s.inputs, kind, device)).collect::<anyhow::Result<Vec<_>>>()?;
    let px = Tensor::f_cat(&px, 0)?;
    let prompts: Vec<Vec<i64>> = samples.iter().map(|s| s.prompt_ids.clone()).collect();
    let stop = tok.im_end as i64;
    let out = tch::no_grad(|| model.generate(&prompts, Some(&px), max_new, stop, ogd_models::qwen2::Sampling::Greedy))?;
    Ok(out
        .into_iter()
        .map(|mut v| {
            if v.last() == Some(&stop) {
                v.pop();
            }
            v
        })
        .collect())
}

/// Share of positions where `got` equals `want` (over the longer length): how closely greedy
/// reasoning follows the reference tokens.
pub fn token_agreement(got: &[i64], want: &[i64]) -> f64 {
    let n = got.len().max(want.len());
    if n == 0 {
        return 1.0;
    }
    got.iter().zip(want).filter(|(a, b)| a == b).count() as f64 / n as f64
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::train::setup::load_tokenizer;
    use std::path::PathBuf;
    use ogd_data::inputs::ModelInputs;

    fn fixture() -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures/models/internvl-300m-original")
    }

    /// The tokenizer takes the model's image tokens per tile from its config.json: 256 for InternVL3's
    /// 448 / 14 tiles (the fixture), 64 for 28-pixel patches (the tiny jobs' models).
    #[test]
    fn tokenizer_follows_the_models_tiles() {
        let tok_path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures/tokenizer/tokenizer.json");
        assert_eq!(load_tokenizer(&tok_path, &fixture()).unwrap().tokens_per_tile, 256);
        let dir = std::env::temp_dir().join(format!("ogd-student-tiles-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let mut cfg: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(fixture().join("config.json")).unwrap()).unwrap();
        cfg["vision_config"]["patch_size"] = 28.into();
        std::fs::write(dir.join("config.json"), cfg.to_string()).unwrap();
        assert_eq!(load_tokenizer(&tok_path, &dir).unwrap().tokens_per_tile, 64);
        let e = load_tokenizer(&tok_path, &dir.join("absent")).err().unwrap();
        assert!(format!("{e:#}").contains("absent"), "{e:#}");
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// A sample of one random tile, `extra` more prompt tokens and an answer of `m` tokens, with
    /// random teacher targets (hidden 48, top-4), all keyed by `seed`.
    fn test_item(id: &str, m: usize, extra: usize, seed: i64) -> Item {
        tch::manual_seed(100 + seed);
        let mut prompt: Vec<i64> = vec![3, 4, 5];
        prompt.extend(std::iter::repeat_n(300i64, 256));
        prompt.extend((0..extra as i64).map(|i| 6 + i));
        let answer: Vec<i64> = (0..m as i64).map(|i| 10 + 10 * i + seed).collect();
        let n = answer.len() as i64;
        Item {
            sample: StudentSample {
                id: id.into(),
                inputs: ModelInputs { name: id.into(), pixel_values: Vec::try_from(Tensor::randn([3 * 448 * 448], (Kind::Float, Device::Cpu))).unwrap(), tiles_per_camera: vec![1], past: [[0.0; 6]; 16], intent: ogd_data::frame::Intent::GoStraight, future: None, raters: vec![] },
                prompt_ids: prompt,
                answer_ids: answer.clone(),
            },
            teacher: Some(TeacherSample {
                id: id.into(),
                tokens: Tensor::from_slice(&answer),
                hidden: Tensor::randn([n, 48], (Kind::Float, Device::Cpu)),
                top_k: Some((Tensor::randint(320, [n, 4], (Kind::Int64, Device::Cpu)), Tensor::randn([n, 4], (Kind::Float, Device::Cpu)))),
            }),
        }
    }

    fn distill_student(dropout: f64) -> Student {
        tch::manual_seed(0);
        let mut job = DistillJob::default();
        job.distill.mode = TrainMode::Distill;
        job.distill.weights = DistillWeights { logit: 1.0, kl: 0.5, embed: 0.7, temperature: 2.0 };
        job.distill.chunk_tokens = 3;
        job.lora.dropout = dropout;
        job.lora.r = 4;
        let (model, _) = InternVl::load(&fixture(), Kind::Float, Device::Cpu).unwrap();
        let mut s = Student::new(&job, model, Some(48), Kind::Float, Device::Cpu, None, None).unwrap();
        // Non-zero B, so every LoRA gradient is non-zero.
        for (name, mut t) in s.parameters() {
            if name.ends_with("lora_B.weight") {
                tch::no_grad(|| t.copy_(&(Tensor::randn(t.size(), (Kind::Float, Device::Cpu)) * 0.1)));
            }
        }
        s
    }

    /// The trainable tensors' gradients, taken (and zeroed).
    fn take_grads(s: &mut Student) -> Vec<Tensor> {
        s.parameters().into_iter().map(|(_, mut t)| {
            let g = t.grad().copy();
            t.zero_grad();
            g
        }).collect()
    }

    /// A packed micro-batch (two samples of different lengths, right-padded, LoRA dropout on, keyed
    /// per row) gives the loss parts and gradients of the same samples one by one under their own
    /// keys, checkpointed and not; samples without teacher targets beside ones with them are refused.
    #[test]
    fn a_packed_micro_batch_equals_its_samples_one_by_one() {
        let mut s = distill_student(0.3);
        let (a, b) = (test_item("a", 7, 2, 0), test_item("b", 4, 9, 1));
        let (ka, kb) = (ogd_ops::rng::Key::new(11), ogd_ops::rng::Key::new(12));
        let norm = 11.0;
        for ckpt in [true, false] {
            s.checkpoint_activations = ckpt;
            let pa = ogd_models::lora::dropout_scope(ka, || s.loss(&[&a], norm, true)).unwrap();
            let pb = ogd_models::lora::dropout_scope(kb, || s.loss(&[&b], norm, true)).unwrap();
            let alone = take_grads(&mut s);
            let p = ogd_models::lora::dropout_scope_rows(vec![ka, kb], || s.loss(&[&a, &b], norm, true)).unwrap();
            let packed = take_grads(&mut s);
            for (what, x, y) in [("total", p.total, pa.total + pb.total), ("logit", p.logit, pa.logit + pb.logit), ("kl", p.kl, pa.kl + pb.kl), ("embed", p.embed, pa.embed + pb.embed)] {
                assert!((x - y).abs() < 1e-5 * y.abs() && y != 0.0, "checkpointed {ckpt}: {what} packed {x} against {y} one by one");
            }
            for (x, y) in packed.iter().zip(&alone) {
                let scale = f64::try_from(y.abs().max()).unwrap();
                assert!(scale > 0.0 && f64::try_from((x - y).abs().max()).unwrap() < 1e-4 * scale, "checkpointed {ckpt}: a gradient differs");
            }
            // Another key for b changes the packed gradient: row b's masks come from its key.
            let _ = ogd_models::lora::dropout_scope_rows(vec![ka, ogd_ops::rng::Key::new(13)], || s.loss(&[&a, &b], norm, true)).unwrap();
            let other = take_grads(&mut s);
            assert!(other.iter().zip(&packed).any(|(x, y)| f64::try_from((x - y).abs().max()).unwrap() > 1e-3 * f64::try_from(y.abs().max()).unwrap()));
        }
        let mut bare = test_item("c", 3, 0, 2);
        bare.teacher = None;
        let e = ogd_models::lora::dropout_scope_rows(vec![ka, kb], || s.loss(&[&a, &bare], norm, true)).unwrap_err();
        assert!(format!("{e:#}").contains("\"c\" has no teacher"), "{e:#}");
    }

    /// The student's step gives the same loss and the same LoRA and projection gradients whether the
    /// decoder is checkpointed (layer loop, recompute), selectively recomputed (`recompute_layers`) or
    /// run as one graph.
    #[test]
    fn checkpointed_step_equals_plain_step() {
        let mut s = distill_student(0.0);
        let item = test_item("t", 7, 2, 0);
        let n = item.sample.answer_ids.len() as i64;
        let grads = |s: &mut Student, ckpt: bool, recompute: usize| -> (Parts, Vec<Tensor>) {
            s.checkpoint_activations = ckpt;
            s.recompute_layers = recompute;
            let p = s.loss(&[&item], n as f64, true).unwrap();
            (p, take_grads(s))
        };
        let (pb, gb) = grads(&mut s, false, 0);
        // Every layer recomputed, then selective recompute (the first layer only, none).
        for recompute in [usize::MAX, 1, 0] {
            let (pa, ga) = grads(&mut s, true, recompute);
            assert!((pa.total - pb.total).abs() < 1e-6 * pb.total.abs() && pa.kl > 0.0 && pa.embed > 0.0, "{recompute} recomputed");
            assert_eq!(ga.len(), gb.len());
            for (a, b) in ga.iter().zip(&gb) {
                let scale = f64::try_from(b.abs().max()).unwrap();
                assert!(scale > 0.0);
                assert!(f64::try_from((a - b).abs().max()).unwrap() < 1e-5 * scale, "{recompute} layers recomputed");
            }
        }
        // Every adapted linear as one autograd node (lora.fused_backward), checkpointed: the same.
        lora::set_fused_backward(&mut s.model, true);
        let (pa, ga) = grads(&mut s, true, usize::MAX);
        assert!((pa.total - pb.total).abs() < 1e-6 * pb.total.abs(), "fused backward: loss {} against {}", pa.total, pb.total);
        for (a, b) in ga.iter().zip(&gb) {
            let scale = f64::try_from(b.abs().max()).unwrap();
            assert!(f64::try_from((a - b).abs().max()).unwrap() < 1e-5 * scale, "fused backward: a gradient differs");
        }
    }
}
