"""How long the breadth test's work takes for one family: every algorithm's init, training chunk
and evaluation traced with `jax.eval_shape` (tests/test_every_family.py's config), in one process.

    python experiments/trace_time.py [--env walker_run_v1] [--seeds 1 | --grid | --batching | --tests]

Prints the seconds per algorithm and the total. The first algorithm also pays for MJX's traces
that later programs reuse.

`--tests` instead runs the breadth file's two per-family tests, as the suite runs them, on each
family of a comma-separated `--env` in turn (one process): the second of two families with the
same shapes traces no agent functions (`_parts_signature`).

`--grid` instead times the breadth test's per-family work by its parts: every algorithm's own
functions, then the program paths' whole programs. `--batching` instead traces the family's
reset of its training members twice in each of three vmap contexts (the members alone, with 2
envs per member, and under an outer vmap of 3): the reset's own trace is cached, and its
batching per context is what remains.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import jax
import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "tests"))

import envs
from hipjax.config import ALGOS
from hipjax.program import Program
from test_every_family import (
    PROGRAM_PATHS,
    _config,
    _trace_algorithm_parts,
    _trace_programs,
    test_every_algorithm_traces_on_the_family,
    test_family_resets_steps_and_auto_resets,
)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--env", default="walker_run_v1")
    ap.add_argument("--seeds", type=int, default=1, help="runs per program (the grid's 1; 2 traces the runs axis)")
    ap.add_argument("--batching", action="store_true", help="time the reset's batching per vmap context instead")
    ap.add_argument("--grid", action="store_true", help="time the breadth grid's per-family test by its parts instead")
    ap.add_argument("--tests", action="store_true", help="time the breadth file's two tests per family instead")
    args = ap.parse_args()
    if args.tests:
        return tests(args.env.split(","))
    family = envs.make(args.env)
    if args.batching:
        return batching(family)
    if args.grid:
        return grid(family)
    start = time.perf_counter()
    for algo in ALGOS:
        t0 = time.perf_counter()
        program = Program(_config(family.name, algo, args.seeds), family)
        state = jax.eval_shape(program._init, jax.random.PRNGKey(0))
        t1 = time.perf_counter()
        jax.eval_shape(program._train_chunk, state)
        t2 = time.perf_counter()
        jax.eval_shape(program._evaluate, state)
        t3 = time.perf_counter()
        print(f"{algo:<16} init {t1 - t0:.2f} s, chunk {t2 - t1:.2f} s, evaluation {t3 - t2:.2f} s", flush=True)
    print(f"total {time.perf_counter() - start:.1f} s ({args.env}, seeds {args.seeds})")


def grid(family) -> None:
    """test_every_algorithm_traces_on_the_family's work by part: every algorithm's own functions,
    then each program path's whole program, then those programs once more (what stays of a trace
    once MJX's traces and their batching are cached)."""
    timed = [(f"functions {name}", lambda name=name: _trace_algorithm_parts(family, name)) for name in ALGOS]
    for label in ("program", "program again"):
        timed += [(f"{label} {name}", lambda name=name: _trace_programs(family, 1, [name])) for name in PROGRAM_PATHS]
    for label, fn in timed:
        t0 = time.perf_counter()
        fn()
        print(f"{label:<30} {time.perf_counter() - t0:.2f} s", flush=True)


def tests(names) -> None:
    for name in names:
        family = envs.make(name)
        for test in (test_family_resets_steps_and_auto_resets, test_every_algorithm_traces_on_the_family):
            t0 = time.perf_counter()
            test(family)
            print(f"{name:<16} {test.__name__:<45} {time.perf_counter() - t0:.2f} s", flush=True)


def batching(family) -> None:
    members = (1, 2, 5, 6)           # B, C, F, G: the training members
    model, _ = family.members_model(members)
    ids = np.arange(len(members))
    contexts = {
        "members": lambda k: family.reset_members(model, k, ids),
        "members x 2 envs": lambda k: family.reset_members(model, k, ids, 2),
        "outer vmap of 3": lambda k: jax.vmap(lambda kk: family.reset_members(model, kk, ids))(jax.random.split(k, 3)),
    }
    for name, fn in contexts.items():
        seconds = []
        for _ in range(2):
            t0 = time.perf_counter()
            jax.eval_shape(lambda k, fn=fn: fn(k), jax.random.PRNGKey(0))     # a new function: no outer cache
            seconds.append(time.perf_counter() - t0)
        print(f"{name:<18} first trace {seconds[0]:.2f} s, again {seconds[1]:.2f} s", flush=True)


if __name__ == "__main__":
    main()
