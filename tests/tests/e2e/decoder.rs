//! The RealNum-Decoder stage end to end on a tiny backbone, through the binary: synthetic rated
//! frames -> reasoning set -> `model init-decoder` -> `train-decoder` (killed and resumed, 2 ranks,
//! head only), scored with RFS and ADE on held-out frames before and after, against the
//! constant-velocity baseline and the Direct Prediction ablation; and `ogd reason`, the
//! student's reasoning set the decoder trains on; and `ogd predict`, the challenge submission.

use crate::common::{json, latest_checkpoint, loss_gap, metrics, mpirun, mpirun_with, ok, ok_together, run, tensors_difference};

#[test]
fn tiny_decoder_learns_waypoints() {
    let dir = ogd_tests::Scratch::new("decoder-test");
    let d = |p: &str| dir.join(p).display().to_string();
    ok(&["-q", "data", "synth", "--out", &d("frames"), "--frames", "24", "--seed", "7", "--split", "val", "--frames-per-shard", "12"]);
    ok(&["-q", "data", "reflect", "--input", &d("frames/val_*"), "--out", &d("reasoning.jsonl")]);
    ok(&["-q", "model", "init", "--config", "jobs/tiny/student-config.json", "--out", &d("backbone"), "--tokenizer", "tests/fixtures/tokenizer/tokenizer.json", "--seed", "3", "--std", "0.15"]);
    let init = ["-q", "model", "init-decoder", "--backbone", &d("backbone"), "--head-config", "jobs/tiny/realnum-config.json", "--out", &d("decoder-init")];
    ok(&init);
    // A second init over it is refused and leaves the head as it was.
    let head = std::fs::read(dir.join("decoder-init/realnum/model.safetensors")).unwrap();
    let o = run(&init, &[]);
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("realnum"), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(std::fs::read(dir.join("decoder-init/realnum/model.safetensors")).unwrap(), head);

    // Each compared run computes on 1 thread (tests/tests/e2e/distill.rs says why).
    let job = |name: &str, extra: &[&str]| -> Vec<String> {
        let mut v: Vec<String> = ["-q", "train-decoder", "--config", "jobs/decoder-tiny.toml"].iter().map(|s| s.to_string()).collect();
        let sets = [format!("run.out_dir={}", d("runs")), format!("data.reasoning={}", d("reasoning.jsonl")), format!("model.decoder={}", d("decoder-init")), format!("run.name={name}"), "run.threads=1".into()];
        for s in sets.iter().map(String::as_str).chain(extra.iter().copied()) {
            v.push("--set".into());
            v.push(s.into());
        }
        v
    };
    let runs = dir.join("runs");

    // Trained straight through, the decoder's held-out RFS rises and its ADE falls, and the
    // training loss falls. (It runs beside the two long runs of the next check.)
    let long = ["schedule.epochs=24", "optimizer.lr=1e-3", "decoder.eval_every=0", "decoder.save_every=0"];
    ok_together(&[&job("straight", &[]), &job("with-reasoning", &long), &job("direct", &[&long[..], &["decoder.reasoning=false"]].concat())]);
    let s = json(&runs.join("straight/summary.json"));
    let f = |k: &str| s[k].as_f64().unwrap_or_else(|| panic!("summary.json has no {k}: {s}"));
    assert_eq!(s["rated_frames_after"], 5);
    assert!(f("rfs_after") > f("rfs_before") + 1.0, "held-out RFS {} -> {}", f("rfs_before"), f("rfs_after"));
    assert!(f("ade_after") < 0.5 * f("ade_before"), "held-out ADE {} -> {}", f("ade_before"), f("ade_after"));
    let m = metrics(&runs.join("straight/metrics.jsonl"));
    let losses: Vec<f64> = m.iter().filter_map(|l| l.get("loss").and_then(|v| v.as_f64())).collect();
    assert_eq!(losses.len(), 40);
    assert!(losses[35..].iter().sum::<f64>() < 0.5 * losses[..5].iter().sum::<f64>(), "worst-axis loss {losses:?}");
    // curves.png beside metrics.jsonl: the loss (blue), the ADE part (orange), the learning rate (grey).
    let (w, h, px) = decode_png(&runs.join("straight/curves.png"));
    assert_eq!((w, h), (800, 480));
    for c in [[31, 119, 180], [255, 127, 14], [150, 150, 150]] {
        assert!(px.chunks(3).filter(|p| *p == c).count() > 100, "curves.png: a series in {c:?}");
    }
    eprintln!("held-out RFS {:.2} -> {:.2}, ADE {:.2} -> {:.2} m", f("rfs_before"), f("rfs_after"), f("ade_before"), f("ade_after"));

    // The paper's claim, on the synthetic world: with the reasoning in its prompt the decoder beats the
    // constant-velocity baseline and the Direct Prediction ablation (`decoder.reasoning = false`, the
    // same run without the reasoning) on held-out ADE, over 120 steps at lr 1e-3: 5.50 vs 6.34 m (the
    // test prints them; schedule.epochs=16 and 32, 80 and 160 steps, give 5.35 vs 5.78 and 5.74 vs 6.50). At the job's lr 3e-3 the
    // 5 held-out frames' ADE swings by a metre between schedules and neither run leads throughout.
    let (w, dp) = (json(&runs.join("with-reasoning/summary.json")), json(&runs.join("direct/summary.json")));
    let num = |v: &serde_json::Value, k: &str| v[k].as_f64().unwrap_or_else(|| panic!("summary.json has no {k}: {v}"));
    let (a_w, a_d, a_cv) = (num(&w, "ade_after"), num(&dp, "ade_after"), num(&w, "ade_constant_velocity"));
    assert_eq!((w["reasoning"].as_bool(), dp["reasoning"].as_bool()), (Some(true), Some(false)));
    assert_eq!(a_cv, num(&dp, "ade_constant_velocity"), "one baseline for both runs");
    eprintln!("held-out ADE: with reasoning {a_w:.3} m, Direct Prediction {a_d:.3} m (margin {:.3}), constant velocity {a_cv:.3} m (margin {:.3})", a_d - a_w, a_cv - a_w);
    assert!(a_w < 0.9 * a_cv, "with reasoning {a_w:.3} m does not beat constant velocity {a_cv:.3} m by 10%");
    assert!(a_w < 0.97 * a_d, "with reasoning {a_w:.3} m does not beat Direct Prediction {a_d:.3} m by 3%");

    // The final decoder folder loads as a decoder and scores what the run reported: a run from it
    // that trains no step reports, before training, the first run's RFS and ADE after it.
    ok(&job("reloaded", &[&format!("model.decoder={}", runs.join("straight/final/decoder").display()), "schedule.max_steps=0"]));
    let r = json(&runs.join("reloaded/summary.json"));
    assert_eq!((r["rfs_before"].as_f64(), r["ade_before"].as_f64()), (s["rfs_after"].as_f64(), s["ade_after"].as_f64()), "{r}");

    // `ogd predict` with it over every frame: 20 waypoints per frame, the challenge submission naming
    // every frame, RFS and ADE over all of them; a rerun predicts nothing again.
    let predict = |extra: &[&str]| {
        let mut v = job("unused", &[&format!("model.decoder={}", runs.join("straight/final/decoder").display())]);
        v[1] = "predict".into();
        v.extend(["--out".to_string(), d("predictions")]);
        v.extend(extra.iter().map(|s| s.to_string()));
        ok(&v)
    };
    predict(&["--method-name", "ogd-test"]);
    let lines = std::fs::read_to_string(dir.join("predictions/predictions.jsonl")).unwrap();
    let preds: Vec<serde_json::Value> = lines.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(preds.len(), 24);
    assert!(preds.iter().all(|p| p["waypoints"].as_array().unwrap().len() == 20));
    let sub = std::fs::read(dir.join("predictions/submission.binproto")).unwrap();
    let has = |needle: &[u8]| sub.windows(needle.len()).any(|w| w == needle);
    assert!(has(b"ogd-test") && preds.iter().all(|p| has(p["frame"].as_str().unwrap().as_bytes())), "the submission misses a frame");
    let scores = json(&dir.join("predictions/scores.json"));
    assert_eq!((scores["frames"].as_u64(), scores["rated_frames"].as_u64()), (Some(24), Some(24)), "{scores}");
    assert!(scores["rfs"].as_f64().unwrap() > 4.0 && scores["ade"].as_f64().unwrap() < f("ade_before"), "{scores}");
    // The submission parses with Python's protobuf from the challenge schema, every waypoint equal to
    // predictions.jsonl in float32.
    let py = std::process::Command::new(ogd_tests::python()).args(["scripts/reference/check_submission.py", &d("predictions"), "--method-name", "ogd-test"]).current_dir(crate::common::repo()).output().unwrap();
    assert!(py.status.success(), "check_submission.py: {}{}", String::from_utf8_lossy(&py.stdout), String::from_utf8_lossy(&py.stderr));
    // The same predict again writes nothing (issue 34, 1: a finished run started again).
    let mtime = |f: &str| std::fs::metadata(dir.join("predictions").join(f)).unwrap().modified().unwrap();
    let then = ["submission.binproto", "scores.json", "predictions.jsonl"].map(mtime);
    predict(&["--method-name", "ogd-test"]);
    assert_eq!(["submission.binproto", "scores.json", "predictions.jsonl"].map(mtime), then, "a finished predict wrote again");
    // `ogd eval` of the same predictions: metrics.json, report.md and its plots; its RFS and ADE equal
    // predict's, and `ogd score` of the cases it writes gives the same RFS.
    ok(&["-q", "eval", "--config", "jobs/decoder-tiny.toml", "--set", &format!("data.reasoning={}", d("reasoning.jsonl")), "--predictions", &d("predictions/predictions.jsonl"), "--out", &d("eval")]);
    let m = json(&dir.join("eval/metrics.json"));
    assert_eq!((m["rfs"].as_f64(), m["ade"].as_f64(), m["frames"].as_u64()), (scores["rfs"].as_f64(), scores["ade"].as_f64(), Some(24)), "{m}");
    assert_eq!(m["error_by_step"].as_array().map(|a| a.len()), Some(20));
    let intents: u64 = m["per_intent"].as_object().unwrap().values().map(|t| t["rated_frames"].as_u64().unwrap()).sum();
    assert_eq!(intents, 24, "per-intent rows cover every frame: {m}");
    let report = std::fs::read_to_string(dir.join("eval/report.md")).unwrap();
    // Each chart has its title, axis numbers and names (dark pixels in those bands) and its series in
    // their colours (matplotlib's blue, the baseline grey).
    for (png, colours) in [("error_by_horizon.png", vec![[31, 119, 180], [150, 150, 150]]), ("rfs_histogram.png", vec![[31, 119, 180]])] {
        assert!(report.contains(png), "{png}");
        let (w, h, px) = decode_png(&dir.join("eval").join(png));
        assert_eq!((w, h), (640, 400), "{png}");
        assert!(dark(&px, w, 150..490, 0..30) > 100, "{png}: a title");
        assert!(dark(&px, w, 80..560, h - 40..h) > 100 && dark(&px, w, 0..70, 40..h - 60) > 100, "{png}: axis numbers and names");
        for c in colours {
            assert!(px.chunks(3).filter(|p| *p == c).count() > 100, "{png}: a series in {c:?}");
        }
    }
    // The first 4 frames drawn over their front camera (enlarged to 480 wide): the predicted path
    // (orange) lies on the road ahead, inside the picture; a legend box at the top left names the
    // frame, its RFS and the paths' colours.
    let fronts: Vec<&str> = report.lines().filter_map(|l| l.split("](").nth(1)?.strip_suffix(')')).filter(|f| f.ends_with("-front.png")).collect();
    assert_eq!(fronts.len(), 4, "{report}");
    for f in fronts {
        let (w, h, px) = decode_png(&dir.join("eval").join(f));
        // The legend box is at most 400 x 110 pixels at the top left; the path is outside it.
        let orange: Vec<usize> = px.chunks(3).enumerate().filter(|(i, p)| p == &[255, 127, 14] && !(i % w < 400 && i / w < 110)).map(|(i, _)| i / w).collect();
        assert!(w >= 480 && orange.len() > 50, "{f}: {w}x{h}, {} orange pixels", orange.len());
        // Below the horizon (the lower half): the path is on the ground.
        let lower = orange.iter().filter(|&&row| row >= h / 2).count();
        assert!(lower * 10 >= orange.len() * 9, "{f}: {lower} of {} orange pixels below the horizon", orange.len());
        assert!(dark(&px, w, 8..300, 6..26) > 60, "{f}: the frame's name and RFS in the legend box");
        assert!(px[..w * 110 * 3].chunks(3).filter(|p| p == &[255, 127, 14]).count() > 20, "{f}: the legend's orange swatch");
    }
    let sc = ok(&["score", "--cases", &d("eval/cases.json")]);
    let sc: serde_json::Value = serde_json::from_slice(&sc.stdout).unwrap();
    assert_eq!(sc["aggregate"]["frame_mean"].as_f64(), m["rfs"].as_f64(), "ogd score of eval's cases");
    // A rerun predicts nothing again; with scenario clusters (here: half the frames by their own
    // names, the rest by their sequence's, which puts them in a second cluster) it reports the
    // challenge's headline, the mean over the clusters' means.
    let names: Vec<&str> = preds.iter().map(|p| p["frame"].as_str().unwrap()).collect();
    let mut clusters: serde_json::Map<String, serde_json::Value> = names[..12].iter().map(|n| (n.to_string(), "pedestrian".into())).collect();
    let sequence = names[12].rsplit_once('-').unwrap().0;
    assert!(names[12..].iter().all(|n| n.starts_with(sequence)), "{names:?}");
    clusters.insert(sequence.into(), "construction".into());
    std::fs::write(dir.join("clusters.json"), serde_json::Value::Object(clusters).to_string()).unwrap();
    predict(&["--clusters", &d("clusters.json")]);
    assert_eq!(std::fs::read_to_string(dir.join("predictions/predictions.jsonl")).unwrap(), lines, "a rerun predicted frames again");
    let c = json(&dir.join("predictions/scores.json"));
    let per = c["rfs_per_cluster"].as_object().unwrap();
    assert_eq!(per.len(), 2, "{c}");
    let mean = (per["pedestrian"].as_f64().unwrap() + per["construction"].as_f64().unwrap()) / 2.0;
    assert!((c["rfs_over_clusters"].as_f64().unwrap() - mean).abs() < 1e-12 && (mean - c["rfs"].as_f64().unwrap()).abs() < 1e-9, "{c}");
    assert_eq!(c["unclustered_frames"], 0);

    // Killed at step 15 (after the checkpoint at step 10) and resumed: the same decoder, bit for bit.
    let o = run(&job("resumed", &[]), &[("OGD_FAULT", "steps:15")]);
    assert_eq!(o.status.code(), Some(86), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(json(&latest_checkpoint(&runs.join("resumed")).join("state.json"))["step"], 10);
    ok(&job("resumed", &[]));
    for f in ["model.safetensors", "realnum/model.safetensors"] {
        let diff = tensors_difference(&runs.join("resumed/final/decoder").join(f), &runs.join("straight/final/decoder").join(f));
        assert!(diff == 0.0, "the resumed decoder's {f} differs from the uninterrupted run's by {diff:.2e}");
    }
    let steps: Vec<u64> = metrics(&runs.join("resumed/metrics.jsonl")).iter().filter_map(|l| l.get("loss").map(|_| l["step"].as_u64().unwrap())).collect();
    assert_eq!(steps, (1..=40).collect::<Vec<_>>(), "each step logged once across the kill");
    // Two runs of the same job (one of them killed and resumed) score every held-out frame to the last
    // digit alike: what makes the Table 2 of scripts/demo.sh the same on every run.
    let (a, b) = (json(&runs.join("resumed/summary.json")), json(&runs.join("straight/summary.json")));
    assert_eq!(a["frames_after"].as_array().map(|f| f.len()), Some(5), "{a}");
    assert_eq!((&a["frames_after"], &a["rfs_ci95_after"]), (&b["frames_after"], &b["rfs_ci95_after"]));

    // Data-parallel over 2 ranks: the same training (per-step and held-out losses; distill.rs says
    // why not the weights).
    let o = mpirun(2, &job("two-ranks", &[]));
    assert!(o.status.success(), "2-rank train-decoder failed ({:?}):\n{}", o.status.code(), String::from_utf8_lossy(&o.stderr));
    assert_eq!(json(&runs.join("two-ranks/summary.json"))["ranks"], 2);
    let g = loss_gap(&runs.join("two-ranks"), &runs.join("straight"));
    assert!(g < 1e-3, "2 ranks vs 1: the per-step loss differs by up to {g:.2e}");
    eprintln!("2 ranks vs 1: losses within {g:.1e}");

    // ZeRO-2 with the optimizer state in host memory over the same 2 ranks (each rank updates half of
    // the flat buffer, gradients reduce-scattered), killed after step 15 and resumed on 1 rank at
    // stage 0: checkpoints hold the whole state, so it trains on as the others do.
    let zero2 = ["parallel.zero_optimization.stage=2", "parallel.zero_optimization.offload_optimizer.device=cpu"];
    let loud: Vec<String> = job("zero2", &zero2).into_iter().filter(|a| a != "-q").collect();
    let o = mpirun_with(2, &loud, &[("OGD_FAULT", "steps:15")], 600);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("OGD_FAULT: stopping at"), "the fault point stops the 2-rank ZeRO-2 run:\n{err}");
    assert!(err.contains("optimizer state partitioned (ZeRO-2)"), "the optimizer state is partitioned:\n{err}");
    ok(&job("zero2", &[]));
    let g = loss_gap(&runs.join("zero2"), &runs.join("two-ranks"));
    assert!(g < 1e-3, "ZeRO-2 on 2 ranks, resumed on 1 at stage 0, vs stage 0 on 2: losses up to {g:.2e} apart");
    eprintln!("ZeRO-2 (2 ranks, optimizer offloaded) then stage 0 (1 rank): losses within {g:.1e} of the 2-rank stage-0 run");

    // decoder.waypoints = "text" (the text-based waypoints ablation): the LLM learns to write the
    // waypoints as tokens after [STATE] (cross-entropy falls, teacher-forced token accuracy rises);
    // predict generates and parses them, and a frame whose text does not parse is predicted by
    // constant velocity and counted, the same count in predict's scores and eval's metrics.
    let text = ["decoder.waypoints=\"text\"", "decoder.max_new_tokens=200"];
    // (The head-only and vision runs checked below train beside it.)
    let vision = ["decoder.train_llm=false", "decoder.train_vision=true", "schedule.max_steps=3"];
    ok_together(&[&job("text", &text), &job("head-only", &["decoder.train_llm=false"]), &job("vision", &vision)]);
    let m = metrics(&runs.join("text/metrics.jsonl"));
    let part = |k: &str, r: std::ops::Range<usize>| -> f64 { m.iter().filter(|l| l.get("loss").is_some()).skip(r.start).take(r.len()).map(|l| l[k].as_f64().unwrap()).sum::<f64>() / r.len() as f64 };
    let (ce, acc) = ((part("loss", 0..5), part("loss", 35..40)), (part("token_accuracy", 0..5), part("token_accuracy", 35..40)));
    assert!(ce.1 < 0.7 * ce.0 && acc.1 > acc.0 + 0.1, "text waypoints: cross-entropy {:.3} -> {:.3}, token accuracy {:.3} -> {:.3}", ce.0, ce.1, acc.0, acc.1);
    let s = json(&runs.join("text/summary.json"));
    assert_eq!(s["waypoints"], "text");
    let parsed = s["parsed_fraction_after"].as_f64().unwrap();
    let mut tp = vec!["-q".to_string(), "predict".into(), "--config".into(), "jobs/decoder-tiny.toml".into()];
    for set in [format!("data.reasoning={}", d("reasoning.jsonl")), format!("model.decoder={}", runs.join("text/final/decoder").display()), text[0].into(), text[1].into()] {
        tp.extend(["--set".to_string(), set]);
    }
    tp.extend(["--out".to_string(), d("text-predictions")]);
    ok(&tp);
    let (sc, lines) = (json(&dir.join("text-predictions/scores.json")), std::fs::read_to_string(dir.join("text-predictions/predictions.jsonl")).unwrap());
    let unparsed = sc["unparsed_frames"].as_u64().unwrap();
    assert_eq!((lines.lines().count() as u64, lines.matches("\"parsed\":false").count() as u64), (24, unparsed), "{sc}");
    ok(&["-q", "eval", "--config", "jobs/decoder-tiny.toml", "--set", &format!("data.reasoning={}", d("reasoning.jsonl")), "--predictions", &d("text-predictions/predictions.jsonl"), "--out", &d("text-eval"), "--plots", "0"]);
    assert_eq!(json(&dir.join("text-eval/metrics.json"))["unparsed_frames"].as_u64(), Some(unparsed));
    eprintln!("text waypoints: cross-entropy {:.2} -> {:.2}, token accuracy {:.2} -> {:.2}; {:.0}% of held-out frames parsed, {unparsed} of 24 unparsed in predict", ce.0, ce.1, acc.0, acc.1, 100.0 * parsed);

    // Table 2 (scripts/reference/table2.py) of these runs, under the names the demo gives them: every
    // row with its 95% interval, the paper's orderings with a verdict, the same table twice.
    let table = dir.join("table");
    std::fs::create_dir_all(&table).unwrap();
    for (name, run) in [("decoder", "with-reasoning"), ("decoder-direct", "direct"), ("decoder-text-waypoints", "text"), ("decoder-vit", "vision")] {
        std::os::unix::fs::symlink(runs.join(run), table.join(name)).unwrap();
    }
    let table2 = |out: &str| {
        let o = std::process::Command::new("python3").args(["scripts/reference/table2.py", &table.display().to_string(), "--json", &d(out)]).current_dir(crate::common::repo()).output().unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        String::from_utf8(o.stdout).unwrap()
    };
    let (t1, t2) = (table2("table-1.json"), table2("table-2.json"));
    assert_eq!(t1, t2, "the same runs give the same table");
    let t = json(&dir.join("table-1.json"));
    let rows: Vec<&str> = t["rows"].as_array().unwrap().iter().map(|r| r["run"].as_str().unwrap()).collect();
    assert_eq!(rows, ["constant velocity", "decoder-direct", "decoder", "decoder-text-waypoints", "decoder-vit"], "{t1}");
    assert!(t["rows"].as_array().unwrap().iter().all(|r| r["rfs_ci95"][0].as_f64().unwrap() <= r["rfs"].as_f64().unwrap() && r["rfs"].as_f64().unwrap() <= r["rfs_ci95"][1].as_f64().unwrap()), "{t1}");
    let claims: Vec<&str> = t["claims"].as_array().unwrap().iter().map(|c| c["verdict"].as_str().unwrap()).collect();
    assert!(claims.len() == 3 && claims.iter().all(|v| ["holds, significant", "reversed, significant", "not significant at this size"].contains(v)), "{t1}");
    eprintln!("{t1}");

    // decoder.train_llm = false trains the head alone: the backbone comes out as it went in.
    let backbone = tensors_difference(&runs.join("head-only/final/decoder/model.safetensors"), &dir.join("decoder-init/model.safetensors"));
    assert!(backbone == 0.0, "a head-only run changed the backbone by {backbone:.2e}");
    let head = tensors_difference(&runs.join("head-only/final/decoder/realnum/model.safetensors"), &dir.join("decoder-init/realnum/model.safetensors"));
    assert!(head > 0.0, "a head-only run left the head as it was");

    // decoder.train_vision (the fine-tuned-ViT ablation) with the LLM frozen: the vision tower and
    // projector change, the LLM does not.
    let (before, after) = (ogd_checkpoints::safetensors::Checkpoint::open(&dir.join("decoder-init/model.safetensors")).unwrap(), ogd_checkpoints::safetensors::Checkpoint::open(&runs.join("vision/final/decoder/model.safetensors")).unwrap());
    let mut changed = std::collections::BTreeSet::new();
    for n in before.names() {
        let (p, q) = (before.load(n, tch::Kind::Float, tch::Device::Cpu).unwrap(), after.load(n, tch::Kind::Float, tch::Device::Cpu).unwrap());
        if !p.equal(&q) {
            changed.insert(n.split('.').next().unwrap().to_string());
        }
    }
    assert_eq!(changed.into_iter().collect::<Vec<_>>(), ["mlp1", "vision_model"], "train_vision changed other parts");

    // The decoder's data at inference is the student's reasoning: `ogd reason` writes it as a
    // reasoning set (every frame, resumable), and the decoder trains on it.
    ok(&["-q", "model", "init", "--config", "jobs/tiny/student-config.json", "--out", &d("student"), "--tokenizer", "tests/fixtures/tokenizer/tokenizer.json", "--seed", "2", "--std", "0.15"]);
    let reason = ["-q", "reason", "--config", "jobs/distill-tiny.toml", "--set", &format!("model.student={}", d("student")), "--set", &format!("data.reasoning={}", d("reasoning.jsonl")), "--out", &d("student-reasoning.jsonl"), "--max-new-tokens", "12"];
    ok(&reason);
    let set = std::fs::read_to_string(dir.join("student-reasoning.jsonl")).unwrap();
    let lines: Vec<serde_json::Value> = set.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(lines.len(), 24);
    assert!(lines.iter().all(|l| l["teacher"].as_str().unwrap().starts_with("student:") && l["prompt_version"] == "student-v1"), "{}", lines[0]);
    ok(&reason);
    assert_eq!(std::fs::read_to_string(dir.join("student-reasoning.jsonl")).unwrap(), set, "a rerun rewrote frames it had");
    ok(&job("on-student-reasoning", &[&format!("data.reasoning={}", d("student-reasoning.jsonl")), "schedule.max_steps=3"]));
    assert_eq!(json(&runs.join("on-student-reasoning/summary.json"))["steps"], 3);
}

/// A decoded RGB PNG: width, height, pixels.
fn decode_png(path: &std::path::Path) -> (usize, usize, Vec<u8>) {
    let mut reader = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(path).unwrap())).read_info().unwrap();
    let mut px = vec![0u8; reader.output_buffer_size()];
    let info = reader.next_frame(&mut px).unwrap();
    px.truncate(info.buffer_size());
    (info.width as usize, info.height as usize, px)
}

/// Dark pixels (text, axes) in the box u x v of an RGB picture `w` wide.
fn dark(px: &[u8], w: usize, u: std::ops::Range<usize>, v: std::ops::Range<usize>) -> usize {
    v.flat_map(|y| u.clone().map(move |x| (y * w + x) * 3)).filter(|&i| px[i..i + 3].iter().all(|&c| c < 110)).count()
}
