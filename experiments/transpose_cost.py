"""Issue 16: what one materialised transpose costs on XLA's CPU backend, per element and per dtype.

`hipjax.precision` materialises the transposes of the bf16 backward pass; this times them alone.
Each call is a scan of R steps; each step transposes an array and sums it. The array is passed
in as an argument and carried from step to step through a barrier, so nothing is folded at
compile time or hoisted out of the loop. With `--cycled` each step reads one of 4 stacked arrays
instead (`a[i % 4]`), as the first version of this script and of the bench's product rows did: the
transpose then reads a dynamic slice. A step that only sums the array is timed beside them, and
its time is taken off. Rows: the weight of a
width-W layer (W x W) in bf16 and float32, the same in 32 x 32 and 16 x 16 tiles (a reshape and
a 4-d transpose), and a [128, W] activation, the side the input gradient transposes at width 1024.

    python experiments/transpose_cost.py [--width 1024] [--rounds 7] [--cycled]
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp

from hipjax.bench import timing
from hipjax.precision import materialised_transpose

R = 20


def tiled_transpose(a: jax.Array, tile: int) -> jax.Array:
    """a.T through [n/t, t, m/t, t] tiles, held flat behind a barrier as materialised_transpose is."""
    n, m = a.shape
    t = a.reshape(n // tile, tile, m // tile, tile).transpose(2, 3, 0, 1).reshape(-1)
    return jax.lax.optimization_barrier(t).reshape(m, n)


def row_timer(step, arrays, cycled: bool):
    @jax.jit
    def run(state):
        def body(carry, i):
            acc, a = carry
            if cycled:
                return (acc + step(a[i % 4]).astype(jnp.float32).sum(), a), None
            return (acc + step(a).astype(jnp.float32).sum(), jax.lax.optimization_barrier(a)), None

        return jax.lax.scan(body, state, jnp.arange(R))[0]

    return timing.timer(run, (jnp.zeros(()), arrays if cycled else arrays[0]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--width", type=int, default=1024)
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--cycled", action="store_true", help="read one of 4 stacked arrays per step")
    args = ap.parse_args()
    w = args.width
    key = jax.random.PRNGKey(0)
    square = jax.random.normal(key, (4, w, w))
    rows = jax.random.normal(key, (4, 128, w))
    flat = lambda a: jax.lax.optimization_barrier(a.reshape(-1)).reshape(a.shape)
    for tile in (32, 16):
        assert bool((tiled_transpose(square[0], tile) == square[0].T).all())
    cases = {   # name: (step, arrays, elements)
        f"sum only, {w}x{w} bf16": (flat, square.astype(jnp.bfloat16), 0),
        f"sum only, {w}x{w} f32": (flat, square, 0),
        f"sum only, 128x{w} bf16": (flat, rows.astype(jnp.bfloat16), 0),
        f"transpose {w}x{w} bf16": (materialised_transpose, square.astype(jnp.bfloat16), w * w),
        f"transpose {w}x{w} f32": (materialised_transpose, square, w * w),
        f"transpose {w}x{w} bf16, 32x32 tiles": (lambda a: tiled_transpose(a, 32), square.astype(jnp.bfloat16), w * w),
        f"transpose {w}x{w} bf16, 16x16 tiles": (lambda a: tiled_transpose(a, 16), square.astype(jnp.bfloat16), w * w),
        f"transpose 128x{w} bf16": (materialised_transpose, rows.astype(jnp.bfloat16), 128 * w),
    }
    timers = {name: row_timer(step, arrays, args.cycled) for name, (step, arrays, _) in cases.items()}
    ms = {name: [s / R * 1e3 for s in v] for name, v in timing.interleaved(timers, args.rounds).items()}
    m = timing.machine_info()
    cycled = " --cycled" if args.cycled else ""
    print(f"# python experiments/transpose_cost.py --width {w} --rounds {args.rounds}{cycled}")
    print(f"# {m['cpu']}, {m['cores']} cores, jaxlib {m['jaxlib']}, commit {m['commit']}; median of "
          f"{args.rounds} interleaved rounds, {R} steps per call\n")
    print("| step | ms per step | ms beyond the sum alone | ns per element |")
    print("|---|---:|---:|---:|")
    for name, (_, arrays, elements) in cases.items():
        t = timing.median(ms[name])
        if not elements:
            print(f"| {name} | {t:.3f} | | |")
            continue
        shape = "x".join(map(str, arrays.shape[1:]))
        base = timing.median(ms[f"sum only, {shape} {'f32' if arrays.dtype == jnp.float32 else 'bf16'}"])
        print(f"| {name} | {t:.3f} | {t - base:.3f} | {(t - base) * 1e6 / elements:.2f} |")


if __name__ == "__main__":
    main()
