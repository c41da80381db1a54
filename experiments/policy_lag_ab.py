"""Issue 16, item 5: the one-step policy lag and per-program XLA options, A/B in one process.

walker_run_v1 SAC, 4 training members, batch 4 x 128, no encoder φ, one seed, K loop steps per
call (all updates after a warm-up chunk). Five training chunks, compiled ahead of time:
- plain: the default program;
- region: the same, compiled with xla_cpu_copy_insertion_use_region_analysis;
- lag, default copy insertion: `policy_lag=True` compiled without options (what XLA does alone);
- lag: `policy_lag=True`, compiled with its `Program.chunk_compiler_options()` (region analysis);
- lag + concurrency scheduler: the same, plus xla_cpu_enable_concurrency_optimized_scheduler.
Timed in interleaved rounds (`hipjax.bench.interleaved`); each ratio is plain's seconds over the
variant's within a round (> 1: the variant is faster).

    python experiments/policy_lag_ab.py [--width 256] [--rounds 5] [--steps 100] [--out DIR]

Writes DIR/policy_lag-w<W>.json (default DIR: experiments/results/bench).
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import jax
import numpy as np

import hipjax
from hipjax import bench, trainer
from hipjax.bench import timing

REGION = {"xla_cpu_copy_insertion_use_region_analysis": True}
CONCURRENCY = {"xla_cpu_enable_concurrency_optimized_scheduler": True}


def chunk_timer(program, options):
    state = program.init(jax.random.PRNGKey(0))
    chunk = program.train_chunk.lower(state).compile(compiler_options=options)
    return bench.timer(lambda s: chunk(s)[0], state)     # the untimed first call holds the warm-up


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--width", type=int, default=256)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--out", default="experiments/results/bench")
    args = ap.parse_args()
    build = lambda lag: trainer.build(hipjax.replace(hipjax.Config(), **{
        "env.name": "walker_run_v1", "algo": "sac", "sac.encoder": "none", "sac.hidden": (args.width,) * 2,
        "chunk_steps": args.steps, "steps": args.steps, "eval_every": args.steps,
        "checkpoint_every": args.steps, "warmup_steps": 1, "policy_lag": lag}))
    plain, lagged = build(False), build(True)
    timers = {"plain": chunk_timer(plain, None), "region": chunk_timer(plain, REGION),
              "lag, default copy insertion": chunk_timer(lagged, None),
              "lag": chunk_timer(lagged, lagged.chunk_compiler_options()),
              "lag + concurrency scheduler": chunk_timer(lagged, {**lagged.chunk_compiler_options(), **CONCURRENCY})}
    samples = bench.interleaved(timers, args.rounds)
    record = {"command": "python " + " ".join(sys.argv), "machine": timing.machine_info(), "width": args.width,
              "K": args.steps, "rounds": args.rounds, "lag_compiler_options": lagged.chunk_compiler_options(),
              "ms_per_loop_step": {n: [1e3 * s / args.steps for s in v] for n, v in samples.items()},
              "speedup_over_plain": {n: [p / s for p, s in zip(samples["plain"], v)] for n, v in samples.items()}}
    for name, ratios in record["speedup_over_plain"].items():
        print(f"{name:<30} median {np.median(ratios):.3f} ({min(ratios):.2f}-{max(ratios):.2f}), "
              f"best {min(record['ms_per_loop_step'][name]):.2f} ms per loop step", flush=True)
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, f"policy_lag-w{args.width}.json"), "w") as f:
        json.dump(record, f, indent=1)


if __name__ == "__main__":
    main()
