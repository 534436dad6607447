#!/usr/bin/env bash
# Two GPUs of one machine, no MPI needed (ogd's own launcher: TCP rendezvous, NCCL): the paper's setup.
#   jobs/launch/launch-2gpu.sh [more --set KEY=VALUE ...]
set -euo pipefail
exec "${OGD:-ogd}" launch --nproc 2 -- distill --config jobs/distill-8b-2gpu.toml "$@"
