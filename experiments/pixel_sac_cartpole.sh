#!/usr/bin/env bash
# Learning evidence for issue 14: SAC on 64x64 pixels (the CPU default size) and on state, on
# cartpole_swingup_v0 (training members B,C,F,G), the same loop steps, batch and schedule.
# About an hour for the pixel run on the 2-core CPU; minutes for the state run.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-runs}
COMMON="--env cartpole_swingup_v0 --algo sac --batch_size 32 --steps 2500 --chunk_steps 500 --eval_every 500 \
  --checkpoint_every 500 --seeds 1"
.venv/bin/python -m hipjax train $COMMON --obs pixels --out "$OUT/pixel_sac_cartpole"
.venv/bin/python -m hipjax train $COMMON --obs state --out "$OUT/state_sac_cartpole"
.venv/bin/python experiments/report_pixels.py "$OUT/pixel_sac_cartpole" "$OUT/state_sac_cartpole" \
  --out experiments/results/pixel_sac_cartpole
