"""Issue 16, item 3: a layout for several seeds other than the seed vmap, built and timed.

Under `jax.vmap` over seeds every product of the update becomes a `dot_general` batched over the
seed axis. XLA's CPU backend was measured running batched products slower than plain ones (the
issue's table; section 3). This builds the layout the issue suggests, an unrolled loop, at the level
of the products only: a Dense layer whose product (and both gradient products, through a custom
VJP) has a vmap rule of its own (`jax.custom_batching.custom_vmap`) that, where the weight is
batched, makes one plain product per seed and stacks them. Everything else in the update stays
vmapped. `--layouts` adds two more (`seeds_split.seed_update`): `unrolled`, n whole unbatched
updates side by side in one scan body, and `map`, the seeds one after the other in a `lax.map`, so
that one seed's working set is live at a time.

It first checks the seed-looped product and its two gradients against a plain product under a seed
vmap of either side or both, and that one update in every layout gives what the vmapped update and
seed 1 updated alone give (to float rounding). Then it times `algo.update` over n seeds in each
layout, beside one seed without the axis, in `--rounds` rounds whose order alternates.

    python experiments/seed_layout_ab.py [--seeds 2,8] [--layouts vmapped,looped[,unrolled,map]] [--rounds 6]
        [--steps 240] [--env walker_run_v1] [--check_only]

Writes DIR/seed_layout-<env>.json, or with --check_only DIR/seed_layout_check-<env>.json (default DIR:
experiments/results/bench/amd_epyc/seed_layout).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import datetime
import json
import os
import re
import sys
import time

import flax.linen as nn
import jax
import jax.numpy as jnp

import hipjax
from hipjax import networks, trainer
from hipjax.bench import measure, timing
from hipjax.program import Program

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import seeds_split


def _per_seed(product):
    """`product(a, b)` with a vmap rule that, where b is batched (the weight in the forward product and
    the input gradient; the input rows in the weight gradient), makes one plain product per seed; with b
    shared it is the plain product vmapped over a alone."""
    fn = jax.custom_batching.custom_vmap(product)

    @fn.def_vmap
    def rule(axis_size, in_batched, a, b):
        a_batched, b_batched = in_batched
        if not b_batched:
            return (jax.vmap(product, in_axes=(0, None))(a, b) if a_batched else product(a, b)), a_batched
        return jnp.stack([product(a[i] if a_batched else a, b[i]) for i in range(axis_size)]), True

    return fn


_forward = _per_seed(lambda x, w: x @ w)                   # x [..., K] @ w [K, M]; also g @ w.T
_weight_gradient = _per_seed(lambda g, x: x.T @ g)         # g [N, M], rows [N, K] -> rows.T @ g [K, M]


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

    def dense(features, precision="f32"):
        if precision != "f32":
            raise SystemExit(f"the seed-looped Dense is float32 only; this config asks for {precision}")
        return Dense(features)

    networks._dense = dense
    try:
        yield
    finally:
        networks._dense = original


def _max_difference(a, b) -> float:
    return max(jax.tree.leaves(jax.tree.map(lambda x, y: float(jnp.max(jnp.abs(x - y))), a, b)))


def check_product() -> dict:
    """seed_looped_matmul's output and both gradients against a plain x @ w's, under a seed vmap of x, of
    w, and of both."""
    kx, kw, kg = jax.random.split(jax.random.PRNGKey(0), 3)
    x, w, g = (jax.random.normal(k, s) for k, s in ((kx, (3, 2, 5, 7)), (kw, (3, 7, 4)), (kg, (3, 2, 5, 4))))

    def output_and_gradients(f, axes):
        def one(a, b, cotangent):
            y, back = jax.vjp(f, a, b)
            return (y, *back(cotangent))

        return jax.vmap(one, in_axes=(*axes, 0))(x if axes[0] == 0 else x[0], w if axes[1] == 0 else w[0], g)

    return {name: _max_difference(output_and_gradients(seed_looped_matmul, axes),
                                  output_and_gradients(lambda a, b: a @ b, axes))
            for name, axes in {"x": (0, None), "w": (None, 0), "both": (0, 0)}.items()}


def _batched_products(lowered_text: str) -> int:
    return len(re.findall(r"dot_general[^\n]*batching_dims", lowered_text))


def check(program: Program, n: int, layouts: list[str]) -> dict:
    """Max |difference| of every parameter after one update of n seeds in each layout against the vmap,
    and each against seed 1 updated alone; and the products batched over any axis left in the vmapped
    and looped updates' lowered programs."""
    algo = program.algo
    agents, batches = seeds_split.seed_agents_and_batches(program, n, jax.random.PRNGKey(0))
    keys, step = jax.random.split(jax.random.PRNGKey(1), n), jnp.int32(0)
    alone = jax.jit(algo.update)(*seeds_split.unstack((agents, batches, keys), n)[1], step)[0]
    out = {"seeds": n, "product_vs_plain": check_product(), "vs_vmapped": {}, "vs_seed_1_alone": {},
           "batched_products": {}}
    results = {}
    for layout in layouts:
        inner = "vmap" if layout in ("vmapped", "looped") else layout
        args = (agents, batches) if inner != "unrolled" else (seeds_split.unstack(agents, n),
                                                              seeds_split.unstack(batches, n))
        update = jax.jit(seeds_split.seed_update(algo, inner))
        with seed_looped_dense() if layout == "looped" else contextlib.nullcontext():
            if inner == "vmap":
                out["batched_products"][layout] = _batched_products(update.lower(*args, keys, step).as_text())
            result = update(*args, keys, step)
        results[layout] = jax.tree.map(lambda *x: jnp.stack(x), *result) if inner == "unrolled" else result
        out["vs_seed_1_alone"][layout] = _max_difference(jax.tree.map(lambda x: x[1], results[layout]), alone)
        out["vs_vmapped"][layout] = _max_difference(results[layout], results["vmapped"])
    return out


LAYOUTS = ("vmapped", "looped", "unrolled", "map")      # looped: the vmap with the seed-looped Dense


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--env", default="walker_run_v1")
    ap.add_argument("--seeds", default="2,8")
    ap.add_argument("--steps", type=int, default=240, help="seed-loop-steps per call: K / n loop steps of n seeds")
    ap.add_argument("--rounds", type=int, default=6)
    ap.add_argument("--layouts", default="vmapped,looped", help=f"of {','.join(LAYOUTS)}; vmapped is always timed")
    ap.add_argument("--check_only", action="store_true",
                    help="the checks only, into DIR/seed_layout_check-<env>.json; no timing")
    ap.add_argument("--out", default=os.path.join("experiments", "results", "bench", "amd_epyc", "seed_layout"))
    args = ap.parse_args(argv)
    counts = [int(s) for s in args.seeds.split(",")]
    layouts = ["vmapped", *[x for x in args.layouts.split(",") if x != "vmapped"]]
    if unknown := set(layouts) - set(LAYOUTS):
        raise SystemExit(f"unknown --layouts {sorted(unknown)}; known: {', '.join(LAYOUTS)}")
    base = hipjax.replace(hipjax.Config(), **{"env.name": args.env, "algo": "sac", "sac.encoder": "none"})
    seeds_split.check_counts(counts, args.steps, measure.schedule_period(base), least=2)
    started = datetime.datetime.now().astimezone().isoformat(timespec="seconds")
    one = trainer.build(measure.bench_config(base, args.steps))
    checks = [check(one, 3, layouts)]
    print(f"check: {json.dumps(checks[0])}", flush=True)
    record = {"command": " ".join([os.path.basename(sys.executable), *sys.argv]), "machine": timing.machine_info(),
              "started": started, "env": args.env, "checks": checks}
    if args.check_only:
        return _write(record, args.out, f"seed_layout_check-{args.env}.json")
    u = measure.updates_per_loop_step(one.config, len(one.train_members))
    timers, setup = {}, {}
    for n in counts:
        program = Program(dataclasses.replace(measure.bench_config(base, args.steps // n), seeds=n), one.family)
        key = jax.random.fold_in(jax.random.PRNGKey(0), n)
        for layout in layouts:
            t0 = time.perf_counter()
            inner = "vmap" if layout in ("vmapped", "looped") else layout
            with seed_looped_dense() if layout == "looped" else contextlib.nullcontext():
                timers[f"{n} {layout}"] = seeds_split.update_timer(program, n, args.steps // n * u, key, inner)
            setup[f"{n} {layout}"] = time.perf_counter() - t0
    timers["1 plain"] = seeds_split.update_timer(one, 1, args.steps * u, jax.random.PRNGKey(1))
    print(f"setup s: {json.dumps(setup)}", flush=True)
    rounds = []
    for r in range(args.rounds):
        names = list(timers) if r % 2 == 0 else list(timers)[::-1]
        rounds.append({name: timers[name]() for name in names})
        print(f"round {r}: {json.dumps(rounds[-1])}", flush=True)
    per_round = lambda a, b: [x[a] / x[b] for x in rounds]
    summary = {"ms_per_seed_loop_step": {name: 1e3 * timing.median([x[name] for x in rounds]) / args.steps
                                         for name in timers}}
    for n in counts:
        pairs = {"vmapped_over_plain": (f"{n} vmapped", "1 plain")}
        for layout in layouts[1:]:
            pairs[f"{layout}_over_vmapped"] = (f"{n} {layout}", f"{n} vmapped")
            pairs[f"{layout}_over_plain"] = (f"{n} {layout}", "1 plain")
        for what, (a, b) in pairs.items():
            v = per_round(a, b)
            summary[f"{n} {what}"] = {"median": timing.median(v), "min": min(v), "max": max(v), "per_round": v}
    record.update({"seed_loop_steps_per_call": args.steps, "updates_per_loop_step": u, "setup_s": setup,
                   "rounds": rounds, "summary": summary})
    for name, v in summary.items():
        print(name, json.dumps(v if name == "ms_per_seed_loop_step" else {k: v[k] for k in ("median", "min", "max")}))
    return _write(record, args.out, f"seed_layout-{args.env}.json")


def _write(record: dict, out: str, name: str) -> int:
    os.makedirs(out, exist_ok=True)
    path = os.path.join(out, name)
    with open(path, "w") as f:
        json.dump(record, f, indent=1)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
