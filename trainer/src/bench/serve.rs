//! `ogd bench serve`: `ogd serve` under load (issue 38). The InternVL3-8B-shaped student (random
//! weights, as `ogd bench generate` builds it) behind the server in this process; first an idle
//! server (one client, a few requests), then `--clients` streaming clients at once, each sending
//! `--requests` prompts of mixed lengths one after another. Reported: time to the first token (p50,
//! p99) against the idle server's, the new tokens/s of the loaded server, for static or continuous
//! batching. Compare the throughput with `ogd bench generate` at the same batch on the same card.

use std::io::{BufRead, BufReader, Write as _};
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{ensure, Context};
use ogd_data::tokenizer::ChatTokenizer;
use ogd_models::decode::Decode;

use crate::serve_cmd::{Batching, Loaded, Running};

#[derive(clap::Args, Debug)]
pub struct ServeBenchArgs {
    #[command(flatten)]
    pub student: super::generate::StudentArgs,
    #[arg(long, default_value = "tests/fixtures/tokenizer/tokenizer.json")]
    pub tokenizer: PathBuf,
    /// Clients sending at once.
    #[arg(long, default_value_t = 32)]
    pub clients: usize,
    /// Requests each client sends, one after another.
    #[arg(long, default_value_t = 2)]
    pub requests: usize,
    /// Client c sends its first request c/clients of this many seconds after the first client: arrivals
    /// spread over about one request's time, the steady state of a server whose clients came at
    /// different times, instead of one burst (0). Each newcomer then joins a running batch.
    #[arg(long, default_value_t = 0.0)]
    pub stagger_s: f64,
    /// New tokens a request asks for (the random model runs to them).
    #[arg(long, default_value_t = 300)]
    pub max_tokens: u32,
    /// Words of a request's text, each request drawing its count evenly in [min, max].
    #[arg(long, default_value_t = 20)]
    pub min_words: usize,
    #[arg(long, default_value_t = 400)]
    pub max_words: usize,
    #[arg(long, value_enum, default_value = "continuous")]
    pub batching: Batching,
    /// Rows of the running batch (continuous) or requests per batch (static).
    #[arg(long, default_value_t = 32)]
    pub max_batch: usize,
    /// Continuous batching: tokens a row holds.
    #[arg(long, default_value_t = 2048)]
    pub max_context: i64,
    #[command(flatten)]
    pub batch: crate::serve_cmd::BatchOptions,
    /// The decode path: static batching's, and with `graph` continuous batching's step replayed as
    /// a CUDA graph (on CUDA; fused, the default: the same with the fused step; plain and static step
    /// it eagerly).
    #[arg(long, default_value = "fused")]
    pub decode: Decode,
    /// Where the newcomers' prefill goes: its phases (attention, MLP, norms, each edge synchronised)
    /// over the loaded run, rated against the card's peak; slows the prefill down.
    #[arg(long)]
    pub phases: bool,
    /// Profile one running step of the loaded run (after this many; 0: none) inside the CUDA
    /// profiler's range, alone (`ncu --profile-from-start off --graph-profiling node`).
    #[arg(long, default_value_t = 0)]
    pub profile_step: u64,
    /// Profile the prefill of this join group of the loaded run (1: the first; 0: none), alone
    /// inside the CUDA profiler's range.
    #[arg(long, default_value_t = 0)]
    pub profile_join: u64,
    #[arg(long)]
    pub json: Option<PathBuf>,
}

/// One streamed request's times and tokens.
struct Streamed {
    first_token_s: f64,
    total_s: f64,
    tokens: u64,
    /// When the request was written (the burst's spread as the clients made it).
    sent: Instant,
}

const WORDS: [&str; 16] = ["the", "road", "ahead", "bends", "left", "past", "a", "parked", "truck", "and", "the", "light", "turns", "green", "slowly", "now"];

/// Request `i`'s body: a text of a length drawn from `i` in [min, max] words, greedy.
fn body((min, max): (usize, usize), max_tokens: u32, i: u64) -> String {
    let span = (max.max(min) - min + 1) as u64;
    let mut z = i.wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ 0x5851_f42d_4c95_7f2d;
    z = (z ^ (z >> 29)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    let n = min + (z % span) as usize;
    let text: Vec<&str> = (0..n).map(|k| WORDS[(k + i as usize) % WORDS.len()]).collect();
    serde_json::json!({"messages": [{"role": "user", "content": text.join(" ")}], "max_tokens": max_tokens, "temperature": 0, "stream": true}).to_string()
}

/// POST `body` to the server at `addr` and read its event stream: when the first piece of text came
/// and the usage of the last chunk.
fn stream(addr: &str, body: &str) -> anyhow::Result<Streamed> {
    let t = Instant::now();
    let mut s = std::net::TcpStream::connect(addr).with_context(|| format!("connecting to {addr}"))?;
    s.set_read_timeout(Some(Duration::from_secs(600)))?;
    write!(s, "POST /v1/chat/completions HTTP/1.0\r\nContent-Type: application/json\r\nContent-Length: {}\r\n\r\n{body}", body.len())?;
    let sent = Instant::now();
    let (mut first, mut tokens, mut status) = (None, None, None);
    for line in BufReader::new(s).lines() {
        let line = line?;
        if status.is_none() {
            status = line.split(' ').nth(1).map(str::to_string);
            ensure!(status.as_deref() == Some("200"), "the server answered {line:?}");
            continue;
        }
        let Some(data) = line.strip_prefix("data: ") else { continue };
        if data == "[DONE]" {
            break;
        }
        let v: serde_json::Value = serde_json::from_str(data).with_context(|| format!("an event that is not JSON: {data:?}"))?;
        if first.is_none() && v["choices"][0]["delta"]["content"].as_str().is_some_and(|c| !c.is_empty()) {
            first = Some(t.elapsed().as_secs_f64());
        }
        if let Some(n) = v["usage"]["completion_tokens"].as_u64() {
            tokens = Some(n);
        }
    }
    let total_s = t.elapsed().as_secs_f64();
    Ok(Streamed { first_token_s: first.unwrap_or(total_s), total_s, tokens: tokens.context("the stream ended without usage")?, sent })
}

/// The `q` quantile of `v` (sorted in place), nearest rank.
fn quantile(v: &mut [f64], q: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    v[((q * v.len() as f64).ceil() as usize).clamp(1, v.len()) - 1]
}

pub fn run(a: &ServeBenchArgs) -> anyhow::Result<()> {
    ensure!(a.clients > 0 && a.requests > 0 && a.max_tokens > 0 && a.min_words > 0, "--clients, --requests, --max-tokens and --min-words must be at least 1");
    ensure!(a.stagger_s.is_finite() && a.stagger_s >= 0.0, "--stagger-s {}: expected seconds, 0 or more", a.stagger_s);
    let t0 = Instant::now();
    let (dev, kind, mut model, cfg) = a.student.build(0)?;
    model.language_model.decode = a.decode;
    let tok = ChatTokenizer::from_file(&a.tokenizer).with_context(|| format!("loading the tokenizer {}", a.tokenizer.display()))?.with_tokens_per_tile(cfg.image_tokens_per_tile() as usize);
    // The random student writes only ids that the tokenizer turns into text, so a stream's first text
    // is its first token (what the first-token latency is meant to time); the head's cost is unchanged.
    let writes_text = (0..tok.vocab_size() as u32).map(|id| tok.decode(&[id], true).map(|t| !t.is_empty() && !t.contains('\u{FFFD}'))).collect::<Result<Vec<bool>, _>>()?;
    let bias: Vec<f32> = (0..cfg.llm.vocab_size as usize).map(|id| if writes_text.get(id).copied().unwrap_or(false) { 0.0 } else { f32::NEG_INFINITY }).collect();
    let text_ids = bias.iter().filter(|b| **b == 0.0).count();
    ensure!(text_ids > 0, "the tokenizer {} writes no id of the model's vocabulary as text", a.tokenizer.display());
    model.language_model.logit_bias = Some(tch::Tensor::f_from_slice(&bias)?.f_to_kind(kind)?.f_to_device(dev)?);
    ensure!(a.profile_join == 0 || (dev.is_cuda() && a.batching == Batching::Continuous && a.batch.prefill_chunk == 0), "--profile-join profiles a group's prefill: it needs --device cuda and continuous batching without --prefill-chunk");
    ensure!(a.profile_step == 0 || (dev.is_cuda() && a.batching == Batching::Continuous && a.batch.overlapped()), "--profile-step profiles an overlapped running step: it needs --device cuda and continuous batching without --prefill-chunk or --serial-steps");
    let running = match a.batching {
        Batching::Continuous => {
            let mut r = Running::new(&model, a.max_batch.max(1), a.max_context, &a.batch)?;
            r.profile_at = (a.profile_step > 0).then_some(a.profile_step);
            r.profile_join = (a.profile_join > 0).then_some(a.profile_join);
            Some(r)
        }
        Batching::Static => None,
    };
    eprintln!("built the student ({} LLM layers) in {:.1} s", cfg.llm.num_hidden_layers, t0.elapsed().as_secs_f64());
    let time = std::sync::Arc::new(crate::serve_cmd::WorkerTime::default());
    let loaded = Loaded { model, tok: std::sync::Arc::new(tok), kind, device: dev, max_tiles: 1, name: "bench".into(), running, time: time.clone() };
    let opts = ogd_serve::server::Options { addr: "127.0.0.1:0".into(), max_queue: a.clients * a.requests + 8, max_batch: a.max_batch.max(1), max_tokens: a.max_tokens, default_max_tokens: a.max_tokens, gather: Duration::from_millis(a.batch.gather_ms), gather_quiet: Duration::from_millis(a.batch.gather_quiet_ms), ..Default::default() };
    let (tx, rx) = std::sync::mpsc::channel();
    // The server runs until the process ends (the report is the last thing this command does).
    std::thread::spawn(move || {
        if let Err(e) = ogd_serve::server::serve(loaded, opts, move |addr| {
            let _ = tx.send(addr);
        }) {
            eprintln!("ogd bench serve: the server stopped: {e}");
        }
    });
    let addr = rx.recv_timeout(Duration::from_secs(600)).context("the server did not start")?.to_string();

    // Idle: one client, three requests of the middle length.
    let mid = (a.min_words + a.max_words.max(a.min_words)) / 2;
    let idle: Vec<Streamed> = (0..3).map(|i| stream(&addr, &body((mid, mid), a.max_tokens, 1_000_000 + i))).collect::<anyhow::Result<_>>()?;
    let mut idle_ttft: Vec<f64> = idle.iter().map(|s| s.first_token_s).collect();
    let idle_ttft = quantile(&mut idle_ttft, 0.5);
    let idle_tps = idle.iter().map(|s| s.tokens as f64 / s.total_s).sum::<f64>() / idle.len() as f64;

    // Loaded: every client at once; the worker's time counted from here.
    time.reset();
    if a.phases {
        ogd_ops::phases::enable(match dev {
            tch::Device::Cuda(d) => Some(d),
            _ => None,
        });
    }
    let started = Instant::now();
    let results: Vec<anyhow::Result<Vec<Streamed>>> = std::thread::scope(|scope| {
        let handles: Vec<_> = (0..a.clients)
            .map(|c| {
                let addr = &addr;
                let start = started + Duration::from_secs_f64(a.stagger_s.max(0.0) * c as f64 / a.clients as f64);
                scope.spawn(move || {
                    std::thread::sleep(start.saturating_duration_since(Instant::now()));
                    (0..a.requests).map(|r| stream(addr, &body((a.min_words, a.max_words), a.max_tokens, (c * a.requests + r) as u64))).collect::<anyhow::Result<Vec<_>>>()
                })
            })
            .collect();
        handles.into_iter().map(|h| h.join().unwrap_or_else(|_| Err(anyhow::anyhow!("a client thread panicked")))).collect()
    });
    let wall = started.elapsed().as_secs_f64();
    let phase_rows = if a.phases { Some(ogd_ops::phases::take()) } else { None };
    let per_client: Vec<Vec<Streamed>> = results.into_iter().collect::<anyhow::Result<Vec<_>>>()?;
    // When each client's first request was written, from the loaded run's start: how spread the
    // burst the server saw was as the clients made it (the server gathers arrivals close together).
    let firsts: Vec<f64> = per_client.iter().filter_map(|c| c.first()).map(|s| s.sent.duration_since(started).as_secs_f64()).collect();
    let first_sent = [firsts.iter().copied().fold(f64::INFINITY, f64::min), firsts.iter().copied().fold(0.0, f64::max)];
    let all: Vec<Streamed> = per_client.into_iter().flatten().collect();
    let tokens: u64 = all.iter().map(|s| s.tokens).sum();
    let mut ttft: Vec<f64> = all.iter().map(|s| s.first_token_s).collect();
    let (p50, p99) = (quantile(&mut ttft, 0.5), quantile(&mut ttft, 0.99));
    let card = super::card_name(dev)?;
    // The prefill's model FLOPs: the layers' matmuls per prompt token and causal attention over each
    // prompt (PhaseFlops' count: tokens x seq = the sum of squared lengths).
    let w = time.report();
    let (prompt_tokens, square) = (w["prefill_tokens"].as_f64().unwrap_or(0.0), w["prefill_square"].as_f64().unwrap_or(0.0));
    let flops = super::PhaseFlops::qwen2(&cfg.llm, prompt_tokens, if prompt_tokens > 0.0 { square / prompt_tokens } else { 0.0 }, 0.0);
    let join_s = w["join_s"].as_f64().unwrap_or(0.0);
    let prefill_tflops = (join_s > 0.0).then(|| (flops.attention + flops.mlp) / join_s / 1e12);
    let phases = match &phase_rows {
        Some(rows) => {
            let prefill_s = rows.iter().find(|(p, _, _)| p == "prefill").map_or(0.0, |r| r.1);
            Some(crate::breakdown::breakdown_table(&card, 1, prefill_s, rows, flops)?)
        }
        None => None,
    };
    let result = serde_json::json!({
        "impl": "ogd serve", "card": card, "text_ids": text_ids, "fused_norm": ogd_models::nn::fused_rms_norm_on(dev), "decode_kernels": ogd_models::decode::decode_kernels().to_json(), "batching": format!("{:?}", a.batching).to_lowercase(), "decode": a.decode.name(),
        "layers": cfg.llm.num_hidden_layers, "clients": a.clients, "requests": all.len(), "max_tokens": a.max_tokens,
        "words": [a.min_words, a.max_words], "max_batch": a.max_batch, "max_context": a.max_context, "prefill_chunk": a.batch.prefill_chunk, "packed_prefill": !a.batch.padded_prefill, "mixed_prefill": a.batch.mixed_prefill, "live_span": !a.batch.full_span, "overlapped_steps": a.batch.overlapped(), "graphs_at_start": !a.batch.lazy_graphs, "chained_steps": a.batch.chained(), "grouped_install": !a.batch.install_each, "shared_prefix": !a.batch.no_shared_prefix && !a.batch.padded_prefill, "reclaim": !a.batch.no_reclaim, "packed_attention": if a.batch.packed_attention_each { "each" } else { "varlen" }, "gather_ms": a.batch.gather_ms, "gather_quiet_ms": a.batch.gather_quiet_ms, "stagger_s": a.stagger_s, "first_requests_sent_s": first_sent,
        "wall_s": wall, "completion_tokens": tokens, "tokens_per_s": tokens as f64 / wall,
        "ttft_p50_s": p50, "ttft_p99_s": p99, "idle_ttft_s": idle_ttft, "p99_over_idle": p99 / idle_ttft, "idle_tokens_per_s": idle_tps,
        "worker": w, "prefill_tflops": prefill_tflops, "prefill_phases": phases,
    });
    eprintln!(
        "{} batching, {} clients x {} requests: {:.0} new tokens/s; first token p50 {:.3} s, p99 {:.3} s (idle {:.3} s: {:.2}x)",
        result["batching"].as_str().unwrap_or_default(),
        a.clients,
        a.requests,
        tokens as f64 / wall,
        p50,
        p99,
        idle_ttft,
        p99 / idle_ttft
    );
    let w = &result["worker"];
    let f = |k: &str| w[k].as_f64().unwrap_or(0.0);
    eprintln!(
        "  the worker's {wall:.2} s: joining {:.2} s ({} requests in {} groups, {:.0} prompt tokens at {}), stepping {:.2} s ({} steps of {:.1} rows, {:.2} ms each), static batches {:.2} s, the rest {:.2} s",
        f("join_s"),
        f("joined"),
        f("join_groups"),
        f("prefill_tokens"),
        prefill_tflops.map(|t| format!("{t:.0} TFLOP/s")).unwrap_or_else(|| "-".into()),
        f("step_s"),
        f("steps"),
        f("mean_rows_per_step"),
        1e3 * f("step_s") / f("steps").max(1.0),
        f("generate_s"),
        wall - f("join_s") - f("step_s") - f("generate_s")
    );
    super::emit(&result, a.json.as_deref())
}
