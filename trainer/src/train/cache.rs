//! `ogd cache-teacher`: the teacher, teacher-forced over prompt + reflective reasoning for every frame
//! of the reasoning set, stored token by token in the teacher cache (ogd_data::teacher_cache). A
//! rerun resumes: finished shards are kept, the frames of the unfinished one are redone.

use std::path::PathBuf;

use anyhow::{ensure, Context};
use indicatif::{ProgressBar, ProgressStyle};
use ogd_data::teacher_cache::{CacheMeta, CacheWriter, TeacherSample};
use tch::Kind;

use super::setup::{self, model_inputs};
use super::student::answer_rows;
use crate::config::DistillJob;
use crate::logging::RunLog;

fn config_hash(job: &DistillJob, teacher: &std::path::Path) -> anyhow::Result<String> {
    let cfg = std::fs::read(teacher.join("config.json")).with_context(|| format!("reading {}/config.json", teacher.display()))?;
    let adapter = match &job.model.teacher_adapter {
        Some(a) => std::fs::read(a.join("adapter_model.safetensors")).with_context(|| format!("reading the teacher adapter {}", a.display()))?,
        None => Vec::new(),
    };
    let h = setup::fnv1a(cfg.iter().chain(&adapter).chain(job.data.cameras.join(",").as_bytes()).copied());
    Ok(format!("{h:016x}"))
}

pub fn cache_teacher(job: &DistillJob, log: &RunLog) -> anyhow::Result<PathBuf> {
    let teacher_dir = job.model.teacher.clone().context("model.teacher: cache-teacher needs the teacher's model folder")?;
    // Ranks would write the same shards: one writer per cache.
    let world = ogd_parallel::World::from_env()?;
    ensure!(world.world_size == 1, "cache-teacher runs on one rank ({} launched): start it without mpirun (ranks would write the same shards)", world.world_size);
    // A resumed cache writes its later shards with the thread count of its first ones.
    super::pin_threads(&job.run, 1);
    let out = job.distill.cache.clone();
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    log.attach_run_dir(&out)?;
    let _span = tracing::info_span!("cache_teacher", teacher = %teacher_dir.display(), out = %out.display()).entered();
    let records = ogd_data::reasoning::read_set(&job.data.reasoning).with_context(|| format!("reading {}", job.data.reasoning.display()))?;
    ensure!(!records.is_empty(), "data.reasoning {}: no records", job.data.reasoning.display());
    let config_path = teacher_dir.join("config.json");
    let config: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&config_path).with_context(|| format!("reading {}", config_path.display()))?).with_context(|| format!("{}: not JSON", config_path.display()))?;
    let meta = CacheMeta {
        teacher: teacher_dir.display().to_string(),
        config_hash: config_hash(job, &teacher_dir)?,
        hidden_size: ogd_models::internvl::InternVlConfig::from_value(&config, &config_path)?.llm.hidden_size,
        hidden_dtype: job.cache.hidden_dtype,
        top_k: job.cache.top_k,
    };
    // Every shard already there is checked (size, CRC-32C); damaged ones are recomputed below.
    let mut writer = CacheWriter::open(&out, meta, job.cache.shard_tokens)?;
    if !writer.repaired.is_empty() {
        let names: Vec<String> = writer.repaired.iter().map(|(f, why)| format!("{f} ({why})")).collect();
        tracing::warn!("teacher cache {}: recomputing {} damaged shard(s): {}", out.display(), names.len(), names.join("; "));
    }
    let todo: Vec<usize> = (0..records.len()).filter(|&i| !writer.contains(&records[i].frame)).collect();
    if todo.is_empty() && writer.is_complete() {
        tracing::info!("teacher cache {} complete ({} shards, every one checked): nothing to do", out.display(), writer.shards());
        return Ok(out);
    }
    let device = job.run.device.resolve("run.device")?;
    let kind = setup::kind_of(job, device);
    let tok = setup::load_tokenizer(&setup::tokenizer_path(job, &teacher_dir), &teacher_dir)?;
    let opts = setup::input_options(&job.data);
    let mut teacher = setup::load_model(&teacher_dir, kind, device, &tok)?;
    if let Some(a) = &job.model.teacher_adapter {
        let l = ogd_models::lora::load_peft(&mut teacher, a).with_context(|| format!("model.teacher_adapter {}", a.display()))?;
        ogd_models::lora::merge(&mut teacher, true)?;
        tracing::info!(r = l.r, "teacher adapter {} merged", a.display());
    }
    ensure!(teacher.cfg.llm.hidden_size == writer.hidden_size(), "{}: hidden_size {} in config.json, {} in the model", teacher_dir.display(), writer.hidden_size(), teacher.cfg.llm.hidden_size);
    tracing::info!(frames = records.len(), cached = records.len() - todo.len(), "teacher cache {}", out.display());
    let bar = ProgressBar::new(todo.len() as u64);
    bar.set_style(ProgressStyle::with_template("cache-teacher [{bar:30}] {pos}/{len} frames {per_sec} eta {eta}").expect("template").progress_chars("=> "));
    let lm = &teacher.language_model;
    let head = lm.lm_head.as_ref().unwrap_or(&lm.embed_tokens);
    let recs = std::sync::Arc::new(records);
    let (r2, t2, o2) = (recs.clone(), tok.clone(), opts.clone());
    let loader = ogd_data::loader::Loader::new(todo, job.data.prefetch, move |i| ogd_data::sample::student_sample(&r2[i], &t2, &o2));
    for (i, sample) in loader {
        let s = sample.with_context(|| format!("frame {}", recs[i].frame))?;
        let (ids, px) = model_inputs(&s, kind, device)?;
        // The final-norm hidden states; logits only at the answer rows (below), never the whole [S, V].
        let h = tch::no_grad(|| lm.norm.forward(&lm.body(&teacher.embed(&ids, Some(&px))?)?))?;
        let h_r = answer_rows(&h, &s);
        let top_k = if job.cache.top_k > 0 {
            let logits = tch::no_grad(|| h_r.linear::<tch::Tensor>(head, None)).to_kind(Kind::Float);
            let (v, idx) = logits.topk(job.cache.top_k, -1, true, true);
            Some((idx, v))
        } else {
            None
        };
        let before = writer.shards();
        writer.add(TeacherSample { id: s.id.clone(), tokens: tch::Tensor::from_slice(&s.answer_ids), hidden: h_r, top_k })?;
        if writer.shards() > before {
            super::fault_point("shards", writer.shards() as u64);
        }
        bar.inc(1);
    }
    let m = writer.finish()?;
    bar.finish_and_clear();
    tracing::info!(shards = m.shards.len(), samples = m.shards.iter().map(|s| s.samples.len()).sum::<usize>(), "teacher cache {} complete", out.display());
    Ok(out)
}
