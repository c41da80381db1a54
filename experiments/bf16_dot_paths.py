"""Issue 16, item 1: which bf16 products XLA's CPU backend keeps in bf16, and how fast each runs.

For [128, W] x [W, W] products with bf16 inputs and float32 accumulation, each compiled under
XLA's default options and under `xla_cpu_experimental_ynn_fusion_type=LIBRARY_FUSION_TYPE_DOT`,
this prints:
- the dtype of each operand of the product's library (YNN) fusion in the optimised HLO
  (`f32` = XLA converted the bf16 inputs to float32 first);
- its GFLOP/s, timed in interleaved rounds, with float32 beside it.

It then counts, in the optimised HLO of the bf16 SAC update at the original's schedule, the
product fusions that read bf16 operands against those that read float32.

    python experiments/bf16_dot_paths.py [--width 1024] [--rounds 3]
"""

from __future__ import annotations

import argparse
import collections
import re

import jax
import jax.numpy as jnp

import hipjax
from hipjax import bench, trainer
from hipjax.bench import measure, timing
from hipjax.bench.precision import LAYOUTS, ORIGINAL_SCHEDULE, _operands

ROWS = 128
DOT_ONLY = {"xla_cpu_experimental_ynn_fusion_type": "LIBRARY_FUSION_TYPE_DOT"}
dot = lambda a, b: jax.lax.dot_general(a, b, (((1,), (0,)), ((), ())), preferred_element_type=jnp.float32)


def library_operand_dtypes(hlo: str) -> list[str]:
    """The dtypes of the operands of every library (YNN) fusion in an optimised HLO text."""
    dtypes = {m.group(1): m.group(2) for m in re.finditer(r"%(\S+) = (\w+)\[", hlo)}
    fusions = re.finditer(r"%ynn_fusion[.0-9]* = \S+ fusion\(([^)]*)\)", hlo)
    return [dtypes.get(a.strip().lstrip("%"), "?") for m in fusions for a in m.group(1).split(",")]


def product_timer(layout, width, dtype, options):
    k_x, k_w, k_g = jax.random.split(jax.random.PRNGKey(0), 3)
    x = jax.random.normal(k_x, (ROWS, width)).astype(dtype)
    w = (jax.random.normal(k_w, (width, width)) / width ** 0.5).astype(dtype)
    g = jax.random.normal(k_g, (ROWS, width)).astype(dtype)
    r = max(4, int(2e9 / (2 * ROWS * width * width)))

    def run(state):
        # Each product reads inputs perturbed by the loop index, and a weight carried through a
        # barrier: a constant weight has its transpose folded at compile time, and one that is the
        # same in every step has it hoisted out of the loop (experiments/results/README.md, Speed,
        # section 12). Before that section, w was a constant here.
        def body(carry, i):
            acc, w = carry
            shift = i.astype(dtype) * jnp.asarray(1e-3, dtype)
            out = jax.nn.relu(dot(*_operands(layout, x + shift, w, g + shift))).sum()
            return (acc + out, jax.lax.optimization_barrier(w)), None
        return jax.lax.scan(body, state, jnp.arange(r))[0]

    state = (jnp.zeros(()), w)
    compiled = jax.jit(run).lower(state).compile(compiler_options=options)
    return bench.timer(compiled, state), r * 2.0 * ROWS * width * width, compiled.as_text()


def update_operand_counts(width: int) -> collections.Counter:
    cfg = hipjax.replace(hipjax.Config(), **{"env.name": "walker_walk_v0", **ORIGINAL_SCHEDULE,
                                             "sac.hidden": (width, width), "sac.precision": "bf16"})
    program = trainer.build(measure.bench_config(cfg, 100))
    algo, fam, t = program.algo, program.family, len(program.train_members)
    agent = jax.jit(algo.init)(jax.random.PRNGKey(0))
    batch = measure.random_batch(jax.random.PRNGKey(1), measure.update_batch_shape(program.config, t), fam.obs_spec,
                                 fam.action_size, program.train_members)
    hlo = jax.jit(lambda a, b, k: algo.update(a, b, k, jnp.int32(0))).lower(agent, batch, jax.random.PRNGKey(2)) \
        .compile().as_text()
    dtypes = {m.group(1): (m.group(2), m.group(3)) for m in re.finditer(r"%(\S+) = (\w+)\[([0-9,]*)\]", hlo)}
    counts = collections.Counter()
    for m in re.finditer(r"%ynn_fusion[.0-9]* = \S+ fusion\(([^)]*)\)", hlo):
        operands = [dtypes.get(a.strip().lstrip("%")) for a in m.group(1).split(",")]
        shapes = [f"{d}[{s}]" for d, s in filter(None, operands) if s.count(",") == 1]   # the matrices
        if len(shapes) == 2:
            counts[" x ".join(shapes)] += 1
    return counts


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--width", type=int, default=1024)
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
    info = timing.machine_info()
    print(f"{info['cpu']}, {info['cores']} cores, bf16 units: {info['bf16_units']}, jaxlib {info['jaxlib']}, "
          f"commit {info['commit']}; [{ROWS}, {args.width}] x [{args.width}, {args.width}], then relu and a sum")
    timers, flops, dtypes = {}, {}, {}
    for layout in LAYOUTS:
        for dtype, options in ((jnp.float32, None), (jnp.bfloat16, None), (jnp.bfloat16, DOT_ONLY)):
            if dtype == jnp.float32 and "materialised" in layout:
                continue
            name = f"{jnp.dtype(dtype).name}{', ynn dot-only' if options else ''}: {layout}"
            timers[name], flops[name], hlo = product_timer(layout, args.width, dtype, options)
            dtypes[name] = library_operand_dtypes(hlo)
    samples = bench.interleaved(timers, args.rounds)
    print(f"\n| product | library operands | GFLOP/s (best of {args.rounds}) |\n|---|---|---:|")
    for name, v in samples.items():
        print(f"| {name} | {', '.join(dtypes[name]) or 'no library fusion'} | {flops[name] / min(v) / 1e9:.0f} |")
    print(f"\nThe bf16 SAC update's products (width {args.width}, original's schedule, an actor and target step), "
          "by operand dtypes and shapes:\n\n| operands | products |\n|---|---:|")
    for shapes, n in sorted(update_operand_counts(args.width).items(), key=lambda kv: -kv[1]):
        print(f"| {shapes} | {n} |")


if __name__ == "__main__":
    main()
