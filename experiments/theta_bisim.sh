#!/usr/bin/env bash
# Issue 11 evidence: does the task-bisimulation term shape θ? hipbmdp and hipbmdp_nobisim on one
# family whose parameter matters, 3 seeds vmapped per method, then the per-seed table.
# Usage: ENV=cheetah_run_v0 STEPS=10000 experiments/theta_bisim.sh
set -euo pipefail
cd "$(dirname "$0")/.."
ENV=${ENV:-cheetah_run_v0}
STEPS=${STEPS:-10000}
ROOT=${ROOT:-runs/theta_$ENV}
for ALGO in hipbmdp hipbmdp_nobisim; do
  .venv/bin/python -m hipjax train --env "$ENV" --algo "$ALGO" --steps "$STEPS" --seeds 3 \
    --eval_every ${EVAL_EVERY:-5000} --checkpoint_every "$STEPS" --chunk_steps 1000 --eval_episodes 2 \
    --out "$ROOT/$ALGO" --quiet
done
.venv/bin/python experiments/report_theta.py "$ROOT"
