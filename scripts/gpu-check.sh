#!/usr/bin/env bash
# Every GPU check of ogd in one call on the GPU machine (docs/gpu.md). Builds nothing: it runs the
# carried release binary. Run from the repository root:
#   OGD_BIN=.carry/ogd scripts/gpu-check.sh            (logs under $OUT, or /tmp/ogd-gpu-check)
# Later issues add their steps at the end; the summary table is printed last.
set -uo pipefail
OGD_BIN=${OGD_BIN:-.carry/ogd}
OUT=${OUT:-/tmp/ogd-gpu-check}
mkdir -p "$OUT"

# libtorch, NVRTC and NCCL from that machine's torch (the same 2.11.0+cu130 as the build's).
torch_dir=$(python3 -c 'import os, torch; print(os.path.dirname(torch.__file__))')
site=$(dirname "$torch_dir")
libdir=/tmp/ogd-lib
mkdir -p "$libdir"
# cudarc asks for libnccl.so; the wheel ships libnccl.so.2 (the copy libtorch loads: one NCCL).
ln -sfn "$site/nvidia/nccl/lib/libnccl.so.2" "$libdir/libnccl.so"
export LD_LIBRARY_PATH="$libdir:$site/nvidia/cu13/lib:$torch_dir/lib${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
export NCCL_NVLS_ENABLE=0 # leave NVLink multicast off on shared machines

declare -a summary
step() { # step NAME COMMAND...: run, log to $OUT/NAME.log, remember the outcome
  local name=$1; shift
  printf '\n== %s: %s\n' "$name" "$*"
  local t0=$(date +%s%N)
  "$@" 2>&1 | tee "$OUT/$name.log"
  local rc=${PIPESTATUS[0]}
  local ms=$(( ($(date +%s%N) - t0) / 1000000 ))
  summary+=("$(printf '%-24s %-6s %8d ms' "$name" "$([ "$rc" = 0 ] && echo ok || echo "rc=$rc")" "$ms")")
}

step machine bash -c 'nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv; uname -r; nproc; free -g | head -2;
  echo "python torch: $(python3 -c "import torch; print(torch.__version__, torch.version.cuda)")";
  echo "MPI runtime: $(ldconfig -p | grep -c libmpi) libmpi entries in ld cache; mpirun: $(command -v mpirun || echo none)"'
step binary-deps bash -c "ls -l '$OGD_BIN' && ldd '$OGD_BIN' | grep -E 'torch|mpi|not found'"
step doctor "$OGD_BIN" doctor --gpu

# --- ops (issue 3): the worst-axis loss and RFS kernels -----------------------------------------
# RFS of the official-reference fixtures on the GPU, compared with the official outputs.
step score-cuda bash -c "'$OGD_BIN' score --device cuda --cases tests/fixtures/rfs_cases.json > '$OUT/score-cuda.json' &&
  python3 scripts/reference/compare_scores.py '$OUT/score-cuda.json' tests/fixtures/rfs_expected.json"
# --- models (issue 5): InternVL forward on CUDA (fused SDPA) against transformers' f32 outputs ----
ref=tests/fixtures/models/internvl-300m-hub/reference.safetensors
step forward-cuda-f32 bash -c "'$OGD_BIN' forward --model tests/fixtures/models/internvl-300m-original --input $ref --out '$OUT/fwd-f32.safetensors' --device cuda &&
  python3 scripts/reference/compare_tensors.py '$OUT/fwd-f32.safetensors' $ref last_hidden_state logits --rtol 1e-4"
step forward-cuda-bf16 bash -c "'$OGD_BIN' forward --model tests/fixtures/models/internvl-300m-original --input $ref --out '$OUT/fwd-bf16.safetensors' --device cuda --dtype bf16 &&
  python3 scripts/reference/compare_tensors.py '$OUT/fwd-bf16.safetensors' $ref last_hidden_state logits --rtol 3e-2"

# Kernel checks against the CPU reference, then timings beside the tch composite (docs/benchmarks.md).
step bench-loss "$OGD_BIN" bench loss ${OGD_BENCH_LOSS_ARGS:-}
# Launches of one forward + backward at batch 32, counted by Nsight Compute inside a profiler range.
for path in kernel; do
  step launches-b32-$path bash -c "ncu --profile-from-start off --csv --metrics gpu__time_duration.sum '$OGD_BIN' bench loss --profile-once 32 --profile-path $path > '$OUT/ncu-b32-$path.csv' 2>&1;
    python3 scripts/reference/count_launches.py '$OUT/ncu-b32-$path.csv'"
done
# Context, after the acceptance checks: ego axes at 1 M frames, and the composite's launch count.
# OGD_GPU_QUICK=1 stops here (when the session's device time is short).
if [ "${OGD_GPU_QUICK:-0}" != 1 ]; then
step bench-loss-ego "$OGD_BIN" bench loss --axes ego --sizes 1048576 --iters 10
step launches-b32-tch bash -c "ncu --profile-from-start off --csv --metrics gpu__time_duration.sum '$OGD_BIN' bench loss --profile-once 32 --profile-path tch > '$OUT/ncu-b32-tch.csv' 2>&1;
  python3 scripts/reference/count_launches.py '$OUT/ncu-b32-tch.csv'"
fi

printf '\n== summary (card: %s)\n' "$(nvidia-smi --query-gpu=name --format=csv,noheader | head -1)"
printf '%s\n' "${summary[@]}" | tee "$OUT/summary.txt"
