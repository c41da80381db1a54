"""Issue 16: where one 3x3 convolution's gradient spends its time, in float32 and bf16.

One of the pixel encoder's stride-1 layers, [N, 31, 31, 32] -> [N, 29, 29, 32] with N = 128 (its
second layer on 64 x 64 frames), timed in interleaved rounds:
- the forward convolution, and the input gradient as hipjax.conv computes it (a forward
  convolution of the padded cotangent), in either precision;
- the kernel gradient as hipjax.conv computes it, in either precision;
- float32's kernel gradient formed per kernel tap, from 9 slices of the input and the cotangent
  transposed, instead of from the patches (`--taps`);
- the patches alone: built from the input and summed, beside the input alone summed.
Each call runs the part once on operands carried through the timer's state, and adds its sum.

    python experiments/conv_gradient_parts.py [--rounds 7] [--batch 128]
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
from jax import lax

from hipjax import conv
from hipjax.bench.timing import interleaved, machine_info, median, timer

SIDE, CHANNELS = 31, 32


def kernel_gradient_per_tap(x, g):
    """dk[i, j] = x's tap-(i, j) slice.T @ g, from [O, R] @ [R, C] products over 16 row blocks."""
    n, ho, wo, o = g.shape
    rows, blocks = n * ho * wo, 16
    g_t = jnp.swapaxes(g.reshape(blocks, rows // blocks, o), 1, 2)
    taps = [lax.dot_general(g_t, x[:, i:i + ho, j:j + wo, :].reshape(blocks, rows // blocks, x.shape[-1]),
                            (((2,), (1,)), ((0,), (0,)))).sum(0).T for i in range(3) for j in range(3)]
    return jnp.stack(taps).reshape(3, 3, x.shape[-1], o)


def parts(batch: int):
    k = jax.random.split(jax.random.PRNGKey(0), 3)
    x = jax.random.normal(k[0], (batch, SIDE, SIDE, CHANNELS))
    kernel = jax.random.normal(k[1], (3, 3, CHANNELS, CHANNELS)) * 0.1
    g = jax.random.normal(k[2], (batch, SIDE - 2, SIDE - 2, CHANNELS))
    out = {}
    for p in ("f32", "bf16"):
        out[f"forward, {p}"] = lambda x, w, g, p=p: conv._conv(x, w, 1, p)
        out[f"input gradient, {p}"] = lambda x, w, g, p=p: conv._conv_patches_bwd(1, p, (x, w), g)[0]
        out[f"kernel gradient, {p}"] = lambda x, w, g, p=p: conv._conv_patches_bwd(1, p, (x, w), g)[1]
    out["kernel gradient, f32, per tap"] = lambda x, w, g: kernel_gradient_per_tap(x, g)
    out["patches alone (built, summed)"] = lambda x, w, g: conv.patches(x, (3, 3), 1, g.shape[1:3])
    out["input alone (summed)"] = lambda x, w, g: x
    return out, (x, kernel, g)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--batch", type=int, default=128)
    args = ap.parse_args()
    fns, (x, kernel, g) = parts(args.batch)
    reference = conv._conv_patches_bwd(1, "f32", (x, kernel), g)[1]
    per_tap = kernel_gradient_per_tap(x, g)
    timers = {name: timer(jax.jit(lambda s, f=f: (*s[:3], s[3] + f(*s[:3]).sum())), (x, kernel, g, jnp.float32(0)))
              for name, f in fns.items()}
    samples = interleaved(timers, args.rounds)
    m = machine_info()
    print(f"{m['cpu']}, {m['cores']} cores, bf16 units: {m['bf16_units']}, commit {m['commit']}; one 3x3 convolution "
          f"[{args.batch}, {SIDE}, {SIDE}, {CHANNELS}] -> [{args.batch}, {SIDE - 2}, {SIDE - 2}, {CHANNELS}], "
          f"{args.rounds} interleaved rounds\n")
    print("| part | median ms | range ms |")
    print("|---|---:|---|")
    for name, s in samples.items():
        print(f"| {name} | {median(s) * 1e3:.1f} | {min(s) * 1e3:.1f}-{max(s) * 1e3:.1f} |")
    diff = float(jnp.abs(per_tap - reference).max() / jnp.abs(reference).max())
    print(f"\nper-tap kernel gradient against hipjax.conv's float32 one: largest relative difference {diff:.1e}")


if __name__ == "__main__":
    main()
