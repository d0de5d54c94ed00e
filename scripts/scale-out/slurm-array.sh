#!/usr/bin/env bash
# Slurm job array: N workers split one experiment plan with `--shard k/n`; no coordinator.
# Submit from the repository root on a shared filesystem:
#   sbatch --array=0-7 scripts/scale-out/slurm-array.sh configs/experiments/paper-table2.toml /shared/exp/paper-table2
# Arguments after the output directory go to `experiment run` (e.g. `--device cpu`).
# Each task runs the cells i with i mod N = SLURM_ARRAY_TASK_ID. A task that is stopped or
# preempted resumes its cells when resubmitted (same command); finished cells are skipped.
# Afterwards, on any node:  grasplab experiment report /shared/exp/paper-table2
#SBATCH --job-name=grasplab-exp
#SBATCH --gpus=1
#SBATCH --cpus-per-task=8
#SBATCH --mem=32G
#SBATCH --time=24:00:00
#SBATCH --requeue
#SBATCH --output=%x-%A_%a.out
set -euo pipefail
PLAN=${1:?plan file}
OUT=${2:?output directory on the shared filesystem}
N=${SLURM_ARRAY_TASK_COUNT:?submit as a job array}
K=${SLURM_ARRAY_TASK_ID:?submit as a job array}
# one build shared by all tasks: cargo build --release once, before submitting
BIN=${GRASPLAB_BIN:-target/release/grasplab}
# the kernel cache is per node type; keep it on local disk
export GRASPLAB_KERNEL_CACHE=${GRASPLAB_KERNEL_CACHE:-${TMPDIR:-/tmp}/grasplab-cubecl}
exec "$BIN" experiment run "$PLAN" --out "$OUT" --shard "$K/$N" "${@:3}"
