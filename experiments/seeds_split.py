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
machine, not the program, sets the floor there. The update timers' other seed layouts are timed by
`seed_layout_ab.py`.

    python experiments/seeds_split.py [--rounds 4] [--steps 480] [--seeds 1,2,4,8] [--env walker_run_v1]

Writes DIR/seeds_split-<env>.json (default DIR: experiments/results/bench/amd_epyc/seeds_split).
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import functools
import json
import os
import sys
import time

import jax
import jax.numpy as jnp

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


def seed_agents_and_batches(program: Program, n: int, key):
    """n fresh agents and n random update batches of the program's shape, each stacked on a seed axis."""
    cfg, fam, algo = program.config, program.family, program.algo
    shape = measure.update_batch_shape(cfg, len(program.train_members))
    if algo.random_batch is not None:
        raise SystemExit(f"{cfg.algo}'s update reads more than the RL batch; these timers build the RL batch only")
    k_agent, k_batch = jax.random.split(key)
    agents = jax.jit(jax.vmap(algo.init))(jax.random.split(k_agent, n))
    batches = jax.jit(jax.vmap(lambda kk: measure.random_batch(kk, shape, fam.obs_spec, fam.action_size,
                                                               program.train_members)))(jax.random.split(k_batch, n))
    return agents, batches


def seed_update(algo, layout: str):
    """One update of n seeds' agents on their batches, `update(agents, batches, keys [n], step)`, in a
    layout: `vmap` (as the program runs them), `map` (the seeds one after the other in a `lax.map`) or
    `unrolled` (n unbatched updates side by side; agents and batches are then tuples of n)."""
    if layout == "vmap":
        return lambda agents, batches, keys, step: jax.vmap(algo.update, in_axes=(0, 0, 0, None))(
            agents, batches, keys, step)[0]
    if layout == "map":
        return lambda agents, batches, keys, step: jax.lax.map(
            lambda abk: algo.update(*abk, step)[0], (agents, batches, keys))
    if layout == "unrolled":
        return lambda agents, batches, keys, step: tuple(
            algo.update(a, b, keys[i], step)[0] for i, (a, b) in enumerate(zip(agents, batches)))
    raise ValueError(f"unknown layout {layout!r}")


def unstack(tree, n: int) -> tuple:
    return tuple(jax.tree.map(lambda x: x[i], tree) for i in range(n))


def update_timer(program: Program, n: int, n_updates: int, key, layout: str = "vmap") -> timing.Timer:
    """n_updates of n seeds' `algo.update` on random batches in one jitted scan, in `seed_update`'s
    layout (n = 1: one agent without the seed axis, `measure.update_scan`, as the program runs one seed).
    Every layout starts from the same agents and batches for the same key."""
    if n == 1:
        run, carry, batch = measure.update_scan(program, n_updates, key)
        return timing.timer(lambda c: run(c, batch), carry)
    cfg, algo = program.config, program.algo
    per_loop_step = measure.updates_per_loop_step(cfg, len(program.train_members))
    k_init, k_run = jax.random.split(key)
    agents, batches = seed_agents_and_batches(program, n, k_init)
    if layout == "unrolled":
        agents, batches = unstack(agents, n), unstack(batches, n)
    update = seed_update(algo, layout)

    @functools.partial(jax.jit, donate_argnums=0)
    def run(carry, batches):
        agents, key = carry
        key, sub = jax.random.split(key)
        # The program's loop steps: per_loop_step updates at each, as in measure.update_scan.
        loop_steps = jnp.arange(n_updates, dtype=jnp.int32) // per_loop_step
        agents, _ = jax.lax.scan(lambda a, xs: (update(a, batches, *xs), None), agents,
                                 (jax.random.split(sub, (n_updates, n)), loop_steps))
        return agents, key

    return timing.timer(lambda c: run(c, batches), (agents, k_run))


def check_counts(counts: list[int], steps: int, period: int, least: int = 1) -> None:
    """Seed counts that are distinct, >= least, and split `steps` into whole actor/target periods."""
    if len(set(counts)) != len(counts) or min(counts) < least:
        raise SystemExit(f"--seeds must be distinct counts >= {least}, got {counts}")
    for n in counts:
        if steps % n or (steps // n) % period:
            raise SystemExit(f"--steps {steps} / {n} seeds must be a whole number of {period}-step periods")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--env", default="walker_run_v1")
    ap.add_argument("--steps", type=int, default=480, help="seed-loop-steps per call: K / n loop steps of n seeds")
    ap.add_argument("--seeds", default="1,2,4,8")
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--out", default=os.path.join("experiments", "results", "bench", "amd_epyc", "seeds_split"))
    args = ap.parse_args(argv)
    counts = [int(s) for s in args.seeds.split(",")]
    base = hipjax.replace(hipjax.Config(), **{"env.name": args.env, "algo": "sac", "sac.encoder": "none"})
    period = measure.schedule_period(base)
    check_counts(counts, args.steps, period)
    started = datetime.datetime.now().astimezone().isoformat(timespec="seconds")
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
        glue = [p - s - u for s, u, p in zip(per["simulation"], per["update"], per["program"])]
        ms = lambda v: 1e3 * timing.median(v) / args.steps
        summary[str(n)] = {**{f"{row}_ms_per_seed_step": ms(v) for row, v in per.items()},
                           "glue_ms_per_seed_step": ms(glue), "efficiency_median": timing.median(eff),
                           "efficiency_per_round": eff}
        if n != counts[0]:      # per seed over the fewest seeds', round by round
            fewest = {row: [x["seconds"][str(counts[0])][row] for x in rounds] for row in per}
            summary[str(n)].update({f"{row}_over_{counts[0]}_seeds_per_round": [a / b for a, b in zip(v, fewest[row])]
                                    for row, v in per.items()})
    record = {"command": " ".join([os.path.basename(sys.executable), *sys.argv]), "machine": timing.machine_info(),
              "started": started, "env": args.env, "seed_loop_steps_per_call": args.steps,
              "programs": {str(n): v for n, v in info.items()}, "rounds": rounds, "summary": summary}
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
