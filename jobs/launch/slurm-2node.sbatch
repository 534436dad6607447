#!/usr/bin/env bash
# Slurm: two nodes, two GPUs each, no mpirun: srun starts the 4 ranks, each reads SLURM_PROCID,
# SLURM_NTASKS, SLURM_LOCALID (its GPU) and SLURM_NODEID, and they meet over TCP at rank 0 on the first
# node of SLURM_JOB_NODELIST, port 29500 + SLURM_JOB_ID % 10000 (export MASTER_ADDR / MASTER_PORT to
# choose them); NCCL carries the gradients, with the NCCL_* settings exported here or by the user
# (srun passes the environment on). A rank that fails: rank 0's next collective names it, its node and
# host; --kill-on-bad-exit ends every task. Preemption as in slurm-2gpu.sbatch: SIGUSR1 300 s before
# the end, ogd saves at the end of the step and exits 75, --requeue starts the job again, which resumes.
#   sbatch jobs/launch/slurm-2node.sbatch [--set key=value ...]
#SBATCH --job-name=ogd-distill-8b-2node
#SBATCH --nodes=2
#SBATCH --ntasks-per-node=2
#SBATCH --gpus-per-node=2
#SBATCH --cpus-per-task=8
#SBATCH --time=48:00:00
#SBATCH --signal=USR1@300
#SBATCH --requeue
set -euo pipefail
# Uncomment to pin NCCL to the cluster's fabric (site-specific):
# export NCCL_SOCKET_IFNAME=ib0 NCCL_IB_HCA=mlx5
srun --kill-on-bad-exit=1 "${OGD:-ogd}" distill --config jobs/distill-8b-2gpu.toml "$@"
