"""MJX's step and forward pass through one jit per process (envs/shared_physics.py) against traced
inline in every Family, each side in a fresh subprocess, interleaved.

    python experiments/shared_physics_ab.py --measure trace [--rounds 2] [--families a,b,...]
    python experiments/shared_physics_ab.py --measure results [--families a,b,...]

`trace`: the families built one after another in one process, and per family the seconds of its
build, of the breadth grid's reset-and-step test and of its sac program's trace
(tests/test_every_family.py), as the suite's breadth files run them.
`results`: per family (fidelity="dmc"), 30 random-action steps of all eight members from a
reset, compiled as one scan, at XLA's defaults: the optimised HLO's instruction count, and the
largest difference between the two sides' outputs (every state leaf, observation and reward).
The inline side clears the shared jits, so `routed()` leaves MJX as it is, and unwraps
`fidelity.sync`.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile

import numpy as np

CHILD = r"""
import json, os, re, sys, time
import numpy as np
sys.path.insert(0, os.path.join(sys.argv[1], "tests"))
import jax
from envs import fidelity, shared_physics
if sys.argv[2] == "inline":
    shared_physics._SHARED.clear()
    fidelity.sync = fidelity.sync.__wrapped__
import envs
measure, names = sys.argv[3], sys.argv[4].split(",")
out = {}
if measure == "trace":
    import test_every_family as grid
    for name in names:
        t0 = time.perf_counter(); fam = envs.make(name)
        t1 = time.perf_counter(); grid.test_family_resets_steps_and_auto_resets(fam)
        t2 = time.perf_counter(); grid._trace_programs(fam, 1, ("sac",))
        t3 = time.perf_counter()
        out[name] = {"build_s": t1 - t0, "reset_step_test_s": t2 - t1, "sac_program_s": t3 - t2}
else:
    for name in names:
        fam = envs.make(name, fidelity="dmc")
        def run(key):
            def body(s, k):
                s = fam.step(s, jax.random.uniform(k, (8, fam.action_size), minval=-1, maxval=1))
                return s, s.reward
            return jax.lax.scan(body, fam.reset(key), jax.random.split(key, 30))
        compiled = jax.jit(run).lower(jax.random.PRNGKey(0)).compile()
        text = compiled.as_text()
        leaves = [np.asarray(x) for x in jax.tree.leaves(compiled(jax.random.PRNGKey(0)))]
        np.savez(os.path.join(sys.argv[5], f"{name}.npz"), *leaves)
        out[name] = {"instructions": len(re.findall(r"^\s*(?:ROOT )?%\S+ = ", text, re.M))}
print(json.dumps(out))
"""


def _side(root, side, measure, names, tmp):
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    done = subprocess.run([sys.executable, "-c", CHILD, root, side, measure, ",".join(names), tmp], env=env,
                          capture_output=True, text=True)
    if done.returncode:
        raise SystemExit(done.stderr[-3000:])
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--measure", choices=("trace", "results"), required=True)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--families")
    args = ap.parse_args()
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    print("python " + " ".join(sys.argv))
    if args.measure == "trace":
        names = (args.families or "walker_walk_v0,walker_run_v0,walker_stand_v0,walker_walk_v1,walker_run_v1,"
                                   "walker_stand_v1").split(",")
        for r in range(args.rounds):
            for side in ("shared", "inline") if r % 2 == 0 else ("inline", "shared"):
                times = _side(root, side, "trace", names, "")
                total = sum(sum(t.values()) for t in times.values())
                print(f"round {r} {side:7s} all {total:6.1f} s | " + "; ".join(
                    f"{n} {t['build_s']:.1f} + {t['reset_step_test_s']:.1f} + {t['sac_program_s']:.1f}"
                    for n, t in times.items()), flush=True)
        return
    names = (args.families or "cartpole_swingup_v0,walker_run_v1,cheetah_run_v0,finger_spin_v1").split(",")
    with tempfile.TemporaryDirectory() as tmp:
        dirs = {side: os.path.join(tmp, side) for side in ("shared", "inline")}
        counts = {}
        for side, directory in dirs.items():
            os.makedirs(directory)
            counts[side] = _side(root, side, "results", names, directory)
        for name in names:
            a, b = (np.load(os.path.join(dirs[s], f"{name}.npz")) for s in ("shared", "inline"))
            diffs = [float(np.max(np.abs(a[k].astype(np.float64) - b[k].astype(np.float64)))) if a[k].size else 0.0
                     for k in a.files]
            same = all(np.array_equal(a[k], b[k], equal_nan=True) for k in a.files)
            print(f"{name}: HLO instructions shared {counts['shared'][name]['instructions']}, inline "
                  f"{counts['inline'][name]['instructions']}; {len(a.files)} output leaves, largest difference "
                  f"{max(diffs):.3g}, bit for bit: {same}", flush=True)


if __name__ == "__main__":
    main()
