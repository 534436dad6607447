#!/usr/bin/env bash
# Slurm: one node, two GPUs; srun starts the ranks (ogd reads SLURM_PROCID / SLURM_NTASKS / SLURM_LOCALID)
# and they meet over TCP at the job's first node (no MPI needed; slurm-2node.sbatch spans nodes). Preemption: Slurm sends SIGTERM (or the signal below) first; ogd saves at the end of
# the step and exits 75, and --requeue starts the same job again, which resumes.
#   sbatch jobs/launch/slurm-2gpu.sbatch
#SBATCH --job-name=ogd-distill-8b
#SBATCH --nodes=1
#SBATCH --ntasks=2
#SBATCH --gpus-per-node=2
#SBATCH --cpus-per-task=8
#SBATCH --time=48:00:00
#SBATCH --signal=USR1@300
#SBATCH --requeue
set -euo pipefail
srun --kill-on-bad-exit=1 "${OGD:-ogd}" distill --config jobs/distill-8b-2gpu.toml "$@"
