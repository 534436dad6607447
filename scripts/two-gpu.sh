#!/usr/bin/env bash
# Issue 16's table in one call on a machine with two GPUs (docs/benchmarks.md, "Two GPUs"):
#   - the 8B-shaped distill step at jobs/distill-8b-2gpu.toml's settings (ZeRO-3, AdamW on the host) and
#     the InternVL3-1B decoder step at jobs/decoder-1b-2gpu.toml's (ZeRO-2), each on one GPU and on two
#     (`ogd launch --nproc 2`): loss at every step, tokens/s, peak memory per GPU, where a step waits;
#   - a rank killed mid-run, for the tiny distill job and the tiny decoder job at ZeRO-2 on two GPUs:
#     rank 1 stops after step 5, the other must stop within parallel.timeout_s naming it; the run is
#     resumed on two ranks, and a second one on one rank, each held to the uninterrupted two-rank run;
#   - the table (scripts/reference/two_gpu_table.py), printed and written to $OUT/two-gpu.md.
# Run from the repository root: OGD_BIN=.carry/ogd OUT=... scripts/two-gpu.sh
# OGD_TWO_DEVICE=cpu runs the same on the CPU at tiny shapes (how the shell was checked without GPUs).
set -uo pipefail
B=${OGD_BIN:-.carry/ogd}
OUT=${OUT:-/tmp/ogd-two-gpu}
DEV=${OGD_TWO_DEVICE:-cuda}
mkdir -p "$OUT"
source "$(dirname "$0")/steps.sh"
if [ "$DEV" = cuda ]; then
  source "$(dirname "$0")/gpu-env.sh"
  DIST=(--config jobs/distill-8b-2gpu.toml --batch 2 ${OGD_BENCH_DISTILL_ARGS:-})
  DEC=(--job jobs/decoder-1b-2gpu.toml --batch 2 ${OGD_BENCH_DECODER_ARGS:-})
  TOL=2e-2 # bf16 sums in another order on another rank layout
  card=$(nvidia-smi --query-gpu=name --format=csv,noheader | head -1)
else
  DIST=(--config jobs/distill-8b-2gpu.toml --batch 2 --device cpu --model-config jobs/tiny/student-config.json --teacher-hidden 96 --text 60 --reasoning 40 --tiles 1 --iters 1)
  DEC=(--job jobs/decoder-1b-2gpu.toml --batch 4 --device cpu --config jobs/tiny/student-config.json --head-config jobs/tiny/realnum-config.json --tiles 1 --text 40 --iters 2)
  TOL=1e-4 # f32
  card=cpu
fi

step machine bash -c 'nvidia-smi --query-gpu=index,name,memory.total --format=csv 2>/dev/null || echo "no nvidia-smi"; nvidia-smi topo -m 2>/dev/null | head -4; nproc; free -g | head -2'
step distill-one "$B" -q bench distill "${DIST[@]}" --json "$OUT/distill-one.json"
step distill-two "$B" -q launch --nproc 2 -- -q bench distill "${DIST[@]}" --json "$OUT/distill-two.json"
step decoder-one "$B" -q bench decoder "${DEC[@]}" --json "$OUT/decoder-one.json"
step decoder-two "$B" -q launch --nproc 2 -- -q bench decoder "${DEC[@]}" --json "$OUT/decoder-two.json"

# killed STAGE CMD CONFIG SETS...: the uninterrupted two-rank run, then two runs whose rank 1 stops after
# step 5 (each time: how long the launcher took to end, and whether it named rank 1), resumed on two
# ranks and on one; $OUT/kill-STAGE.json says what happened, the run folders hold the losses.
killed() {
  local stage=$1 cmd=$2 config=$3; shift 3
  local d="$OUT/kill/$stage" sets=(--set "run.out_dir=$OUT/kill/$stage-runs" --set "run.device=$DEV" --set parallel.timeout_s=60 "$@")
  local L=("$B" -q launch --nproc 2 --)
  "${L[@]}" -q "$cmd" --config "$config" "${sets[@]}" --set run.name=straight || return 1
  local json="{\"stage\": \"$stage\", \"timeout_s\": 60"
  for resume in two one; do
    local t0=$(date +%s%N)
    OGD_FAULT=steps:5 OGD_FAULT_RANK=1 "${L[@]}" -q "$cmd" --config "$config" "${sets[@]}" --set run.name=$resume 2> "$d-$resume.err"
    local rc=$? ms=$(( ($(date +%s%N) - t0) / 1000000 ))
    local named=false; grep -q 'rank 1 exited with status 86' "$d-$resume.err" && named=true
    json+=", \"$resume\": {\"killed_status\": $rc, \"named_rank_1\": $named, \"run_ms\": $ms}"
    if [ $resume = two ]; then "${L[@]}" -q "$cmd" --config "$config" "${sets[@]}" --set run.name=$resume || return 1
    else "$B" -q "$cmd" --config "$config" "${sets[@]}" --set run.name=$resume || return 1; fi
  done
  echo "$json, \"runs\": \"$OUT/kill/$stage-runs\"}" | tee "$OUT/kill-$stage.json"
}
export -f killed; export B DEV OUT # `step` runs commands under `timeout`, which sees no shell functions
step kill-setup bash -c "tiny_world '$B' '$OUT/kill' 24 && '$B' -q model init-decoder --backbone '$OUT/kill/student' --head-config jobs/tiny/realnum-config.json --out '$OUT/kill/decoder'"
k="$OUT/kill"
step kill-distill bash -c 'killed "$@"' killed distill distill jobs/distill-tiny.toml --set "data.reasoning=$k/reasoning.jsonl" --set "distill.cache=$k/cache" \
  --set "model.student=$k/student" --set schedule.max_steps=8 --set distill.save_every=1 --set distill.eval_every=0 --set distill.generate_eval=0
step kill-decoder bash -c 'killed "$@"' killed decoder train-decoder jobs/decoder-tiny.toml --set "data.reasoning=$k/reasoning.jsonl" --set "model.decoder=$k/decoder" \
  --set schedule.max_steps=8 --set decoder.save_every=1 --set decoder.eval_every=0 --set parallel.zero_optimization.stage=2
step table python3 scripts/reference/two_gpu_table.py "$OUT" --tol "$TOL" --card "$card"
summary "$card"
