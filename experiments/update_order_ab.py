"""Issue 16, item 4: is the SAC update's gap to Brax's (equal FLOPs) the order of its steps?

Ours follows the original: the actor and temperature step reads the critic just updated, so it
waits for the critic step. Brax's `sgd_step` computes all three gradients from the old
parameters, so they are independent. This times, in interleaved rounds, N updates of
`hipjax.agents.sac.update` against the same update in Brax's order: the actor step reads the
critic as it was before the critic step (`sac.update_order=parallel`, an option since 2d21d5d;
the record bench/xeon/update_order_ab.txt was made at a4f2204 with a copy of that update written
here). Both run at width W, on a random [4, 128] batch, with the actor and target stepped every
update (the split's setup, walker_run_v1's sizes). Only the order differs.

    python experiments/update_order_ab.py [--width 256] [--updates 200] [--rounds 5]
"""

from __future__ import annotations

import argparse
import dataclasses
import sys

import jax
import jax.numpy as jnp
import numpy as np

import hipjax
from hipjax import bench, trainer
from hipjax.agents import sac
from hipjax.bench import measure, timing


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--width", type=int, default=256)
    ap.add_argument("--updates", type=int, default=200)
    ap.add_argument("--rounds", type=int, default=5)
    args = ap.parse_args()
    config = hipjax.replace(hipjax.Config(), **{
        "env.name": "walker_run_v1", "algo": "sac", "sac.encoder": "none", "sac.hidden": (args.width,) * 2,
        "sac.actor_update_period": 1, "sac.target_update_period": 1})
    program = trainer.build(measure.bench_config(config, 100))
    cfg, fam, t = program.config.sac, program.family, len(program.train_members)
    agent = jax.jit(program.algo.init)(jax.random.PRNGKey(0))
    batch = measure.random_batch(jax.random.PRNGKey(1), measure.update_batch_shape(program.config, t),
                                 fam.obs_spec, fam.action_size, program.train_members)
    n = args.updates

    def timer_of(update):
        @jax.jit
        def run(carry):
            agent, key = carry
            key, sub = jax.random.split(key)
            agent, _ = jax.lax.scan(lambda a, xs: (update(a, cfg, batch, *xs)[0], None), agent,
                                    (jax.random.split(sub, n), jnp.arange(n, dtype=jnp.int32)))
            return agent, key
        return bench.timer(run, (agent, jax.random.PRNGKey(2)))

    parallel = dataclasses.replace(cfg, update_order="parallel")
    brax_order = lambda agent, _cfg, *rest: sac.update(agent, parallel, *rest)
    samples = bench.interleaved({"original's order": timer_of(sac.update), "Brax's order": timer_of(brax_order)},
                                args.rounds)
    ratios = [a / b for a, b in zip(samples["original's order"], samples["Brax's order"])]
    info = timing.machine_info()
    print(f"python {' '.join(sys.argv)} at {info['commit']}, {info['cpu']}, {info['cores']} cores; "
          f"{n} updates per call, {args.rounds} interleaved rounds, width {args.width}")
    for name, v in samples.items():
        print(f"  {name:<18} ms per update: " + ", ".join(f"{1e3 * s / n:.2f}" for s in v))
    print(f"  original's / Brax's order, per round: {', '.join(f'{r:.3f}' for r in ratios)}; "
          f"median {np.median(ratios):.3f}")


if __name__ == "__main__":
    main()
