#!/usr/bin/env bash
# A/B of two viewbank binaries on the same frames, interleaved (a VM's speed drifts over
# minutes, so A and B run back to back in every round and are compared round by round):
#   bash scripts/bench/ab.sh OLD_BINARY NEW_BINARY [FRAMES] [ROUNDS]
# Times `generate --threads 1` and the default threads for each binary on FRAMES (default 100)
# synthetic 640x480 RGB-D frames (the dataset of scripts/bench/run.sh), checks that both
# binaries write the same index.json (AB_SAME_BANK=0: don't, when the format changed on purpose),
# and prints medians and the per-round ratios new/old.
set -euo pipefail
cd "$(dirname "$0")/../.."
A=$1 B=$2 FRAMES=${3:-100} ROUNDS=${4:-5}
bash scripts/setup-venv.sh
PY=.venv/bin/python
WORK=target/bench
D="$WORK/data-640x480-$FRAMES"
mkdir -p "$WORK"
if [ ! -f "$D/frames.jsonl" ]; then
  $PY scripts/make_fixtures.py --out "$D" --frames "$FRAMES" --episodes $(( (FRAMES + 9) / 10 )) --width 640 --height 480 >/dev/null
fi
for r in $(seq 1 "$ROUNDS"); do
  for which in a b; do
    bin=$A; [ "$which" = b ] && bin=$B
    for t in 1 0; do
      rm -rf "$WORK/ab-out"
      $PY scripts/bench/measure.py "$bin" generate "$D" --out "$WORK/ab-out" --threads "$t" --quiet --json > "$WORK/ab-$which-t$t-$r.json"
      cp "$WORK/ab-out/index.json" "$WORK/ab-$which-index.json"
    done
  done
  # AB_SAME_BANK=0 skips this when the format changed on purpose (e.g. the digest algorithm).
  [ "${AB_SAME_BANK:-1}" = 0 ] || cmp -s <(grep -v tool_version "$WORK/ab-a-index.json") <(grep -v tool_version "$WORK/ab-b-index.json") \
    || { echo "the two binaries wrote different banks" >&2; exit 1; }
done
rm -rf "$WORK/ab-out"
$PY - "$WORK" "$ROUNDS" "$A" "$B" "$FRAMES" <<'PYEOF'
import json, statistics, sys
work, rounds, a, b, frames = sys.argv[1], int(sys.argv[2]), sys.argv[3], sys.argv[4], sys.argv[5]
load = lambda w, t, r: json.load(open(f"{work}/ab-{w}-t{t}-{r}.json"))
print(f"{frames} frames 640x480, 10 views, {rounds} interleaved rounds; A = {a}, B = {b}")
print("| run | A median wall (s) | B median wall (s) | B/A per round | A peak RSS (MB) | B peak RSS (MB) |")
print("|---|---|---|---|---|---|")
for t, name in (("1", "--threads 1"), ("0", "default threads")):
    wa = [load("a", t, r)["wall_s"] for r in range(1, rounds + 1)]
    wb = [load("b", t, r)["wall_s"] for r in range(1, rounds + 1)]
    ra = statistics.median(load("a", t, r)["max_rss_mb"] for r in range(1, rounds + 1))
    rb = statistics.median(load("b", t, r)["max_rss_mb"] for r in range(1, rounds + 1))
    q = ", ".join(f"{y / x:.2f}" for x, y in zip(wa, wb))
    print(f"| {name} | {statistics.median(wa):.2f} | {statistics.median(wb):.2f} | {q} | {ra:.0f} | {rb:.0f} |")
PYEOF
