#!/usr/bin/env bash
# One training step of the reference policy, viewbank-train (Rust, candle) against a PyTorch
# baseline of the same network and step (scripts/bench/train_step_torch.py), same shapes:
# batch 32, 64x48 images, chunk T = 8, state 8, spatial-softmax pooling, DDPM, CPU.
#
#   bash scripts/bench/train_step.sh [STEPS]        # STEPS per run, default 60
#
# Makes (once) a small bank with the evidence data generator under target/bench/train-step/
# (scripts/evidence/make_data.py: BENCH_SCENES training scenes, default 64, rendered 128x96 from
# position 0, then `viewbank generate --resize 64x48 --views 4`, run.sh's settings), then per
# row trains STEPS steps from scratch and reads step_ms from RUN/log.jsonl (the first 10 steps
# skipped, median), and runs the PyTorch script for the same shapes (10 warm-up steps, then
# STEPS - 10 timed, median). Rows:
#   single     oc-vla        vs torch (one view)
#   paired     oc-vla+synth  vs torch --paired (two views, masked MSE on each: the same work)
#   paired+eq  oc-vla++      vs torch --paired (the Rust step adds the equivariance loss,
#                                               which the torch baseline does not have)
# Prints a markdown table: run | viewbank-train ms/step | PyTorch ms/step | ratio (Rust/PyTorch).
# Does not build: the binaries must exist.
#
# Environment: VIEWBANK, VIEWBANK_TRAIN (default target/release/viewbank, .../viewbank-train),
# PYTHON (default .venv/bin/python), BENCH_SCENES (64), BENCH_ROUNDS (rounds of every row,
# back to back, cells are the median over rounds; default 1), BENCH_THREADS (threads of both:
# RAYON_NUM_THREADS for candle, --threads for torch; default nproc), BENCH_WORKERS
# (viewbank-train --workers; default: the binary's, 2). The machine should be quiet: the load
# average is printed with the table.
set -euo pipefail
cd "$(dirname "$0")/../.."
ROOT=$(pwd)
STEPS=${1:-60}
SKIP=10
[ "$STEPS" -gt "$SKIP" ] || { echo "train_step.sh: STEPS must be > $SKIP" >&2; exit 2; }
VIEWBANK=${VIEWBANK:-$ROOT/target/release/viewbank}
VIEWBANK_TRAIN=${VIEWBANK_TRAIN:-$ROOT/target/release/viewbank-train}
PY=${PYTHON:-$ROOT/.venv/bin/python}
SCENES=${BENCH_SCENES:-64}
ROUNDS=${BENCH_ROUNDS:-1}
THREADS=${BENCH_THREADS:-$(nproc)}
WORKERS=()
[ -n "${BENCH_WORKERS:-}" ] && WORKERS=(--workers "$BENCH_WORKERS")
WORK=target/bench/train-step
DATA=$WORK/data-$SCENES BANK=$WORK/bank-$SCENES
log() { echo "train_step: $*" >&2; }
for bin in "$VIEWBANK" "$VIEWBANK_TRAIN"; do
  [ -x "$bin" ] || { echo "train_step.sh: $bin is missing (build it: cargo build --release -p viewbank -p viewbank-train)" >&2; exit 1; }
done
mkdir -p "$WORK"
LOAD0=$(cut -d" " -f1 /proc/loadavg)

if [ ! -f "$DATA/data.json" ]; then
  log "making $SCENES training scenes (make_data.py, 128x96)"
  rm -rf "$DATA"
  "$PY" scripts/evidence/make_data.py --out "$DATA" --train-scenes "$SCENES" --eval-scenes 1 \
    --width 128 --height 96 --seed 0
fi
if [ ! -f "$BANK/index.json" ]; then
  log "generating the bank (64x48, 4 views)"
  rm -rf "$BANK"
  "$VIEWBANK" generate "$DATA/train" --out "$BANK" --resize 64x48 --views 4 --seed 0 \
    --max-translation 0.15 --max-rotation 10 --quiet
fi

# row label, viewbank-train variant, torch flags
ROWS=("single|oc-vla|" "paired|oc-vla+synth|--paired" "paired+eq|oc-vla++|--paired")
RESULTS=$WORK/results.jsonl
: > "$RESULTS"
for r in $(seq 1 "$ROUNDS"); do
  for row in "${ROWS[@]}"; do
    IFS='|' read -r label variant tflags <<< "$row"
    run=$WORK/runs/$variant
    rm -rf "$run"; mkdir -p "$WORK/runs"
    log "round $r: viewbank-train $variant ($STEPS steps)"
    RAYON_NUM_THREADS=$THREADS "$VIEWBANK_TRAIN" train --bank "$BANK" --out "$run" \
      --variant "$variant" --generator ddpm --pool spatial-softmax --batch 32 --steps "$STEPS" \
      --lr 1e-3 --seed 0 --holdout 0 --checkpoint-every "$STEPS" "${WORKERS[@]}" 2> "$run.stderr" \
      || { cat "$run.stderr" >&2; exit 1; }
    rust=$("$PY" - "$run/log.jsonl" "$SKIP" <<'PYEOF'
import json, statistics, sys
rows = [json.loads(l) for l in open(sys.argv[1]) if l.strip()]
print(statistics.median(r["step_ms"] for r in rows if r["step"] > int(sys.argv[2])))
PYEOF
)
    log "round $r: torch $label"
    # shellcheck disable=SC2086
    torch=$("$PY" scripts/bench/train_step_torch.py --batch 32 --height 48 --width 64 \
      --horizon 8 --state-dim 8 --pool spatial-softmax $tflags --steps $((STEPS - SKIP)) \
      --warmup "$SKIP" --threads "$THREADS" --json)
    echo "{\"round\": $r, \"label\": \"$label\", \"variant\": \"$variant\", \"rust_ms\": $rust, \"torch\": $torch}" >> "$RESULTS"
  done
done

"$PY" - "$RESULTS" "$VIEWBANK_TRAIN" "$STEPS" "$SKIP" "$THREADS" "${BENCH_WORKERS:-default}" "$LOAD0" <<'PYEOF'
import json, os, statistics, sys
path, binary, steps, skip, threads, workers, load0 = sys.argv[1:]
rows = [json.loads(l) for l in open(path)]
labels = list(dict.fromkeys(r["label"] for r in rows))
t0 = rows[0]["torch"]
print(f"One training step, batch {t0['batch']}, {t0['width']}x{t0['height']}, T {t0['horizon']}, "
      f"state {t0['state_dim']}, {t0['pool']}, DDPM, CPU, {threads} threads; medians (Rust: "
      f"step_ms of steps {int(skip) + 1}-{steps} of a fresh run, loader workers {workers}; "
      f"PyTorch: {t0['steps']} steps after {t0['warmup']})")
print()
print("| run | viewbank-train ms/step | PyTorch ms/step | ratio |")
print("|---|---|---|---|")
for lab in labels:
    rs = [r for r in rows if r["label"] == lab]
    rust = statistics.median(r["rust_ms"] for r in rs)
    torch = statistics.median(r["torch"]["median_ms"] for r in rs)
    name = f"{lab} ({rs[0]['variant']} / torch{' --paired' if rs[0]['torch']['paired'] else ''})"
    print(f"| {name} | {rust:.1f} | {torch:.1f} | {rust / torch:.2f} |")
print()
cpu = next((l.split(":", 1)[1].strip() for l in open("/proc/cpuinfo") if l.startswith("model name")), "?")
print(f"torch {t0['torch']}, Python {t0['python']}; {binary}; {os.cpu_count()} CPUs ({cpu}); "
      f"1-min load average {load0} at the start, {os.getloadavg()[0]:.2f} at the end; rounds {len(rows) // len(labels)}")
PYEOF
