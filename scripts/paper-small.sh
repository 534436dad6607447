#!/usr/bin/env bash
# `make paper`: the paper's Table 2 in the synthetic world, at a size where differences can be told from
# noise: every variant trained with the same data, budget and seed on the tiny models, scored on the
# same held-out frames, with 95% bootstrap intervals and a verdict per ordering the paper claims
# (scripts/reference/table2.py). Resumable: every stage skips what is done. About 26 minutes on 2 cores
# at the defaults (docs/benchmarks.md "Table 2 in the synthetic world" has the table and the timing).
# Usage: scripts/paper-small.sh OGD_BIN RUN_DIR
#   PAPER_FRAMES (1100): frames, of which data.eval_fraction (0.2) are held out (210 at the default)
#   PAPER_DECODER_EPOCHS (5), PAPER_DISTILL_EPOCHS (2): training budgets, the same for every variant
#   PAPER_WORLD (signals): the synthetic world (`ogd data synth --world`; docs/data.md): in `signals`
#   half the frames meet a traffic light whose state decides the future and the reasoning states
set -euo pipefail
ogd=${1:?usage: paper-small.sh OGD_BIN RUN_DIR}
dir=${2:?usage: paper-small.sh OGD_BIN RUN_DIR}
frames=${PAPER_FRAMES:-1100}
dec_epochs=${PAPER_DECODER_EPOCHS:-5}
distill_epochs=${PAPER_DISTILL_EPOCHS:-2}
world=${PAPER_WORLD:-signals}
mkdir -p "$dir"
t0=$(date +%s)
step() { printf '\n== [%4d s] %s\n' "$(( $(date +%s) - t0 ))" "$*" >&2; }
tok=tests/fixtures/tokenizer/tokenizer.json

step "synthetic world ($world): $frames validation frames (rated), seed 11"
[ -e "$dir/frames/.done" ] || { rm -rf "$dir/frames"; "$ogd" -q data synth --out "$dir/frames" --frames "$frames" --seed 11 --split val --frames-per-shard 100 --world "$world" && touch "$dir/frames/.done"; }
step "reasoning sets: reflective (outcome-guided) and single-round (no expert trajectory) template teachers"
"$ogd" -q data reflect --input "$dir/frames/val_*" --out "$dir/reasoning.jsonl"
"$ogd" -q data reflect --input "$dir/frames/val_*" --out "$dir/reasoning-single.jsonl" --teacher template-single

paths=(--set "run.out_dir=$dir/runs" --set "data.reasoning=$dir/reasoning.jsonl" --set "distill.cache=$dir/teacher-cache")
budget=(--set "schedule.epochs=$distill_epochs" --set distill.eval_every=0 --set distill.save_every=200 --set distill.generate_eval=0)
step "tiny teacher and student; the teacher sft'd on the reflective reasoning, cached, the student distilled from it"
[ -e "$dir/teacher-init/model.safetensors" ] || "$ogd" -q model init --config jobs/tiny/teacher-config.json --out "$dir/teacher-init" --tokenizer $tok --seed 1 --std 0.15
[ -e "$dir/student-init/model.safetensors" ] || "$ogd" -q model init --config jobs/tiny/student-config.json --out "$dir/student-init" --tokenizer $tok --seed 2 --std 0.15
"$ogd" -q sft --config jobs/sft-tiny.toml "${paths[@]}" "${budget[@]}" --set "model.student=$dir/teacher-init"
"$ogd" -q cache-teacher --config jobs/distill-tiny.toml "${paths[@]}" --set "model.teacher=$dir/teacher-init" \
  --set "model.teacher_adapter=$dir/runs/sft-teacher/final/adapter" --set "model.student=$dir/student-init"
"$ogd" -q distill --config jobs/distill-tiny.toml "${paths[@]}" "${budget[@]}" --set "model.student=$dir/student-init"
step "the distilled student's own reasoning for every frame"
"$ogd" -q reason --config jobs/distill-tiny.toml "${paths[@]}" --set "model.student=$dir/student-init" \
  --adapter "$dir/runs/distill-student/final/adapter" --out "$dir/student-reasoning.jsonl" --max-new-tokens 120 --batch 8

step "the decoder variants, each $dec_epochs epochs from the same initial decoder and seed"
[ -e "$dir/decoder-backbone/model.safetensors" ] || "$ogd" -q model init --config jobs/tiny/student-config.json --out "$dir/decoder-backbone" --tokenizer $tok --seed 3 --std 0.15
[ -e "$dir/decoder-init/realnum" ] || "$ogd" -q model init-decoder --backbone "$dir/decoder-backbone" --head-config jobs/tiny/realnum-config.json --out "$dir/decoder-init"
dec=(--config jobs/decoder-tiny.toml --set "run.out_dir=$dir/runs" --set "model.decoder=$dir/decoder-init" --set "schedule.epochs=$dec_epochs"
     --set decoder.eval_every=0 --set decoder.save_every=100 --set run.threads=1)
student=(--set "data.reasoning=$dir/student-reasoning.jsonl")
# Two at a time (one thread each): the runs are independent and each is deterministic on one thread.
train() { "$ogd" -q train-decoder "${dec[@]}" "$@"; }
train --set run.name=decoder-direct "${student[@]}" --set decoder.reasoning=false & p=$!
train --set run.name=decoder "${student[@]}"; wait $p
train --set run.name=decoder-single-round --set "data.reasoning=$dir/reasoning-single.jsonl" & p=$!
train --set run.name=decoder-reflective --set "data.reasoning=$dir/reasoning.jsonl"; wait $p
train --set run.name=decoder-vit "${student[@]}" --set decoder.train_vision=true & p=$!
train --set run.name=decoder-text-waypoints "${student[@]}" --set 'decoder.waypoints="text"' --set decoder.max_new_tokens=200; wait $p

step "Table 2"
python3 scripts/reference/table2.py "$dir/runs" --json "$dir/table2.json" | tee "$dir/table2.txt"
step "done: $dir/table2.txt"
