//! `ogd reflect`: the reasoning set from a served teacher (paper section 3.1). For each frame, three
//! rounds against an OpenAI-compatible chat-completions endpoint (vLLM, LMDeploy or SGLang serving
//! InternVL3-78B, or `ogd serve`): (a) bottom-up reasoning from the cameras, the command and the state
//! history; (b) top-down reasoning given the verbalized expert trajectory as well; (c) a reflective
//! summary reconciling them, which becomes the record's reasoning. `--rounds 1` asks once, without the
//! expert (the paper's standard chain-of-thought baseline).
//!
//! Resumable: frames already in `--out` are skipped and each record is one appended line (a crash never
//! tears one). Frames whose requests fail after every retry are listed in `<out>.failed.jsonl` and
//! retried alone with `--retry-failed`.

use std::collections::HashSet;
use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use anyhow::{bail, ensure, Context};
use indicatif::{ProgressBar, ProgressStyle};
use ogd_data::frame::E2eFrame;
use ogd_data::reasoning::{expert_waypoints, speed_of, ReasoningRecord, SetWriter};
use ogd_data::tfrecord::{expand_globs, for_each_record};
use ogd_serve::client::{Client, ClientOptions};
use ogd_serve::wire::{ChatRequest, Content, Message, Part};
use serde::{Deserialize, Serialize};

#[derive(clap::Args, Debug)]
pub struct ReflectArgs {
    /// TFRecord files or globs (WOD-E2E frames).
    #[arg(long = "input", required = true)]
    pub inputs: Vec<String>,
    /// The reasoning set (JSONL), created or extended.
    #[arg(long)]
    pub out: PathBuf,
    /// The API base of the teacher's server.
    #[arg(long, default_value = "http://127.0.0.1:8000/v1")]
    pub endpoint: String,
    /// The served model's id (default: the first of the server's /v1/models).
    #[arg(long)]
    pub model: Option<String>,
    #[arg(long, env = "OPENAI_API_KEY", hide_env_values = true)]
    pub api_key: Option<String>,
    /// The prompt template file (default: the built-in prompts/reflect-v1.toml).
    #[arg(long)]
    pub prompts: Option<PathBuf>,
    /// 3: bottom-up, top-down, reflective summary; 1: one round without the expert (standard CoT).
    #[arg(long, default_value_t = 3)]
    pub rounds: u8,
    /// Frames in flight at once.
    #[arg(long, default_value_t = 8)]
    pub concurrency: usize,
    #[arg(long, default_value_t = 512)]
    pub max_tokens: u32,
    /// 0 is greedy (reproducible).
    #[arg(long, default_value_t = 0.0)]
    pub temperature: f64,
    /// Seconds one request may take before it is retried.
    #[arg(long, default_value_t = 300.0)]
    pub timeout_s: f64,
    /// Attempts per request (429, 5xx, timeouts and malformed answers are retried).
    #[arg(long, default_value_t = 6)]
    pub attempts: u32,
    /// The first retry's wait; it doubles per attempt, up to 30 s.
    #[arg(long, default_value_t = 1000)]
    pub backoff_ms: u64,
    /// Only the frames listed in <out>.failed.jsonl.
    #[arg(long)]
    pub retry_failed: bool,
    /// At most this many frames (after those already done).
    #[arg(long)]
    pub limit: Option<usize>,
    /// Skip and count corrupt records instead of stopping at the first.
    #[arg(long)]
    pub skip_corrupt: bool,
}

/// The prompt file: a version and the four templates.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Prompts {
    pub version: String,
    pub system: String,
    pub bottom_up: String,
    pub top_down: String,
    pub summary: String,
    pub single: String,
}

const BUILTIN_PROMPTS: &str = include_str!("../../prompts/reflect-v1.toml");

impl Prompts {
    pub fn load(path: Option<&Path>) -> anyhow::Result<Prompts> {
        let (text, what) = match path {
            Some(p) => (std::fs::read_to_string(p).with_context(|| format!("reading the prompt file {}", p.display()))?, p.display().to_string()),
            None => (BUILTIN_PROMPTS.to_string(), "the built-in prompts/reflect-v1.toml".into()),
        };
        let p: Prompts = toml::from_str(&text).with_context(|| format!("{what}: expected version, system, bottom_up, top_down, summary, single"))?;
        let allowed: &[(&str, &str, &[&str])] = &[
            ("bottom_up", &p.bottom_up, &["intent", "speed", "history"]),
            ("top_down", &p.top_down, &["intent", "speed", "history", "expert"]),
            ("summary", &p.summary, &["intent", "speed", "history", "expert", "bottom_up", "top_down"]),
            ("single", &p.single, &["intent", "speed", "history"]),
        ];
        for (key, template, names) in allowed {
            for name in placeholders(template) {
                ensure!(names.contains(&name.as_str()), "{what}: {key} uses {{{name}}}; it may use {}", names.iter().map(|n| format!("{{{n}}}")).collect::<Vec<_>>().join(", "));
            }
        }
        Ok(p)
    }
}

fn placeholders(template: &str) -> Vec<String> {
    let mut out = Vec::new();
    let mut rest = template;
    while let Some(i) = rest.find('{') {
        rest = &rest[i + 1..];
        if let Some(j) = rest.find('}') {
            let name = &rest[..j];
            if !name.is_empty() && name.chars().all(|c| c.is_ascii_alphanumeric() || c == '_') {
                out.push(name.to_string());
            }
        }
    }
    out
}

fn fill(template: &str, vars: &[(&str, &str)]) -> String {
    vars.iter().fold(template.to_string(), |s, (k, v)| s.replace(&format!("{{{k}}}"), v))
}

/// The last 4 s of ego motion, one line a second.
fn history(frame: &E2eFrame) -> String {
    let p = &frame.past;
    let n = p.pos_x.len().min(p.pos_y.len());
    let mut lines = Vec::new();
    for i in (0..n).rev().step_by(4).collect::<Vec<_>>().into_iter().rev() {
        let t = (n - 1 - i) as f64 * 0.25;
        let v = match (p.vel_x.get(i), p.vel_y.get(i)) {
            (Some(&x), Some(&y)) => (x as f64).hypot(y as f64),
            _ => f64::NAN,
        };
        lines.push(format!("t=-{t:.1}s: x {:.1} m, y {:.1} m, speed {v:.1} m/s", p.pos_x[i], p.pos_y[i]));
    }
    lines.join("\n")
}

/// The cameras as labelled image parts, then `text`.
fn user_turn(frame: &E2eFrame, text: String) -> Message {
    let mut parts = Vec::with_capacity(2 * frame.images.len() + 1);
    for img in &frame.images {
        parts.push(Part::Text { text: format!("{}: ", img.name.name()) });
        parts.push(Part::jpeg(&img.image));
    }
    parts.push(Part::Text { text });
    Message { role: "user".into(), content: Content::Parts(parts) }
}

/// One frame to reflect on.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct FrameRef {
    frame: String,
    shard: String,
    offset: u64,
}

#[derive(Debug, Serialize)]
struct Failure<'a> {
    frame: &'a str,
    shard: &'a str,
    offset: u64,
    error: String,
}

#[derive(Default, Clone, Copy)]
struct Tokens {
    prompt: u64,
    completion: u64,
    requests: u64,
    retries: u64,
}

impl Tokens {
    fn add(&mut self, o: Tokens) {
        self.prompt += o.prompt;
        self.completion += o.completion;
        self.requests += o.requests;
        self.retries += o.retries;
    }
}

struct Teacher {
    client: Client,
    model: String,
    prompts: Prompts,
    rounds: u8,
    max_tokens: u32,
    temperature: f64,
}

impl Teacher {
    fn request(&self, messages: Vec<Message>) -> ChatRequest {
        ChatRequest { model: Some(self.model.clone()), messages, max_tokens: Some(self.max_tokens), temperature: Some(self.temperature), ..Default::default() }
    }

    async fn ask(&self, messages: Vec<Message>, tokens: &mut Tokens) -> anyhow::Result<String> {
        let a = self.client.chat(&self.request(messages)).await?;
        if let Some(u) = a.completion.usage {
            tokens.prompt += u.prompt_tokens;
            tokens.completion += u.completion_tokens;
        }
        tokens.requests += 1;
        tokens.retries += u64::from(a.attempts - 1);
        Ok(a.text.trim().to_string())
    }

    /// The record of one frame (None: three rounds and no expert trajectory to reflect on). One
    /// round needs no expert: a frame without a future (a test split) gets its reasoning and an
    /// empty `waypoints_text`.
    async fn reflect(&self, f: &FrameRef, frame: &E2eFrame, tokens: &mut Tokens) -> anyhow::Result<Option<ReasoningRecord>> {
        let expert = match expert_waypoints(frame) {
            Some(wp) => ogd_data::verbalize::verbalize(&wp, speed_of(frame)),
            None if self.rounds == 1 => String::new(),
            None => return Ok(None),
        };
        let speed = format!("{:.1}", speed_of(frame));
        let (intent, history) = (frame.intent().name().to_string(), history(frame));
        let vars = [("intent", intent.as_str()), ("speed", speed.as_str()), ("history", history.as_str()), ("expert", expert.as_str())];
        let system = Message::text("system", self.prompts.system.clone());
        let reasoning = if self.rounds == 1 {
            self.ask(vec![system, user_turn(frame, fill(&self.prompts.single, &vars))], tokens).await?
        } else {
            let (mut ta, mut tb) = (Tokens::default(), Tokens::default());
            let (a, b) = tokio::join!(
                self.ask(vec![system.clone(), user_turn(frame, fill(&self.prompts.bottom_up, &vars))], &mut ta),
                self.ask(vec![system.clone(), user_turn(frame, fill(&self.prompts.top_down, &vars))], &mut tb),
            );
            tokens.add(ta);
            tokens.add(tb);
            let (a, b) = (a.context("round (a), bottom-up")?, b.context("round (b), top-down")?);
            let summary = fill(&self.prompts.summary, &[vars[0], vars[1], vars[2], vars[3], ("bottom_up", a.as_str()), ("top_down", b.as_str())]);
            self.ask(vec![system, Message::text("user", summary)], tokens).await.context("round (c), reflective summary")?
        };
        ensure!(!reasoning.is_empty(), "the teacher's answer is empty");
        Ok(Some(ReasoningRecord {
            frame: f.frame.clone(),
            shard: f.shard.clone(),
            offset: f.offset,
            intent,
            waypoints_text: expert,
            reasoning,
            teacher: format!("openai:{}", self.model),
            prompt_version: format!("{}/rounds-{}", self.prompts.version, self.rounds),
        }))
    }
}

fn failed_path(out: &Path) -> PathBuf {
    let mut s = out.as_os_str().to_owned();
    s.push(".failed.jsonl");
    PathBuf::from(s)
}

/// The frames of `files` (name, shard, offset), without keeping their images.
fn index(files: &[PathBuf], skip_corrupt: bool) -> anyhow::Result<Vec<FrameRef>> {
    let mut v = Vec::new();
    for_each_record(files, skip_corrupt, |file, rec| {
        let frame = E2eFrame::decode(&rec.data).map_err(|source| ogd_data::DataError::Decode { file: file.to_path_buf(), offset: rec.offset, source })?;
        v.push(FrameRef { frame: frame.name, shard: file.display().to_string(), offset: rec.offset });
        Ok(())
    })?;
    Ok(v)
}

pub fn run(a: &ReflectArgs) -> anyhow::Result<()> {
    ensure!(a.rounds == 1 || a.rounds == 3, "--rounds {}: 3 (bottom-up, top-down, summary) or 1 (standard CoT)", a.rounds);
    ensure!(a.concurrency >= 1, "--concurrency must be at least 1");
    ensure!(a.timeout_s > 0.0, "--timeout-s must be positive");
    let prompts = Prompts::load(a.prompts.as_deref())?;
    let _span = tracing::info_span!("reflect", out = %a.out.display(), endpoint = %a.endpoint).entered();
    let files = expand_globs(&a.inputs)?;
    if let Some(dir) = a.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let mut set = SetWriter::open(&a.out)?;
    let failed_file = failed_path(&a.out);
    let all = index(&files, a.skip_corrupt)?;
    let mut todo: Vec<FrameRef> = if a.retry_failed {
        let text = std::fs::read_to_string(&failed_file).with_context(|| format!("--retry-failed: reading {}", failed_file.display()))?;
        let listed: HashSet<String> = text.lines().filter(|l| !l.trim().is_empty()).filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok()?.get("frame")?.as_str().map(String::from)).collect();
        all.into_iter().filter(|f| listed.contains(&f.frame)).collect()
    } else {
        all
    };
    let present = todo.iter().filter(|f| set.contains(&f.frame)).count();
    todo.retain(|f| !set.contains(&f.frame));
    if let Some(n) = a.limit {
        todo.truncate(n);
    }
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
    let client = Client::new(ClientOptions {
        base_url: a.endpoint.clone(),
        api_key: a.api_key.clone(),
        timeout: Duration::from_secs_f64(a.timeout_s),
        attempts: a.attempts.max(1),
        backoff: Duration::from_millis(a.backoff_ms),
        max_backoff: Duration::from_secs(30),
    })?;
    let model = match &a.model {
        Some(m) => m.clone(),
        None => rt
            .block_on(client.models())
            .with_context(|| format!("asking {} which model it serves (or pass --model)", a.endpoint))?
            .into_iter()
            .next()
            .with_context(|| format!("{} lists no model (pass --model)", a.endpoint))?,
    };
    let teacher = Arc::new(Teacher { client, model: model.clone(), prompts, rounds: a.rounds, max_tokens: a.max_tokens, temperature: a.temperature });
    tracing::info!(frames = todo.len(), already_present = present, model = %model, "reflecting with {} rounds against {}", a.rounds, teacher.client.url());
    // A fresh run starts a fresh failure list; --retry-failed writes what still fails beside it and
    // replaces the list at the end (until then the old list stays whole).
    let failures_path = if a.retry_failed { failed_path(&failed_file) } else { failed_file.clone() };
    let mut failures = std::fs::File::create(&failures_path).with_context(|| format!("creating {}", failures_path.display()))?;
    let bar = ProgressBar::new(todo.len() as u64);
    bar.set_style(ProgressStyle::with_template("reflect [{bar:30}] {pos}/{len} frames {per_sec} eta {eta} {msg}").expect("template").progress_chars("=> "));
    let (mut written, mut failed, mut no_future) = (0u64, 0u64, 0u64);
    let mut tokens = Tokens::default();
    let mut failed_names = Vec::new();
    rt.block_on(async {
        let mut tasks = tokio::task::JoinSet::new();
        let mut handle = |r: Result<(FrameRef, Tokens, anyhow::Result<Option<ReasoningRecord>>), tokio::task::JoinError>| -> anyhow::Result<()> {
            let (f, t, result) = r.context("a reflect task panicked")?;
            tokens.add(t);
            match result {
                Ok(Some(rec)) => {
                    set.append(&rec)?;
                    written += 1;
                }
                Ok(None) => no_future += 1,
                Err(e) => {
                    failed += 1;
                    tracing::warn!("frame {}: {e:#}", f.frame);
                    let line = serde_json::to_string(&Failure { frame: &f.frame, shard: &f.shard, offset: f.offset, error: format!("{e:#}") })?;
                    writeln!(failures, "{line}")?;
                    failures.flush()?;
                    failed_names.push(f.frame.clone());
                }
            }
            bar.inc(1);
            bar.set_message(format!("{failed} failed, {} + {} tokens", tokens.prompt, tokens.completion));
            Ok(())
        };
        // At most `concurrency` frames in flight; each result is written as soon as it is in.
        for f in todo {
            while tasks.len() >= a.concurrency {
                if let Some(r) = tasks.join_next().await {
                    handle(r)?;
                }
            }
            let teacher = teacher.clone();
            tasks.spawn(async move {
                let mut t = Tokens::default();
                let shard = PathBuf::from(&f.shard);
                let offset = f.offset;
                let frame = tokio::task::spawn_blocking(move || ogd_data::sample::read_frame_at(&shard, offset)).await;
                let result = match frame {
                    Ok(Ok(frame)) => teacher.reflect(&f, &frame, &mut t).await,
                    Ok(Err(e)) => Err(e.into()),
                    Err(e) => Err(anyhow::anyhow!("reading the frame: {e}")),
                };
                (f, t, result)
            });
        }
        while let Some(r) = tasks.join_next().await {
            handle(r)?;
        }
        anyhow::Ok(())
    })?;
    set.sync()?;
    drop(failures);
    if a.retry_failed {
        std::fs::rename(failed_path(&failed_file), &failed_file).with_context(|| format!("replacing {}", failed_file.display()))?;
    }
    bar.finish_and_clear();
    let summary = format!(
        "reflect: {written} frames written, {failed} failed, {no_future} without an expert trajectory, {present} already present; {} requests ({} retries), {} prompt + {} completion tokens; {} now has {} frames",
        tokens.requests,
        tokens.retries,
        tokens.prompt,
        tokens.completion,
        a.out.display(),
        set.len()
    );
    tracing::info!("{summary}");
    eprintln!("{summary}");
    if failed > 0 {
        let shown: Vec<&str> = failed_names.iter().take(10).map(String::as_str).collect();
        eprintln!("failed frames ({failed}, listed in {}): {}{}", failed_file.display(), shown.join(", "), if failed > 10 { ", ..." } else { "" });
        eprintln!("retry them alone: ogd reflect ... --retry-failed");
        bail!("{failed} frames failed");
    }
    Ok(())
}
