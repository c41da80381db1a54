"""Two XLA compiles at once, against one after the other: does the bench's compile phase use both cores?

The bench's seeds rows compile their chunks one after another (seeds 2, 4, 8 and the sweep: ~160 s of a
full bench's ~24 minutes on a Zen 1). This measures, for two of those chunks (seeds 2 and seeds 4 of
walker_run_v1 SAC without φ at the bench's K), the wall and process CPU seconds of

  - each compiled alone, one after the other;
  - both compiled at once, each in its own thread (XLA's compile releases the GIL);

in `--rounds` ABBA-ordered pairs, each compile from a fresh lowering. A lone compile's process CPU / wall
says how many cores it keeps busy; the concurrent wall, what running two at once gives.

    python experiments/parallel_compile_ab.py [--rounds 2] [--steps 1000] [--env walker_run_v1]

Writes DIR/parallel_compile-<env>.json (default DIR: experiments/results/bench/amd_epyc/parallel_compile).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from concurrent.futures import ThreadPoolExecutor

import jax

import hipjax
from hipjax import trainer
from hipjax.bench import measure, suite, timing
from hipjax.program import Program


def programs(env: str, steps: int, counts: tuple[int, ...]) -> list[tuple[str, Program, object]]:
    cfg = measure.bench_config(hipjax.replace(hipjax.Config(), **{
        "env.name": env, "algo": "sac", "sac.encoder": "none"}), steps)
    fam = trainer.build(cfg).family
    out = []
    for n in counts:
        prog = Program(dataclasses.replace(suite.runs_config(cfg, n), seeds=n), fam)
        out.append((f"seeds {n}", prog, prog.init(jax.random.PRNGKey(n))))
    return out


def compile_one(prog: Program, state) -> dict:
    """Lowers and compiles the chunk; the compile's wall seconds, and the process's CPU seconds over
    them (XLA compiles on threads of its own: the calling thread's CPU time stays near 0)."""
    lowered = prog.train_chunk.lower(state)
    c0, t0 = time.process_time(), time.perf_counter()
    lowered.compile(compiler_options=prog.chunk_compiler_options())
    return {"wall_s": time.perf_counter() - t0, "process_cpu_s": time.process_time() - c0}


def sequential(progs) -> dict:
    jax.clear_caches()          # else the same lowering compiles once per process (an in-memory cache)
    c0, t0 = time.process_time(), time.perf_counter()
    each = {name: compile_one(p, s) for name, p, s in progs}
    return {"wall_s": time.perf_counter() - t0, "process_cpu_s": time.process_time() - c0, "each": each}


def concurrent(progs) -> dict:
    jax.clear_caches()
    c0, t0 = time.process_time(), time.perf_counter()
    with ThreadPoolExecutor(len(progs)) as pool:
        futures = {name: pool.submit(compile_one, p, s) for name, p, s in progs}
        each = {name: f.result() for name, f in futures.items()}
    return {"wall_s": time.perf_counter() - t0, "process_cpu_s": time.process_time() - c0, "each": each}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--env", default="walker_run_v1")
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--out", default=os.path.join("experiments", "results", "bench", "amd_epyc", "parallel_compile"))
    args = ap.parse_args(argv)
    progs = programs(args.env, args.steps, (2, 4))
    rounds = []
    for r in range(args.rounds):
        order = [sequential, concurrent] if r % 2 == 0 else [concurrent, sequential]
        got = {}
        for how in order:
            got[how.__name__] = how(progs)
            print(f"round {r} {how.__name__}: {json.dumps(got[how.__name__])}", flush=True)
        got["concurrent_over_sequential_wall"] = got["concurrent"]["wall_s"] / got["sequential"]["wall_s"]
        rounds.append(got)
    record = {"command": " ".join([os.path.basename(sys.executable), *sys.argv]), "machine": timing.machine_info(),
              "env": args.env, "steps": args.steps, "programs": [n for n, _, _ in progs], "rounds": rounds,
              "concurrent_over_sequential_wall": [r["concurrent_over_sequential_wall"] for r in rounds]}
    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, f"parallel_compile-{args.env}.json")
    with open(path, "w") as f:
        json.dump(record, f, indent=1)
    print(f"wrote {path}: concurrent / sequential wall = {record['concurrent_over_sequential_wall']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
