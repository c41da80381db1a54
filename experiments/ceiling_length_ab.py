"""The bench's two ceilings at K and at K / 2 loop steps: is a half-length call's cost per step the same?

The simulation and update ceilings time scans of K loop steps (K = 1000 in `make bench`): ~6 s and
~16.5 s a call on a Zen 1, in each of the bench's 5 rounds. At K / 2, scaled by 2, they would save
~1 minute of the full bench, if nothing but the per-call cost (~32 ms, section 16) depends on the
length. This times both ceilings at both lengths, from the same starting states, in `--rounds`
interleaved rounds whose order alternates (K first, then K / 2 first), and reports per round the
seconds per loop step at K over those at K / 2 (1: the same; < 1: the half-length call is dearer).

    python experiments/ceiling_length_ab.py [--rounds 6] [--steps 1000] [--env walker_run_v1]

Writes DIR/ceiling_length-<env>.json (default DIR: experiments/results/bench/amd_epyc/ceiling_length).
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import jax

import hipjax
from hipjax import trainer
from hipjax.bench import measure, timing


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--env", default="walker_run_v1")
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--rounds", type=int, default=6)
    ap.add_argument("--out", default=os.path.join("experiments", "results", "bench", "amd_epyc", "ceiling_length"))
    args = ap.parse_args(argv)
    k = args.steps
    cfg = measure.bench_config(hipjax.replace(hipjax.Config(), **{
        "env.name": args.env, "algo": "sac", "sac.encoder": "none"}), k)
    program = trainer.build(cfg)
    u = measure.updates_per_loop_step(cfg, len(program.train_members))
    key = jax.random.PRNGKey(0)
    k_sim, k_upd = jax.random.split(key)
    lengths = {"K": k, "K/2": k // 2}
    timers = {}
    for name, n in lengths.items():
        timers[f"simulation {name}"] = measure.simulation_timer(program, n, k_sim)
        timers[f"update {name}"], _ = measure.update_timer(program, n * u, k_upd)
    rounds = []
    for r in range(args.rounds):
        first, second = ("K", "K/2") if r % 2 == 0 else ("K/2", "K")
        seconds = {}
        for half in (first, second):
            for row in ("simulation", "update"):
                seconds[f"{row} {half}"] = timers[f"{row} {half}"]()
        ratios = {row: (seconds[f"{row} K"] / lengths["K"]) / (seconds[f"{row} K/2"] / lengths["K/2"])
                  for row in ("simulation", "update")}
        rounds.append({"order": [first, second], "seconds": seconds, "per_step_K_over_half": ratios})
        print(f"round {r}: {json.dumps(rounds[-1])}", flush=True)
    summary = {row: {"median": timing.median([x["per_step_K_over_half"][row] for x in rounds]),
                     "per_round": [x["per_step_K_over_half"][row] for x in rounds]}
               for row in ("simulation", "update")}
    record = {"command": " ".join([os.path.basename(sys.executable), *sys.argv]), "machine": timing.machine_info(),
              "env": args.env, "lengths": lengths, "updates_per_loop_step": u, "rounds": rounds, "summary": summary}
    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, f"ceiling_length-{args.env}.json")
    with open(path, "w") as f:
        json.dump(record, f, indent=1)
    print(f"wrote {path}: {json.dumps(summary)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
