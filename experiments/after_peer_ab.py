"""Does the first call after a Brax epoch pay a fixed surcharge? The program at K = 1000 and K = 500 after each epoch.

Both full benches at K = 500 read a lower efficiency (0.86, 0.81) and program / Brax (1.11, 1.17) than
the four at K = 1000 (0.94-0.98; 1.21-1.25), while the same calls without Brax's epochs between them
(experiments/round_length_ab.py) read K = 500's efficiency no lower. In the bench the program's call
comes right after each Brax epoch. If that call pays a cost of fixed seconds (not per loop step), it
weighs twice as much at K = 500. This runs Brax's SAC at K = 500 loop-step epochs (the bench's peer)
and after each timed epoch times the program's chunk at K = 500 and at K = 1000, in an order that
alternates per epoch, so each length comes first (right after Brax) in half the rounds. From the
seconds per call of each length in first and in second place, the surcharge s of the first call
solves  first_K = K c + s,  second_K = K c  per length.

    python experiments/after_peer_ab.py [--rounds 6] [--long 1000] [--short 500] [--env walker_run_v1]

Writes DIR/after_peer-<env>.json (default DIR: experiments/results/bench/amd_epyc/after_peer).
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import jax
import numpy as np

import hipjax
from hipjax import trainer
from hipjax.bench import measure, peer, timing
from hipjax.program import Program


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--env", default="walker_run_v1")
    ap.add_argument("--long", type=int, default=1000)
    ap.add_argument("--short", type=int, default=500)
    ap.add_argument("--rounds", type=int, default=6)
    ap.add_argument("--out", default=os.path.join("experiments", "results", "bench", "amd_epyc", "after_peer"))
    args = ap.parse_args(argv)
    base = hipjax.replace(hipjax.Config(), **{"env.name": args.env, "algo": "sac", "sac.encoder": "none"})
    short = trainer.build(measure.bench_config(base, args.short))
    programs = {"short": short, "long": Program(measure.bench_config(base, args.long), short.family)}
    key = jax.random.PRNGKey(0)
    timers, compiles = {}, {}
    for name, program in programs.items():
        timers[name], compiles[name] = measure.program_timer(program, key, with_eval_compile=False)
        print(f"{name}: {json.dumps(compiles[name])}", flush=True)
    orders: list[tuple[str, str]] = []

    def place(i):
        """The i-th call of a round: short first in even rounds, long first in odd ones."""
        def call():
            if i == 0:
                orders.append(("short", "long") if len(orders) % 2 == 0 else ("long", "short"))
            return timers[orders[-1][i]]()
        return call

    rec = peer.peer_rates(short, args.rounds, beside={"first": place(0), "second": place(1)})
    rounds = []
    for r, (order, brax_s) in enumerate(zip(orders, rec["seconds"])):
        seconds = {order[0]: rec["beside_s"]["first"][r], order[1]: rec["beside_s"]["second"][r]}
        rounds.append({"order": list(order), "brax_s": brax_s, "seconds": seconds,
                       "per_step_ms": {n: 1e3 * s / programs[n].config.chunk_steps for n, s in seconds.items()}})
        print(f"round {r}: {json.dumps(rounds[-1])}", flush=True)
    ks = {n: p.config.chunk_steps for n, p in programs.items()}
    by_place = {n: {place_: [x["seconds"][n] for x in rounds if x["order"][i] == n]
                    for i, place_ in enumerate(("first", "second"))} for n in programs}
    med = {n: {pl: timing.median(v) for pl, v in d.items()} for n, d in by_place.items()}
    # first_K = K c + s and second_K = K c, per length: s = first - second.
    surcharge = {n: med[n]["first"] - med[n]["second"] for n in programs}
    # One c and one s for both lengths, least squares over the four medians.
    rows = [(ks[n], 1.0 if pl == "first" else 0.0, med[n][pl]) for n in programs for pl in ("first", "second")]
    a = np.array([[k, f] for k, f, _ in rows])
    c, s = np.linalg.lstsq(a, np.array([y for *_, y in rows]), rcond=None)[0]
    summary = {"median_s": med, "surcharge_s_by_length": surcharge,
               "fit": {"per_loop_step_ms": 1e3 * float(c), "first_call_surcharge_s": float(s)},
               "program_s_over_brax_s_per_step": {
                   n: [(x["seconds"][n] / ks[n]) / (x["brax_s"] / ks["short"]) for x in rounds] for n in programs}}
    record = {"command": " ".join([os.path.basename(sys.executable), *sys.argv]), "machine": timing.machine_info(),
              "env": args.env, "loop_steps": ks, "compiles": compiles, "rounds": rounds, "summary": summary,
              "brax": {k: rec[k] for k in ("seconds", "agent_steps_per_epoch", "first_epoch_walltime_s", "wall_s")}}
    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, f"after_peer-{args.env}.json")
    with open(path, "w") as f:
        json.dump(record, f, indent=1)
    print(f"wrote {path}: {json.dumps(summary)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
