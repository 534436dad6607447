//! `ogd`: outcome-guided distillation of driving VLMs. One binary, a subcommand per stage.

mod bench;
mod config;
mod data_cmd;
mod doctor;
mod forward;
mod logging;
mod score;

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
    /// Waymo E2E data: synthetic shards, inspection.
    #[command(subcommand)]
    Data(data_cmd::DataCommand),
    /// Run a model on saved input ids; save hidden states and logits (safetensors).
    Forward(forward::ForwardArgs),
    /// RFS and ADE of trajectories given as JSON (the official rules, f64).
    Score(score::ScoreArgs),
    /// GPU benchmarks beside their PyTorch equivalents.
    #[command(subcommand)]
    Bench(bench::BenchCommand),
    /// Show a job file as ogd reads it: defaults filled in, overrides applied, checked.
    Config(ConfigArgs),
}

/// How every stage takes its job file.
#[derive(clap::Args, Debug)]
struct JobArgs {
    /// Job file (TOML). Without it the built-in defaults are used.
    #[arg(long, value_name = "FILE.toml")]
    config: Option<PathBuf>,
    /// Override a config key, e.g. --set optimizer.lr=1e-4 (repeatable; the value is a TOML literal).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    overrides: Vec<String>,
}

#[derive(clap::Args, Debug)]
struct ConfigArgs {
    #[command(flatten)]
    job: JobArgs,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let _run_log = logging::init(cli.verbose, cli.quiet);
    match run(cli) {
        Ok(code) => code,
        Err(e) => {
            tracing::error!("{e:#}");
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> anyhow::Result<ExitCode> {
    match cli.command {
        Command::Doctor(args) => doctor::run(&args),
        Command::Data(cmd) => data_cmd::run(&cmd).map(|()| ExitCode::SUCCESS),
        Command::Forward(args) => forward::run(&args).map(|()| ExitCode::SUCCESS),
        Command::Score(args) => score::run(&args).map(|()| ExitCode::SUCCESS),
        Command::Bench(cmd) => bench::run(&cmd).map(|()| ExitCode::SUCCESS),
        Command::Config(args) => {
            let cfg: config::JobConfig =
                config::load(args.job.config.as_deref(), &args.job.overrides).context("reading the job config")?;
            print!("{}", toml::to_string_pretty(&cfg)?);
            Ok(ExitCode::SUCCESS)
        }
    }
}
