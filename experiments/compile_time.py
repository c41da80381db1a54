"""How long the test suite's tiny program takes to trace, lower and compile under XLA flag sets.

The program is tests/test_program.py's TINY (cartpole_swingup_v0, 2 seeds, width 16, 20 loop
steps a chunk): its training chunk and its evaluation. XLA_FLAGS is read once per process, so
each flag set runs in a fresh subprocess, one after the other.

    python experiments/compile_time.py [--out FILE] ["FLAGS" ...]

Without FLAGS it compares XLA's defaults, its elemental emitters instead of its fusion emitters,
the suite's old flags (LLVM optimisation level 0) and the suite's flags now (both). Writes a
JSON record to --out (default: print only).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

from hipjax.bench import timing

CHILD = """
import json, os, sys, time
sys.path.insert(0, os.path.join(sys.argv[1], "tests"))
import jax
from hipjax import trainer
from test_program import TINY
program = trainer.build(TINY)
state = jax.eval_shape(program._init, jax.random.PRNGKey(0))
out = {}
for name, fn in (("chunk", program._train_chunk), ("evaluation", program._evaluate)):
    t0 = time.perf_counter(); traced = jax.jit(fn).trace(state)
    t1 = time.perf_counter(); lowered = traced.lower()
    t2 = time.perf_counter(); lowered.compile()
    t3 = time.perf_counter()
    out[name] = {"trace_s": t1 - t0, "lower_s": t2 - t1, "compile_s": t3 - t2}
print(json.dumps(out))
"""

DEFAULT_FLAG_SETS = ["", "--xla_cpu_use_fusion_emitters=false", "--xla_backend_optimization_level=0",
                     "--xla_backend_optimization_level=0 --xla_cpu_use_fusion_emitters=false"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("flag_sets", nargs="*", default=DEFAULT_FLAG_SETS)
    ap.add_argument("--out")
    args = ap.parse_args()
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    record = {"command": "python " + " ".join(sys.argv), "machine": timing.machine_info(), "runs": []}
    for flags in args.flag_sets:
        env = {**os.environ, "XLA_FLAGS": flags, "JAX_PLATFORMS": "cpu"}
        done = subprocess.run([sys.executable, "-c", CHILD, root], env=env, capture_output=True, text=True,
                              check=True)
        times = json.loads(done.stdout.strip().splitlines()[-1])
        record["runs"].append({"xla_flags": flags, **times})
        print(f"{flags or '(XLA defaults)'}:", ", ".join(
            f"{n} trace {t['trace_s']:.1f} s, lower {t['lower_s']:.1f} s, compile {t['compile_s']:.1f} s"
            for n, t in times.items()), flush=True)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(record, f, indent=1)


if __name__ == "__main__":
    main()
