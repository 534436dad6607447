//! `ogd reason`: the student's reasoning for every frame of a reasoning set, written as a new reasoning
//! set. This is what the RealNum decoder reads at inference, so it is what the decoder should train
//! on (paper section 3.4: the student only infers during the decoder's training). Greedy decoding
//! from the student's prompt (no expert trajectory in it); resumable: frames already in `--out` are
//! skipped, and each record is one appended line.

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
}

/// Reason about each frame of the input set with the job's student (`model.student`, `data.*`,
/// `run.device`).
pub fn reason(job: &DistillJob, a: &ReasonArgs) -> anyhow::Result<()> {
    let input = a.input.clone().unwrap_or_else(|| job.data.reasoning.clone());
    let _span = tracing::info_span!("reason", input = %input.display(), out = %a.out.display()).entered();
    ensure!(input != a.out, "--out {} is the input set: write the student's reasoning to another file", a.out.display());
    let device = student::device_of(job.run.device)?;
    let kind = student::kind_of(job, device);
    super::pin_threads(&job.run, 1);
    let tok = student::load_tokenizer(&student::tokenizer_path(job, &job.model.student), &job.model.student)?;
    let opts = student::input_options(&job.data);
    let mut model = student::load_model(&job.model.student, kind, device, &tok)?;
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
    let bar = ProgressBar::new(records.len() as u64);
    bar.set_style(ProgressStyle::with_template("reason [{bar:30}] {pos}/{len} frames {per_sec} eta {eta}").expect("template").progress_chars("=> "));
    let (mut written, mut present) = (0u64, 0u64);
    for rec in &records {
        bar.inc(1);
        if out.contains(&rec.frame) {
            present += 1;
            continue;
        }
        let sample = student_sample(rec, &tok, &opts).with_context(|| format!("frame {} of {}", rec.frame, input.display()))?;
        let ids: Vec<u32> = student::greedy(&model, &sample, &tok, a.max_new_tokens)?.into_iter().map(|t| t as u32).collect();
        let reasoning = tok.decode(&ids, true)?.trim().to_string();
        out.append(&ReasoningRecord { reasoning, teacher: name.clone(), prompt_version: "student-v1".into(), ..rec.clone() })?;
        written += 1;
    }
    out.sync()?;
    bar.finish_and_clear();
    tracing::info!(written, skipped_present = present, "the student's reasoning set {} has {} frames", a.out.display(), out.len());
    Ok(())
}
