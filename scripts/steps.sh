# Sourced by the GPU-machine scripts: `step NAME COMMAND...` runs a command under a time limit, logs it
# to $OUT/NAME.log and remembers the outcome; `summary` prints the table of outcomes last.
# OGD_GPU_STEPS="a b ...": only the steps named (when little device time is left).
# OGD_STEP_TIMEOUT: seconds per step (200), so that one stuck step does not eat the call's device time.
declare -a summary_rows
step() {
  local name=$1; shift
  if [ -n "${OGD_GPU_STEPS:-}" ] && [[ " $OGD_GPU_STEPS " != *" $name "* ]]; then return; fi
  printf '\n== %s: %s\n' "$name" "$*"
  local t0=$(date +%s%N)
  timeout "${OGD_STEP_TIMEOUT:-200}" "$@" 2>&1 | tee "$OUT/$name.log"
  local rc=${PIPESTATUS[0]}
  local ms=$(( ($(date +%s%N) - t0) / 1000000 ))
  summary_rows+=("$(printf '%-24s %-6s %8d ms' "$name" "$([ "$rc" = 0 ] && echo ok || echo "rc=$rc")" "$ms")")
}
summary() { # summary CARD
  printf '\n== summary (card: %s)\n' "$1"
  printf '%s\n' "${summary_rows[@]}" | tee "$OUT/summary.txt"
}

# tiny_world BIN DIR FRAMES: the tiny distill job's inputs in DIR (made afresh, on the CPU, by BIN):
# FRAMES synthetic frames and their template reasoning, the tiny teacher (sft'd for 2 steps) and
# student, and the teacher's cache; gpu-check.sh's distill steps and two-gpu.sh's killed runs start
# from it. Exported: `step` runs commands under `timeout`, which sees no shell functions.
tiny_world() {
  local b=$1 d=$2 frames=$3 tok=tests/fixtures/tokenizer/tokenizer.json
  local P=(--set "run.out_dir=$d/runs" --set "data.reasoning=$d/reasoning.jsonl" --set "distill.cache=$d/cache")
  rm -rf "$d" && mkdir -p "$d" &&
    "$b" -q data synth --out "$d/frames" --frames "$frames" --seed 7 --split val --frames-per-shard 12 &&
    "$b" -q data reflect --input "$d/frames/val_*" --out "$d/reasoning.jsonl" &&
    "$b" -q model init --config jobs/tiny/teacher-config.json --out "$d/teacher" --tokenizer $tok --seed 1 --std 0.15 &&
    "$b" -q model init --config jobs/tiny/student-config.json --out "$d/student" --tokenizer $tok --seed 2 --std 0.15 &&
    "$b" -q sft --config jobs/sft-tiny.toml "${P[@]}" --set "model.student=$d/teacher" --set schedule.max_steps=2 --set distill.generate_eval=0 &&
    "$b" -q cache-teacher --config jobs/distill-tiny.toml "${P[@]}" --set "model.teacher=$d/teacher" \
      --set "model.teacher_adapter=$d/runs/sft-teacher/final/adapter" --set "model.student=$d/student"
}
export -f tiny_world
