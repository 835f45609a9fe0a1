#!/usr/bin/env bash
# Peak memory of `viewbank export --to lerobot` for banks of growing size (docs/PERFORMANCE.md,
# "Export"): a manifest of N frames (fixtures/tabletop's 6 RGB-D frames repeated, episodes of
# 50 frames), a bank with 2 views, then the export under /usr/bin/time; prints one line per N:
# frames, export wall seconds, peak RSS (MB).
#
#   bash scripts/bench/export_rss.sh [N ...]      (default: 60 600)
set -euo pipefail
cd "$(dirname "$0")/../.."
cargo build --release --locked -p viewbank >/dev/null
VB=$PWD/target/release/viewbank
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
for n in "${@:-60 600}"; do
  for n1 in $n; do
    ds=$work/ds-$n1
    mkdir -p "$ds"
    cp -r fixtures/tabletop/rgb fixtures/tabletop/depth fixtures/tabletop/cameras.json "$ds/"
    python3 - "$ds" "$n1" <<'PY'
import json, sys
ds, n = sys.argv[1], int(sys.argv[2])
src = [json.loads(l) for l in open("fixtures/tabletop/frames.jsonl") if l.strip()]
with open(f"{ds}/frames.jsonl", "w") as f:
    for i in range(n):
        fr = dict(src[i % len(src)])
        fr["id"] = f"f{i:07d}"
        fr["episode"] = f"ep{i // 50:05d}"
        f.write(json.dumps(fr) + "\n")
PY
    "$VB" generate "$ds" --out "$work/bank-$n1" --views 2 --min-coverage 0 -q
    /usr/bin/time -f "%e %M" -o "$work/time-$n1" \
      "$VB" export "$work/bank-$n1" --out "$work/out-$n1" --fps 10 -q
    read -r secs kb < "$work/time-$n1"
    echo "frames=$n1 exported_rows=$((n1 * 3)) export_s=$secs peak_rss_mb=$((kb / 1024))"
    rm -rf "$work/out-$n1" "$work/bank-$n1" "$ds"
  done
done
