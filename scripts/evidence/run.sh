#!/usr/bin/env bash
# The camera-displacement benchmark, end to end (issue 6): build (release), make the procedural
# datasets (scripts/evidence/make_data.py), generate the training view bank from position 0 and
# one eval bank per camera position, train every variant, evaluate each checkpoint on every
# position, and write the report (scripts/evidence/report.py).
#
#   bash scripts/evidence/run.sh            # full run: writes docs/EVIDENCE.md, docs/img/evidence.png
#   bash scripts/evidence/run.sh --smoke    # tiny sizes, 3 ddpm variants + bounds row, 1 seed; only under --out
#
# Flags: --smoke, --out DIR (default runs/evidence, or runs/evidence-smoke), --no-build,
# --stop-after data|banks. Environment: VIEWBANK, VIEWBANK_TRAIN (binaries; default
# target/release/...), PYTHON (default .venv/bin/python). Rerunning resumes: finished datasets,
# banks (index.json present) and runs (train --resume) are reused.
#
# Full-run sizing: 400 training scenes rendered 128x96, bank --resize 64x48 with 4 views, eval on
# 50 held-out scenes x 4 positions (with --diagnose), 2000 steps of batch 32 per run, peak lr
# 1e-3, spatial-softmax pooling. Seeds 0 1 2 for the headline rows (flow: robot-frame, oc-vla,
# oc-vla++), seed 0 for the others (flow: oc-vla+synth, oc-vla+equiv; ddpm: robot-frame,
# oc-vla, oc-vla++) and the bounds row (flow oc-vla++ on a 0.35 m / 25 deg bank): 15 runs.
# Flow heads the grid because it beat DDPM in the previous grid and in the new recipe's
# 1000-step pilot (docs/EVIDENCE.md). 2000 steps: the pilot of the defaults reached 5.1 cm at
# position 0 by then (1000 steps: 13.0 cm).
# Measured: the whole command took 25.0 min on a 2-CPU AMD EPYC VM (release build warm; ~41 ms
# a single-view step, ~55-70 ms a paired one with mimalloc), well inside the 90-minute budget;
# a cold release build adds ~6 min. Change EVIDENCE_STEPS / _BATCH only for ALL variants.
# report.py writes the reading section as a TODO: after a rerun, rewrite it by hand from the
# new numbers (docs/EVIDENCE.md's reading belongs to the run it describes).
set -euo pipefail
cd "$(dirname "$0")/../.."
ROOT=$(pwd)

SMOKE=0 OUT="" BUILD=1 STOP_AFTER=""
CMDLINE="bash scripts/evidence/run.sh $*"
while [ $# -gt 0 ]; do
  case "$1" in
    --smoke) SMOKE=1 ;;
    --out) OUT=$2; shift ;;
    --no-build) BUILD=0 ;;
    --stop-after) STOP_AFTER=$2; shift ;;
    *) echo "run.sh: unknown flag $1" >&2; exit 2 ;;
  esac
  shift
done

if [ "$SMOKE" = 1 ]; then
  OUT=${OUT:-runs/evidence-smoke}
  TRAIN_SCENES=8 EVAL_SCENES=2 WIDTH=64 HEIGHT=48 RESIZE=32x24 VIEWS=2
  STEPS=2 BATCH=4 LR=1e-3
  HEADLINE="ddpm:robot-frame ddpm:oc-vla ddpm:oc-vla++" OTHERS="" SEEDS="0"
  WIDE_DEFAULT="ddpm:oc-vla++" HOLES_DEFAULT="ddpm:oc-vla++"
  EVIDENCE=$OUT/EVIDENCE.md IMG=$OUT/evidence.png
else
  OUT=${OUT:-runs/evidence}
  TRAIN_SCENES=400 EVAL_SCENES=50 WIDTH=128 HEIGHT=96 RESIZE=64x48 VIEWS=4
  STEPS=2000 BATCH=32 LR=1e-3
  # Flow is the headline generator: it did better than DDPM in the last grid and in the
  # 1000-step pilot of the new recipe (docs/EVIDENCE.md); DDPM gets one seed.
  HEADLINE="flow:robot-frame flow:oc-vla flow:oc-vla++"
  OTHERS="flow:oc-vla+synth flow:oc-vla+equiv ddpm:robot-frame ddpm:oc-vla ddpm:oc-vla++"
  SEEDS="0 1 2"
  WIDE_DEFAULT="flow:oc-vla++" HOLES_DEFAULT="flow:oc-vla++"
  EVIDENCE=docs/EVIDENCE.md IMG=docs/img/evidence.png
fi
# Global overrides (the same for every variant; never tune per variant): EVIDENCE_STEPS,
# EVIDENCE_BATCH, EVIDENCE_LR, EVIDENCE_TRAIN_SCENES, EVIDENCE_EVAL_SCENES, EVIDENCE_SEEDS.
STEPS=${EVIDENCE_STEPS:-$STEPS} BATCH=${EVIDENCE_BATCH:-$BATCH} LR=${EVIDENCE_LR:-$LR}
TRAIN_SCENES=${EVIDENCE_TRAIN_SCENES:-$TRAIN_SCENES} EVAL_SCENES=${EVIDENCE_EVAL_SCENES:-$EVAL_SCENES}
SEEDS=${EVIDENCE_SEEDS:-$SEEDS}
POOL=spatial-softmax MAX_T=0.15 MAX_R=10 POSITIONS="0 1 2 3"
# The bounds row: oc-vla++ on a bank whose perturbations cover the evaluation offsets (up to
# 30.5 cm / 23.4 deg), next to the paper's 15 cm / 10 deg. EVIDENCE_WIDE="" drops it.
WIDE=${EVIDENCE_WIDE-$WIDE_DEFAULT} WIDE_T=0.35 WIDE_R=25
# The hole treatments (issue #26), one seed each: the variant on a bank whose holes are filled
# at generation (`--fill-holes push-pull`, label @fill-holes), and on the plain bank with
# hole-shaped masks put on half the original views (`--hole-augment 0.5`, @hole-augment).
# EVIDENCE_HOLES="" drops them.
HOLES=${EVIDENCE_HOLES-$HOLES_DEFAULT} HOLE_AUGMENT=0.5
VIEWBANK=${VIEWBANK:-$ROOT/target/release/viewbank}
VIEWBANK_TRAIN=${VIEWBANK_TRAIN:-$ROOT/target/release/viewbank-train}
PY=${PYTHON:-$ROOT/.venv/bin/python}
START=$(date +%s)
log() { echo "evidence: $*" >&2; }

if [ "$BUILD" = 1 ]; then
  log "building (release)"
  cargo build --release -j 2 -p viewbank -p viewbank-train
  bash scripts/setup-venv.sh
fi
mkdir -p "$OUT"

DATA_ARGS="--train-scenes $TRAIN_SCENES --eval-scenes $EVAL_SCENES --width $WIDTH --height $HEIGHT --seed 0"
if [ ! -f "$OUT/data/data.json" ] || [ "$(cat "$OUT/data/.args" 2>/dev/null)" != "$DATA_ARGS" ]; then
  log "making the datasets ($DATA_ARGS)"
  rm -rf "$OUT/data"
  # shellcheck disable=SC2086
  "$PY" scripts/evidence/make_data.py --out "$OUT/data" $DATA_ARGS
  echo "$DATA_ARGS" > "$OUT/data/.args"
fi
[ "$STOP_AFTER" = data ] && exit 0

bank() {  # bank NAME DATASET FLAGS...: generate unless the bank is complete; the bounds are
  # BANK_T / BANK_R when set, else MAX_T / MAX_R
  local name=$1 data=$2; shift 2
  if [ -f "$OUT/banks/$name/index.json" ]; then
    log "reusing bank $name"
  else
    log "generating bank $name"
    "$VIEWBANK" generate "$data" --out "$OUT/banks/$name" --resize "$RESIZE" --seed 0 \
      --max-translation "${BANK_T:-$MAX_T}" --max-rotation "${BANK_R:-$MAX_R}" --quiet "$@"
  fi
}
bank train "$OUT/data/train" --views "$VIEWS"
if [ -n "$WIDE" ]; then
  BANK_T=$WIDE_T BANK_R=$WIDE_R bank train-wide "$OUT/data/train" --views "$VIEWS"
fi
if [ -n "$HOLES" ]; then
  bank train-filled "$OUT/data/train" --views "$VIEWS" --fill-holes push-pull
fi
for k in $POSITIONS; do
  bank "eval-pos$k" "$OUT/data/eval-pos$k" --views 1 --min-coverage 0
done
[ "$STOP_AFTER" = banks ] && exit 0

cat > "$OUT/settings.json" <<EOF
{"resize": "$RESIZE", "views": $VIEWS, "max_translation_m": $MAX_T, "max_rotation_deg": $MAX_R,
 "pool": "$POOL", "steps": $STEPS, "batch": $BATCH, "lr": $LR,
 "seeds": "$SEEDS for the headline rows${OTHERS:+, 0 for the others}",
 "wide_bounds": "${WIDE:+$WIDE_T m / $WIDE_R deg}",
 "holes": "${HOLES:+fill-holes push-pull; hole-augment $HOLE_AUGMENT}"}
EOF

train_eval() {  # train_eval GEN VARIANT SEED [BANK [LABEL [TRAIN FLAGS...]]]
  local gen=$1 variant=$2 seed=$3 bank=${4:-train} label=${5:-$2}
  shift $(( $# < 5 ? $# : 5 ))
  local run=$OUT/runs/$gen/$label/seed$seed ev=$OUT/eval/$gen/$label/seed$seed
  log "training $gen $label seed $seed"
  "$VIEWBANK_TRAIN" train --bank "$OUT/banks/$bank" --out "$run" --variant "$variant" \
    --generator "$gen" --steps "$STEPS" --batch "$BATCH" --lr "$LR" --seed "$seed" \
    --pool "$POOL" --holdout 0 --checkpoint-every "$STEPS" --resume "$@"
  mkdir -p "$ev"
  for k in $POSITIONS; do
    "$VIEWBANK_TRAIN" eval --bank "$OUT/banks/eval-pos$k" --checkpoint "$run" --split all \
      --seed 0 --diagnose --json > "$ev/pos$k.json.tmp"
    mv "$ev/pos$k.json.tmp" "$ev/pos$k.json"
  done
}
for seed in $SEEDS; do
  for gv in $HEADLINE; do train_eval "${gv%%:*}" "${gv#*:}" "$seed"; done
done
for gv in $OTHERS; do train_eval "${gv%%:*}" "${gv#*:}" 0; done
for gv in $WIDE; do train_eval "${gv%%:*}" "${gv#*:}" 0 train-wide "${gv#*:}@wide-bounds"; done
for gv in $HOLES; do
  train_eval "${gv%%:*}" "${gv#*:}" 0 train-filled "${gv#*:}@fill-holes"
  train_eval "${gv%%:*}" "${gv#*:}" 0 train "${gv#*:}@hole-augment" --hole-augment "$HOLE_AUGMENT"
done

WALL=$(( $(date +%s) - START ))
SMOKE_FLAG=()
[ "$SMOKE" = 1 ] && SMOKE_FLAG=(--smoke)
"$PY" scripts/evidence/report.py --root "$OUT" --evidence "$EVIDENCE" --img "$IMG" \
  --command "$CMDLINE" --wall-s "$WALL" --settings "$OUT/settings.json" "${SMOKE_FLAG[@]}"
log "done in $WALL s"
