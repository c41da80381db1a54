"""Issue 16: every algorithm's bf16 update compiles *and runs*, with one seed and with two.

XLA's CPU backend fails at run time ("Unsupported element type for DotThunk::Execute: BF16 x
BF16 = F32") if it keeps a product in bf16 and then leaves it outside its library kernels, so a
trace or a compile alone does not show that the bf16 path works. Each update here is jitted at
width W (64 by default) on a random batch of 4 x 8 rows, run once, and its outputs checked
finite: the state agents on a 5-dim observation, and the pixel agents (SAC, HiP-BMDP, DeepMDP:
the conv encoder, and the decoder of the last two) on 32x32 frames. At width 64 every hidden
layer's input gradient transposes its weight; at 128 and above the joint updates' transpose
their cotangent instead (`hipjax.precision.transposes_the_cotangent`).

    python experiments/bf16_every_update_runs.py [--width 64]
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp

from hipjax import algorithms, presets
from hipjax.bench.measure import random_batch
from hipjax.bench.timing import machine_info

MEMBERS = (1, 2, 5, 6)
CASES = ([(algo, "state") for algo in algorithms.ALGOS] + [(algo, "pixels") for algo in ("sac", "hipbmdp", "deepmdp")])


def run_once(algo: str, obs: str, seeds: int | None, width: int) -> str:
    overrides = {"env.name": "cartpole_swingup_v0", "sac.precision": "bf16", "sac.hidden": (width, width)}
    shape, dtype = ((5,), jnp.float32) if obs == "state" else ((32, 32, 9), jnp.uint8)
    if obs == "pixels":
        overrides.update({"env.obs": "pixels", "env.image_size": 32})
    cfg = presets.preset("cpu", algo=algo, **overrides)
    agent_fns = algorithms.make(cfg, algorithms.EnvSpec(shape, dtype, 1, 500), MEMBERS)
    agent = jax.jit(agent_fns.init)(jax.random.PRNGKey(0))
    batch = random_batch(jax.random.PRNGKey(1), (4, 8), jax.ShapeDtypeStruct(shape, dtype), 1, MEMBERS)
    if agent_fns.random_batch is not None:
        batch = agent_fns.random_batch(jax.random.PRNGKey(2), batch)
    update = lambda a, b: agent_fns.update(a, b, jax.random.PRNGKey(3), jnp.int32(0))[0]
    if seeds:
        agent = jax.tree.map(lambda x: jnp.stack([x] * seeds), agent)
        update = jax.vmap(update, in_axes=(0, None))
    try:
        out = jax.block_until_ready(jax.jit(update)(agent, batch))
    except Exception as err:   # the failure this script looks for, reported per case
        return f"FAILED: {str(err)[:200]}"
    floats = [x for x in jax.tree.leaves(out) if jnp.issubdtype(x.dtype, jnp.floating)]
    return "ran, finite" if all(bool(jnp.all(jnp.isfinite(x))) for x in floats) else "ran, NOT FINITE"


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--width", type=int, default=64)
    width = ap.parse_args().width
    m = machine_info()
    print(f"python experiments/bf16_every_update_runs.py --width {width}\n")
    print(f"{m['cpu']}, bf16 units: {m['bf16_units']}, jaxlib {m['jaxlib']}, commit {m['commit']}\n")
    print("| algorithm | observation | seeds | result | s |")
    print("|---|---|---|---|---:|")
    for algo, obs in CASES:
        for seeds in (None, 2):
            t = time.perf_counter()
            result = run_once(algo, obs, seeds, width)
            print(f"| {algo} | {obs} | {seeds or 1}{' (vmapped)' if seeds else ''} | {result} | "
                  f"{time.perf_counter() - t:.1f} |", flush=True)


if __name__ == "__main__":
    main()
