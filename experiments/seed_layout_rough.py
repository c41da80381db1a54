"""Per seed-update time of algo.update alone, vmapped over 1 seed and vmapped over 4 (issue 16,
a rough lead; the output committed is experiments/results/seed_layout_rough.txt).

    .venv/bin/python experiments/seed_layout_rough.py WIDTH N_UPDATES
"""

import sys
import time

import jax
import jax.numpy as jnp

from hipjax import trainer
from hipjax.bench.measure import random_batch
from hipjax.presets import preset


def main(width: int, n: int) -> None:
    cfg = preset("cpu", **{"env": "walker_walk_v0", "algo": "sac", "update": "joint", "batch_size": 32,
                           "sac.hidden": (width, width), "sac.actor_update_period": 1,
                           "sac.target_update_period": 1})
    prog = trainer.build(cfg)
    algo, fam = prog.algo, prog.family
    batch = random_batch(jax.random.PRNGKey(1), (4, 32), fam.obs_spec, fam.action_size, prog.train_members)

    def scan_updates(agent, key):
        step = lambda a, k: (algo.update(a, batch, k, jnp.int32(0))[0], None)
        return jax.lax.scan(step, agent, jax.random.split(key, n))[0]

    agents = jax.jit(jax.vmap(algo.init))(jax.random.split(jax.random.PRNGKey(0), 4))
    keys = jax.random.split(jax.random.PRNGKey(2), 4)
    calls = {"alone": (jax.jit(scan_updates), (jax.tree.map(lambda x: x[0], agents), keys[0]), 1),
             "vmap1": (jax.jit(jax.vmap(scan_updates)), (jax.tree.map(lambda x: x[:1], agents), keys[:1]), 1),
             "vmap4": (jax.jit(jax.vmap(scan_updates)), (agents, keys), 4)}
    for f, args, _ in calls.values():
        jax.block_until_ready(f(*args))
    ms = {name: [] for name in calls}
    for _ in range(3):
        for name, (f, args, seeds) in calls.items():
            t = time.perf_counter()
            jax.block_until_ready(f(*args))
            ms[name].append((time.perf_counter() - t) / n / seeds * 1e3)
    for name, values in ms.items():
        print(f"width {width} {name:6s} per seed-update ms: " + " ".join(f"{x:.2f}" for x in values), flush=True)


if __name__ == "__main__":
    main(int(sys.argv[1]), int(sys.argv[2]))
