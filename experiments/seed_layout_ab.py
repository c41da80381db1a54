"""Issue 16, item 3: a layout for several seeds other than the seed vmap, built and timed.

Under `jax.vmap` over seeds every product of the update becomes a `dot_general` batched over the
seed axis. XLA's CPU backend was measured running batched products slower than plain ones (the
issue's table; section 3). This builds the layout the issue suggests, an unrolled loop, at the level
of the products only: a Dense layer whose product (and both gradient products, through a custom
VJP) has a vmap rule of its own (`jax.custom_batching.custom_vmap`) that, where the weight is
batched, makes one plain product per seed and stacks them. Everything else in the update stays
vmapped. It checks that one update gives what the vmapped update and each seed alone give (to
float rounding), then times `algo.update` over n seeds both ways, beside one seed without the
axis, in `--rounds` rounds whose order alternates. `--layouts` adds two more: `unrolled`, n whole
unbatched updates side by side in one scan body (`seeds_split.unrolled_update_timer`), and `map`,
the seeds one after the other in a `lax.map`, so that one seed's working set is live at a time.

    python experiments/seed_layout_ab.py [--seeds 2,8] [--layouts vmapped,looped[,unrolled,map]] [--rounds 6]
        [--steps 240] [--env walker_run_v1]

Writes DIR/seed_layout-<env>.json (default DIR: experiments/results/bench/amd_epyc/seed_layout).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import functools
import json
import os
import sys
import time

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

import hipjax
from hipjax import networks, trainer
from hipjax.bench import measure, timing
from hipjax.program import Program

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import seeds_split


def _per_seed(product):
    """`product(a, b)` with a vmap rule that, where b (the weight side) is batched, makes one plain
    product per seed; with b shared it is one plain product over all of a's rows."""
    fn = jax.custom_batching.custom_vmap(product)

    @fn.def_vmap
    def rule(axis_size, in_batched, a, b):
        a_batched, b_batched = in_batched
        if not b_batched:
            return (jax.vmap(product, in_axes=(0, None))(a, b) if a_batched else product(a, b)), a_batched
        return jnp.stack([product(a[i] if a_batched else a, b[i]) for i in range(axis_size)]), True

    return fn


_forward = _per_seed(lambda x, w: x @ w)                   # x [..., K] @ w [K, M]; also g @ w.T
_weight_gradient = _per_seed(lambda g, x: x.T @ g)         # g [N, M], rows [N, K] -> [K, M]


@jax.custom_vjp
def seed_looped_matmul(x, w):
    return _forward(x, w)


def _fwd(x, w):
    return _forward(x, w), (x, w)


def _bwd(residuals, g):
    x, w = residuals
    rows, g_rows = x.reshape(-1, x.shape[-1]), g.reshape(-1, g.shape[-1])
    return _forward(g, w.T), _weight_gradient(g_rows, rows)


seed_looped_matmul.defvjp(_fwd, _bwd)


class Dense(nn.Module):
    """nn.Dense's parameters (the same names, shapes and init) with the seed-looped product."""

    features: int

    @nn.compact
    def __call__(self, x):
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (x.shape[-1], self.features))
        bias = self.param("bias", nn.initializers.zeros, (self.features,))
        return seed_looped_matmul(x, kernel) + bias


@contextlib.contextmanager
def seed_looped_dense():
    """networks' float32 Dense replaced by the seed-looped one while tracing."""
    original = networks._dense
    networks._dense = lambda features, precision="f32": Dense(features)
    try:
        yield
    finally:
        networks._dense = original


def check(program: Program, n: int) -> dict:
    """Max |difference| of every parameter after one update of n seeds: looped against vmapped, and
    each against seed 1 updated alone."""
    algo, fam = program.algo, program.family
    shape = measure.update_batch_shape(program.config, len(program.train_members))
    keys = jax.random.split(jax.random.PRNGKey(0), n)
    agents = jax.jit(jax.vmap(algo.init))(keys)
    batches = jax.jit(jax.vmap(lambda kk: measure.random_batch(kk, shape, fam.obs_spec, fam.action_size,
                                                               program.train_members)))(keys)
    update = lambda: jax.jit(jax.vmap(algo.update, in_axes=(0, 0, 0, None)))(agents, batches, keys, jnp.int32(0))[0]
    vmapped = update()
    with seed_looped_dense():
        looped = update()
    alone = jax.jit(algo.update)(*jax.tree.map(lambda x: x[1], (agents, batches, keys)), jnp.int32(0))[0]
    diff = lambda a, b: max(jax.tree.leaves(jax.tree.map(lambda x, y: float(jnp.max(jnp.abs(x - y))), a, b)))
    seed1 = lambda a: jax.tree.map(lambda x: x[1], a)
    return {"seeds": n, "looped_vs_vmapped": diff(looped, vmapped), "looped_vs_alone": diff(seed1(looped), alone),
            "vmapped_vs_alone": diff(seed1(vmapped), alone)}


def map_update_timer(program: Program, n: int, n_updates: int, key) -> timing.Timer:
    """`seeds_split.update_timer`'s updates with the n seeds in a `lax.map` instead of a vmap."""
    cfg, fam, algo = program.config, program.family, program.algo
    t = len(program.train_members)
    shape = measure.update_batch_shape(cfg, t)
    per_loop_step = measure.updates_per_loop_step(cfg, t)
    k_agent, k_batch, k_run = jax.random.split(key, 3)
    agents = jax.jit(jax.vmap(algo.init))(jax.random.split(k_agent, n))
    batches = jax.jit(jax.vmap(lambda kk: measure.random_batch(kk, shape, fam.obs_spec, fam.action_size,
                                                               program.train_members)))(jax.random.split(k_batch, n))

    @functools.partial(jax.jit, donate_argnums=0)
    def run(carry, batches):
        agents, key = carry
        key, sub = jax.random.split(key)
        loop_steps = jnp.arange(n_updates, dtype=jnp.int32) // per_loop_step

        def body(agents, xs):
            keys, step = xs
            return jax.lax.map(lambda abk: algo.update(*abk, step)[0], (agents, batches, keys)), None

        agents, _ = jax.lax.scan(body, agents, (jax.random.split(sub, (n_updates, n)), loop_steps))
        return agents, key

    return timing.timer(lambda c: run(c, batches), (agents, k_run))


LAYOUTS = {"vmapped": seeds_split.update_timer, "looped": seeds_split.update_timer,
           "unrolled": seeds_split.unrolled_update_timer, "map": map_update_timer}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--env", default="walker_run_v1")
    ap.add_argument("--seeds", default="2,8")
    ap.add_argument("--steps", type=int, default=240, help="seed-loop-steps per call: K / n loop steps of n seeds")
    ap.add_argument("--rounds", type=int, default=6)
    ap.add_argument("--layouts", default="vmapped,looped", help=f"of {','.join(LAYOUTS)}; vmapped is always timed")
    ap.add_argument("--out", default=os.path.join("experiments", "results", "bench", "amd_epyc", "seed_layout"))
    args = ap.parse_args(argv)
    counts = [int(s) for s in args.seeds.split(",")]
    layouts = ["vmapped", *[x for x in args.layouts.split(",") if x != "vmapped"]]
    if unknown := set(layouts) - set(LAYOUTS):
        raise SystemExit(f"unknown --layouts {sorted(unknown)}; known: {', '.join(LAYOUTS)}")
    base = hipjax.replace(hipjax.Config(), **{"env.name": args.env, "algo": "sac", "sac.encoder": "none"})
    one = trainer.build(measure.bench_config(base, args.steps))
    checks = [check(one, 3)]
    print(f"check: {json.dumps(checks[0])}", flush=True)
    u = measure.updates_per_loop_step(one.config, len(one.train_members))
    timers, setup = {}, {}
    for n in counts:
        program = Program(dataclasses.replace(measure.bench_config(base, args.steps // n), seeds=n), one.family)
        key = jax.random.fold_in(jax.random.PRNGKey(0), n)
        for layout in layouts:
            t0 = time.perf_counter()
            with seed_looped_dense() if layout == "looped" else contextlib.nullcontext():
                timers[f"{n} {layout}"] = LAYOUTS[layout](program, n, args.steps // n * u, key)
            setup[f"{n} {layout}"] = time.perf_counter() - t0
    timers["1 plain"] = measure.update_timer(one, args.steps * u, jax.random.PRNGKey(1))[0]
    print(f"setup s: {json.dumps(setup)}", flush=True)
    rounds = []
    for r in range(args.rounds):
        names = list(timers) if r % 2 == 0 else list(timers)[::-1]
        rounds.append({name: timers[name]() for name in names})
        print(f"round {r}: {json.dumps(rounds[-1])}", flush=True)
    per_round = lambda a, b: [x[a] / x[b] for x in rounds]
    summary = {"ms_per_seed_loop_step": {name: 1e3 * float(np.median([x[name] for x in rounds])) / args.steps
                                         for name in timers}}
    for n in counts:
        pairs = {"vmapped_over_plain": (f"{n} vmapped", "1 plain")}
        for layout in layouts[1:]:
            pairs[f"{layout}_over_vmapped"] = (f"{n} {layout}", f"{n} vmapped")
            pairs[f"{layout}_over_plain"] = (f"{n} {layout}", "1 plain")
        for what, (a, b) in pairs.items():
            v = per_round(a, b)
            summary[f"{n} {what}"] = {"median": float(np.median(v)), "min": min(v), "max": max(v), "per_round": v}
    record = {"command": " ".join([os.path.basename(sys.executable), *sys.argv]), "machine": timing.machine_info(),
              "env": args.env, "seed_loop_steps_per_call": args.steps, "updates_per_loop_step": u,
              "checks": checks, "setup_s": setup, "rounds": rounds, "summary": summary}
    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, f"seed_layout-{args.env}.json")
    with open(path, "w") as f:
        json.dump(record, f, indent=1)
    print(f"wrote {path}")
    for name, v in summary.items():
        print(name, json.dumps(v if name == "ms_per_seed_loop_step" else {k: v[k] for k in ("median", "min", "max")}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
