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

step "RFS and ADE of 300 reference frames (the official metric's outputs are in tests/fixtures)"
"$ogd" score --cases tests/fixtures/rfs_cases.json > "$dir/scores.json"
python3 -c 'import json,sys; a=json.load(open(sys.argv[1]))["aggregate"]; print(json.dumps(a, indent=1))' "$dir/scores.json"

printf '\ndemo done: outputs in %s\n' "$dir" >&2
