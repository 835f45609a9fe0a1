#!/usr/bin/env bash
# Submits a viewbank job array and the job that merges and checks its output.
#
#   scripts/slurm/submit.sh DATASET BANK TASKS [generate flags]
#
# 1. `sbatch --array=0-(TASKS-1) generate-array.sbatch DATASET BANK [flags]`: task I runs
#    `viewbank generate DATASET --out BANK --partition I/TASKS [flags]`;
# 2. `sbatch --dependency=afterok:<array job> --kill-on-invalid-dep=yes index-verify.sbatch BANK`:
#    `viewbank index BANK && viewbank verify BANK && viewbank inspect BANK` once every task
#    succeeded (it is cancelled if one fails).
#
# Prints "<array job id> <index job id>" on stdout; what it did on stderr. DATASET and BANK are
# made absolute (they must be on a filesystem every node sees). Example:
#
#   scripts/slurm/submit.sh /data/ep /scratch/bank 32 --resize 128x128 --frames-per-shard 16
#
# Environment:
#   VIEWBANK        viewbank binary (default: `viewbank` on PATH, else target/release/viewbank)
#   SBATCH_ARGS     extra sbatch options for both jobs, e.g. "--partition=cpu --time=02:00:00"
#   GENERATE_SBATCH_ARGS, INDEX_SBATCH_ARGS   extra options for one of the two jobs only, e.g.
#                   GENERATE_SBATCH_ARGS="--cpus-per-task=8 --mem=16G"
#   VIEWBANK_LOGS   directory of the jobs' logs (default: BANK.slurm-logs next to BANK); the
#                   generate tasks' stdout (the --json summary, if asked for) goes to
#                   generate-<job>_<task>.out, their stderr to generate-<job>_<task>.err
#   VIEWBANK_ARRAY  which task ids to submit (default 0-(TASKS-1)); to rerun task 1 of 3 after it
#                   failed or was killed: VIEWBANK_ARRAY=1 submit.sh DATASET BANK 3 [same flags]
#   VIEWBANK_AFTER  more dependencies of the index job, e.g. "afterany:1234" (an older array still
#                   running when you resubmit some of its tasks)
set -euo pipefail

usage() {
  echo "usage: $0 DATASET BANK TASKS [generate flags]" >&2
  exit 2
}
[ $# -ge 3 ] || usage
here=$(cd "$(dirname "$0")" && pwd)
dataset=$(realpath -m -- "$1")
bank=$(realpath -m -- "$2")
tasks=$3
shift 3
case "$tasks" in
  '' | *[!0-9]* | 0) echo "$0: TASKS must be a positive integer, got '$tasks'" >&2; exit 2 ;;
esac
[ -f "$dataset/frames.jsonl" ] || { echo "$0: $dataset has no frames.jsonl" >&2; exit 1; }

vb=${VIEWBANK:-}
if [ -z "$vb" ]; then
  vb=$(command -v viewbank || true)
  [ -n "$vb" ] || vb="$here/../../target/release/viewbank"
fi
[ -x "$vb" ] || vb=$(command -v "$vb" || true)
[ -n "$vb" ] && [ -x "$vb" ] || { echo "$0: no viewbank binary (set VIEWBANK=/path/to/viewbank)" >&2; exit 1; }
vb=$(realpath -- "$vb")

array=${VIEWBANK_ARRAY:-0-$((tasks - 1))}
logs=$(realpath -m -- "${VIEWBANK_LOGS:-$bank.slurm-logs}")
mkdir -p "$logs"
# shellcheck disable=SC2206  # SBATCH_ARGS and friends are word lists on purpose
common=(${SBATCH_ARGS:-})
# shellcheck disable=SC2206
gen_extra=(${GENERATE_SBATCH_ARGS:-})
# shellcheck disable=SC2206
idx_extra=(${INDEX_SBATCH_ARGS:-})

export VIEWBANK=$vb VIEWBANK_TASKS=$tasks
array_job=$(sbatch --parsable --array="$array" --export=ALL \
  --output="$logs/generate-%A_%a.out" --error="$logs/generate-%A_%a.err" \
  "${common[@]}" "${gen_extra[@]}" \
  "$here/generate-array.sbatch" "$dataset" "$bank" "$@")
array_job=${array_job%%;*}
dep="afterok:$array_job"
[ -z "${VIEWBANK_AFTER:-}" ] || dep="$dep,$VIEWBANK_AFTER"
index_job=$(sbatch --parsable --dependency="$dep" --kill-on-invalid-dep=yes --export=ALL \
  --output="$logs/index-%j.out" \
  "${common[@]}" "${idx_extra[@]}" \
  "$here/index-verify.sbatch" "$bank")
index_job=${index_job%%;*}

echo "submitted array job $array_job (tasks $array of $tasks: $dataset -> $bank)" >&2
echo "submitted index+verify job $index_job (--dependency=$dep); logs in $logs" >&2
echo "$array_job $index_job"
