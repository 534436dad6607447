//! The step loop shared by the training stages (sft, distill, train-decoder; each a [`Stage`]): a
//! deterministic, resumable data order, gradient accumulation up to the global batch, clipping,
//! AdamW over a flat f32 buffer, the learning-rate schedule, held-out evaluation, JSON-lines metrics,
//! a progress bar, and atomic checkpoints that a restarted run picks up where it stopped.

pub mod cache;
pub mod decoder;
pub mod eval;
mod metrics;
pub mod schedule;
pub mod setup;
pub mod predict;
pub mod reason;
pub mod student;

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use anyhow::{ensure, Context};
use indicatif::{ProgressBar, ProgressStyle};
use ogd_checkpoints::run::{BaseFingerprint, Retention, RunCheckpoints};
use ogd_data::loader::Loader;
use ogd_data::teacher_cache::TeacherCache;
use ogd_parallel::data_parallel::DataParallel;
use serde::{Deserialize, Serialize};

use crate::config::{DistillJob, TrainMode};
use crate::logging::RunLog;
use ogd_ops::phases::phase;
use ogd_parallel::optimizer::FlatAdamW;
use schedule::lr_at;
use student::{make_item, Item, Student};

/// Where a run stands; saved with every checkpoint.
#[derive(Debug, Clone, Serialize, Deserialize, Default)]
pub struct TrainState {
    /// Optimizer steps done.
    pub step: u64,
    pub epoch: u64,
    /// Samples of this epoch's order already consumed.
    pub cursor: usize,
    /// The stage's held-out report before training (greedy agreement; RFS and ADE).
    #[serde(default)]
    pub before: serde_json::Map<String, serde_json::Value>,
    /// CPU threads the run computed with (`run.threads`); a resume with another count is warned of.
    #[serde(default)]
    pub threads: Option<usize>,
    /// Ranks the run had when saved. Nothing saved depends on it (the optimizer state is whole on
    /// rank 0, the data order is of global batches, random draws are keyed by seed, step and sample),
    /// so a run resumes on any number of ranks; it is recorded to say so when it changes.
    #[serde(default)]
    pub world_size: Option<usize>,
}

/// Fix the CPU thread count for tensor math: `run.threads`, else torch's default shared among the
/// ranks on this machine. Setting it also turns off MKL's dynamic thread choice, so the order of
/// float sums, and with it every result, is the same in a run and in its resume. `run.deterministic`
/// does the same for the GPU's kernels, and `run.attention` picks attention's (both set here, before
/// the first CUDA op of every stage).
pub fn pin_threads(run: &crate::config::RunConfig, local_ranks: usize) -> usize {
    let n = run.threads.unwrap_or_else(|| (tch::get_num_threads().max(1) as usize / local_ranks.max(1)).max(1));
    tch::set_num_threads(n as i32);
    if run.deterministic {
        match ogd_ops::memory::set_deterministic(true) {
            Ok(()) => tracing::info!("run.deterministic: libtorch's deterministic algorithms on"),
            Err(e) => tracing::warn!("run.deterministic: {e}"),
        }
    }
    ogd_models::nn::set_fused_rms_norm(crate::config::norm_kernel(run.fused_norm, run.deterministic));
    ogd_models::nn::set_fused_swiglu(run.fused_swiglu);
    ogd_models::intern_vit::set_vision_attention(Some(run.vision_attention));
    match run.attention.apply() {
        Ok(()) if run.attention != ogd_ops::memory::Attention::Auto => tracing::info!("run.attention = {:?}", run.attention.name()),
        Ok(()) => {}
        Err(e) => tracing::warn!("run.attention: {e}"),
    }
    n
}

/// A permutation of 0..n for `epoch`, from the run seed (SplitMix64 + Fisher-Yates): every run and
/// every resume sees the same order.
pub fn epoch_order(n: usize, seed: u64, epoch: u64) -> Vec<usize> {
    let mut s = seed ^ epoch.wrapping_mul(0x9e37_79b9_7f4a_7c15);
    let mut next = || {
        s = s.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = s;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    };
    let mut v: Vec<usize> = (0..n).collect();
    for i in (1..n).rev() {
        v.swap(i, (next() % (i as u64 + 1)) as usize);
    }
    v
}

/// Test hook: `OGD_FAULT=<point>:<n>` ends the process abruptly (no destructors, like a kill) once
/// `point` has been reached `n` times, so the tests can check what a killed run leaves and resumes;
/// with `OGD_FAULT_RANK=r`, only on rank r (RANK, as `ogd launch` sets it).
pub fn fault_point(point: &str, count: u64) {
    // Read once: this is called every step.
    static SPEC: std::sync::OnceLock<Option<String>> = std::sync::OnceLock::new();
    let spec = SPEC.get_or_init(|| {
        let only = std::env::var("OGD_FAULT_RANK").ok();
        let here = std::env::var("RANK").ok().or_else(|| std::env::var("OMPI_COMM_WORLD_RANK").ok());
        if only.is_some() && only != here {
            return None;
        }
        std::env::var("OGD_FAULT").ok()
    });
    if let Some(spec) = spec {
        if spec.split_once(':').is_some_and(|(p, n)| p == point && n.parse() == Ok(count)) {
            eprintln!("OGD_FAULT: stopping at {point} {count}");
            std::process::exit(86);
        }
    }
}

fn write_json(path: &Path, v: &impl Serialize) -> anyhow::Result<()> {
    std::fs::write(path, serde_json::to_string_pretty(v)?).with_context(|| format!("writing {}", path.display()))
}

/// At most one checkpoint being written in the background: a save holds the step loop only for the
/// stage's small files and the copy of the optimizer state to host memory, not for the disk.
#[derive(Default)]
struct CheckpointWriter(Option<std::thread::JoinHandle<anyhow::Result<PathBuf>>>);

impl CheckpointWriter {
    /// Wait for the save in flight, if any: its folder, or its error.
    fn wait(&mut self) -> anyhow::Result<Option<PathBuf>> {
        match self.0.take() {
            None => Ok(None),
            Some(h) => h.join().map_err(|_| anyhow::anyhow!("the checkpoint writer thread panicked"))?.map(Some),
        }
    }
}

/// Save the stage + optimizer + state + job as the checkpoint of this step in `run_dir/checkpoints/`
/// (`ogd_checkpoints::run`: checksummed, fsynced, renamed into place, `latest` moved last, old ones
/// pruned), so a kill at any moment leaves every earlier checkpoint whole. The optimizer state, the
/// large part, is written by `writer`'s thread while training goes on.
///
/// Every rank calls it (a partitioned optimizer state is gathered); only `main` writes, and returns
/// whether it did. Training is blocked for the previous write still in flight, the host copy of the
/// optimizer state and the stage's own files: logged as `blocked_s`.
fn save_checkpoint(run_dir: &Path, run: &crate::config::RunConfig, base: &BaseFingerprint, stage: &mut impl Stage, opt: &mut FlatAdamW, main: bool, state: &TrainState, writer: &mut CheckpointWriter) -> anyhow::Result<bool> {
    let _span = tracing::info_span!("save_checkpoint", step = state.step).entered();
    let t0 = Instant::now();
    // One host copy of the state at a time: the previous one is written before the next is taken.
    writer.wait()?;
    let Some(snapshot) = opt.snapshot(main)? else {
        return Ok(false);
    };
    let ckpts = RunCheckpoints::new(run_dir);
    let tmp = ckpts.begin(state.step)?;
    let files = stage.checkpoint_files(&tmp)?;
    fault_point("save", state.step);
    let step = state.step;
    let (run_dir, state, base) = (run_dir.to_path_buf(), state.clone(), base.clone());
    let keep = Retention { keep_last_n: run.keep_last_n, keep_every_n_steps: run.keep_every_n_steps };
    writer.0 = Some(std::thread::spawn(move || -> anyhow::Result<PathBuf> {
        files(&tmp)?;
        snapshot.save(&tmp.join("optimizer.safetensors"))?;
        write_json(&tmp.join("state.json"), &state)?;
        write_json(&tmp.join("base.json"), &base)?;
        std::fs::copy(run_dir.join("job.json"), tmp.join("job.json")).with_context(|| format!("copying {}/job.json", run_dir.display()))?;
        let dir = RunCheckpoints::new(&run_dir).commit(&tmp, state.step, keep)?;
        tracing::info!(step = state.step, write_s = t0.elapsed().as_secs_f64(), "checkpoint {} written", dir.display());
        Ok(dir)
    }));
    // What the step loop waited for: the previous write, the host copies of the optimizer state
    // and the stage's files, the hand-off (both are written behind the next steps).
    let blocked = t0.elapsed().as_secs_f64();
    tracing::info!(step, blocked_s = blocked, "checkpoint at step {step}: training blocked {blocked:.3} s");
    Ok(true)
}

/// The checkpoint a run starts from, per `run.resume` (and --restart): None for a fresh start.
/// "auto" takes the newest checkpoint whose files match their manifest, naming each newer one that
/// did not; a folder given by path must verify.
fn resume_point(run_dir: &Path, run: &crate::config::RunConfig, restart: bool) -> anyhow::Result<Option<PathBuf>> {
    if restart || run.resume == "never" {
        return Ok(None);
    }
    if run.resume != "auto" {
        let dir = PathBuf::from(&run.resume);
        RunCheckpoints::verify(&dir).map_err(|e| anyhow::anyhow!("run.resume = {:?}: {e}", run.resume))?;
        return Ok(Some(dir));
    }
    let (best, damaged) = RunCheckpoints::new(run_dir).newest_valid()?;
    for d in &damaged {
        tracing::warn!("checkpoint {} is damaged and was skipped: {}", d.dir.display(), d.reason);
    }
    if best.is_none() && !damaged.is_empty() {
        anyhow::bail!("{}: every checkpoint is damaged ({}); start over with --restart, or set run.resume to a checkpoint folder", run_dir.display(), damaged[0].reason);
    }
    Ok(best.map(|b| b.1))
}

/// Resume from `dir`: the optimizer's master weights are the source of truth (it writes them back into
/// the student's parameters); the adapter files beside them are for PEFT.
fn load_checkpoint(dir: &Path, opt: &mut FlatAdamW) -> anyhow::Result<TrainState> {
    let state: TrainState = serde_json::from_str(&std::fs::read_to_string(dir.join("state.json"))?).with_context(|| format!("{}/state.json", dir.display()))?;
    opt.load(&dir.join("optimizer.safetensors"))?;
    Ok(state)
}

/// `run.phases`: steps `first + 2 ..= first + 1 + n` of a process that started at step `first` (the
/// first step warms the allocator and the kernels' plans), timed phase by phase through
/// [`ogd_ops::phases`] (loader, each sample's loss with the stage's own phases inside, gradient
/// accumulation and reduction, clipping, the optimizer, metrics, evaluation, saves); what no phase
/// covers is the row "unphased". Printed by rank 0 and written to `<run>/phases.json`, the table
/// `ogd bench distill --phases` prints, so a run and its bench compare row by row.
struct PhasedSteps {
    n: u64,
    first: u64,
    cuda: Option<usize>,
    done: u64,
    wall: f64,
    on: bool,
}

impl PhasedSteps {
    fn new(n: u64, first: u64, device: tch::Device) -> PhasedSteps {
        let cuda = match device {
            tch::Device::Cuda(d) => Some(d),
            _ => None,
        };
        PhasedSteps { n, first, cuda, done: 0, wall: 0.0, on: false }
    }

    /// Before step `step` (0-based: the step about to run) starts.
    fn begin(&mut self, step: u64) {
        if self.n > 0 && !self.on && self.done == 0 && step == self.first + 1 {
            ogd_ops::phases::enable(self.cuda);
            self.on = true;
        }
    }

    /// After a step that took `secs`.
    fn end(&mut self, secs: f64, run_dir: &Path, main: bool) -> anyhow::Result<()> {
        if self.on {
            self.done += 1;
            self.wall += secs;
            if self.done >= self.n {
                self.finish(run_dir, main)?;
            }
        }
        Ok(())
    }

    /// Report what was recorded (the run may end before `n` phased steps).
    fn finish(&mut self, run_dir: &Path, main: bool) -> anyhow::Result<()> {
        if !self.on {
            return Ok(());
        }
        self.on = false;
        let rows = ogd_ops::phases::take();
        if !main || self.done == 0 {
            return Ok(());
        }
        // Under one "step" row, as the benches print it, with the host time between phases.
        let total = self.wall;
        let covered: f64 = rows.iter().filter(|r| !r.0.contains('/')).map(|r| r.1).sum();
        let mut all = vec![("step".to_string(), total, self.done)];
        all.extend(rows.into_iter().map(|(p, s, c)| (format!("step/{p}"), s, c)));
        all.push(("step/unphased".into(), (total - covered).max(0.0), 0));
        let card = crate::breakdown::card_name(self.cuda.map_or(tch::Device::Cpu, tch::Device::Cuda))?;
        let table = crate::breakdown::breakdown_table(&card, self.done as usize, total / self.done as f64, &all, Default::default())?;
        let path = run_dir.join("phases.json");
        std::fs::write(&path, serde_json::to_string_pretty(&table)?).with_context(|| format!("writing {}", path.display()))?;
        tracing::info!(steps = self.done, "run.phases: where a step goes, in {}", path.display());
        Ok(())
    }
}

/// SIGTERM or SIGUSR1 (a scheduler's preemption notice) received: the step loop saves at the end of
/// the step, on every rank's agreement, and the process exits with [`Stopped`].
static STOP_SIGNAL: std::sync::atomic::AtomicI32 = std::sync::atomic::AtomicI32::new(0);

extern "C" fn on_stop_signal(sig: libc::c_int) {
    STOP_SIGNAL.store(sig, std::sync::atomic::Ordering::SeqCst);
}

fn install_stop_handlers() {
    // SAFETY: the handler only stores into an atomic (async-signal-safe).
    unsafe {
        libc::signal(libc::SIGTERM, on_stop_signal as *const () as libc::sighandler_t);
        libc::signal(libc::SIGUSR1, on_stop_signal as *const () as libc::sighandler_t);
    }
}

/// A run that stopped on a signal after saving: main exits with [`Stopped::EXIT_CODE`].
#[derive(Debug)]
pub struct Stopped {
    pub signal: i32,
    pub step: u64,
    pub checkpoint: PathBuf,
}

impl Stopped {
    /// EX_TEMPFAIL: try again (the same command resumes).
    pub const EXIT_CODE: u8 = 75;

    /// The signal this rank received, or SIGTERM where only another rank did (the all-reduce told).
    fn now(step: u64, checkpoint: PathBuf) -> Stopped {
        let signal = match STOP_SIGNAL.load(std::sync::atomic::Ordering::SeqCst) {
            0 => libc::SIGTERM,
            s => s,
        };
        Stopped { signal, step, checkpoint }
    }
}

impl std::fmt::Display for Stopped {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let name = match self.signal {
            libc::SIGTERM => "SIGTERM".to_string(),
            libc::SIGUSR1 => "SIGUSR1".to_string(),
            s => format!("signal {s}"),
        };
        write!(f, "stopped by {name} at step {} after saving {}; the same command resumes", self.step, self.checkpoint.display())
    }
}

impl std::error::Error for Stopped {}

/// A held-out report for the log: its numbers, without the per-frame list (summary.json keeps it).
fn headline(report: &serde_json::Map<String, serde_json::Value>) -> serde_json::Value {
    report.iter().filter(|(k, _)| k.as_str() != "frames").map(|(k, v)| (k.clone(), v.clone())).collect::<serde_json::Map<_, _>>().into()
}

/// Whether the run in `run_dir` finished at `total` steps (its final/ and summary.json written).
fn completed(run_dir: &Path, total: u64) -> Option<u64> {
    let text = std::fs::read_to_string(run_dir.join("summary.json")).ok()?;
    let steps = serde_json::from_str::<serde_json::Value>(&text).ok()?["steps"].as_u64()?;
    (steps >= total && run_dir.join("final").is_dir()).then_some(steps)
}

/// Keys a resumed run may change: how often it evaluates, saves and decodes, how long it trains, and
/// where and with how many threads it computes. Anything else (model, data, LoRA, optimizer, batch,
/// seed, losses) would silently make a different run out of the checkpoint.
const RESUMABLE_CHANGES: &[&str] = &[
    "run.resume",
    "run.keep_last_n",
    "run.keep_every_n_steps",
    "run.save_every_minutes",
    "parallel.timeout_s",
    "distill.eval_every",
    "distill.save_every",
    "distill.generate_eval",
    "distill.max_new_tokens",
    "decoder.eval_every",
    "decoder.save_every",
    "decoder.max_new_tokens",
    "schedule.epochs",
    "schedule.max_steps",
    "run.device",
    "run.threads",
    // Checkpoints hold the whole optimizer state, whatever the ZeRO stage and offload were.
    "parallel.zero_optimization.stage",
    "parallel.zero_optimization.offload_optimizer.device",
    "parallel.zero_optimization.offload_optimizer.pin_memory",
    "parallel.zero_optimization.offload_param.device",
    "parallel.zero_optimization.offload_param.pin_memory",
];

/// Dotted keys whose values differ between two JSON trees, as "key: old -> new".
pub fn changed_keys(old: &serde_json::Value, new: &serde_json::Value) -> Vec<String> {
    fn walk(prefix: &str, a: &serde_json::Value, b: &serde_json::Value, out: &mut Vec<String>) {
        match (a, b) {
            (serde_json::Value::Object(x), serde_json::Value::Object(y)) => {
                let keys: std::collections::BTreeSet<&String> = x.keys().chain(y.keys()).collect();
                for k in keys {
                    let key = if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") };
                    walk(&key, x.get(k).unwrap_or(&serde_json::Value::Null), y.get(k).unwrap_or(&serde_json::Value::Null), out);
                }
            }
            _ if a != b => out.push(format!("{prefix}: {a} -> {b}")),
            _ => {}
        }
    }
    let mut out = Vec::new();
    walk("", old, new, &mut out);
    out
}

/// A run resumes only under the job it started with (job.json), up to [`RESUMABLE_CHANGES`].
/// A key a later version added reads as its default in the saved job (read back through the job's
/// type), so a run started before it still resumes when the default is what runs now.
fn check_resumable<J: Serialize + serde::de::DeserializeOwned>(saved: &Path, job: &J) -> anyhow::Result<()> {
    let Ok(text) = std::fs::read_to_string(saved) else {
        return Ok(()); // a run from before job.json was written: nothing to compare with
    };
    let old: serde_json::Value = serde_json::from_str(&text).with_context(|| format!("{}: not JSON", saved.display()))?;
    // A saved job that no longer reads (a key since removed) is compared as written.
    let old = match serde_json::from_value::<J>(old.clone()) {
        Ok(j) => serde_json::to_value(j)?,
        Err(_) => old,
    };
    let changed: Vec<String> = changed_keys(&old, &serde_json::to_value(job)?)
        .into_iter()
        .filter(|c| !RESUMABLE_CHANGES.iter().any(|k| c.starts_with(&format!("{k}:"))))
        .collect();
    ensure!(
        changed.is_empty(),
        "{}: this run's checkpoint was made under other settings ({}); resume with the settings of {}, start over with --restart, or choose another run.name",
        saved.parent().unwrap_or(saved).display(),
        changed.join("; "),
        saved.display()
    );
    Ok(())
}

/// What the step loop trains: the student (sft, distill) or the RealNum decoder. The loop owns the
/// data order, accumulation, the optimizer, evaluation, metrics and checkpoints; a stage owns its
/// model, its loss and what it saves.
pub trait Stage {
    type Item: Send + 'static;
    /// For the progress bar and the logs.
    fn name(&self) -> &'static str;
    /// The loss parts [`Stage::loss`] returns, the total first: the metrics keys (held-out ones
    /// prefixed `eval_`).
    fn parts(&self) -> &'static [&'static str];
    /// What the batch mean counts (`tokens` for the student, `frames` for the decoder), and how
    /// many of them an item holds.
    fn unit(&self) -> &'static str;
    fn weight(&self, item: &Self::Item) -> f64;
    /// Tokens the model runs over for an item (prompt, image tokens and answer), for the step's
    /// `seq_tokens_per_s` (comparable with `ogd bench`'s tokens/s); 0 where it is not counted.
    fn sequence_tokens(&self, _item: &Self::Item) -> f64 {
        0.0
    }
    /// The loss parts of a micro-batch (`parallel.train_micro_batch_size_per_gpu` items, one pass),
    /// summed over its units and divided by `normalizer`; with `train`, its gradients are accumulated
    /// into the trainable parameters. The loop opens one LoRA dropout key per item
    /// (`lora::dropout_scope_rows`); a stage that runs the items one at a time gives item j
    /// `lora::row_scope(j, ..)`.
    fn loss(&self, items: &[&Self::Item], normalizer: f64, train: bool) -> anyhow::Result<Vec<f64>>;
    /// Before a step's micro-batches: work of theirs that reads no trainable weight (a frozen
    /// tower), queued first so that it runs while the last step's host AdamW still updates them
    /// (optimizer offload); [`Stage::loss`] then uses it. Default: nothing.
    fn prepare(&self, _micro_batches: &[Vec<&Self::Item>]) -> anyhow::Result<()> {
        Ok(())
    }
    /// Weightless passes this rank owes after `done` passes when the rank with the most has `most`,
    /// when its layer fetches are collectives (ZeRO-3).
    fn padding_passes(&self, _done: usize, _most: usize) -> usize {
        0
    }
    /// A pass that contributes nothing but joins the other ranks' collectives.
    fn weightless_pass(&self, _item: &Self::Item, _train: bool) -> anyhow::Result<()> {
        Ok(())
    }
    /// Rank 0's measures on the held-out items, before and after training (greedy agreement; RFS and
    /// ADE). No collectives inside.
    fn report(&self, _held_out: &[Self::Item]) -> anyhow::Result<serde_json::Map<String, serde_json::Value>> {
        Ok(Default::default())
    }
    /// Write what was trained into `dir`: into a checkpoint, or (`complete`) as the run's result.
    fn save(&mut self, dir: &Path, complete: bool) -> anyhow::Result<()>;
    /// A checkpoint's files of this stage, to be written into the checkpoint folder by the
    /// checkpoint thread while training goes on: host copies taken now, the writing deferred. The
    /// default writes them now (`save` into `dir`) and defers nothing.
    fn checkpoint_files(&mut self, dir: &Path) -> anyhow::Result<DeferredFiles> {
        self.save(dir, false)?;
        Ok(Box::new(|_| Ok(())))
    }
    /// Extra keys of summary.json.
    fn summary(&self) -> serde_json::Map<String, serde_json::Value> {
        Default::default()
    }
    /// Use `spare` bytes of device memory to keep offloaded layers resident
    /// (`parallel.gpu_memory_budget`); returns how many layers that keeps.
    fn fit_memory(&self, _spare: u64) -> anyhow::Result<usize> {
        Ok(0)
    }
}

/// Files a stage's [`Stage::checkpoint_files`] left for the checkpoint thread: called with the
/// checkpoint's folder, there.
pub type DeferredFiles = Box<dyn FnOnce(&Path) -> anyhow::Result<()> + Send>;

/// `parallel.gpu_memory_budget` after the first step (run under a fresh peak, every offloaded layer
/// streamed): `keep(spare)` keeps layers in what the step's peak left of `budget` bytes on GPU `device`.
/// Returns how many layers it kept. `ogd distill` and `ogd bench distill` both end their first step here.
pub fn fit_budget(budget: u64, device: usize, keep: impl FnOnce(u64) -> anyhow::Result<usize>) -> anyhow::Result<usize> {
    tch::Cuda::synchronize(device as i64);
    let peak = ogd_ops::memory::cuda_memory(device)?.peak_reserved;
    let kept = keep(budget.saturating_sub(peak))?;
    let gib = ogd_ops::memory::gib;
    tracing::info!(budget_gib = gib(budget), first_step_peak_gib = gib(peak), kept_layers = kept, "parallel.gpu_memory_budget: layers kept on the card from now on (the others stream)");
    Ok(kept)
}

/// The items a stage trains on: how many, and how the loader makes item i (on its thread).
pub struct TrainSet<T> {
    pub len: usize,
    pub make: Arc<dyn Fn(usize) -> ogd_data::Result<T> + Send + Sync>,
    /// How item i is named in errors.
    pub name: Arc<dyn Fn(usize) -> String + Send + Sync>,
}

/// Everything a stage's run needs besides the stage: the shared job sections, its cadence, the
/// data and the optimizer over the stage's parameters.
pub struct RunPlan<'a, S: Stage> {
    pub job: &'a crate::config::JobConfig,
    /// Evaluate (held-out loss) and save a checkpoint every N steps (0: at the end only).
    pub eval_every: u64,
    pub save_every: u64,
    pub prefetch: usize,
    pub threads: usize,
    pub train: TrainSet<S::Item>,
    pub held_out: Vec<S::Item>,
    pub opt: FlatAdamW,
    pub dp: std::rc::Rc<DataParallel>,
    /// The frozen base model folder: fingerprinted into every checkpoint and checked on resume.
    pub base: PathBuf,
}

/// Set up the run folder for `job` (rank 0): refuse a resume under other settings, attach the log,
/// write job.json.
pub fn open_run_dir<J: Serialize + serde::de::DeserializeOwned>(run_dir: &Path, job: &J, log: &RunLog, main: bool, restart: bool) -> anyhow::Result<()> {
    if !main {
        return Ok(());
    }
    std::fs::create_dir_all(run_dir).with_context(|| format!("creating the run folder {}", run_dir.display()))?;
    if !restart && !RunCheckpoints::new(run_dir).list()?.is_empty() {
        check_resumable(&run_dir.join("job.json"), job)?;
    }
    log.attach_run_dir(run_dir)?;
    write_json(&run_dir.join("job.json"), job)
}

/// Held-out loss parts: each rank takes its share, the sums meet in an all-reduce.
fn eval_all<S: Stage>(stage: &S, items: &[S::Item], dp: &DataParallel, micro_batch: usize) -> anyhow::Result<Vec<f64>> {
    ogd_models::lora::without_dropout(|| eval_all_inner(stage, items, dp, micro_batch.max(1)))
}

/// Held-out losses with LoRA dropout off (the adapters stay in training mode between steps).
fn eval_all_inner<S: Stage>(stage: &S, items: &[S::Item], dp: &DataParallel, micro_batch: usize) -> anyhow::Result<Vec<f64>> {
    let n: f64 = items.iter().map(|i| stage.weight(i)).sum();
    let mine: Vec<&S::Item> = dp.share(items.len()).map(|i| &items[i]).collect();
    let mut p = vec![0.0; stage.parts().len()];
    for group in mine.chunks(micro_batch) {
        add(&mut p, &stage.loss(group, n.max(1.0), false)?);
    }
    let most = items.len().div_ceil(dp.world_size.max(1)).div_ceil(micro_batch);
    for _ in 0..stage.padding_passes(mine.len().div_ceil(micro_batch), most) {
        stage.weightless_pass(&items[0], false)?;
    }
    Ok(dp.all_reduce_f64(&p)?)
}

fn add(sum: &mut [f64], x: &[f64]) {
    for (s, v) in sum.iter_mut().zip(x) {
        *s += v;
    }
}

/// `{prefix}{part}: value` for each loss part.
fn parts_json(stage: &impl Stage, prefix: &str, values: &[f64], into: &mut serde_json::Map<String, serde_json::Value>) {
    for (k, v) in stage.parts().iter().zip(values) {
        into.insert(format!("{prefix}{k}"), (*v).into());
    }
}

/// `ogd sft` / `ogd distill`: train the student per the job file, on one rank or data-parallel over
/// the ranks of `mpirun`.
pub fn train(job: &DistillJob, log: &RunLog, restart: bool) -> anyhow::Result<PathBuf> {
    let world = ogd_parallel::World::from_env()?;
    let dp = std::rc::Rc::new(DataParallel::new(&world, job.run.device.resolve("run.device")?, job.parallel.timeout())?);
    let device = dp.device;
    let kind = setup::kind_of(job, device);
    let threads = pin_threads(&job.run, world.local_world_size);
    let run_dir = job.run.dir();
    open_run_dir(&run_dir, job, log, dp.is_main(), restart)?;
    let _span = tracing::info_span!("train", mode = ?job.distill.mode, rank = dp.rank, run = %run_dir.display()).entered();

    let tok = setup::load_tokenizer(&setup::tokenizer_path(job, &job.model.student), &job.model.student)?;
    let opts = setup::input_options(&job.data);
    let (train_set, eval_set) = setup::split_set(&job.data)?;
    let cache = match job.distill.mode {
        TrainMode::Distill => {
            let c = TeacherCache::open(&job.distill.cache).with_context(|| "distill.cache".to_string())?;
            ensure!(c.is_complete(), "distill.cache {}: incomplete (cache-teacher did not finish; run it again to complete it)", job.distill.cache.display());
            Some(Arc::new(c))
        }
        TrainMode::Sft => None,
    };
    let teacher_hidden = cache.as_ref().map(|c| c.meta().hidden_size);
    // ZeRO-3: the layers are left unread here and each rank reads only its slice of them.
    let spread = job.parallel.zero_optimization.plan();
    let slices = spread.reads_layer_slices();
    let (model, ckpt) = setup::load_model_with(&job.model.student, kind, device, &tok, slices)?;
    let mut student = Student::new(job, model, teacher_hidden, kind, device, Some(&dp), slices.then_some(&*ckpt))?;
    drop(ckpt); // the checkpoint's map is not needed past loading
    student.greedy = (job.distill.generate_eval > 0).then(|| student::GreedyReport { tok: tok.clone(), frames: job.distill.generate_eval, max_new: job.distill.max_new_tokens });
    // `offload_optimizer`: master weights, moments and the gradient accumulator in host memory.
    let mut opt = spread.optimizer(student.parameters(), &(&job.optimizer).into(), device, &dp)?;
    // With host buffers, unpartitioned, AdamW steps behind the next step's forward (optim module docs).
    student.overlap_updates(&mut opt);
    tracing::info!(trainable = opt.numel(), train = train_set.len(), held_out = eval_set.len(), ranks = dp.world_size, device = ?device, dtype = ?kind, "student ready");

    let held_out: Vec<Item> = {
        let _s = tracing::info_span!("load_held_out").entered();
        eval_set.iter().enumerate().map(|(i, _)| make_item(&eval_set, i, &tok, &opts, cache.as_deref())).collect::<Result<_, _>>()?
    };
    let records = Arc::new(train_set);
    let (set, names) = (records.clone(), records.clone());
    let train = TrainSet {
        len: records.len(),
        make: Arc::new(move |i| make_item(&set, i, &tok, &opts, cache.as_deref())),
        name: Arc::new(move |i| format!("frame {}", names[i].frame)),
    };
    let plan = RunPlan { job: &job.job(), eval_every: job.distill.eval_every, save_every: job.distill.save_every, prefetch: job.data.prefetch, threads, train, held_out, opt, dp, base: job.model.student.clone() };
    run_stage(student, plan, &run_dir, restart)
}

/// The step loop (module docs) for any stage, as a list of named steps: resume, the report before,
/// the epochs of steps (each: [`StepLoop::step`], then [`StepLoop::evaluate_and_save`] when due),
/// [`StepLoop::finish`]. Rank 0 writes the run folder. Returns the run folder.
pub fn run_stage<S: Stage>(mut stage: S, plan: RunPlan<S>, run_dir: &Path, restart: bool) -> anyhow::Result<PathBuf> {
    let RunPlan { job, eval_every, save_every, prefetch, threads, train, held_out, mut opt, dp, base } = plan;
    let base = BaseFingerprint::of(&base).with_context(|| format!("fingerprinting the base model {}", base.display()))?;
    let batch = job.parallel.train_batch_size as usize;
    let steps_per_epoch = train.len.div_ceil(batch) as u64;
    let total = job.schedule.max_steps.unwrap_or(steps_per_epoch * job.schedule.epochs as u64);

    // A finished run started again (resume auto) has nothing to do, and writes nothing.
    if !restart && job.run.resume == "auto" {
        if let Some(steps) = completed(run_dir, total) {
            tracing::info!("run complete at step {steps}: nothing to do ({}; --restart trains it again)", run_dir.display());
            return Ok(run_dir.to_path_buf());
        }
    }
    let mut state = resume(run_dir, job, restart, &base, &mut opt, &dp, threads)?;
    install_stop_handlers();
    // Reports (greedy decoding, RFS) are rank 0's: they have no collectives, the others wait in the next one.
    if state.step == 0 && dp.is_main() {
        state.before = ogd_models::lora::without_dropout(|| stage.report(&held_out))?;
        if !state.before.is_empty() {
            tracing::info!(report = %headline(&state.before), "held-out report before training");
        }
    }
    let mut lp = StepLoop::new(job, &dp, run_dir, &base, &stage, &state, total, [eval_every, save_every])?;

    'epochs: while state.step < total {
        let order = epoch_order(train.len, job.run.seed, state.epoch);
        // This rank's share of every remaining global batch of the epoch, in order.
        let mut mine = Vec::new();
        let mut c = state.cursor.min(order.len());
        while c < order.len() {
            let take = batch.min(order.len() - c);
            mine.extend(dp.share(take).map(|p| order[c + p]));
            c += take;
        }
        let make = train.make.clone();
        let mut loader = Loader::new(mine, prefetch, move |i| make(i));
        while state.cursor < order.len() {
            let _step_span = tracing::info_span!("step", step = state.step).entered();
            lp.phased.begin(state.step);
            let t0 = Instant::now();
            let due = lp.step(&mut stage, &mut opt, &mut state, &train, &order, &mut loader)?;
            lp.evaluate_and_save(&mut stage, &mut opt, &state, &held_out, due)?;
            lp.phased.end(t0.elapsed().as_secs_f64(), run_dir, dp.is_main())?;
            fault_point("steps", state.step);
            if state.step >= total {
                break 'epochs;
            }
        }
        state.epoch += 1;
        state.cursor = 0;
    }
    lp.finish(stage, opt, &state, &held_out)
}

/// Where a run starts: the checkpoint `run.resume` names (every rank reads what rank 0 wrote; its
/// base model must be this one), or a fresh state.
fn resume(run_dir: &Path, job: &crate::config::JobConfig, restart: bool, base: &BaseFingerprint, opt: &mut FlatAdamW, dp: &DataParallel, threads: usize) -> anyhow::Result<TrainState> {
    let Some(ckpt) = resume_point(run_dir, &job.run, restart)? else {
        return Ok(TrainState { threads: Some(threads), world_size: Some(dp.world_size), ..TrainState::default() });
    };
    if let Ok(text) = std::fs::read_to_string(ckpt.join("base.json")) {
        let then: BaseFingerprint = serde_json::from_str(&text).with_context(|| format!("{}/base.json", ckpt.display()))?;
        if let Some(why) = then.differs(base) {
            anyhow::bail!("{} was trained on another base model: {why}; resume with the base it was saved with, or start over with --restart", ckpt.display());
        }
    }
    let mut s = load_checkpoint(&ckpt, opt)?;
    tracing::info!(step = s.step, epoch = s.epoch, "resuming from {}", ckpt.display());
    if dp.device == tch::Device::Cpu && s.threads.is_some_and(|t| t != threads) {
        tracing::warn!(then = s.threads, now = threads, "resuming with another CPU thread count (run.threads): its sums round differently, so the run will not end bit-identical to an uninterrupted one");
    }
    if s.world_size.is_some_and(|w| w != dp.world_size) {
        tracing::info!(then = s.world_size, now = dp.world_size, "resuming on another number of ranks: every global batch is split over the ranks there are now");
    }
    s.world_size = Some(dp.world_size);
    Ok(s)
}

/// What the ranks agreed, after a step, must happen now: a stop signal on any rank, rank 0's clock
/// saying a save is due.
#[derive(Clone, Copy)]
struct Due {
    stop: bool,
    clock: bool,
}

/// The step loop's own state between steps: the run's cadence, metrics, progress, the checkpoint
/// writer, the memory budget's first-step fit and the phased steps.
struct StepLoop<'a> {
    job: &'a crate::config::JobConfig,
    dp: &'a DataParallel,
    run_dir: &'a Path,
    base: &'a BaseFingerprint,
    total: u64,
    eval_every: u64,
    save_every: u64,
    metrics: metrics::Metrics,
    title: String,
    bar: ProgressBar,
    writer: CheckpointWriter,
    /// The step of the last checkpoint this process saved.
    saved_at: Option<u64>,
    last_save: Instant,
    /// `parallel.gpu_memory_budget`: the first step runs with every offloaded layer streamed, under
    /// a fresh peak; what it leaves of the budget then keeps layers on the card.
    budget: Option<(u64, usize)>,
    /// `run.phases`: the steps after this process's first, phase by phase.
    phased: PhasedSteps,
}

/// A held-out line of the metrics.
fn eval_line<S: Stage>(stage: &S, step: u64, values: &[f64]) -> serde_json::Map<String, serde_json::Value> {
    let mut l = serde_json::Map::new();
    l.insert("step".into(), step.into());
    parts_json(stage, "eval_", values, &mut l);
    l
}

impl<'a> StepLoop<'a> {
    #[allow(clippy::too_many_arguments)]
    fn new<S: Stage>(job: &'a crate::config::JobConfig, dp: &'a DataParallel, run_dir: &'a Path, base: &'a BaseFingerprint, stage: &S, state: &TrainState, total: u64, [eval_every, save_every]: [u64; 2]) -> anyhow::Result<StepLoop<'a>> {
        let main = dp.is_main();
        // A fresh start (no checkpoint, or --restart) starts the metrics over too; a resume appends.
        let metrics = metrics::Metrics::open(run_dir, state.step, main)?;
        let title = format!("{} ({}): loss by step", run_dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default(), stage.name());
        let bar = if main { ProgressBar::new(total) } else { ProgressBar::hidden() };
        bar.set_style(ProgressStyle::with_template("{prefix} [{bar:30}] {pos}/{len} steps {per_sec} eta {eta} {msg}").expect("template").progress_chars("=> "));
        bar.set_prefix(stage.name());
        bar.set_position(state.step);
        let budget = match (job.parallel.gpu_memory_budget, dp.device) {
            (Some(b), tch::Device::Cuda(d)) => {
                ogd_ops::memory::empty_cache_and_reset_peak(d)?;
                Some((b.0, d))
            }
            _ => None,
        };
        let phased = PhasedSteps::new(job.run.phases, state.step, dp.device);
        Ok(StepLoop { job, dp, run_dir, base, total, eval_every, save_every, metrics, title, bar, writer: CheckpointWriter::default(), saved_at: None, last_save: Instant::now(), budget, phased })
    }

    /// One optimizer step: this rank's share of the global batch at `state.cursor` from `loader`,
    /// each sample's loss and gradient, the reduction over ranks, clipping, the update, the metrics
    /// line; then what the ranks agree is due.
    fn step<S: Stage>(&mut self, stage: &mut S, opt: &mut FlatAdamW, state: &mut TrainState, train: &TrainSet<S::Item>, order: &[usize], loader: &mut Loader<S::Item>) -> anyhow::Result<Due> {
        let (job, dp) = (self.job, self.dp);
        let t0 = Instant::now();
        let take = (job.parallel.train_batch_size as usize).min(order.len() - state.cursor);
        let (mut items, mut sample_ids) = (Vec::with_capacity(take), Vec::with_capacity(take));
        // How long the step waited for its items (decoding, tiling, cache reads not hidden behind
        // the previous step): metrics' `load_wait_s`.
        let mut load_wait = 0.0;
        for _ in dp.share(take) {
            let t_load = Instant::now();
            let (i, item) = phase("load", || loader.next()).context("the loader stopped early")?;
            load_wait += t_load.elapsed().as_secs_f64();
            items.push(item.with_context(|| format!("loading {}", (train.name)(i)))?);
            sample_ids.push(i as u64);
        }
        let local = [items.iter().map(|i| stage.weight(i)).sum::<f64>(), items.iter().map(|i| stage.sequence_tokens(i)).sum()];
        let (weight, seq_tokens) = match dp.all_reduce_f64(&local)?[..] {
            [w, s] => (w, s),
            _ => anyhow::bail!("the batch's weight all-reduce returned the wrong count"),
        };
        let mut parts = vec![0.0; stage.parts().len()];
        // Micro-batches of `train_micro_batch_size_per_gpu` samples, each one forward and backward.
        let mb = (job.parallel.train_micro_batch_size_per_gpu as usize).max(1);
        phase("prepare", || stage.prepare(&items.chunks(mb).map(|g| g.iter().collect()).collect::<Vec<_>>()))?;
        for (group, ids) in items.chunks(mb).zip(sample_ids.chunks(mb)) {
            // Dropout masks keyed by (seed, step, sample): the same on any rank layout and micro-batch
            // size, and replayed by the layer loop's recompute and after a resume.
            let keys = ids.iter().map(|&i| ogd_ops::rng::Key::new(job.run.seed).fold(state.step).fold(i)).collect();
            let group: Vec<&S::Item> = group.iter().collect();
            add(&mut parts, &phase("sample", || ogd_models::lora::dropout_scope_rows(keys, || stage.loss(&group, weight, true)))?);
            phase("accumulate", || opt.accumulate())?;
        }
        // ZeRO-3: a rank with fewer samples in this batch (the last of an epoch) joins the others'
        // layer gathers with weightless passes over the batch's first sample.
        let pad = stage.padding_passes(items.len().div_ceil(mb), take.div_ceil(dp.world_size.max(1)).div_ceil(mb));
        if pad > 0 {
            let ghost = (train.make)(order[state.cursor])?;
            for _ in 0..pad {
                ogd_models::lora::dropout_scope(ogd_ops::rng::Key::new(job.run.seed).fold(state.step).fold(u64::MAX), || stage.weightless_pass(&ghost, true))?;
            }
            opt.accumulate()?;
        }
        phase("reduce", || opt.reduce_gradients(dp))?;
        // The loss parts, and two flags every rank must agree on: a stop signal on any rank, and
        // rank 0's clock saying a save is due.
        let stop = STOP_SIGNAL.load(std::sync::atomic::Ordering::SeqCst);
        let clock = dp.is_main() && job.run.save_every_minutes > 0.0 && self.last_save.elapsed().as_secs_f64() >= 60.0 * job.run.save_every_minutes;
        let n_parts = parts.len();
        parts.extend([f64::from(stop.max(0)), f64::from(u8::from(clock))]);
        let mut parts = dp.all_reduce_f64(&parts)?;
        let due = Due { stop: parts[n_parts] > 0.0, clock: parts[n_parts + 1] > 0.0 };
        parts.truncate(n_parts);
        let grad_norm = phase("clip", || opt.clip())?;
        let lr = lr_at(&job.optimizer, &job.schedule, state.step, self.total);
        phase("optimizer", || opt.step(lr))?;
        state.step += 1;
        state.cursor += take;
        let dt = t0.elapsed().as_secs_f64();
        let mem = if let tch::Device::Cuda(d) = dp.device { ogd_ops::memory::cuda_memory(d).ok().map(|m| ogd_ops::memory::gib(m.peak_allocated)) } else { None };
        if let Some((bytes, d)) = self.budget.take() {
            fit_budget(bytes, d, |spare| stage.fit_memory(spare))?;
        }
        let unit = stage.unit();
        let mut l = serde_json::Map::new();
        l.insert("step".into(), state.step.into());
        l.insert("epoch".into(), state.epoch.into());
        l.insert("lr".into(), lr.into());
        parts_json(stage, "", &parts, &mut l);
        l.insert("grad_norm".into(), grad_norm.into());
        l.insert(unit.into(), weight.into());
        l.insert(format!("{unit}_per_s"), (weight / dt).into());
        l.insert("step_s".into(), dt.into());
        l.insert("load_wait_s".into(), load_wait.into());
        if seq_tokens > 0.0 {
            l.insert("seq_tokens_per_s".into(), (seq_tokens / dt).into());
        }
        l.insert("peak_gib".into(), mem.into());
        phase("metrics", || self.metrics.line(l))?;
        tracing::debug!(loss = parts[0], grad_norm, lr, "step");
        self.bar.set_message(format!("loss {:.4}", parts[0]));
        self.bar.inc(1);
        Ok(due)
    }

    /// The held-out loss every `eval_every` steps; a checkpoint every `save_every`, when the clock
    /// says so, or on a stop signal, which then ends the run with [`Stopped`].
    fn evaluate_and_save<S: Stage>(&mut self, stage: &mut S, opt: &mut FlatAdamW, state: &TrainState, held_out: &[S::Item], due: Due) -> anyhow::Result<()> {
        let every = |n: u64| n > 0 && state.step % n == 0;
        if every(self.eval_every) && !held_out.is_empty() {
            opt.finish()?;
            let e = phase("eval", || eval_all(stage, held_out, self.dp, self.job.parallel.train_micro_batch_size_per_gpu as usize))?;
            self.metrics.line(eval_line(stage, state.step, &e))?;
            tracing::info!(step = state.step, eval_loss = e[0], "held-out loss");
        }
        if every(self.save_every) || due.clock || due.stop {
            // Gathered on every rank when the optimizer state is partitioned; rank 0 writes it.
            if phase("save", || save_checkpoint(self.run_dir, &self.job.run, self.base, stage, opt, self.dp.is_main(), state, &mut self.writer))? {
                self.last_save = Instant::now();
                self.metrics.plot(&self.title, stage.parts());
            }
            self.saved_at = Some(state.step);
            if due.stop {
                self.bar.finish_and_clear();
                let dir = if self.dp.is_main() { self.writer.wait()?.expect("a save in flight") } else { RunCheckpoints::new(self.run_dir).root().to_path_buf() };
                return Err(Stopped::now(state.step, dir).into());
            }
        }
        Ok(())
    }

    /// The end of the run: the held-out loss, the last step's checkpoint (unless just written),
    /// `final/` written beside and renamed, the report after and summary.json (rank 0).
    fn finish<S: Stage>(mut self, mut stage: S, mut opt: FlatAdamW, state: &TrainState, held_out: &[S::Item]) -> anyhow::Result<PathBuf> {
        let (run_dir, main) = (self.run_dir, self.dp.is_main());
        self.bar.finish_and_clear();
        self.phased.finish(run_dir, main)?;
        opt.finish()?;
        let eval = if held_out.is_empty() { None } else { Some(eval_all(&stage, held_out, self.dp, self.job.parallel.train_micro_batch_size_per_gpu as usize)?) };
        // The last step's checkpoint, unless the loop just wrote it (a second copy of the same step
        // would only make the run wait for the first one's write).
        if self.saved_at != Some(state.step) && !save_checkpoint(run_dir, &self.job.run, self.base, &mut stage, &mut opt, main, state, &mut self.writer)? {
            return Ok(run_dir.to_path_buf());
        }
        if !main {
            return Ok(run_dir.to_path_buf());
        }
        self.writer.wait()?;
        // Written beside and renamed: a kill here leaves the previous final/ (of a rerun) or none.
        let final_dir = run_dir.join("final");
        let tmp = run_dir.join("final.partial");
        let _ = std::fs::remove_dir_all(&tmp);
        std::fs::create_dir_all(&tmp).with_context(|| format!("creating {}", tmp.display()))?;
        stage.save(&tmp, true)?;
        let _ = std::fs::remove_dir_all(&final_dir);
        std::fs::rename(&tmp, &final_dir).with_context(|| format!("moving {} to {}", tmp.display(), final_dir.display()))?;
        let mut summary = serde_json::Map::new();
        summary.insert("steps".into(), state.step.into());
        summary.insert("ranks".into(), self.dp.world_size.into());
        summary.insert("final".into(), final_dir.display().to_string().into());
        summary.extend(stage.summary());
        if let Some(e) = eval {
            // Logged already when the last step was an evaluation step.
            if self.eval_every == 0 || state.step % self.eval_every != 0 {
                self.metrics.line(eval_line(&stage, state.step, &e))?;
            }
            summary.insert("eval_loss".into(), e[0].into());
        }
        let after = ogd_models::lora::without_dropout(|| stage.report(held_out))?;
        if !after.is_empty() {
            tracing::info!(before = %headline(&state.before), after = %headline(&after), "held-out report");
        }
        for (k, v) in &state.before {
            summary.insert(format!("{k}_before"), v.clone());
        }
        for (k, v) in after {
            summary.insert(format!("{k}_after"), v);
        }
        self.metrics.plot(&self.title, stage.parts());
        write_json(&run_dir.join("summary.json"), &serde_json::Value::Object(summary))?;
        tracing::info!(steps = state.step, "trained {}; saved in {}", stage.name(), final_dir.display());
        Ok(run_dir.to_path_buf())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A run saved before a key existed resumes under that key's default, and not under another value.
    #[test]
    fn a_key_added_since_the_save_reads_as_its_default() {
        let dir = std::env::temp_dir().join(format!("ogd-resumable-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let job = crate::config::DistillJob::default();
        let mut saved = serde_json::to_value(&job).unwrap();
        saved["lora"].as_object_mut().unwrap().remove("fused_backward");
        std::fs::write(dir.join("job.json"), saved.to_string()).unwrap();
        check_resumable(&dir.join("job.json"), &job).unwrap();
        let mut other = job.clone();
        other.lora.fused_backward = !job.lora.fused_backward;
        let e = check_resumable(&dir.join("job.json"), &other).unwrap_err().to_string();
        assert!(e.contains(&format!("lora.fused_backward: {} -> {}", job.lora.fused_backward, other.lora.fused_backward)), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn changed_keys_are_dotted_with_both_values() {
        let a = serde_json::json!({"lora": {"r": 16, "alpha": 32}, "run": {"seed": 0}, "gone": 1});
        let b = serde_json::json!({"lora": {"r": 8, "alpha": 32}, "run": {"seed": 0, "threads": 2}});
        assert_eq!(changed_keys(&a, &b), vec!["gone: 1 -> null", "lora.r: 16 -> 8", "run.threads: null -> 2"]);
        assert!(changed_keys(&a, &a).is_empty());
    }

    #[test]
    fn epoch_order_is_a_stable_permutation() {
        let a = epoch_order(50, 7, 0);
        let mut s = a.clone();
        s.sort();
        assert_eq!(s, (0..50).collect::<Vec<_>>());
        assert_eq!(a, epoch_order(50, 7, 0));
        assert_ne!(a, epoch_order(50, 7, 1));
    }
}
