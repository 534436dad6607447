#!/usr/bin/env bash
# Session 37 call 2, most novel first (the device time may run out): the decoder offload (host AdamW
# overlapped, the clip folded into it, the norm from the card; then --sync-adamw and --async-landing)
# beside transformers; then serving's steady state (--stagger-s 2 --requests 8) and burst beside bench
# generate b32. Logs tarred into $OUT/h.tgz after each group.
OUTDIR=$OUT; mkdir -p /tmp/h
export OUT=/tmp/h; export OGD_STEP_TIMEOUT=200 OGD_BIN=.carry/ogd
save() { tar czf $OUTDIR/h.tgz -C /tmp h; }
OGD_GPU_STEPS="machine bench-decoder-offload bench-decoder-micro-hf" OGD_DECODER_MICRO_BATCHES_HF=8 \
  bash scripts/gpu-check.sh > /tmp/h/console.log 2>&1
save
source scripts/gpu-env.sh
b=.carry/ogd; off="bench decoder --job jobs/decoder-1b-offload.toml --batch 32 --iters 3"
timeout 100 $b $off --async-landing --json /tmp/h/bench-decoder-offload-async.json > /tmp/h/bench-decoder-offload-async.log 2>&1
timeout 100 $b $off --sync-adamw --json /tmp/h/bench-decoder-offload-sync.json > /tmp/h/bench-decoder-offload-sync.log 2>&1
save
timeout 100 $b bench generate --batches 32 --paths fused --check 0 --json /tmp/h/bench-generate-ogd.json > /tmp/h/bench-generate.log 2>&1
timeout 120 $b bench serve --batching continuous --decode fused --clients 32 --requests 8 --stagger-s 2 --json /tmp/h/bench-serve-stagger-2-r8.json > /tmp/h/bench-serve-stagger-2-r8.log 2>&1
save
timeout 100 $b bench serve --batching continuous --decode fused --clients 32 --requests 2 --gather-ms 50 --json /tmp/h/bench-serve-gather-50.json > /tmp/h/bench-serve-gather-50.log 2>&1
save
tail -6 /tmp/h/console.log; for f in /tmp/h/*.log; do echo "== $f"; grep -E "new tokens/s|tokens/s \(|\"step_s\"" $f | cut -c1-200; done
