#!/usr/bin/env bash
# Learning evidence for issue 3: SAC (state) on cartpole_swingup_v0, training members B,C,F,G.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-runs/sac_cartpole}
/usr/bin/time -v .venv/bin/python -m hipjax train --env cartpole_swingup_v0 --algo sac --steps 60000 \
  --seeds 2 --eval_every 5000 --checkpoint_every 10000 --eval_episodes 2 --out "$OUT" --quiet
