#!/usr/bin/env bash
# Issue 16 evidence: does an option change what is learnt? SAC and HiP-BMDP on
# cartpole_swingup_v0, 3 seeds vmapped per run, one run per value of KNOB, the same loop steps,
# seeds and schedule; then `python experiments/report_parity.py $ROOT`.
#   experiments/parity.sh                                     # sac.precision: f32 against bf16
#   KNOB=sac.update_order VALUES="sequential parallel" experiments/parity.sh
# (The precision runs of experiments/results/precision_cartpole_swingup_v0 were made by this
# script under its old name, experiments/precision_parity.sh, at c295c8a.)
set -euo pipefail
cd "$(dirname "$0")/.."
ENV=${ENV:-cartpole_swingup_v0}
STEPS=${STEPS:-6000}
KNOB=${KNOB:-sac.precision}
VALUES=${VALUES:-f32 bf16}
ROOT=${ROOT:-runs/${KNOB##*.}_$ENV}
mkdir -p "$ROOT"
printf '{"knob": "%s", "values": ["%s"], "env": "%s", "command": "KNOB=%s VALUES=\\"%s\\" STEPS=%s ENV=%s experiments/parity.sh", "commit": "%s"}\n' \
  "$KNOB" "${VALUES// /\", \"}" "$ENV" "$KNOB" "$VALUES" "$STEPS" "$ENV" "$(git rev-parse --short HEAD)" > "$ROOT/parity.json"
for ALGO in ${ALGOS:-sac hipbmdp}; do
  for VALUE in $VALUES; do
    start=$(date +%s)
    .venv/bin/python -m hipjax train --env "$ENV" --algo "$ALGO" --steps "$STEPS" --seeds 3 \
      "--$KNOB" "$VALUE" --eval_every ${EVAL_EVERY:-2000} --checkpoint_every "$STEPS" \
      --chunk_steps 500 --eval_episodes 2 --out "$ROOT/$ALGO-$VALUE" --quiet
    echo "$ALGO-$VALUE wall_clock_s=$(( $(date +%s) - start ))" | tee -a "$ROOT/wall_clock.txt"
  done
done
