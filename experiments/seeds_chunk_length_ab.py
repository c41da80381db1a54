"""Issue 16, item 6: may the bench's seeds rows time shorter chunks, K / n loop steps at n seeds?

The bench's seeds rows compare the cost per seed-loop-step at 1, 2, 4 and 8 seeds. Timed at K
loop steps each, the 8-seed chunk takes 8x the 1-seed one, and the rows were 17.5 of the full
bench's 38 minutes (experiments/results/README.md, Speed, section 15). At K / n loop steps every
call costs about one 1-seed chunk. That is honest only if a chunk's cost is proportional to its
loop steps: no per-call cost that the shorter chunk pays more often.

Two measurements of the same n-seed program (`make bench`'s config: walker_run_v1 SAC without
phi, the bench's warm-up), each in interleaved rounds:
- long/short: chunks of K and of K / n loop steps; per round, the ms per seed-loop-step of each
  and their ratio (long over short; 1 = proportional). Each call runs for seconds to minutes, so
  the machine's drift within a round is in the ratio.
- abba (`--abba`): per round, one chunk of K loop steps and n consecutive chunks of K / n, the
  two sides in alternating order (ABBA), so both do the same work over the same wall time and
  advance their replays alike; a linear drift cancels over each pair of rounds.
- fit (`--fit 4,8,16,32`): chunks of a few loop steps, each well under a second, so a round sees
  one machine speed; per round, a least-squares line of seconds against loop steps. Its
  intercept is the per-call cost; set against the slope it says what share of a K / n chunk the
  per-call cost is.

    python experiments/seeds_chunk_length_ab.py [--seeds 8] [--steps 1000] [--rounds 3] [--out FILE]
    python experiments/seeds_chunk_length_ab.py --abba [--seeds 8] [--steps 1000] [--rounds 4] [--out FILE]
    python experiments/seeds_chunk_length_ab.py --fit 4,8,16,32 [--rounds 20] [--out FILE]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys

import jax
import numpy as np

import hipjax
from hipjax import trainer
from hipjax.bench.measure import bench_config, program_timer
from hipjax.bench.timing import _commit, interleaved, machine_info, median
from hipjax.program import Program


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--env", default="walker_run_v1")
    ap.add_argument("--seeds", type=int, default=8)
    ap.add_argument("--steps", type=int, default=1000, help="K: the long chunk; the short one is K / seeds")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--fit", default=None, help="loop steps of the short chunks of the fit, e.g. 4,8,16,32")
    ap.add_argument("--abba", action="store_true", help="n short chunks against one long, in ABBA order")
    ap.add_argument("--out", default=None,
                    help="default: experiments/results/seeds_chunk_length_{ab,abba,fit}.json")
    args = ap.parse_args()

    base = hipjax.replace(hipjax.Config(), **{"env.name": args.env, "algo": "sac", "sac.encoder": "none"})
    if args.fit:
        return fit(args, base, [int(v) for v in args.fit.split(",")])
    args.out = args.out or f"experiments/results/seeds_chunk_length_{'abba' if args.abba else 'ab'}.json"
    lengths = {"long": args.steps, "short": max(1, args.steps // args.seeds)}
    family = trainer.build(bench_config(base, lengths["short"])).family
    timers, compiles = {}, {}
    for name, k in lengths.items():
        program = Program(dataclasses.replace(bench_config(base, k), seeds=args.seeds), family)
        print(f"compiling and warming up {args.seeds} seeds x {k} loop steps ...", flush=True)
        timers[name], compiles[name] = program_timer(program, jax.random.PRNGKey(0), with_eval_compile=False)
    if args.abba:
        return abba(args, base, lengths, timers, compiles)
    samples = interleaved(timers, args.rounds)
    ms = {name: [1e3 * s / (lengths[name] * args.seeds) for s in samples[name]] for name in lengths}
    ratios = [a / b for a, b in zip(ms["long"], ms["short"])]
    record = {"command": "python " + " ".join(sys.argv), "commit": _commit(), "machine": machine_info(),
              "env": args.env, "seeds": args.seeds, "loop_steps": lengths, "rounds": args.rounds,
              "seconds": samples, "ms_per_seed_loop_step": ms, "long_over_short": ratios,
              "median_long_over_short": median(ratios), "compile": compiles}
    for r in range(args.rounds):
        print(f"round {r}: long {ms['long'][r]:.3f} ms, short {ms['short'][r]:.3f} ms per seed-loop-step, "
              f"long/short {ratios[r]:.3f}")
    print(f"median long/short: {median(ratios):.3f} (range {min(ratios):.3f}-{max(ratios):.3f})")
    save(record, args.out)


def abba(args, base, lengths: dict, timers: dict, compiles: dict) -> None:
    """Per round: one long call and `seeds` short calls in a row, long first in even rounds."""
    repeats = lengths["long"] // lengths["short"]
    samples: dict[str, list] = {"long": [], "short": []}
    for r in range(args.rounds):
        for side in (("long", "short") if r % 2 == 0 else ("short", "long")):
            samples[side].append(timers["long"]() if side == "long" else [timers["short"]() for _ in range(repeats)])
    work = {"long": lengths["long"], "short": lengths["short"] * repeats}       # loop steps per side per round
    ms = {"long": [1e3 * s / (work["long"] * args.seeds) for s in samples["long"]],
          "short": [1e3 * sum(s) / (work["short"] * args.seeds) for s in samples["short"]]}
    ratios = [a / b for a, b in zip(ms["long"], ms["short"])]
    record = {"command": "python " + " ".join(sys.argv), "commit": _commit(), "machine": machine_info(),
              "config": base.to_dict(), "env": args.env, "seeds": args.seeds, "loop_steps": lengths,
              "short_calls_per_round": repeats, "rounds": args.rounds, "order": "ABBA: long first in even rounds",
              "seconds": samples, "ms_per_seed_loop_step": ms, "long_over_short": ratios,
              "median_long_over_short": median(ratios),
              "pair_means": [(a + b) / 2 for a, b in zip(ratios[::2], ratios[1::2])], "compile": compiles}
    for r in range(args.rounds):
        print(f"round {r}: long {ms['long'][r]:.3f} ms, {repeats} x short {ms['short'][r]:.3f} ms per "
              f"seed-loop-step, long/short {ratios[r]:.3f}")
    print(f"median long/short: {median(ratios):.3f} (range {min(ratios):.3f}-{max(ratios):.3f}); "
          f"per ABBA pair: {', '.join(f'{v:.3f}' for v in record['pair_means'])}")
    save(record, args.out)


def fit(args, base, lengths: list[int]) -> None:
    family = trainer.build(bench_config(base, lengths[0])).family
    timers = {}
    for k in lengths:
        program = Program(dataclasses.replace(bench_config(base, k), seeds=args.seeds), family)
        print(f"compiling and warming up {args.seeds} seeds x {k} loop steps ...", flush=True)
        timers[k], _ = program_timer(program, jax.random.PRNGKey(0), with_eval_compile=False)
    # Ascending lengths in even rounds, descending in odd ones: a drift within a round would
    # otherwise lean the line the same way every round.
    samples = {k: [] for k in lengths}
    for r in range(args.rounds):
        for k in (lengths if r % 2 == 0 else lengths[::-1]):
            samples[k].append(timers[k]())
    lines = [np.polyfit(lengths, [samples[k][r] for k in lengths], 1) for r in range(args.rounds)]
    slope_ms = [1e3 * a for a, _ in lines]
    intercept_ms = [1e3 * b for _, b in lines]
    short = max(1, args.steps // args.seeds)
    share = [b / (b + short * a) for a, b in zip(slope_ms, intercept_ms)]
    record = {"command": "python " + " ".join(sys.argv), "commit": _commit(), "machine": machine_info(),
              "config": base.to_dict(), "env": args.env, "seeds": args.seeds, "loop_steps": lengths,
              "rounds": args.rounds, "order": "ascending in even rounds, descending in odd ones",
              "seconds": {str(k): v for k, v in samples.items()}, "slope_ms_per_loop_step": slope_ms,
              "intercept_ms_per_call": intercept_ms, "median_slope_ms": median(slope_ms),
              "median_intercept_ms": median(intercept_ms), "chunk_of_k_over_n": short,
              "per_call_share_of_that_chunk": share, "median_share": median(share)}
    print(f"per loop step (all {args.seeds} seeds): {median(slope_ms):.2f} ms (median of {args.rounds} rounds, "
          f"{min(slope_ms):.2f}-{max(slope_ms):.2f}); per call: {median(intercept_ms):.2f} ms "
          f"({min(intercept_ms):.2f}-{max(intercept_ms):.2f})")
    print(f"the per-call cost's share of a {short}-loop-step chunk: {median(share):.4f} "
          f"({min(share):.4f}-{max(share):.4f})")
    save(record, args.out or "experiments/results/seeds_chunk_length_fit.json")


def save(record: dict, path: str) -> None:
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    with open(path, "w") as f:
        json.dump(record, f, indent=1)
    print("wrote", path)


if __name__ == "__main__":
    main()
