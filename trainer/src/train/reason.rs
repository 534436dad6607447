//! `ogd reason`: the student's reasoning for every frame of a reasoning set, written as a new reasoning
//! set. This is what the RealNum decoder reads at inference, so it is what the decoder should train
//! on (paper section 3.4: the student only infers during the decoder's training). Greedy decoding
//! from the student's prompt (no expert trajectory in it), `--batch` frames decoded together (a
//! window of frames is sorted by prompt length first, so a batch pads little) by the `--decode` path
//! (`ogd_models::decode`, each tested equal to the plain loop's tokens on the CPU); resumable: frames already in
//! `--out` are skipped, and each record is one appended line, written in the input's order.

use super::setup;
use std::path::PathBuf;

use anyhow::{ensure, Context};
use indicatif::{ProgressBar, ProgressStyle};
use ogd_data::reasoning::{read_set, ReasoningRecord, SetWriter};
use ogd_data::sample::student_sample;
use ogd_models::lora;

use super::student;
use crate::config::DistillJob;

#[derive(clap::Args, Debug)]
pub struct ReasonArgs {
    /// The student's PEFT adapter (a distill run's `final/adapter`); without it, the base model.
    #[arg(long)]
    pub adapter: Option<PathBuf>,
    /// The reasoning set whose frames to reason about (default: the job's `data.reasoning`).
    #[arg(long)]
    pub input: Option<PathBuf>,
    /// The student's reasoning set (JSONL), created or extended.
    #[arg(long)]
    pub out: PathBuf,
    #[arg(long, default_value_t = 256)]
    pub max_new_tokens: usize,
    /// Frames decoded together.
    #[arg(long, default_value_t = 8)]
    pub batch: usize,
    /// How the student decodes: plain (the KV-cache loop), static (a preallocated cache, the step
    /// of fixed shape), graph (that step as a CUDA graph; static on the CPU), fused (graph with q, k, v
    /// as one GEMM and fewer kernels a layer: docs/models.md "Decode paths"; the default, held to the
    /// plain loop's tokens by the CPU tests and in f32 at the 8B shape on an H200, 9-12x transformers').
    #[arg(long, default_value = "fused")]
    pub decode: ogd_models::decode::Decode,
    #[command(flatten)]
    pub decode_kernels: crate::config::DecodeKernelArgs,
}

/// Reason about each frame of the input set with the job's student (`model.student`, `data.*`,
/// `run.device`).
pub fn reason(job: &DistillJob, a: &ReasonArgs) -> anyhow::Result<()> {
    let input = a.input.clone().unwrap_or_else(|| job.data.reasoning.clone());
    let _span = tracing::info_span!("reason", input = %input.display(), out = %a.out.display()).entered();
    ensure!(input != a.out, "--out {} is the input set: write the student's reasoning to another file", a.out.display());
    let device = job.run.device.resolve("run.device")?;
    let kind = setup::kind_of(job, device);
    super::pin_threads(&job.run, 1);
    let tok = setup::load_tokenizer(&setup::tokenizer_path(job, &job.model.student), &job.model.student)?;
    let opts = setup::input_options(&job.data);
    let mut model = setup::load_model(&job.model.student, kind, device, &tok)?;
    let name = match &a.adapter {
        Some(dir) => {
            lora::load_peft(&mut model, dir).with_context(|| format!("loading the adapter {}", dir.display()))?;
            format!("student:{}+{}", job.model.student.display(), dir.display())
        }
        None => format!("student:{}", job.model.student.display()),
    };
    let records = read_set(&input).with_context(|| format!("reading the reasoning set {}", input.display()))?;
    if let Some(dir) = a.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let mut out = SetWriter::open(&a.out)?;
    ensure!(a.batch > 0, "--batch 0: give at least 1 frame per batch");
    model.language_model.decode = a.decode;
    a.decode_kernels.apply();
    let bar = ProgressBar::new(records.len() as u64);
    bar.set_style(ProgressStyle::with_template("reason [{bar:30}] {pos}/{len} frames {per_sec} {msg} eta {eta}").expect("template").progress_chars("=> "));
    let pending: Vec<&ReasoningRecord> = records.iter().filter(|r| !out.contains(&r.frame)).collect();
    let present = (records.len() - pending.len()) as u64;
    bar.inc(present);
    let (mut written, mut tokens) = (0u64, 0u64);
    let started = std::time::Instant::now();
    // A window of a few batches is tokenized (with its tiles) at once, sorted by prompt length and
    // decoded batch by batch; its records are then appended in the input's order.
    for window in pending.chunks(a.batch * 4) {
        let samples = window.iter().map(|rec| student_sample(rec, &tok, &opts).with_context(|| format!("frame {} of {}", rec.frame, input.display()))).collect::<anyhow::Result<Vec<_>>>()?;
        let mut order: Vec<usize> = (0..samples.len()).collect();
        order.sort_by_key(|&i| samples[i].prompt_ids.len());
        let mut answers: Vec<Vec<i64>> = vec![Vec::new(); samples.len()];
        for batch in order.chunks(a.batch) {
            let got = student::greedy_batch(&model, &batch.iter().map(|&i| &samples[i]).collect::<Vec<_>>(), &tok, a.max_new_tokens)?;
            for (&i, ids) in batch.iter().zip(got) {
                tokens += ids.len() as u64;
                answers[i] = ids;
            }
            bar.set_message(format!("{:.0} tokens/s", tokens as f64 / started.elapsed().as_secs_f64().max(1e-9)));
        }
        for (rec, ids) in window.iter().zip(answers) {
            let ids: Vec<u32> = ids.into_iter().map(|t| t as u32).collect();
            let reasoning = tok.decode(&ids, true)?.trim().to_string();
            out.append(&ReasoningRecord { reasoning, teacher: name.clone(), prompt_version: "student-v1".into(), ..(*rec).clone() })?;
            written += 1;
            bar.inc(1);
        }
    }
    out.sync()?;
    bar.finish_and_clear();
    if written == 0 {
        tracing::info!("the student's reasoning set {} is complete ({} frames): nothing to do", a.out.display(), out.len());
        return Ok(());
    }
    tracing::info!(written, skipped_present = present, tokens, decode = %a.decode, batch = a.batch, "the student's reasoning set {} has {} frames", a.out.display(), out.len());
    Ok(())
}
