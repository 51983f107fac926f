#!/bin/bash
# One shard of a vm-engine sweep per Slurm array task. Submit from the repository's folder:
#
#   sbatch --array=0-7 scripts/sweep.slurm my_sweep.toml sweeps/my_sweep
#
# and, when every task has finished:
#
#   vm-engine sweep merge sweeps/my_sweep
#
# Shards write only their own points' folders under OUT/points, so all tasks may share OUT on one
# file system. A point finds a finished stage of any other point with the same inputs and
# settings there, so run one small array first if many points share expensive stages.
#SBATCH --job-name=vm-engine-sweep
#SBATCH --cpus-per-task=8
#SBATCH --mem=24G
#SBATCH --time=04:00:00
#SBATCH --output=%x-%A_%a.log
set -euo pipefail
sweep="${1:?usage: sbatch --array=0-(N-1) scripts/sweep.slurm SWEEP.toml OUT}"
out="${2:?usage: sbatch --array=0-(N-1) scripts/sweep.slurm SWEEP.toml OUT}"
: "${SLURM_ARRAY_TASK_ID:?run as an array job (sbatch --array=0-(N-1))}"
count="${SLURM_ARRAY_TASK_COUNT:-$((SLURM_ARRAY_TASK_MAX + 1))}"
engine="${VM_ENGINE:-vm-engine}"
command -v "$engine" >/dev/null || engine="./target/release/vm-engine"
export XDG_RUNTIME_DIR="${XDG_RUNTIME_DIR:-/tmp}"
exec "$engine" sweep run "$sweep" --out "$out" --shard "$SLURM_ARRAY_TASK_ID/$count"
