"""The bench's rounds at K = 1000 and at K = 500 in the same hour: does the shorter round give ratios as steady?

`make bench` timed K = 1000 loop steps a call until e60a7d4. `--steps 500` halved every call of its rounds and took
28 minutes against 39 in the slowest hour met (section 27), but that one run's ratios spread much wider
(efficiency 0.48-1.19 against 0.95-1.03 an hour before), and one run cannot tell whether K or the hour
did it. This times the efficiency's three calls (the simulation and update ceilings at half a chunk,
`suite.ceiling_steps`, and the program's chunk) at both K, in `--rounds` rounds whose order alternates
(K = 1000 first, then 500 first), and reports each K's per-round efficiency, its median and spread, and
the program's seconds per loop step at 1000 over those at 500 (1: the same per step).

    python experiments/round_length_ab.py [--rounds 8] [--long 1000] [--short 500] [--env walker_run_v1]

Writes DIR/round_length-<env>.json (default DIR: experiments/results/bench/amd_epyc/round_length).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import jax
import numpy as np

import hipjax
from hipjax import trainer
from hipjax.bench import measure, suite, timing
from hipjax.program import Program


def _timers(program: Program, key) -> tuple[dict[str, timing.Timer], dict]:
    cfg = program.config
    k = cfg.chunk_steps
    kc = suite.ceiling_steps(k, measure.schedule_period(cfg))
    u = measure.updates_per_loop_step(cfg, len(program.train_members))
    k_sim, k_upd, k_prog = jax.random.split(key, 3)
    timers = {"simulation": measure.simulation_timer(program, kc, k_sim)}
    timers["update"], _ = measure.update_timer(program, kc * u, k_upd)
    timers["program"], compile_times = measure.program_timer(program, k_prog, with_eval_compile=False)
    return timers, {"loop_steps": k, "ceiling_steps": kc, **compile_times}


def _spread(values: list[float]) -> dict:
    v = np.asarray(values, dtype=float)
    q1, q3 = np.percentile(v, [25, 75])
    med = float(np.median(v))
    return {"median": med, "min": float(v.min()), "max": float(v.max()),
            "range_over_median": float((v.max() - v.min()) / med), "iqr_over_median": float((q3 - q1) / med)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--env", default="walker_run_v1")
    ap.add_argument("--long", type=int, default=1000)
    ap.add_argument("--short", type=int, default=500)
    ap.add_argument("--rounds", type=int, default=8)
    ap.add_argument("--out", default=os.path.join("experiments", "results", "bench", "amd_epyc", "round_length"))
    args = ap.parse_args(argv)
    base = hipjax.replace(hipjax.Config(), **{"env.name": args.env, "algo": "sac", "sac.encoder": "none"})
    long_program = trainer.build(measure.bench_config(base, args.long))
    programs = {"long": long_program,
                "short": Program(measure.bench_config(base, args.short), long_program.family)}
    key = jax.random.PRNGKey(0)
    timers, info = {}, {}
    for name, program in programs.items():
        t0 = time.perf_counter()
        timers[name], info[name] = _timers(program, key)      # the same key: the same starting states
        info[name]["setup_s"] = time.perf_counter() - t0
        print(f"{name}: {json.dumps(info[name])}", flush=True)
    rounds = []
    for r in range(args.rounds):
        order = ("long", "short") if r % 2 == 0 else ("short", "long")
        seconds = {name: {row: call() for row, call in timers[name].items()} for name in order}
        eff = {name: suite.round_efficiency(s["simulation"], s["update"], s["program"], info[name]["loop_steps"],
                                            info[name]["ceiling_steps"]) for name, s in seconds.items()}
        per_step = {name: seconds[name]["program"] / info[name]["loop_steps"] for name in order}
        rounds.append({"order": list(order), "seconds": seconds, "efficiency": eff,
                       "program_per_step_long_over_short": per_step["long"] / per_step["short"]})
        print(f"round {r}: {json.dumps(rounds[-1])}", flush=True)
    summary = {
        "efficiency": {name: {"per_round": [x["efficiency"][name] for x in rounds],
                              **_spread([x["efficiency"][name] for x in rounds])} for name in programs},
        "program_seconds": {name: _spread([x["seconds"][name]["program"] for x in rounds]) for name in programs},
        "program_per_step_long_over_short": _spread([x["program_per_step_long_over_short"] for x in rounds]),
    }
    record = {"command": " ".join([os.path.basename(sys.executable), *sys.argv]), "machine": timing.machine_info(),
              "env": args.env, "programs": info, "rounds": rounds, "summary": summary}
    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, f"round_length-{args.env}.json")
    with open(path, "w") as f:
        json.dump(record, f, indent=1)
    print(f"wrote {path}: {json.dumps(summary)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
