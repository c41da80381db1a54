#!/usr/bin/env bash
# Issue 4 evidence: SAC, DeepMDP, HiP-BMDP-nobisim and HiP-BMDP on a family (state, CPU budget),
# 3 seeds vmapped in one program per algorithm. Usage: ENV=walker_run_v1 STEPS=5000 experiments/compare.sh
set -euo pipefail
cd "$(dirname "$0")/.."
ENV=${ENV:-walker_run_v1}
STEPS=${STEPS:-5000}
ROOT=${ROOT:-runs/compare_$ENV}
for ALGO in ${ALGOS:-sac deepmdp hipbmdp_nobisim hipbmdp}; do
  start=$(date +%s)
  .venv/bin/python -m hipjax train --env "$ENV" --algo "$ALGO" --steps "$STEPS" --seeds 3 \
    --eval_every ${EVAL_EVERY:-2500} --checkpoint_every ${STEPS} --chunk_steps 500 --eval_episodes 2 --out "$ROOT/$ALGO" --quiet
  echo "$ALGO wall_clock_s=$(( $(date +%s) - start ))" | tee -a "$ROOT/wall_clock.txt"
done
.venv/bin/python -m hipjax plot "$ROOT"/* --out "$ROOT/curves.png"
