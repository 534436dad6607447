#!/usr/bin/env bash
# Session 37 call 1: the ready plan of session 36 + the decoder's overlapped host AdamW (binary of 4b045ca + the overlap, bench serve --stagger-s).
OUTDIR=$OUT; mkdir -p /tmp/h
export OUT=/tmp/h; export OGD_STEP_TIMEOUT=200 OGD_BIN=.carry/ogd
OGD_GPU_STEPS="machine bench-generate bench-serve-continuous-fused bench-serve-continuous-fused-gather-0 bench-decoder-micro bench-decoder-micro-norecompute bench-decoder-micro-fp8-vision bench-decoder-micro-hf bench-decoder-offload" \
OGD_DECODER_MICRO_BATCHES=8 OGD_DECODER_MICRO_BATCHES_HF=8 OGD_BENCH_GENERATE_ARGS="--batches 32 --paths fused --check 0" \
  bash scripts/gpu-check.sh > /tmp/h/console.log 2>&1
tar czf $OUTDIR/h.tgz -C /tmp h
source scripts/gpu-env.sh
timeout 120 .carry/ogd bench decoder --job jobs/decoder-1b-offload.toml --batch 32 --iters 3 --sync-adamw --phases 2 --json /tmp/h/bench-decoder-offload-sync.json > /tmp/h/bench-decoder-offload-sync.log 2>&1
timeout 100 .carry/ogd bench decoder --job jobs/decoder-1b-offload.toml --batch 32 --iters 3 --adamw-threads 8 --json /tmp/h/bench-decoder-offload-t8.json > /tmp/h/bench-decoder-offload-t8.log 2>&1
timeout 100 .carry/ogd bench serve --batching continuous --decode fused --clients 32 --requests 2 --gather-ms 50 --json /tmp/h/bench-serve-gather-50.json > /tmp/h/bench-serve-gather-50.log 2>&1
timeout 100 .carry/ogd bench serve --batching continuous --decode fused --clients 32 --requests 4 --stagger-s 2 --json /tmp/h/bench-serve-stagger-2.json > /tmp/h/bench-serve-stagger-2.log 2>&1
tar czf $OUTDIR/h.tgz -C /tmp h
tail -40 /tmp/h/console.log
