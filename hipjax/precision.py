"""Matrix products in bfloat16 with float32 accumulation (`sac.precision="bf16"`).

Only the products' inputs are rounded to bf16: every product accumulates and returns float32,
and parameters, optimiser state, activations between layers, losses and targets stay float32.

Autodiff's backward pass of `x @ w` is two products in transposed layouts, `x.T @ g` and
`g @ w.T`. XLA's CPU backend sends only the untransposed layout ([N, K] @ [K, M], both row-major)
to its bf16 library kernels (AMX / AVX-512-BF16 on Xeons that have them); it converts the
operands of any other product to float32 (shared/PITFALLS.md). So the VJP here materialises the
transposes, and every product of the backward pass is a plain one. How the transpose is
materialised matters: see `materialised_transpose`. Which array is transposed matters too: XLA's
CPU transposes cost about the same per element in either dtype (~0.26 ns in bf16 and ~0.28 in
float32 on an AMD EPYC, experiments/transpose_cost.py), so each gradient transposes the smaller
side: see `input_gradient` and `weight_gradient`.

`tests/test_precision.py` checks the gradients against float64 and float32, which arrays the
compiled VJP transposes, that no bf16 product of the compiled update contracts a transposed
operand, and that the compiled backward products read bf16 wherever the forward ones do. Measured
on a Xeon with AMX (jaxlib 0.10.2), the bf16 SAC update ran 1.6-1.9x float32
(experiments/results/README.md, Speed, section 9).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

PRECISIONS = ("f32", "bf16")
BF16_UNITS = ("amx_bf16", "avx512_bf16")


def cpu_bf16_units() -> tuple[str, ...] | None:
    """The CPU's bf16 matrix units among BF16_UNITS (/proc/cpuinfo flags); None where unknown.
    Without any, XLA converts bf16 operands to float32 and the products run no faster."""
    try:
        with open("/proc/cpuinfo") as f:
            flags = next((line.split(":", 1)[1].split() for line in f if line.startswith("flags")), None)
    except OSError:
        return None
    return None if flags is None else tuple(u for u in BF16_UNITS if u in flags)


def _plain_dot(a: jax.Array, b: jax.Array) -> jax.Array:
    """[..., N, K] @ [..., K, M] in bf16 (shared leading axes), accumulated in float32."""
    batch = tuple(range(a.ndim - 2))
    return jax.lax.dot_general(a.astype(jnp.bfloat16), b.astype(jnp.bfloat16),
                               (((a.ndim - 1,), (b.ndim - 2,)), (batch, batch)), preferred_element_type=jnp.float32)


def materialised_transpose(a: jax.Array) -> jax.Array:
    """a with its last two axes swapped, computed as a row-major array of its own.

    The barrier keeps XLA from folding the transpose into the next product's dimension numbers.
    It holds the transpose flattened: a barrier on the [.., M, K] transpose itself carries the
    transpose's column-major layout into the product, and XLA's CPU operand upcaster, which runs
    before layout assignment, reads that layout, rules the product out of its bf16 library path and
    converts both operands to float32 (measured on a Xeon with AMX, jaxlib 0.10.2: the backward
    products then ran at float32's speed or below). Reshaped back from one flat axis, the operand is
    row-major when the upcaster sees it."""
    *batch, m, k = a.shape
    flat = jax.lax.optimization_barrier(jnp.swapaxes(a, -1, -2).reshape(-1))
    return flat.reshape(*batch, k, m)


def bf16_matmul(x: jax.Array, w: jax.Array) -> jax.Array:
    """x [..., K] @ w [K, M], both float32 -> float32 [..., M], inputs rounded to bf16."""
    if x.dtype != jnp.float32 or w.dtype != jnp.float32 or w.ndim != 2:
        raise TypeError(f"bf16_matmul takes float32 x [..., K] and w [K, M], got {x.dtype}{list(x.shape)} and "
                        f"{w.dtype}{list(w.shape)}")
    return _bf16_matmul(x, w)


@jax.custom_vjp
def _bf16_matmul(x, w):
    return _plain_dot(x.reshape(-1, x.shape[-1]), w).reshape(x.shape[:-1] + (w.shape[-1],))


def _bf16_matmul_fwd(x, w):
    # bf16 residuals: the backward pass sees the same rounded inputs as the forward product did.
    return _bf16_matmul(x, w), (x.astype(jnp.bfloat16), w.astype(jnp.bfloat16))


def transposes_the_cotangent(n: int, k: int, m: int) -> bool:
    """Whether the input gradient of [n, k] @ [k, m] transposes its cotangent and output
    (n·m + k·n elements) rather than the weight (k·m): at the paper's width, [128, 1024] rows
    through a 1024 x 1024 layer, that is 4x fewer. Ties keep the weight's transpose."""
    return n * (m + k) < k * m


def weight_gradient_transposes_the_cotangent(n: int, k: int, m: int) -> bool:
    """Whether the weight gradient x.T @ g of [n, k] @ [k, m] transposes its cotangent and output
    (n·m + k·m elements) rather than x (n·k): a convolution's kernel gradient, whose patches
    have 9x the cotangent's channels, and a dense layer of few outputs. Ties keep x's transpose."""
    return m * (n + k) < n * k


def _transposed_plain_dot(a: jax.Array, b: jax.Array) -> jax.Array:
    """(a @ b).T as a plain product and a materialised transpose of its output. The barrier keeps
    XLA from folding the output's transpose into the product, which leaves the bf16 product outside
    the library kernels, where it cannot run ("Unsupported element type for DotThunk::Execute:
    BF16 x BF16 = F32")."""
    return materialised_transpose(jax.lax.optimization_barrier(_plain_dot(a, b)))


def weight_gradient(rows: jax.Array, g_rows: jax.Array) -> jax.Array:
    """rows.T @ g, [..., K, N] @ [..., N, M] (shared leading axes), as plain bf16 products that
    transpose whichever side is smaller."""
    (n, k), m = rows.shape[-2:], g_rows.shape[-1]
    rows, g_rows = rows.astype(jnp.bfloat16), g_rows.astype(jnp.bfloat16)
    if not weight_gradient_transposes_the_cotangent(n, k, m):
        return _plain_dot(materialised_transpose(rows), g_rows)              # [K, N] @ [N, M]
    return _transposed_plain_dot(materialised_transpose(g_rows), rows)       # ([M, N] @ [N, K]).T


def input_gradient(g_rows: jax.Array, wb: jax.Array) -> jax.Array:
    """g [N, M] @ w.T [M, K] as plain products, transposing whichever side is smaller."""
    (n, m), k = g_rows.shape, wb.shape[0]
    if not transposes_the_cotangent(n, k, m):
        return _plain_dot(g_rows, materialised_transpose(wb))                # [N, M] @ [M, K]
    return _transposed_plain_dot(wb, materialised_transpose(g_rows.astype(jnp.bfloat16)))   # ([K, M] @ [M, N]).T


def _bf16_matmul_bwd(residuals, g):
    xb, wb = residuals
    rows = xb.reshape(-1, xb.shape[-1])
    g_rows = g.reshape(-1, g.shape[-1])
    return input_gradient(g_rows, wb).reshape(xb.shape), weight_gradient(rows, g_rows)


_bf16_matmul.defvjp(_bf16_matmul_fwd, _bf16_matmul_bwd)

