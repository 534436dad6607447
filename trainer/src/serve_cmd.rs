//! `ogd serve`: an InternVL model (a distilled student with its adapter, or any checkpoint ogd loads)
//! behind the OpenAI chat-completions API (`ogd_serve::server`), and `ogd generate`, the same prompt
//! and model answered once on the command line (what the server's answers are checked against).

use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};

use anyhow::Context;
use ogd_data::image::{decode_jpeg, tiles};
use ogd_data::tokenizer::{chat_text, ChatTokenizer, ChatTurn, Piece, INTERNVL_SYSTEM};
use ogd_models::internvl::InternVl;
use ogd_models::qwen2::Sampling;
use ogd_serve::server::{Finish, Generator, Job, Options, Sink};
use ogd_serve::wire::{data_url_bytes, Message, Part};
use tch::{Device, Kind, Tensor};

use crate::config::DeviceChoice;
use crate::forward::Dtype;

/// The model to load, shared by `serve` and `generate`.
#[derive(clap::Args, Debug)]
pub struct ModelArgs {
    /// InternVL model folder: config.json, safetensors, tokenizer.json.
    #[arg(long)]
    pub model: PathBuf,
    /// A PEFT LoRA adapter (e.g. a distill run's final/adapter) applied to the model.
    #[arg(long)]
    pub adapter: Option<PathBuf>,
    /// tokenizer.json (default: the model folder's).
    #[arg(long)]
    pub tokenizer: Option<PathBuf>,
    #[arg(long, value_enum, default_value = "cpu")]
    pub device: DeviceChoice,
    /// Default: bf16 on CUDA, f32 on the CPU.
    #[arg(long, value_enum)]
    pub dtype: Option<Dtype>,
    /// Tiles per image at most (InternVL's dynamic tiling, plus a thumbnail when more than one).
    #[arg(long, default_value_t = 6)]
    pub max_tiles: u32,
    /// How the model decodes: plain (the KV-cache loop), static (a preallocated cache, the step of
    /// fixed shape), graph (that step as a CUDA graph for greedy requests; static otherwise). Under
    /// `--batching continuous`, graph replays the running batch's step as a CUDA graph (any sampling:
    /// the sampling happens after it); the others step it eagerly. fused: graph with q, k, v as one
    /// GEMM and fewer kernels a layer (docs/models.md "Decode paths"): the default, held to the plain
    /// loop's tokens by the CPU tests and in f32 at the 8B shape on an H200.
    #[arg(long, default_value = "fused")]
    pub decode: ogd_models::decode::Decode,
    #[command(flatten)]
    pub decode_kernels: crate::config::DecodeKernelArgs,
}

#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum Batching {
    Static,
    Continuous,
}

#[derive(clap::Args, Debug)]
pub struct ServeArgs {
    #[command(flatten)]
    pub model: ModelArgs,
    /// The address to bind: loopback unless told otherwise.
    #[arg(long, default_value = "127.0.0.1")]
    pub host: String,
    /// 0 picks a free port (the address is printed).
    #[arg(long, default_value_t = 8000)]
    pub port: u16,
    /// Require `Authorization: Bearer KEY` (or set OGD_API_KEY).
    #[arg(long, env = "OGD_API_KEY", hide_env_values = true)]
    pub api_key: Option<String>,
    /// The model's id in /v1/models and answers (default: the model folder's name).
    #[arg(long)]
    pub served_name: Option<String>,
    /// Requests run together: in one generation (static), or the running batch's rows (continuous).
    #[arg(long, default_value_t = 8)]
    pub max_batch: usize,
    /// static: the requests queued while a batch runs make the next batch; continuous: a request
    /// joins the running batch at the next token and leaves when it ends (docs/serve.md "Batching").
    #[arg(long, value_enum, default_value = "static")]
    pub batching: Batching,
    /// Continuous batching: the tokens (prompt + new) each row holds; longer requests are refused.
    #[arg(long, default_value_t = 4096)]
    pub max_context: i64,
    #[command(flatten)]
    pub batch: BatchOptions,
    /// Requests waiting beyond the running batch; more are answered 503.
    #[arg(long, default_value_t = 64)]
    pub max_queue: usize,
    /// The most tokens a request may ask for.
    #[arg(long, default_value_t = 4096)]
    pub max_tokens: u32,
    /// What a request that names no max_tokens gets.
    #[arg(long, default_value_t = 512)]
    pub default_max_tokens: u32,
    /// Larger request bodies are answered 413.
    #[arg(long, default_value_t = 32 << 20)]
    pub max_body_bytes: usize,
    /// Testing clients only: answer a share of requests with faults, e.g. `429=0.2,500=0.1,slow=0.1,malformed=0.1,slow_ms=3000,seed=1`.
    #[arg(long)]
    pub faults: Option<String>,
    /// Append each chat request (images as their size) to this JSONL file.
    #[arg(long)]
    pub request_log: Option<PathBuf>,
}

#[derive(clap::Args, Debug)]
pub struct GenerateArgs {
    #[command(flatten)]
    pub model: ModelArgs,
    /// The user's text.
    #[arg(long)]
    pub prompt: String,
    /// The system message (default: InternVL's own, as the server uses when a request has none).
    #[arg(long)]
    pub system: Option<String>,
    /// JPEG images, placed before the text in the user's turn.
    #[arg(long = "image")]
    pub images: Vec<PathBuf>,
    #[arg(long, default_value_t = 64)]
    pub max_tokens: usize,
    /// Print `{"text", "ids"}` instead of the text.
    #[arg(long)]
    pub json: bool,
}

/// A loaded model, its tokenizer and how to tile images for it.
pub struct Loaded {
    pub model: InternVl,
    /// Shared with the server's prompt makers.
    pub tok: std::sync::Arc<ChatTokenizer>,
    pub kind: Kind,
    pub device: Device,
    pub max_tiles: u32,
    pub name: String,
    /// The running batch under `--batching continuous`; None: static batches.
    pub running: Option<Running>,
    /// Where the worker's time went (`ogd bench serve` reports it).
    pub time: std::sync::Arc<WorkerTime>,
}

/// The worker's time by what it did, in nanoseconds: newcomers joining (their prefill), the running
/// batch's steps (with how many rows ran in them), static batches.
#[derive(Debug, Default)]
pub struct WorkerTime {
    pub join_ns: AtomicU64,
    pub joined: AtomicU64,
    pub join_groups: AtomicU64,
    /// Each join group's size, in order.
    pub join_sizes: std::sync::Mutex<Vec<usize>>,
    /// Prompt tokens prefilled, and the sum of their prompts' squared lengths (causal attention's work).
    pub prefill_tokens: AtomicU64,
    pub prefill_square: AtomicU64,
    /// Prompt tokens not prefilled because a shared prefix's keys were there (held, or its group's
    /// computed once; 0 with `--no-shared-prefix`).
    pub prefill_shared: AtomicU64,
    pub step_ns: AtomicU64,
    pub steps: AtomicU64,
    /// Steps launched behind the one in flight.
    pub chained: AtomicU64,
    pub step_rows: AtomicU64,
    pub generate_ns: AtomicU64,
    /// Set by [`WorkerTime::reset`]: the counts are the measured run's, so a profiled step or join
    /// (`ogd bench serve --profile-step / --profile-join`) is one of it.
    pub measuring: std::sync::atomic::AtomicBool,
}

impl WorkerTime {
    fn add(counter: &AtomicU64, since: std::time::Instant) {
        counter.fetch_add(since.elapsed().as_nanos() as u64, Ordering::Relaxed);
    }

    /// Every counter back to zero (the bench's loaded phase counts from there).
    pub fn reset(&self) {
        for c in [&self.join_ns, &self.joined, &self.join_groups, &self.prefill_tokens, &self.prefill_square, &self.prefill_shared, &self.step_ns, &self.steps, &self.chained, &self.step_rows, &self.generate_ns] {
            c.store(0, Ordering::Relaxed);
        }
        self.join_sizes.lock().unwrap_or_else(|p| p.into_inner()).clear();
        self.measuring.store(true, Ordering::Relaxed);
    }

    /// As JSON: seconds in each, the joins and groups, the steps and their mean rows.
    pub fn report(&self) -> serde_json::Value {
        let get = |c: &AtomicU64| c.load(Ordering::Relaxed);
        let (steps, rows) = (get(&self.steps), get(&self.step_rows));
        serde_json::json!({
            "join_s": get(&self.join_ns) as f64 * 1e-9, "joined": get(&self.joined), "join_groups": get(&self.join_groups), "join_sizes": *self.join_sizes.lock().unwrap_or_else(|p| p.into_inner()), "prefill_tokens": get(&self.prefill_tokens), "prefill_square": get(&self.prefill_square), "prefill_shared": get(&self.prefill_shared),
            "step_s": get(&self.step_ns) as f64 * 1e-9, "steps": steps, "chained": get(&self.chained), "mean_rows_per_step": if steps > 0 { rows as f64 / steps as f64 } else { 0.0 },
            "generate_s": get(&self.generate_ns) as f64 * 1e-9,
        })
    }
}

pub fn load(a: &ModelArgs) -> anyhow::Result<Loaded> {
    let device = a.device.resolve("--device")?;
    let kind = crate::forward::Dtype::or_default_for(a.dtype, device);
    let tok_path = a.tokenizer.clone().unwrap_or_else(|| a.model.join("tokenizer.json"));
    let tok = ChatTokenizer::from_file(&tok_path).with_context(|| format!("loading the tokenizer {} (--tokenizer; by default tokenizer.json in the model folder)", tok_path.display()))?;
    let tok = crate::train::setup::for_model(tok, &a.model)?;
    let mut model = crate::train::setup::load_model(&a.model, kind, device, &tok)?;
    if let Some(dir) = &a.adapter {
        ogd_models::lora::load_peft(&mut model, dir).with_context(|| format!("loading the adapter {}", dir.display()))?;
    }
    model.language_model.decode = a.decode;
    a.decode_kernels.apply();
    let name = a.model.file_name().map_or_else(|| "ogd".into(), |n| n.to_string_lossy().into_owned());
    Ok(Loaded { model, tok: std::sync::Arc::new(tok), kind, device, max_tiles: a.max_tiles.max(1), name, running: None, time: Default::default() })
}

/// A prompt ready for the model: token ids and the pixel tiles of its images (in order).
pub struct Prompt {
    pub ids: Vec<i64>,
    pub tiles: Vec<f32>,
    pub n_tiles: usize,
}

/// What turns chat messages into a prompt: the tokenizer and the tiling, without the model, so the
/// server makes prompts beside the worker (`Generator::preparer`).
#[derive(Clone)]
pub struct PromptMaker {
    pub tok: std::sync::Arc<ChatTokenizer>,
    pub max_tiles: u32,
}

impl Loaded {
    pub fn prompt_maker(&self) -> PromptMaker {
        PromptMaker { tok: self.tok.clone(), max_tiles: self.max_tiles }
    }

    /// [`PromptMaker::prompt`] with this model's tokenizer and tiling.
    pub fn prompt(&self, messages: &[Message]) -> Result<Prompt, String> {
        self.prompt_maker().prompt(messages)
    }
}

impl PromptMaker {
    /// The internvl2_5 template of `messages` (InternVL's system message when they have none), each
    /// image a data URL of a JPEG, tiled as in training.
    pub fn prompt(&self, messages: &[Message]) -> Result<Prompt, String> {
        let mut turns = Vec::with_capacity(messages.len() + 1);
        if !messages.iter().any(|m| matches!(m.role.as_str(), "system" | "developer")) {
            turns.push(ChatTurn { role: "system".into(), pieces: vec![Piece::Text(INTERNVL_SYSTEM.into())] });
        }
        let (mut pixels, mut n_tiles) = (Vec::new(), 0);
        for (i, m) in messages.iter().enumerate() {
            let role = if m.role == "developer" { "system" } else { m.role.as_str() };
            let mut pieces = Vec::new();
            for (j, part) in m.content.parts().into_iter().enumerate() {
                match part {
                    Part::Text { text } => pieces.push(Piece::Text(text)),
                    Part::ImageUrl { image_url } => {
                        let what = format!("messages[{i}].content[{j}].image_url");
                        let jpeg = data_url_bytes(&image_url.url).map_err(|e| format!("{what}: {e}"))?;
                        let img = decode_jpeg(&jpeg, &what).map_err(|e| e.to_string())?;
                        let (n, t) = tiles(&img, true, self.max_tiles);
                        pieces.extend([Piece::Image { tiles: n }, Piece::Text("\n".into())]);
                        pixels.extend(t);
                        n_tiles += n;
                    }
                }
            }
            turns.push(ChatTurn { role: role.into(), pieces });
        }
        let ids: Vec<i64> = self.tok.encode(&chat_text(&turns, self.tok.tokens_per_tile)).map_err(|e| e.to_string())?.into_iter().map(i64::from).collect();
        Ok(Prompt { ids, tiles: pixels, n_tiles })
    }
}

impl Loaded {
    /// The last step's tokens, collected and not yet streamed, to their clients (before a newcomer
    /// may take a row they leave).
    /// Every launched step collected and every collected token streamed: the batch settled, so
    /// that newcomers can join.
    fn stream_unfed(&mut self, sink: &mut dyn Sink) -> Result<(), String> {
        let Some(r) = self.running.as_mut() else { return Ok(()) };
        settle(r, &self.time)?;
        let unfed = std::mem::take(&mut r.unfed);
        stream(r, unfed, &self.tok, sink)
    }

    fn pixel_values(&self, prompts: &[&Prompt]) -> anyhow::Result<Option<Tensor>> {
        let n: usize = prompts.iter().map(|p| p.n_tiles).sum();
        if n == 0 {
            return Ok(None);
        }
        let flat: Vec<f32> = prompts.iter().flat_map(|p| p.tiles.iter().copied()).collect();
        Ok(Some(crate::train::setup::pixels(&flat, n as i64, 448, self.kind, self.device)?))
    }

    /// Newcomers prefilled whole into the running batch (one alone, or a group in one forward, their
    /// images in order): every job accepted, then each one's first text; a job that ends there leaves.
    fn join_group(&mut self, group: Vec<(usize, Job, Prompt)>, sink: &mut dyn Sink) -> Result<Vec<Result<(), String>>, String> {
        for (key, _, prompt) in &group {
            sink.accept(*key, prompt.ids.len() as u64);
        }
        let prompts: Vec<&Prompt> = group.iter().map(|(_, _, p)| p).collect();
        let pixels = self.pixel_values(&prompts).map_err(|e| e.to_string())?;
        let im_end = self.tok.im_end as i64;
        let reqs: Vec<ogd_models::batcher::Request> =
            group.iter().map(|(_, job, p)| ogd_models::batcher::Request { prompt: p.ids.clone(), max_new: job.max_tokens as usize, stop: im_end, sampling: sampling_of(job) }).collect();
        let (model, tok) = (&self.model, &*self.tok);
        let r = self.running.as_mut().ok_or("this server runs static batches")?;
        let tokens = ogd_ops::phases::phase("prefill", || tch::no_grad(|| r.batch.admit_many(&model.language_model, &mut ogd_models::layer_loop::Resident, &reqs, &|ids| model.embed(ids, pixels.as_ref())))).map_err(|e| e.to_string())?;
        // What the prefill computed: each prompt's tokens but the shared prefix's (a group's common
        // prefix once, a held one not at all), and its attention: each prompt's rest over the prefix
        // and itself, l² - prefix² a prompt whose prefix was shared.
        let admitted = &reqs[..tokens.len().min(reqs.len())];
        let (shared, prefix) = if admitted.is_empty() { (0, 0) } else { (r.batch.last_shared.0 as u64, r.batch.last_shared.1 as u64) };
        for req in admitted {
            let l = req.prompt.len() as u64;
            self.time.prefill_tokens.fetch_add(l, Ordering::Relaxed);
            self.time.prefill_square.fetch_add(l * l, Ordering::Relaxed);
        }
        self.time.prefill_tokens.fetch_sub(shared, Ordering::Relaxed);
        self.time.prefill_square.fetch_sub(shared * prefix, Ordering::Relaxed);
        self.time.prefill_shared.fetch_add(shared, Ordering::Relaxed);
        let mut results = Vec::with_capacity(group.len());
        let mut tokens = tokens.into_iter();
        for (key, job, _) in group {
            let Some(t) = tokens.next() else {
                results.push(Err("no room in the running batch".to_string()));
                continue;
            };
            let mut d = Decoding::new(job.max_tokens);
            let more = feed(&mut d, &job, tok, im_end, t.id, sink, key);
            if t.done || !more {
                if !t.done {
                    r.batch.release(t.row);
                }
                results.push(finish(&mut d, tok, sink, key));
                continue;
            }
            r.jobs[t.row] = Some(RunningJob { key, job, dec: d });
            results.push(Ok(()));
        }
        Ok(results)
    }

    /// The model's context, or a running batch's row when smaller (a request that does not fit is
    /// then a 400 before it reaches the worker).
    fn context_limit(&self) -> usize {
        let model = self.model.cfg.llm.max_position_embeddings as usize;
        self.running.as_ref().map_or(model, |r| model.min(r.batch.columns() as usize))
    }
}

/// The text of a sample's tokens so far, and what of it has been handed out.
struct Decoding {
    ids: Vec<u32>,
    /// The answer decoded so far, grown incrementally ([`Decoding::push`]).
    text: String,
    /// `ids[prefix..read]` were decoded into the end of `text` last; decoding from `prefix` keeps the
    /// byte-level BPE context that joins a token to the one before.
    prefix: usize,
    read: usize,
    sent: usize,
    finish: Option<Finish>,
    /// Ended by a stop string or a client gone: nothing more to hand out.
    cut: bool,
    max_tokens: u32,
    generated: u64,
}

impl Decoding {
    fn new(max_tokens: u32) -> Decoding {
        Decoding { ids: Vec::new(), text: String::new(), prefix: 0, read: 0, sent: 0, finish: None, cut: false, max_tokens, generated: 0 }
    }

    /// Append token `t` and the text it completes. Only the last few tokens are decoded per token
    /// (a whole-answer decode per token made streaming quadratic in the answer's length); an
    /// unfinished UTF-8 sequence waits for the tokens that finish it unless `last`.
    fn push(&mut self, tok: &ChatTokenizer, t: Option<u32>, last: bool) -> Result<(), String> {
        self.ids.extend(t);
        let before = tok.decode(&self.ids[self.prefix..self.read], true).map_err(|e| e.to_string())?;
        let now = tok.decode(&self.ids[self.prefix..], true).map_err(|e| e.to_string())?;
        if now.len() <= before.len() || (now.ends_with('\u{FFFD}') && !last) {
            return Ok(());
        }
        match now.strip_prefix(before.as_str()) {
            Some(new) => self.text.push_str(new),
            // The window decoded differently with the new token: take the whole answer again (rare).
            None => self.text = tok.decode(&self.ids, true).map_err(|e| e.to_string())?,
        }
        self.prefix = self.read;
        self.read = self.ids.len();
        Ok(())
    }
}

impl Generator for Loaded {
    type Prepared = Prompt;

    fn model_id(&self) -> String {
        self.name.clone()
    }

    fn prompt_bound(&self) -> Option<(usize, usize)> {
        Some((self.context_limit(), self.tok.max_token_bytes()))
    }

    /// The prompt of a job, and the context check, off the worker.
    fn preparer(&self) -> ogd_serve::server::Preparer<Prompt> {
        let (maker, context) = (self.prompt_maker(), self.context_limit());
        std::sync::Arc::new(move |job: &Job| {
            let p = maker.prompt(&job.messages)?;
            if p.ids.len() + job.max_tokens as usize > context {
                return Err(format!("the prompt's {} tokens and max_tokens {} exceed the model's context of {context} tokens", p.ids.len(), job.max_tokens));
            }
            Ok(p)
        })
    }

    fn generate(&mut self, batch: &[(Job, Prompt)], sink: &mut dyn Sink) -> Result<(), String> {
        if batch.is_empty() {
            return Ok(());
        }
        let time = self.time.clone();
        let _timed = Timed(&time.generate_ns, std::time::Instant::now());
        let jobs: Vec<&Job> = batch.iter().map(|(j, _)| j).collect();
        let prompts: Vec<&Prompt> = batch.iter().map(|(_, p)| p).collect();
        for (i, p) in prompts.iter().enumerate() {
            sink.accept(i, p.ids.len() as u64);
        }
        let live: Vec<usize> = (0..batch.len()).collect(); // job index of each prompt
        let sampling = sampling_of(jobs[live[0]]);
        let max_new = live.iter().map(|&i| jobs[i].max_tokens).max().unwrap_or(1) as usize;
        let pixels = self.pixel_values(&prompts).map_err(|e| e.to_string())?;
        let ids: Vec<Vec<i64>> = prompts.iter().map(|p| p.ids.clone()).collect();
        let mut dec: Vec<Decoding> = live.iter().map(|&i| Decoding::new(jobs[i].max_tokens)).collect();
        let im_end = self.tok.im_end as i64;
        let tok = &self.tok;
        let mut on_token = |k: usize, t: i64| -> bool { feed(&mut dec[k], jobs[live[k]], tok, im_end, t, sink, live[k]) };
        tch::no_grad(|| self.model.generate_streaming(&ids, pixels.as_ref(), max_new, im_end, sampling, &mut on_token)).map_err(|e| e.to_string())?;
        for (k, d) in dec.iter_mut().enumerate() {
            finish(d, &self.tok, sink, live[k])?;
        }
        Ok(())
    }

    fn continuous(&self) -> bool {
        self.running.is_some()
    }

    fn has_room(&self) -> bool {
        self.running.as_ref().is_some_and(|r| r.batch.has_room())
    }

    fn room(&self) -> usize {
        self.running.as_ref().map_or(0, |r| r.batch.free_rows())
    }

    /// The newcomers of one token boundary prefilled together (`Batcher::admit_many`), unless they
    /// are prefilled a chunk per step (each then joins alone); a failed prefill fails the group.
    fn join_all(&mut self, group: Vec<(usize, Job, Prompt)>, sink: &mut dyn Sink) -> Vec<Result<(), String>> {
        let (n, time) = (group.len(), self.time.clone());
        // The rows the last step freed still hold their jobs until its tokens are streamed; a step
        // still in flight is waited for (stepping's time).
        let settle = std::time::Instant::now();
        let settled = self.stream_unfed(sink);
        WorkerTime::add(&time.step_ns, settle);
        if let Err(e) = settled {
            return vec![Err(e); n];
        }
        let t = std::time::Instant::now();
        // The join group `profile_join` names, alone inside the profiler's range.
        let profiled = match (self.running.as_ref().and_then(|r| r.profile_join), self.device) {
            (Some(k), tch::Device::Cuda(d)) if time.measuring.load(Ordering::Relaxed) && time.join_groups.load(Ordering::Relaxed) + 1 >= k => {
                self.running.as_mut().expect("checked").profile_join = None;
                tch::Cuda::synchronize(d as i64);
                ogd_ops::cuda::Gpu::get(d).ok()
            }
            _ => None,
        };
        let results = if self.running.as_ref().is_some_and(|r| r.chunked) {
            group.into_iter().map(|(key, job, prompt)| self.join(key, job, prompt, sink)).collect()
        } else if let Some(gpu) = profiled {
            let d = gpu.ordinal() as i64;
            gpu.profiled(|| -> anyhow::Result<Vec<Result<(), String>>> {
                let r = self.join_group(group, sink).unwrap_or_else(|e| vec![Err(e); n]);
                tch::Cuda::synchronize(d);
                Ok(r)
            })
            .unwrap_or_else(|e| vec![Err(e.to_string()); n])
        } else {
            self.join_group(group, sink).unwrap_or_else(|e| vec![Err(e); n])
        };
        WorkerTime::add(&time.join_ns, t);
        time.joined.fetch_add(n as u64, Ordering::Relaxed);
        time.join_groups.fetch_add(1, Ordering::Relaxed);
        time.join_sizes.lock().unwrap_or_else(|p| p.into_inner()).push(n);
        results
    }

    fn running(&self) -> usize {
        // Tokens not yet streamed keep the worker stepping (a step with no row only streams them).
        self.running.as_ref().map_or(0, |r| r.batch.running() + usize::from(!r.unfed.is_empty() || r.batch.in_flight() > 0))
    }

    fn live(&self) -> usize {
        self.running.as_ref().map_or(0, |r| r.batch.running())
    }

    fn clear(&mut self) {
        if let Some(r) = &mut self.running {
            // Steps left in flight by the failure are dropped with the rest.
            while r.batch.in_flight() > 0 {
                let _ = r.batch.collect();
            }
            r.unfed.clear();
            for (row, job) in r.jobs.iter_mut().enumerate() {
                if job.take().is_some() {
                    r.batch.release(row);
                }
            }
        }
    }

    /// Prefill the newcomer alone (its images spliced in) and give it a row of the running batch.
    fn join(&mut self, key: usize, job: Job, prompt: Prompt, sink: &mut dyn Sink) -> Result<(), String> {
        self.stream_unfed(sink)?;
        if !self.running.as_ref().is_some_and(|r| r.chunked) {
            return self.join_group(vec![(key, job, prompt)], sink)?.pop().unwrap_or_else(|| Err("the prefill gave no answer".into()));
        }
        sink.accept(key, prompt.ids.len() as u64);
        let pixels = self.pixel_values(&[&prompt]).map_err(|e| e.to_string())?;
        let req = ogd_models::batcher::Request { prompt: prompt.ids, max_new: job.max_tokens as usize, stop: self.tok.im_end as i64, sampling: sampling_of(&job) };
        let model = &self.model;
        let r = self.running.as_mut().ok_or("this server runs static batches")?;
        // Its first token comes out of the step that ends its prompt.
        let row = tch::no_grad(|| r.batch.admit_chunked(&req, &|ids| model.embed(ids, pixels.as_ref()))).map_err(|e| e.to_string())?.ok_or("no room in the running batch")?;
        r.jobs[row] = Some(RunningJob { key, dec: Decoding::new(job.max_tokens), job });
        Ok(())
    }

    /// One token for every running job; a job that ended (its end token, a stop string, max_tokens,
    /// its client gone) leaves, and its row takes the next newcomer. Overlapped (the default without
    /// chunked prefill): this step is launched, the last one's tokens streamed while the card runs
    /// it, then its own collected for the next call. Chained (the default where every row is
    /// greedy): the step after it is launched too, from the inputs it leaves on the device, before
    /// its tokens are read, so the card never waits for the host between steps; one step stays in
    /// flight from call to call.
    fn step(&mut self, sink: &mut dyn Sink) -> Result<(), String> {
        let model = &self.model;
        let Some(r) = self.running.as_mut() else { return Ok(()) };
        let t = std::time::Instant::now();
        let _timed = Timed(&self.time.step_ns, t);
        let lm = &model.language_model;
        if !r.overlap {
            let tokens = tch::no_grad(|| r.batch.step(lm, &mut ogd_models::layer_loop::Resident)).map_err(|e| e.to_string())?;
            self.time.steps.fetch_add(1, Ordering::Relaxed);
            self.time.step_rows.fetch_add(tokens.len() as u64, Ordering::Relaxed);
            return stream(r, tokens, &self.tok, sink);
        }
        let launch = |r: &mut Running| tch::no_grad(|| r.batch.launch(lm, &mut ogd_models::layer_loop::Resident)).map_err(|e| e.to_string());
        if let (Some(at), tch::Device::Cuda(d)) = (r.profile_at, self.device) {
            if self.time.measuring.load(Ordering::Relaxed) && self.time.steps.load(Ordering::Relaxed) >= at {
                // This step alone inside the profiler's range (ncu --profile-from-start off), the
                // card idle on both sides.
                r.profile_at = None;
                settle(r, &self.time)?;
                tch::Cuda::synchronize(d as i64);
                let gpu = ogd_ops::cuda::Gpu::get(d).map_err(|e| e.to_string())?;
                gpu.profiled(|| -> anyhow::Result<()> {
                    launch(r).map_err(anyhow::Error::msg)?;
                    tch::Cuda::synchronize(d as i64);
                    Ok(())
                })
                .map_err(|e| e.to_string())?;
            }
        }
        if r.batch.in_flight() == 0 {
            launch(r)?;
        }
        if r.chain && r.batch.can_chain() {
            launch(r)?;
            self.time.chained.fetch_add(1, Ordering::Relaxed);
        }
        let earlier = std::mem::take(&mut r.unfed);
        stream(r, earlier, &self.tok, sink)?;
        if r.batch.in_flight() > 0 {
            r.unfed = r.batch.collect().map_err(|e| e.to_string())?;
            self.time.steps.fetch_add(1, Ordering::Relaxed);
            self.time.step_rows.fetch_add(r.unfed.len() as u64, Ordering::Relaxed);
        }
        Ok(())
    }
}

/// Every step in flight collected, its tokens after the unstreamed ones (counted as steps).
fn settle(r: &mut Running, time: &WorkerTime) -> Result<(), String> {
    while r.batch.in_flight() > 0 {
        let tokens = r.batch.collect().map_err(|e| e.to_string())?;
        time.steps.fetch_add(1, Ordering::Relaxed);
        time.step_rows.fetch_add(tokens.len() as u64, Ordering::Relaxed);
        r.unfed.extend(tokens);
    }
    Ok(())
}

/// A step's tokens to their jobs' clients; a job that ended leaves (its row released when the batch
/// did not end it itself).
fn stream(r: &mut Running, tokens: Vec<ogd_models::batcher::Token>, tok: &ChatTokenizer, sink: &mut dyn Sink) -> Result<(), String> {
    let im_end = tok.im_end as i64;
    for t in tokens {
        let Some(j) = r.jobs[t.row].as_mut() else { continue };
        let more = feed(&mut j.dec, &j.job, tok, im_end, t.id, sink, j.key);
        if t.done || !more {
            if !t.done {
                r.batch.release(t.row);
            }
            let mut j = r.jobs[t.row].take().expect("a running job");
            finish(&mut j.dec, tok, sink, j.key)?;
        }
    }
    Ok(())
}

/// Adds the time since its start to its counter when dropped (at every return of what it times).
struct Timed<'a>(&'a AtomicU64, std::time::Instant);

impl Drop for Timed<'_> {
    fn drop(&mut self) {
        WorkerTime::add(self.0, self.1);
    }
}

/// The sampling a job asked for, as the model takes it.
fn sampling_of(job: &Job) -> Sampling {
    let s = job.sampling;
    if s.greedy() {
        Sampling::Greedy
    } else {
        Sampling::Sample { temperature: s.temperature, top_k: None, top_p: Some(s.top_p), seed: s.seed }
    }
}

/// `ogd serve --batching continuous`: the running batch and the job in each of its rows.
pub struct Running {
    batch: ogd_models::batcher::Batcher,
    jobs: Vec<Option<RunningJob>>,
    /// Newcomers prefilled a chunk per step (`--prefill-chunk`).
    chunked: bool,
    /// Each step launched before the last one's tokens are streamed, so the card steps while the
    /// host streams (`Batcher::launch` / `collect`; not with chunked prefill, nor `--serial-steps`).
    overlap: bool,
    /// The last step's tokens, collected and not yet streamed to their clients.
    unfed: Vec<ogd_models::batcher::Token>,
    /// Overlapped steps chained where every row is greedy (`Batcher::can_chain`; not with
    /// `--unchained-steps`).
    chain: bool,
    /// Profile the overlapped step that follows this many steps (`ogd bench serve --profile-step`).
    pub profile_at: Option<u64>,
    /// Profile the prefill of this join group (1: the first; `ogd bench serve --profile-join`).
    pub profile_join: Option<u64>,
}

/// How a running batch prefills its newcomers, attends and steps (`--batching continuous` of `ogd
/// serve` and `ogd bench serve`).
#[derive(clap::Args, Debug, Clone, Default)]
pub struct BatchOptions {
    /// Continuous batching: prefill a newcomer's prompt this many tokens per step, after the running
    /// rows' token, so their streams keep flowing (0: the whole prompt between two steps).
    #[arg(long, default_value_t = 0)]
    pub prefill_chunk: i64,
    /// Continuous batching: newcomers joining together are prefilled left-padded to the longest
    /// under a mask, not packed one after another in one row (the default; the comparison).
    #[arg(long)]
    pub padded_prefill: bool,
    /// Continuous batching with --prefill-chunk: each chunk in the same forward as the running rows'
    /// token (the weights read once for both), not in a forward of its own after it.
    #[arg(long)]
    pub mixed_prefill: bool,
    /// Continuous batching: capture the running step's CUDA graph for each span at its first step
    /// (requests then wait on the captures), not for every span when the server starts (the default).
    #[arg(long)]
    pub lazy_graphs: bool,
    /// Continuous batching: stream each step's text before the next step is launched (the
    /// comparison), not while the card runs it (the default without --prefill-chunk).
    #[arg(long)]
    pub serial_steps: bool,
    /// Continuous batching: each step attends every column of the cache, not only the live prefix
    /// (the default: up to the write column's next multiple of 256, a CUDA graph per span): the comparison.
    #[arg(long)]
    pub full_span: bool,
    /// Continuous batching: launch each step only after the last one's tokens are read (the
    /// comparison), not behind it from the inputs it leaves on the device (the default where every
    /// running request is greedy).
    #[arg(long)]
    pub unchained_steps: bool,
    /// Continuous batching: a group's prefilled keys and values copied into the batch request by
    /// request and layer (the comparison), not by one gather and scatter per layer (the default).
    #[arg(long)]
    pub install_each: bool,
    /// Continuous batching: a packed group's prompts attend one attention call each (the
    /// comparison), not all in one variable-length FlashAttention launch (the default on CUDA, bf16).
    #[arg(long)]
    pub packed_attention_each: bool,
    /// Continuous batching: every prompt prefilled whole (the comparison), not the prefix it shares
    /// (a system message) with the keys held from an earlier prefill or with the rest of its group
    /// once, every row given its own copy of its keys (the default where the prefill is packed and
    /// at least 16 tokens before the first image are shared).
    #[arg(long)]
    pub no_shared_prefix: bool,
    /// Continuous batching: newcomers go in at the write column wherever it is (the comparison), not
    /// after the columns left of every running row are dropped (the default: all of them in an idle
    /// batch, else a span step or more; every step attends from column 0).
    #[arg(long)]
    pub no_reclaim: bool,
    /// Continuous batching: when a request reaches an idle batch, gather the newcomers arriving with
    /// it (each within `--gather-quiet-ms` of the last) for up to this many milliseconds, so a burst is prefilled as
    /// one group (0: the first at once, the rest after a step).
    #[arg(long, default_value_t = 10)]
    pub gather_ms: u64,
    /// The gap without an arrival (and no request still being read) that ends the gathering before
    /// `--gather-ms`: clients whose requests come in bunches further apart need more.
    #[arg(long, default_value_t = 2)]
    pub gather_quiet_ms: u64,
}

impl BatchOptions {
    /// Each step launched before the last one's tokens are streamed (not with chunked prefill, nor
    /// `--serial-steps`).
    pub fn overlapped(&self) -> bool {
        self.prefill_chunk == 0 && !self.serial_steps
    }

    /// Overlapped steps chained behind the one in flight where every row is greedy.
    pub fn chained(&self) -> bool {
        self.overlapped() && !self.unchained_steps
    }
}

impl Running {
    /// `rows` requests of up to `columns` tokens each over `model`'s language model, prefilled and
    /// attending as `opts` says.
    pub fn new(model: &InternVl, rows: usize, columns: i64, opts: &BatchOptions) -> anyhow::Result<Running> {
        anyhow::ensure!(!opts.mixed_prefill || opts.prefill_chunk > 0, "--mixed-prefill puts --prefill-chunk's chunks into the running rows' step: give --prefill-chunk N too");
        let mut batch = ogd_models::batcher::Batcher::new(&model.language_model, rows, columns)?;
        batch.set_packed_prefill(!opts.padded_prefill);
        batch.set_mixed_prefill(opts.mixed_prefill);
        batch.set_live_span(!opts.full_span);
        batch.set_install_each(opts.install_each);
        batch.set_shared_prefix((!opts.no_shared_prefix).then(|| vec![model.cfg.image_token_id]));
        batch.set_reclaim(!opts.no_reclaim);
        ogd_models::qwen2::set_packed_varlen(!opts.packed_attention_each);
        if opts.prefill_chunk > 0 {
            batch.set_prefill_chunk(opts.prefill_chunk);
        }
        if !opts.lazy_graphs {
            let t = std::time::Instant::now();
            let n = tch::no_grad(|| batch.prepare(&model.language_model, &mut ogd_models::layer_loop::Resident))?;
            if n > 0 {
                tracing::info!(graphs = n, seconds = t.elapsed().as_secs_f64(), "the running step captured for every span");
            }
        }
        Ok(Running { batch, jobs: (0..rows).map(|_| None).collect(), chunked: opts.prefill_chunk > 0, overlap: opts.overlapped(), unfed: Vec::new(), chain: opts.chained(), profile_at: None, profile_join: None })
    }
}

struct RunningJob {
    key: usize,
    job: Job,
    dec: Decoding,
}

/// Token `t` of job `key`: its text handed out as far as it is decided (held back: what may begin a
/// stop string, an unfinished UTF-8 sequence). False when the job ends here (its end token, a stop
/// string, `max_tokens`, or nobody reading any more).
#[allow(clippy::too_many_arguments)]
fn feed(d: &mut Decoding, job: &Job, tok: &ChatTokenizer, im_end: i64, t: i64, sink: &mut dyn Sink, key: usize) -> bool {
    d.generated += 1;
    if t == im_end {
        d.finish = Some(Finish::Stop);
        return false;
    }
    if d.push(tok, Some(t as u32), false).is_err() {
        return true;
    }
    let text = &d.text;
    let mut from = d.sent.min(text.len());
    while !text.is_char_boundary(from) {
        from -= 1;
    }
    d.sent = from;
    let stop_at = job.stop.iter().filter_map(|s| text[from..].find(s.as_str()).map(|p| p + from)).min();
    if let Some(pos) = stop_at {
        if pos > d.sent {
            sink.text(key, &text[d.sent..pos]);
        }
        d.sent = pos;
        d.finish = Some(Finish::Stop);
        d.cut = true;
        return false;
    }
    let hold = job.stop.iter().map(|s| s.len().saturating_sub(1)).max().unwrap_or(0);
    let mut safe = text.len().saturating_sub(hold).max(d.sent);
    while !text.is_char_boundary(safe) {
        safe -= 1;
    }
    while safe > d.sent && text[..safe].ends_with('\u{FFFD}') {
        safe -= '\u{FFFD}'.len_utf8();
    }
    if safe > d.sent {
        if !sink.text(key, &text[d.sent..safe]) {
            d.finish = Some(Finish::Stop);
            d.cut = true;
            return false;
        }
        d.sent = safe;
    }
    if d.generated >= d.max_tokens as u64 {
        d.finish = Some(Finish::Length);
        return false;
    }
    true
}

/// A job's end: the rest of its text (unless cut), then `done`.
fn finish(d: &mut Decoding, tok: &ChatTokenizer, sink: &mut dyn Sink, key: usize) -> Result<(), String> {
    d.push(tok, None, true)?;
    let finish = d.finish.unwrap_or(Finish::Length);
    if let Some(rest) = d.text.get(d.sent..).filter(|r| !d.cut && !r.is_empty()) {
        sink.text(key, rest);
    }
    sink.done(key, finish, d.generated);
    Ok(())
}

pub fn serve(a: &ServeArgs) -> anyhow::Result<()> {
    let mut loaded = load(&a.model)?;
    if let Some(n) = &a.served_name {
        loaded.name = n.clone();
    }
    let faults = a.faults.as_deref().map(ogd_serve::faults::Faults::parse).transpose().context("--faults")?;
    if faults.is_some() {
        tracing::warn!("--faults: a share of requests will be answered with injected faults (for testing clients)");
    }
    anyhow::ensure!(a.default_max_tokens <= a.max_tokens, "--default-max-tokens {} exceeds --max-tokens {}", a.default_max_tokens, a.max_tokens);
    if a.batching == Batching::Continuous {
        let rows = a.max_batch.max(1);
        loaded.running = Some(Running::new(&loaded.model, rows, a.max_context, &a.batch).context("--batching continuous")?);
        tracing::info!(rows, columns = a.max_context, "continuous batching");
    }
    let opts = Options {
        addr: format!("{}:{}", a.host, a.port),
        api_key: a.api_key.clone(),
        max_body_bytes: a.max_body_bytes,
        max_queue: a.max_queue,
        max_batch: a.max_batch,
        max_tokens: a.max_tokens,
        default_max_tokens: a.default_max_tokens,
        faults,
        request_log: a.request_log.clone(),
        gather: std::time::Duration::from_millis(a.batch.gather_ms),
        gather_quiet: std::time::Duration::from_millis(a.batch.gather_quiet_ms),
        ..Options::default()
    };
    let name = loaded.name.clone();
    ogd_serve::server::serve(loaded, opts, |addr| {
        // One line on stdout a script (or test) can wait for.
        println!("ogd serve: {name} listening on http://{addr}/v1");
        use std::io::Write as _;
        let _ = std::io::stdout().flush();
    })?;
    Ok(())
}

pub fn generate(a: &GenerateArgs) -> anyhow::Result<()> {
    let loaded = load(&a.model)?;
    let mut messages = Vec::new();
    if let Some(s) = &a.system {
        messages.push(Message::text("system", s.clone()));
    }
    let mut parts = Vec::new();
    for p in &a.images {
        parts.push(Part::jpeg(&std::fs::read(p).with_context(|| format!("reading --image {}", p.display()))?));
    }
    parts.push(Part::Text { text: a.prompt.clone() });
    messages.push(Message { role: "user".into(), content: ogd_serve::wire::Content::Parts(parts) });
    let prompt = loaded.prompt(&messages).map_err(anyhow::Error::msg)?;
    let pixels = loaded.pixel_values(&[&prompt])?;
    let im_end = loaded.tok.im_end as i64;
    let mut ids = tch::no_grad(|| loaded.model.generate(std::slice::from_ref(&prompt.ids), pixels.as_ref(), a.max_tokens, im_end, Sampling::Greedy))?.remove(0);
    if ids.last() == Some(&im_end) {
        ids.pop();
    }
    let text = loaded.tok.decode(&ids.iter().map(|&t| t as u32).collect::<Vec<_>>(), true)?;
    if a.json {
        println!("{}", serde_json::json!({ "text": text, "ids": ids, "prompt_tokens": prompt.ids.len() }));
    } else {
        println!("{text}");
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The answer decoded token by token equals the whole answer decoded at once, on random ids
    /// (split UTF-8 sequences, invalid bytes, special tokens among them) and on real text.
    #[test]
    fn incremental_decoding_equals_the_whole_decode() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures/tokenizer/tokenizer.json");
        let tok = ChatTokenizer::from_file(&path).unwrap();
        let vocab = tok.vocab_size() as u64;
        let mut seqs: Vec<Vec<u32>> = vec![tok.encode("The ego vehicle slows: 行人正在过马路 🚸, then turns left.").unwrap()];
        let mut x = 0x9e37_79b9_7f4a_7c15u64;
        for len in [1, 7, 64, 300] {
            seqs.push((0..len).map(|_| { x ^= x << 13; x ^= x >> 7; x ^= x << 17; (x % vocab) as u32 }).collect());
        }
        for ids in seqs {
            let mut d = Decoding::new(u32::MAX);
            let mut grown = Vec::new();
            for &t in &ids {
                d.push(&tok, Some(t), false).unwrap();
                // Text handed out is never taken back.
                assert!(d.text.starts_with(grown.as_slice().iter().collect::<String>().as_str()));
                grown = d.text.chars().collect();
            }
            d.push(&tok, None, true).unwrap();
            assert_eq!(d.text, tok.decode(&ids, true).unwrap(), "ids {ids:?}");
        }
    }
}
