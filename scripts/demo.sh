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

printf '\ndemo done: outputs in %s\n' "$dir" >&2
