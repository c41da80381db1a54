#!/usr/bin/env bash
# Issue 17 evidence: HiP-BMDP's α_ψ swept in one compile (4 values x SEEDS seeds = one program),
# its records grouped by value under $OUT/sweep/, and the per-point table.
# Usage: STEPS=4000 SEEDS=2 experiments/sweep_alpha_psi.sh
set -euo pipefail
cd "$(dirname "$0")/.."
ENV=${ENV:-cartpole_swingup_v0}
STEPS=${STEPS:-4000}
SEEDS=${SEEDS:-2}
OUT=${OUT:-runs/sweep_alpha_psi_$ENV}
start=$(date +%s)
.venv/bin/python -m hipjax train --env "$ENV" --algo hipbmdp --seeds "$SEEDS" --steps "$STEPS" \
  --sweep hipbmdp.alpha_psi=0,0.01,0.1,1 --chunk_steps 500 --eval_every ${EVAL_EVERY:-2000} \
  --checkpoint_every "$STEPS" --eval_episodes 2 --out "$OUT" --quiet
echo "wall_clock_s=$(( $(date +%s) - start ))" | tee "$OUT/wall_clock.txt"
.venv/bin/python -m hipjax plot "$OUT"/sweep/* --out "$OUT/points.png"
