#!/usr/bin/env bash
# Session 37 call 2: serving's burst and steady state beside bench generate b32; the decoder offload
# (host AdamW overlapped, the clip folded into it, the norm from the card) beside transformers.
OUTDIR=$OUT; mkdir -p /tmp/h
export OUT=/tmp/h; export OGD_STEP_TIMEOUT=200 OGD_BIN=.carry/ogd
OGD_GPU_STEPS="machine bench-generate bench-serve-continuous-fused bench-decoder-offload bench-decoder-micro bench-decoder-micro-hf" \
OGD_DECODER_MICRO_BATCHES=8 OGD_DECODER_MICRO_BATCHES_HF=8 OGD_BENCH_GENERATE_ARGS="--batches 32 --paths fused --check 0" \
  bash scripts/gpu-check.sh > /tmp/h/console.log 2>&1
tar czf $OUTDIR/h.tgz -C /tmp h
source scripts/gpu-env.sh
timeout 100 .carry/ogd bench decoder --job jobs/decoder-1b-offload.toml --batch 32 --iters 3 --sync-adamw --json /tmp/h/bench-decoder-offload-sync.json > /tmp/h/bench-decoder-offload-sync.log 2>&1
timeout 100 .carry/ogd bench serve --batching continuous --decode fused --clients 32 --requests 2 --gather-ms 50 --json /tmp/h/bench-serve-gather-50.json > /tmp/h/bench-serve-gather-50.log 2>&1
timeout 120 .carry/ogd bench serve --batching continuous --decode fused --clients 32 --requests 8 --stagger-s 2 --json /tmp/h/bench-serve-stagger-2-r8.json > /tmp/h/bench-serve-stagger-2-r8.log 2>&1
tar czf $OUTDIR/h.tgz -C /tmp h
tail -12 /tmp/h/console.log; for f in /tmp/h/bench-serve-*.log /tmp/h/bench-decoder-offload-sync.log; do echo "== $f"; grep -E "new tokens/s|step_s" $f | cut -c1-300; done
