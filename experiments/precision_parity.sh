#!/usr/bin/env bash
# Issue 16 evidence: learning in bf16 against float32 (sac.precision), SAC and HiP-BMDP on
# cartpole_swingup_v0, 3 seeds vmapped per run, the same loop steps, seeds and schedule.
# Usage: STEPS=6000 experiments/precision_parity.sh; then experiments/report_precision.py.
set -euo pipefail
cd "$(dirname "$0")/.."
ENV=${ENV:-cartpole_swingup_v0}
STEPS=${STEPS:-6000}
ROOT=${ROOT:-runs/precision_$ENV}
mkdir -p "$ROOT"
for ALGO in ${ALGOS:-sac hipbmdp}; do
  for PRECISION in f32 bf16; do
    start=$(date +%s)
    .venv/bin/python -m hipjax train --env "$ENV" --algo "$ALGO" --steps "$STEPS" --seeds 3 \
      --sac.precision "$PRECISION" --eval_every ${EVAL_EVERY:-2000} --checkpoint_every "$STEPS" \
      --chunk_steps 500 --eval_episodes 2 --out "$ROOT/$ALGO-$PRECISION" --quiet
    echo "$ALGO-$PRECISION wall_clock_s=$(( $(date +%s) - start ))" | tee -a "$ROOT/wall_clock.txt"
  done
done
