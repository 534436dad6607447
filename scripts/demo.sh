#!/usr/bin/env bash
# `make demo`: the main job on the built-in synthetic default, as far as the pipeline exists.
# Usage: scripts/demo.sh OGD_BIN RUN_DIR
set -euo pipefail
ogd=${1:?usage: demo.sh OGD_BIN RUN_DIR}
dir=${2:?usage: demo.sh OGD_BIN RUN_DIR}
mkdir -p "$dir"
step() { printf '\n== %s\n' "$*" >&2; }

step "ogd doctor: what this machine can run"
"$ogd" doctor | tee "$dir/doctor.txt"

step "the default job config, as every stage reads it"
"$ogd" config --set run.name=demo | tee "$dir/config.toml"

step "synthetic driving world: 16 validation frames (5 cameras, rated trajectories) as WOD-E2E TFRecords"
"$ogd" data synth --out "$dir/frames" --frames 16 --seed 7 --split val --frames-per-shard 8
"$ogd" data inspect "$dir/frames/val_*" | head -n 4

step "reasoning set: the template teacher's reflective reasoning per frame (resumable JSONL)"
"$ogd" data reflect --input "$dir/frames/val_*" --out "$dir/reasoning.jsonl"
python3 -c 'import json,sys; r=json.loads(open(sys.argv[1]).readline()); print(r["frame"]); print(r["reasoning"])' "$dir/reasoning.jsonl"

step "RFS and ADE of 300 reference frames (the official metric's outputs are in tests/fixtures)"
"$ogd" score --cases tests/fixtures/rfs_cases.json > "$dir/scores.json"
python3 -c 'import json,sys; a=json.load(open(sys.argv[1]))["aggregate"]; print(json.dumps(a, indent=1))' "$dir/scores.json"

printf '\ndemo done: outputs in %s\n' "$dir" >&2
