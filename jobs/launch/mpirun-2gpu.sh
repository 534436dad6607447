#!/usr/bin/env bash
# The same on two GPUs under Open MPI (each rank takes the GPU of its local rank).
#   jobs/launch/mpirun-2gpu.sh [more --set KEY=VALUE ...]
set -euo pipefail
exec mpirun -np 2 --bind-to none -x LD_LIBRARY_PATH -x OGD_LOG "${OGD:-ogd}" distill --config jobs/distill-8b-2gpu.toml "$@"
