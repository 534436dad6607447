#!/usr/bin/env bash
# The debug-mode step (jobs/distill-8b-debug.toml, every layer streamed: no budget) with LoRA dropout,
# the optimizer offload and its overlap switched off one at a time, to see where its time goes (docs/benchmarks.md).
# Run on the GPU machine: OGD_BIN=.carry/ogd OUT=... scripts/debug-variants.sh
set -uo pipefail
source "$(dirname "$0")/gpu-env.sh"
B=${OGD_BIN:-.carry/ogd}; O=${OUT:-/tmp/ogd-gpu-check}; mkdir -p "$O"
base=$(grep -v '^gpu_memory_budget' jobs/distill-8b-debug.toml)
variant() { # NAME SED-EXPRESSION [BENCH ARGS...]
  local name=$1 expr=$2; shift 2
  printf '%s\n' "$base" | sed "$expr" > "$O/$name.toml"
  "$B" -q bench distill --config "$O/$name.toml" --iters 3 --json "$O/$name.json" "$@" 2>&1 | grep -v 'chunked vs whole' | tail -2
}
# The host AdamW before the next step instead of behind its forward.
variant stream-sync-adamw 's/^x//' --sync-adamw
variant stream-nodropout 's/^dropout = 0.05/dropout = 0.0/'
variant stream-gpu-adamw 's/, offload_optimizer = { device = "cpu" }//'
variant stream-nodropout-gpu-adamw 's/^dropout = 0.05/dropout = 0.0/; s/, offload_optimizer = { device = "cpu" }//'
