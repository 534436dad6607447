#!/usr/bin/env bash
# The whole pipeline at the paper's shapes on one GPU, as a user runs it (issue 37): synthetic frames at
# the real cameras' size, the template teacher's reasoning, random models of InternVL3-8B's shape (the
# student), InternVL3-78B's widths (the teacher, 4 LLM and 4 vision layers) and InternVL3-1B's shape
# (the decoder backbone), then cache-teacher, distill (40 steps, a checkpoint every 10, SIGKILLed after
# its second checkpoint and resumed, beside an uninterrupted run), the student's reasoning, train-decoder,
# predict and eval, each through its own command and job file (jobs/pipeline-gpu/). Per stage: wall time,
# throughput, peak GPU memory, the GPU's busy share (nvidia-smi, sampled); scripts/reference/
# pipeline_table.py writes $OUT/pipeline.md and exits 1 when the resumed run's losses leave the
# uninterrupted run's.
#
#   OGD_BIN=.carry/ogd scripts/gpu-pipeline.sh                 (on the GPU machine; $OUT keeps the logs)
#   OGD_PIPELINE_DEVICE=cpu OGD_BIN=target/debug/ogd scripts/gpu-pipeline.sh
#                                                              (tiny shapes on the CPU: the CI test)
set -uo pipefail
OGD_BIN=${OGD_BIN:-.carry/ogd}
OUT=${OUT:-/tmp/ogd-gpu-pipeline}
DEVICE=${OGD_PIPELINE_DEVICE:-cuda}
d=${OGD_PIPELINE_DIR:-$OUT/pipeline}
mkdir -p "$OUT" && rm -rf "$d" && mkdir -p "$d"
tok=tests/fixtures/tokenizer/tokenizer.json
b=$OGD_BIN
py=${OGD_PYTHON:-python3} # the reference tools' Python (torch, safetensors): the project's venv under make

if [ "$DEVICE" = cuda ]; then
  source "$(dirname "$0")/gpu-env.sh"
  cfg=jobs/pipeline-gpu; student_cfg=$cfg/student-config.json; teacher_cfg=$cfg/teacher-config.json; backbone_cfg=$cfg/decoder-backbone-config.json
  frames=${OGD_PIPELINE_FRAMES:-128}; width=972; height=1079; reason_batch=32; decode=graph; max_new=300
  init_dtype=bf16 # as released checkpoints: an 8B student in 16 GB
  dev_sets=()
else
  cfg=jobs/pipeline-gpu; student_cfg=jobs/tiny/student-config.json; teacher_cfg=jobs/tiny/teacher-config.json; backbone_cfg=jobs/tiny/student-config.json
  frames=${OGD_PIPELINE_FRAMES:-16}; width=448; height=448; reason_batch=4; decode=graph; max_new=24
  init_dtype=f32
  # Tiny shapes in f32 on one thread (bit-identical resume); fewer steps.
  dev_sets=(--set run.device=cpu --set run.threads=1 --set parallel.bf16.enabled=false --set schedule.max_steps=12 --set schedule.warmup_steps=2)
fi
# On a GPU the distill runs use libtorch's deterministic algorithms (run.deterministic), so the resumed
# run can be held to the uninterrupted one bit for bit; OGD_PIPELINE_DETERMINISTIC=0 leaves them off.
[ "$DEVICE" = cuda ] && [ "${OGD_PIPELINE_DETERMINISTIC:-1}" = 1 ] && dev_sets+=(--set run.deterministic=true)
distill_sets=(--set "run.out_dir=$d/runs" --set "data.reasoning=$d/reasoning.jsonl" --set "distill.cache=$d/teacher-cache"
  --set "model.student=$d/student" --set "model.teacher=$d/teacher" "${dev_sets[@]}")
[ "$DEVICE" = cpu ] && distill_sets+=(--set distill.save_every=4 --set distill.eval_every=4 --set optimizer.lr=1e-2)
decoder_sets=(--set "run.out_dir=$d/runs" --set "data.reasoning=$d/student-reasoning.jsonl" --set "model.decoder=$d/decoder-init" "${dev_sets[@]}")
[ "$DEVICE" = cpu ] && decoder_sets+=(--set decoder.save_every=4 --set decoder.eval_every=4 --set optimizer.lr=3e-3)

# One line per stage in $OUT/stages.jsonl: name, wall seconds, what it made, peak GPU memory and busy share.
stages=$OUT/stages.jsonl; : > "$stages"
smi_pid=
sample_gpu() { # the GPU's utilisation and memory every 100 ms into $1, until stop_gpu
  [ "$DEVICE" = cuda ] || return 0
  nvidia-smi --query-gpu=utilization.gpu,memory.used --format=csv,noheader,nounits -lms 100 > "$1" 2>/dev/null & smi_pid=$!
}
stop_gpu() { [ -n "$smi_pid" ] && kill "$smi_pid" 2>/dev/null; wait "$smi_pid" 2>/dev/null; smi_pid=; }
stage() { # stage NAME COMMAND...: run it, timed and sampled; stop the script on failure
  local name=$1; shift
  printf '\n== %s: %s\n' "$name" "$*"
  sample_gpu "$OUT/smi-$name.csv"
  local t0=$(date +%s.%N)
  "$@" 2>&1 | tee "$OUT/$name.log"
  local rc=${PIPESTATUS[0]}
  local t1=$(date +%s.%N)
  stop_gpu
  "$py" - "$name" "$t0" "$t1" "$rc" "$OUT/smi-$name.csv" >> "$stages" <<'PY'
import json, os, sys
name, t0, t1, rc, smi = sys.argv[1], float(sys.argv[2]), float(sys.argv[3]), int(sys.argv[4]), sys.argv[5]
row = {"stage": name, "wall_s": t1 - t0, "rc": rc}
if os.path.exists(smi):
    util, mem = [], []
    for line in open(smi):
        try:
            u, m = (float(x) for x in line.split(","))
        except ValueError:
            continue
        util.append(u); mem.append(m)
    if util:
        row.update(gpu_busy=sum(util) / len(util) / 100, gpu_mem_peak_mib=max(mem), smi_samples=len(util))
print(json.dumps(row))
PY
  if [ "$rc" != 0 ]; then echo "stage $name failed (rc=$rc)"; exit "$rc"; fi
  # OGD_PIPELINE_UNTIL=STAGE: the table after that stage, and stop (a short GPU call).
  [ "$name" = "${OGD_PIPELINE_UNTIL:-}" ] && finish
  return 0
}
finish() {
  "$py" scripts/reference/pipeline_table.py "$d" "$OUT" --device "$DEVICE" | tee "$OUT/pipeline.md"
  exit "${PIPESTATUS[0]}"
}

stage frames "$b" -q data synth --out "$d/frames" --frames "$frames" --seed 7 --split val --width "$width" --height "$height" --frames-per-shard 64
stage reasoning "$b" -q data reflect --input "$d/frames/val_*" --out "$d/reasoning.jsonl"
stage models bash -c "'$b' -q model init --config $student_cfg --out '$d/student' --tokenizer $tok --seed 2 --std 0.02 --dtype $init_dtype &&
  '$b' -q model init --config $teacher_cfg --out '$d/teacher' --tokenizer $tok --seed 1 --std 0.02 --dtype $init_dtype &&
  '$b' -q model init --config $backbone_cfg --out '$d/backbone' --tokenizer $tok --seed 3 --std 0.02 --dtype $init_dtype &&
  '$b' -q model init-decoder --backbone '$d/backbone' --head-config jobs/tiny/realnum-config.json --out '$d/decoder-init' && du -sh '$d'/student '$d'/teacher '$d'/backbone"
stage cache-teacher "$b" cache-teacher --config $cfg/distill.toml "${distill_sets[@]}"
du -sb "$d/teacher-cache" | awk '{print "teacher cache bytes:", $1}' | tee -a "$OUT/cache-teacher.log"

# distill, uninterrupted; then the same run SIGKILLed once its second checkpoint is written, and resumed.
stage distill "$b" distill --config $cfg/distill.toml "${distill_sets[@]}" --set run.name=straight
killed() {
  local run=$d/runs/killed
  "$b" distill --config $cfg/distill.toml "${distill_sets[@]}" --set run.name=killed > "$OUT/distill-killed-first.log" 2>&1 & local pid=$!
  local n=0
  while kill -0 $pid 2>/dev/null; do
    n=$(ls "$run/checkpoints" 2>/dev/null | grep -c '^step-')
    [ "$n" -ge 2 ] && break
    sleep 0.05
  done
  kill -9 $pid 2>/dev/null; wait $pid 2>/dev/null
  echo "killed after checkpoint(s): $(ls "$run/checkpoints" | grep '^step-' | tr '\n' ' ')"
  [ "$n" -ge 2 ] || { echo "the run ended before its second checkpoint"; return 1; }
  "$b" distill --config $cfg/distill.toml "${distill_sets[@]}" --set run.name=killed --set run.resume=auto
}
stage distill-killed killed
# The distill step alone at the paper's sample shape on the same card, with the run's job file (its
# LoRA dropout, chunking, recompute) and kernels (deterministic when the runs are): what the run's
# seq_tokens_per_s is held to (pipeline_table.py).
bench_det=(); [ "${OGD_PIPELINE_DETERMINISTIC:-1}" = 1 ] && bench_det=(--deterministic)
[ "$DEVICE" = cuda ] && stage bench-distill "$b" bench distill --config $cfg/distill.toml "${bench_det[@]}" --json "$OUT/bench-distill.json"

stage reason "$b" reason --config $cfg/distill.toml "${distill_sets[@]}" --adapter "$d/runs/straight/final/adapter" \
  --out "$d/student-reasoning.jsonl" --max-new-tokens $max_new --batch $reason_batch --decode $decode
stage train-decoder "$b" train-decoder --config $cfg/decoder.toml "${decoder_sets[@]}"
stage predict "$b" predict --config $cfg/decoder.toml "${decoder_sets[@]}" --set "model.decoder=$d/runs/decoder/final/decoder" \
  --out "$d/predictions" --method-name ogd-pipeline
stage eval "$b" -q eval --config $cfg/decoder.toml "${decoder_sets[@]}" --predictions "$d/predictions/predictions.jsonl" --out "$d/eval"

finish
