//! `ogd`: outcome-guided distillation of driving VLMs. One binary, a subcommand per stage.

mod bench;
mod breakdown;
mod config;
mod data_cmd;
mod doctor;
mod export;
mod forward;
mod launch_cmd;
mod logging;
mod model_cmd;
mod plot;
mod reflect;
mod score;
mod serve_cmd;
mod tensorboard;
mod train;

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::{Parser, Subcommand};

#[derive(Parser, Debug)]
#[command(name = "ogd", version, about = "Outcome-guided distillation of driving vision-language models")]
struct Cli {
    /// More log output (-v debug, -vv trace). OGD_LOG=<filter> overrides.
    #[arg(short, long, global = true, action = clap::ArgAction::Count)]
    verbose: u8,
    /// Only warnings and errors on stderr.
    #[arg(short, long, global = true)]
    quiet: bool,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Check what a run depends on: libtorch, CUDA, NVRTC, cuBLAS, NCCL, MPI, cores and memory.
    Doctor(doctor::DoctorArgs),
    /// Start N local ranks of an ogd command without MPI (TCP rendezvous, as torchrun): `ogd launch
    /// --nproc 2 -- distill --config JOB.toml`.
    Launch(launch_cmd::LaunchArgs),
    /// Waymo E2E data: synthetic shards, inspection.
    #[command(subcommand)]
    Data(data_cmd::DataCommand),
    /// Model folders: random initialisation from a config; a RealNum decoder from a backbone.
    #[command(subcommand)]
    Model(model_cmd::ModelCommand),
    /// Run a model on saved input ids; save hidden states and logits (safetensors).
    Forward(forward::ForwardArgs),
    /// A run's adapter as a PEFT folder, or merged into the base as Hugging Face safetensors.
    Export(export::ExportArgs),
    /// RFS and ADE of trajectories given as JSON (the official rules, f64).
    Score(score::ScoreArgs),
    /// GPU benchmarks beside their PyTorch equivalents.
    #[command(subcommand)]
    Bench(bench::BenchCommand),
    /// Fine-tune with hard labels from the reasoning set (a tiny teacher for the offline pipeline).
    Sft(TrainArgs),
    /// Run the teacher over the reasoning set and store its tokens, hidden states and top-k logits.
    CacheTeacher(TrainArgs),
    /// Distill the student from the teacher cache (CE + top-k KL + embedding L2, LoRA).
    Distill(TrainArgs),
    /// The student's greedy reasoning for every frame of a reasoning set, as a new reasoning set (what
    /// the decoder trains on); resumable.
    Reason(ReasonCmd),
    /// A trained decoder over every frame of a reasoning set: waypoints (JSON lines), the challenge
    /// submission (binary protobuf), RFS and ADE where the frames allow; resumable.
    Predict(PredictCmd),
    /// Score predictions (`ogd predict`'s) against the frames: RFS, ADE@3s/5s, error by horizon,
    /// per intent and cluster, beside constant velocity; metrics.json and report.md with plots.
    Eval(EvalCmd),
    /// Train the RealNum-Decoder: reasoning, tiles and past states -> 20 waypoints (worst-axis loss;
    /// RFS and ADE on held-out frames).
    TrainDecoder(TrainArgs),
    /// Show a job file as ogd reads it: defaults filled in, overrides applied, checked.
    Config(ConfigArgs),
    /// The reasoning set from a served teacher (vLLM, SGLang, LMDeploy or `ogd serve`): per frame,
    /// bottom-up, top-down and a reflective summary over the OpenAI chat API; resumable, retried.
    Reflect(reflect::ReflectArgs),
    /// Serve a model (e.g. the distilled student with its adapter) behind an OpenAI-compatible API:
    /// POST /v1/chat/completions (streaming too), GET /v1/models, GET /health.
    Serve(serve_cmd::ServeArgs),
    /// Answer one prompt (text and JPEG images) with a model, greedily: what `ogd serve` answers.
    Generate(serve_cmd::GenerateArgs),
}

/// How every stage takes its job file.
#[derive(clap::Args, Debug)]
struct JobArgs {
    /// Job file (TOML). Without it the built-in defaults are used.
    #[arg(long, value_name = "FILE.toml")]
    config: Option<PathBuf>,
    /// A DeepSpeed config JSON for the parallel and optimizer settings (train_batch_size,
    /// zero_optimization, bf16, gradient_clipping, optimizer); applied over the job file, under --set.
    #[arg(long, value_name = "ds_config.json")]
    deepspeed: Option<PathBuf>,
    /// Override a config key, e.g. --set optimizer.lr=1e-4 (repeatable; the value is a TOML literal).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    overrides: Vec<String>,
}

impl JobArgs {
    /// The job as a stage reads it: file, then --deepspeed, then --set.
    fn load<T: serde::de::DeserializeOwned + config::Validate>(&self, overrides: &[String]) -> anyhow::Result<T> {
        config::load(self.config.as_deref(), self.deepspeed.as_deref(), overrides).context("reading the job config")
    }
}

#[derive(clap::Args, Debug)]
struct TrainArgs {
    #[command(flatten)]
    job: JobArgs,
    /// Start over instead of resuming from the run folder's checkpoint.
    #[arg(long)]
    restart: bool,
}

#[derive(clap::Args, Debug)]
struct ReasonCmd {
    #[command(flatten)]
    job: JobArgs,
    #[command(flatten)]
    reason: train::reason::ReasonArgs,
}

#[derive(clap::Args, Debug)]
struct PredictCmd {
    #[command(flatten)]
    job: JobArgs,
    #[command(flatten)]
    predict: train::predict::PredictArgs,
}

#[derive(clap::Args, Debug)]
struct EvalCmd {
    #[command(flatten)]
    job: JobArgs,
    #[command(flatten)]
    eval: train::eval::EvalArgs,
}

#[derive(clap::Args, Debug)]
struct ConfigArgs {
    #[command(flatten)]
    job: JobArgs,
    /// Whose job file: the distillation stages' (sft, cache-teacher, distill) or train-decoder's.
    #[arg(long, value_enum, default_value = "distill")]
    stage: ConfigStage,
}

#[derive(clap::ValueEnum, Clone, Copy, Debug)]
enum ConfigStage {
    Distill,
    Decoder,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let run_log = logging::init(cli.verbose, cli.quiet);
    match run(cli, &run_log) {
        Ok(code) => code,
        Err(e) if e.downcast_ref::<train::Stopped>().is_some() => {
            tracing::warn!("{e}");
            eprintln!("{e}");
            ExitCode::from(train::Stopped::EXIT_CODE)
        }
        Err(e) => {
            let message = logging::error_chain(&e);
            // Once on stderr; the run folder's JSON log (when there is one) gets it too.
            tracing::error!(target: logging::EXIT_TARGET, "{message}");
            eprintln!("error: {message}");
            // A rank that failed only because a peer went first says so, for `ogd launch` to name the peer.
            let lost_peer = e.chain().any(|c| matches!(c.downcast_ref::<ogd_parallel::ParallelError>(), Some(ogd_parallel::ParallelError::PeerExited(_))));
            if lost_peer {
                ExitCode::from(ogd_parallel::ParallelError::PEER_EXITED)
            } else {
                ExitCode::FAILURE
            }
        }
    }
}

fn distill_job(a: &TrainArgs, mode: Option<config::TrainMode>) -> anyhow::Result<config::DistillJob> {
    let mut overrides = a.job.overrides.clone();
    if let Some(m) = mode {
        // The subcommand decides the mode; an explicit override of it must agree.
        let name = format!("{m:?}").to_lowercase();
        overrides.insert(0, format!("distill.mode={name}"));
    }
    let job: config::DistillJob = a.job.load(&overrides)?;
    if let Some(m) = mode {
        anyhow::ensure!(job.distill.mode == m, "distill.mode = {:?} in the job, but the command is `{}`", job.distill.mode, format!("{m:?}").to_lowercase());
    }
    Ok(job)
}

fn run(cli: Cli, run_log: &logging::RunLog) -> anyhow::Result<ExitCode> {
    // ogd's attention kernels for every command (no cuDNN: it replans per sequence length); a job's
    // `run.attention` and a bench's `--attention` choose again.
    ogd_ops::memory::Attention::default().apply()?;
    match cli.command {
        Command::Sft(a) => train::train(&distill_job(&a, Some(config::TrainMode::Sft))?, run_log, a.restart).map(|_| ExitCode::SUCCESS),
        Command::Distill(a) => train::train(&distill_job(&a, Some(config::TrainMode::Distill))?, run_log, a.restart).map(|_| ExitCode::SUCCESS),
        Command::Reflect(a) => reflect::run(&a).map(|()| ExitCode::SUCCESS),
        Command::Serve(a) => serve_cmd::serve(&a).map(|()| ExitCode::SUCCESS),
        Command::Generate(a) => serve_cmd::generate(&a).map(|()| ExitCode::SUCCESS),
        Command::Reason(a) => {
            let job: config::DistillJob = a.job.load(&a.job.overrides)?;
            train::reason::reason(&job, &a.reason).map(|()| ExitCode::SUCCESS)
        }
        Command::Predict(a) => {
            let job: config::DecoderJob = a.job.load(&a.job.overrides)?;
            train::predict::predict(&job, &a.predict).map(|()| ExitCode::SUCCESS)
        }
        Command::Eval(a) => {
            let job: config::DecoderJob = a.job.load(&a.job.overrides)?;
            train::eval::eval(&job, &a.eval).map(|()| ExitCode::SUCCESS)
        }
        Command::TrainDecoder(a) => {
            let job: config::DecoderJob = a.job.load(&a.job.overrides)?;
            train::decoder::train_decoder(&job, run_log, a.restart).map(|_| ExitCode::SUCCESS)
        }
        Command::CacheTeacher(a) => train::cache::cache_teacher(&distill_job(&a, None)?, run_log).map(|_| ExitCode::SUCCESS),
        Command::Doctor(args) => doctor::run(&args),
        Command::Data(cmd) => data_cmd::run(&cmd).map(|()| ExitCode::SUCCESS),
        Command::Model(cmd) => model_cmd::run(&cmd).map(|()| ExitCode::SUCCESS),
        Command::Forward(args) => forward::run(&args).map(|()| ExitCode::SUCCESS),
        Command::Export(args) => export::run(&args).map(|()| ExitCode::SUCCESS),
        Command::Launch(args) => launch_cmd::run(&args).map(ExitCode::from),
        Command::Score(args) => score::run(&args).map(|()| ExitCode::SUCCESS),
        Command::Bench(cmd) => bench::run(&cmd).map(|()| ExitCode::SUCCESS),
        Command::Config(args) => {
            let sets = &args.job.overrides;
            let text = match args.stage {
                ConfigStage::Distill => toml::to_string_pretty(&args.job.load::<config::DistillJob>(sets)?)?,
                ConfigStage::Decoder => toml::to_string_pretty(&args.job.load::<config::DecoderJob>(sets)?)?,
            };
            print!("{text}");
            Ok(ExitCode::SUCCESS)
        }
    }
}
