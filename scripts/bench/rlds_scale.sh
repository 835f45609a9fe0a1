#!/usr/bin/env bash
# Start-up of one partition task on a many-file RLDS dataset (issue #25, item 4):
#   bash scripts/bench/rlds_scale.sh [FILES] [EPISODES_PER_FILE] [PAD_KB]   (default 1024 8 256)
# Generates FILES TFRecord shards of EPISODES_PER_FILE episodes, each padded to about PAD_KB kB
# (examples/make_rlds_dataset.rs), then, with the release `load_scale` example (exactly what
# `generate` loads before any work), times one task of 64 with no step table (it counts every
# file by a header walk and writes the table into the bank), the same task and another with
# the table, and the whole split (0/1) with the table: frames loaded, seconds, peak RSS and
# MB read (rchar). Prints a Markdown table for docs/PERFORMANCE.md.
set -euo pipefail
cd "$(dirname "$0")/../.."
FILES=${1:-1024}
EPS=${2:-8}
PAD=${3:-256}
WORK=${BENCH_WORK:-/tmp/viewbank-rlds-scale}
cargo build --release --locked --example load_scale --example make_rlds_dataset
DS="$WORK/ds-$FILES-$EPS-$PAD"
if [ ! -e "$DS/.done" ]; then
  rm -rf "$WORK"
  target/release/examples/make_rlds_dataset "$DS" "$FILES" "$EPS" "$PAD"
  touch "$DS/.done"
fi
echo "dataset: $(du -sh "$DS" | cut -f1), $FILES files, $((FILES * EPS)) episodes"
BANK="$WORK/bank"
rm -rf "$BANK"
run() { # LABEL PARTITION
  sync
  out=$(LOAD_SCALE_BANK="$BANK" target/release/examples/load_scale "$DS" "$2" fixtures/rlds/cameras.json exterior_image_1_left)
  python3 - "$1" "$2" "$out" <<'PY'
import json, sys
label, p, out = sys.argv[1], sys.argv[2], json.loads(sys.argv[3])
print(f"| {label} | {p} | {out['frames_loaded']} / {out['frames_total']} | {out['load_s']:.2f} | {out['peak_rss_mb']:.0f} | {out['read_mb']:.1f} |")
PY
}
echo "| step table | task | frames loaded / total | start-up s | peak RSS MB | MB read |"
echo "|---|---|---|---|---|---|"
run "none (counted, then kept)" 0/64
run "kept" 0/64
run "kept" 37/64
run "kept" 0/1
