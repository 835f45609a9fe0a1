#!/usr/bin/env bash
# Start-up cost of a partition task versus the whole input (issue #14's scale target):
#   bash scripts/bench/load_scale.sh [FRAMES]        (default 1000000)
# Generates a FRAMES-line frames.jsonl and a FRAMES-row LeRobot v3.0 dataset
# (scripts/bench/make_large_inputs.py; needs pyarrow, installed into .venv here), then for
# each, with the release `load_scale` example (examples/load_scale.rs: exactly what `generate`
# loads before any work), one task of 8 (--partition 0/8) and the whole input (0/1): frames
# loaded, seconds, peak RSS. Prints a Markdown table for docs/PERFORMANCE.md.
set -euo pipefail
cd "$(dirname "$0")/../.."
FRAMES=${1:-1000000}
WORK=${BENCH_WORK:-/tmp/viewbank-load-scale}
bash scripts/setup-venv.sh >/dev/null
.venv/bin/python -c "import pyarrow" 2>/dev/null || .venv/bin/pip install -q pyarrow
cargo build --release --locked --example load_scale
BIN=target/release/examples/load_scale
if [ ! -e "$WORK/.done-$FRAMES" ]; then
  rm -rf "$WORK"
  .venv/bin/python scripts/bench/make_large_inputs.py --frames "$FRAMES" --out "$WORK"
  touch "$WORK/.done-$FRAMES"
fi
echo "| input | task | frames loaded / total | start-up s | peak RSS MB |"
echo "|---|---|---|---|---|"
for kind in manifest lerobot; do
  for p in 0/8 0/1; do
    sync
    if [ "$kind" = lerobot ]; then
      out=$("$BIN" "$WORK/lerobot" "$p" fixtures/lerobot/cameras.json observation.images.front)
    else
      out=$("$BIN" "$WORK/manifest" "$p")
    fi
    python3 - "$kind" "$p" "$out" <<'PY'
import json, sys
kind, p, out = sys.argv[1], sys.argv[2], json.loads(sys.argv[3])
print(f"| {kind} | {p} | {out['frames_loaded']} / {out['frames_total']} | {out['load_s']:.2f} | {out['peak_rss_mb']:.0f} |")
PY
  done
done
