//! The HTTP side of `ogd serve`: axum routes in front of a queue, and one worker thread that takes the
//! queued requests in batches to a [`Generator`] (a model lives on one thread: tch tensors are not
//! shared). A full queue is a 503, an oversized body a 413, a bad request a 400, a wrong key a 401,
//! each as OpenAI's `{"error": {...}}`; the server keeps serving after each.

use std::collections::BTreeMap;
use std::convert::Infallible;
use std::io::Write as _;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use axum::body::Body;
use axum::extract::State;
use axum::http::{header, HeaderMap, StatusCode};
use axum::response::sse::{Event as SseEvent, Sse};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use tokio::sync::mpsc;

use crate::faults::{Fault, Faults};
use crate::wire::*;
use crate::{Result, ServeError};

/// How a request's next tokens are chosen: greedy at temperature 0.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SamplingParams {
    pub temperature: f64,
    pub top_p: f64,
    pub seed: u64,
}

impl SamplingParams {
    pub fn greedy(&self) -> bool {
        self.temperature == 0.0
    }
}

/// One admitted request, as the generator gets it.
#[derive(Debug, Clone)]
pub struct Job {
    pub messages: Vec<Message>,
    pub max_tokens: u32,
    pub stop: Vec<String>,
    pub sampling: SamplingParams,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Finish {
    /// The model's end token or a stop string.
    Stop,
    /// `max_tokens` reached.
    Length,
}

impl Finish {
    fn as_str(self) -> &'static str {
        match self {
            Finish::Stop => "stop",
            Finish::Length => "length",
        }
    }
}

/// Where a generator reports on each job of its batch (by index): accepted (its prompt's token count)
/// or rejected (a 400, e.g. an image that does not decode), then text as it is generated, then done.
pub trait Sink {
    fn reject(&mut self, job: usize, message: String);
    fn accept(&mut self, job: usize, prompt_tokens: u64);
    /// False when nobody waits for this job's text any more (the client went away).
    fn text(&mut self, job: usize, text: &str) -> bool;
    fn done(&mut self, job: usize, finish: Finish, completion_tokens: u64);
}

/// What a job becomes before the worker sees it ([`Generator::preparer`]).
pub type Preparer<P> = Arc<dyn Fn(&Job) -> std::result::Result<P, String> + Send + Sync>;

/// A model behind the server. Jobs of one batch share their sampling parameters.
pub trait Generator: Send + 'static {
    /// A job made ready for the model (its prompt tokenized, its images decoded and tiled).
    type Prepared: Send + 'static;
    fn model_id(&self) -> String;
    /// Makes a job ready for the model, on the HTTP side (a blocking thread per request), never on the
    /// worker: a slow request (a long text, large images) holds up no other. An `Err` is a 400 for that
    /// request alone.
    fn preparer(&self) -> Preparer<Self::Prepared>;
    /// Run `jobs` together; every job gets `reject`, or `accept` and later `done`. An `Err` fails every
    /// job not yet done (a 500).
    fn generate(&mut self, jobs: &[(Job, Self::Prepared)], sink: &mut dyn Sink) -> std::result::Result<(), String>;
    /// The model's context in tokens and the most UTF-8 bytes one token of its vocabulary spells: a
    /// request whose text alone must be more tokens than the context is refused (400) before it
    /// reaches the worker, so one huge request never holds up the others. None: no such check.
    fn prompt_bound(&self) -> Option<(usize, usize)> {
        None
    }
    /// Continuous batching: the worker keeps one running batch, lets each newcomer `join` it at a
    /// token boundary and calls `step` between, instead of `generate` per batch. Jobs are then
    /// keyed on the sink by a number the worker gives them (stable while they run), not by batch index.
    fn continuous(&self) -> bool {
        false
    }
    /// Whether a newcomer can join the running batch now.
    fn has_room(&self) -> bool {
        false
    }
    /// Take `job` (reported as `key`) into the running batch: `accept` or `reject` it, prefill it, hand
    /// out its first text (it may end there). An `Err` fails this job alone.
    fn join(&mut self, _key: usize, _job: Job, _prepared: Self::Prepared, _sink: &mut dyn Sink) -> std::result::Result<(), String> {
        Err("this generator runs static batches only".into())
    }
    /// How many newcomers can join now (the worker hands [`Generator::join_all`] at most this many).
    fn room(&self) -> usize {
        usize::from(self.has_room())
    }
    /// [`Generator::join`] for the newcomers waiting at one token boundary (a generator may prefill
    /// them together); one result per job, in order. By default, one `join` each.
    fn join_all(&mut self, group: Vec<(usize, Job, Self::Prepared)>, sink: &mut dyn Sink) -> Vec<std::result::Result<(), String>> {
        group.into_iter().map(|(key, job, prepared)| self.join(key, job, prepared, sink)).collect()
    }
    /// One token for every running job; a finished job gets `done` and leaves. An `Err` fails every
    /// running job (the worker then calls `clear`).
    fn step(&mut self, _sink: &mut dyn Sink) -> std::result::Result<(), String> {
        Ok(())
    }
    /// Jobs in the running batch (with what it still has to stream: the worker keeps stepping while
    /// this is above 0).
    fn running(&self) -> usize {
        0
    }
    /// Of [`Generator::running`], the requests still generating (not a last step in flight or text
    /// still to stream): none, and newcomers are gathered as at an idle batch.
    fn live(&self) -> usize {
        self.running()
    }
    /// Drop every running job (after a failed step).
    fn clear(&mut self) {}
}

/// The server's settings (`ogd serve`'s flags).
#[derive(Debug, Clone)]
pub struct Options {
    /// host:port; port 0 picks a free one (the bound address goes to `on_ready`).
    pub addr: String,
    pub api_key: Option<String>,
    pub max_body_bytes: usize,
    /// Requests waiting beyond the running batch; one more is a 503.
    pub max_queue: usize,
    pub max_batch: usize,
    /// The largest `max_tokens` a request may ask for, and what it gets when it asks for none.
    pub max_tokens: u32,
    pub default_max_tokens: u32,
    pub faults: Option<Faults>,
    /// Append each chat request (image data replaced by its size) as a JSON line here.
    pub request_log: Option<PathBuf>,
    /// Continuous batching: when a request reaches an idle batch, the newcomers arriving with it
    /// (those the server is still reading or preparing, and each within `gather_quiet` of the last;
    /// for at most this long) join as one group, prefilled together, rather than the first alone and
    /// the rest after a step. Zero: the first at once.
    pub gather: std::time::Duration,
    /// How long gathering waits for a burst's next arrival (2 ms).
    pub gather_quiet: std::time::Duration,
}

impl Default for Options {
    fn default() -> Options {
        Options {
            addr: "127.0.0.1:8000".into(),
            api_key: None,
            max_body_bytes: 32 << 20,
            max_queue: 64,
            max_batch: 8,
            max_tokens: 4096,
            default_max_tokens: 512,
            faults: None,
            request_log: None,
            gather: std::time::Duration::from_millis(10),
            gather_quiet: std::time::Duration::from_millis(2),
        }
    }
}

/// What the worker tells a waiting handler.
enum Ev {
    Rejected(String),
    Accepted(u64),
    Text(String),
    Done(Finish, u64),
    Failed(String),
}

struct Queued<P> {
    job: Job,
    prepared: P,
    tx: mpsc::UnboundedSender<Ev>,
}

struct App<P> {
    model: String,
    opts: Options,
    queue: mpsc::Sender<Queued<P>>,
    prepare: Preparer<P>,
    arrivals: AtomicU64,
    log: Option<Mutex<std::fs::File>>,
    /// The generator's (context tokens, bytes per token at most).
    bound: Option<(usize, usize)>,
    /// Requests read but not yet queued (their prompts being prepared): what a gathering worker
    /// waits for.
    preparing: Arc<AtomicUsize>,
}

/// One request counted in [`App::preparing`] until it is queued or answered.
struct Preparing(Arc<AtomicUsize>);

impl Preparing {
    fn new(count: &Arc<AtomicUsize>) -> Preparing {
        count.fetch_add(1, Ordering::SeqCst);
        Preparing(count.clone())
    }
}

impl Drop for Preparing {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::SeqCst);
    }
}

fn now() -> u64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| d.as_secs())
}

fn error(status: StatusCode, kind: &str, message: impl Into<String>, code: Option<&str>) -> Response {
    let body = ErrorBody { error: ErrorDetail { message: message.into(), kind: kind.into(), param: None, code: code.map(Into::into) } };
    (status, Json(body)).into_response()
}

fn bad_request(message: impl Into<String>) -> Response {
    error(StatusCode::BAD_REQUEST, "invalid_request_error", message, None)
}

/// Serve until SIGINT or SIGTERM. Blocks; `on_ready` gets the bound address once it accepts.
pub fn serve<G: Generator>(generator: G, opts: Options, on_ready: impl FnOnce(SocketAddr)) -> Result<()> {
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().map_err(ServeError::Server)?;
    let (tx, rx) = mpsc::channel::<Queued<G::Prepared>>(opts.max_queue.max(1));
    let log = match &opts.request_log {
        Some(p) => Some(Mutex::new(
            std::fs::OpenOptions::new().create(true).append(true).open(p).map_err(|e| ServeError::Config(format!("opening the request log {}: {e}", p.display())))?,
        )),
        None => None,
    };
    let preparing = Arc::new(AtomicUsize::new(0));
    let app = Arc::new(App { model: generator.model_id(), opts: opts.clone(), queue: tx, prepare: generator.preparer(), arrivals: AtomicU64::new(0), log, bound: generator.prompt_bound(), preparing: preparing.clone() });
    let (max_batch, gather) = (opts.max_batch.max(1), Gather { limit: opts.gather, quiet: opts.gather_quiet, preparing });
    let worker = std::thread::Builder::new()
        .name("ogd-serve-worker".into())
        .spawn(move || if generator.continuous() { work_continuous(generator, rx, gather) } else { work(generator, rx, max_batch) })
        .map_err(ServeError::Server)?;
    let router = Router::new()
        .route("/health", get(|| async { Json(serde_json::json!({"status": "ok"})) }))
        .route("/v1/models", get(models::<G::Prepared>))
        .route("/v1/chat/completions", post(chat::<G::Prepared>))
        .fallback(|| async { error(StatusCode::NOT_FOUND, "invalid_request_error", "no such route (POST /v1/chat/completions, GET /v1/models, GET /health)", Some("not_found")) })
        .with_state(app);
    rt.block_on(async move {
        let listener = tokio::net::TcpListener::bind(&opts.addr).await.map_err(|source| ServeError::Bind { addr: opts.addr.clone(), source })?;
        on_ready(listener.local_addr().map_err(ServeError::Server)?);
        axum::serve(listener, router).with_graceful_shutdown(shutdown()).await.map_err(ServeError::Server)
    })?;
    // The router (and with it the queue's sender) is gone: the worker ends after its batch.
    drop(rt);
    let _ = worker.join();
    Ok(())
}

async fn shutdown() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        if let Ok(mut s) = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            s.recv().await;
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! { _ = ctrl_c => {}, _ = term => {} }
    tracing::info!("ogd serve: shutting down");
}

/// The worker: wait for one request, take what else is queued (up to a batch), run each group of
/// equal sampling parameters as one batch.
fn work<G: Generator>(mut generator: G, mut rx: mpsc::Receiver<Queued<G::Prepared>>, max_batch: usize) {
    while let Some(first) = rx.blocking_recv() {
        let mut pending = vec![first];
        while pending.len() < max_batch {
            match rx.try_recv() {
                Ok(q) => pending.push(q),
                Err(_) => break,
            }
        }
        let mut groups: BTreeMap<String, Vec<Queued<G::Prepared>>> = BTreeMap::new();
        for q in pending {
            let s = q.job.sampling;
            let key = if s.greedy() { "greedy".into() } else { format!("{}/{}/{}", s.temperature, s.top_p, s.seed) };
            groups.entry(key).or_default().push(q);
        }
        for (_, group) in groups {
            let mut sink = ChannelSink { txs: group.iter().map(|q| q.tx.clone()).collect(), open: vec![true; group.len()] };
            let jobs: Vec<(Job, G::Prepared)> = group.into_iter().map(|q| (q.job, q.prepared)).collect();
            let _span = tracing::info_span!("batch", size = jobs.len()).entered();
            // A panic in the model must not end the worker (every later request would get a 503).
            let result = caught(std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| generator.generate(&jobs, &mut sink))), "generation");
            if let Err(e) = result {
                tracing::error!("generation failed: {e}");
                for (i, tx) in sink.txs.iter().enumerate() {
                    if sink.open[i] {
                        let _ = tx.send(Ev::Failed(e.clone()));
                    }
                }
            }
        }
    }
}

/// A panic's message, or the `Err` of what ran.
fn caught(r: std::thread::Result<std::result::Result<(), String>>, what: &str) -> std::result::Result<(), String> {
    r.unwrap_or_else(|p| Err(format!("{what} panicked: {}", p.downcast_ref::<String>().map(String::as_str).or_else(|| p.downcast_ref::<&str>().copied()).unwrap_or("(no message)"))))
}

/// Every request already queued into `waiting`, without blocking.
fn drain<P>(rx: &mut mpsc::Receiver<Queued<P>>, waiting: &mut std::collections::VecDeque<Queued<P>>, closed: &mut bool) {
    while !*closed {
        match rx.try_recv() {
            Ok(q) => waiting.push_back(q),
            Err(mpsc::error::TryRecvError::Empty) => break,
            Err(mpsc::error::TryRecvError::Disconnected) => *closed = true,
        }
    }
}

/// How a continuous worker gathers a burst reaching an idle batch ([`Options::gather`]).
struct Gather {
    limit: std::time::Duration,
    quiet: std::time::Duration,
    preparing: Arc<AtomicUsize>,
}

/// The worker under continuous batching: newcomers join the running batch at every token boundary
/// while it has room (the rest wait, in arrival order); one step of every running job between.
fn work_continuous<G: Generator>(mut generator: G, mut rx: mpsc::Receiver<Queued<G::Prepared>>, gather: Gather) {
    let mut sink = ChannelSink { txs: Vec::new(), open: Vec::new() };
    let mut waiting = std::collections::VecDeque::new();
    let mut closed = false;
    loop {
        if generator.running() == 0 && waiting.is_empty() {
            match rx.blocking_recv() {
                Some(q) => waiting.push_back(q),
                None => return,
            }
        }
        drain(&mut rx, &mut waiting, &mut closed);
        // Newcomers reaching a batch with no live request (idle, or only finishing a last step, as
        // when a burst's requests end together and their clients' next ones come): the rest of their
        // burst joins with them: those the server is still preparing, and any arriving within `quiet`
        // of the last.
        if !waiting.is_empty() && generator.live() == 0 {
            let (start, mut last) = (std::time::Instant::now(), std::time::Instant::now());
            let more = |last: std::time::Instant| gather.preparing.load(Ordering::SeqCst) > 0 || last.elapsed() < gather.quiet;
            while !closed && waiting.len() < generator.room() && start.elapsed() < gather.limit && more(last) {
                match rx.try_recv() {
                    Ok(q) => {
                        waiting.push_back(q);
                        last = std::time::Instant::now();
                    }
                    Err(mpsc::error::TryRecvError::Empty) => std::thread::sleep(std::time::Duration::from_micros(200)),
                    Err(mpsc::error::TryRecvError::Disconnected) => closed = true,
                }
            }
            // What was queued just before the count fell to 0 (the loop checks before it looks).
            drain(&mut rx, &mut waiting, &mut closed);
        }
        // Every newcomer that fits joins now, as one group (prefilled together where the generator can).
        loop {
            let n = generator.room().min(waiting.len());
            if n == 0 {
                break;
            }
            let group: Vec<(usize, Job, G::Prepared)> = waiting.drain(..n).map(|q| (sink.insert(q.tx), q.job, q.prepared)).collect();
            let keys: Vec<usize> = group.iter().map(|(k, _, _)| *k).collect();
            let _span = tracing::info_span!("join", newcomers = n, running = generator.running()).entered();
            match std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| generator.join_all(group, &mut sink))) {
                Ok(results) => {
                    let mut results = results.into_iter();
                    for key in keys {
                        if let Err(e) = results.next().unwrap_or_else(|| Err("the generator gave no answer for this request".into())) {
                            tracing::error!("a request could not join the batch: {e}");
                            sink.fail(key, &e);
                        }
                    }
                }
                Err(p) => {
                    let e = caught(Err(p), "joining the batch").err().unwrap_or_default();
                    tracing::error!("newcomers could not join the batch: {e}");
                    for key in keys {
                        sink.fail(key, &e);
                    }
                }
            }
        }
        if generator.running() > 0 {
            if let Err(e) = caught(std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| generator.step(&mut sink))), "generation") {
                tracing::error!("generation failed: {e}");
                generator.clear();
                for key in 0..sink.txs.len() {
                    sink.fail(key, &e);
                }
            }
        } else if closed && waiting.is_empty() {
            return;
        }
    }
}

struct ChannelSink {
    txs: Vec<mpsc::UnboundedSender<Ev>>,
    /// Not yet rejected or done.
    open: Vec<bool>,
}

impl ChannelSink {
    /// A key for a new job: a finished job's, or a new one.
    fn insert(&mut self, tx: mpsc::UnboundedSender<Ev>) -> usize {
        match self.open.iter().position(|&o| !o) {
            Some(k) => {
                (self.txs[k], self.open[k]) = (tx, true);
                k
            }
            None => {
                self.txs.push(tx);
                self.open.push(true);
                self.txs.len() - 1
            }
        }
    }

    /// Fail job `key` with a 500 naming `e`, if it is still open.
    fn fail(&mut self, key: usize, e: &str) {
        if self.open[key] {
            self.open[key] = false;
            let _ = self.txs[key].send(Ev::Failed(e.to_string()));
        }
    }
}

impl Sink for ChannelSink {
    fn reject(&mut self, job: usize, message: String) {
        self.open[job] = false;
        let _ = self.txs[job].send(Ev::Rejected(message));
    }
    fn accept(&mut self, job: usize, prompt_tokens: u64) {
        let _ = self.txs[job].send(Ev::Accepted(prompt_tokens));
    }
    fn text(&mut self, job: usize, text: &str) -> bool {
        self.txs[job].send(Ev::Text(text.to_string())).is_ok()
    }
    fn done(&mut self, job: usize, finish: Finish, completion_tokens: u64) {
        self.open[job] = false;
        let _ = self.txs[job].send(Ev::Done(finish, completion_tokens));
    }
}

async fn models<P>(State(app): State<Arc<App<P>>>, headers: HeaderMap) -> Response {
    if let Some(r) = unauthorized(&app, &headers) {
        return r;
    }
    Json(ModelList { object: "list".into(), data: vec![ModelCard { id: app.model.clone(), object: "model".into(), created: now(), owned_by: "ogd".into() }] }).into_response()
}

fn unauthorized<P>(app: &App<P>, headers: &HeaderMap) -> Option<Response> {
    let want = app.opts.api_key.as_ref()?;
    let got = headers.get(header::AUTHORIZATION).and_then(|v| v.to_str().ok()).and_then(|v| v.strip_prefix("Bearer "));
    (got != Some(want.as_str())).then(|| error(StatusCode::UNAUTHORIZED, "invalid_request_error", "missing or wrong API key (Authorization: Bearer ...)", Some("invalid_api_key")))
}

/// Check a request and turn it into a job, or say (as a 400) what is wrong with it.
fn admit<P>(app: &App<P>, req: &ChatRequest, arrival: u64) -> std::result::Result<Job, Response> {
    if req.messages.is_empty() {
        return Err(bad_request("messages is empty"));
    }
    if let Some(m) = req.messages.iter().find(|m| !matches!(m.role.as_str(), "system" | "developer" | "user" | "assistant")) {
        return Err(bad_request(format!("message role {:?} is not one of system, developer, user, assistant", m.role)));
    }
    if req.n.unwrap_or(1) != 1 {
        return Err(bad_request("n must be 1 (one choice per request)"));
    }
    if let Some(m) = &req.model {
        if !m.is_empty() && *m != app.model {
            return Err(error(StatusCode::NOT_FOUND, "invalid_request_error", format!("model {m:?} is not served here (GET /v1/models: {:?})", app.model), Some("model_not_found")));
        }
    }
    let max_tokens = req.max_new_tokens().unwrap_or(app.opts.default_max_tokens.min(app.opts.max_tokens));
    if max_tokens == 0 || max_tokens > app.opts.max_tokens {
        return Err(bad_request(format!("max_tokens {max_tokens} is outside 1..={} (ogd serve --max-tokens)", app.opts.max_tokens)));
    }
    let temperature = req.temperature.unwrap_or(1.0);
    if !(0.0..=2.0).contains(&temperature) {
        return Err(bad_request(format!("temperature {temperature} is outside [0, 2]")));
    }
    let top_p = req.top_p.unwrap_or(1.0);
    if !(top_p > 0.0 && top_p <= 1.0) {
        return Err(bad_request(format!("top_p {top_p} is outside (0, 1]")));
    }
    if let Some((context, per_token)) = app.bound {
        // At least bytes / per_token tokens, whatever the tokenizer makes of the text (images add more).
        let text_len = |p: &Part| if let Part::Text { text } = p { text.len() } else { 0 };
        let bytes: usize = req.messages.iter().map(|m| match &m.content {
            Content::Text(t) => t.len(),
            Content::Parts(parts) => parts.iter().map(text_len).sum(),
        }).sum();
        let at_least = bytes.div_ceil(per_token.max(1));
        if at_least > context {
            return Err(bad_request(format!("the messages' {bytes} bytes of text are at least {at_least} tokens, beyond the model's context of {context} tokens")));
        }
    }
    let stop = req.stop_strings();
    if stop.len() > 4 || stop.iter().any(|s| s.is_empty()) {
        return Err(bad_request("stop takes at most 4 non-empty strings"));
    }
    Ok(Job { messages: req.messages.clone(), max_tokens, stop, sampling: SamplingParams { temperature, top_p, seed: req.seed.unwrap_or(arrival) } })
}

/// The request as logged: image data replaced by its length.
fn loggable(req: &ChatRequest) -> ChatRequest {
    let mut r = req.clone();
    for m in &mut r.messages {
        if let Content::Parts(parts) = &mut m.content {
            for p in parts {
                if let Part::ImageUrl { image_url } = p {
                    image_url.url = format!("<{} bytes>", image_url.url.len());
                }
            }
        }
    }
    r
}

async fn chat<P: Send + 'static>(State(app): State<Arc<App<P>>>, headers: HeaderMap, body: Body) -> Response {
    if let Some(r) = unauthorized(&app, &headers) {
        return r;
    }
    let limit = app.opts.max_body_bytes;
    let too_large = || error(StatusCode::PAYLOAD_TOO_LARGE, "invalid_request_error", format!("the request body exceeds {limit} bytes (ogd serve --max-body-bytes)"), Some("request_too_large"));
    let declared = headers.get(header::CONTENT_LENGTH).and_then(|v| v.to_str().ok()).and_then(|v| v.parse::<usize>().ok());
    if declared.is_some_and(|n| n > limit) {
        return too_large();
    }
    let Ok(bytes) = axum::body::to_bytes(body, limit).await else { return too_large() };
    let req: ChatRequest = match serde_json::from_slice(&bytes) {
        Ok(r) => r,
        Err(e) => return bad_request(format!("the body is not a chat completions request: {e}")),
    };
    let arrival = app.arrivals.fetch_add(1, Ordering::Relaxed);
    if let Some(log) = &app.log {
        let line = serde_json::to_string(&loggable(&req)).unwrap_or_default();
        let mut f = log.lock().expect("request log poisoned");
        let _ = writeln!(f, "{line}");
    }
    match app.opts.faults.as_ref().and_then(|f| f.pick(arrival)) {
        Some(Fault::TooMany) => return error(StatusCode::TOO_MANY_REQUESTS, "rate_limit_error", "injected fault: rate limited", None),
        Some(Fault::Internal) => return error(StatusCode::INTERNAL_SERVER_ERROR, "server_error", "injected fault: internal error", None),
        Some(Fault::Malformed) => return (StatusCode::OK, [(header::CONTENT_TYPE, "application/json")], "{\"id\": \"malformed\", \"choices\": [").into_response(),
        Some(Fault::Slow) => tokio::time::sleep(Duration::from_millis(app.opts.faults.as_ref().map_or(0, |f| f.slow_ms))).await,
        None => {}
    }
    // Counted from here until queued, so a gathering worker waits for this one too.
    let preparing = Preparing::new(&app.preparing);
    let job = match admit(&app, &req, arrival) {
        Ok(j) => j,
        Err(r) => return r,
    };
    // The prompt is made ready (tokenized, its images tiled) here, on a blocking thread of its own.
    let prepare = app.prepare.clone();
    let shown = job.clone();
    let prepared = match tokio::task::spawn_blocking(move || prepare(&shown)).await {
        Ok(Ok(p)) => p,
        Ok(Err(m)) => return bad_request(m),
        Err(e) => return error(StatusCode::INTERNAL_SERVER_ERROR, "server_error", format!("preparing the prompt failed: {e}"), None),
    };
    let (tx, mut rx) = mpsc::unbounded_channel();
    let queued = app.queue.try_send(Queued { job, prepared, tx });
    drop(preparing);
    if let Err(e) = queued {
        return match e {
            mpsc::error::TrySendError::Full(_) => {
                error(StatusCode::SERVICE_UNAVAILABLE, "server_error", format!("the queue is full ({} waiting; ogd serve --max-queue)", app.opts.max_queue), Some("queue_full"))
            }
            mpsc::error::TrySendError::Closed(_) => error(StatusCode::SERVICE_UNAVAILABLE, "server_error", "the server is shutting down", None),
        };
    }
    let prompt_tokens = match rx.recv().await {
        Some(Ev::Accepted(n)) => n,
        Some(Ev::Rejected(m)) => return bad_request(m),
        Some(Ev::Failed(m)) => return error(StatusCode::INTERNAL_SERVER_ERROR, "server_error", m, None),
        _ => return error(StatusCode::INTERNAL_SERVER_ERROR, "server_error", "the generator ended the request without an answer", None),
    };
    let id = format!("chatcmpl-{arrival}");
    let created = now();
    if req.stream.unwrap_or(false) {
        return stream(app.model.clone(), id, created, prompt_tokens, rx).into_response();
    }
    let mut text = String::new();
    loop {
        match rx.recv().await {
            Some(Ev::Text(t)) => text.push_str(&t),
            Some(Ev::Done(finish, completion_tokens)) => {
                let usage = Usage { prompt_tokens, completion_tokens, total_tokens: prompt_tokens + completion_tokens };
                let choice = Choice { index: 0, message: AssistantMessage { role: "assistant".into(), content: Some(text) }, finish_reason: Some(finish.as_str().into()) };
                return Json(ChatCompletion { id, object: "chat.completion".into(), created, model: app.model.clone(), choices: vec![choice], usage: Some(usage) }).into_response();
            }
            Some(Ev::Failed(m)) => return error(StatusCode::INTERNAL_SERVER_ERROR, "server_error", m, None),
            _ => return error(StatusCode::INTERNAL_SERVER_ERROR, "server_error", "the generator ended the request without finishing it", None),
        }
    }
}

/// Server-sent events: a role chunk, a chunk per piece of text, a finish chunk (with usage), `[DONE]`.
fn stream(model: String, id: String, created: u64, prompt_tokens: u64, mut rx: mpsc::UnboundedReceiver<Ev>) -> Sse<tokio_stream::wrappers::ReceiverStream<std::result::Result<SseEvent, Infallible>>> {
    let (tx, out) = mpsc::channel(64);
    tokio::spawn(async move {
        let chunk = |delta: Delta, finish: Option<Finish>, usage: Option<Usage>| {
            let c = ChatChunk {
                id: id.clone(),
                object: "chat.completion.chunk".into(),
                created,
                model: model.clone(),
                choices: vec![ChunkChoice { index: 0, delta, finish_reason: finish.map(|f| f.as_str().into()) }],
                usage,
            };
            Ok(SseEvent::default().data(serde_json::to_string(&c).unwrap_or_default()))
        };
        if tx.send(chunk(Delta { role: Some("assistant".into()), content: Some(String::new()) }, None, None)).await.is_err() {
            return;
        }
        while let Some(ev) = rx.recv().await {
            let item = match ev {
                Ev::Text(t) => chunk(Delta { role: None, content: Some(t) }, None, None),
                Ev::Done(finish, n) => {
                    let usage = Usage { prompt_tokens, completion_tokens: n, total_tokens: prompt_tokens + n };
                    let _ = tx.send(chunk(Delta::default(), Some(finish), Some(usage))).await;
                    break;
                }
                Ev::Failed(m) => {
                    let body = ErrorBody { error: ErrorDetail { message: m, kind: "server_error".into(), param: None, code: None } };
                    let _ = tx.send(Ok(SseEvent::default().data(serde_json::to_string(&body).unwrap_or_default()))).await;
                    break;
                }
                Ev::Accepted(_) | Ev::Rejected(_) => continue,
            };
            // The client went away: dropping `rx` tells the worker (its next text send fails).
            if tx.send(item).await.is_err() {
                return;
            }
        }
        let _ = tx.send(Ok(SseEvent::default().data("[DONE]"))).await;
    });
    Sse::new(tokio_stream::wrappers::ReceiverStream::new(out))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Answers "hi" to every job after a pause: long enough to fill the queue behind it.
    struct Slow;

    impl Generator for Slow {
        type Prepared = ();
        fn model_id(&self) -> String {
            "slow".into()
        }
        fn preparer(&self) -> Preparer<()> {
            Arc::new(|_| Ok(()))
        }
        fn generate(&mut self, jobs: &[(Job, ())], sink: &mut dyn Sink) -> std::result::Result<(), String> {
            for i in 0..jobs.len() {
                sink.accept(i, 3);
            }
            std::thread::sleep(Duration::from_millis(2000));
            for i in 0..jobs.len() {
                sink.text(i, "hi");
                sink.done(i, Finish::Stop, 1);
            }
            Ok(())
        }
    }

    /// Panics on its first batch, answers "ok" after.
    struct Flaky(bool);

    impl Generator for Flaky {
        type Prepared = ();
        fn model_id(&self) -> String {
            "flaky".into()
        }
        fn preparer(&self) -> Preparer<()> {
            Arc::new(|_| Ok(()))
        }
        fn generate(&mut self, jobs: &[(Job, ())], sink: &mut dyn Sink) -> std::result::Result<(), String> {
            let first = !std::mem::replace(&mut self.0, true);
            for i in 0..jobs.len() {
                sink.accept(i, 1);
                if first {
                    panic!("injected");
                }
                sink.text(i, "ok");
                sink.done(i, Finish::Stop, 1);
            }
            Ok(())
        }
    }

    /// Answers at once; making a prompt that says "slow" ready takes 1.5 s.
    struct SlowPrompts;

    impl Generator for SlowPrompts {
        type Prepared = ();
        fn model_id(&self) -> String {
            "quick".into()
        }
        fn preparer(&self) -> Preparer<()> {
            Arc::new(|job: &Job| {
                if job.messages.iter().any(|m| matches!(&m.content, Content::Text(t) if t == "slow")) {
                    std::thread::sleep(Duration::from_millis(1500));
                }
                Ok(())
            })
        }
        fn generate(&mut self, jobs: &[(Job, ())], sink: &mut dyn Sink) -> std::result::Result<(), String> {
            for i in 0..jobs.len() {
                sink.accept(i, 1);
                sink.text(i, "ok");
                sink.done(i, Finish::Stop, 1);
            }
            Ok(())
        }
    }

    /// Continuous batching with room for 3: each job runs one step (300 ms, so newcomers queue up
    /// meanwhile), and the sizes of the groups `join_all` got are kept.
    struct Grouped {
        running: Vec<usize>,
        groups: Arc<std::sync::Mutex<Vec<usize>>>,
        /// With `tails`, a step that ends its jobs leaves one more (10 ms) to run, as a chained
        /// step in flight does: running, but nothing live.
        tails: bool,
        tail: bool,
    }

    impl Generator for Grouped {
        type Prepared = ();
        fn model_id(&self) -> String {
            "grouped".into()
        }
        fn preparer(&self) -> Preparer<()> {
            // "slow" takes 300 ms to make ready (a long prompt to tokenize, images to tile).
            Arc::new(|job: &Job| {
                if job.messages.iter().any(|m| matches!(&m.content, Content::Text(t) if t == "slow")) {
                    std::thread::sleep(Duration::from_millis(300));
                }
                Ok(())
            })
        }
        fn generate(&mut self, _jobs: &[(Job, ())], _sink: &mut dyn Sink) -> std::result::Result<(), String> {
            Err("continuous only".into())
        }
        fn continuous(&self) -> bool {
            true
        }
        fn has_room(&self) -> bool {
            self.running.len() < 3
        }
        fn room(&self) -> usize {
            3 - self.running.len()
        }
        fn running(&self) -> usize {
            self.running.len() + usize::from(self.tail)
        }
        fn live(&self) -> usize {
            self.running.len()
        }
        fn join_all(&mut self, group: Vec<(usize, Job, ())>, sink: &mut dyn Sink) -> Vec<std::result::Result<(), String>> {
            self.tail = false;
            self.groups.lock().unwrap().push(group.len());
            group
                .into_iter()
                .map(|(key, _, ())| {
                    sink.accept(key, 1);
                    self.running.push(key);
                    Ok(())
                })
                .collect()
        }
        fn step(&mut self, sink: &mut dyn Sink) -> std::result::Result<(), String> {
            if self.running.is_empty() {
                std::thread::sleep(Duration::from_millis(10));
                self.tail = false;
                return Ok(());
            }
            std::thread::sleep(Duration::from_millis(300));
            self.tail = self.tails;
            for key in self.running.drain(..) {
                sink.text(key, "ok");
                sink.done(key, Finish::Stop, 1);
            }
            Ok(())
        }
    }

    /// The groups `join_all` got when requests reach a [`Grouped`] server under `opts`, each after
    /// its delay in milliseconds (and "slow" to prepare where its flag says); every request answered "ok".
    fn groups_of(opts: Options, delays: &[u64]) -> Vec<usize> {
        groups_of_prompts(opts, &delays.iter().map(|&d| (d, false)).collect::<Vec<_>>(), false)
    }

    fn groups_of_prompts(opts: Options, requests: &[(u64, bool)], tails: bool) -> Vec<usize> {
        let (tx, rx) = std::sync::mpsc::channel();
        let groups = Arc::new(std::sync::Mutex::new(Vec::new()));
        let g = Grouped { running: Vec::new(), groups: groups.clone(), tails, tail: false };
        std::thread::spawn(move || serve(g, opts, move |a| tx.send(a).unwrap()));
        let url = format!("http://{}/v1/chat/completions", rx.recv().unwrap());
        let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
        rt.block_on(async {
            let client = reqwest::Client::new();
            let send = |(delay, slow): (u64, bool)| {
                let (client, url) = (client.clone(), url.clone());
                async move {
                    tokio::time::sleep(Duration::from_millis(delay)).await;
                    let r = client.post(&url).json(&serde_json::json!({"messages": [{"role": "user", "content": if slow { "slow" } else { "x" }}]})).send().await.unwrap();
                    assert_eq!(r.status().as_u16(), 200);
                    let body: serde_json::Value = r.json().await.unwrap();
                    assert_eq!(body["choices"][0]["message"]["content"], "ok");
                }
            };
            let sent: Vec<_> = requests.iter().map(|&r| tokio::spawn(send(r))).collect();
            for s in sent {
                s.await.unwrap();
            }
        });
        let groups = groups.lock().unwrap();
        groups.clone()
    }

    /// Under continuous batching the newcomers waiting at a token boundary join as one group, as
    /// many as there is room for; every request is answered.
    #[test]
    fn newcomers_that_wait_together_join_as_a_group() {
        // One first; four more while its step runs.
        let groups = groups_of(Options { addr: "127.0.0.1:0".into(), ..Options::default() }, &[0, 100, 110, 120, 130]);
        assert_eq!(groups.iter().sum::<usize>(), 5, "{groups:?}");
        assert!(groups.iter().all(|&n| n <= 3), "never more than the room: {groups:?}");
        assert!(groups.iter().any(|&n| n > 1), "the waiting newcomers joined together: {groups:?}");
    }

    /// A burst reaching an idle batch joins as one group when the server gathers (its arrivals
    /// within the quiet time of each other), and its first request alone when it does not.
    #[test]
    fn a_burst_reaching_an_idle_batch_is_gathered_into_one_group() {
        for (gather, want_first) in [(Duration::from_secs(2), 3), (Duration::ZERO, 1)] {
            let opts = Options { addr: "127.0.0.1:0".into(), gather, gather_quiet: Duration::from_millis(400), ..Options::default() };
            let groups = groups_of(opts, &[0, 60, 120]);
            assert_eq!((groups.iter().sum::<usize>(), groups[0]), (3, want_first), "gather {gather:?}: {groups:?}");
        }
    }

    /// Gathering also waits for the burst's requests the server is still preparing, however long
    /// after the last arrival: a quiet time far shorter than a slow prompt's preparation still joins
    /// it with the request ahead of it.
    #[test]
    fn gathering_waits_for_the_prompts_being_prepared() {
        for (gather, want_first) in [(Duration::from_secs(2), 2), (Duration::ZERO, 1)] {
            let opts = Options { addr: "127.0.0.1:0".into(), gather, gather_quiet: Duration::from_millis(20), ..Options::default() };
            // The slow one is read (and counted) long before the quick one comes, at 100 ms.
            let groups = groups_of_prompts(opts, &[(0, true), (100, false)], false);
            assert_eq!((groups.iter().sum::<usize>(), groups[0]), (2, want_first), "gather {gather:?}: {groups:?}");
        }
    }

    /// Newcomers reaching a batch whose requests have all ended but whose last step still runs (a
    /// chained step in flight) are gathered as at an idle batch: one that came during the last
    /// live step and one just after it join together.
    #[test]
    fn newcomers_after_the_last_live_step_are_gathered() {
        for (gather, want) in [(Duration::from_secs(2), vec![1, 2]), (Duration::ZERO, vec![1, 1, 1])] {
            let opts = Options { addr: "127.0.0.1:0".into(), gather, gather_quiet: Duration::from_millis(100), ..Options::default() };
            // The first runs its one step over 100-400 ms (0-300 without gathering); the second comes
            // during it, the third at 450, within the quiet time of the step's end.
            let groups = groups_of_prompts(opts, &[(0, false), (200, false), (450, false)], true);
            assert_eq!(groups, want, "gather {gather:?}");
        }
    }

    /// A request whose prompt is slow to make ready (a long text to tokenize, large images) is
    /// prepared beside the worker: a request sent meanwhile is answered without waiting for it.
    #[test]
    fn a_slow_prompt_does_not_hold_up_the_worker() {
        let (tx, rx) = std::sync::mpsc::channel();
        let opts = Options { addr: "127.0.0.1:0".into(), ..Options::default() };
        std::thread::spawn(move || serve(SlowPrompts, opts, move |a| tx.send(a).unwrap()));
        let url = format!("http://{}/v1/chat/completions", rx.recv().unwrap());
        let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
        rt.block_on(async {
            let client = reqwest::Client::new();
            let send = |text: &'static str| client.post(&url).json(&serde_json::json!({"messages": [{"role": "user", "content": text}]})).send();
            let (slow, quick) = tokio::join!(send("slow"), async {
                tokio::time::sleep(Duration::from_millis(200)).await;
                let t = std::time::Instant::now();
                let r = send("quick").await.unwrap();
                (r.status().as_u16(), t.elapsed())
            });
            assert_eq!(slow.unwrap().status().as_u16(), 200);
            let (status, took) = quick;
            assert_eq!(status, 200);
            assert!(took < Duration::from_millis(800), "the quick request waited {took:?} behind the slow prompt");
        });
    }

    #[test]
    fn a_panic_in_the_generator_is_a_500_and_the_server_goes_on() {
        let (tx, rx) = std::sync::mpsc::channel();
        let opts = Options { addr: "127.0.0.1:0".into(), ..Options::default() };
        std::thread::spawn(move || serve(Flaky(false), opts, move |a| tx.send(a).unwrap()));
        let url = format!("http://{}/v1/chat/completions", rx.recv().unwrap());
        let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
        rt.block_on(async {
            let client = reqwest::Client::new();
            let send = || client.post(&url).json(&serde_json::json!({"messages": [{"role": "user", "content": "x"}]})).send();
            let r = send().await.unwrap();
            assert_eq!(r.status().as_u16(), 500);
            let body: serde_json::Value = r.json().await.unwrap();
            assert!(body["error"]["message"].as_str().unwrap().contains("panicked: injected"), "{body}");
            let r = send().await.unwrap();
            assert_eq!(r.status().as_u16(), 200);
            let body: serde_json::Value = r.json().await.unwrap();
            assert_eq!(body["choices"][0]["message"]["content"], "ok");
        });
    }

    #[test]
    fn a_full_queue_is_a_503_and_the_server_goes_on() {
        let (tx, rx) = std::sync::mpsc::channel();
        let opts = Options { addr: "127.0.0.1:0".into(), max_queue: 1, max_batch: 1, ..Options::default() };
        std::thread::spawn(move || serve(Slow, opts, move |a| tx.send(a).unwrap()));
        let url = format!("http://{}/v1/chat/completions", rx.recv().unwrap());
        let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
        rt.block_on(async {
            let client = reqwest::Client::new();
            let send = || client.post(&url).json(&serde_json::json!({"messages": [{"role": "user", "content": "x"}]})).send();
            let answer = |r: reqwest::Response| async move { (r.status().as_u16(), r.json::<serde_json::Value>().await.unwrap()) };
            // The first runs, the second waits in the queue (one place), the third finds it full.
            let (first, second, third) = tokio::join!(send(), async {
                tokio::time::sleep(Duration::from_millis(500)).await;
                send().await
            }, async {
                tokio::time::sleep(Duration::from_millis(1000)).await;
                send().await
            });
            let (s, body) = answer(third.unwrap()).await;
            assert_eq!(s, 503, "{body}");
            assert_eq!(body["error"]["code"], "queue_full");
            for r in [first, second] {
                let (s, body) = answer(r.unwrap()).await;
                assert_eq!((s, body["choices"][0]["message"]["content"].as_str()), (200, Some("hi")), "{body}");
                assert_eq!(body["usage"]["total_tokens"], 4);
            }
            let (s, _) = answer(send().await.unwrap()).await;
            assert_eq!(s, 200, "served again once the queue drained");
        });
    }
}
