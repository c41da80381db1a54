"""Issue 16, item 3: what a SAC update at the original's schedule spends beside its products.

Times, in interleaved rounds, N calls of each in a scan, at width W in a precision:
- "update": `algo.update` as the program runs it (the original's schedule: one joint update of
  4 x 32 rows, actor and target every step), on a random batch;
- "optimiser steps": the same update's three Adam steps (critic, actor, α) and the target's
  Polyak step alone, on gradients of the parameters' shapes (each step writes them first, 8
  bytes per parameter that the update counts in its backward products). This is the elementwise work over
  every parameter that no precision option changes: Adam reads and writes the parameters, both
  moments and the gradient in float32.

    python experiments/update_parts.py [--width 1024] [--precision bf16] [--updates 100] [--rounds 5]
"""

from __future__ import annotations

import argparse
import functools

import jax
import jax.numpy as jnp
import numpy as np

import hipjax
from hipjax import bench, trainer
from hipjax.agents import sac
from hipjax.bench import measure, timing
from hipjax.bench.precision import ORIGINAL_SCHEDULE


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--width", type=int, default=1024)
    ap.add_argument("--precision", default="bf16")
    ap.add_argument("--updates", type=int, default=100)
    ap.add_argument("--rounds", type=int, default=5)
    args = ap.parse_args()
    config = hipjax.replace(hipjax.Config(), **{"env.name": "walker_walk_v0", **ORIGINAL_SCHEDULE,
                                                "sac.hidden": (args.width,) * 2, "sac.precision": args.precision})
    program = trainer.build(measure.bench_config(config, args.updates))
    cfg, n = program.config.sac, args.updates
    update_scan, scan_carry, scan_batch = measure.update_scan(program, n, jax.random.PRNGKey(1))
    flops = measure.schedule_flops(program.algo, program.config, scan_carry[0], scan_batch, scan_carry[1])[0]
    agent = jax.jit(program.algo.init)(jax.random.PRNGKey(0))     # the optimiser scan's own: both donate
    grads_like = lambda tree: jax.tree.map(lambda x: jnp.full_like(x, 1e-3), tree)
    g_critic, g_actor = grads_like(agent.critic_params), grads_like(agent.actor_params)
    log_prob = jnp.zeros((int(np.prod(jax.tree.leaves(scan_batch)[0].shape[:2])),), jnp.float32)

    @functools.partial(jax.jit, donate_argnums=0)
    def optimiser_steps(agent):
        def body(agent, i):
            # Distinct gradients each step (nothing hoisted), materialised as the backward products'
            # outputs are: without the barrier XLA fuses each moment's update into the parameters'
            # as well, recomputing it from the old moment, and copies every moment to keep it.
            scale = 1.0 + i.astype(jnp.float32) * 1e-6
            gradients = lambda tree: jax.lax.optimization_barrier(jax.tree.map(lambda g: g * scale, tree))
            agent = sac.apply_critic_grads(agent, cfg, gradients(g_critic))
            agent = sac.apply_actor_and_alpha_grads(agent, cfg, gradients(g_actor), log_prob)
            return sac.target_step(agent, cfg, i), None
        return jax.lax.scan(body, agent, jnp.arange(n, dtype=jnp.int32))[0]

    # What each compiled scan copies beside its fusions: an optimiser-only scan can copy Adam's
    # moments where the whole update does not, which would make it overstate their cost.
    kernel = f"f32[{args.width},{args.width}]"
    copies = {name: hlo.count(f"= {kernel}{{1,0}} copy(") for name, hlo in (
        ("update", update_scan.lower(scan_carry, scan_batch).compile().as_text()),
        ("optimiser steps", optimiser_steps.lower(agent).compile().as_text()))}
    samples = timing.interleaved({"update": bench.timer(lambda c: update_scan(c, scan_batch), scan_carry),
                                  "optimiser steps": bench.timer(optimiser_steps, agent)}, args.rounds)
    params = sum(int(np.prod(x.shape)) for x in jax.tree.leaves((agent.critic_params, agent.actor_params)))
    per = {k: [s / n * 1e3 for s in v] for k, v in samples.items()}
    share = [o / u for o, u in zip(per["optimiser steps"], per["update"])]
    print(f"# python experiments/update_parts.py --width {args.width} --precision {args.precision} "
          f"--updates {n} --rounds {args.rounds}")
    print(f"# {timing.machine_info()['cpu']}; {params / 1e6:.2f} M trained parameters (critics + actor); "
          f"{flops / 1e9:.2f} GFLOP per update")
    for k, v in per.items():
        print(f"{k:16s} ms per update, per round: {' '.join(f'{x:.2f}' for x in v)}; median {timing.median(v):.2f}; "
              f"{copies[k]} copies of a {kernel} per compiled step")
    print(f"optimiser steps / update, per round: {' '.join(f'{x:.2f}' for x in share)}; "
          f"median {timing.median(share):.2f}")
    print(f"update GFLOP/s (median): {flops / 1e9 / (timing.median(per['update']) / 1e3):.0f}; "
          f"without the optimiser steps: "
          f"{flops / 1e9 / ((timing.median(per['update']) - timing.median(per['optimiser steps'])) / 1e3):.0f}")


if __name__ == "__main__":
    main()
