"""Issue 16: which side the bf16 weight gradient of a dense layer transposes, timed both ways.

`hipjax.precision.weight_gradient` computes `x.T @ g` as `T(x) @ g` or as `T(T(g) @ x)`, whichever
transposes fewer elements (`weight_gradient_transposes_the_cotangent`). In a wide SAC network only
the output layers (1 to 12 outputs) take the second form. This script times the bf16 SAC update
at the original's schedule (4 x 32 rows, actor and target every step) with the choice forced to x
("x side", the VJP before) beside the default ("auto"), in interleaved rounds, and prints the
transposed elements per compiled update and the parameters' largest difference after N updates.

    python experiments/bf16_weight_gradient_ab.py [--width 1024] [--rounds 7] [--updates 20]
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
from bf16_input_gradient_ab import config_at, spread  # this script's directory is on the path

from hipjax import bench, precision, trainer
from hipjax.bench import measure, timing

VARIANTS = ("x side", "auto")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--width", type=int, default=1024)
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--updates", type=int, default=20)
    args = ap.parse_args()
    n = args.updates
    timers, agents, transposed = {}, {}, {}
    default = precision.weight_gradient_transposes_the_cotangent
    try:
        for variant in VARIANTS:
            precision.weight_gradient_transposes_the_cotangent = default if variant == "auto" else (lambda *_: False)
            program = trainer.build(config_at(args.width, n))
            run, carry, batch = measure.update_scan(program, n, jax.random.PRNGKey(1))
            compiled = run.lower(carry, batch).compile()
            transposed[variant] = measure.transposed_sizes(compiled.as_text())
            agents[variant] = compiled(carry, batch)[0]                  # from the same fresh agent
            _, carry, _ = measure.update_scan(program, n, jax.random.PRNGKey(1))
            timers[variant] = bench.timer(lambda c, f=compiled, b=batch: f(c, b), carry)
    finally:
        precision.weight_gradient_transposes_the_cotangent = default
    ms = {v: [s / n * 1e3 for s in t] for v, t in timing.interleaved(timers, args.rounds).items()}
    ratio = [a / b for a, b in zip(ms["x side"], ms["auto"])]
    leaves = lambda a: jax.tree.leaves((a.critic_params, a.actor_params))
    diff = max(float(jnp.abs(x - y).max()) for x, y in zip(leaves(agents["x side"]), leaves(agents["auto"])))
    m = timing.machine_info()
    print(f"{m['cpu']}, bf16 units: {m['bf16_units']}, commit {m['commit']}; the bf16 SAC update at width "
          f"{args.width}, the original's schedule, {n} updates per call, {args.rounds} interleaved rounds\n")
    for v in VARIANTS:
        print(f"- {v}: {spread(ms[v])} ms per update; {len(transposed[v])} transposes of "
              f"{sum(transposed[v]) / 1e6:.2f} M elements per compiled scan")
    print(f"- x side / auto, per round: {' '.join(f'{r:.3f}' for r in ratio)}; median {timing.median(ratio):.3f}; "
          f"above 1 in {sum(r > 1 for r in ratio)} of {len(ratio)}")
    print(f"- largest parameter difference after {n} updates from the same agent and batch: {diff:.3g}")


if __name__ == "__main__":
    main()
