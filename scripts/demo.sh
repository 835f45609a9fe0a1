#!/usr/bin/env bash
# The main job on the committed fixtures, from a fresh clone: builds viewbank and viewbank-train
# (release), makes a view bank from fixtures/tabletop (RGB-D), verifies and summarizes it, makes a
# second bank from RGB only through a MoGe-2-contract ONNX model baked from the scene's geometry,
# then trains the reference OC-VLA++ policy on the first bank for a few steps and evaluates it.
#
#   bash scripts/demo.sh [DATASET] [OUT]      (defaults: fixtures/tabletop, bank/)
set -euo pipefail
cd "$(dirname "$0")/.."
DATASET=${1:-fixtures/tabletop}
OUT=${2:-bank}
bash scripts/setup-system.sh
bash scripts/setup-venv.sh
cargo build --release --locked -p viewbank -p viewbank-train
VB=target/release/viewbank
VT=target/release/viewbank-train

echo "== generate: $DATASET -> $OUT"
"$VB" generate "$DATASET" --out "$OUT" --overwrite
"$VB" verify "$OUT"
"$VB" inspect "$OUT"

echo "== doctor: the ONNX Runtime MoGe-2 inference would use"
"$VB" doctor
if [ "$DATASET" = fixtures/tabletop ]; then
  echo "== generate with MoGe-2 geometry (model baked from frame ep0/000's geometry)"
  tmp=$(mktemp -d)
  trap 'rm -rf "$tmp"' EXIT
  cp -r fixtures/tabletop/. "$tmp/"
  head -n 1 fixtures/tabletop/frames.jsonl | sed 's/, "depth": "[^"]*"//' > "$tmp/frames.jsonl"
  "$VB" generate "$tmp" --out "$OUT-moge" --model fixtures/models/baked_tabletop_ep0_000.onnx --overwrite
  "$VB" verify "$OUT-moge"
  echo "== generate from a LeRobot v3.0 dataset (fixtures/lerobot/v30, written by lerobot 0.4.4; video"
  echo "   decoded by ffmpeg; calibration from a camera table; geometry from the constant-depth test model)"
  "$VB" generate fixtures/lerobot/v30 --out "$OUT-lerobot" --calibration fixtures/lerobot/cameras.json \
    --model fixtures/models/plane.onnx --overwrite
  "$VB" verify "$OUT-lerobot"
  "$VB" preview "$OUT-lerobot" --frames 2 --masks --out "$OUT-lerobot-preview.png"
  echo "== export the LeRobot bank back into a LeRobot v3.0 dataset (originals + one copy per view)"
  rm -rf "$OUT-lerobot-export"
  "$VB" export "$OUT-lerobot" --to lerobot --out "$OUT-lerobot-export" --repo-id local/tabletop-aug
  rm -rf runs/demo-lerobot
  "$VT" train --bank "$OUT-lerobot" --variant oc-vla++ --generator flow --steps 20 --batch 8 --out runs/demo-lerobot
fi

echo "== train the reference OC-VLA++ policy on $OUT (a short run) and evaluate it"
rm -rf "runs/demo"
"$VT" train --bank "$OUT" --variant oc-vla++ --generator ddpm --steps ${DEMO_STEPS:-100} --batch 8 --lr 1e-3 --out runs/demo
"$VT" eval --bank "$OUT" --checkpoint runs/demo
echo "== (100 steps on 6 frames only checks the training pipeline end to end; the errors above are"
echo "   not a result. What training gives on a real budget: docs/EVIDENCE.md.)"
