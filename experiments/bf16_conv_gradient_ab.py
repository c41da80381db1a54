"""Issue 16: why the pixel encoder's bf16 `patches` kernel gradient is slower than float32's.

Times one gradient step of the paper's encoder (4 convs of 32 filters) on [128, 64, 64, 9]
frames, interleaved, for these forms of the kernel gradient `dk = patches.T @ g`:
- f32: float32 (the product contracts the patches as they are);
- bf16: hipjax.conv's bf16 path (hipjax.precision.weight_gradient, which transposes the
  smaller cotangent: dk = (g.T @ patches).T);
- bf16, patches transposed: the path before it (the patches converted to bf16, then transposed, flat);
- bf16, barrier on the transpose: the first form of hipjax.precision.materialised_transpose;
- bf16, cotangent transposed: dk = (g.T @ patches).T, written out here (hipjax.conv's form);
- bf16 patches, patches transposed / cotangent transposed: the patches built from bf16 frames,
  so the 9x-larger patches array is never converted.
The variants replace the custom VJP's backward rule in this process only; their gradients are
compared with hipjax.conv's bf16 path.

    python experiments/bf16_conv_gradient_ab.py [--rounds 5]
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
from jax import lax

from hipjax import conv, networks
from hipjax.bench.timing import interleaved, machine_info, median, timer
from hipjax.precision import materialised_transpose

BF16 = jnp.bfloat16


def _barrier_on_the_transpose(a):
    return lax.optimization_barrier(jnp.swapaxes(a, -1, -2))


def backward(patches_from_bf16: bool, transposed: str, transpose=materialised_transpose):
    """conv._conv_patches_bwd with the kernel gradient formed one way (the input gradient as hipjax's)."""
    def bwd(stride, precision, residuals, g):
        x, kernel = residuals
        dx, _ = conv._conv_patches_bwd(stride, precision, residuals, g)
        kh, kw, cin, cout = kernel.shape
        ho, wo = g.shape[1:3]
        rows = g.shape[0] * ho * wo
        blocks = next(b for b in (16, 8, 4, 2, 1) if rows % b == 0)
        src = x.astype(BF16) if patches_from_bf16 else x
        p = conv.patches(src, (kh, kw), stride, (ho, wo)).reshape(blocks, rows // blocks, kh * kw * cin).astype(BF16)
        gb = g.reshape(blocks, rows // blocks, cout).astype(BF16)
        dims = (((2,), (1,)), ((0,), (0,)))
        if transposed == "patches":
            dk = lax.dot_general(transpose(p), gb, dims, preferred_element_type=jnp.float32).sum(0)
        else:
            dk = lax.dot_general(transpose(gb), p, dims, preferred_element_type=jnp.float32).sum(0).T
        return dx, dk.reshape(kernel.shape).astype(kernel.dtype)
    return bwd


VARIANTS = {
    "f32": ("f32", None),
    "bf16 (hipjax.conv)": ("bf16", None),
    "bf16, patches transposed": ("bf16", backward(False, "patches")),
    "bf16, barrier on the transpose": ("bf16", backward(False, "patches", _barrier_on_the_transpose)),
    "bf16, cotangent transposed": ("bf16", backward(False, "cotangent")),
    "bf16 patches, patches transposed": ("bf16", backward(True, "patches")),
    "bf16 patches, cotangent transposed": ("bf16", backward(True, "cotangent")),
}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--rounds", type=int, default=5)
    args = ap.parse_args()
    obs = jax.random.randint(jax.random.PRNGKey(0), (128, 64, 64, 9), 0, 256).astype(jnp.uint8)
    own = conv._conv_patches_bwd
    timers, grads = {}, {}
    for name, (precision, bwd) in VARIANTS.items():
        conv._conv_patches.defvjp(conv._conv_patches_fwd, bwd or own)
        enc = networks.PixelEncoder(32, 4, 50, "patches", precision)
        params = enc.init(jax.random.PRNGKey(1), obs[:1])
        grad = jax.jit(jax.grad(lambda q, enc=enc: jnp.mean(enc.apply(q, obs) ** 2)))
        grads[name] = grad(params)
        timers[name] = timer(jax.jit(lambda q, grad=grad: jax.tree.map(lambda a, d: a - 1e-3 * d, q, grad(q))), params)
    conv._conv_patches.defvjp(conv._conv_patches_fwd, own)
    samples = interleaved(timers, args.rounds)
    m = machine_info()
    print(f"{m['cpu']}, {m['cores']} cores, bf16 units: {m['bf16_units']}, commit {m['commit']}; the pixel encoder "
          f"(4 convs of 32 filters) on [128, 64, 64, 9] uint8, one gradient step per call, {args.rounds} interleaved "
          "rounds\n")
    print("| kernel gradient | median s | calls (s) | max relative difference from hipjax.conv's bf16 |")
    print("|---|---:|---|---:|")
    ref = jax.tree.leaves(grads["bf16 (hipjax.conv)"])
    for name, s in samples.items():
        diff = max(float(jnp.max(jnp.abs(a - b)) / jnp.max(jnp.abs(a)))
                   for a, b in zip(ref, jax.tree.leaves(grads[name])))
        print(f"| {name} | {median(s):.3f} | {', '.join(f'{x:.3f}' for x in s)} | {diff:.1e} |")


if __name__ == "__main__":
    main()
