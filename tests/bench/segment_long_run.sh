#!/usr/bin/env bash
# The longer nnU-Net run of issue 6: train on five phantom subjects, score on a sixth one it never saw.
#
# Every frame has both legs in view (--both-legs) and the skin-marker beads of the CGM set. The frames
# are about 210 px square at 2.0 mm (--scale 0.16), the network works at that native pixel size. The steps are
# the commands a lab would type; the timings of each go to OUT/timings.txt and the evaluation JSON
# (dice_mean, dice_min, hd95_px_mean, baseline_dice_mean, ms_per_frame, ...) to OUT/eval_unseen.json.
#
#   usage:  [FEATURES_BASE=16] tests/bench/segment_long_run.sh [OUT] [EPOCHS] [ITERATIONS] [MORE_EPOCHS]
#           (FEATURES_BASE: train the lighter network, fluo segment train --features-base N)
#           (defaults: runs/segment/long, 110 epochs of 25 iterations of batch 2, then --continue to
#           150 epochs: the run of docs/segmentation.md, which was scored after each stage)
#   time:   about 60 min on 2 idle CPU cores (22-26 s an epoch), most of it training;
#           on a GPU use --device cuda and nnU-Net's own schedule (omit --epochs/--iterations).
#
# Runs in the project's virtual environment (make test creates it).
set -euo pipefail
cd "$(dirname "$0")/../.."
OUT=${1:-runs/segment/long}
EPOCHS=${2:-110}
ITERATIONS=${3:-25}
MORE_EPOCHS=${4:-150}
SCALE=0.16
SECONDS_FLUORO=3.0
TRAIN_SEEDS="41 42 43 44 45"
TEST_SEED=49
FEATURES_BASE=${FEATURES_BASE:-}
LIGHT=()
PLANS=nnUNetPlans
if [ -n "$FEATURES_BASE" ]; then LIGHT=(--features-base "$FEATURES_BASE"); PLANS=nnUNetPlans_f$FEATURES_BASE; fi
PY=${PYTHON:-.venv/bin/python}
FLUO=${FLUO:-.venv/bin/fluo}

mkdir -p "$OUT"
: > "$OUT/timings.txt"
step() {  # step NAME COMMAND...: run it and log its wall time
    local name=$1; shift
    local t0; t0=$(date +%s)
    "$@"
    echo "$name $(( $(date +%s) - t0 )) s" | tee -a "$OUT/timings.txt" >&2
}

sessions=()
for s in $TRAIN_SEEDS $TEST_SEED; do
    step "phantom_s$s" $FLUO phantom "$OUT/ph/s$s" --seed "$s" --scale $SCALE --seconds $SECONDS_FLUORO \
        --difficulty easy --both-legs --quiet $( [ "$s" = "$TEST_SEED" ] && echo --with-calibration )
    [ "$s" != "$TEST_SEED" ] && sessions+=("$OUT/ph/s$s")
done
# the unseen subject is evaluated with its calibrated camera (fluo eval segment needs calibration.file)
step calibrate $FLUO calibrate "$OUT/ph/s${TEST_SEED}_box" --json
step dataset $FLUO segment dataset "${sessions[@]}" --out "$OUT/nnUNet_raw" --id 510 --skip-empty --overwrite
step train $FLUO segment train "$OUT/nnUNet_raw/Dataset510_Femur" --fold 0 --device cpu \
    --epochs "$EPOCHS" --iterations "$ITERATIONS" --batch-size 2 "${LIGHT[@]}"
MODEL="$OUT/nnUNet_results/Dataset510_Femur/nnUNetTrainerFluoCPU__${PLANS}__2d"
score() {  # score NAME: the model as it is now, on the unseen subject
    step "eval_$1" $FLUO eval segment "$OUT/ph/s$TEST_SEED" --model "$MODEL" --json --plots "$OUT/plots_$1" \
        > "$OUT/eval_unseen_$1.json"
    $PY -c 'import json, sys; r = json.load(open(sys.argv[1])); print(sys.argv[1], {k: round(r[k], 4) for k in
            ("frames", "dice_mean", "dice_min", "hd95_px_mean", "raw_dice_mean", "baseline_dice_mean",
             "ms_per_frame")})' "$OUT/eval_unseen_$1.json"
}
score "${EPOCHS}ep"
if [ "$MORE_EPOCHS" -gt "$EPOCHS" ]; then
    step train_more $FLUO segment train "$OUT/nnUNet_raw/Dataset510_Femur" --fold 0 --device cpu \
        --epochs "$MORE_EPOCHS" --iterations "$ITERATIONS" --batch-size 2 --continue "${LIGHT[@]}"
    score "${MORE_EPOCHS}ep"
fi
