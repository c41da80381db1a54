"""Where the MJX simulation row's time goes (issue 16, item 4): the four training members of a
family stepped by MJX on this CPU against C MuJoCo (`mujoco.rollout`, one thread) on the same
MjModels, and what changes when the solver or the collision pipeline is cut down.

    .venv/bin/python experiments/simulation_split.py [--env walker_run_v1] [--steps 200] [--rounds 3]

Rows, each physics steps/s over the 4 members (interleaved rounds, best call; ratios per round):
- env step: the family's step_members (action_repeat × the task's substeps of physics, the
  observation, the reward), as the bench's simulation ceiling.
- mjx.step: physics alone, vmapped over the members, random controls, in one jitted scan.
- mjx.step, 1 solver iteration: opt.iterations = ls_iterations = 1.
- mjx.step, no contacts: opt.disableflags |= CONTACT (no collision detection, no contact rows).
- C MuJoCo: mujoco.rollout on the same models and controls, one thread, and the same two cuts.
- XLA per-kernel cost: the compiled step's count of executed kernels (thunks of the optimised
  HLO's entry and loop bodies) and the time of a scan of as many trivial kernels, i.e. what the
  step would cost if every kernel did no work.
Writes experiments/results/simulation_split.{json,md}.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import re
import subprocess
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx, rollout

import envs
from hipjax.bench.measure import simulation_timer
from hipjax.bench.timing import interleaved, machine_info, median, timer
from hipjax.presets import preset
from hipjax.program import Program


def _variants(mj_model: mujoco.MjModel) -> dict[str, mujoco.MjModel]:
    out = {"as configured": mj_model}
    m = copy.copy(mj_model)
    m.opt.iterations, m.opt.ls_iterations = 1, 1
    out["1 solver iteration"] = m
    m = copy.copy(mj_model)
    m.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT
    out["no contacts"] = m
    return out


def _mjx_timer(models: list[mujoco.MjModel], steps: int, key, qpos, qvel):
    """MJX's solver loops until it converges, so its cost depends on the state: every row
    starts from the family's reset states (qpos, qvel [M, ...])."""
    stacked, axes, _ = envs.family.stack_models([mjx.put_model(m, impl="jax") for m in models])
    data = jax.vmap(lambda q, v: mjx.make_data(models[0], impl="jax").replace(qpos=q, qvel=v))(qpos, qvel)
    nu = models[0].nu

    @jax.jit
    def run(carry):
        data, key = carry
        key, sub = jax.random.split(key)

        def body(d, k):
            ctrl = jax.random.uniform(k, (len(models), nu), minval=-1.0, maxval=1.0)
            step = jax.vmap(lambda m, dd, c: mjx.step(m, dd.replace(ctrl=c)), in_axes=(axes, 0, 0))
            return step(stacked, d, ctrl), None

        data, _ = jax.lax.scan(body, data, jax.random.split(sub, steps))
        return data, key

    return timer(run, (data, key)), run, (data, key)


def _c_timer(models: list[mujoco.MjModel], steps: int, seed: int, qpos, qvel):
    rng = np.random.default_rng(seed)
    data = mujoco.MjData(models[0])
    state_size = mujoco.mj_stateSize(models[0], mujoco.mjtState.mjSTATE_FULLPHYSICS)
    initial = np.zeros((len(models), state_size))
    for i, m in enumerate(models):
        d = mujoco.MjData(m)
        d.qpos[:], d.qvel[:] = qpos[i], qvel[i]
        mujoco.mj_forward(m, d)
        mujoco.mj_getState(m, d, initial[i], mujoco.mjtState.mjSTATE_FULLPHYSICS)
    control = rng.uniform(-1, 1, (len(models), steps, models[0].nu))

    def call():
        t0 = time.perf_counter()
        rollout.rollout(models, data, initial, control)
        return time.perf_counter() - t0

    call()
    return call


TRIVIAL = {"parameter", "constant", "get-tuple-element", "tuple", "bitcast"}


def _kernels(run, arg) -> int:
    """Instructions of the optimised HLO that run as kernels of their own: those outside fused
    computations and reducers, less parameters, constants, tuples and bitcasts. (An upper bound
    on the kernels of one scan iteration: the entry's few are counted too.)"""
    text = run.lower(arg).compile().as_text()
    inlined = set(re.findall(r"(?:calls|to_apply)=(%[\w.\-]+)", text))
    count, current = 0, None
    for line in text.splitlines():
        header = re.match(r"^(?:ENTRY )?(%[\w.\-]+) .*\{$", line)
        if header:
            current = header.group(1)
            continue
        op = re.search(r" = [^ ]+ ([a-z\-]+)\(", line)
        if current and current not in inlined and op and op.group(1) not in TRIVIAL:
            count += 1
    return count


def _empty_kernels_timer(n: int, steps: int):
    """A scan whose body is n dependent trivial kernels (what n kernel launches cost)."""
    @jax.jit
    def run(x):
        def body(x, _):
            for i in range(n):
                x = jnp.sin(x + i) if i % 2 else jnp.cos(x * 1.0001)
                x = jax.lax.optimization_barrier(x)
            return x, None

        return jax.lax.scan(body, x, None, length=steps)[0]

    return timer(run, jnp.zeros((4,)))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--env", default="walker_run_v1")
    ap.add_argument("--steps", type=int, default=200, help="agent steps per timed call")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--out", default="experiments/results")
    args = ap.parse_args()
    cfg = preset("cpu", env=args.env, algo="sac")
    from hipjax import trainer

    program: Program = trainer.build(cfg)
    fam = program.family
    members = program.train_members
    repeat = fam.action_repeat * fam._task.n_substeps     # physics steps per agent step
    physics_steps = args.steps * repeat
    mj = [fam.mj_models[i] for i in members]
    key = jax.random.PRNGKey(0)
    reset = jax.jit(lambda k: fam.reset_members(program.train_model, k, members))(key)
    qpos, qvel = np.asarray(reset.env.data.qpos), np.asarray(reset.env.data.qvel)
    timers, work = {}, {}
    timers["env step (family, MJX)"] = simulation_timer(program, args.steps, key)
    work["env step (family, MJX)"] = physics_steps * len(members)
    kernel_counts = {}
    by_variant = {name: [_variants(m)[name] for m in mj] for name in _variants(mj[0])}
    for name, models in by_variant.items():
        timers[f"mjx.step, {name}"], run, arg = _mjx_timer(models, physics_steps, key, qpos, qvel)
        work[f"mjx.step, {name}"] = physics_steps * len(members)
        if name == "as configured":
            kernel_counts["mjx.step x members (HLO instructions that run as kernels, whole scan program)"] = \
                _kernels(run, arg)
        timers[f"C MuJoCo rollout, {name}"] = _c_timer(models, physics_steps, 0, qpos, qvel)
        work[f"C MuJoCo rollout, {name}"] = physics_steps * len(members)
    n_kernels = next(iter(kernel_counts.values()))
    timers["scan of as many trivial kernels"] = _empty_kernels_timer(n_kernels, physics_steps)
    samples = interleaved(timers, args.rounds)
    rates = {name: work.get(name, physics_steps) / min(s) for name, s in samples.items()}
    ratio = lambda a, b: median([x / y for x, y in zip(samples[a], samples[b])])
    m0 = mj[0]
    record = {
        "command": "python experiments/simulation_split.py " + " ".join(
            f"--{k} {v}" for k, v in vars(args).items() if k != "out"),
        "commit": subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                                 text=True).stdout.strip(),
        "machine": machine_info(), "env": args.env, "members": list(members), "agent_steps": args.steps,
        "action_repeat": repeat, "physics_steps_per_member": physics_steps,
        "options": {"timestep": m0.opt.timestep, "iterations": m0.opt.iterations, "ls_iterations": m0.opt.ls_iterations,
                    "solver": int(m0.opt.solver), "cone": int(m0.opt.cone), "nv": m0.nv, "ngeom": m0.ngeom},
        "kernels": kernel_counts, "seconds": samples, "physics_steps_per_s": rates,
        "ratios": {
            "C / MJX, as configured": ratio("mjx.step, as configured", "C MuJoCo rollout, as configured"),
            "C / MJX env step": ratio("env step (family, MJX)", "C MuJoCo rollout, as configured"),
            "MJX: as configured / 1 solver iteration": ratio("mjx.step, as configured", "mjx.step, 1 solver iteration"),
            "MJX: as configured / no contacts": ratio("mjx.step, as configured", "mjx.step, no contacts"),
            "MJX: env step / mjx.step": ratio("env step (family, MJX)", "mjx.step, as configured"),
            "trivial kernels / mjx.step (the dispatch floor's share)": ratio("scan of as many trivial kernels",
                                                                             "mjx.step, as configured"),
        }}
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "simulation_split.json"), "w") as f:
        json.dump(record, f, indent=2, default=float)
    lines = [f"# Simulation split: {args.env} ({record['commit']})", "", "```", record["command"], "```", "",
             f"{record['machine']['cpu']}, {record['machine']['cores']} cores; {len(members)} members, "
             f"{physics_steps} physics steps each per call ({args.steps} agent steps x {repeat} physics steps: "
             f"action repeat x the task's substeps); "
             f"{args.rounds} interleaved rounds; rates from the best call, ratios the median of per-round ratios. "
             f"Model options: {record['options']}.", "",
             "| call | physics steps/s (all members) |", "|---|---:|",
             *[f"| {n} | {r:,.0f} |" for n, r in rates.items() if n != "scan of as many trivial kernels"],
             f"| scan of {n_kernels} trivial kernels (per iteration) | "
             f"{physics_steps / min(samples['scan of as many trivial kernels']):,.0f} iterations/s |", "",
             "| ratio | value |", "|---|---:|", *[f"| {n} | {v:.2f} |" for n, v in record["ratios"].items()], ""]
    with open(os.path.join(args.out, "simulation_split.md"), "w") as f:
        f.write("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
