"""Issue 16: which array the bf16 input gradient transposes, timed both ways.

The bf16 VJP (`hipjax.precision`) computes the input gradient `g @ w.T` of a layer as plain
products only. It either transposes the weight, `g @ T(w)`, or the cotangent and the product's
output, `T(w @ T(g))`, whichever has fewer elements (`transposes_the_cotangent`): at the paper's
width, 128 rows through a 1024 x 1024 layer, the weight has 4x the elements of the other two.
This script times, in interleaved rounds, each with the choice forced to the weight ("weight")
beside the default ("auto"):
- the input gradient alone, [128, W] cotangent (float32) through a [W, W] bf16 weight, at
  widths 256, 512 and 1024, with the two results' largest difference;
- the bf16 SAC update at the original's schedule (4 x 32 rows, actor and target every step), N
  updates per call, with the parameters' largest difference after them;
- the training program (`train_chunk`, one seed) at that schedule, in env-steps/s.
The script counts the W x W transposes of each compiled update and program, per variant.

    python experiments/bf16_input_gradient_ab.py [--width 1024] [--rounds 9] [--updates 20] [--no-program]
"""

from __future__ import annotations

import argparse
import contextlib
import math

import jax
import jax.numpy as jnp

import hipjax
from hipjax import bench, precision, trainer
from hipjax.bench import measure, timing
from hipjax.bench.precision import ORIGINAL_SCHEDULE

ROWS = 128
VARIANTS = ("weight", "auto")


@contextlib.contextmanager
def input_gradient(variant: str):
    """While tracing inside it, "weight" makes every bf16 input gradient transpose its weight (the
    VJP before the choice); "auto" is hipjax's default."""
    default = precision.transposes_the_cotangent
    if variant == "weight":
        precision.transposes_the_cotangent = lambda n, k, m: False
    try:
        yield
    finally:
        precision.transposes_the_cotangent = default


def transposes_of(hlo: str, elements: int) -> int:
    """How many transposes of arrays of that many elements the optimised HLO holds."""
    return measure.transposed_sizes(hlo).count(elements)


def spread(values) -> str:
    return f"{timing.median(values):.3f} ({min(values):.3f}-{max(values):.3f})"


def product_rows(rounds: int) -> None:
    print("\n## The input gradient alone: [128, W] (float32) through a [W, W] bf16 weight, 8 per call\n")
    print("| W | weight ms | auto ms | weight / auto per round: median (range) | largest difference |")
    print("|---:|---:|---:|---|---:|")
    for width in (256, 512, 1024):
        k_g, k_w = jax.random.split(jax.random.PRNGKey(width))
        g = jax.random.normal(k_g, (ROWS, width))
        w = (jax.random.normal(k_w, (width, width)) / math.sqrt(width)).astype(jnp.bfloat16)
        timers, outputs = {}, {}
        for variant in VARIANTS:
            with input_gradient(variant):
                # The operands are carried through a barrier, so XLA cannot hoist the transposes out of
                # the scan (as the bench's product rows: hipjax.bench.precision._product_timer).
                def body(carry, _):
                    acc, operands = carry
                    return (acc + precision.input_gradient(*operands).sum(),
                            jax.lax.optimization_barrier(operands)), None

                run = jax.jit(lambda state: jax.lax.scan(body, state, None, length=8)[0])
                compiled = run.lower((jnp.zeros(()), (g, w))).compile()
                outputs[variant] = jax.jit(precision.input_gradient).lower(g, w).compile()(g, w)
            timers[variant] = bench.timer(compiled, (jnp.zeros(()), (g, w)))
        ms = {v: [s / 8 * 1e3 for s in t] for v, t in timing.interleaved(timers, rounds).items()}
        ratio = [a / b for a, b in zip(ms["weight"], ms["auto"])]
        diff = float(jnp.abs(outputs["weight"] - outputs["auto"]).max())
        print(f"| {width} | {timing.median(ms['weight']):.3f} | {timing.median(ms['auto']):.3f} | {spread(ratio)} | "
              f"{diff:.2g} |", flush=True)


def config_at(width: int, steps: int):
    config = hipjax.replace(hipjax.Config(), **{"env.name": "walker_walk_v0", **ORIGINAL_SCHEDULE,
                                                "sac.hidden": (width,) * 2, "sac.precision": "bf16"})
    return measure.bench_config(config, steps)


def update_rows(width: int, n: int, rounds: int) -> None:
    print(f"\n## The bf16 SAC update at width {width}, the original's schedule, {n} updates per call\n")
    timers, agents, counts = {}, {}, {}
    for variant in VARIANTS:
        with input_gradient(variant):
            program = trainer.build(config_at(width, n))
            run, carry, batch = measure.update_scan(program, n, jax.random.PRNGKey(1))
            compiled = run.lower(carry, batch).compile()
        counts[variant] = transposes_of(compiled.as_text(), width * width)
        agents[variant] = compiled(carry, batch)[0]                      # from the same fresh agent
        _, carry, _ = measure.update_scan(program, n, jax.random.PRNGKey(1))
        timers[variant] = bench.timer(lambda c, f=compiled, b=batch: f(c, b), carry)
    ms = {v: [s / n * 1e3 for s in t] for v, t in timing.interleaved(timers, rounds).items()}
    ratio = [a / b for a, b in zip(ms["weight"], ms["auto"])]
    leaves = lambda a: jax.tree.leaves((a.critic_params, a.actor_params))
    diff = max(float(jnp.abs(x - y).max()) for x, y in zip(leaves(agents["weight"]), leaves(agents["auto"])))
    for v in VARIANTS:
        print(f"- {v}: {spread(ms[v])} ms per update; {counts[v]} transposes of {width} x {width} per update")
    print(f"- weight / auto, per round: {' '.join(f'{r:.3f}' for r in ratio)}; median {timing.median(ratio):.3f}; "
          f"above 1 in {sum(r > 1 for r in ratio)} of {len(ratio)}")
    print(f"- largest parameter difference after {n} updates from the same agent and batch: {diff:.3g}", flush=True)


def program_rows(width: int, rounds: int) -> None:
    steps = 200
    print(f"\n## The training program at width {width}, bf16, the original's schedule: {steps} loop steps per call\n")
    timers, counts = {}, {}
    for variant in VARIANTS:
        with input_gradient(variant):
            program = trainer.build(hipjax.replace(config_at(width, steps), seeds=1))
            timers[variant], _ = measure.program_timer(program, jax.random.PRNGKey(0), with_eval_compile=False)
            state = program.init(jax.random.PRNGKey(0))
            counts[variant] = transposes_of(program.train_chunk.lower(state).compile(
                compiler_options=program.chunk_compiler_options()).as_text(), width * width)
    env_steps = steps * len(program.train_members)
    rate = {v: [env_steps / s for s in t] for v, t in timing.interleaved(timers, rounds).items()}
    ratio = [b / a for a, b in zip(rate["weight"], rate["auto"])]
    for v in VARIANTS:
        print(f"- {v}: {spread(rate[v])} env-steps/s; {counts[v]} transposes of {width} x {width} per loop step")
    print(f"- auto / weight in env-steps/s, per round: {' '.join(f'{r:.3f}' for r in ratio)}; "
          f"median {timing.median(ratio):.3f}; above 1 in {sum(r > 1 for r in ratio)} of {len(ratio)}", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--width", type=int, default=1024)
    ap.add_argument("--rounds", type=int, default=9)
    ap.add_argument("--updates", type=int, default=20)
    ap.add_argument("--no-program", action="store_true", help="leave out the training program's rows")
    args = ap.parse_args()
    m = timing.machine_info()
    print(f"# python experiments/bf16_input_gradient_ab.py --width {args.width} --rounds {args.rounds} "
          f"--updates {args.updates}{' --no-program' if args.no_program else ''}")
    print(f"# {m['cpu']}, {m['cores']} cores, bf16 units: {m['bf16_units']}, jaxlib {m['jaxlib']}, "
          f"commit {m['commit']}")
    product_rows(args.rounds)
    update_rows(args.width, args.updates, args.rounds)
    if not args.no_program:
        program_rows(args.width, args.rounds)


if __name__ == "__main__":
    main()
