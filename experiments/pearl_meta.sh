#!/usr/bin/env bash
# Evidence for issue 15: pearl vs pearl_hipbmdp (meta-RL, state) on cartpole_swingup_v0 and
# walker_walk_v1, 3 seeds vmapped per run, all four runs side by side on the 2-core CPU.
# PEARL's hyper-parameters (the preset's) except batch_size 64 per member (PEARL: 256) and the
# action repeat, to fit about an hour per run here. The thresholds were fixed before the runs.
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=${ROOT:-runs/pearl_meta}
COMMON="--seeds 3 --batch_size 64 --chunk_steps 1000 --eval_episodes 2 --quiet"
run() {  # family algo steps action_repeat threshold eval_every
  .venv/bin/python -m hipjax train --env "$1" --algo "$2" --steps "$3" --env.action_repeat "$4" \
    --pearl.threshold "$5" --eval_every "$6" --checkpoint_every "$6" $COMMON --out "$ROOT/$1-$2" \
    > "$ROOT/$1-$2.log" 2>&1
}
mkdir -p "$ROOT"
for algo in pearl pearl_hipbmdp; do
  run cartpole_swingup_v0 "$algo" ${CARTPOLE_STEPS:-16000} 8 300 2000 &
  run walker_walk_v1 "$algo" ${WALKER_STEPS:-10000} 4 200 2000 &
done
wait
