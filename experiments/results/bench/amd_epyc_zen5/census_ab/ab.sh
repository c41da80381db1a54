#!/bin/bash
# A (c7f0bf8), B (c4681d5), A, B: --quick under the census, one after the other, each timed with its imports.
export MUJOCO_GL=egl
run() {  # name dir out
  cd $2 && echo "== $1 start $(date -u +%H:%M:%S)"
  /usr/bin/time -f "$1 wall %e s" env PYTHONPATH=$2 /work/main/.venv/bin/python -u experiments/bench_census.py --out $3 > /tmp/s35/$1.log 2>&1
  tail -1 /tmp/s35/$1.log; echo "== $1 end $(date -u +%H:%M:%S)"
}
run A1 /tmp/s35/old /tmp/s35/census-A1
run B1 /work/main /tmp/s35/census-B1
run A2 /tmp/s35/old /tmp/s35/census-A2
run B2 /work/main /tmp/s35/census-B2
