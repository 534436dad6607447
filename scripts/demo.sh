#!/usr/bin/env bash
# `make demo`: the main job on the built-in synthetic default, as far as the pipeline exists.
# Usage: scripts/demo.sh OGD_BIN RUN_DIR
set -euo pipefail
ogd=${1:?usage: demo.sh OGD_BIN RUN_DIR}
dir=${2:?usage: demo.sh OGD_BIN RUN_DIR}
mkdir -p "$dir"
step() { printf '\n== %s\n' "$*" >&2; }

step "ogd doctor: what this machine can run"
"$ogd" doctor | tee "$dir/doctor.txt"

step "the default job config, as every stage reads it"
"$ogd" config --set run.name=demo | tee "$dir/config.toml"

step "synthetic driving world: 24 validation frames (5 cameras, rated trajectories) as WOD-E2E TFRecords"
"$ogd" data synth --out "$dir/frames" --frames 24 --seed 7 --split val --frames-per-shard 12
"$ogd" data inspect "$dir/frames/val_*" | head -n 4

step "reasoning set: the template teacher's reflective reasoning per frame (resumable JSONL)"
"$ogd" data reflect --input "$dir/frames/val_*" --out "$dir/reasoning.jsonl"
python3 -c 'import json,sys; r=json.loads(open(sys.argv[1]).readline()); print(r["frame"]); print(r["reasoning"])' "$dir/reasoning.jsonl"

# The offline distillation pipeline on tiny models (jobs/sft-tiny.toml, jobs/distill-tiny.toml), with
# every path moved into this demo's folder.
paths=(--set "run.out_dir=$dir/runs" --set "data.reasoning=$dir/reasoning.jsonl" --set "distill.cache=$dir/teacher-cache")
tok=tests/fixtures/tokenizer/tokenizer.json
step "tiny InternVL teacher (hidden 96) and student (hidden 64), random weights, as model folders"
[ -e "$dir/teacher-init/model.safetensors" ] || "$ogd" model init --config jobs/tiny/teacher-config.json --out "$dir/teacher-init" --tokenizer $tok --seed 1 --std 0.15
[ -e "$dir/student-init/model.safetensors" ] || "$ogd" model init --config jobs/tiny/student-config.json --out "$dir/student-init" --tokenizer $tok --seed 2 --std 0.15

step "sft the tiny teacher on the reasoning set (LoRA; resumes if interrupted)"
"$ogd" sft --config jobs/sft-tiny.toml "${paths[@]}" --set "model.student=$dir/teacher-init"
cat "$dir/runs/sft-teacher/summary.json"

step "cache the teacher: tokens, hidden states (bf16) and top-8 logits per reasoning token, checksummed shards"
"$ogd" cache-teacher --config jobs/distill-tiny.toml "${paths[@]}" --set "model.teacher=$dir/teacher-init" \
  --set "model.teacher_adapter=$dir/runs/sft-teacher/final/adapter" --set "model.student=$dir/student-init"
python3 -c 'import json,sys; m=json.load(open(sys.argv[1])); print(len(m["shards"]), "shards,", sum(len(s["samples"]) for s in m["shards"]), "samples,", sum(s["tokens"] for s in m["shards"]), "tokens, complete:", m["complete"])' "$dir/teacher-cache/manifest.json"

step "distill the tiny student from the cache (CE + top-k KL + projected hidden-state L2)"
"$ogd" distill --config jobs/distill-tiny.toml "${paths[@]}" --set "model.student=$dir/student-init"
cat "$dir/runs/distill-student/summary.json"

step "RealNum decoder: a tiny InternVL backbone (hidden 64) + [STATE] CNN + [ACTION] query + waypoint GRU"
[ -e "$dir/decoder-backbone/model.safetensors" ] || "$ogd" model init --config jobs/tiny/student-config.json --out "$dir/decoder-backbone" --tokenizer $tok --seed 3 --std 0.15
[ -e "$dir/decoder-init/realnum" ] || "$ogd" model init-decoder --backbone "$dir/decoder-backbone" --head-config jobs/tiny/realnum-config.json --out "$dir/decoder-init"

step "the distilled student's own reasoning for every frame (what the decoder reads at inference; resumable)"
"$ogd" reason --config jobs/distill-tiny.toml "${paths[@]}" --set "model.student=$dir/student-init" \
  --adapter "$dir/runs/distill-student/final/adapter" --out "$dir/student-reasoning.jsonl" --max-new-tokens 120
python3 -c 'import json,sys; r=json.loads(open(sys.argv[1]).readline()); print(r["frame"]); print(r["reasoning"])' "$dir/student-reasoning.jsonl"

step "train the decoder on the student's reasoning + tiles + past states -> 20 waypoints, worst-axis loss; held-out RFS and ADE before/after"
"$ogd" train-decoder --config jobs/decoder-tiny.toml --set "run.out_dir=$dir/runs" --set "data.reasoning=$dir/student-reasoning.jsonl" --set "model.decoder=$dir/decoder-init"
# summary.json without the per-frame lists (frames_before, frames_after, frames_constant_velocity).
python3 -c 'import json,sys; s=json.load(open(sys.argv[1])); print(json.dumps({k: v for k, v in s.items() if not k.startswith("frames")}, indent=1))' "$dir/runs/decoder/summary.json"

step "ablations: the same decoder without reasoning (Direct Prediction), on single-round reasoning (no expert guidance), on the teacher's reflective reasoning, writing its waypoints as text, and with its ViT fine-tuned"
dec=(--config jobs/decoder-tiny.toml --set "run.out_dir=$dir/runs" --set "model.decoder=$dir/decoder-init")
"$ogd" -q train-decoder "${dec[@]}" --set "data.reasoning=$dir/student-reasoning.jsonl" --set run.name=decoder-direct --set decoder.reasoning=false
"$ogd" -q data reflect --input "$dir/frames/val_*" --out "$dir/reasoning-single.jsonl" --teacher template-single
"$ogd" -q train-decoder "${dec[@]}" --set "data.reasoning=$dir/reasoning-single.jsonl" --set run.name=decoder-single-round
"$ogd" -q train-decoder "${dec[@]}" --set "data.reasoning=$dir/reasoning.jsonl" --set run.name=decoder-reflective
"$ogd" -q train-decoder "${dec[@]}" --set "data.reasoning=$dir/student-reasoning.jsonl" --set run.name=decoder-text-waypoints --set 'decoder.waypoints="text"'
"$ogd" -q train-decoder "${dec[@]}" --set "data.reasoning=$dir/student-reasoning.jsonl" --set run.name=decoder-vit --set decoder.train_vision=true

step "predict with the trained decoder: waypoints per frame, the challenge submission, RFS and ADE over all 24 frames"
"$ogd" predict --config jobs/decoder-tiny.toml --set "data.reasoning=$dir/student-reasoning.jsonl" \
  --set "model.decoder=$dir/runs/decoder/final/decoder" --out "$dir/predictions" --method-name ogd-demo
cat "$dir/predictions/scores.json"; echo

step "evaluate the predictions: RFS, ADE@3s/5s, error by horizon, per intent, beside constant velocity (report.md with plots)"
"$ogd" eval --config jobs/decoder-tiny.toml --set "data.reasoning=$dir/student-reasoning.jsonl" \
  --predictions "$dir/predictions/predictions.jsonl" --out "$dir/eval"

step "RFS and ADE of 300 reference frames (the official metric's outputs are in tests/fixtures)"
"$ogd" score --cases tests/fixtures/rfs_cases.json > "$dir/scores.json"
python3 -c 'import json,sys; a=json.load(open(sys.argv[1]))["aggregate"]; print(json.dumps(a, indent=1))' "$dir/scores.json"

step "the variants on the held-out frames (as the paper's Table 2; tiny models, synthetic world), with 95% bootstrap intervals"
python3 scripts/reference/table2.py "$dir/runs" --json "$dir/table2.json"
printf '\nreport: %s\n' "$dir/eval/report.md" >&2
printf '\ndemo done: outputs in %s\n' "$dir" >&2
