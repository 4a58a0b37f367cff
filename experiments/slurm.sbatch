#!/bin/bash
# One training over several hosts and GPUs under Slurm: one task per GPU,
# every task runs the same experiments.run command with --distributed, and
# JAX reads the coordinator, the process count and each task's id from
# Slurm's environment. Process 0 writes the run directory, which must be on a
# file system every node sees (each process writes its own checkpoint shards).
#
#   sbatch experiments/slurm.sbatch                      # the defaults below
#   sbatch --nodes 4 experiments/slurm.sbatch --env ant  # flags added to (or overriding) them
#   sbatch experiments/slurm.sbatch --resume runs/humanoid-8seeds   # the same task count
#
# With --resume the saved run's config is used and the defaults are not added.
# When the job has GPUs and JAX sees none (a CPU-only install), it stops before
# srun with exit 2: install CUDA JAX with pip install -e ".[cuda]".
#
# Layouts (see the README): --layout seed puts whole seeds on each GPU (no
# gradient traffic; --seeds a multiple of the GPU count), --layout env splits
# envs and replay rows over every GPU (--num-envs a multiple of it) and
# all-reduces the gradients each update.
#SBATCH --job-name=dadac
#SBATCH --nodes=2
#SBATCH --ntasks-per-node=4
#SBATCH --gpus-per-task=1
#SBATCH --cpus-per-task=8
#SBATCH --time=24:00:00
#SBATCH --output=slurm-%j.out
#SBATCH --signal=TERM@120
# (--signal: Slurm sends SIGTERM two minutes before the time limit; every
# process stops after the same chunk and the run saves a checkpoint.)

set -euo pipefail
cd "${SLURM_SUBMIT_DIR:-.}"
# the environment that `pip install -e .` was run in (override with VENV=...)
source "${VENV:-.venv}/bin/activate"
export PYTHONUNBUFFERED=1

DEFAULTS=(--env humanoid --delay double_gaussian --seeds 8 --layout seed)
for arg in "$@"; do
  if [ "$arg" = "--resume" ] || [[ "$arg" == --resume=* ]]; then DEFAULTS=(); fi
done
if [ -n "${SLURM_JOB_GPUS:-}${SLURM_GPUS_PER_TASK:-}${SLURM_GPUS_ON_NODE:-}" ]; then
  python -m experiments.launch --check-gpus   # exit 2, saying why, where JAX sees no GPU
fi
# later flags win: the user's come after the defaults
srun --kill-on-bad-exit=1 python -m experiments.run "${DEFAULTS[@]}" "$@" --distributed --no-progress
