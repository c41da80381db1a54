"""The reset's share of a program's compile with two checkouts' envs and hipjax, interleaved.

`--measure chunk` (the default): the training chunk's trace, lowering and compile, e.g. before
and after the auto-reset stopped taking the fields a step does not read (envs/family.py,
NOT_READ_BY_A_STEP). `--measure init`: the program's start-up, i.e. the family's build, the first
traces of the init, the chunk and the evaluation, and the init's compile, e.g. before and after
the build traced one member's reset through the jitted function the resets reuse and the init
left those fields out (`reset_members(derived=False)`).

    git worktree add /tmp/old <commit>
    python experiments/reset_compile_ab.py --old /tmp/old [--rounds 2] [--measure init]

Each (side, config) runs in a fresh subprocess with that checkout first on PYTHONPATH, in the
order old, new per config and round. The configs: tests/test_program.py's TINY, imported from
the checkout's tests (cartpole, 2 seeds, width 16, at the suite's compile flags), the same on
walker_run_v1, and the cpu preset on walker_run_v1 (what `make train` compiles, XLA's defaults
and the program's own chunk options).
Prints seconds and the optimised HLO's line count.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

CHILD = """
import json, os, sys, time
tiny = sys.argv[1].startswith("tiny")
if tiny:
    os.environ["XLA_FLAGS"] = "--xla_backend_optimization_level=0 --xla_cpu_use_fusion_emitters=false"
import jax
import envs, hipjax
from hipjax import trainer
if tiny:
    sys.path.insert(0, os.path.join(os.getcwd(), "tests"))
    from test_program import TINY
    env = "cartpole_swingup_v0" if sys.argv[1] == "tiny-cartpole" else "walker_run_v1"
    cfg = hipjax.replace(TINY, **{"env.name": env})
else:
    cfg = hipjax.Config.preset("cpu", **{"env.name": "walker_run_v1"})
key = jax.random.PRNGKey(0)
r = lambda x: round(x, 2)
if sys.argv[2] == "chunk":
    program = trainer.build(cfg)
    state = jax.eval_shape(program._init, key)
    t0 = time.perf_counter(); lowered = jax.jit(program._train_chunk).trace(state).lower()
    t1 = time.perf_counter(); compiled = lowered.compile(compiler_options=program.chunk_compiler_options())
    t2 = time.perf_counter()
    times = {"trace_lower_s": r(t1 - t0), "compile_s": r(t2 - t1)}
else:
    t0 = time.perf_counter(); program = trainer.build(cfg)
    t1 = time.perf_counter(); state = jax.eval_shape(program._init, key)
    t2 = time.perf_counter(); jax.eval_shape(program._train_chunk, state)
    t3 = time.perf_counter(); jax.eval_shape(program._evaluate, state)
    t4 = time.perf_counter(); lowered = jax.jit(program._init).lower(key)
    t5 = time.perf_counter(); compiled = lowered.compile()
    t6 = time.perf_counter()
    times = {"build_s": r(t1 - t0), "trace_init_s": r(t2 - t1), "trace_chunk_s": r(t3 - t2),
             "trace_evaluate_s": r(t4 - t3), "build_and_traces_s": r(t4 - t0), "init_compile_s": r(t6 - t5)}
print(json.dumps({**times, "hlo_lines": compiled.as_text().count(chr(10)), "envs": envs.__file__}))
"""

CONFIGS = ("tiny-cartpole", "tiny-walker", "cpu-walker")


def run(checkout: str, config: str, measure: str) -> dict:
    env = {**os.environ, "PYTHONPATH": checkout, "JAX_PLATFORMS": "cpu"}
    env.pop("XLA_FLAGS", None)
    out = subprocess.run([sys.executable, "-c", CHILD, config, measure], env=env, capture_output=True, text=True,
                         cwd=checkout)
    if out.returncode != 0:
        raise SystemExit(f"{config} in {checkout} failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--old", required=True, help="a checkout (worktree) of the old side")
    p.add_argument("--new", default=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--measure", choices=("chunk", "init"), default="chunk")
    args = p.parse_args()
    for r in range(1, args.rounds + 1):
        for config in CONFIGS:
            for side, checkout in (("old", args.old), ("new", args.new)):
                row = run(checkout, config, args.measure)
                print(json.dumps({"round": r, "config": config, "side": side, **row}), flush=True)


if __name__ == "__main__":
    main()
