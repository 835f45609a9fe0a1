#!/usr/bin/env bash
# The camera-displacement benchmark, end to end (issue 6): build (release), make the procedural
# datasets (scripts/evidence/make_data.py), generate the training view bank from position 0 and
# one eval bank per camera position, train every variant, evaluate each checkpoint on every
# position, and write the report (scripts/evidence/report.py).
#
#   bash scripts/evidence/run.sh            # full run: writes docs/EVIDENCE.md, docs/img/evidence.png
#   bash scripts/evidence/run.sh --smoke    # tiny sizes, every row kind, 1 seed, 2 steps; only under --out
#
# Flags: --smoke, --out DIR (default runs/evidence, or runs/evidence-smoke), --no-build,
# --stop-after data|banks. Environment: VIEWBANK, VIEWBANK_TRAIN (binaries; default
# target/release/...), PYTHON (default .venv/bin/python). Rerunning resumes: finished datasets,
# banks (index.json present) and runs (train --resume) are reused.
#
# Full-run sizing (issue #26): 400 training scenes rendered 128x96, bank --resize 64x48 with 4
# views, eval on 50 held-out scenes x 4 positions (with --diagnose), 8000 steps of batch 32 per
# run, peak lr 2e-3, spatial-softmax pooling, flow generator. Rows: robot-frame, oc-vla and
# oc-vla++ on the mesh bank with seeds 0 1 2; oc-vla++ with seed 0 on the points bank
# (`--render points`), on the oracle bank (the same frames and sampled poses, views rendered
# exactly by the scene's own ray caster: scripts/evidence/oracle.py + `viewbank replace-views`),
# on the filled-holes bank, with --hole-augment, and on the wide-bounds bank: 14 runs.
# Why these settings: robot-frame reached 9 % success at position 0 with 2000 steps at lr 1e-3
# (the previous grid) and 52 % with 8000; with lr 2e-3 and 8000 steps 94 % (pilot, seed 0,
# docs/EVIDENCE.md). Fewer rows with more steps: the ddpm rows and the oc-vla+synth /
# oc-vla+equiv ablations of the previous grid are gone (EVIDENCE_OTHERS brings them back).
# Runs go two at a time, one thread each (EVIDENCE_JOBS, EVIDENCE_THREADS): on the 2-CPU VM
# two one-thread runs finish in ~1.05x the time of one two-thread run (measured), so the grid
# takes about half as long; a run's weights do not depend on its thread count (30 steps of
# oc-vla++ on 1 and 2 threads: byte-identical checkpoints).
# Measured: 56.5 min for the whole command on the 2-CPU AMD EPYC VM (release build warm;
# the data and most banks reused, ~1 min when made afresh); a cold release build adds ~6 min.
# Change EVIDENCE_STEPS / _BATCH / _LR only for ALL variants.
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
  STEPS=2 BATCH=4 LR=2e-3
  HEADLINE="ddpm:robot-frame ddpm:oc-vla ddpm:oc-vla++" OTHERS_DEFAULT="" SEEDS="0"
  ROW_DEFAULT="ddpm:oc-vla++"
  EVIDENCE=$OUT/EVIDENCE.md IMG=$OUT/evidence.png
else
  OUT=${OUT:-runs/evidence}
  TRAIN_SCENES=400 EVAL_SCENES=50 WIDTH=128 HEIGHT=96 RESIZE=64x48 VIEWS=4
  STEPS=8000 BATCH=32 LR=2e-3
  HEADLINE="flow:robot-frame flow:oc-vla flow:oc-vla++"
  OTHERS_DEFAULT="" SEEDS="0 1 2"
  ROW_DEFAULT="flow:oc-vla++"
  EVIDENCE=docs/EVIDENCE.md IMG=docs/img/evidence.png
fi
# Global overrides (the same for every variant; never tune per variant): EVIDENCE_STEPS,
# EVIDENCE_BATCH, EVIDENCE_LR, EVIDENCE_TRAIN_SCENES, EVIDENCE_EVAL_SCENES, EVIDENCE_SEEDS.
STEPS=${EVIDENCE_STEPS:-$STEPS} BATCH=${EVIDENCE_BATCH:-$BATCH} LR=${EVIDENCE_LR:-$LR}
TRAIN_SCENES=${EVIDENCE_TRAIN_SCENES:-$TRAIN_SCENES} EVAL_SCENES=${EVIDENCE_EVAL_SCENES:-$EVAL_SCENES}
SEEDS=${EVIDENCE_SEEDS:-$SEEDS} OTHERS=${EVIDENCE_OTHERS-$OTHERS_DEFAULT}
JOBS=${EVIDENCE_JOBS:-2} THREADS=${EVIDENCE_THREADS:-1}
POOL=spatial-softmax MAX_T=0.15 MAX_R=10 POSITIONS="0 1 2 3"
# The bounds row: oc-vla++ on a bank whose perturbations cover the evaluation offsets (up to
# 30.5 cm / 23.4 deg), next to the paper's 15 cm / 10 deg. EVIDENCE_WIDE="" drops it.
WIDE=${EVIDENCE_WIDE-$ROW_DEFAULT} WIDE_T=0.35 WIDE_R=25
# The hole treatments (issue #26), one seed each: the variant on a bank whose holes are filled
# at generation (`--fill-holes push-pull`, label @fill-holes), and on the plain bank with
# hole-shaped masks put on half the original views (`--hole-augment 0.5`, @hole-augment).
# EVIDENCE_HOLES="" drops them.
HOLES=${EVIDENCE_HOLES-$ROW_DEFAULT} HOLE_AUGMENT=0.5
# The renderer rows (issue #26), one seed each: the variant on a points bank (`--render
# points`, @points) and on the oracle bank (@oracle). EVIDENCE_RENDERERS="" drops them.
RENDERERS=${EVIDENCE_RENDERERS-$ROW_DEFAULT}
# Seeds of the oracle row: 0 in the 60-minute grid; EVIDENCE_ORACLE_SEEDS="0 1 2" adds the two
# seeds of docs/EVIDENCE.md's oracle table (two more oc-vla++ runs, ~10 min side by side).
ORACLE_SEEDS=${EVIDENCE_ORACLE_SEEDS:-0}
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
if [ -n "$RENDERERS" ]; then
  bank train-points "$OUT/data/train" --views "$VIEWS" --render points
  if [ -f "$OUT/banks/train-oracle/index.json" ]; then
    log "reusing bank train-oracle"
  else
    log "rendering the oracle views and writing bank train-oracle"
    rm -rf "$OUT/oracle-views"
    "$PY" scripts/evidence/oracle.py --data "$OUT/data" --bank "$OUT/banks/train" \
      --out "$OUT/oracle-views"
    "$VIEWBANK" replace-views "$OUT/banks/train" --from "$OUT/oracle-views" \
      --out "$OUT/banks/train-oracle" --quiet
    "$VIEWBANK" verify "$OUT/banks/train-oracle" > /dev/null
    rm -rf "$OUT/oracle-views"
  fi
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
 "holes": "${HOLES:+fill-holes push-pull; hole-augment $HOLE_AUGMENT}",
 "renderers": "${RENDERERS:+points; oracle}", "jobs": $JOBS, "threads": $THREADS}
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
# The job list (the long runs first, robot-frame last), then JOBS at a time, THREADS threads each;
# a job's output goes to OUT/logs/, and any failed job fails the run after the others finish.
JOBS_LIST=()
add() { JOBS_LIST+=("$*"); }
for gv in $HEADLINE; do
  case $gv in *:robot-frame) ;; *) for seed in $SEEDS; do add "${gv%%:*} ${gv#*:} $seed"; done ;; esac
done
for gv in $RENDERERS; do
  add "${gv%%:*} ${gv#*:} 0 train-points ${gv#*:}@points"
  for seed in $ORACLE_SEEDS; do add "${gv%%:*} ${gv#*:} $seed train-oracle ${gv#*:}@oracle"; done
done
for gv in $HOLES; do
  add "${gv%%:*} ${gv#*:} 0 train-filled ${gv#*:}@fill-holes"
  add "${gv%%:*} ${gv#*:} 0 train ${gv#*:}@hole-augment --hole-augment $HOLE_AUGMENT"
done
for gv in $WIDE; do add "${gv%%:*} ${gv#*:} 0 train-wide ${gv#*:}@wide-bounds"; done
for gv in $OTHERS; do add "${gv%%:*} ${gv#*:} 0"; done
for gv in $HEADLINE; do
  case $gv in *:robot-frame) for seed in $SEEDS; do add "${gv%%:*} ${gv#*:} $seed"; done ;; esac
done
mkdir -p "$OUT/logs"
running=0 failed=0 n=0
finish_one() { if ! wait -n; then failed=$((failed + 1)); fi; running=$((running - 1)); }
for job in "${JOBS_LIST[@]}"; do
  [ "$running" -ge "$JOBS" ] && finish_one
  n=$((n + 1))
  # shellcheck disable=SC2086
  set -- $job
  logf="$OUT/logs/$1-${5:-$2}-seed$3.log"
  log "job $n/${#JOBS_LIST[@]}: $job (log $logf)"
  # shellcheck disable=SC2086
  ( RAYON_NUM_THREADS=$THREADS CANDLE_NUM_THREADS=$THREADS train_eval $job ) > "$logf" 2>&1 &
  running=$((running + 1))
done
while [ "$running" -gt 0 ]; do finish_one; done
if [ "$failed" -gt 0 ]; then
  log "$failed job(s) failed; see $OUT/logs/"
  exit 1
fi

WALL=$(( $(date +%s) - START ))
SMOKE_FLAG=()
[ "$SMOKE" = 1 ] && SMOKE_FLAG=(--smoke)
"$PY" scripts/evidence/report.py --root "$OUT" --evidence "$EVIDENCE" --img "$IMG" \
  --command "$CMDLINE" --wall-s "$WALL" --settings "$OUT/settings.json" "${SMOKE_FLAG[@]}"
log "done in $WALL s"
