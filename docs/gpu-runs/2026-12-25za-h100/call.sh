#!/usr/bin/env bash
# Session 38 call 1, most wanted first: the decoder offload on an H100 beside transformers (and the
# resident step); the student's offload debug checks with the card norm / folded clip; then serving's
# burst (quiet 20 ms) and steady state beside bench generate b32. Logs tarred into $OUT/h.tgz per group.
OUTDIR=$OUT; mkdir -p /tmp/h
export OUT=/tmp/h; export OGD_STEP_TIMEOUT=200 OGD_BIN=.carry/ogd
save() { tar czf $OUTDIR/h.tgz -C /tmp h; }
OGD_GPU_STEPS="machine bench-decoder-offload bench-decoder-micro-hf" OGD_DECODER_MICRO_BATCHES_HF=8 \
  bash scripts/gpu-check.sh > /tmp/h/console.log 2>&1
save
source scripts/gpu-env.sh
b=.carry/ogd
timeout 100 $b bench decoder --batch 32 --micro-batch 8 --iters 3 --json /tmp/h/bench-decoder-resident.json > /tmp/h/bench-decoder-resident.log 2>&1
save
OGD_GPU_STEPS="distill-cuda distill-cuda-offload distill-cuda-host-adamw bench-distill-debug" \
  bash scripts/gpu-check.sh > /tmp/h/console-distill.log 2>&1
save
timeout 100 $b bench generate --batches 32 --paths fused --check 0 --json /tmp/h/bench-generate-ogd.json > /tmp/h/bench-generate.log 2>&1
timeout 100 $b bench serve --batching continuous --decode fused --clients 32 --requests 2 --gather-ms 50 --gather-quiet-ms 20 --json /tmp/h/bench-serve-gather-50-q20.json > /tmp/h/bench-serve-gather-50-q20.log 2>&1
save
timeout 120 $b bench serve --batching continuous --decode fused --clients 32 --requests 8 --stagger-s 2 --json /tmp/h/bench-serve-stagger-2-r8.json > /tmp/h/bench-serve-stagger-2-r8.log 2>&1
timeout 100 $b bench serve --batching continuous --decode fused --clients 32 --requests 2 --json /tmp/h/bench-serve-default.json > /tmp/h/bench-serve-default.log 2>&1
save
tail -6 /tmp/h/console.log; tail -8 /tmp/h/console-distill.log; for f in /tmp/h/*.log; do echo "== $f"; grep -E "new tokens/s|tokens/s \(|\"step_s\"|p99" $f | cut -c1-200; done
