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

from xla_options_ab import build, compiled_timer, speedups  # experiments/, the script's folder

from hipjax import bench
from hipjax.bench import timing

REGION = {"xla_cpu_copy_insertion_use_region_analysis": True}
CONCURRENCY = {"xla_cpu_enable_concurrency_optimized_scheduler": True}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--width", type=int, default=256)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--out", default="experiments/results/bench")
    args = ap.parse_args()
    plain, lagged = (build("walker_run_v1", args.width, args.steps, policy_lag=lag) for lag in (False, True))
    variants = {"plain": (plain, None), "region": (plain, REGION), "lag, default copy insertion": (lagged, None),
                "lag": (lagged, lagged.chunk_compiler_options()),
                "lag + concurrency scheduler": (lagged, {**lagged.chunk_compiler_options(), **CONCURRENCY})}
    timers = {name: compiled_timer(p, options, evaluation=False)[0] for name, (p, options) in variants.items()}
    samples = bench.interleaved(timers, args.rounds)
    record = {"command": "python " + " ".join(sys.argv), "machine": timing.machine_info(), "width": args.width,
              "K": args.steps, "rounds": args.rounds, "lag_compiler_options": lagged.chunk_compiler_options(),
              **speedups(samples, "plain", args.steps)}
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, f"policy_lag-w{args.width}.json"), "w") as f:
        json.dump(record, f, indent=1)


if __name__ == "__main__":
    main()
