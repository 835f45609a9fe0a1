#!/usr/bin/env bash
# One task of a viewbank job array: task I of an array of N tasks makes the I-th of N contiguous
# shard ranges, [floor(I*S/N), floor((I+1)*S/N)) (`viewbank generate --partition I/N`). All tasks write into the same BANK on a
# shared filesystem; `index-verify.sbatch`, submitted with --dependency=afterok on the array,
# merges them (`viewbank index`) and checks the result (`viewbank verify`).
#
#   sbatch --array=0-$((N-1)) scripts/slurm/generate-array.sbatch DATASET BANK [generate flags]
#
# or, with the dependent index job and absolute paths taken care of:
#
#   scripts/slurm/submit.sh DATASET BANK N [generate flags]
#
# The array must be 0..N-1 (contiguous, starting at 0). Environment:
#   VIEWBANK        the viewbank binary (default: `viewbank` on PATH)
#   VIEWBANK_TASKS  N, the size of the whole array (default: SLURM_ARRAY_TASK_COUNT). Set it when
#                   resubmitting some tasks only, e.g. task 1 of 3 again:
#                   VIEWBANK_TASKS=3 sbatch --array=1 scripts/slurm/generate-array.sbatch ...
#
# Rerunning a task is safe: complete shards whose config matches are kept, temporary files of
# the task's own shards left by a killed run are removed, and every file is written under a
# temporary name and renamed, so a killed task never leaves a truncated shard (docs/SCALING.md).
# Without --threads in the flags, viewbank sizes its worker threads from SLURM_CPUS_PER_TASK
# (all cores the node shows when it is unset; see `viewbank generate --help`).
# Exit code 3 of viewbank generate (finished, some frames failed: they are recorded in the bank)
# counts as success so that the dependent index job runs; `viewbank inspect` lists those frames.
#
#SBATCH --job-name=viewbank-generate
#SBATCH --output=viewbank-generate-%A_%a.out
set -euo pipefail

if [ $# -lt 2 ]; then
  echo "usage: sbatch --array=0-<N-1> generate-array.sbatch DATASET BANK [generate flags]" >&2
  exit 2
fi
dataset=$1
bank=$2
shift 2
vb=${VIEWBANK:-viewbank}
task=${SLURM_ARRAY_TASK_ID:?generate-array.sbatch: SLURM_ARRAY_TASK_ID is not set (submit it with sbatch --array=0-<N-1>)}
tasks=${VIEWBANK_TASKS:-${SLURM_ARRAY_TASK_COUNT:?generate-array.sbatch: SLURM_ARRAY_TASK_COUNT is not set}}

echo "viewbank task ${task}/${tasks} (job ${SLURM_ARRAY_JOB_ID:-?}_${task}) on $(hostname): $dataset -> $bank" >&2
rc=0
"$vb" generate "$dataset" --out "$bank" --partition "${task}/${tasks}" "$@" || rc=$?
if [ "$rc" -eq 3 ]; then
  echo "viewbank task ${task}/${tasks}: some frames failed (recorded in the bank); counting the task as done" >&2
  rc=0
fi
exit "$rc"
