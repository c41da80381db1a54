"""Issue 16: why the bench's per-seed cost stops falling after 2-4 seeds, by op class.

`make bench`'s seeds rows train 1, 2, 4 and 8 seeds at once and report seconds per seed. Since
section 15 that cost falls from 1 to 2 or 4 seeds and is then flat or rising, so the target "per-seed
cost falls with seeds" misses. This asks whether the program or its parts stop gaining: for each seed
count n it times the program's chunk at n seeds beside its two ceilings at n seeds (the training
members' simulation with random actions, and `algo.update` on a random batch, each alone in one jitted
scan and vmapped over n seeds as the program vmaps them; one seed without the axis, as the program
runs it). All at the same seed-loop-steps per call (K / n loop steps of n seeds), in `--rounds` rounds
whose order of n alternates (up, then down). Reported per seed-loop-step: each class's median ms, and
the efficiency at n seeds, (simulation + update) / program, per round. A ceiling flat in n means the
machine, not the program, sets the floor there. `--unrolled` adds a row: the n seeds' updates unrolled
in one scan body, each seed's agent a carry of its own, so that every product is a plain dot (the layout
the issue suggests trying against the seed vmap).

    python experiments/seeds_split.py [--rounds 4] [--steps 480] [--seeds 1,2,4,8] [--unrolled] [--env walker_run_v1]

Writes DIR/seeds_split-<env>.json (default DIR: experiments/results/bench/amd_epyc/seeds_split).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

import hipjax
from hipjax import trainer
from hipjax.bench import measure, timing
from hipjax.program import Program


def simulation_timer(program: Program, n: int, k: int, key) -> timing.Timer:
    """k steps of the training members of n seeds, random actions, vmapped over the seeds as the
    program's iteration is (n = 1: no seed axis, `measure.simulation_timer`)."""
    if n == 1:
        return measure.simulation_timer(program, k, key)
    fam, model, members = program.family, program.train_model, program.train_members
    t = len(members)
    k_reset, k_run = jax.random.split(key)
    reset = jax.vmap(lambda kk: fam.reset_members(model, kk, members, derived=False))
    state = jax.jit(reset)(jax.random.split(k_reset, n))
    step = jax.vmap(lambda s, kk: fam.step_members(
        model, s, jax.random.uniform(kk, (t, fam.action_size), minval=-1.0, maxval=1.0)))

    @jax.jit
    def run(carry):
        state, key = carry
        key, sub = jax.random.split(key)
        keys = jax.random.split(sub, (k, n))
        state, _ = jax.lax.scan(lambda s, kk: (step(s, kk), None), state, keys)
        return state, key

    return timing.timer(run, (state, k_run))


def update_timer(program: Program, n: int, n_updates: int, key) -> timing.Timer:
    """n_updates of `algo.update` on a random batch, vmapped over n seeds' agents and batches (n = 1:
    no seed axis, `measure.update_timer`)."""
    if n == 1:
        return measure.update_timer(program, n_updates, key)[0]
    cfg, fam, algo = program.config, program.family, program.algo
    t = len(program.train_members)
    shape = measure.update_batch_shape(cfg, t)
    per_loop_step = measure.updates_per_loop_step(cfg, t)
    k_agent, k_batch, k_run = jax.random.split(key, 3)
    agents = jax.jit(jax.vmap(algo.init))(jax.random.split(k_agent, n))
    batches = jax.jit(jax.vmap(lambda kk: measure.random_batch(kk, shape, fam.obs_spec, fam.action_size,
                                                               program.train_members)))(jax.random.split(k_batch, n))
    update = jax.vmap(algo.update, in_axes=(0, 0, 0, None))

    @functools.partial(jax.jit, donate_argnums=0)
    def run(carry, batches):
        agents, key = carry
        key, sub = jax.random.split(key)
        loop_steps = jnp.arange(n_updates, dtype=jnp.int32) // per_loop_step
        agents, _ = jax.lax.scan(lambda a, xs: (update(a, batches, *xs)[0], None), agents,
                                 (jax.random.split(sub, (n_updates, n)), loop_steps))
        return agents, key

    return timing.timer(lambda c: run(c, batches), (agents, k_run))


def unrolled_update_timer(program: Program, n: int, n_updates: int, key) -> timing.Timer:
    """The same n seeds' updates as `update_timer`, but unrolled: n unbatched updates side by side
    in one scan body, each seed's agent a carry of its own (no seed axis anywhere, so every product
    is a plain dot, as with one seed)."""
    cfg, fam, algo = program.config, program.family, program.algo
    t = len(program.train_members)
    shape = measure.update_batch_shape(cfg, t)
    per_loop_step = measure.updates_per_loop_step(cfg, t)
    k_agent, k_batch, k_run = jax.random.split(key, 3)
    agents = tuple(jax.jit(algo.init)(kk) for kk in jax.random.split(k_agent, n))
    draw = jax.jit(lambda kk: measure.random_batch(kk, shape, fam.obs_spec, fam.action_size, program.train_members))
    batches = tuple(draw(kk) for kk in jax.random.split(k_batch, n))

    @functools.partial(jax.jit, donate_argnums=0)
    def run(carry, batches):
        agents, key = carry
        key, sub = jax.random.split(key)
        loop_steps = jnp.arange(n_updates, dtype=jnp.int32) // per_loop_step

        def body(agents, xs):
            keys, step = xs
            return tuple(algo.update(a, b, keys[i], step)[0] for i, (a, b) in enumerate(zip(agents, batches))), None

        agents, _ = jax.lax.scan(body, agents, (jax.random.split(sub, (n_updates, n)), loop_steps))
        return agents, key

    return timing.timer(lambda c: run(c, batches), (agents, k_run))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--env", default="walker_run_v1")
    ap.add_argument("--steps", type=int, default=480, help="seed-loop-steps per call: K / n loop steps of n seeds")
    ap.add_argument("--seeds", default="1,2,4,8")
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--unrolled", action="store_true",
                    help="also time the n seeds' updates unrolled (no seed axis) beside the vmapped ones")
    ap.add_argument("--out", default=os.path.join("experiments", "results", "bench", "amd_epyc", "seeds_split"))
    args = ap.parse_args(argv)
    counts = [int(s) for s in args.seeds.split(",")]
    base = hipjax.replace(hipjax.Config(), **{"env.name": args.env, "algo": "sac", "sac.encoder": "none"})
    period = measure.schedule_period(base)
    for n in counts:
        if args.steps % n or (args.steps // n) % period:
            raise SystemExit(f"--steps {args.steps} / {n} seeds must be a whole number of {period}-step periods")
    first = None
    timers, info = {}, {}
    key = jax.random.PRNGKey(0)
    for n in counts:
        k = args.steps // n
        cfg = dataclasses.replace(measure.bench_config(base, k), seeds=n)
        program = trainer.build(cfg) if first is None else Program(cfg, first.family)
        first = first or program
        u = measure.updates_per_loop_step(cfg, len(program.train_members))
        k_sim, k_upd, k_prog = jax.random.split(jax.random.fold_in(key, n), 3)
        t0 = time.perf_counter()
        row = {"simulation": simulation_timer(program, n, k, k_sim)}
        t1 = time.perf_counter()
        row["update"] = update_timer(program, n, k * u, k_upd)
        if args.unrolled and n > 1:
            row["update_unrolled"] = unrolled_update_timer(program, n, k * u, k_upd)
        t2 = time.perf_counter()
        row["program"], compile_times = measure.program_timer(program, k_prog, with_eval_compile=False)
        timers[n] = row
        info[n] = {"loop_steps": k, "seed_loop_steps": k * n, "simulation_setup_s": t1 - t0,
                   "update_setup_s": t2 - t1, "program_setup_s": time.perf_counter() - t2, **compile_times}
        print(f"seeds {n}: {json.dumps(info[n])}", flush=True)
    rounds = []
    for r in range(args.rounds):
        order = counts if r % 2 == 0 else counts[::-1]
        seconds = {n: {row: call() for row, call in timers[n].items()} for n in order}
        rounds.append({"order": order, "seconds": {str(n): s for n, s in seconds.items()}})
        print(f"round {r}: {json.dumps(rounds[-1])}", flush=True)
    summary = {}
    for n in counts:
        per = {row: [x["seconds"][str(n)][row] for x in rounds] for row in ("simulation", "update", "program")}
        eff = [(s + u) / p for s, u, p in zip(per["simulation"], per["update"], per["program"])]
        ms = lambda v: 1e3 * float(np.median(v)) / args.steps
        if "update_unrolled" in timers[n]:
            unrolled = [x["seconds"][str(n)]["update_unrolled"] for x in rounds]
            summary[str(n)] = {"update_unrolled_ms_per_seed_step": ms(unrolled),
                               "update_unrolled_over_vmapped": [a / b for a, b in zip(unrolled, per["update"])]}
        summary[str(n)] = {**summary.get(str(n), {}), **{f"{row}_ms_per_seed_step": ms(v) for row, v in per.items()},
                           "glue_ms_per_seed_step": ms(per["program"]) - ms(per["simulation"]) - ms(per["update"]),
                           "efficiency_median": float(np.median(eff)), "efficiency_per_round": eff}
    record = {"command": " ".join([os.path.basename(sys.executable), *sys.argv]), "machine": timing.machine_info(),
              "env": args.env, "seed_loop_steps_per_call": args.steps, "programs": {str(n): v for n, v in info.items()},
              "rounds": rounds, "summary": summary}
    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, f"seeds_split-{args.env}.json")
    with open(path, "w") as f:
        json.dump(record, f, indent=1)
    print(f"wrote {path}")
    for n, s in summary.items():
        print(f"seeds {n}: " + ", ".join(f"{k} {v:.3f}" for k, v in s.items() if not isinstance(v, list)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
