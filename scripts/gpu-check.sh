#!/usr/bin/env bash
# Every GPU check of ogd in one call on the GPU machine (docs/gpu.md). Builds nothing: it runs the
# carried release binary. Run from the repository root:
#   OGD_BIN=.carry/ogd scripts/gpu-check.sh            (logs under $OUT, or /tmp/ogd-gpu-check)
# Later issues add their steps at the end; the summary table is printed last.
set -uo pipefail
OGD_BIN=${OGD_BIN:-.carry/ogd}
OUT=${OUT:-/tmp/ogd-gpu-check}
mkdir -p "$OUT"

source "$(dirname "$0")/gpu-env.sh"
source "$(dirname "$0")/steps.sh"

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

# --- decoder: train-decoder on the tiny world on CUDA (f32; the worst-axis kernel in training, its
# gradient through autograd.cpp) beside the same job on the CPU: losses within 1e-2 (cuDNN may use TF32
# for convolutions), held-out RFS up after training.
step decoder-cuda bash -c "d='$OUT/decoder'; rm -rf \$d; b='$OGD_BIN';
  \$b -q data synth --out \$d/frames --frames 24 --seed 7 --split val --frames-per-shard 12 &&
  \$b -q data reflect --input \"\$d/frames/val_*\" --out \$d/reasoning.jsonl &&
  \$b -q model init --config jobs/tiny/student-config.json --out \$d/backbone --tokenizer tests/fixtures/tokenizer/tokenizer.json --seed 3 --std 0.15 &&
  \$b -q model init-decoder --backbone \$d/backbone --head-config jobs/tiny/realnum-config.json --out \$d/init &&
  for dev in cpu cuda; do \$b -q train-decoder --config jobs/decoder-tiny.toml --set run.out_dir=\$d/runs --set run.name=\$dev --set run.device=\$dev \
    --set data.reasoning=\$d/reasoning.jsonl --set model.decoder=\$d/init --set parallel.bf16.enabled=false || exit 1; done &&
  python3 scripts/reference/compare_runs.py \$d/runs/cpu \$d/runs/cuda --max-gap 1e-2"

# --- distill: one step of the tiny distill job on CUDA in bf16 beside the same step on the CPU in f32
# (the teacher sft'd for 2 steps and cached on the CPU first): every loss part and the LoRA gradient
# norm within 2e-2 relative (scripts/reference/compare_step.py).
step distill-cuda bash -c "d='$OUT/distill'; b='$OGD_BIN'; P=\"--set run.out_dir=\$d/runs --set data.reasoning=\$d/reasoning.jsonl --set distill.cache=\$d/cache\";
  tiny_world \$b \$d 10 &&
  for dev in cpu cuda; do \$b -q distill --config jobs/distill-tiny.toml \$P --set model.student=\$d/student --set run.name=\$dev --set run.device=\$dev \
    --set schedule.max_steps=1 --set distill.generate_eval=0 || exit 1; done &&
  python3 scripts/reference/compare_step.py \$d/runs/cpu \$d/runs/cuda --rtol 2e-2"

# The same first step with the layers offloaded and a 1 GiB budget (parallel.gpu_memory_budget: after
# the first step the layers that fit stay on the card): its loss parts as the resident CUDA run's, and
# the budget applied. Needs distill-cuda's folder.
step distill-cuda-offload bash -c "set -o pipefail; d='$OUT/distill'; b='$OGD_BIN';
  P=\"--set run.out_dir=\$d/runs --set data.reasoning=\$d/reasoning.jsonl --set distill.cache=\$d/cache\";
  \$b distill --config jobs/distill-tiny.toml \$P --set model.student=\$d/student --set run.name=offload --set run.device=cuda \
    --set schedule.max_steps=2 --set distill.generate_eval=0 --set parallel.zero_optimization.offload_param.device=cpu --set parallel.gpu_memory_budget=1 2>&1 | tee \$d/offload.log &&
  grep -q 'kept_layers=2' \$d/offload.log && python3 scripts/reference/compare_step.py \$d/runs/cuda \$d/runs/offload --rtol 1e-3"

# The optimizer offload on a GPU (master weights, moments and AdamW on the host behind the next forward;
# gradients landed and parameters sent back through pinned memory): three steps beside the same three
# with AdamW on the card, the third step's losses (after two updates) within 2e-3. Needs distill-cuda's folder.
step distill-cuda-host-adamw bash -c "d='$OUT/distill'; b='$OGD_BIN';
  P=\"--config jobs/distill-tiny.toml --set run.out_dir=\$d/runs --set data.reasoning=\$d/reasoning.jsonl --set distill.cache=\$d/cache --set model.student=\$d/student --set run.device=cuda --set schedule.max_steps=3 --set distill.generate_eval=0\";
  \$b -q distill \$P --set run.name=cuda3 && \$b -q distill \$P --set run.name=host-adamw --set parallel.zero_optimization.offload_optimizer.device=cpu &&
  python3 scripts/reference/compare_step.py \$d/runs/cuda3 \$d/runs/host-adamw --step 3 --rtol 2e-3"

# ogd serve on CUDA: the greedy answer over HTTP (plain and streamed) equals `ogd generate --device
# cuda` on the tiny student of distill-cuda (docs/serve.md). Needs distill-cuda's folder.
step serve-cuda bash -c "d='$OUT/distill'; b='$OGD_BIN'; q='Describe the road ahead.';
  \$b -q data inspect \"\$d/frames/val_*\" --images \$d/jpeg > /dev/null && img=\$(ls \$d/jpeg/*_FRONT.jpg | head -1) &&
  \$b -q generate --model \$d/student --device cuda --prompt \"\$q\" --image \$img --max-tokens 12 --json > \$d/generate.json || exit 1;
  \$b -q serve --model \$d/student --device cuda --port 0 > \$d/serve.out & pid=\$!;
  for i in \$(seq 150); do grep -q listening \$d/serve.out && break; sleep 0.2; done;
  python3 scripts/reference/serve_check_raw.py --base-url \$(awk '{print \$NF}' \$d/serve.out) --image \$img --prompt \"\$q\" --max-tokens 12 --want \$d/generate.json; rc=\$?;
  kill \$pid; exit \$rc"

# Kernel checks against the CPU reference, then timings beside the tch composite (docs/benchmarks.md).
step bench-loss "$OGD_BIN" bench loss ${OGD_BENCH_LOSS_ARGS:-}
# Launches of one forward + backward at batch 32, counted by Nsight Compute inside a profiler range.
for path in kernel; do
  step launches-b32-$path bash -c "ncu --profile-from-start off --csv --metrics gpu__time_duration.sum '$OGD_BIN' bench loss --profile-once 32 --profile-path $path > '$OUT/ncu-b32-$path.csv' 2>&1;
    python3 scripts/reference/count_launches.py '$OUT/ncu-b32-$path.csv'"
done
# OGD_GPU_NO_MODEL_BENCH=1 skips the 7B/8B benchmarks (when little device time is left).
if [ "${OGD_GPU_NO_MODEL_BENCH:-0}" != 1 ]; then
# --- parallel (issue 12): the one-GPU debug mode, both CPU offloads and its 24 GiB budget, of the
# 8B-shaped student: peak GPU memory (aim: under 24 GiB) and tokens/s beside the bound of the weight
# bytes streamed per step over the measured pinned host-to-device bandwidth (aim: at least 60% of it).
step bench-distill-debug "$OGD_BIN" bench distill --config jobs/distill-8b-debug.toml ${OGD_BENCH_DISTILL_ARGS:-} --json "$OUT/bench-distill-debug.json"
# The same with no budget: every layer streamed each pass, the step against the H2D bound alone.
step bench-distill-stream bash -c "grep -v '^gpu_memory_budget' jobs/distill-8b-debug.toml > '$OUT/debug-stream.toml' &&
  '$OGD_BIN' bench distill --config '$OUT/debug-stream.toml' ${OGD_BENCH_DISTILL_ARGS:-} --json '$OUT/bench-distill-stream.json'"
# --- distill (issue 6): the chunked loss against whole logits in bf16, then one distillation step of an
# InternVL3-8B-shaped student (5 tiles + 400 text tokens, teacher hidden 8192, LoRA r=16) beside
# transformers + peft doing the same step.
step bench-distill "$OGD_BIN" bench distill ${OGD_BENCH_DISTILL_ARGS:-} --phases 2 --json "$OUT/bench-distill-ogd.json"
step bench-distill-hf bash -c "cd scripts/reference && python3 bench_distill_hf.py ${OGD_BENCH_DISTILL_ARGS:-} --json '$OUT/bench-distill-hf.json'"
step bench-distill-table python3 scripts/reference/bench_table.py "$OUT/bench-distill-hf.json" "$OUT/bench-distill-ogd.json"
step bench-distill-norecompute "$OGD_BIN" bench distill ${OGD_BENCH_DISTILL_ARGS:-} --no-checkpointing --phases 2 --json "$OUT/bench-distill-ogd-norecompute.json"
# The student's vision tower under FlashAttention-2 (--vision-attention auto) beside the default all
# (cuDNN's first on Hopper; run.vision_attention): one a forward without recompute, as bench-distill-norecompute.
step bench-distill-vision-attention-auto "$OGD_BIN" bench distill ${OGD_BENCH_DISTILL_ARGS:-} --no-checkpointing --vision-attention auto --json "$OUT/bench-distill-ogd-norecompute-vision-attention-auto.json"
step bench-distill-table-all python3 scripts/reference/bench_table.py "$OUT/bench-distill-hf.json" "$OUT/bench-distill-ogd.json" "$OUT/bench-distill-ogd-norecompute.json"
# Selective recompute (distill.recompute_layers): only the first N of the 28 layers recomputed, between
# the two rows above in time and memory; OGD_RECOMPUTE_LAYERS="14 7" picks the counts.
step bench-distill-selective bash -c "for n in ${OGD_RECOMPUTE_LAYERS:-14 7}; do '$OGD_BIN' bench distill ${OGD_BENCH_DISTILL_ARGS:-} --recompute-layers \$n --json '$OUT/bench-distill-ogd-recompute-'\$n.json || exit 1; done"
# Packed micro-batches (parallel.train_micro_batch_size_per_gpu; `--micro-batch N`): N samples a
# forward as one [N, T] batch, checkpointed and not, beside transformers + PEFT doing the same
# (issue 36's MFU row "at the best batch that fits"). OGD_MICRO_BATCHES picks the sizes.
step bench-distill-micro bash -c "for n in ${OGD_MICRO_BATCHES:-2 4 8}; do '$OGD_BIN' bench distill ${OGD_BENCH_DISTILL_ARGS:-} --batch \$n --micro-batch \$n --json '$OUT/bench-distill-ogd-mb'\$n.json || exit 1; done"
step bench-distill-micro-norecompute bash -c "for n in ${OGD_MICRO_BATCHES_NORECOMPUTE:-2 4}; do '$OGD_BIN' bench distill ${OGD_BENCH_DISTILL_ARGS:-} --batch \$n --micro-batch \$n --no-checkpointing --json '$OUT/bench-distill-ogd-norecompute-mb'\$n.json || exit 1; done"
step bench-distill-micro-hf bash -c "cd scripts/reference && for n in ${OGD_MICRO_BATCHES_HF:-4}; do python3 bench_distill_hf.py ${OGD_BENCH_DISTILL_ARGS:-} --batch \$n --micro-batch \$n --json '$OUT/bench-distill-hf-mb'\$n.json || exit 1; done;
  for n in ${OGD_MICRO_BATCHES_HF_NORECOMPUTE:-2}; do python3 bench_distill_hf.py ${OGD_BENCH_DISTILL_ARGS:-} --batch \$n --micro-batch \$n --no-checkpointing --json '$OUT/bench-distill-hf-norecompute-mb'\$n.json || exit 1; done"
step bench-distill-micro-table bash -c "python3 scripts/reference/bench_table.py '$OUT/bench-distill-hf.json' '$OUT/bench-distill-ogd.json' \$(ls '$OUT'/bench-distill-hf-*mb*.json '$OUT'/bench-distill-ogd-*mb*.json 2>/dev/null)"
# Each adapted linear by autograd's composite (lora.fused_backward = false) beside the one-node
# default (csrc/autograd.cpp LoraLinear), at one and at four samples a forward: tokens/s beside
# bench-distill / bench-distill-micro*, and the first steps' losses held to each other (bf16: 1e-2).
step bench-distill-unfused-lora-backward bash -c "'$OGD_BIN' bench distill ${OGD_BENCH_DISTILL_ARGS:-} --unfused-lora-backward --json '$OUT/bench-distill-ogd-unfused-lora-backward.json' &&
  '$OGD_BIN' bench distill ${OGD_BENCH_DISTILL_ARGS:-} --batch 4 --micro-batch 4 --no-checkpointing --unfused-lora-backward --json '$OUT/bench-distill-ogd-norecompute-mb4-unfused-lora-backward.json' &&
  python3 scripts/reference/compare_losses.py '$OUT/bench-distill-ogd.json' '$OUT/bench-distill-ogd-unfused-lora-backward.json' --rtol 1e-2"
# SwiGLU by autograd's silu and mul (run.fused_swiglu = false) beside the default one kernel with its
# gradient (kernels/swiglu.cu, held to its composite by doctor-kernels' swiglu-kernel), at one and at four
# samples a forward, the losses held to the default's.
step bench-distill-unfused-swiglu bash -c "'$OGD_BIN' bench distill ${OGD_BENCH_DISTILL_ARGS:-} --unfused-swiglu --json '$OUT/bench-distill-ogd-unfused-swiglu.json' &&
  '$OGD_BIN' bench distill ${OGD_BENCH_DISTILL_ARGS:-} --batch 4 --micro-batch 4 --no-checkpointing --unfused-swiglu --json '$OUT/bench-distill-ogd-norecompute-mb4-unfused-swiglu.json' &&
  python3 scripts/reference/compare_losses.py '$OUT/bench-distill-ogd.json' '$OUT/bench-distill-ogd-unfused-swiglu.json' --rtol 1e-2"
# FP8 frozen weights (lora.fp8_base; `--fp8-base all`: the forward and input-gradient GEMMs FP8,
# `weights`: stored FP8, every GEMM bf16,
# `forward`: the forward's only) beside the bf16 default, at one sample a forward checkpointed and at
# OGD_FP8_MICRO (default 8) a forward without recompute; the first steps' losses held to bf16's (the
# gate FP8 must pass to be used: 1e-2), and doctor-kernels' fp8-linear holds the node to its operands.
step bench-distill-fp8 bash -c "for m in all forward weights; do '$OGD_BIN' bench distill ${OGD_BENCH_DISTILL_ARGS:-} --fp8-base \$m --phases 2 --json '$OUT/bench-distill-ogd-fp8-'\$m.json || exit 1; done;
  n=${OGD_FP8_MICRO:-8}; '$OGD_BIN' bench distill ${OGD_BENCH_DISTILL_ARGS:-} --batch \$n --micro-batch \$n --no-checkpointing --fp8-base all --json '$OUT/bench-distill-ogd-norecompute-mb'\$n'-fp8-all.json' || exit 1;
  '$OGD_BIN' bench distill ${OGD_BENCH_DISTILL_ARGS:-} --no-checkpointing --fp8-base all --json '$OUT/bench-distill-ogd-norecompute-fp8-all.json' || exit 1;
  rc=0; for m in all forward weights; do python3 scripts/reference/compare_losses.py '$OUT/bench-distill-ogd.json' '$OUT/bench-distill-ogd-fp8-'\$m.json --rtol 1e-2 || rc=1; done; exit \$rc"
# FP8-stored weights (`weights`: the one mode within the gate so far) at one a forward without recompute,
# held to bench-distill-norecompute's bf16 losses: the 2.5x row with transformers' memory or less.
step bench-distill-fp8-weights-norecompute bash -c "'$OGD_BIN' bench distill ${OGD_BENCH_DISTILL_ARGS:-} --no-checkpointing --fp8-base weights --json '$OUT/bench-distill-ogd-norecompute-fp8-weights.json' &&
  python3 scripts/reference/compare_losses.py '$OUT/bench-distill-ogd-norecompute.json' '$OUT/bench-distill-ogd-norecompute-fp8-weights.json' --rtol 1e-2"
# The same step in f32 (no TF32): how far bf16's own losses are from it, beside FP8's (printed, not
# gated: the yardstick for the 1e-2 gate above).
step bench-distill-f32 bash -c "'$OGD_BIN' bench distill ${OGD_BENCH_DISTILL_ARGS:-} --dtype f32 --json '$OUT/bench-distill-ogd-f32.json' || exit 1;
  for r in '$OUT/bench-distill-ogd.json' '$OUT'/bench-distill-ogd-fp8-*.json; do [ -f \"\$r\" ] && python3 scripts/reference/compare_losses.py '$OUT/bench-distill-ogd-f32.json' \"\$r\" --rtol 1; done; true"
# FP8 on some of the adapted layers only (lora.fp8_modules; the others bf16): `all` on each set of
# OGD_FP8_MODULE_SETS (space-separated; each a comma list) at one a forward checkpointed, its losses
# gated against bf16's as above (and, for each OGD_FP8_MODULES_MICRO size, at that many a forward without
# recompute, against bench-distill-micro-norecompute's bf16 run where it ran first), and NeMo's setup
# with the same sets (the 15,000 tokens/s row).
step bench-distill-fp8-modules bash -c "rc=0; for s in ${OGD_FP8_MODULE_SETS:-gate_proj,up_proj q_proj,k_proj,v_proj,o_proj,gate_proj,up_proj gate_proj,up_proj,down_proj}; do
  '$OGD_BIN' bench distill ${OGD_BENCH_DISTILL_ARGS:-} --fp8-base ${OGD_FP8_MODULES_MODE:-all} --fp8-modules \$s --json '$OUT/bench-distill-ogd-fp8-${OGD_FP8_MODULES_MODE:-all}-'\$s.json || exit 1;
  python3 scripts/reference/compare_losses.py '$OUT/bench-distill-ogd.json' '$OUT/bench-distill-ogd-fp8-${OGD_FP8_MODULES_MODE:-all}-'\$s.json --rtol 1e-2 || rc=1;
  for n in ${OGD_FP8_MODULES_MICRO:-}; do '$OGD_BIN' bench distill ${OGD_BENCH_DISTILL_ARGS:-} --batch \$n --micro-batch \$n --no-checkpointing --fp8-base ${OGD_FP8_MODULES_MODE:-all} --fp8-modules \$s --json '$OUT/bench-distill-ogd-norecompute-mb'\$n'-fp8-${OGD_FP8_MODULES_MODE:-all}-'\$s.json || exit 1;
    [ -f '$OUT/bench-distill-ogd-norecompute-mb'\$n.json ] && { python3 scripts/reference/compare_losses.py '$OUT/bench-distill-ogd-norecompute-mb'\$n.json '$OUT/bench-distill-ogd-norecompute-mb'\$n'-fp8-${OGD_FP8_MODULES_MODE:-all}-'\$s.json --rtol 1e-2 || rc=1; }; done; done; exit \$rc"
step bench-model-nemo-fp8-modules bash -c "for s in ${OGD_FP8_MODULE_SETS:-gate_proj,up_proj q_proj,k_proj,v_proj,o_proj,gate_proj,up_proj gate_proj,up_proj,down_proj}; do '$OGD_BIN' bench model --seq 4096 --batch 2 --no-checkpointing --chunk 1024 --fp8-base ${OGD_FP8_MODULES_MODE:-all} --fp8-modules \$s --json '$OUT/bench-model-nemo-ogd-fp8-${OGD_FP8_MODULES_MODE:-all}-'\$s.json || exit 1; done"
step bench-model-nemo-fp8 bash -c "for m in all forward; do '$OGD_BIN' bench model --seq 4096 --batch 2 --no-checkpointing --chunk 1024 --fp8-base \$m --json '$OUT/bench-model-nemo-ogd-fp8-'\$m.json || exit 1; done"
# Each of ogd's GPU kernels against its composite or libtorch's op (doctor's checks by name).
step doctor-kernels bash -c "'$OGD_BIN' doctor --gpu --json > '$OUT/doctor.json'; python3 scripts/reference/doctor_checks.py '$OUT/doctor.json' nvrtc-kernel dropout-kernel worst-axis-kernel swiglu-kernel rms-norm-kernel attach-grad-scale rope-kv-kernel rope-seq-kernel decode-attention-kernel decode-gemv-kernel fp8-linear batcher-graph packed-attention shared-prefix decode-softmax-kernel rope-grad-kernel"
# RoPE by rotate_half (the old kernels; the same bits) beside bench-distill's roll, one switch apart.
step bench-distill-rope-rotate-half bash -c "'$OGD_BIN' bench distill ${OGD_BENCH_DISTILL_ARGS:-} --rope-rotate-half --json '$OUT/bench-distill-ogd-rope-rotate-half.json' &&
  '$OGD_BIN' bench distill ${OGD_BENCH_DISTILL_ARGS:-} --batch 4 --micro-batch 4 --no-checkpointing --rope-rotate-half --json '$OUT/bench-distill-ogd-norecompute-mb4-rope-rotate-half.json'"
# One distill step's kernels, by Nsight Compute inside the profiler range (no phase edges): where its
# GPU time goes kernel by kernel and by family (scripts/reference/kernel_table.py).
step profile-distill bash -c "ncu --profile-from-start off --csv --metrics gpu__time_duration.sum '$OGD_BIN' bench distill ${OGD_BENCH_DISTILL_ARGS:-} --iters 1 --profile-step > '$OUT/ncu-distill.csv' 2> '$OUT/ncu-distill.err';
  python3 scripts/reference/kernel_table.py '$OUT/ncu-distill.csv' --json '$OUT/kernels-distill.json'"
# Every RMSNorm op by op (run.fused_norm = false), beside bench-distill's fused norms (CUDA's default).
step bench-distill-unfused-norm "$OGD_BIN" bench distill ${OGD_BENCH_DISTILL_ARGS:-} --unfused-norm --json "$OUT/bench-distill-ogd-unfused-norm.json"
# LoRA's delta as the separate scale-and-add passes (lora.fused_add = false), beside bench-distill's fused add.
step bench-distill-unfused-lora "$OGD_BIN" bench distill ${OGD_BENCH_DISTILL_ARGS:-} --unfused-lora --json "$OUT/bench-distill-ogd-unfused-lora.json"
# transformers + PEFT with Liger Kernel patched in (the liger-kernel wheel under .whl, gpu-env.sh installs
# it): the reference a performance-minded user runs (issue 36).
step bench-distill-hf-liger bash -c "cd scripts/reference && python3 bench_distill_hf.py ${OGD_BENCH_DISTILL_ARGS:-} --liger --json '$OUT/bench-distill-hf-liger.json'"
step bench-distill-table-liger python3 scripts/reference/bench_table.py "$OUT/bench-distill-hf.json" "$OUT/bench-distill-hf-liger.json" "$OUT/bench-distill-ogd.json" "$OUT/bench-distill-ogd-norecompute.json"

# --- decoder: the RealNum decoder at InternVL3-1B's shape: latency at batch 1 and the train-decoder
# step, beside the same in transformers.
step bench-decoder "$OGD_BIN" bench decoder ${OGD_BENCH_DECODER_ARGS:-} --phases 2 --json "$OUT/bench-decoder-ogd.json"
# The decoder's training step kernel by kernel (as profile-distill).
step profile-decoder bash -c "ncu --profile-from-start off --csv --metrics gpu__time_duration.sum '$OGD_BIN' bench decoder ${OGD_BENCH_DECODER_ARGS:-} --iters 1 --profile-step > '$OUT/ncu-decoder.csv' 2> '$OUT/ncu-decoder.err';
  python3 scripts/reference/kernel_table.py '$OUT/ncu-decoder.csv' --json '$OUT/kernels-decoder.json'"
# The decoder step with its 32 frames packed N a forward (parallel.train_micro_batch_size_per_gpu,
# `--micro-batch N`), beside the one-a-forward bench-decoder row (issue 36's decoder 2x row).
step bench-decoder-micro bash -c "for n in ${OGD_DECODER_MICRO_BATCHES:-4 8}; do '$OGD_BIN' bench decoder ${OGD_BENCH_DECODER_ARGS:-} --batch 32 --micro-batch \$n --iters 3 --json '$OUT/bench-decoder-ogd-mb'\$n.json || exit 1; done"
# The same with the training steps' RoPE by autograd's composite (--rope-grad-ops) beside the default
# one node of our kernel each way (held to it bit for bit by doctor-kernels' rope-grad-kernel); and the
# distill step both ways (one a forward without recompute).
step bench-decoder-micro-rope-grad-ops bash -c "for n in ${OGD_DECODER_MICRO_BATCHES:-4 8}; do '$OGD_BIN' bench decoder ${OGD_BENCH_DECODER_ARGS:-} --batch 32 --micro-batch \$n --iters 3 --rope-grad-ops --json '$OUT/bench-decoder-ogd-mb'\$n-rope-grad-ops.json || exit 1; done"
# The same step without recompute (--no-checkpointing: every layer's activations kept), and with the frozen
# tower's linears as FP8 GEMMs (--fp8-vision, held to the bf16 prediction in the report).
step bench-decoder-micro-norecompute bash -c "for n in ${OGD_DECODER_MICRO_BATCHES:-4 8}; do '$OGD_BIN' bench decoder ${OGD_BENCH_DECODER_ARGS:-} --batch 32 --micro-batch \$n --iters 3 --no-checkpointing --json '$OUT/bench-decoder-ogd-mb'\$n-norecompute.json || exit 1; done"
step bench-decoder-micro-fp8-vision bash -c "for n in ${OGD_DECODER_MICRO_BATCHES:-4 8}; do '$OGD_BIN' bench decoder ${OGD_BENCH_DECODER_ARGS:-} --batch 32 --micro-batch \$n --iters 3 --fp8-vision --json '$OUT/bench-decoder-ogd-mb'\$n-fp8-vision.json || exit 1; done"
step bench-distill-rope-grad-ops bash -c "'$OGD_BIN' bench distill ${OGD_BENCH_DISTILL_ARGS:-} --no-checkpointing --json '$OUT/bench-distill-ogd-norecompute-rope-kernel.json' &&
  '$OGD_BIN' bench distill ${OGD_BENCH_DISTILL_ARGS:-} --no-checkpointing --rope-grad-ops --json '$OUT/bench-distill-ogd-norecompute-rope-grad-ops.json'"
step bench-decoder-micro-hf bash -c "cd scripts/reference && for n in ${OGD_DECODER_MICRO_BATCHES_HF:-8}; do python3 bench_decoder_hf.py ${OGD_BENCH_DECODER_ARGS:-} --batch 32 --micro-batch \$n --iters 3 --json '$OUT/bench-decoder-hf-mb'\$n.json || exit 1; done"
step bench-decoder-micro-table bash -c "python3 scripts/reference/bench_table.py '$OUT/bench-decoder-hf.json' '$OUT/bench-decoder-ogd.json' \$(ls '$OUT'/bench-decoder-hf-mb*.json '$OUT'/bench-decoder-ogd-mb*.json 2>/dev/null)"
# The batch-1 prediction replayed from a CUDA graph beside the eager one (issue 38's decoder latency).
step bench-decoder-graph "$OGD_BIN" bench decoder ${OGD_BENCH_DECODER_ARGS:-} --graph --iters 20 --json "$OUT/bench-decoder-ogd-graph.json"
# The same with the prediction's pixels copied into a host tensor of their own first (`--copy-pixels`,
# the way before session 33) instead of read in place.
step bench-decoder-graph-copy-pixels "$OGD_BIN" bench decoder ${OGD_BENCH_DECODER_ARGS:-} --graph --copy-pixels --iters 20 --json "$OUT/bench-decoder-ogd-graph-copy-pixels.json"
# The vision tower's linears as FP8 GEMMs (--fp8-vision, decoder.fp8_vision), the bench holding the image
# tokens and waypoints to the bf16 prediction first: the graphed latency (with --phases 2), then the
# packed step at OGD_DECODER_MICRO_BATCHES a forward, its losses held to bench-decoder-micro's (bf16).
step bench-decoder-fp8-vision bash -c "rc=0; '$OGD_BIN' bench decoder ${OGD_BENCH_DECODER_ARGS:-} --graph --fp8-vision --phases 2 --iters 20 --json '$OUT/bench-decoder-ogd-graph-fp8-vision.json' || exit 1;
  for n in ${OGD_DECODER_MICRO_BATCHES:-8}; do '$OGD_BIN' bench decoder ${OGD_BENCH_DECODER_ARGS:-} --batch 32 --micro-batch \$n --iters 3 --fp8-vision --json '$OUT/bench-decoder-ogd-mb'\$n'-fp8-vision.json' || exit 1;
    [ -f '$OUT/bench-decoder-ogd-mb'\$n.json ] && { python3 scripts/reference/compare_losses.py '$OUT/bench-decoder-ogd-mb'\$n.json '$OUT/bench-decoder-ogd-mb'\$n'-fp8-vision.json' --rtol 1e-2 || rc=1; }; done; exit \$rc"
# InternViT's layer-scaled residuals as a multiply and an add (--unfused-layer-scale) beside the default addcmul.
step bench-decoder-graph-unfused-layer-scale "$OGD_BIN" bench decoder ${OGD_BENCH_DECODER_ARGS:-} --graph --unfused-layer-scale --iters 20 --json "$OUT/bench-decoder-ogd-graph-unfused-layer-scale.json"
# Sequence RoPE by the composite's four ops (--rope-seq-ops) beside the default one kernel (held to them
# bit for bit by doctor-kernels' rope-seq-kernel).
step bench-decoder-graph-rope-seq-ops "$OGD_BIN" bench decoder ${OGD_BENCH_DECODER_ARGS:-} --graph --rope-seq-ops --iters 20 --json "$OUT/bench-decoder-ogd-graph-rope-seq-ops.json"
# The graphed prediction captured under ogd's run-wide attention choice (--graph-attention auto: all
# but cuDNN) beside the default decoder.graph_attention = "all" (libtorch's order, cuDNN's first on Hopper).
step bench-decoder-graph-attention-auto "$OGD_BIN" bench decoder ${OGD_BENCH_DECODER_ARGS:-} --graph --graph-attention auto --iters 20 --json "$OUT/bench-decoder-ogd-graph-attention-auto.json"
# The vision tower's attention under ogd's run-wide choice (--vision-attention auto: FlashAttention-2)
# beside the default all (cuDNN's first): the graphed prediction (captured under auto too) and the
# packed step at OGD_DECODER_MICRO_BATCHES a forward.
step bench-decoder-vision-attention-auto bash -c "'$OGD_BIN' bench decoder ${OGD_BENCH_DECODER_ARGS:-} --graph --vision-attention auto --graph-attention auto --iters 20 --json '$OUT/bench-decoder-ogd-graph-vision-attention-auto.json' &&
  for n in ${OGD_DECODER_MICRO_BATCHES:-8}; do '$OGD_BIN' bench decoder ${OGD_BENCH_DECODER_ARGS:-} --batch 32 --micro-batch \$n --iters 3 --vision-attention auto --json '$OUT/bench-decoder-ogd-mb'\$n'-vision-attention-auto.json' || exit 1; done"
# The graphed batch-1 prediction kernel by kernel (each graph node apart), bf16 and with FP8 vision:
# where its time goes without phase edges (issue 38's decoder latency row).
step profile-decoder-predict bash -c "for v in '' --fp8-vision; do ncu --profile-from-start off --graph-profiling node --csv --metrics gpu__time_duration.sum '$OGD_BIN' bench decoder ${OGD_BENCH_DECODER_ARGS:-} --graph --iters 2 \$v --profile-prediction > '$OUT/ncu-decoder-predict'\$v.csv 2> '$OUT/ncu-decoder-predict'\$v.err;
  python3 scripts/reference/kernel_table.py '$OUT/ncu-decoder-predict'\$v.csv --json '$OUT/kernels-decoder-predict'\$v.json || exit 1; done"
step bench-decoder-hf bash -c "cd scripts/reference && python3 bench_decoder_hf.py ${OGD_BENCH_DECODER_ARGS:-} --json '$OUT/bench-decoder-hf.json'"
step bench-decoder-table python3 scripts/reference/bench_table.py "$OUT/bench-decoder-hf.json" "$OUT/bench-decoder-ogd.json"
# The same step with AdamW's f32 state in host memory (jobs/decoder-1b-offload.toml), 32 frames a step as
# the paper's batch: issue 36's decoder memory row, beside the reference at the same batch.
step bench-decoder-offload "$OGD_BIN" bench decoder --job jobs/decoder-1b-offload.toml --batch 32 --iters 3 --json "$OUT/bench-decoder-ogd-offload.json"
# Its comparison: the host AdamW after the backward (the losses within the bf16 backward's run-to-run
# spread of the default's).
step bench-decoder-offload-sync "$OGD_BIN" bench decoder --job jobs/decoder-1b-offload.toml --batch 32 --iters 3 --sync-adamw --json "$OUT/bench-decoder-ogd-offload-sync.json"

# --- models (issue 5): Qwen2.5-7B-shaped decoder, LoRA r=16 on all linears, bf16, seq 2048, checkpointed:
# ogd's layer loop, then transformers + peft, one after the other on the same card (docs/benchmarks.md).
step bench-model "$OGD_BIN" bench model ${OGD_BENCH_MODEL_ARGS:-} --json "$OUT/bench-model-ogd.json"
step bench-model-hf python3 scripts/reference/bench_model_hf.py ${OGD_BENCH_MODEL_ARGS:-} --json "$OUT/bench-model-hf.json"
step bench-model-table python3 scripts/reference/bench_table.py "$OUT/bench-model-hf.json" "$OUT/bench-model-ogd.json"

# CPU offload of the layer weights (the layer store), then the model table.
step bench-model-offload "$OGD_BIN" bench model ${OGD_BENCH_MODEL_ARGS:-} --offload --json "$OUT/bench-model-offload.json"
step bench-model-table-offload python3 scripts/reference/bench_table.py "$OUT/bench-model-hf.json" "$OUT/bench-model-ogd.json" "$OUT/bench-model-offload.json"

# NeMo AutoModel's published single-H100 LoRA setup (Qwen2.5-7B, r=16 on every linear, sequence 4096,
# micro-batch 2, no activation checkpointing, bf16: 14,110 tokens/s): ogd without recompute and with its
# chunked loss, the same with recompute, and transformers + PEFT (+ Liger) without recompute.
nemo="--seq 4096 --batch 2"
step bench-model-nemo "$OGD_BIN" bench model $nemo --no-checkpointing --chunk 1024 --phases 2 --json "$OUT/bench-model-nemo-ogd.json"
step bench-model-nemo-recompute "$OGD_BIN" bench model $nemo --chunk 1024 --json "$OUT/bench-model-nemo-ogd-recompute.json"
# The same with each adapted linear by autograd's composite (lora.fused_backward = false).
step bench-model-nemo-unfused-lora-backward "$OGD_BIN" bench model $nemo --no-checkpointing --chunk 1024 --unfused-lora-backward --json "$OUT/bench-model-nemo-ogd-unfused-lora-backward.json"
step bench-model-nemo-unfused-swiglu "$OGD_BIN" bench model $nemo --no-checkpointing --chunk 1024 --unfused-swiglu --json "$OUT/bench-model-nemo-ogd-unfused-swiglu.json"
step bench-model-nemo-hf-liger bash -c "cd scripts/reference && python3 bench_model_hf.py $nemo --no-checkpointing --liger --json '$OUT/bench-model-nemo-hf-liger.json'"
step bench-model-nemo-hf bash -c "cd scripts/reference && python3 bench_model_hf.py $nemo --no-checkpointing --json '$OUT/bench-model-nemo-hf.json'"
step bench-model-nemo-table python3 scripts/reference/bench_table.py "$OUT/bench-model-nemo-hf.json" "$OUT/bench-model-nemo-hf-liger.json" "$OUT/bench-model-nemo-ogd.json" "$OUT/bench-model-nemo-ogd-recompute.json"
fi

# --- generation (issue 38): greedy decoding of the InternVL3-8B-shaped student (LoRA r=16 merged),
# 5 tiles + 100 text tokens, 300 new tokens, batch 1/8/32/64, by the plain loop, the static cache and
# the CUDA graph of the decode step; the bench fails when a fast path's first 64 tokens differ from the
# plain loop's. Then transformers' generate on the same shapes (dynamic and static cache).
step bench-generate "$OGD_BIN" bench generate ${OGD_BENCH_GENERATE_ARGS:-} --json "$OUT/bench-generate-ogd.json"
# One decode step (batch 1, the fused path's CUDA graph) kernel by kernel, each graph node apart
# (issue 38's batch-1 row: where its 7.3 ms against a 3.4 ms bound go).
step profile-generate bash -c "ncu --profile-from-start off --graph-profiling node --csv --metrics gpu__time_duration.sum,dram__bytes.sum '$OGD_BIN' bench generate --batches 1 --paths fused --new 8 --check 0 --profile-step > '$OUT/ncu-generate.csv' 2> '$OUT/ncu-generate.err';
  python3 scripts/reference/kernel_table.py '$OUT/ncu-generate.csv' --json '$OUT/kernels-generate.json'"
# The fused step attending by libtorch's kernel (--decode-attention sdpa) beside the default two
# batched GEMMs (bench-generate); then the fused path's first 64 tokens held to the plain loop's at the
# 8B shape (bf16: greedy near-ties of a random model may part them; the f32 CPU tests hold them exactly).
step bench-generate-sdpa-attention "$OGD_BIN" bench generate ${OGD_BENCH_GENERATE_ARGS:-} --decode-attention sdpa --json "$OUT/bench-generate-ogd-attention-sdpa.json"
# The fused step's norms by libtorch's rms_norm (--libtorch-decode-norm) beside ogd's default kernel
# (held to it by doctor-kernels' rms-norm-kernel).
step bench-generate-libtorch-norm "$OGD_BIN" bench generate ${OGD_BENCH_GENERATE_ARGS:-} --libtorch-decode-norm --json "$OUT/bench-generate-ogd-libtorch-norm.json"
# The fused step attending by ogd's split-over-slots kernel at every batch (--decode-attention split;
# held to the f32 attention by doctor-kernels' decode-attention-kernel) beside the default auto.
step bench-generate-split-attention "$OGD_BIN" bench generate ${OGD_BENCH_GENERATE_ARGS:-} --decode-attention split --json "$OUT/bench-generate-ogd-attention-split.json"
# The fused step's linears at batch 1 by cuBLAS (--decode-cublas) beside the default matrix-vector
# kernel (held to the f32 product by doctor-kernels' decode-gemv-kernel), and the attention by the GEMMs
# at every batch (--decode-attention gemm) beside the default auto (the split kernel up to 8 samples).
step bench-generate-cublas "$OGD_BIN" bench generate ${OGD_BENCH_GENERATE_ARGS:-} --decode-cublas --json "$OUT/bench-generate-ogd-cublas.json"
step bench-generate-gemm-attention "$OGD_BIN" bench generate ${OGD_BENCH_GENERATE_ARGS:-} --decode-attention gemm --json "$OUT/bench-generate-ogd-attention-gemm.json"
# RoPE and the cache writes by libtorch's ops (--decode-rope-ops) beside the default one kernel (held
# to them bit for bit by doctor-kernels' rope-kv-kernel).
step bench-generate-softmax-ops "$OGD_BIN" bench generate ${OGD_BENCH_GENERATE_ARGS:-} --decode-softmax-ops --json "$OUT/bench-generate-ogd-softmax-ops.json"
step bench-generate-rope-ops "$OGD_BIN" bench generate ${OGD_BENCH_GENERATE_ARGS:-} --decode-rope-ops --json "$OUT/bench-generate-ogd-rope-ops.json"
step bench-generate-check "$OGD_BIN" bench generate --batches 1,32 --paths plain,fused --new 72 --check 64 --json "$OUT/bench-generate-ogd-check.json"
# The same in f32 (rounding no longer decides a random model's near-ties: a wrong result, not a tie,
# would part them), and in bf16 with libtorch's attention (which part of the fast path a bf16 tie follows).
step bench-generate-check-f32 "$OGD_BIN" bench generate --dtype f32 --batches 1,8 --paths plain,fused --new 72 --check 64 --json "$OUT/bench-generate-ogd-check-f32.json"
step bench-generate-check-sdpa "$OGD_BIN" bench generate --batches 1,32 --paths plain,fused --new 72 --check 64 --decode-attention sdpa --json "$OUT/bench-generate-ogd-check-sdpa.json"
# The same with every RMSNorm op by op (run.fused_norm = false), beside CUDA's default fused norms.
step bench-generate-unfused-norm "$OGD_BIN" bench generate ${OGD_BENCH_GENERATE_ARGS:-} --unfused-norm --json "$OUT/bench-generate-ogd-unfused-norm.json"
step bench-generate-hf bash -c "cd scripts/reference && python3 bench_generate_hf.py ${OGD_BENCH_GENERATE_HF_ARGS:---caches dynamic} --json '$OUT/bench-generate-hf.json'"
step bench-generate-table python3 scripts/reference/generate_table.py "$OUT/bench-generate-hf.json" "$OUT/bench-generate-ogd.json"
# transformers' static cache (torch.compile'd decode) apart: on an H100 it took 152 ms/token at batch 1
# with its compile and did not finish batch 8 within 280 s (2026-12-21), so it no longer holds up the table.
step bench-generate-hf-static bash -c "cd scripts/reference && python3 bench_generate_hf.py --caches static --batches 1 --json '$OUT/bench-generate-hf-static.json'"
# `ogd serve` under 32 streaming clients of mixed prompt lengths (issue 38): continuous and static
# batching, each beside an idle server's first-token latency; the throughput is held to
# bench-generate's batch-32 tokens/s above.
step bench-serve-continuous "$OGD_BIN" bench serve --batching continuous --decode plain --clients 32 --requests 2 ${OGD_BENCH_SERVE_ARGS:-} --json "$OUT/bench-serve-continuous.json"
step bench-serve-static "$OGD_BIN" bench serve --batching static --decode plain --clients 32 --requests 2 ${OGD_BENCH_SERVE_ARGS:-} --json "$OUT/bench-serve-static.json"
# The running batch's step as a CUDA graph (models/src/batcher.rs), and static batches of the graph path.
step bench-serve-continuous-graph "$OGD_BIN" bench serve --batching continuous --decode graph --clients 32 --requests 2 ${OGD_BENCH_SERVE_ARGS:-} --json "$OUT/bench-serve-continuous-graph.json"
step bench-serve-continuous-chunked "$OGD_BIN" bench serve --batching continuous --decode fused --prefill-chunk 256 --clients 32 --requests 2 ${OGD_BENCH_SERVE_ARGS:-} --json "$OUT/bench-serve-continuous-chunked.json"
# The same with the fused step (q, k, v by one GEMM; docs/models.md "Decode paths").
step bench-serve-continuous-fused "$OGD_BIN" bench serve --batching continuous --decode fused --clients 32 --requests 2 ${OGD_BENCH_SERVE_ARGS:-} --json "$OUT/bench-serve-continuous-fused.json"
# The same with each group's prompts prefilled whole (`--no-shared-prefix`), not their common prefix
# (the system message) once: what the sharing saves; gathered into one group with each, and with
# `--no-reclaim` (the second wave starting where the first ended).
step bench-serve-continuous-fused-no-shared-prefix "$OGD_BIN" bench serve --batching continuous --decode fused --no-shared-prefix --clients 32 --requests 2 ${OGD_BENCH_SERVE_ARGS:-} --json "$OUT/bench-serve-continuous-fused-no-shared-prefix.json"
step bench-serve-gathered bash -c "for s in '' --no-shared-prefix --no-reclaim; do '$OGD_BIN' bench serve --batching continuous --decode fused --gather-ms 50 --gather-quiet-ms 20 \$s --clients 32 --requests 2 ${OGD_BENCH_SERVE_ARGS:-} --json '$OUT/bench-serve-gathered'\$s.json || exit 1; done"
# The same with each group of newcomers prefilled left-padded under a mask (`--padded-prefill`) instead
# of packed into one row (the default since session 33): what the packing saves at mixed prompt lengths.
# Chunked prefill with each chunk in the running rows' step (`--mixed-prefill`: the weights read once for
# both), at each chunk size of OGD_SERVE_CHUNKS, and the same chunks in forwards of their own.
step bench-serve-continuous-mixed bash -c "for c in ${OGD_SERVE_CHUNKS:-256 512}; do '$OGD_BIN' bench serve --batching continuous --decode fused --prefill-chunk \$c --mixed-prefill --clients 32 --requests 2 ${OGD_BENCH_SERVE_ARGS:-} --json '$OUT/bench-serve-continuous-mixed-'\$c.json || exit 1;
  '$OGD_BIN' bench serve --batching continuous --decode fused --prefill-chunk \$c --clients 32 --requests 2 ${OGD_BENCH_SERVE_ARGS:-} --json '$OUT/bench-serve-continuous-chunked-'\$c.json || exit 1; done"
# The running step attending every column of the cache (--full-span) beside the default live prefix
# (rounded to 256 columns, a CUDA graph per span).
step bench-serve-continuous-fused-full-span "$OGD_BIN" bench serve --batching continuous --decode fused --full-span --clients 32 --requests 2 ${OGD_BENCH_SERVE_ARGS:-} --json "$OUT/bench-serve-continuous-fused-full-span.json"
# Each step's text streamed before the next step is launched (--serial-steps) beside the default, where
# the card runs the next step while the host streams the last one's.
step bench-serve-continuous-fused-serial-steps "$OGD_BIN" bench serve --batching continuous --decode fused --serial-steps --clients 32 --requests 2 ${OGD_BENCH_SERVE_ARGS:-} --json "$OUT/bench-serve-continuous-fused-serial-steps.json"
# Each span's step graph captured at its first step (--lazy-graphs: requests wait on the captures)
# beside the default, every span captured when the server starts.
step bench-serve-continuous-fused-lazy-graphs "$OGD_BIN" bench serve --batching continuous --decode fused --lazy-graphs --clients 32 --requests 2 ${OGD_BENCH_SERVE_ARGS:-} --json "$OUT/bench-serve-continuous-fused-lazy-graphs.json"
# Each step launched only once the last one's tokens are read (--unchained-steps) beside the default,
# where the next step goes in behind the one in flight from the inputs it leaves on the device.
step bench-serve-continuous-fused-unchained "$OGD_BIN" bench serve --batching continuous --decode fused --unchained-steps --clients 32 --requests 2 ${OGD_BENCH_SERVE_ARGS:-} --json "$OUT/bench-serve-continuous-fused-unchained.json"
# A group's prefilled keys and values copied in request by request and layer (--install-each) beside
# the default, one gather and scatter a layer.
step bench-serve-continuous-fused-install-each "$OGD_BIN" bench serve --batching continuous --decode fused --install-each --clients 32 --requests 2 ${OGD_BENCH_SERVE_ARGS:-} --json "$OUT/bench-serve-continuous-fused-install-each.json"
# One running step of 32 rows (the 100th of the loaded run) and the prefill of the first wave's big
# join group, each kernel by kernel (graph nodes apart), beside bench generate's step at batch 32:
# where serving's step and prefill go against generate's.
step profile-serve bash -c "for w in 'step 100' 'join 1'; do set -- \$w; ncu --profile-from-start off --graph-profiling node --csv --metrics gpu__time_duration.sum,dram__bytes.sum '$OGD_BIN' bench serve --batching continuous --decode fused --clients 32 --requests 1 --profile-\$1 \$2 > '$OUT/ncu-serve-'\$1.csv 2> '$OUT/ncu-serve-'\$1.err;
  python3 scripts/reference/kernel_table.py '$OUT/ncu-serve-'\$1.csv --json '$OUT/kernels-serve-'\$1.json || exit 1; done"
step profile-generate-b32 bash -c "ncu --profile-from-start off --graph-profiling node --csv --metrics gpu__time_duration.sum,dram__bytes.sum '$OGD_BIN' bench generate --batches 32 --paths fused --new 8 --check 0 --profile-step > '$OUT/ncu-generate-b32.csv' 2> '$OUT/ncu-generate-b32.err';
  python3 scripts/reference/kernel_table.py '$OUT/ncu-generate-b32.csv' --json '$OUT/kernels-generate-b32.json'"
# A packed group's prompts attending one call each (--packed-attention-each) beside the default, one
# variable-length FlashAttention launch a layer.
step bench-serve-continuous-fused-packed-attention-each "$OGD_BIN" bench serve --batching continuous --decode fused --packed-attention-each --clients 32 --requests 2 ${OGD_BENCH_SERVE_ARGS:-} --json "$OUT/bench-serve-continuous-fused-packed-attention-each.json"
# The running step attending by the split kernel (which skips the chunks before each row's first key
# and past the write column) beside the default (two GEMMs at 32 rows, over the live span).
step bench-serve-continuous-fused-split-attention "$OGD_BIN" bench serve --batching continuous --decode fused --decode-attention split --clients 32 --requests 2 ${OGD_BENCH_SERVE_ARGS:-} --json "$OUT/bench-serve-continuous-fused-split-attention.json"
# The attention softmax by libtorch's softmax and a copy (--decode-softmax-ops) beside ogd's one kernel.
step bench-serve-continuous-fused-softmax-ops "$OGD_BIN" bench serve --batching continuous --decode fused --decode-softmax-ops --clients 32 --requests 2 ${OGD_BENCH_SERVE_ARGS:-} --json "$OUT/bench-serve-continuous-fused-softmax-ops.json"
# No gathering of a burst at an idle batch (--gather-ms 0: its first request prefilled alone, the rest
# after a step) beside the default (arrivals within 2 ms of each other, up to 10 ms, as one group).
step bench-serve-continuous-fused-gather-0 "$OGD_BIN" bench serve --batching continuous --decode fused --gather-ms 0 --clients 32 --requests 2 ${OGD_BENCH_SERVE_ARGS:-} --json "$OUT/bench-serve-continuous-fused-gather-0.json"
step bench-serve-continuous-fused-again "$OGD_BIN" bench serve --batching continuous --decode fused --clients 32 --requests 2 ${OGD_BENCH_SERVE_ARGS:-} --json "$OUT/bench-serve-continuous-fused-again.json"
# Where the newcomers' prefill goes (attention, MLP, norms; each edge synchronised, so slower).
step bench-serve-continuous-fused-phases "$OGD_BIN" bench serve --batching continuous --decode fused --phases --clients 32 --requests 2 ${OGD_BENCH_SERVE_ARGS:-} --json "$OUT/bench-serve-continuous-fused-phases.json"
step bench-serve-continuous-fused-padded "$OGD_BIN" bench serve --batching continuous --decode fused --padded-prefill --clients 32 --requests 2 ${OGD_BENCH_SERVE_ARGS:-} --json "$OUT/bench-serve-continuous-fused-padded.json"
step bench-serve-continuous-fused-sdpa-attention "$OGD_BIN" bench serve --batching continuous --decode fused --decode-attention sdpa --clients 32 --requests 2 ${OGD_BENCH_SERVE_ARGS:-} --json "$OUT/bench-serve-continuous-fused-sdpa-attention.json"
step bench-serve-static-graph "$OGD_BIN" bench serve --batching static --decode graph --clients 32 --requests 2 ${OGD_BENCH_SERVE_ARGS:-} --json "$OUT/bench-serve-static-graph.json"
step bench-serve-table bash -c "python3 scripts/reference/serve_table.py '$OUT/bench-generate-ogd.json' \$(ls '$OUT'/bench-serve-*.json)"

# Context, after the acceptance checks: ego axes at 1 M frames, and the composite's launch count.
# OGD_GPU_QUICK=1 stops here (when the session's device time is short).
if [ "${OGD_GPU_QUICK:-0}" != 1 ]; then
step bench-loss-ego "$OGD_BIN" bench loss --axes ego --sizes 1048576 --iters 10
step launches-b32-tch bash -c "ncu --profile-from-start off --csv --metrics gpu__time_duration.sum '$OGD_BIN' bench loss --profile-once 32 --profile-path tch > '$OUT/ncu-b32-tch.csv' 2>&1;
  python3 scripts/reference/count_launches.py '$OUT/ncu-b32-tch.csv'"
fi

summary "$(nvidia-smi --query-gpu=name --format=csv,noheader | head -1)"
