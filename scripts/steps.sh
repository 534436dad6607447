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
