"""The training chunk's compile with two checkouts' envs and hipjax, interleaved: e.g. before and
after the auto-reset stopped taking the fields a step does not read (envs/family.py,
NOT_READ_BY_A_STEP).

    git worktree add /tmp/old <commit>
    python experiments/reset_compile_ab.py --old /tmp/old [--rounds 2]

Each (side, config) runs in a fresh subprocess with that checkout first on PYTHONPATH, in the
order old, new per config and round. The configs: tests/test_program.py's TINY, imported from
the checkout's tests (cartpole, 2 seeds, width 16, at the suite's compile flags), the same on
walker_run_v1, and the cpu preset on walker_run_v1 (what `make train` compiles, XLA's defaults
and the program's own chunk options).
Prints trace+lower and compile seconds and the optimised HLO's line count.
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
program = trainer.build(cfg)
state = jax.eval_shape(program._init, jax.random.PRNGKey(0))
t0 = time.perf_counter(); lowered = jax.jit(program._train_chunk).trace(state).lower()
t1 = time.perf_counter(); compiled = lowered.compile(compiler_options=program.chunk_compiler_options())
t2 = time.perf_counter()
print(json.dumps({"trace_lower_s": round(t1 - t0, 2), "compile_s": round(t2 - t1, 2),
                  "hlo_lines": compiled.as_text().count(chr(10)), "envs": envs.__file__}))
"""

CONFIGS = ("tiny-cartpole", "tiny-walker", "cpu-walker")


def run(checkout: str, config: str) -> dict:
    env = {**os.environ, "PYTHONPATH": checkout, "JAX_PLATFORMS": "cpu"}
    env.pop("XLA_FLAGS", None)
    out = subprocess.run([sys.executable, "-c", CHILD, config], env=env, capture_output=True, text=True, cwd=checkout)
    if out.returncode != 0:
        raise SystemExit(f"{config} in {checkout} failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--old", required=True, help="a checkout (worktree) of the old side")
    p.add_argument("--new", default=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    p.add_argument("--rounds", type=int, default=2)
    args = p.parse_args()
    for r in range(1, args.rounds + 1):
        for config in CONFIGS:
            for side, checkout in (("old", args.old), ("new", args.new)):
                print(json.dumps({"round": r, "config": config, "side": side, **run(checkout, config)}), flush=True)


if __name__ == "__main__":
    main()
