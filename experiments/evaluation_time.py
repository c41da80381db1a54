"""Seconds of one compiled evaluation of a 1-seed program (walker_run_v1 SAC, the CPU defaults
otherwise): `Program._evaluate` jitted, one warm-up call, then the best of 3. Run it once per
checkout to compare two versions of the program code, alternating processes:

    PYTHONPATH=<checkout> python experiments/evaluation_time.py [--env walker_run_v1] [--eval_episodes 2]
"""

from __future__ import annotations

import argparse
import time

import jax

import hipjax
from hipjax import trainer
from hipjax.bench.timing import _commit


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--env", default="walker_run_v1")
    ap.add_argument("--eval_episodes", type=int, default=2)
    args = ap.parse_args()
    cfg = hipjax.replace(hipjax.Config(), seeds=1, eval_episodes=args.eval_episodes, **{"env.name": args.env})
    program = trainer.build(cfg)
    state = jax.jit(program._init)(jax.random.PRNGKey(0))
    t0 = time.perf_counter()
    evaluate = jax.jit(program._evaluate).lower(state).compile()
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(evaluate(state))
    best = float("inf")
    for _ in range(3):
        t0 = time.perf_counter()
        jax.block_until_ready(evaluate(state))
        best = min(best, time.perf_counter() - t0)
    print(f"{hipjax.__file__} at {_commit()}: {args.env}, 1 seed, {args.eval_episodes} episode(s) per member: "
          f"compile {compile_s:.1f} s, evaluation {best:.2f} s (best of 3)")


if __name__ == "__main__":
    main()
