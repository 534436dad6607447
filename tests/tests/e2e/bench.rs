//! The step benchmarks' whole chain on the CPU, on tiny shapes: `ogd bench model|distill|decoder --device cpu`
//! and their PyTorch references (scripts/reference/bench_*_hf.py) build the same problem (the same
//! trainable parameters, sequence and model FLOPs), write the same report fields, and bench_table.py tabulates them.
//! The timings mean nothing here; the GPU run (scripts/gpu-check.sh) uses the same code.

use std::path::{Path, PathBuf};
use std::process::Command;

use ogd_tests::Scratch;
use serde_json::Value;

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap().to_path_buf()
}

fn ok(c: &mut Command, what: &str) -> String {
    let o = c.current_dir(repo()).output().unwrap_or_else(|e| panic!("{what}: {e}"));
    assert!(o.status.success(), "{what} failed:\n{}\n{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
    String::from_utf8_lossy(&o.stdout).into_owned()
}

fn report(p: &Path) -> Value {
    // Python's json writes NaN for the memory it cannot measure on the CPU.
    serde_json::from_str(&std::fs::read_to_string(p).unwrap().replace("NaN", "null")).unwrap()
}

fn same_problem(ours: &Value, theirs: &Value) {
    for k in ["impl", "card", "step_s", "tokens_per_s", "tflops", "peak_allocated_gib", "peak_reserved_gib", "loss"] {
        assert!(ours.get(k).is_some() && theirs.get(k).is_some(), "report field `{k}` missing: {ours} / {theirs}");
    }
    for k in ["layers", "hidden", "batch", "seq", "lora_r", "trainable_params"] {
        assert_eq!(ours[k], theirs[k], "`{k}` differs between ogd and the PyTorch reference: {ours} / {theirs}");
    }
    // The same model FLOPs per step (the MFU of both is counted alike: docs/benchmarks.md).
    let (a, b) = (ours["flops"].as_f64().unwrap(), theirs["flops"].as_f64().unwrap());
    assert!(a > 0.0 && (a - b).abs() <= 1e-9 * b, "model FLOPs per step: ogd {a}, PyTorch {b}");
    assert!(ours["loss"].as_f64().unwrap().is_finite() && ours["tokens_per_s"].as_f64().unwrap() > 0.0);
}

/// A bench report's `--phases` breakdown has each of `want` (paths), every phase at most its parent's
/// time, and the top-level step no longer than the phased step's wall time.
fn breakdown_holds(report: &Value, want: &[&str]) {
    let b = &report["breakdown"];
    let phases = b["phases"].as_array().unwrap_or_else(|| panic!("no breakdown in {report}"));
    let ms = |p: &str| phases.iter().find(|x| x["phase"] == p).map(|x| x["ms_per_step"].as_f64().unwrap());
    for p in want {
        assert!(ms(p).is_some(), "phase {p} missing from {phases:?}");
    }
    for x in phases {
        let path = x["phase"].as_str().unwrap();
        if let Some((parent, _)) = path.rsplit_once('/') {
            let (own, up) = (x["ms_per_step"].as_f64().unwrap(), ms(parent).unwrap_or_else(|| panic!("{path} has no parent row")));
            assert!(own <= up * 1.0001 + 1e-6, "{path} ({own} ms) exceeds {parent} ({up} ms)");
        }
    }
    assert!(ms("step").unwrap() <= b["phased_step_ms"].as_f64().unwrap() * 1.0001 + 1e-6);
}

#[test]
fn step_benchmarks_and_their_references_agree_on_the_problem() {
    let dir = Scratch::new("bench-test");
    let d = |p: &str| dir.join(p).display().to_string();
    // A Qwen2 decoder of the tiny student's shape.
    let student: Value = serde_json::from_str(&std::fs::read_to_string(repo().join("jobs/tiny/student-config.json")).unwrap()).unwrap();
    std::fs::write(dir.join("qwen2.json"), student["llm_config"].to_string()).unwrap();

    let py = ogd_tests::python();
    ok(&mut ogd_tests::ogd(&["-q", "bench", "model", "--device", "cpu", "--config", &d("qwen2.json"), "--seq", "32", "--iters", "1", "--json", &d("model-ogd.json")]), "ogd bench model");
    ok(Command::new(&py).args(["scripts/reference/bench_model_hf.py", "--config", &d("qwen2.json"), "--seq", "32", "--iters", "1", "--json", &d("model-hf.json")]), "bench_model_hf.py");
    let (ours, theirs) = (report(&dir.join("model-ogd.json")), report(&dir.join("model-hf.json")));
    same_problem(&ours, &theirs);
    assert_eq!(ours["seq"], 32);
    // RoPE by rotate_half (`--rope-rotate-half`, the comparison row) computes the roll's bits.
    ok(&mut ogd_tests::ogd(&["-q", "bench", "model", "--device", "cpu", "--config", &d("qwen2.json"), "--seq", "32", "--iters", "1", "--rope-rotate-half", "--json", &d("model-ogd-rotate-half.json")]), "ogd bench model --rope-rotate-half");
    let half = report(&dir.join("model-ogd-rotate-half.json"));
    assert_eq!((half["rope"].as_str(), ours["rope"].as_str()), (Some("rotate_half"), Some("roll")));
    assert_eq!(half["losses"], ours["losses"], "the same step losses bit for bit");
    // NeMo's setup (no recompute) with ogd's chunked loss: the same problem and, on the same random
    // model and ids, the same loss as the checkpointed whole-logits step (bf16 rounding apart).
    ok(&mut ogd_tests::ogd(&["-q", "bench", "model", "--device", "cpu", "--config", &d("qwen2.json"), "--seq", "32", "--iters", "1", "--no-checkpointing", "--chunk", "8", "--phases", "1", "--json", &d("model-ogd-nemo.json")]), "ogd bench model --no-checkpointing --chunk 8");
    ok(Command::new(&py).args(["scripts/reference/bench_model_hf.py", "--config", &d("qwen2.json"), "--seq", "32", "--iters", "1", "--no-checkpointing", "--json", &d("model-hf-nemo.json")]), "bench_model_hf.py --no-checkpointing");
    let (nemo, nemo_hf) = (report(&dir.join("model-ogd-nemo.json")), report(&dir.join("model-hf-nemo.json")));
    same_problem(&nemo, &nemo_hf);
    let (l0, l1) = (ours["loss"].as_f64().unwrap(), nemo["loss"].as_f64().unwrap());
    assert!((l0 - l1).abs() <= 1e-2 * l0.abs(), "the chunked loss without recompute {l1} is not the checkpointed whole-logits loss {l0}");
    assert!(nemo["impl"].as_str().unwrap().contains("no recompute, chunked loss"), "{nemo}");
    // Without recompute the backward is one autograd call: no recompute or per-layer grad phases.
    breakdown_holds(&nemo, &["step/embed", "step/forward/attention", "step/forward/mlp", "step/forward/norm", "step/loss", "step/backward"]);
    let phases = nemo["breakdown"]["phases"].as_array().unwrap();
    assert!(!phases.iter().any(|p| p["phase"].as_str().unwrap().contains("recompute")), "{phases:?}");
    assert!(!nemo_hf["impl"].as_str().unwrap().contains("checkpointing"), "{nemo_hf}");

    let shape = ["--teacher-hidden", "96", "--text", "60", "--reasoning", "40", "--tiles", "1", "--iters", "1"];
    let mut args = vec!["-q", "bench", "distill", "--device", "cpu", "--model-config", "jobs/tiny/student-config.json", "--chunk", "16", "--phases", "1"];
    args.extend(shape);
    let out = d("distill-ogd.json");
    args.extend(["--json", &out]);
    let printed = ok(&mut ogd_tests::ogd(&args), "ogd bench distill");
    assert!(printed.contains("chunk 16): dL/dh rel err"), "{printed}");
    let cfg = repo().join("jobs/tiny/student-config.json").display().to_string();
    let hf_json = d("distill-hf.json");
    let mut hf = vec!["scripts/reference/bench_distill_hf.py", "--config", &cfg, "--json", &hf_json];
    hf.extend(shape);
    ok(Command::new(&py).args(&hf), "bench_distill_hf.py");
    let (ours, theirs) = (report(&dir.join("distill-ogd.json")), report(&dir.join("distill-hf.json")));
    same_problem(&ours, &theirs);
    // The tiny model's tile: (image_size / patch_size)^2 patches x downsample_ratio^2 after pixel shuffle.
    let v = &student["vision_config"];
    let grid = v["image_size"].as_u64().unwrap() / v["patch_size"].as_u64().unwrap();
    let r = student["downsample_ratio"].as_f64().unwrap();
    let tile = ((grid * grid) as f64 * r * r) as u64 + 2;
    assert_eq!(ours["seq"], 60 - 40 + tile + 40, "text + one tile (<img> {} </img>) + reasoning", tile - 2);
    assert!(ours["chunked_vs_naive_rel_err"].as_f64().unwrap() <= 1e-3);
    // --phases: where the step's time went, each phase holding its children.
    breakdown_holds(&ours, &["step/embed", "step/forward/attention", "step/forward/mlp", "step/loss", "step/backward/recompute/attention", "step/backward/grad", "step/optimizer"]);
    // --dtype f32: the reference the GPU check holds bf16's and FP8's losses to; FP8 refuses it.
    let f32_out = d("distill-ogd-f32.json");
    let mut f32_args = vec!["-q", "bench", "distill", "--device", "cpu", "--model-config", "jobs/tiny/student-config.json", "--chunk", "16", "--dtype", "f32", "--json", &f32_out];
    f32_args.extend(shape);
    ok(&mut ogd_tests::ogd(&f32_args), "ogd bench distill --dtype f32");
    let f32_report = report(&dir.join("distill-ogd-f32.json"));
    assert_eq!(f32_report["dtype"], "Float", "{f32_report}");
    let (lb, lf) = (ours["losses"][0].as_f64().unwrap(), f32_report["losses"][0].as_f64().unwrap());
    assert!(lb != lf && (lb - lf).abs() <= 1e-2 * lf.abs(), "bf16's first loss {lb} against f32's {lf}");
    let refused = ogd_tests::ogd(&[f32_args.as_slice(), &["--fp8-base", "all"]].concat()).output().unwrap();
    assert!(!refused.status.success() && String::from_utf8_lossy(&refused.stderr).contains("does not go with --dtype f32"), "{}", String::from_utf8_lossy(&refused.stderr));

    // Two samples a step, accumulated one by one and packed into one forward (`--micro-batch 2`):
    // the same loss (bf16 on the CPU: within 2e-2), each beside the reference doing the same.
    let two = |mb: &str, name: &str| -> serde_json::Value {
        let mut args = vec!["-q", "bench", "distill", "--device", "cpu", "--model-config", "jobs/tiny/student-config.json", "--chunk", "16", "--batch", "2", "--micro-batch", mb];
        args.extend(shape);
        let out = d(name);
        args.extend(["--json", &out]);
        ok(&mut ogd_tests::ogd(&args), "ogd bench distill --batch 2");
        report(&dir.join(name))
    };
    let (accumulated, packed) = (two("1", "distill-ogd-b2.json"), two("2", "distill-ogd-mb2.json"));
    // A kernel switch against the default: the same step losses within `rtol`, by the script gpu-check
    // holds the GPU runs to; returns the switched run's report.
    let switched = |flag: &str, name: &str, rtol: &str| -> serde_json::Value {
        let mut args = vec!["-q", "bench", "distill", "--device", "cpu", "--model-config", "jobs/tiny/student-config.json", "--chunk", "16", "--batch", "2"];
        args.extend(flag.split(' '));
        args.extend(shape);
        let out = d(name);
        args.extend(["--json", &out]);
        ok(&mut ogd_tests::ogd(&args), flag);
        let said = ok(Command::new(&py).args(["scripts/reference/compare_losses.py", &d("distill-ogd-b2.json"), &out, "--rtol", rtol]), "compare_losses.py");
        assert!(said.contains("step losses within"), "{flag}: {said}");
        report(&dir.join(name))
    };
    // Each adapted linear by autograd's composite against the one-node default.
    assert_eq!(switched("--unfused-lora-backward", "distill-ogd-b2-composite-backward.json", "2e-2")["lora_fused_backward"], false);
    assert_eq!(accumulated["lora_fused_backward"], true);
    // SwiGLU as one op with its gradient (CUDA's default; on the CPU its composite twin).
    assert_eq!(switched("--fused-swiglu", "distill-ogd-b2-fused-swiglu.json", "1e-4")["fused_swiglu"], true);
    assert_eq!(accumulated["fused_swiglu"], false, "on the CPU SwiGLU is autograd's unless asked");
    // FP8 frozen weights (the GEMMs of the quantized operands in f32 on the CPU): near bf16's losses.
    assert_eq!(switched("--fp8-base=all", "distill-ogd-b2-fp8-all.json", "1e-2")["fp8_base"], "all");
    assert_eq!(switched("--fp8-base=weights", "distill-ogd-b2-fp8-weights.json", "1e-2")["fp8_base"], "weights");
    // FP8 for the MLP's first two linears only (lora.fp8_modules): the others bf16.
    let some = switched("--fp8-base=all --fp8-modules=gate_proj,up_proj", "distill-ogd-b2-fp8-all-gate-up.json", "1e-2");
    assert_eq!((some["fp8_base"].as_str(), some["fp8_modules"].clone()), (Some("all"), serde_json::json!(["gate_proj", "up_proj"])));
    assert_eq!(accumulated["fp8_base"], "off");
    assert_eq!(accumulated["fp8_modules"], "all");
    assert_eq!((accumulated["micro_batch"].as_u64(), packed["micro_batch"].as_u64()), (Some(1), Some(2)));
    let (la, lp) = (accumulated["loss"].as_f64().unwrap(), packed["loss"].as_f64().unwrap());
    assert!((la - lp).abs() <= 2e-2 * la.abs(), "packed loss {lp} against accumulated {la}");
    let hf_mb2 = d("distill-hf-mb2.json");
    let mut hf = vec!["scripts/reference/bench_distill_hf.py", "--config", &cfg, "--batch", "2", "--micro-batch", "2", "--json", &hf_mb2];
    hf.extend(shape);
    ok(Command::new(&py).args(&hf), "bench_distill_hf.py --micro-batch 2");
    same_problem(&packed, &report(&dir.join("distill-hf-mb2.json")));

    let table = ok(Command::new(&py).args(["scripts/reference/bench_table.py", &d("distill-hf.json"), &d("distill-ogd.json"), &d("distill-ogd-mb2.json")]), "bench_table.py");
    assert!(table.contains("| transformers + peft") && table.contains("2 samples a forward") && table.contains("| ogd distill step (checkpointed)") && table.contains("1.00x"), "{table}");

    // The decoder: latency at batch 1 and the train-decoder step, at the tiny decoder's shape.
    let head = repo().join("jobs/tiny/realnum-config.json").display().to_string();
    let shape = ["--config", &cfg, "--head-config", &head, "--tiles", "1", "--text", "40", "--iters", "1"];
    let mut args = vec!["-q", "bench", "decoder", "--device", "cpu", "--phases", "1", "--json"];
    let out = d("decoder-ogd.json");
    args.push(&out);
    args.extend(shape);
    let printed = ok(&mut ogd_tests::ogd(&args), "ogd bench decoder");
    assert!(printed.contains(&format!("decoder inference at batch 1 (1 tiles, {} tokens)", 40 + tile + 2)), "{printed}");
    let hf_json = d("decoder-hf.json");
    let mut hf = vec!["scripts/reference/bench_decoder_hf.py", "--json", &hf_json];
    hf.extend(shape);
    ok(Command::new(&py).args(&hf), "bench_decoder_hf.py");
    let (ours, theirs) = (report(&dir.join("decoder-ogd.json")), report(&dir.join("decoder-hf.json")));
    same_problem(&ours, &theirs);
    assert_eq!(ours["seq"], 40 + tile + 2, "text + one tile + [STATE] + [ACTION]");
    // Two frames a forward (`--micro-batch 2`), beside the reference doing the same.
    let mut args = vec!["-q", "bench", "decoder", "--device", "cpu", "--batch", "2", "--micro-batch", "2", "--json"];
    let packed = d("decoder-ogd-mb2.json");
    args.push(&packed);
    args.extend(shape);
    ok(&mut ogd_tests::ogd(&args), "ogd bench decoder --micro-batch 2");
    let hf_mb2 = d("decoder-hf-mb2.json");
    let mut hf = vec!["scripts/reference/bench_decoder_hf.py", "--batch", "2", "--micro-batch", "2", "--json", &hf_mb2];
    hf.extend(shape);
    ok(Command::new(&py).args(&hf), "bench_decoder_hf.py --micro-batch 2");
    let packed = report(&dir.join("decoder-ogd-mb2.json"));
    same_problem(&packed, &report(&dir.join("decoder-hf-mb2.json")));
    assert_eq!(packed["micro_batch"], 2);
    assert_eq!(packed["checkpoint_activations"], true, "the step recomputes by default");
    // --no-checkpointing: the same step keeping every layer's activations; the same losses.
    let mut args = vec!["-q", "bench", "decoder", "--device", "cpu", "--batch", "2", "--micro-batch", "2", "--no-checkpointing", "--json"];
    let kept = d("decoder-ogd-mb2-norecompute.json");
    args.push(&kept);
    args.extend(shape);
    ok(&mut ogd_tests::ogd(&args), "ogd bench decoder --no-checkpointing");
    let kept = report(&dir.join("decoder-ogd-mb2-norecompute.json"));
    assert_eq!(kept["checkpoint_activations"], false);
    let (l0, l1) = (packed["losses"][0].as_f64().unwrap(), kept["losses"][0].as_f64().unwrap());
    assert!((l0 - l1).abs() <= 1e-5 * l0.abs().max(1.0), "the first step's loss with and without recompute: {l0} vs {l1}");
    // The optimizer offload's job (host AdamW buffers): its update overlapped with the next step's
    // tower and forward (the default) and after the backward (--sync-adamw) train the same, bit for
    // bit, and the report says which ran and how long the host update took.
    let offload = |flag: &str, name: &str| -> Value {
        let out = d(name);
        let mut args = vec!["-q", "bench", "decoder", "--device", "cpu", "--job", "jobs/decoder-1b-offload.toml", "--batch", "4", "--micro-batch", "2", "--json", &out];
        args.extend(shape);
        if !flag.is_empty() {
            args.push(flag);
        }
        ok(&mut ogd_tests::ogd(&args), &format!("ogd bench decoder --job jobs/decoder-1b-offload.toml {flag}"));
        report(&dir.join(name))
    };
    let (overlapped, sync) = (offload("", "decoder-ogd-offload.json"), offload("--sync-adamw", "decoder-ogd-offload-sync.json"));
    assert_eq!((overlapped["adamw_overlapped"].as_bool(), sync["adamw_overlapped"].as_bool()), (Some(true), Some(false)), "{overlapped}");
    assert_eq!(overlapped["losses"], sync["losses"], "the overlapped host update trains as the synchronous one");
    assert!(overlapped["losses"].as_array().unwrap().len() >= 2 && sync["host_adamw_s"].as_f64().unwrap() > 0.0, "{sync}");
    // --fp8-vision: the frozen vision tower's linears as FP8 GEMMs (their CPU twin here), held to the
    // bf16 prediction of the same frame: the image tokens move by FP8's rounding, not more; the step's
    // losses stay those of the same problem.
    let mut args = vec!["-q", "bench", "decoder", "--device", "cpu", "--fp8-vision", "--json"];
    let fp8 = d("decoder-ogd-fp8-vision.json");
    args.push(&fp8);
    args.extend(shape);
    let printed = ok(&mut ogd_tests::ogd(&args), "ogd bench decoder --fp8-vision");
    assert!(printed.contains("FP8 vision (4 linears)"), "{printed}");
    let fp8 = report(&dir.join("decoder-ogd-fp8-vision.json"));
    let rel = fp8["fp8_vision_image_rel_err"].as_f64().unwrap();
    assert!(rel > 0.0 && rel < 0.1, "FP8's rounding of the image tokens: {rel}");
    assert!(fp8["fp8_vision_waypoints_max_diff_m"].as_f64().unwrap().is_finite() && fp8["fused_layer_scale"] == false, "{fp8}");
    for (a, b) in ours["losses"].as_array().unwrap().iter().zip(fp8["losses"].as_array().unwrap()) {
        let (a, b) = (a.as_f64().unwrap(), b.as_f64().unwrap());
        assert!((a - b).abs() <= 5e-2 * a.abs(), "bf16 {a} vs FP8 vision {b}");
    }
    // --phases: the batch-1 prediction's breakdown (host inputs, vision, the layers).
    let lat = serde_json::json!({"breakdown": ours["latency_breakdown"]});
    breakdown_holds(&lat, &["step/inputs", "step/vision", "step/attention", "step/mlp", "step/norm"]);
    // And the training step's (the layers, their backward, the optimizer).
    breakdown_holds(&ours, &["step/optimizer"]);
    assert!(ours["latency_ms"].as_f64().unwrap() > 0.0 && theirs["latency_ms"].as_f64().unwrap() > 0.0);
    assert!(ours["graph_latency_ms"].is_null(), "no --graph, no graphed latency: {ours}");
    // --graph (a CUDA graph of the prediction) is refused on the CPU, naming what it needs.
    let mut args = vec!["-q", "bench", "decoder", "--device", "cpu", "--graph"];
    args.extend(shape);
    let out = ogd_tests::ogd(&args).output().unwrap();
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("--graph needs --device cuda"), "{}", String::from_utf8_lossy(&out.stderr));
    let mut args = vec!["-q", "bench", "decoder", "--device", "cpu", "--profile-prediction"];
    args.extend(shape);
    let out = ogd_tests::ogd(&args).output().unwrap();
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("--profile-prediction needs --device cuda"), "{}", String::from_utf8_lossy(&out.stderr));
}

/// scripts/reference/kernel_table.py sums an ncu CSV (tests/fixtures/ncu/step.csv, ncu's layout with
/// its `==PROF==` lines) by kernel and family, units and thousands separators read; `--profile-step`,
/// which makes that CSV on a GPU, is refused on the CPU before any work.
#[test]
fn the_kernel_table_sums_a_profiled_step() {
    let dir = Scratch::new("kernel-table");
    let json = dir.join("k.json").display().to_string();
    let text = ok(Command::new(ogd_tests::python()).args(["scripts/reference/kernel_table.py", "tests/fixtures/ncu/step.csv", "--top", "3", "--json", &json]).current_dir(repo()), "kernel_table.py");
    assert!(text.contains("6 kernel launches, 0.300 ms"), "{text}");
    assert!(text.contains("| gemm | 2 | 0.240 | 80.1% |") && text.contains("`cutlass::Kernel2<cutlass_80_tensorop_bf16_s16816gemm_relu_bf16_64x64_64x4_tn_align8>` | gemm | 2 | 0.240 | 120.0"), "{text}");
    let r = report(Path::new(&json));
    assert_eq!(r["families"]["reduction"]["ms"], 0.0065, "6,500 ns: {r}");
    assert_eq!(r["kernels"].as_array().unwrap().len(), 5);
    let out = ogd_tests::ogd(&["-q", "bench", "distill", "--device", "cpu", "--profile-step"]).output().unwrap();
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("--profile-step needs --device cuda"), "{}", String::from_utf8_lossy(&out.stderr));
    // With DRAM bytes beside the times (profile-generate's metrics): each kernel's achieved bandwidth.
    let text = ok(Command::new(ogd_tests::python()).args(["scripts/reference/kernel_table.py", "tests/fixtures/ncu/step-dram.csv"]).current_dir(repo()), "kernel_table.py (dram)");
    assert!(text.contains("2 kernel launches, 0.103 ms") && text.contains("0.240 GB from DRAM"), "{text}");
    assert!(text.contains("| 0.240 | 2400 |") && text.contains("| 0.000 | 9 |"), "240 MB in 100 us, 21.5 KB in 2.5 us: {text}");
    let out = ogd_tests::ogd(&["-q", "bench", "generate", "--device", "cpu", "--profile-step"]).output().unwrap();
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("--profile-step needs --device cuda"), "{}", String::from_utf8_lossy(&out.stderr));
}

/// `ogd bench adamw` at a small size: its three implementations agree (the bench itself fails past
/// 1e-6) and the report says how fast each was.
#[test]
fn adamw_bench_runs_and_agrees_with_torch() {
    let dir = Scratch::new("bench-adamw");
    let out = dir.join("r.json");
    let text = ok(&mut ogd_tests::ogd(&["bench", "adamw", "--numel", "200003", "--steps", "3", "--json", out.to_str().unwrap()]), "ogd bench adamw");
    assert!(text.contains("ogd host AdamW"), "{text}");
    let r = report(&out);
    assert_eq!(r["numel"], 200003);
    assert!(r["max_rel_diff_vs_torch"].as_f64().unwrap() < 1e-6 && r["ogd_host_ms"].as_f64().unwrap() > 0.0, "{r}");
}

/// `ogd bench distill --config JOB` runs with the job's parallel, LoRA and distill settings (here the
/// optimizer on the host, LoRA r=4 with dropout, 16-token chunks); the layer offload of the debug job,
/// which needs a GPU, is refused on the CPU naming what it needs.
#[test]
fn distill_bench_takes_a_job_file() {
    let dir = Scratch::new("bench-job");
    let job = dir.join("job.toml");
    std::fs::write(&job, "[parallel]\nzero_optimization = { offload_optimizer = { device = \"cpu\" } }\n[lora]\nr = 4\ndropout = 0.1\n[distill]\nchunk_tokens = 16\n").unwrap();
    let out = dir.join("r.json");
    let shape = ["--model-config", "jobs/tiny/student-config.json", "--teacher-hidden", "96", "--text", "60", "--reasoning", "40", "--tiles", "1", "--iters", "1"];
    let mut args = vec!["-q", "bench", "distill", "--device", "cpu", "--config", job.to_str().unwrap(), "--json", out.to_str().unwrap()];
    args.extend(shape);
    let printed = ok(&mut ogd_tests::ogd(&args), "ogd bench distill --config");
    assert!(printed.contains("chunk 16): dL/dh rel err"), "{printed}");
    let r = report(&out);
    assert_eq!(r["offload_optimizer"], true, "{r}");
    assert_eq!(r["lora_r"], 4, "{r}");
    assert!(r["loss"].as_f64().unwrap().is_finite());
    let mut args = vec!["-q", "bench", "distill", "--device", "cpu", "--config", "jobs/distill-8b-debug.toml"];
    args.extend(shape);
    let o = ogd_tests::ogd(&args).current_dir(repo()).output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("offload_param") && err.contains("--device cuda"), "{err}");
}

/// `ogd bench distill` under `ogd launch --nproc 2` (TCP rendezvous, as on the GPU machines): each
/// rank takes half of the batch, and at ZeRO stage 0 (AdamW behind the next forward) and stage 3
/// (the layers partitioned) the loss at every step is the one-rank run's, with LoRA dropout on. The
/// report's waits (per step and as shares of it) are there, and over two ranks the gradient reduce
/// (the TCP transport, on the host here) takes time.
#[test]
fn the_distill_bench_over_two_ranks_gives_the_one_rank_loss() {
    let dir = Scratch::new("bench-ranks");
    let tiny = std::fs::read_to_string(repo().join("jobs/distill-tiny.toml")).unwrap();
    let s0 = tiny.replace("dropout = 0.0", "dropout = 0.1");
    assert_ne!(s0, tiny, "jobs/distill-tiny.toml sets lora dropout = 0.0");
    let s3 = s0.replace("[parallel]", "[parallel]\nzero_optimization = { stage = 3 }").replace("generate_eval = 2", "generate_eval = 0");
    std::fs::write(dir.join("s0.toml"), &s0).unwrap();
    std::fs::write(dir.join("s3.toml"), &s3).unwrap();
    let run = |launch: bool, cfg: &str| -> Value {
        let json = dir.join(format!("{cfg}-{launch}.json")).display().to_string();
        let config = dir.join(format!("{cfg}.toml")).display().to_string();
        let mut args: Vec<&str> = if launch { vec!["-q", "launch", "--nproc", "2", "--"] } else { vec![] };
        args.extend(["-q", "bench", "distill", "--device", "cpu", "--model-config", "jobs/tiny/student-config.json", "--config", &config]);
        args.extend(["--teacher-hidden", "96", "--text", "60", "--reasoning", "40", "--tiles", "1", "--iters", "1", "--batch", "2", "--json", &json]);
        ok(&mut ogd_tests::ogd(&args), &format!("bench distill {cfg}, launched: {launch}"));
        report(Path::new(&json))
    };
    let one = run(false, "s0");
    assert_eq!((one["ranks"].as_u64(), one["adamw_overlapped"].as_bool()), (Some(1), Some(true)), "{one}");
    let want = step_losses(&one, 3);
    for cfg in ["s0", "s3"] {
        let two = run(true, cfg);
        assert_eq!(two["ranks"], 2, "{two}");
        assert_eq!(two["zero_stage"], if cfg == "s3" { 3 } else { 0 });
        assert_eq!(two["peak_allocated_gib_per_rank"].as_array().map(|a| a.len()), Some(2), "{two}");
        let got = step_losses(&two, 3);
        assert!(got.iter().zip(&want).all(|(g, w)| (g - w).abs() <= 1e-5 * w.abs()), "{cfg} over 2 ranks: losses {got:?}, one rank {want:?}");
        let w = &two["waits"];
        for k in ["layer_fetch", "grad_reduce", "adamw"] {
            let (s, share) = (w[format!("{k}_s")].as_f64(), w[format!("{k}_share")].as_f64());
            assert!(matches!((s, share), (Some(s), Some(f)) if s >= 0.0 && (0.0..1.0).contains(&f)), "{cfg}: waits.{k}: {w}");
        }
        assert!(w["grad_reduce_s"].as_f64().unwrap() > 0.0, "{cfg}: a two-rank reduce took no time: {w}");
    }
}

/// A step report's loss at every step (two warm-up steps, then the timed ones): `n` of them.
fn step_losses(r: &Value, n: usize) -> Vec<f64> {
    let l: Vec<f64> = r["losses"].as_array().unwrap_or_else(|| panic!("no losses: {r}")).iter().map(|v| v.as_f64().unwrap()).collect();
    assert_eq!((l.len(), r["loss"].as_f64()), (n, Some(l[1])), "{r}");
    l
}

/// `ogd bench decoder` under `ogd launch --nproc 2`: each rank trains on half of the frames, at
/// ZeRO-2 (AdamW's state partitioned, gradients reduce-scattered; with the optimizer on the host
/// too), and the loss at every step is the one-rank run's; the waits are reported.
#[test]
fn the_decoder_bench_over_two_ranks_gives_the_one_rank_loss() {
    let dir = Scratch::new("bench-decoder-ranks");
    std::fs::write(dir.join("s0.toml"), "[optimizer]\nlr = 1e-3\n").unwrap();
    std::fs::write(dir.join("s2.toml"), "[optimizer]\nlr = 1e-3\n[parallel]\nzero_optimization = { stage = 2 }\n").unwrap();
    std::fs::write(dir.join("s2-offload.toml"), "[optimizer]\nlr = 1e-3\n[parallel]\nzero_optimization = { stage = 2, offload_optimizer = { device = \"cpu\" } }\n").unwrap();
    let (cfg, head) = (repo().join("jobs/tiny/student-config.json").display().to_string(), repo().join("jobs/tiny/realnum-config.json").display().to_string());
    let run = |launch: bool, job: &str| -> Value {
        let json = dir.join(format!("{job}-{launch}.json")).display().to_string();
        let path = dir.join(format!("{job}.toml")).display().to_string();
        let mut args: Vec<&str> = if launch { vec!["-q", "launch", "--nproc", "2", "--"] } else { vec![] };
        args.extend(["-q", "bench", "decoder", "--device", "cpu", "--config", &cfg, "--head-config", &head, "--job", &path]);
        args.extend(["--tiles", "1", "--text", "40", "--iters", "2", "--batch", "4", "--json", &json]);
        ok(&mut ogd_tests::ogd(&args), &format!("bench decoder {job}, launched: {launch}"));
        report(Path::new(&json))
    };
    let one = run(false, "s0");
    assert_eq!((one["ranks"].as_u64(), one["batch"].as_u64()), (Some(1), Some(4)), "{one}");
    let want = step_losses(&one, 4);
    assert!(want.iter().all(|w| w.is_finite() && *w > 0.0), "{one}");
    for job in ["s2", "s2-offload"] {
        let two = run(true, job);
        assert_eq!((two["ranks"].as_u64(), two["zero_stage"].as_u64(), two["offload_optimizer"].as_bool()), (Some(2), Some(2), Some(job.ends_with("offload"))), "{two}");
        let got = step_losses(&two, 4);
        assert!(got.iter().zip(&want).all(|(g, w)| (g - w).abs() <= 1e-5 * w.abs()), "{job} over 2 ranks: losses {got:?}, one rank {want:?}");
        assert!(two["waits"]["grad_reduce_s"].as_f64().unwrap() > 0.0, "{job}: {two}");
    }
}

/// scripts/two-gpu.sh, the one call that fills issue 16's table on a two-GPU machine, runs here on the
/// CPU at tiny shapes (`OGD_TWO_DEVICE=cpu`): both benches on one rank and on two, a rank killed in the
/// distill and the decoder job and each run resumed on two ranks and on one, and its table, which
/// exits 1 when a loss or a kill is off.
#[test]
fn the_two_gpu_script_runs_on_the_cpu() {
    let out = Scratch::new("two-gpu");
    let mut c = Command::new("bash");
    c.arg("scripts/two-gpu.sh").current_dir(repo()).env("OGD_TWO_DEVICE", "cpu").env("OGD_BIN", ogd_tests::ogd_bin()).env("OUT", &*out).env("OGD_STEP_TIMEOUT", "300");
    let log = ok(&mut c, "scripts/two-gpu.sh on the CPU");
    let summary = std::fs::read_to_string(out.join("summary.txt")).unwrap();
    let steps = ["distill-one", "distill-two", "decoder-one", "decoder-two", "kill-setup", "kill-distill", "kill-decoder", "table"];
    assert!(steps.iter().all(|s| summary.lines().any(|l| l.starts_with(s) && l.contains(" ok "))), "{summary}\n{log}");
    let table = std::fs::read_to_string(out.join("two-gpu.md")).unwrap();
    assert_eq!(table.matches("| True |").count(), 4, "every kill named rank 1:\n{table}");
}

/// `ogd bench generate` on the tiny student: every decode path's tokens equal the plain loop's (the
/// bench fails otherwise), the report has a row per (batch, path) with the prompt the bench builds,
/// and bench_generate_hf.py + generate_table.py make the table from both reports.
#[test]
fn the_generate_bench_and_its_reference_make_one_table() {
    let dir = Scratch::new("bench-generate");
    let d = |p: &str| dir.join(p).display().to_string();
    let shape = ["--tiles", "2", "--text", "10", "--new", "8", "--batches", "1,3"];
    // sdpa: the fused step attending by libtorch's kernel instead of the default GEMMs (the decode tests
    // hold both to the plain loop).
    let mut args = vec!["-q", "bench", "generate", "--device", "cpu", "--model-config", "jobs/tiny/student-config.json", "--check", "8", "--decode-attention", "sdpa"];
    args.extend(shape);
    let out = d("gen-ogd.json");
    args.extend(["--json", &out]);
    ok(&mut ogd_tests::ogd(&args), "ogd bench generate");
    let ours = report(&dir.join("gen-ogd.json"));
    let rows = ours["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 8, "2 batches x 4 paths: {ours}");
    assert_eq!(ours["fused_norm"], false, "on the CPU the norms run op by op unless asked");
    assert_eq!(ours["decode_kernels"]["attention"], "sdpa");
    assert_eq!(ours["failures"].as_array().unwrap().len(), 0);
    for r in rows {
        assert_eq!(r["new_tokens"], 8);
        assert!(r["ms_per_token"].as_f64().unwrap() > 0.0, "{r}");
        if r["path"] != "plain" {
            assert_eq!(r["matches_plain"], true, "{r}");
            assert_eq!(r["ran_as"], "static", "no CUDA graphs on the CPU: {r}");
        }
        assert_eq!(r["fused"], r["path"] == "fused", "the fused step where asked for: {r}");
    }
    // Two tiles of the tiny model and ten text tokens.
    let student: Value = serde_json::from_str(&std::fs::read_to_string(repo().join("jobs/tiny/student-config.json")).unwrap()).unwrap();
    let v = &student["vision_config"];
    let grid = v["image_size"].as_u64().unwrap() / v["patch_size"].as_u64().unwrap();
    let tile = ((grid * grid) as f64 * student["downsample_ratio"].as_f64().unwrap().powi(2)) as u64 + 2;
    assert_eq!(ours["prompt_tokens"], 2 * tile + 10);

    let py = ogd_tests::python();
    let cfg = repo().join("jobs/tiny/student-config.json").display().to_string();
    let hf_json = d("gen-hf.json");
    let mut hf = vec!["scripts/reference/bench_generate_hf.py", "--config", &cfg, "--json", &hf_json];
    hf.extend(shape);
    ok(Command::new(&py).args(&hf), "bench_generate_hf.py");
    let theirs = report(&dir.join("gen-hf.json"));
    let hf_rows = theirs["rows"].as_array().unwrap();
    assert!(hf_rows.iter().any(|r| r["cache"] == "dynamic" && r["new_tokens"] == 8 && r["prompt_tokens"] == ours["prompt_tokens"]), "{theirs}");
    let table = ok(Command::new(&py).args(["scripts/reference/generate_table.py", &hf_json, &out]), "generate_table.py");
    assert!(table.contains("| transformers (dynamic cache) | 3 |") && table.contains("| ogd (graph, ran static) | 3 |") && table.contains("| yes |"), "{table}");
}

/// scripts/gpu-pipeline.sh (issue 37) end to end on the CPU at tiny shapes: every stage through its own
/// command, the distill run SIGKILLed after its second checkpoint and resumed, bit-identical to the
/// uninterrupted run (f32, one thread), and the table written; so the GPU run is not its first.
#[test]
fn the_pipeline_script_runs_on_the_cpu() {
    let out = Scratch::new("pipeline");
    let mut c = Command::new("bash");
    c.arg("scripts/gpu-pipeline.sh").current_dir(repo()).env("OGD_PIPELINE_DEVICE", "cpu").env("OGD_BIN", ogd_tests::ogd_bin()).env("OUT", &*out).env("OGD_PYTHON", ogd_tests::python());
    let log = ok(&mut c, "scripts/gpu-pipeline.sh on the CPU");
    let table = std::fs::read_to_string(out.join("pipeline.md")).unwrap();
    for stage in ["frames", "reasoning", "models", "cache-teacher", "distill", "distill-killed", "reason", "train-decoder", "predict", "eval"] {
        assert!(table.contains(&format!("| {stage} |")), "stage {stage} missing:\n{table}\n{log}");
    }
    assert!(log.contains("killed after checkpoint(s): step-"), "{log}");
    assert!(table.contains("12 steps of 12 compared, 12 bit-identical") && table.contains("final adapters: largest relative gap 0.000e+00"), "{table}");
    assert!(table.contains("training blocked") && table.contains("sequence tokens/s (median step); it waited"), "{table}");
}

/// scripts/paper-small.sh (`make paper`, issue 39) at a tiny size, twice from nothing: every Table 2
/// variant trained and tabled with intervals and verdicts, and the same table to the last digit.
#[test]
fn the_paper_script_gives_the_same_table_twice() {
    let tables: Vec<String> = (0..2)
        .map(|i| {
            let out = Scratch::new(&format!("paper-{i}"));
            let mut c = Command::new("bash");
            c.arg("scripts/paper-small.sh").arg(ogd_tests::ogd_bin()).arg(out.join("run")).current_dir(repo());
            c.env("PAPER_FRAMES", "40").env("PAPER_DECODER_EPOCHS", "1").env("PAPER_DISTILL_EPOCHS", "1");
            ok(&mut c, "scripts/paper-small.sh");
            std::fs::read_to_string(out.join("run/table2.txt")).unwrap()
        })
        .collect();
    assert_eq!(tables[0], tables[1], "two runs from nothing, two tables");
    let t = &tables[0];
    for row in ["constant velocity", "Direct Prediction", "single-round", "reflective", "distilled student", "text-based", "fine-tuned ViT", "reasoning beats Direct Prediction: "] {
        assert!(t.contains(row), "{row} missing:\n{t}");
    }
    eprintln!("{t}");
}

/// `ogd bench serve` on the CPU (the code path and the report; timing is the GPU's): every client's
/// every request is answered to its max_tokens, under both batching modes, and the latencies are ordered.
#[test]
fn the_serve_bench_answers_every_client() {
    let dir = Scratch::new("bench-serve");
    for batching in ["continuous", "static"] {
        let out = dir.join(format!("serve-{batching}.json")).display().to_string();
        let args = ["-q", "bench", "serve", "--device", "cpu", "--model-config", "jobs/tiny/student-config.json", "--clients", "3", "--requests", "2", "--max-tokens", "6", "--min-words", "2", "--max-words", "40", "--max-batch", "2", "--max-context", "512", "--batching", batching, "--json", &out];
        ok(&mut ogd_tests::ogd(&args), "ogd bench serve");
        let r = report(Path::new(&out));
        assert_eq!((r["batching"].as_str(), r["requests"].as_u64()), (Some(batching), Some(6)), "{r}");
        assert_eq!(r["completion_tokens"], 36, "every request runs to its 6 tokens: {r}");
        // Only ids the tokenizer writes as text (no specials, so no early stop).
        assert!(r["text_ids"].as_u64().is_some_and(|n| n > 100 && n < 400), "{r}");
        // Where the worker's time went: continuous batching joins and steps, static batching generates.
        let w = &r["worker"];
        if batching == "continuous" {
            assert_eq!(w["joined"], 6, "{r}");
            assert!(w["steps"].as_u64().unwrap() >= 5 && w["step_s"].as_f64().unwrap() > 0.0 && w["join_s"].as_f64().unwrap() > 0.0, "{r}");
            // Every prompt token prefilled is counted, and rated.
            assert!(w["prefill_tokens"].as_u64().unwrap() >= 6 * 3 && w["prefill_square"].as_u64() > w["prefill_tokens"].as_u64(), "{r}");
            assert!(r["prefill_tflops"].as_f64().unwrap() > 0.0 && r["chained_steps"] == true && r["prefill_phases"].is_null(), "{r}");
        } else {
            assert!(w["generate_s"].as_f64().unwrap() > 0.0 && w["steps"] == 0, "{r}");
        }
        let (p50, p99, idle) = (r["ttft_p50_s"].as_f64().unwrap(), r["ttft_p99_s"].as_f64().unwrap(), r["idle_ttft_s"].as_f64().unwrap());
        assert!(idle > 0.0 && p50 > 0.0 && p99 >= p50, "{r}");
        assert!(r["tokens_per_s"].as_f64().unwrap() > 0.0, "{r}");
    }
    // Where the prefill goes (phases), with steps launched only after the last one's tokens are read.
    let out = dir.join("serve-phases.json").display().to_string();
    let args = ["-q", "bench", "serve", "--device", "cpu", "--model-config", "jobs/tiny/student-config.json", "--clients", "3", "--requests", "2", "--max-tokens", "6", "--min-words", "2", "--max-words", "40", "--max-batch", "2", "--max-context", "512", "--phases", "--unchained-steps", "--json", &out];
    ok(&mut ogd_tests::ogd(&args), "ogd bench serve --phases --unchained-steps");
    let r = report(Path::new(&out));
    assert_eq!((r["completion_tokens"].as_u64(), r["chained_steps"].as_bool()), (Some(36), Some(false)), "{r}");
    let phases: Vec<&str> = r["prefill_phases"]["phases"].as_array().unwrap().iter().map(|p| p["phase"].as_str().unwrap()).collect();
    for want in ["prefill", "prefill/attention", "prefill/mlp", "prefill/norm"] {
        assert!(phases.contains(&want), "no phase {want} in {phases:?}");
    }
    // The serve row's table against `bench generate` at the clients' batch (3).
    let gen = dir.join("gen.json").display().to_string();
    let args = ["-q", "bench", "generate", "--device", "cpu", "--model-config", "jobs/tiny/student-config.json", "--tiles", "1", "--text", "10", "--new", "6", "--batches", "3", "--paths", "static", "--check", "6", "--fused-norm", "--json", &gen];
    ok(&mut ogd_tests::ogd(&args), "ogd bench generate --fused-norm");
    // Fused norms in the plain loop and the static path alike: the same tokens (the bench checks).
    assert_eq!(report(Path::new(&gen))["fused_norm"], true);
    let serves = ["continuous", "static"].map(|b| dir.join(format!("serve-{b}.json")).display().to_string());
    let out = Command::new(ogd_tests::python()).args(["scripts/reference/serve_table.py", &gen, &serves[0], &serves[1]]).current_dir(repo()).output().unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "serve_table.py: {}{}", text, String::from_utf8_lossy(&out.stderr));
    assert!(text.contains("at batch 3") && text.contains("| continuous batching, fused decode | 3 x 2 |") && text.contains("| static batching"), "{text}");
}
