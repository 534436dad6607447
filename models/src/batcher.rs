//! Continuous batching: requests join and leave a running batch at token boundaries, each with its
//! own sampling (the engine under a server whose clients come and go; issue 38).
//!
//! One preallocated KV cache of `rows` rows shares one write column, `slot`, as a static batch does
//! ([`crate::decode`]): a row's keys sit in the columns [start, slot), the columns before masked off,
//! which is a static batch's left padding. So a newcomer whose prompt has L tokens is prefilled alone
//! (its first token is the one it gets alone) and its keys are copied into the columns [slot - L, slot)
//! of a free row; when L > slot every row's columns move right first. Each step feeds every row its
//! last token at its own position through the static path's layer step; a row with no request
//! attends only to the step's column and its output is dropped. When the write column reaches the
//! cache's end, every column moves left by the smallest start in use. Sampling is per request:
//! greedy rows share one argmax, a seeded row draws with its seed keyed by its own token index (the
//! key [`Sampling`] uses alone), so a request's text does not depend on what else is running.
//!
//! The step reads only device buffers (every row's last token and position, the write column), filled
//! in place before it, so with `decode = graph` on CUDA (weights that stay put) it is captured as a CUDA
//! graph and replayed: one graph per attended span (the columns up to the write column's next multiple
//! of [`LIVE_SPAN_STEP`]; [`Batcher::prepare`] captures them all before the first request), since the
//! columns past the write column hold nothing a row attends; sampling runs after it on its logits, so
//! any mix of greedy and seeded rows replays. [`Batcher::launch`] / [`Batcher::collect`] split a step
//! so that the host works while the card steps. `ogd doctor --gpu` (`batcher-graph`) holds the replayed
//! batch to the eager one token for token.

use tch::{Device, Kind, Tensor};

use crate::decode::{step_layer, FusedStep};
use crate::layer_loop::{sweep, LayerStore};
use crate::qwen2::{attention_mask, Context, KvCache, LeftPadded, Qwen2, Rope, Sampling, SharedKeys};
use crate::{ModelError, Result};

/// What the step's attended span ([`Batcher::set_live_span`]) is rounded to: at most columns / 256
/// graphs of the step, each span's captured once.
pub const LIVE_SPAN_STEP: i64 = 256;

/// One generation a [`Batcher`] runs.
#[derive(Debug, Clone)]
pub struct Request {
    pub prompt: Vec<i64>,
    /// Tokens to generate at most (>= 1).
    pub max_new: usize,
    /// The token that ends it (kept as its last token); negative: none.
    pub stop: i64,
    pub sampling: Sampling,
}

/// A token a request got: `row` is its place in the batch, `done` whether it was its last.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Token {
    pub row: usize,
    pub id: i64,
    pub done: bool,
}

struct Row {
    /// The first cache column of its keys.
    start: i64,
    /// Its next position (prompt length + tokens fed).
    position: i64,
    /// Tokens produced so far (the last of them is fed next).
    produced: usize,
    last: i64,
    max_new: usize,
    stop: i64,
    sampling: Sampling,
}

/// A running batch (see the module's notes): its buffers; the model is passed to each call, the
/// one the batch was made for.
pub struct Batcher {
    k: Vec<Tensor>,
    v: Vec<Tensor>,
    /// [rows, columns]: true where a row may attend.
    key_valid: Tensor,
    rows: Vec<Option<Row>>,
    slot: i64,
    columns: i64,
    table: Rope,
    /// Moves of the columns so far (right for a long newcomer, left when full): what the tests check ran.
    pub shifts: usize,
    pub compactions: usize,
    /// The step's inputs on the device, filled in place every step, and its logits: what a CUDA
    /// graph of the step reads and writes.
    inputs: Option<StepInputs>,
    /// The step captured as a CUDA graph (`decode = graph` on CUDA over weights that stay put), one
    /// per attended span ([`Batcher::span`]), each captured at its span's first step and replayed
    /// from then on.
    graphs: Vec<(i64, ogd_ops::graph::CudaGraph)>,
    /// The step attends the live columns only, a prefix rounded up to this many ([`LIVE_SPAN_STEP`];
    /// 0: every column of the cache, [`Batcher::set_live_span`]).
    span_step: i64,
    /// Steps replayed from the graph: what the GPU check reads.
    pub replayed: usize,
    /// The capture failed once: step eagerly.
    no_graph: bool,
    /// Newcomers admitted by [`Batcher::admit_chunked`], prefilled a chunk per step, oldest first;
    /// each holds its row.
    pending: std::collections::VecDeque<Pending>,
    /// Prompt tokens a step prefills of the oldest pending newcomer.
    chunk: i64,
    /// The steps [`Batcher::launch`] started, oldest first, their tokens not yet read: one, or two
    /// when the second was chained to the first ([`Batcher::can_chain`]).
    in_flight: std::collections::VecDeque<InFlight>,
    /// Page-locked buffers for the steps' token ids, reused once read.
    readbacks: Vec<ogd_ops::readback::HostReadback>,
    /// A group's prompts packed into one row for their prefill, not left-padded ([`Batcher::set_packed_prefill`]).
    packed_prefill: bool,
    /// Prefill chunks in the running rows' step ([`Batcher::set_mixed_prefill`]).
    mixed: bool,
    /// A group installed request by request ([`Batcher::set_install_each`]).
    install_each: bool,
    /// `decode = fused`: the fused step's weights and tables, built at the first step over weights
    /// that stay put (`checked_fused` once looked).
    fused: Option<FusedStep>,
    checked_fused: bool,
    /// A group's common prompt prefix prefilled once ([`Batcher::set_shared_prefix`]): the ids
    /// that end the span that may be shared (an image's tokens, whose pixels differ), or None: off.
    share_prefix: Option<Vec<i64>>,
    /// The keys and values held for later prompts to share ([`HeldPrefix`]).
    held: Option<HeldPrefix>,
    /// Newcomers reclaim the columns left of every row ([`Batcher::set_reclaim`]).
    reclaim: bool,
    /// Prompt tokens not prefilled again because they were shared (what the server reports), and
    /// the last admission's: (tokens, the prefix's length; 0 and 0: none).
    pub shared_tokens: u64,
    pub last_shared: (usize, usize),
}

/// The shortest common prefix a group's prefill shares (shorter ones save less than the gather costs).
pub const MIN_SHARED_PREFIX: usize = 16;

/// A newcomer being prefilled chunk by chunk: its embedded prompt, the keys and values so far.
struct Pending {
    row: usize,
    req: Request,
    x: Tensor,
    cache: KvCache,
    done: i64,
}

/// A launched step: its logits, and every row's greedy token on its way to the host.
struct InFlight {
    /// [rows, vocab]; on a replay the graph's buffer, which the next step overwrites: read only
    /// while no later step is in flight (a chained step needs every row greedy).
    logits: Tensor,
    /// Every row's argmax, which the step wrote into the next step's input ids, on its way to the host.
    ids: HostIds,
}

/// A step's token ids copied to the host: at once off CUDA; on CUDA queued behind the step into
/// page-locked memory, waited for when read.
enum HostIds {
    Cpu(Tensor),
    Cuda(ogd_ops::readback::HostReadback),
}

/// The step's device buffers: every row's last token and position, the write column, the logits.
/// The step itself advances them to what the next step takes when every row goes on greedily
/// (its argmax as the ids, positions and write column + 1): a chained step reads them as they are.
struct StepInputs {
    ids: Tensor,
    positions: Tensor,
    slot: Tensor,
    logits: Option<Tensor>,
}

impl Batcher {
    /// Room for `rows` requests of up to `columns` tokens each (prompt + new tokens), on the model's
    /// device and in its kind.
    pub fn new(model: &Qwen2, rows: usize, columns: i64) -> Result<Batcher> {
        if rows == 0 || columns < 2 {
            return Err(ModelError::Input(format!("a running batch needs rows >= 1 and columns >= 2 (got {rows} rows, {columns} columns)")));
        }
        let cfg = &model.cfg;
        let (device, kind) = (model.embed_tokens.device(), model.embed_tokens.kind());
        // Dynamic NTK sets θ from the length: one table for every position would not be the one a
        // request gets alone past max_position_embeddings (the static path decodes plainly there).
        if cfg.dynamic_ntk().is_some() && columns > cfg.max_position_embeddings {
            return Err(ModelError::Input(format!("a running batch of {columns} columns passes this model's max_position_embeddings {} under dynamic NTK scaling", cfg.max_position_embeddings)));
        }
        // Rounded up so the mask's rows stay aligned for the fused attention kernels.
        let columns = (columns + 15) / 16 * 16;
        let shape = [rows as i64, cfg.kv_heads(), columns, cfg.head_dim()];
        let cache = || -> Result<Vec<Tensor>> { (0..model.layers.len()).map(|_| Ok(Tensor::f_zeros(shape, (kind, device))?)).collect() };
        Ok(Batcher {
            k: cache()?,
            v: cache()?,
            key_valid: Tensor::f_zeros([rows as i64, columns], (Kind::Bool, device))?,
            rows: (0..rows).map(|_| None).collect(),
            slot: 0,
            columns,
            table: Rope::new(cfg, columns, kind, device)?,
            shifts: 0,
            compactions: 0,
            inputs: None,
            graphs: Vec::new(),
            span_step: LIVE_SPAN_STEP,
            replayed: 0,
            no_graph: false,
            pending: Default::default(),
            chunk: 512,
            in_flight: Default::default(),
            readbacks: Vec::new(),
            mixed: false,
            install_each: false,
            packed_prefill: true,
            fused: None,
            checked_fused: false,
            share_prefix: None,
            held: None,
            reclaim: true,
            shared_tokens: 0,
            last_shared: (0, 0),
        })
    }

    /// The tokens (prompt + new ones) a row holds.
    pub fn columns(&self) -> i64 {
        self.columns
    }

    /// Requests running now, those being prefilled included.
    pub fn running(&self) -> usize {
        self.rows.iter().filter(|r| r.is_some()).count() + self.pending.len()
    }

    /// Whether a newcomer can join now.
    pub fn has_room(&self) -> bool {
        self.free_row().is_some()
    }

    /// How many newcomers can join now (what [`Batcher::admit_many`] takes at most).
    pub fn free_rows(&self) -> usize {
        self.free().count()
    }

    fn free_row(&self) -> Option<usize> {
        self.free().next()
    }

    /// The rows no request holds, running or being prefilled.
    fn free(&self) -> impl Iterator<Item = usize> + '_ {
        (0..self.rows.len()).filter(|&i| self.rows[i].is_none() && !self.pending.iter().any(|p| p.row == i))
    }

    /// How [`Batcher::admit_many`] prefills a group: packed (the default: the prompts one after another
    /// in one row, each attending within itself) or left-padded to the longest under a mask (the
    /// comparison: a group of mixed lengths then computes its padding too).
    pub fn set_packed_prefill(&mut self, packed: bool) {
        self.packed_prefill = packed;
    }

    /// Whether the step attends only the live prefix of the cache's columns (the default; a CUDA
    /// graph per span) or all of them (`false`: the comparison; one graph). A row's keys sit in
    /// [start, slot), so the columns past the write column hold nothing a row may attend.
    pub fn set_live_span(&mut self, on: bool) {
        self.span_step = if on { LIVE_SPAN_STEP } else { 0 };
    }

    /// The columns a step attends: [0, span), the write column's next multiple of [`LIVE_SPAN_STEP`]
    /// (or every column: the switch off, or ogd's split-over-slots kernel, which reads whole rows).
    fn span(&self, rows: i64) -> i64 {
        let split = self.fused.as_ref().is_some_and(|f| f.kernels.attention.splits(rows));
        if self.span_step == 0 || split {
            return self.columns;
        }
        ((self.slot + self.span_step) / self.span_step * self.span_step).min(self.columns)
    }

    /// A packed prefill shares the prefix its prompts have in common (a system message: every row
    /// then attends to its own copy of its keys), when at least [`MIN_SHARED_PREFIX`] tokens long:
    /// the keys held from an earlier prefill where the prompts begin with their tokens (the last
    /// group's common prefix, or the last prompt prefilled alone: [`HeldPrefix`]), else a group's
    /// common prefix prefilled once. The shared span ends before the first of `stops` (ids whose
    /// embedding is not the id's alone: an image's), and before each prompt's last token. None:
    /// every prompt prefilled whole (the default).
    pub fn set_shared_prefix(&mut self, stops: Option<Vec<i64>>) {
        self.share_prefix = stops;
        self.held = None;
    }

    /// Newcomers first drop the columns left of every running row and of what they need (all of
    /// them in an idle batch; else a span step or more): the default. Off: the write column only ever
    /// moves left when the cache is full (the comparison).
    pub fn set_reclaim(&mut self, on: bool) {
        self.reclaim = on;
    }

    /// How this batch's packed prefill shares (none: off, or left-padded prefill).
    fn share(&self) -> Option<Share<'_>> {
        let stops = self.share_prefix.as_deref().filter(|_| self.packed_prefill)?;
        Some(Share { stops, held: self.held.as_ref() })
    }

    /// After a prefill: what it shared, and what it gave to hold.
    fn shared_by(&mut self, p: &mut Prefilled) {
        self.shared_tokens += p.shared as u64;
        self.last_shared = (p.shared, p.prefix);
        if let Some(h) = p.hold.take() {
            self.held = Some(h);
        }
    }

    /// Chunked prefill's chunk in the same forward as the running rows' step (`mixed`), or after it in
    /// one of its own (the default). See [`Batcher::mixed_step`].
    pub fn set_mixed_prefill(&mut self, mixed: bool) {
        self.mixed = mixed;
    }

    /// Prompt tokens [`Batcher::admit_chunked`]'s newcomers are prefilled by per step (at least 1).
    pub fn set_prefill_chunk(&mut self, tokens: i64) {
        self.chunk = tokens.max(1);
    }

    /// Chunked prefill: `req` takes a free row now (its images embedded now, `embed_prompt` as for
    /// [`Batcher::admit`]), and each following [`Batcher::step`] prefills the next chunk of its prompt
    /// after the running rows' token, so they keep flowing; its first token comes out of the step that
    /// ends its prompt, and it decodes from the step after. Its row, or None when every row is taken.
    pub fn admit_chunked(&mut self, req: &Request, embed_prompt: &dyn Fn(&Tensor) -> Result<Tensor>) -> Result<Option<usize>> {
        self.settled()?;
        let Some(row) = self.free_row() else { return Ok(None) };
        self.check(req)?;
        let device = self.key_valid.device();
        let ids = Tensor::f_from_slice(&req.prompt)?.f_view([1, -1])?.f_to_device(device)?;
        let x = embed_prompt(&ids)?;
        let layers = self.k.len();
        self.pending.push_back(Pending { row, req: req.clone(), x, cache: KvCache { layers: (0..layers).map(|_| None).collect() }, done: 0 });
        Ok(Some(row))
    }

    /// Nobody joins while a step is in flight ([`Batcher::launch`]): its tokens would be taken for
    /// the newcomer's.
    fn settled(&self) -> Result<()> {
        if !self.in_flight.is_empty() {
            return Err(ModelError::Input("a newcomer cannot join while a step is in flight: collect its tokens first".into()));
        }
        Ok(())
    }

    fn check(&self, req: &Request) -> Result<()> {
        let l = req.prompt.len() as i64;
        if l == 0 || req.max_new == 0 {
            return Err(ModelError::Input("a request needs a prompt and max_new >= 1".into()));
        }
        if l + req.max_new as i64 > self.columns {
            return Err(ModelError::Input(format!("a prompt of {l} tokens and {} new ones do not fit the running batch's {} columns", req.max_new, self.columns)));
        }
        Ok(())
    }

    /// Prefill `req` alone and give it a free row: its first token (`done` when that was its last;
    /// then it takes no row). None when every row is taken. `embed_prompt` embeds the prompt's ids
    /// (images spliced in), as for [`crate::decode::generate`].
    pub fn admit(&mut self, model: &Qwen2, store: &mut dyn LayerStore, req: &Request, embed_prompt: &dyn Fn(&Tensor) -> Result<Tensor>) -> Result<Option<Token>> {
        self.settled()?;
        let Some(row) = self.free_row() else { return Ok(None) };
        self.check(req)?;
        let mut p = prefill_many(model, store, std::slice::from_ref(req), embed_prompt, self.packed_prefill, self.share())?;
        self.shared_by(&mut p);
        let first = *p.firsts.first().ok_or_else(|| ModelError::Input("the prefill gave no token".into()))?;
        let cache = p.cache(0, req.prompt.len() as i64)?;
        self.install(row, req, first, cache).map(Some)
    }

    /// [`Batcher::admit`] for a group: the newcomers prefilled together (left-padded, one forward
    /// instead of one each: 32 clients arriving together were 32 prefills of batch 1 between two
    /// steps), each then given a free row, in order, as if prefilled alone. `embed_prompt` embeds the
    /// group's left-padded ids [n, W] (every request's images, in order). Returns the first token of
    /// each request admitted: those past the free rows are not (the result is shorter).
    pub fn admit_many(&mut self, model: &Qwen2, store: &mut dyn LayerStore, reqs: &[Request], embed_prompt: &dyn Fn(&Tensor) -> Result<Tensor>) -> Result<Vec<Token>> {
        self.settled()?;
        let rows: Vec<usize> = self.free().collect();
        let n = rows.len().min(reqs.len());
        if n <= 1 {
            return Ok(match reqs.first() {
                Some(r) if n == 1 => self.admit(model, store, r, embed_prompt)?.into_iter().collect(),
                _ => Vec::new(),
            });
        }
        let reqs = &reqs[..n];
        for r in reqs {
            self.check(r)?;
        }
        let mut prefilled = prefill_many(model, store, reqs, embed_prompt, self.packed_prefill, self.share())?;
        self.shared_by(&mut prefilled);
        if self.install_each {
            let mut out = Vec::with_capacity(n);
            for (i, (&row, req)) in rows.iter().zip(reqs).enumerate() {
                out.push(self.install(row, req, prefilled.firsts[i], prefilled.cache(i, req.prompt.len() as i64)?)?);
            }
            return Ok(out);
        }
        self.install_many(&rows[..n], reqs, &prefilled)
    }

    /// Install a prefilled group request by request, a copy per request and layer (the comparison),
    /// not by one gather and scatter per layer ([`Batcher::install_many`], the default).
    pub fn set_install_each(&mut self, each: bool) {
        self.install_each = each;
    }

    /// [`Batcher::install`] for a group prefilled together, each in its row of `rows`: the columns
    /// move right once (to the longest prompt), and each layer's keys and values go in by one
    /// gather and one scatter for the whole group, not a copy per request and layer (a 31-request
    /// group on the 8B student: 56 kernels instead of 1,736, each launched from the host). The
    /// same columns as installing them one by one.
    fn install_many(&mut self, rows: &[usize], reqs: &[Request], p: &Prefilled) -> Result<Vec<Token>> {
        let mut out = Vec::with_capacity(reqs.len());
        let mut taking = Vec::new();
        for (i, (&row, req)) in rows.iter().zip(reqs).enumerate() {
            let first = p.firsts[i];
            let done = first == req.stop || req.max_new == 1;
            out.push(Token { row, id: first, done });
            if !done {
                taking.push(i);
            }
        }
        let Some(longest) = taking.iter().map(|&i| reqs[i].prompt.len() as i64).max() else { return Ok(out) };
        self.reclaim(longest)?;
        if longest > self.slot {
            self.shift(longest - self.slot)?;
        }
        if p.layers.len() != self.k.len() {
            return Err(ModelError::Input(format!("the prefill left {} layers of cache for {}", p.layers.len(), self.k.len())));
        }
        // The prefill's keys [R, kv, T, d] are views of its projections' [R, T, kv, d]; the batch's
        // cache is [rows, kv, columns, d]. So each token is gathered as one line of kv x d from the
        // first (row r0 * T + column) and scattered as kv lines of d into the second ((row x kv + head)
        // x columns + column): two row-wise index kernels a tensor, where indexing dims 0 and 2 around
        // the heads ran libtorch's strided index kernels (~0.4 TB/s).
        let (kv, t_pf, d) = p.layers.first().map_or((0, 0, 0), |(k, _)| (k.size()[1], k.size()[2], k.size()[3]));
        let (mut from, mut to, mut to_row, mut to_col) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for &i in &taking {
            let (l, (r0, c0)) = (reqs[i].prompt.len() as i64, p.at[i]);
            let (row, start) = (rows[i] as i64, self.slot - l);
            for t in 0..l {
                from.push(r0 * t_pf + c0 + t);
                to.extend((0..kv).map(|h| (row * kv + h) * self.columns + start + t));
                to_row.push(row);
                to_col.push(start + t);
            }
        }
        let device = self.key_valid.device();
        let on_device = |v: &[i64]| -> Result<Tensor> { Ok(Tensor::f_from_slice(v)?.f_to_device(device)?) };
        let (from, to, to_row, to_col) = (on_device(&from)?, on_device(&to)?, on_device(&to_row)?, on_device(&to_col)?);
        for (i, (k, v)) in p.layers.iter().enumerate() {
            for (src, dst) in [(k, &self.k[i]), (v, &self.v[i])] {
                let values = src.f_transpose(1, 2)?.f_reshape([-1, kv * d])?.f_index_select(0, &from)?.f_view([-1, d])?;
                let _ = dst.f_view([-1, d])?.f_index_copy_(0, &to, &values)?;
            }
        }
        let taken = on_device(&taking.iter().map(|&i| rows[i] as i64).collect::<Vec<_>>())?;
        let _ = self.key_valid.f_index_fill_(0, &taken, 0)?;
        let valid = Tensor::f_ones([1], (Kind::Bool, device))?;
        let _ = self.key_valid.f_index_put_(&[Some(&to_row), Some(&to_col)], &valid, false)?;
        for &i in &taking {
            let (req, l) = (&reqs[i], reqs[i].prompt.len() as i64);
            self.rows[rows[i]] = Some(Row { start: self.slot - l, position: l, produced: 1, last: p.firsts[i], max_new: req.max_new, stop: req.stop, sampling: req.sampling });
        }
        Ok(out)
    }

    /// Give the prefilled `req` its row: its keys and values into the row's columns just before the
    /// write column; its first token (done: it takes no row).
    fn install(&mut self, row: usize, req: &Request, first: i64, cache: KvCache) -> Result<Token> {
        let l = req.prompt.len() as i64;
        let done = first == req.stop || req.max_new == 1;
        if done {
            return Ok(Token { row, id: first, done });
        }
        // Every running row spans fewer than `columns` columns (its prompt and new tokens fit), so a
        // shift to the newcomer's length fits, and a full cache always has a start to move left by.
        self.reclaim(l)?;
        if l > self.slot {
            self.shift(l - self.slot)?;
        }
        let start = self.slot - l;
        for (i, layer) in cache.layers.into_iter().enumerate() {
            let (k, v) = layer.ok_or_else(|| ModelError::Input(format!("the prefill left no cache for layer {i}")))?;
            self.k[i].f_narrow(0, row as i64, 1)?.f_narrow(2, start, l)?.f_copy_(&k)?;
            self.v[i].f_narrow(0, row as i64, 1)?.f_narrow(2, start, l)?.f_copy_(&v)?;
        }
        let mut valid = self.key_valid.f_select(0, row as i64)?;
        let _ = valid.f_fill_(0)?;
        let _ = valid.f_narrow(0, start, l)?.f_fill_(1)?;
        self.rows[row] = Some(Row { start, position: l, produced: 1, last: first, max_new: req.max_new, stop: req.stop, sampling: req.sampling });
        Ok(Token { row, id: first, done: false })
    }

    /// One token for every running request; the finished ones leave their rows.
    pub fn step(&mut self, model: &Qwen2, store: &mut dyn LayerStore) -> Result<Vec<Token>> {
        if !self.in_flight.is_empty() {
            return Err(ModelError::Input("a step is in flight: collect its tokens before the next step".into()));
        }
        let running = self.rows.iter().any(|r| r.is_some());
        if running && self.mixed && !self.pending.is_empty() {
            return self.mixed_step(model, store);
        }
        let mut out = if running { self.decode_step(model, store)? } else { Vec::new() };
        // Then the next chunk of the oldest newcomer's prompt (a request ends at a step's boundary, so
        // the rows that just ran are the ones it joins).
        if let Some(mut p) = self.pending.pop_front() {
            let (n, mask, rope) = self.next_chunk(model, &p)?;
            let ctx = Context::new(&rope, Some(&mask));
            let cache = &mut p.cache;
            let h = sweep(store, 0..model.layers.len(), false, p.x.f_narrow(1, p.done, n)?, |i, h| model.layers[i].forward_cached(h, &ctx, Some(&mut cache.layers[i])))?;
            out.extend(self.chunk_done(model, p, n, &h.f_narrow(1, n - 1, 1)?)?);
        }
        Ok(out)
    }

    /// The next chunk of `p`'s prompt: its length, and the mask and RoPE of its queries after the
    /// tokens already in its cache.
    fn next_chunk(&self, model: &Qwen2, p: &Pending) -> Result<(i64, Tensor, Rope)> {
        let n = self.chunk.min(p.req.prompt.len() as i64 - p.done);
        let device = self.key_valid.device();
        let mask = attention_mask(&Tensor::f_ones([1, p.done + n], (Kind::Bool, device))?, p.done, n)?;
        let positions = Tensor::f_arange_start(p.done, p.done + n, (Kind::Int64, device))?.f_view([1, n])?;
        let rope = Rope::at(&model.cfg, &positions, p.done + n, model.embed_tokens.kind())?;
        Ok((n, mask, rope))
    }

    /// After a chunk of `n` tokens of `p` ran (`last`: its last token's hidden state [1, 1, H]): back
    /// to the front of the queue, or, its prompt through, given its row with its first token.
    fn chunk_done(&mut self, model: &Qwen2, mut p: Pending, n: i64, last: &Tensor) -> Result<Option<Token>> {
        p.done += n;
        if p.done < p.req.prompt.len() as i64 {
            self.pending.push_front(p);
            return Ok(None);
        }
        let (_, logits) = model.head(last)?;
        let first = i64::try_from(p.req.sampling.pick(&logits.f_squeeze_dim(1)?, 0)?.f_get(0)?)?;
        let Pending { row, req, cache, .. } = p;
        self.install(row, &req, first, cache).map(Some)
    }

    /// Every row's last token and position (0 for a row no request holds), as the step feeds them.
    fn row_inputs(&self) -> (Vec<i64>, Vec<i64>) {
        self.rows.iter().map(|r| r.as_ref().map_or((0, 0), |r| (r.last, r.position))).unzip()
    }

    /// One token for every running row.
    fn decode_step(&mut self, model: &Qwen2, store: &mut dyn LayerStore) -> Result<Vec<Token>> {
        let logits = self.launch_step(model, store, false)?;
        let flight = self.read_ids(logits)?;
        self.take_tokens(flight)
    }

    /// [`Batcher::step`] in two halves for a batch without chunked prefill: the running rows' step
    /// launched on the device (false: no row runs), its tokens read by [`Batcher::collect`]. Between
    /// the two the host is free (a server streams the last step's text to its clients there) while the
    /// card steps; a row released between them gets no token, and nobody joins until every launched
    /// step is collected. With one step in flight a second is launched only where
    /// [`Batcher::can_chain`]: it takes its inputs from the first's on the device, so the card goes
    /// from one step to the next without waiting for the host to read the first one's tokens.
    pub fn launch(&mut self, model: &Qwen2, store: &mut dyn LayerStore) -> Result<bool> {
        if !self.pending.is_empty() {
            return Err(ModelError::Input("launch/collect steps a batch without chunked prefill (newcomers are being prefilled a chunk per step): use step".into()));
        }
        if !self.in_flight.is_empty() && !self.can_chain() {
            return Err(ModelError::Input("a step is already in flight and the next cannot be chained to it (a sampled row, or the columns full): collect its tokens first".into()));
        }
        if !self.rows.iter().any(Option::is_some) {
            return Ok(false);
        }
        let chained = !self.in_flight.is_empty();
        let logits = self.launch_step(model, store, chained)?;
        let flight = self.read_ids(logits)?;
        self.in_flight.push_back(flight);
        Ok(true)
    }

    /// Whether the next step can be launched now behind the one in flight, from the inputs that
    /// step leaves on the device: every running row greedy (its next token is the argmax the step
    /// wrote; a sampled row's is drawn on the host from the logits, which the next step would
    /// overwrite), no newcomer being prefilled, and a free column to write (else the columns move
    /// first, from the host). A row that the step in flight ends runs once more, its token dropped.
    pub fn can_chain(&self) -> bool {
        self.in_flight.len() == 1
            && self.pending.is_empty()
            && self.slot < self.columns
            && self.rows.iter().any(Option::is_some)
            && self.rows.iter().flatten().all(|r| r.sampling == Sampling::Greedy)
    }

    /// Steps launched and not yet collected.
    pub fn in_flight(&self) -> usize {
        self.in_flight.len()
    }

    /// Queue the copy of the step's greedy tokens (the ids it wrote for the next step) to the host,
    /// behind the step and before anything launched after it.
    fn read_ids(&mut self, logits: Tensor) -> Result<InFlight> {
        let inputs = self.inputs.as_ref().ok_or_else(|| ModelError::Input("a step without its inputs".into()))?;
        let ids = match inputs.ids.device() {
            Device::Cuda(ordinal) => {
                let n = inputs.ids.numel();
                let mut rb = match self.readbacks.pop() {
                    Some(rb) if rb.len() == n => rb,
                    _ => ogd_ops::readback::HostReadback::new(ordinal, n)?,
                };
                rb.read_async(ordinal, &inputs.ids)?;
                HostIds::Cuda(rb)
            }
            _ => HostIds::Cpu(inputs.ids.f_detach_copy()?),
        };
        Ok(InFlight { logits, ids })
    }

    /// Capture the step's CUDA graph for every span now, before any request joins (a server's start),
    /// so that no request waits on a capture; the batch is left as it was made. Returns the graphs
    /// captured (0 where the step is not graphed: off CUDA, a decode path without graphs, streamed
    /// weights).
    pub fn prepare(&mut self, model: &Qwen2, store: &mut dyn LayerStore) -> Result<usize> {
        if self.rows.iter().any(Option::is_some) || !self.pending.is_empty() || !self.in_flight.is_empty() {
            return Err(ModelError::Input("prepare a running batch before any request joins".into()));
        }
        use crate::decode::Decode;
        let weights_stay = store.streamed_bytes_per_pass() == 0 && !store.collective();
        if !model.embed_tokens.device().is_cuda() || !matches!(model.decode, Decode::Graph | Decode::Fused) || !weights_stay {
            return Ok(0);
        }
        let mut spans: Vec<i64> = if self.span_step == 0 { Vec::new() } else { (1..).map(|i| i * self.span_step).take_while(|&s| s < self.columns).collect() };
        spans.push(self.columns);
        // The first step runs eagerly (it sizes the logits buffer); each span's first after it is captured.
        // With no row running, a step writes only its column of every (empty) row, masked from then on.
        for (i, &span) in std::iter::once(&spans[0]).chain(&spans).enumerate() {
            self.slot = span - 1;
            let _ = self.launch_step(model, store, false)?;
            if i > 0 && self.no_graph {
                break;
            }
        }
        self.slot = 0;
        let _ = self.key_valid.f_zero_()?;
        self.replayed = 0;
        Ok(self.graphs.len())
    }

    /// The tokens of the oldest step [`Batcher::launch`] started (none when none is in flight).
    pub fn collect(&mut self) -> Result<Vec<Token>> {
        match self.in_flight.pop_front() {
            Some(flight) => self.take_tokens(flight),
            None => Ok(Vec::new()),
        }
    }

    /// The running rows' step up to its logits [rows, vocab] (on the device, not read), which also
    /// advances its inputs for the next one. `chained`: its inputs are those the step before left
    /// on the device ([`Batcher::can_chain`]), not the host's.
    fn launch_step(&mut self, model: &Qwen2, store: &mut dyn LayerStore, chained: bool) -> Result<Tensor> {
        if self.slot == self.columns {
            if chained {
                return Err(ModelError::Input("a chained step with the columns full".into()));
            }
            self.compact()?;
        }
        let device = model.embed_tokens.device();
        let b = self.rows.len() as i64;
        let inputs = match self.inputs.take() {
            Some(i) => i,
            None if chained => return Err(ModelError::Input("a chained step before any step".into())),
            None => StepInputs { ids: Tensor::f_zeros([b, 1], (Kind::Int64, device))?, positions: Tensor::f_zeros([b], (Kind::Int64, device))?, slot: Tensor::f_zeros([1], (Kind::Int64, device))?, logits: None },
        };
        if !chained {
            self.fill_inputs(&inputs)?;
        }
        let out = inputs.logits.as_ref().map(|t| t.shallow_clone());
        self.inputs = Some(inputs);
        use crate::decode::Decode;
        let weights_stay = store.streamed_bytes_per_pass() == 0 && !store.collective();
        if !self.checked_fused {
            self.checked_fused = true;
            if model.decode == Decode::Fused && weights_stay {
                self.fused = FusedStep::new(model)?;
            }
        }
        let graphable = matches!(model.decode, Decode::Graph | Decode::Fused) && weights_stay;
        let span = self.span(b);
        let graph = self.graphs.iter().position(|(s, _)| *s == span);
        let logits = match (graph, out, device) {
            (Some(g), Some(out), _) => {
                self.graphs[g].1.replay()?;
                self.replayed += 1;
                out.shallow_clone()
            }
            // A span's first step on CUDA (after the first step, which ran eagerly and sized the
            // logits buffer): captured (after eager warm-ups, which write what the step writes: this
            // step's keys at its column) and replayed.
            (None, Some(out), Device::Cuda(ordinal)) if graphable && !self.no_graph => {
                let this = &*self;
                let inputs = this.inputs.as_ref().expect("set above");
                // The warm-ups run the step without its advance, so the captured one starts from these inputs.
                let calls = std::cell::Cell::new(0);
                let captured = ogd_ops::graph::CudaGraph::new(ordinal).and_then(|mut g| {
                    g.capture(2, || -> ogd_ops::Result<()> {
                        let graph = |e: ModelError| ogd_ops::OpsError::Graph(format!("the running batch's step: {e}"));
                        let l = this.forward_step(model, store, inputs, span).map_err(graph)?;
                        out.shallow_clone().f_copy_(&l)?;
                        if calls.replace(calls.get() + 1) == 2 {
                            this.advance(inputs, &out).map_err(graph)?;
                        }
                        Ok(())
                    })?;
                    g.replay()?;
                    Ok(g)
                });
                match captured {
                    Ok(g) => {
                        self.graphs.push((span, g));
                        self.replayed += 1;
                        out.shallow_clone()
                    }
                    // A step that cannot be captured runs eagerly from now on (the warm-ups wrote only
                    // what the eager step writes again).
                    Err(e) => {
                        tracing::warn!("continuous batching: the step could not be captured as a CUDA graph ({e}); stepping eagerly");
                        self.no_graph = true;
                        // The warm-ups did not advance the inputs, and nothing captured ran.
                        let inputs = self.inputs.as_ref().expect("set above");
                        let l = self.forward_step(model, store, inputs, span)?;
                        self.advance(inputs, &l)?;
                        l
                    }
                }
            }
            (_, out, _) => {
                let inputs = self.inputs.as_ref().expect("set above");
                let l = self.forward_step(model, store, inputs, span)?;
                self.advance(inputs, &l)?;
                if graphable && out.is_none() {
                    self.inputs.as_mut().expect("set above").logits = Some(l.f_detach_copy()?);
                }
                l
            }
        };
        self.slot += 1;
        Ok(logits)
    }

    /// The step's inputs from the host's rows: every row's last token and position, the write column.
    fn fill_inputs(&self, inputs: &StepInputs) -> Result<()> {
        let b = self.rows.len() as i64;
        let (ids, positions) = self.row_inputs();
        inputs.ids.shallow_clone().f_copy_(&Tensor::f_from_slice(&ids)?.f_view([b, 1])?)?;
        inputs.positions.shallow_clone().f_copy_(&Tensor::f_from_slice(&positions)?)?;
        inputs.slot.shallow_clone().f_copy_(&Tensor::f_from_slice(&[self.slot])?)?;
        Ok(())
    }

    /// After a step's `logits`, on the device: the inputs of the next step of rows that go on
    /// greedily (each row's argmax, positions and the write column one further; a position kept
    /// inside RoPE's table for the rows no request holds, which count up too).
    fn advance(&self, inputs: &StepInputs, logits: &Tensor) -> Result<()> {
        inputs.ids.shallow_clone().f_copy_(&logits.f_argmax(-1, false)?.f_view([-1, 1])?)?;
        let _ = inputs.positions.shallow_clone().f_add_scalar_(1)?.f_clamp_max_(self.columns - 1)?;
        let _ = inputs.slot.shallow_clone().f_add_scalar_(1)?;
        Ok(())
    }

    /// Every running row's token from the step `flight`; the finished rows leave.
    fn take_tokens(&mut self, flight: InFlight) -> Result<Vec<Token>> {
        let greedy = match flight.ids {
            HostIds::Cpu(t) => Vec::<i64>::try_from(t.f_view([-1])?)?,
            HostIds::Cuda(mut rb) => {
                let v = rb.values()?;
                self.readbacks.push(rb);
                v
            }
        };
        self.tokens_of(Some(greedy), &flight.logits)
    }

    /// Every running row's token from `logits` [rows, vocab] (greedy rows' from `greedy` where the
    /// step took the argmax already); the finished rows leave.
    fn tokens_of(&mut self, greedy: Option<Vec<i64>>, logits: &Tensor) -> Result<Vec<Token>> {
        // Greedy rows in one argmax; each sampled row with its own seed at its own token index.
        let greedy = match greedy {
            Some(g) => Some(g),
            None if self.rows.iter().flatten().any(|r| r.sampling == Sampling::Greedy) => Some(Vec::<i64>::try_from(logits.f_argmax(-1, false)?.f_to_device(Device::Cpu)?)?),
            None => None,
        };
        let mut out = Vec::new();
        for (i, slot_row) in self.rows.iter_mut().enumerate() {
            let Some(r) = slot_row else { continue };
            let id = match (&greedy, r.sampling) {
                (Some(g), Sampling::Greedy) => g[i],
                (_, s) => i64::try_from(s.pick(&logits.f_narrow(0, i as i64, 1)?, r.produced as u64)?.f_get(0)?)?,
            };
            r.produced += 1;
            r.position += 1;
            r.last = id;
            let done = id == r.stop || r.produced >= r.max_new;
            out.push(Token { row: i, id, done });
            if done {
                *slot_row = None;
            }
        }
        Ok(out)
    }

    /// [`Batcher::step`] with a chunk of the oldest newcomer's prompt in the same forward as the
    /// running rows' tokens (`set_mixed_prefill`): every linear and MLP over both at once, so the
    /// weights are read once for the two, where a step and a chunk of its own read them twice (a step
    /// of 32 rows reads 15 GB of weights for 0.5 TFLOP; the chunk's tokens fill that time with
    /// compute). Attention apart: the rows over the running cache as the step attends, the chunk over
    /// its own prompt so far. Eager, each time (the chunk's length and offset vary): no CUDA graph.
    fn mixed_step(&mut self, model: &Qwen2, store: &mut dyn LayerStore) -> Result<Vec<Token>> {
        if self.slot == self.columns {
            self.compact()?;
        }
        let mut p = self.pending.pop_front().ok_or_else(|| ModelError::Input("a mixed step with no newcomer to prefill".into()))?;
        let device = model.embed_tokens.device();
        let kind = model.embed_tokens.kind();
        let b = self.rows.len() as i64;
        let (ids, positions) = self.row_inputs();
        let ids = Tensor::f_from_slice(&ids)?.f_view([b, 1])?.f_to_device(device)?;
        let positions = Tensor::f_from_slice(&positions)?.f_to_device(device)?;
        let slot = Tensor::f_from_slice(&[self.slot])?.f_to_device(device)?;
        let rope = FusedStep::rope(None, &self.table, &positions)?;
        let _ = self.key_valid.shallow_clone().f_index_fill_(1, &slot, 1)?;
        let mask = FusedStep::mask(None, &self.key_valid, kind)?;
        let (n, chunk_mask, chunk_rope) = self.next_chunk(model, &p)?;
        let chunk_ctx = Context::new(&chunk_rope, Some(&chunk_mask));
        let h = model.embed(&ids)?.f_view([b, -1])?;
        let x = Tensor::f_cat(&[h, p.x.f_narrow(1, p.done, n)?.f_view([n, -1])?], 0)?;
        let (k, v) = (&self.k, &self.v);
        let cache = &mut p.cache;
        let x = sweep(store, 0..model.layers.len(), false, x, |i, x| {
            let layer = &model.layers[i];
            let a = &layer.self_attn;
            let xn = layer.input_layernorm.forward(x)?;
            let (q, kk, vv) = (a.q_proj.forward(&xn)?, a.k_proj.forward(&xn)?, a.v_proj.forward(&xn)?);
            let rows = |t: &Tensor, from: i64, len: i64| t.f_narrow(0, from, len);
            let qd = crate::decode::rope_and_write(a, &rows(&q, 0, b)?, &rows(&kk, 0, b)?, &rows(&vv, 0, b)?, &rope, &slot, &k[i], &v[i])?;
            let od = crate::decode::attend_cache(a, &qd, &k[i], &v[i], &mask, None)?.f_view([b, -1])?;
            let oc = a.attend(&rows(&q, b, n)?, &rows(&kk, b, n)?, &rows(&vv, b, n)?, 1, n, &chunk_ctx, Some(&mut cache.layers[i]))?.f_view([n, -1])?;
            let h = x + a.o_proj.forward(&Tensor::f_cat(&[od, oc], 0)?)?;
            Ok(&h + layer.mlp.forward(&layer.post_attention_layernorm.forward(&h)?)?)
        })?;
        let (_, logits) = model.head(&x.f_narrow(0, 0, b)?.f_view([b, 1, -1])?)?;
        self.slot += 1;
        let mut out = self.tokens_of(None, &logits.f_squeeze_dim(1)?)?;
        out.extend(self.chunk_done(model, p, n, &x.f_narrow(0, b + n - 1, 1)?.f_view([1, 1, -1])?)?);
        Ok(out)
    }

    /// Every row's next logits [rows, vocab] from `inputs` (the step's device buffers): its key and
    /// value written at the write column, attention over its valid columns. Reads no host value, so
    /// it can be captured as a CUDA graph.
    /// Attention over the first `span` columns (the rest hold no key a row may attend: [`Batcher::span`]).
    fn forward_step(&self, model: &Qwen2, store: &mut dyn LayerStore, inputs: &StepInputs, span: i64) -> Result<Tensor> {
        let fused = self.fused.as_ref();
        let rope = FusedStep::rope(fused, &self.table, &inputs.positions)?;
        let _ = self.key_valid.shallow_clone().f_index_fill_(1, &inputs.slot, 1)?;
        let mask = FusedStep::mask(fused, &self.key_valid.f_narrow(1, 0, span)?, model.embed_tokens.kind())?;
        let (k, v) = (&self.k, &self.v);
        let h = sweep(store, 0..model.layers.len(), false, model.embed(&inputs.ids)?, |i, h| step_layer(&model.layers[i], h, &rope, &mask, &inputs.slot, &k[i], &v[i], span, fused.map(|f| (f, i))))?;
        let (_, logits) = model.head(&h)?;
        Ok(logits.f_squeeze_dim(1)?)
    }

    /// End the request in `row` now (a client that left): its row is free for the next newcomer.
    pub fn release(&mut self, row: usize) {
        if let Some(r) = self.rows.get_mut(row) {
            *r = None;
        }
        self.pending.retain(|p| p.row != row);
    }

    /// Every row's columns `by` to the right (a newcomer's prompt is longer than the write column:
    /// the write column becomes its length, which fits the cache).
    fn shift(&mut self, by: i64) -> Result<()> {
        let keep = self.slot;
        for t in self.k.iter().chain(&self.v) {
            let moved = t.f_narrow(2, 0, keep)?.f_detach_copy()?;
            t.f_narrow(2, by, keep)?.f_copy_(&moved)?;
        }
        let moved = self.key_valid.f_narrow(1, 0, keep)?.f_detach_copy()?;
        self.key_valid.f_narrow(1, by, keep)?.f_copy_(&moved)?;
        let _ = self.key_valid.f_narrow(1, 0, by)?.f_fill_(0)?;
        for r in self.rows.iter_mut().flatten() {
            r.start += by;
        }
        self.slot += by;
        self.shifts += 1;
        Ok(())
    }

    /// Every column left by the smallest start in use (the write column reached the end).
    fn compact(&mut self) -> Result<()> {
        let by = self.rows.iter().flatten().map(|r| r.start).min().unwrap_or(self.slot);
        if by == 0 {
            return Err(ModelError::Input(format!("the running batch's {} columns are full", self.columns)));
        }
        self.compact_by(by)
    }

    /// Before newcomers of up to `longest` tokens go in: the columns left of every running row's
    /// start and of what the newcomers need dropped, all of them when no row runs and else when at
    /// least a span step ([`LIVE_SPAN_STEP`]; a step attends its live span from column 0, so those
    /// columns were read by every step for nothing: a burst's second wave began where the first ended).
    fn reclaim(&mut self, longest: i64) -> Result<()> {
        if !self.reclaim {
            return Ok(());
        }
        let by = match self.rows.iter().flatten().map(|r| r.start).min() {
            None => self.slot,
            Some(start) => start.min(self.slot - longest).max(0),
        };
        let running = self.rows.iter().any(Option::is_some);
        if by > 0 && (!running || (self.span_step > 0 && by >= self.span_step)) {
            self.compact_by(by)?;
        }
        Ok(())
    }

    /// Every column `by` to the left (the first `by` hold no running row's keys).
    fn compact_by(&mut self, by: i64) -> Result<()> {
        let keep = self.slot - by;
        for t in self.k.iter().chain(&self.v) {
            let moved = t.f_narrow(2, by, keep)?.f_detach_copy()?;
            t.f_narrow(2, 0, keep)?.f_copy_(&moved)?;
        }
        let moved = self.key_valid.f_narrow(1, by, keep)?.f_detach_copy()?;
        self.key_valid.f_narrow(1, 0, keep)?.f_copy_(&moved)?;
        let _ = self.key_valid.f_narrow(1, keep, self.columns - keep)?.f_fill_(0)?;
        for r in self.rows.iter_mut().flatten() {
            r.start -= by;
        }
        self.slot = keep;
        self.compactions += 1;
        Ok(())
    }
}

/// A group's packed prefill with its common prefix shared (`stops` as [`Batcher::set_shared_prefix`]),
/// then again attending to that prefix held, each against the same prefilled whole (the GPU check
/// of the shared paths): the largest gap between their keys and values over the largest value, the
/// first tokens each of the three gave, and the prompt tokens each sharing saved.
pub fn shared_prefix_gap(model: &Qwen2, store: &mut dyn LayerStore, reqs: &[Request], embed_prompt: &dyn Fn(&Tensor) -> Result<Tensor>, stops: &[i64]) -> Result<(f64, [Vec<i64>; 3], [usize; 2])> {
    let whole = prefill_many(model, store, reqs, embed_prompt, true, None)?;
    let shared = prefill_many(model, store, reqs, embed_prompt, true, Some(Share { stops, held: None }))?;
    let again = prefill_many(model, store, reqs, embed_prompt, true, Some(Share { stops, held: shared.hold.as_ref() }))?;
    let mut worst = 0f64;
    for (i, r) in reqs.iter().enumerate() {
        let l = r.prompt.len() as i64;
        let a = whole.cache(i, l)?;
        for b in [shared.cache(i, l)?, again.cache(i, l)?] {
            for (x, y) in a.layers.iter().flatten().zip(b.layers.iter().flatten()) {
                for (p, q) in [(&x.0, &y.0), (&x.1, &y.1)] {
                    let (p, q) = (p.f_to_kind(Kind::Float)?, q.f_to_kind(Kind::Float)?);
                    let gap = f64::try_from((&p - &q).f_abs()?.f_max()?)?;
                    worst = worst.max(gap / f64::try_from(p.f_abs()?.f_max()?)?.max(1e-6));
                }
            }
        }
    }
    Ok((worst, [whole.firsts, shared.firsts, again.firsts], [shared.shared, again.shared]))
}


/// A group's prefill: each request's first token; every layer's keys and values of the forward
/// [rows, kv heads, columns, d]; where each request's are in them (row, first column).
struct Prefilled {
    firsts: Vec<i64>,
    layers: Vec<(Tensor, Tensor)>,
    at: Vec<(i64, i64)>,
    /// Prompt tokens the group did not prefill again (a shared prefix's, once for each but the first,
    /// or a held prefix's for each).
    shared: usize,
    /// Keys and values to hold for later prompts ([`Share::held`]), when sharing.
    hold: Option<HeldPrefix>,
    /// The shared prefix's length (0: none).
    prefix: usize,
}

/// A prompt's keys and values held after its prefill (a group's common prefix, or a prompt's tokens
/// before its first image): a later prompt that begins with the same tokens attends to them instead of
/// prefilling those tokens again. A causal prefix's keys depend on its tokens alone.
pub struct HeldPrefix {
    ids: Vec<i64>,
    /// Every layer's keys and values [1, kv heads, ids, d].
    layers: Vec<(Tensor, Tensor)>,
}

/// How a packed prefill shares a prefix: the ids that end a shareable span, and keys held from before.
#[derive(Clone, Copy)]
struct Share<'a> {
    stops: &'a [i64],
    held: Option<&'a HeldPrefix>,
}

/// The tokens of `held` every one of `prompts` begins with, ended before the first of `stops` and
/// before each prompt's last token; 0 when shorter than [`MIN_SHARED_PREFIX`].
fn held_by(held: &[i64], prompts: &[Vec<i64>], stops: &[i64]) -> usize {
    let mut n = held.iter().take_while(|t| !stops.contains(t)).count();
    for p in prompts {
        n = n.min(p.len().saturating_sub(1)).min(held.iter().zip(p).take_while(|(a, b)| a == b).count());
    }
    if n >= MIN_SHARED_PREFIX { n } else { 0 }
}

/// The prefix every one of `prompts` (two or more) begins with, ended before the first of `stops`
/// and before the shortest prompt's last token; 0 when shorter than [`MIN_SHARED_PREFIX`].
fn common_prefix(prompts: &[Vec<i64>], stops: &[i64]) -> usize {
    match prompts {
        [first, _, ..] => held_by(first, prompts, stops),
        _ => 0,
    }
}

impl Prefilled {
    /// Request `i`'s keys and values (its `l` tokens), as views.
    fn cache(&self, i: usize, l: i64) -> Result<KvCache> {
        let (row, start) = self.at[i];
        let cut = |t: &Tensor| -> Result<Tensor> { Ok(t.f_narrow(0, row, 1)?.f_narrow(2, start, l)?) };
        Ok(KvCache { layers: self.layers.iter().map(|(k, v)| Ok(Some((cut(k)?, cut(v)?)))).collect::<Result<Vec<_>>>()? })
    }
}

/// Several requests through the model in one forward (one alone is a static batch of one): each
/// one's first token (its own sampling, at its own index 0) and its keys and values, cut to its own
/// length. `packed`: the prompts one after another in a single row, each attending within itself
/// (no padding: a group's tokens are its prompts' own); else left-padded to the longest, under a mask.
/// `share` (packed only): the prefix the prompts share with the held keys ([`held_by`]) is not
/// prefilled again, or else the prefix they have in common ([`common_prefix`]) goes through once, as
/// a sequence of its own; each prompt's rest attends to the prefix's keys.
fn prefill_many(model: &Qwen2, store: &mut dyn LayerStore, reqs: &[Request], embed_prompt: &dyn Fn(&Tensor) -> Result<Tensor>, packed: bool, share: Option<Share>) -> Result<Prefilled> {
    let device = model.embed_tokens.device();
    let prompts: Vec<Vec<i64>> = reqs.iter().map(|r| r.prompt.clone()).collect();
    let mut cache = KvCache { layers: (0..model.layers.len()).map(|_| None).collect() };
    let lengths: Vec<i64> = prompts.iter().map(|p| p.len() as i64).collect();
    let longest = lengths.iter().copied().max().unwrap_or(0);
    // Each request's keys and values: (row, first column) in the forward's cache; its last hidden state.
    let (mut shared, mut hold, mut prefix) = (0, None, 0);
    let (at, last) = if packed {
        if let Some(i) = lengths.iter().position(|&l| l == 0) {
            return Err(ModelError::Input(format!("prompt {i} is empty")));
        }
        // The prefix the prompts share: keys held from an earlier prefill (`held` tokens, not
        // prefilled again), or else the group's common prefix prefilled once (`common` tokens).
        let stops = share.map(|s| s.stops);
        let held_prefix = share.and_then(|s| s.held);
        let held = held_prefix.map_or(0, |h| held_by(&h.ids, &prompts, stops.unwrap_or(&[]))) as i64;
        let common = if held > 0 { 0 } else { stops.map_or(0, |stops| common_prefix(&prompts, stops)) as i64 };
        let pre = held.max(common);
        // The packed sequences: the common prefix (when prefilled here), then each prompt's rest
        // after the prefix; each one's keys: the prefix's, then its own tokens'.
        let mut seqs: Vec<&[i64]> = Vec::with_capacity(prompts.len() + 1);
        let mut first_position = Vec::with_capacity(prompts.len() + 1);
        if common > 0 {
            seqs.push(&prompts[0][..common as usize]);
            first_position.push(0);
        }
        for p in &prompts {
            seqs.push(&p[pre as usize..]);
            first_position.push(pre);
        }
        let q_lengths: Vec<i64> = seqs.iter().map(|s| s.len() as i64).collect();
        let ids: Vec<i64> = seqs.concat();
        let total = ids.len() as i64;
        let input = Tensor::f_from_slice(&ids)?.f_view([1, total])?.f_to_device(device)?;
        let positions: Vec<i64> = q_lengths.iter().zip(&first_position).flat_map(|(&l, &p)| p..p + l).collect();
        let positions = Tensor::f_from_slice(&positions)?.f_view([1, total])?.f_to_device(device)?;
        let q_starts: Vec<i64> = q_lengths.iter().scan(0, |s, &l| Some(std::mem::replace(s, *s + l))).collect();
        let skip = usize::from(common > 0);
        // Key positions: the held prefix's [0, held), then the packed tokens' from `held` on.
        let keys = (pre > 0).then(|| -> Result<SharedKeys> {
            let (mut index, mut k_lengths) = (Vec::new(), Vec::new());
            if common > 0 {
                index.extend(0..common);
                k_lengths.push(common);
            }
            for (&start, &l) in q_starts.iter().zip(&q_lengths).skip(skip) {
                index.extend(0..pre);
                index.extend(held + start..held + start + l);
                k_lengths.push(pre + l);
            }
            Ok(SharedKeys { index: Tensor::f_from_slice(&index)?.f_to_device(device)?, lengths: k_lengths })
        });
        let keys = keys.transpose()?;
        shared = if held > 0 { held as usize * prompts.len() } else { common as usize * (prompts.len() - 1) };
        prefix = pre as usize;
        if let Some(h) = held_prefix.filter(|_| held > 0) {
            for (c, (k, v)) in cache.layers.iter_mut().zip(&h.layers) {
                *c = Some((k.f_narrow(2, 0, held)?, v.f_narrow(2, 0, held)?));
            }
        }
        // θ as for the longest prompt alone (dynamic NTK), as the padded batch would have it.
        let rope = Rope::at(&model.cfg, &positions, longest, model.embed_tokens.kind())?;
        let ctx = Context { rope: &rope, mask: None, packed: Some(&q_lengths), shared: keys.as_ref() };
        let x = sweep(store, 0..model.layers.len(), false, embed_prompt(&input)?, |i, h| model.layers[i].forward_cached(h, &ctx, Some(&mut cache.layers[i])))?;
        let ends: Vec<i64> = q_starts.iter().zip(&q_lengths).skip(skip).map(|(s, l)| s + l - 1).collect();
        let last = x.f_index_select(1, &Tensor::f_from_slice(&ends)?.f_to_device(device)?)?.f_transpose(0, 1)?;
        // Each request's keys in the cache: the key packing (the prefix's own first) or the tokens'.
        let k_lengths = keys.as_ref().map_or(q_lengths.clone(), |k| k.lengths.clone());
        let k_starts: Vec<i64> = k_lengths.iter().scan(0, |s, &l| Some(std::mem::replace(s, *s + l))).skip(skip).collect();
        // What to hold for later prompts (sharing on, nothing held matched): the common prefix
        // prefilled here, else the first prompt's shareable span (a later one may begin as it does).
        let shareable = stops.map_or(0, |stops| prompts[0].iter().take_while(|t| !stops.contains(t)).count() as i64);
        if held == 0 && (common > 0 || shareable >= MIN_SHARED_PREFIX as i64) {
            let (from, n) = if common > 0 { (0, common) } else { (k_starts[0], shareable) };
            let ids = &prompts[0][..n as usize];
            let layers = cache.layers.iter().flatten().map(|(k, v)| Ok((k.f_narrow(2, from, n)?.f_contiguous()?.f_detach_copy()?, v.f_narrow(2, from, n)?.f_contiguous()?.f_detach_copy()?))).collect::<Result<Vec<_>>>()?;
            hold = Some(HeldPrefix { ids: ids.to_vec(), layers });
        }
        (k_starts.into_iter().map(|s| (0, s)).collect::<Vec<_>>(), last)
    } else {
        let LeftPadded { input, key_valid, positions } = LeftPadded::new(&prompts, device)?;
        let width = input.size()[1];
        let mask = attention_mask(&key_valid, 0, width)?;
        let rope = Rope::at(&model.cfg, &positions, width, model.embed_tokens.kind())?;
        let ctx = Context::new(&rope, Some(&mask));
        let x = sweep(store, 0..model.layers.len(), false, embed_prompt(&input)?, |i, h| model.layers[i].forward_cached(h, &ctx, Some(&mut cache.layers[i])))?;
        let last = x.f_narrow(1, width - 1, 1)?;
        (lengths.iter().enumerate().map(|(i, l)| (i as i64, width - l)).collect(), last)
    };
    let (_, logits) = model.head(&last)?;
    let logits = logits.f_squeeze_dim(1)?;
    // The greedy requests' first tokens by one argmax and one read; each sampled one by its own draw.
    let greedy = if reqs.iter().any(|r| r.sampling == Sampling::Greedy) { Some(Vec::<i64>::try_from(logits.f_argmax(-1, false)?.f_to_device(Device::Cpu)?)?) } else { None };
    let mut firsts = Vec::with_capacity(reqs.len());
    for (i, r) in reqs.iter().enumerate() {
        firsts.push(match (&greedy, r.sampling) {
            (Some(g), Sampling::Greedy) => g[i],
            (_, s) => i64::try_from(s.pick(&logits.f_narrow(0, i as i64, 1)?, 0)?.f_get(0)?)?,
        });
    }
    let layers = cache
        .layers
        .into_iter()
        .enumerate()
        .map(|(j, kv)| kv.ok_or_else(|| ModelError::Input(format!("the prefill left no cache for layer {j}"))))
        .collect::<Result<Vec<_>>>()?;
    Ok(Prefilled { firsts, layers, at, shared, hold, prefix })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::layer_loop::Resident;
    use crate::test_util::tiny_qwen2 as tiny;
    use std::collections::BTreeMap;


    /// One step of `b`, each token appended to its request's (`row_of`: row -> request) in `got`.
    fn step_into(b: &mut Batcher, model: &Qwen2, row_of: &mut BTreeMap<usize, usize>, got: &mut BTreeMap<usize, Vec<i64>>) {
        for t in b.step(model, &mut Resident).unwrap() {
            got.get_mut(&row_of[&t.row]).unwrap().push(t.id);
            if t.done {
                row_of.remove(&t.row);
            }
        }
    }

    fn alone(model: &Qwen2, r: &Request) -> Vec<i64> {
        tch::no_grad(|| model.generate(std::slice::from_ref(&r.prompt), r.max_new, r.stop, r.sampling)).unwrap().remove(0)
    }

    /// Newcomers reclaim the columns no running row holds: an idle batch starts again from column 0,
    /// and a newcomer beside a row that started a span step or more to the right moves it left; each
    /// text as alone. Off, the write column only grows until the cache is full.
    #[test]
    fn newcomers_reclaim_the_columns_no_row_holds() {
        let model = tiny("qwen2-tiny");
        let req = |prompt: Vec<i64>, max_new| Request { prompt, max_new, stop: -1, sampling: Sampling::Greedy };
        let reqs = [req((1..=20).collect(), 30), req(vec![4, 2], 40), req(vec![9, 8, 7, 6], 12), req(vec![5, 3, 1], 6)];
        for reclaim in [true, false] {
            let mut b = Batcher::new(&model, 2, 96).unwrap();
            b.span_step = 16;
            b.set_reclaim(reclaim);
            let (mut got, mut row_of) = (BTreeMap::new(), BTreeMap::new());
            let mut slots = Vec::new();
            tch::no_grad(|| {
                let mut admit = |b: &mut Batcher, i: usize, got: &mut BTreeMap<usize, Vec<i64>>, row_of: &mut BTreeMap<usize, usize>| {
                    let t = b.admit(&model, &mut Resident, &reqs[i], &|ids| model.embed(ids)).unwrap().unwrap();
                    got.insert(i, vec![t.id]);
                    row_of.insert(t.row, i);
                    slots.push(b.slot);
                };
                // 0 runs alone; 1 joins 25 steps in (its keys far right of column 0); 0 ends; 2 joins
                // beside 1 (the columns left of 1 reclaimed); both end; 3 joins an idle batch.
                admit(&mut b, 0, &mut got, &mut row_of);
                for _ in 0..25 {
                    step_into(&mut b, &model, &mut row_of, &mut got);
                }
                admit(&mut b, 1, &mut got, &mut row_of);
                while row_of.values().any(|&i| i == 0) {
                    step_into(&mut b, &model, &mut row_of, &mut got);
                }
                admit(&mut b, 2, &mut got, &mut row_of);
                while b.running() > 0 {
                    step_into(&mut b, &model, &mut row_of, &mut got);
                }
                admit(&mut b, 3, &mut got, &mut row_of);
                while b.running() > 0 {
                    step_into(&mut b, &model, &mut row_of, &mut got);
                }
            });
            for (i, r) in reqs.iter().enumerate() {
                assert_eq!(got[&i], alone(&model, r), "reclaim {reclaim}: request {i} against alone");
            }
            // 0 writes from 20, 1 joins at 45 (its keys from 43), 2 beside 1 after the 43 columns
            // left of it went, 3 in an idle batch at its own 3.
            if reclaim {
                assert_eq!((slots[0], slots[1], slots[3]), (20, 45, 3), "write columns {slots:?}");
                assert!(slots[2] < 16, "2 joined beside 1 after the columns left of it went: {slots:?}");
            } else {
                assert!(slots.windows(2).all(|w| w[1] >= w[0]), "without reclaiming the write column only grows: {slots:?}");
            }
        }
    }

    /// Requests arriving while others run, of other lengths and sampling, one longer than the write
    /// column (the columns move right), enough tokens that the cache fills (they move left), one
    /// client leaving early: each gets the text it gets alone (the one that left, its prefix), and a
    /// freed row takes the next newcomer.
    #[test]
    fn each_request_gets_its_text_alone_while_others_come_and_go() {
        let sampled = |seed| Sampling::Sample { temperature: 0.8, top_k: Some(20), top_p: Some(0.9), seed };
        use crate::decode::Decode;
        // The fused step (decode = fused) too: each request's text alone by the plain loop.
        // The last: the step attending its live columns rounded to 16 (of 48), not to 256 (all of them here).
        for (name, decode, span_step) in [("qwen2-tiny", Decode::Plain, LIVE_SPAN_STEP), ("qwen2-tiny-tied", Decode::Plain, LIVE_SPAN_STEP), ("qwen2-tiny", Decode::Fused, LIVE_SPAN_STEP), ("qwen2-tiny", Decode::Plain, 16)] {
            let mut model = tiny(name);
            model.decode = decode;
            let reqs = [
                Request { prompt: vec![5, 9, 13, 2, 7, 30, 4], max_new: 20, stop: -1, sampling: Sampling::Greedy },
                Request { prompt: vec![11, 3], max_new: 15, stop: -1, sampling: sampled(7) },
                Request { prompt: (1..=21).collect(), max_new: 25, stop: 11, sampling: Sampling::Greedy },
                Request { prompt: vec![8, 8, 1, 40], max_new: 30, stop: -1, sampling: sampled(3) },
                Request { prompt: vec![17, 4, 99], max_new: 30, stop: -1, sampling: Sampling::Greedy },
                Request { prompt: vec![2, 3, 5, 7, 11, 13], max_new: 12, stop: -1, sampling: sampled(9) },
            ];
            // 3 rows, 48 columns: 6 requests of up to 46 tokens each through 48 columns.
            let mut b = Batcher::new(&model, 3, 48).unwrap();
            b.span_step = span_step;
            let mut got: BTreeMap<usize, Vec<i64>> = BTreeMap::new();
            let mut row_of: BTreeMap<usize, usize> = BTreeMap::new();
            let (mut next, mut steps, mut left) = (0, 0, None);
            let mut spans = std::collections::BTreeSet::new();
            tch::no_grad(|| loop {
                // Newcomers join at token boundaries: one now and then, while there is room.
                if next < reqs.len() && b.has_room() && (steps % 3 == 0 || next == 0) {
                    let t = b.admit(&model, &mut Resident, &reqs[next], &|ids| model.embed(ids)).unwrap().expect("room");
                    got.entry(next).or_default().push(t.id);
                    if !t.done {
                        row_of.insert(t.row, next);
                    }
                    next += 1;
                    continue;
                }
                // The client of request 4 leaves after 5 tokens.
                if let Some((&row, _)) = row_of.iter().find(|(_, &r)| r == 4 && got[&4].len() == 5) {
                    b.release(row);
                    row_of.remove(&row);
                    left = Some(4);
                }
                if b.running() == 0 && next == reqs.len() {
                    break;
                }
                spans.insert(b.span(3));
                step_into(&mut b, &model, &mut row_of, &mut got);
                steps += 1;
            });
            assert_eq!(spans.len() > 1, span_step == 16, "{name} {decode}: spans attended {spans:?}");
            assert!(b.shifts > 0 && b.compactions > 0, "{name}: the columns never moved (shifts {}, compactions {}): the test does not reach that code", b.shifts, b.compactions);
            assert_eq!(b.fused.is_some(), decode == Decode::Fused, "{name} {decode}: the fused step");
            model.decode = Decode::Plain;
            for (i, r) in reqs.iter().enumerate() {
                let want = alone(&model, r);
                if left == Some(i) {
                    assert_eq!(got[&i], want[..5].to_vec(), "{name} {decode}: request {i} (left after 5 tokens)");
                } else {
                    assert_eq!(got[&i], want, "{name} {decode}: request {i} in the running batch against alone");
                }
            }
        }
    }

    /// A step in two halves (`launch`, then `collect`, as a server overlaps its streaming with the
    /// card's step): every request its text alone; a row released between the halves gets no token;
    /// joining or stepping again while a step is in flight is refused.
    #[test]
    fn launch_and_collect_give_each_request_its_text_alone() {
        let model = tiny("qwen2-tiny");
        let reqs = [
            Request { prompt: vec![5, 9, 13, 2, 7], max_new: 12, stop: -1, sampling: Sampling::Greedy },
            Request { prompt: vec![11, 3], max_new: 9, stop: -1, sampling: Sampling::Greedy },
            Request { prompt: (1..=9).collect(), max_new: 14, stop: -1, sampling: Sampling::Greedy },
        ];
        let mut b = Batcher::new(&model, 3, 48).unwrap();
        let mut got: BTreeMap<usize, Vec<i64>> = BTreeMap::new();
        let mut row_of: BTreeMap<usize, usize> = BTreeMap::new();
        tch::no_grad(|| {
            assert_eq!(b.prepare(&model, &mut Resident).unwrap(), 0, "no graphs to capture off CUDA");
            for (i, t) in b.admit_many(&model, &mut Resident, &reqs, &|ids| model.embed(ids)).unwrap().into_iter().enumerate() {
                got.entry(i).or_default().push(t.id);
                row_of.insert(t.row, i);
            }
            assert!(b.prepare(&model, &mut Resident).unwrap_err().to_string().contains("before any request joins"));
            let mut steps = 0;
            while b.launch(&model, &mut Resident).unwrap() {
                if steps == 0 {
                    assert!(b.step(&model, &mut Resident).unwrap_err().to_string().contains("in flight"));
                    assert!(b.admit(&model, &mut Resident, &reqs[0], &|ids| model.embed(ids)).unwrap_err().to_string().contains("in flight"));
                }
                // Request 1's client leaves after its 4th token, while the 5th is being computed.
                if let Some((&row, _)) = row_of.iter().find(|(_, &r)| r == 1 && got[&1].len() == 4) {
                    b.release(row);
                    row_of.remove(&row);
                }
                for t in b.collect().unwrap() {
                    let r = row_of[&t.row];
                    got.get_mut(&r).unwrap().push(t.id);
                    if t.done {
                        row_of.remove(&t.row);
                    }
                }
                steps += 1;
            }
            assert!(b.collect().unwrap().is_empty(), "nothing in flight after the last collect");
        });
        for (i, r) in reqs.iter().enumerate() {
            let want = alone(&model, r);
            let want = if i == 1 { want[..4].to_vec() } else { want };
            assert_eq!(got[&i], want, "request {i}");
        }
    }

    /// Chained steps (a step launched behind the one in flight, from the inputs it left on the
    /// device): requests coming and going, a client leaving while a step for it is in flight, a
    /// sampled newcomer (no chaining while it runs), the columns filling (they move left, from the
    /// host): each request gets its text alone.
    #[test]
    fn chained_steps_give_each_request_its_text_alone() {
        let model = tiny("qwen2-tiny");
        let greedy = |prompt: Vec<i64>, max_new| Request { prompt, max_new, stop: -1, sampling: Sampling::Greedy };
        let sampled = Sampling::Sample { temperature: 0.8, top_k: Some(20), top_p: Some(0.9), seed: 7 };
        let reqs = vec![
            greedy(vec![5, 9, 13, 2, 7], 12),
            greedy(vec![11, 3], 9),
            greedy((1..=9).collect(), 30),
            greedy(vec![4, 4, 8, 1, 6, 2, 9], 25),
            Request { prompt: vec![3, 1, 4], max_new: 6, stop: -1, sampling: sampled },
            greedy(vec![2, 7, 1, 8], 28),
        ];
        let mut b = Batcher::new(&model, 3, 48).unwrap();
        let mut got: BTreeMap<usize, Vec<i64>> = BTreeMap::new();
        let mut row_of: BTreeMap<usize, usize> = BTreeMap::new();
        let (mut next, mut chained, mut refused) = (0, 0, 0);
        let collect = |b: &mut Batcher, got: &mut BTreeMap<usize, Vec<i64>>, row_of: &mut BTreeMap<usize, usize>| {
            for t in b.collect().unwrap() {
                let r = row_of[&t.row];
                got.get_mut(&r).unwrap().push(t.id);
                if t.done {
                    row_of.remove(&t.row);
                }
                // Request 1's client leaves after its 4th token (a step for it may be in flight).
                if r == 1 && got[&1].len() == 4 && !t.done {
                    b.release(t.row);
                    row_of.remove(&t.row);
                }
            }
        };
        tch::no_grad(|| {
            loop {
                if b.free_rows() > 0 && next < reqs.len() {
                    assert!(b.in_flight() == 0 || b.admit(&model, &mut Resident, &reqs[next], &|ids| model.embed(ids)).unwrap_err().to_string().contains("in flight"));
                    while b.in_flight() > 0 {
                        collect(&mut b, &mut got, &mut row_of);
                    }
                    while b.free_rows() > 0 && next < reqs.len() {
                        let t = b.admit(&model, &mut Resident, &reqs[next], &|ids| model.embed(ids)).unwrap().unwrap();
                        got.insert(next, vec![t.id]);
                        row_of.insert(t.row, next);
                        next += 1;
                    }
                }
                if b.in_flight() == 0 && !b.launch(&model, &mut Resident).unwrap() {
                    break;
                }
                if b.can_chain() {
                    assert!(b.launch(&model, &mut Resident).unwrap());
                    chained += 1;
                } else if b.in_flight() == 1 && row_of.values().any(|&r| r == 4) {
                    assert!(b.launch(&model, &mut Resident).unwrap_err().to_string().contains("cannot be chained"));
                    refused += 1;
                }
                collect(&mut b, &mut got, &mut row_of);
            }
        });
        assert!(chained > 20 && refused > 0, "chained {chained} steps, refused {refused}");
        assert!(b.compactions > 0, "the columns filled and moved left");
        for (i, r) in reqs.iter().enumerate() {
            let want = alone(&model, r);
            let want = if i == 1 { want[..4].to_vec() } else { want };
            assert_eq!(got[&i], want, "request {i}");
        }
    }

    /// Group admission (`admit_many`: the newcomers prefilled in one left-padded forward): every
    /// request gets its text alone, greedy and seeded, one ending at its first token; only as many as
    /// there are free rows join, the rest later, as rows free up; on the fused step too.
    #[test]
    fn a_group_admitted_together_gets_each_request_its_text_alone() {
        use crate::decode::Decode;
        let sampled = |seed| Sampling::Sample { temperature: 0.8, top_k: Some(20), top_p: Some(0.9), seed };
        let reqs = [
            Request { prompt: vec![5, 9, 13, 2, 7, 30, 4], max_new: 14, stop: -1, sampling: Sampling::Greedy },
            Request { prompt: vec![11, 3], max_new: 9, stop: -1, sampling: sampled(7) },
            Request { prompt: vec![17, 4, 99], max_new: 1, stop: -1, sampling: Sampling::Greedy },
            Request { prompt: (1..=21).collect(), max_new: 12, stop: -1, sampling: Sampling::Greedy },
            Request { prompt: vec![8, 8, 1, 40], max_new: 16, stop: -1, sampling: sampled(3) },
            Request { prompt: vec![2, 3, 5, 7, 11, 13], max_new: 10, stop: -1, sampling: Sampling::Greedy },
        ];
        // With a shared prefix: every prompt after the same 20 tokens, which each group prefills once.
        let prefix: Vec<i64> = (0..20).map(|t| (t * 7 + 3) % 100).collect();
        let with_prefix: Vec<Request> = reqs.iter().map(|r| Request { prompt: [prefix.as_slice(), &r.prompt].concat(), ..r.clone() }).collect();
        for (decode, packed, share) in [(Decode::Static, true, false), (Decode::Fused, true, false), (Decode::Static, false, false), (Decode::Static, true, true), (Decode::Fused, true, true)] {
            let reqs = if share { &with_prefix[..] } else { &reqs[..] };
            let mut model = tiny("qwen2-tiny");
            model.decode = decode;
            let mut b = Batcher::new(&model, 3, if share { 64 } else { 48 }).unwrap();
            b.set_packed_prefill(packed);
            b.set_shared_prefix(share.then(Vec::new));
            let decode = format!("{decode} (packed prefill {packed}, shared prefix {share})");
            let mut got: BTreeMap<usize, Vec<i64>> = BTreeMap::new();
            let mut row_of: BTreeMap<usize, usize> = BTreeMap::new();
            let (mut next, mut groups) = (0, Vec::new());
            tch::no_grad(|| loop {
                if next < reqs.len() && b.has_room() {
                    let joined = b.admit_many(&model, &mut Resident, &reqs[next..], &|ids| model.embed(ids)).unwrap();
                    assert!(!joined.is_empty());
                    groups.push(joined.len());
                    for (k, t) in joined.into_iter().enumerate() {
                        got.entry(next + k).or_default().push(t.id);
                        if !t.done {
                            row_of.insert(t.row, next + k);
                        }
                    }
                    next = got.len();
                }
                if b.running() == 0 && next == reqs.len() {
                    break;
                }
                step_into(&mut b, &model, &mut row_of, &mut got);
            });
            assert_eq!(groups[0], 3, "{decode}: the first group fills the 3 free rows: {groups:?}");
            assert!(groups.len() >= 2, "{decode}: the rest join later: {groups:?}");
            // The first group of 3 shares the prefix's 20 tokens (later ones may join alone).
            assert!(if share { b.shared_tokens >= 40 } else { b.shared_tokens == 0 }, "{decode}: {} prompt tokens shared", b.shared_tokens);
            model.decode = Decode::Plain;
            for (i, r) in reqs.iter().enumerate() {
                assert_eq!(got[&i], alone(&model, r), "{decode}: request {i} admitted in a group against alone");
            }
        }
    }

    /// A group installed by one gather and scatter per layer leaves the batch's keys, values, masks
    /// and rows as installing it request by request does (a row already running, the columns moving
    /// right for the longest newcomer, one newcomer ending at its first token).
    #[test]
    fn a_group_installed_at_once_is_the_group_installed_one_by_one() {
        let model = tiny("qwen2-tiny");
        let req = |prompt: Vec<i64>, max_new| Request { prompt, max_new, stop: -1, sampling: Sampling::Greedy };
        let group = [req(vec![5, 9, 13, 2, 7, 30, 4], 6), req(vec![17, 4, 99], 1), req((1..=21).collect(), 4), req(vec![11, 3], 5)];
        let run = |each: bool| {
            let mut b = Batcher::new(&model, 4, 48).unwrap();
            b.set_install_each(each);
            tch::no_grad(|| {
                b.admit(&model, &mut Resident, &req(vec![8, 1, 6], 9), &|ids| model.embed(ids)).unwrap().unwrap();
                b.step(&model, &mut Resident).unwrap();
                let joined = b.admit_many(&model, &mut Resident, &group, &|ids| model.embed(ids)).unwrap();
                assert_eq!(joined.len(), 3, "three free rows: the last waits");
                (joined, b.k.iter().chain(&b.v).map(|t| t.copy()).collect::<Vec<_>>(), b.key_valid.copy(), b.slot, b.rows.iter().map(|r| r.as_ref().map(|r| (r.start, r.position, r.last))).collect::<Vec<_>>(), b.shifts)
            })
        };
        let (at_once, one_by_one) = (run(false), run(true));
        assert_eq!(at_once.0, one_by_one.0, "first tokens");
        assert!(at_once.2.equal(&one_by_one.2), "key masks");
        // Where a row may attend (what is left in the other columns by the moves differs).
        let valid = at_once.2.view([4, 1, -1, 1]);
        for (i, (a, b)) in at_once.1.iter().zip(&one_by_one.1).enumerate() {
            assert!(a.masked_fill(&valid.logical_not(), 0.0).equal(&b.masked_fill(&valid.logical_not(), 0.0)), "cache tensor {i}");
        }
        assert_eq!((at_once.3, &at_once.4), (one_by_one.3, &one_by_one.4), "write column and rows");
        assert_eq!((at_once.5, one_by_one.5), (2, 3), "one move right for the group, one per longer newcomer one by one");
    }

    /// A group's prompts packed into one row give each the keys, values and first-token logits of
    /// the left-padded batch (within f32 rounding); packed lengths that are not the row's are an error.
    #[test]
    fn a_packed_prefill_is_the_padded_one_without_its_padding() {
        let model = tiny("qwen2-tiny");
        let reqs: Vec<Request> = [vec![5i64, 9, 13, 2, 7, 30, 4], vec![11, 3], (1..=21).collect()]
            .into_iter()
            .map(|prompt| Request { prompt, max_new: 4, stop: -1, sampling: Sampling::Greedy })
            .collect();
        let packed = tch::no_grad(|| prefill_many(&model, &mut Resident, &reqs, &|ids| model.embed(ids), true, None)).unwrap();
        let padded = tch::no_grad(|| prefill_many(&model, &mut Resident, &reqs, &|ids| model.embed(ids), false, None)).unwrap();
        assert_eq!(packed.firsts, padded.firsts, "first tokens");
        let caches = |p: &Prefilled| -> Vec<KvCache> { reqs.iter().enumerate().map(|(i, r)| p.cache(i, r.prompt.len() as i64).unwrap()).collect() };
        let (cp, cl) = (caches(&packed), caches(&padded));
        for (i, (p, l)) in cp.iter().zip(&cl).enumerate() {
            for (j, (a, b)) in p.layers.iter().zip(&l.layers).enumerate() {
                let ((ka, va), (kb, vb)) = (a.as_ref().unwrap(), b.as_ref().unwrap());
                assert_eq!(ka.size(), vec![1, model.cfg.kv_heads(), reqs[i].prompt.len() as i64, model.cfg.head_dim()]);
                for (x, y) in [(ka, kb), (va, vb)] {
                    let gap = f64::try_from((x - y).abs().max()).unwrap();
                    assert!(gap < 1e-5, "request {i} layer {j}: packed against padded {gap}");
                }
            }
        }
        let rope = Rope::new(&model.cfg, 5, Kind::Float, Device::Cpu).unwrap();
        let x = model.embed(&Tensor::from_slice(&[1i64, 2, 3, 4, 5]).view([1, 5])).unwrap();
        let ctx = Context { rope: &rope, mask: None, packed: Some(&[2, 2]), shared: None };
        let e = tch::no_grad(|| model.layers[0].forward_cached(&x, &ctx, None)).unwrap_err().to_string();
        assert!(e.contains("packed sequences") && e.contains("[2, 2]"), "{e}");
    }

    /// A group's common prefix prefilled once, and a prefix held from an earlier prefill (the
    /// group's, or a prompt's alone), give each request the keys, values and first token of its
    /// whole prompt prefilled (within f32 rounding), its keys at the same place in the cache; the
    /// prefix ends before a stop id, before the shortest prompt's last token, and is not shared
    /// below [`MIN_SHARED_PREFIX`] tokens.
    #[test]
    fn a_shared_prefix_prefilled_once_gives_each_prompt_its_own_keys() {
        let model = tiny("qwen2-tiny");
        let prefix: Vec<i64> = (0..24).map(|t| t * 3 + 1).collect();
        let reqs: Vec<Request> = [vec![5i64, 9, 13, 2, 7, 30, 4], vec![11], (1..=21).collect(), vec![40, 3]]
            .into_iter()
            .map(|rest| Request { prompt: [prefix.as_slice(), &rest].concat(), max_new: 4, stop: -1, sampling: Sampling::Greedy })
            .collect();
        let prefill = |reqs: &[Request], share: Option<Share>| tch::no_grad(|| prefill_many(&model, &mut Resident, reqs, &|ids| model.embed(ids), true, share)).unwrap();
        // Each request's keys and values and its first token as the whole prompts' prefill gave them.
        let same = |reqs: &[Request], a: &Prefilled, b: &Prefilled, what: &str| {
            assert_eq!(a.firsts, b.firsts, "{what}: first tokens");
            for (i, r) in reqs.iter().enumerate() {
                let l = r.prompt.len() as i64;
                let (a, b) = (a.cache(i, l).unwrap(), b.cache(i, l).unwrap());
                for (j, (x, y)) in a.layers.iter().zip(&b.layers).enumerate() {
                    let ((kx, vx), (ky, vy)) = (x.as_ref().unwrap(), y.as_ref().unwrap());
                    for (p, q) in [(kx, ky), (vx, vy)] {
                        assert_eq!(p.size(), q.size());
                        let gap = f64::try_from((p - q).abs().max()).unwrap();
                        assert!(gap < 1e-5, "{what}: request {i} layer {j}: shared against whole {gap}");
                    }
                }
            }
        };
        let on = |held| Some(Share { stops: &[], held });
        let (whole, shared) = (prefill(&reqs, None), prefill(&reqs, on(None)));
        assert_eq!((whole.shared, shared.shared, shared.prefix), (0, 24 * 3, 24), "prompt tokens not prefilled again");
        same(&reqs, &whole, &shared, "the group's common prefix");
        // The common prefix is held: later prompts beginning with it, alone or in a group, attend to
        // its keys and prefill none of its tokens (and nothing new is held).
        let held = shared.hold.as_ref().expect("the common prefix held");
        assert_eq!(held.ids, prefix);
        let later: Vec<Request> = [vec![61i64, 2, 2, 9], vec![7; 12], vec![3]].into_iter().map(|rest| Request { prompt: [prefix.as_slice(), &rest].concat(), ..reqs[0].clone() }).collect();
        for n in [1, 3] {
            let (whole, again) = (prefill(&later[..n], None), prefill(&later[..n], on(Some(held))));
            assert_eq!((again.shared, again.prefix, again.hold.is_none()), (24 * n, 24, true), "{n} later prompts");
            same(&later[..n], &whole, &again, "a held prefix");
        }
        // A prompt alone is held whole; the next one that begins as it does shares that much of it.
        let first = prefill(&later[..1], on(None));
        let held = first.hold.as_ref().expect("the prompt alone held");
        assert_eq!((first.shared, held.ids.as_slice()), (0, later[0].prompt.as_slice()));
        let next = [Request { prompt: [&later[0].prompt[..26], &[5, 5, 5]].concat(), ..reqs[0].clone() }];
        let again = prefill(&next, on(Some(held)));
        assert_eq!((again.shared, again.prefix), (26, 26));
        same(&next, &prefill(&next, None), &again, "a prompt held whole");
        let prompts: Vec<Vec<i64>> = reqs.iter().map(|r| r.prompt.clone()).collect();
        assert_eq!(common_prefix(&prompts, &[]), 24);
        assert_eq!(common_prefix(&prompts, &[prefix[20]]), 20, "ends before a stop id");
        assert_eq!(common_prefix(&prompts, &[prefix[10]]), 0, "10 tokens are too few to share");
        assert_eq!(common_prefix(&prompts[..1], &[]), 0, "one prompt shares nothing");
        let short = [prompts[0].clone(), prefix.clone()];
        assert_eq!(common_prefix(&short, &[]), 23, "a prompt that is the prefix keeps its last token");
    }

    /// Chunked prefill (`admit_chunked`, 4 prompt tokens a step): newcomers of 2 to 21 tokens join
    /// while others run, greedy and seeded, one leaving while its prompt is still being prefilled;
    /// every other request gets the text it gets alone, and the running rows gain a token at every
    /// step a prefill chunk runs.
    #[test]
    fn chunked_prefill_gives_each_request_its_text_alone() {
        let sampled = |seed| Sampling::Sample { temperature: 0.8, top_k: Some(20), top_p: Some(0.9), seed };
        let mut model = tiny("qwen2-tiny");
        let reqs = [
            Request { prompt: vec![5, 9, 13, 2, 7, 30, 4], max_new: 20, stop: -1, sampling: Sampling::Greedy },
            Request { prompt: vec![11, 3], max_new: 15, stop: -1, sampling: sampled(7) },
            Request { prompt: (1..=21).collect(), max_new: 12, stop: -1, sampling: Sampling::Greedy },
            Request { prompt: (40..58).collect(), max_new: 10, stop: -1, sampling: Sampling::Greedy },
            Request { prompt: vec![8, 8, 1, 40, 3, 3, 9, 12, 2], max_new: 18, stop: -1, sampling: sampled(3) },
        ];
        let want: Vec<Vec<i64>> = reqs.iter().map(|r| alone(&model, r)).collect();
        // Each chunk after the running rows' step in a forward of its own, and in the same forward
        // (between the fused step's, as `ogd serve` runs them, too).
        use crate::decode::Decode;
        for (mixed, decode) in [(false, Decode::Plain), (true, Decode::Plain), (true, Decode::Fused)] {
            model.decode = decode;
            let mixed = format!("{mixed} ({decode})");
            let mut b = Batcher::new(&model, 3, 64).unwrap();
            b.set_prefill_chunk(4);
            b.set_mixed_prefill(mixed.starts_with("true"));
            let mut got: BTreeMap<usize, Vec<i64>> = BTreeMap::new();
            let mut row_of: BTreeMap<usize, usize> = BTreeMap::new();
            let (mut next, mut steps, mut flowed, mut left_at) = (0, 0, 0, None);
            tch::no_grad(|| loop {
                if next < reqs.len() && b.has_room() && steps % 2 == 0 {
                    let row = b.admit_chunked(&reqs[next], &|ids| model.embed(ids)).unwrap().expect("room");
                    row_of.insert(row, next);
                    got.entry(next).or_default();
                    if next == 3 {
                        left_at = Some(steps + 2);
                    }
                    next += 1;
                }
                // Request 3's client leaves two steps after joining, its 18-token prompt not yet through.
                if left_at == Some(steps) {
                    let (&row, _) = row_of.iter().find(|(_, &r)| r == 3).expect("request 3 holds a row");
                    assert!(got[&3].is_empty() && b.pending.iter().any(|p| p.row == row), "request 3 is still being prefilled");
                    b.release(row);
                    row_of.remove(&row);
                }
                if b.running() == 0 && next == reqs.len() {
                    break;
                }
                let before: usize = got.values().map(|g| g.len()).sum();
                let prefilling: Vec<usize> = b.pending.iter().map(|p| p.row).collect();
                let tokens = b.step(&model, &mut Resident).unwrap();
                // A running row's token in a step that also ran a prefill chunk.
                if !prefilling.is_empty() && tokens.iter().any(|t| !prefilling.contains(&t.row)) {
                    flowed += 1;
                }
                for t in tokens {
                    let r = row_of[&t.row];
                    got.get_mut(&r).unwrap().push(t.id);
                    if t.done {
                        row_of.remove(&t.row);
                    }
                }
                assert!(got.values().map(|g| g.len()).sum::<usize>() >= before);
                steps += 1;
            });
            assert!(flowed > 0, "mixed {mixed}: no step both decoded and prefilled");
            assert!(left_at.is_some_and(|s| s < steps), "request 3 never left");
            for i in 0..reqs.len() {
                if i == 3 {
                    assert!(got[&3].is_empty(), "the request that left mid-prefill got {:?}", got[&3]);
                    continue;
                }
                assert_eq!(got[&i], want[i], "mixed {mixed}: request {i} with chunked prefill against alone");
            }
        }
    }

    /// A request that cannot fit the cache is refused before it takes a row; a full batch says so.
    #[test]
    fn what_does_not_fit_is_refused() {
        let model = tiny("qwen2-tiny");
        let mut b = Batcher::new(&model, 1, 16).unwrap();
        let long = Request { prompt: vec![3; 10], max_new: 7, stop: -1, sampling: Sampling::Greedy };
        let err = tch::no_grad(|| b.admit(&model, &mut Resident, &long, &|ids| model.embed(ids))).unwrap_err().to_string();
        assert!(err.contains("do not fit") && err.contains("16 columns"), "{err}");
        let ok = Request { max_new: 6, ..long };
        assert!(tch::no_grad(|| b.admit(&model, &mut Resident, &ok, &|ids| model.embed(ids))).unwrap().is_some());
        assert!(!b.has_room());
        assert!(tch::no_grad(|| b.admit(&model, &mut Resident, &ok, &|ids| model.embed(ids))).unwrap().is_none(), "no free row: None, not an error");
        assert!(Batcher::new(&model, 0, 16).is_err());
    }
}
