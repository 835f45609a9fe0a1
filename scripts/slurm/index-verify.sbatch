#!/usr/bin/env bash
# Merges the shards of a viewbank job array into one bank and checks it: `viewbank index BANK`
# (fails when a shard is missing), `viewbank verify BANK`, then `viewbank inspect BANK` for the
# log. Submit it after the array, e.g. (scripts/slurm/submit.sh does this):
#
#   sbatch --dependency=afterok:<array job id> --kill-on-invalid-dep=yes \
#          scripts/slurm/index-verify.sbatch BANK
#
# Environment: VIEWBANK, the viewbank binary (default: `viewbank` on PATH).
#
#SBATCH --job-name=viewbank-index
#SBATCH --output=viewbank-index-%j.out
set -euo pipefail

if [ $# -ne 1 ]; then
  echo "usage: sbatch index-verify.sbatch BANK" >&2
  exit 2
fi
bank=$1
vb=${VIEWBANK:-viewbank}
echo "viewbank index + verify (job ${SLURM_JOB_ID:-?}) on $(hostname): $bank" >&2
"$vb" index "$bank"
"$vb" verify "$bank"
"$vb" inspect "$bank"
