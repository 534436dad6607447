//! The offline distillation pipeline end to end on tiny models, through the binary: synthetic world
//! -> template reasoning -> sft a tiny teacher -> cache it (killed and resumed) -> distill a tiny
//! student (killed and resumed), and what must fail loudly (a corrupted cache shard).

use crate::common::{json, latest_checkpoint, loss_gap, metrics, mpirun, ok, ok_together, run, tensors_difference};

#[test]
fn tiny_teacher_to_tiny_student() {
    let dir = ogd_tests::Scratch::new("distill-test");
    let d = |p: &str| dir.join(p).display().to_string();
    let tok = "tests/fixtures/tokenizer/tokenizer.json";

    ok(&["-q", "data", "synth", "--out", &d("frames"), "--frames", "24", "--seed", "7", "--split", "val", "--frames-per-shard", "12"]);
    ok(&["-q", "data", "reflect", "--input", &d("frames/val_*"), "--out", &d("reasoning.jsonl")]);
    ok(&["-q", "model", "init", "--config", "jobs/tiny/teacher-config.json", "--out", &d("teacher"), "--tokenizer", tok, "--seed", "1", "--std", "0.15"]);
    ok(&["-q", "model", "init", "--config", "jobs/tiny/student-config.json", "--out", &d("student"), "--tokenizer", tok, "--seed", "2", "--std", "0.15"]);
    let paths = [
        format!("run.out_dir={}", d("runs")),
        format!("data.reasoning={}", d("reasoning.jsonl")),
        format!("distill.cache={}", d("cache")),
        format!("model.teacher={}", d("teacher")),
        format!("model.teacher_adapter={}", d("runs/sft-teacher/final/adapter")),
    ];
    let with = |cmd: &str, job: &str, extra: &[String]| -> Vec<String> {
        let mut v: Vec<String> = vec!["-q".into(), cmd.into(), "--config".into(), job.into()];
        for s in paths.iter().chain(extra) {
            v.push("--set".into());
            v.push(s.clone());
        }
        v
    };

    // sft the teacher: its training loss falls. (6 of the job's 12 epochs: enough for the checks below.)
    let sft = with("sft", "jobs/sft-tiny.toml", &[format!("model.student={}", d("teacher")), "distill.generate_eval=0".into(), "schedule.epochs=6".into()]);
    ok(&sft);
    let m = metrics(&dir.join("runs/sft-teacher/metrics.jsonl"));
    let first = m[0]["loss"].as_f64().unwrap();
    let last = m.iter().rev().find(|l| l.get("loss").is_some()).unwrap()["loss"].as_f64().unwrap();
    eprintln!("teacher sft loss {first:.3} -> {last:.3}");
    assert!(last < 0.5 * first, "sft loss {first} -> {last}");

    // cache-teacher, killed after its first shard, then resumed: the shard is kept as it was.
    let student = format!("model.student={}", d("student"));
    let ca = with("cache-teacher", "jobs/distill-tiny.toml", &[student.clone(), "cache.shard_tokens=1000".into()]);
    let o = run(&ca, &[("OGD_FAULT", "shards:1")]);
    assert_eq!(o.status.code(), Some(86), "{}", String::from_utf8_lossy(&o.stderr));
    let manifest = json(&dir.join("cache/manifest.json"));
    assert_eq!(manifest["shards"].as_array().unwrap().len(), 1);
    assert_eq!(manifest["complete"], false);
    let shard0 = dir.join("cache/shard-00000.safetensors");
    let (bytes0, time0) = (std::fs::read(&shard0).unwrap(), std::fs::metadata(&shard0).unwrap().modified().unwrap());
    ok(&ca);
    let manifest = json(&dir.join("cache/manifest.json"));
    assert_eq!(manifest["complete"], true);
    let shards = manifest["shards"].as_array().unwrap();
    assert!(shards.len() > 2);
    assert_eq!(shards.iter().map(|s| s["samples"].as_array().unwrap().len()).sum::<usize>(), 24);
    assert_eq!(std::fs::read(&shard0).unwrap(), bytes0);
    assert_eq!(std::fs::metadata(&shard0).unwrap().modified().unwrap(), time0, "a finished shard was rewritten");

    // A flipped bit in a shard of a copy of the cache: distill stops and names the shard.
    let bad = dir.join("bad-cache");
    std::fs::create_dir_all(&bad).unwrap();
    for e in std::fs::read_dir(dir.join("cache")).unwrap() {
        let p = e.unwrap().path();
        std::fs::copy(&p, bad.join(p.file_name().unwrap())).unwrap();
    }
    let victim = bad.join("shard-00001.safetensors");
    let mut b = std::fs::read(&victim).unwrap();
    let n = b.len();
    b[n - 10] ^= 1;
    std::fs::write(&victim, b).unwrap();
    let o = run(&with("distill", "jobs/distill-tiny.toml", &[student.clone(), format!("distill.cache={}", bad.display()), "run.name=bad".into(), "distill.generate_eval=0".into()]), &[]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("shard-00001.safetensors") && err.contains("checksum"), "{err}");

    // Every run compared below computes on 1 thread, so its float sums have one order on any
    // machine and the same run gives the same bits. distill, killed at step 15 (after the
    // checkpoint at step 10) and resumed, ends where an uninterrupted run ends, bit for bit, and
    // logs each step once.
    let short = ["schedule.epochs=6".to_string(), "distill.save_every=10".into(), "distill.eval_every=10".into(), "run.threads=1".into()];
    let mut resumed: Vec<String> = vec![student.clone(), "run.name=resumed".into()];
    resumed.extend(short.iter().cloned());
    let ra = with("distill", "jobs/distill-tiny.toml", &resumed);
    let o = run(&ra, &[("OGD_FAULT", "steps:15")]);
    assert_eq!(o.status.code(), Some(86), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(json(&latest_checkpoint(&dir.join("runs/resumed")).join("state.json"))["step"], 10);
    // The uninterrupted run, and the offloaded one compared further down, train beside the resumed one.
    // It also times two steps phase by phase (`run.phases`): the edges' synchronisation must not
    // change a bit of what it computes (it is held to the resumed run below).
    let mut straight: Vec<String> = vec![student.clone(), "run.name=straight".into(), "distill.generate_eval=0".into(), "run.phases=2".into()];
    straight.extend(short.iter().cloned());
    let mut off: Vec<String> = vec![student.clone(), "run.name=offloaded".into(), "distill.generate_eval=0".into(), "parallel.zero_optimization.offload_param.device=cpu".into(), "parallel.zero_optimization.offload_optimizer.device=cpu".into()];
    off.extend(short.iter().cloned());
    // Two samples a forward (`parallel.train_micro_batch_size_per_gpu`: right-padded, one [2, T] pass).
    let mut packed: Vec<String> = vec![student.clone(), "run.name=packed".into(), "distill.generate_eval=0".into(), "parallel.train_micro_batch_size_per_gpu=2".into()];
    packed.extend(short.iter().cloned());
    ok_together(&[&ra, &with("distill", "jobs/distill-tiny.toml", &straight), &with("distill", "jobs/distill-tiny.toml", &off), &with("distill", "jobs/distill-tiny.toml", &packed)]);
    // Resuming under other settings is refused, naming them, and the run is left as it was.
    let kept = |p: &str| std::fs::read(dir.join("runs/resumed").join(p)).unwrap();
    let latest = latest_checkpoint(&dir.join("runs/resumed"));
    let state = latest.strip_prefix(dir.join("runs/resumed")).unwrap().join("state.json");
    let state = state.to_str().unwrap();
    let (state_before, job_before) = (kept(state), kept("job.json"));
    let mut changed = resumed.clone();
    changed.extend(["lora.r=8".to_string(), "optimizer.lr=0.5".into(), "distill.eval_every=5".into()]);
    let o = run(&with("distill", "jobs/distill-tiny.toml", &changed), &[]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("lora.r: 16 -> 8") && err.contains("optimizer.lr: 0.01 -> 0.5") && err.contains("--restart"), "{err}");
    assert!(!err.contains("eval_every"), "a cadence change is allowed on resume: {err}");
    assert!(kept(state) == state_before && kept("job.json") == job_before, "a refused resume changed the run");
    // The phased steps' table: the step loop's phases under one "step" row, the model's inside each
    // sample, no child longer than its parent, and the top-level rows adding up to the step.
    let phases = json(&dir.join("runs/straight/phases.json"));
    let rows: std::collections::HashMap<String, f64> = phases["phases"].as_array().unwrap().iter().map(|r| (r["phase"].as_str().unwrap().to_string(), r["ms_per_step"].as_f64().unwrap())).collect();
    for p in ["step", "step/load", "step/sample", "step/sample/forward", "step/sample/backward", "step/sample/loss", "step/accumulate", "step/clip", "step/optimizer", "step/metrics", "step/unphased"] {
        assert!(rows.contains_key(p), "run.phases: no row {p} in {rows:?}");
    }
    for (p, ms) in &rows {
        if let Some((parent, _)) = p.rsplit_once('/') {
            assert!(*ms <= rows[parent] * 1.0001 + 1e-6, "run.phases: {p} ({ms} ms) exceeds {parent} ({} ms)", rows[parent]);
        }
    }
    let top: f64 = rows.iter().filter(|(p, _)| p.matches('/').count() == 1).map(|(_, ms)| ms).sum();
    assert!((top - rows["step"]).abs() <= 1e-3 * rows["step"] + 1e-6, "run.phases: the top-level rows add to {top} ms, the step is {} ms", rows["step"]);
    assert!(rows["step/sample"] > 0.5 * rows["step"], "run.phases: the samples' losses are most of a step: {rows:?}");
    let adapter = |name: &str| dir.join(format!("runs/{name}/final/adapter/adapter_model.safetensors"));
    let gap = tensors_difference(&adapter("resumed"), &adapter("straight"));
    assert!(gap == 0.0, "the resumed run's adapter differs from the uninterrupted run's by {gap:.2e} (same run, same thread count: it must be bit-identical)");

    // What the run trained, in both of the Python side's forms: `ogd export` from the run folder (its
    // final/, the base named by the adapter's config) writes the PEFT adapter and the merged model,
    // whose logits equal the base's with the adapter applied.
    ok(&["-q", "export", "--checkpoint", &d("runs/straight"), "--merged", &d("merged"), "--peft", &d("peft")]);
    assert!(dir.join("peft/adapter_config.json").exists() && dir.join("merged/config.json").exists());
    let ids = tch::Tensor::from_slice(&[50i64, 90, 170, 30, 40, 20, 110, 80]).view([2, 4]); // text only (5 is <IMG_CONTEXT>)
    ogd_checkpoints::safetensors::save(&dir.join("ids.safetensors"), &[("input_ids", &ids)], None).unwrap();
    ok(&["-q", "forward", "--model", &d("student"), "--adapter", &d("runs/straight/final/adapter"), "--input", &d("ids.safetensors"), "--out", &d("with-adapter.safetensors")]);
    ok(&["-q", "forward", "--model", &d("merged"), "--input", &d("ids.safetensors"), "--out", &d("merged.safetensors")]);
    let gap = tensors_difference(&dir.join("merged.safetensors"), &dir.join("with-adapter.safetensors"));
    assert!(gap < 1e-5, "the merged export's logits differ from base + adapter by {gap:.2e}");

    // The same training arranged otherwise (layer weights and optimizer state offloaded, 2 ranks,
    // ZeRO-3) sums in another order, and Adam turns a rounding-size change in a near-zero gradient
    // into a whole step for that element: adapters then differ by a lottery (docs/config.md), so
    // these runs are held to the training they did. Their per-step losses track the reference run
    // within 1e-3, and whether the adapters are bit-identical is reported.
    let same_training = |what: &str, name: &str, reference: &str| {
        let (g, d) = (loss_gap(&dir.join("runs").join(name), &dir.join("runs").join(reference)), tensors_difference(&adapter(name), &adapter(reference)));
        assert!(g < 1e-3, "{what}: the per-step loss differs from the {reference} run's by up to {g:.2e} (adapters {d:.2e} apart)");
        eprintln!("{what}: losses within {g:.1e}, adapters {}", if d == 0.0 { "bit-identical".to_string() } else { format!("{d:.2e} apart") });
    };

    // The same run with the LLM's layer weights and the optimizer state offloaded to host memory
    // (layer store + host AdamW), trained above.
    same_training("offloaded vs resident", "offloaded", "straight");
    // Micro-batches of two samples packed into one forward, against one sample a forward.
    same_training("2 samples a forward vs 1", "packed", "straight");

    // The same run data-parallel over 2 MPI ranks (each takes half of every global batch; gradients
    // summed over ranks).
    let two_ranks = |name: &str, extra: &[&str]| {
        let mut v: Vec<String> = vec![student.clone(), format!("run.name={name}"), "distill.generate_eval=0".into()];
        v.extend(short.iter().cloned());
        v.extend(extra.iter().map(|s| s.to_string()));
        let o = mpirun(2, &with("distill", "jobs/distill-tiny.toml", &v));
        assert!(o.status.success(), "2-rank distill {name} failed ({:?}):\n{}", o.status.code(), String::from_utf8_lossy(&o.stderr));
        let s = json(&dir.join(format!("runs/{name}/summary.json")));
        assert_eq!(s["ranks"], 2);
        s
    };
    let zero0 = two_ranks("two-ranks", &[]);
    same_training("2 ranks vs 1", "two-ranks", "straight");

    // ZeRO-3 over the same 2 ranks: each keeps half of every layer's weights and gathers a layer for
    // its turn; the last, uneven batch (19 samples in batches of 4) and the 5 held-out ones make the
    // rank with fewer samples run weightless passes. It trains as stage 0 does.
    let zero3 = two_ranks("zero3", &["parallel.zero_optimization.stage=3"]);
    let (b0, b3) = (zero0["layer_weight_bytes_per_rank"].as_f64().unwrap(), zero3["layer_weight_bytes_per_rank"].as_f64().unwrap());
    assert!(b3 > 0.0 && b3 <= 0.51 * b0, "ZeRO-3 keeps {b3} bytes of layer weights per rank, stage 0 {b0}");
    same_training("ZeRO-3 vs stage 0 over 2 ranks", "zero3", "two-ranks");
    // ZeRO-2: the LoRA optimizer state partitioned, its gradients reduce-scattered.
    two_ranks("zero2", &["parallel.zero_optimization.stage=2"]);
    same_training("ZeRO-2 vs stage 0 over 2 ranks", "zero2", "two-ranks");

    // Distillation worked: the loss fell, and greedy reasoning on held-out frames follows the
    // teacher's tokens more closely than before training.
    let m = metrics(&dir.join("runs/resumed/metrics.jsonl"));
    let steps: Vec<u64> = m.iter().filter_map(|l| l.get("loss").map(|_| l["step"].as_u64().unwrap())).collect();
    assert_eq!(steps, (1..=30).collect::<Vec<_>>(), "each step logged once across the kill");
    let first = m[0]["loss"].as_f64().unwrap();
    let last = m.iter().rev().find(|l| l.get("loss").is_some()).unwrap()["loss"].as_f64().unwrap();
    assert!(last < 0.6 * first, "distill loss {first} -> {last}");
    assert!(m.iter().any(|l| l["embed"].as_f64().unwrap_or(0.0) > 0.0) && m.iter().any(|l| l["kl"].as_f64().unwrap_or(0.0) > 0.0));
    let s = json(&dir.join("runs/resumed/summary.json"));
    let (before, after) = (s["agreement_before"].as_f64().unwrap(), s["agreement_after"].as_f64().unwrap());
    eprintln!("distill loss {first:.3} -> {last:.3}, greedy agreement with the teacher {before:.3} -> {after:.3}");
    assert!(after > before, "greedy agreement with the teacher: {before} before, {after} after");
}
