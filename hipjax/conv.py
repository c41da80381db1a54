"""3×3 convolutions (NHWC, HWIO kernels, VALID padding) for the pixel encoder and decoder.

XLA's CPU backend runs a convolution's forward pass and its input gradient (itself a forward
convolution) fast, but its kernel gradient slowly: a contraction over batch × height × width
with a tiny output. `gradient="patches"` computes that kernel gradient as image patches and one
batched matrix product instead, with the same forward pass and input gradient; `make bench`
(`--pixels`) measures both, and tests/test_pixels.py checks they agree to float tolerance.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax import lax

from hipjax.precision import weight_gradient

GRADIENTS = ("patches", "lax")
_DIMENSIONS = ("NHWC", "HWIO", "NHWC")


def _conv(x, kernel, stride: int, precision: str = "f32"):
    out = None
    if precision == "bf16":     # bf16 inputs, float32 accumulation and output (hipjax.precision)
        x, kernel, out = x.astype(jnp.bfloat16), kernel.astype(jnp.bfloat16), jnp.float32
    return lax.conv_general_dilated(x, kernel, (stride, stride), "VALID", dimension_numbers=_DIMENSIONS,
                                    preferred_element_type=out)


def patches(x: jax.Array, size: tuple[int, int], stride: int, out: tuple[int, int]) -> jax.Array:
    """[N, Ho, Wo, kh·kw·C]: the input under each output pixel, ordered as an HWIO kernel's rows."""
    (kh, kw), (ho, wo) = size, out
    return jnp.concatenate([x[:, i:i + stride * (ho - 1) + 1:stride, j:j + stride * (wo - 1) + 1:stride, :]
                            for i in range(kh) for j in range(kw)], axis=-1)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3))
def _conv_patches(x, kernel, stride, precision):
    return _conv(x, kernel, stride, precision)


def _conv_patches_fwd(x, kernel, stride, precision):
    return _conv(x, kernel, stride, precision), (x, kernel)


def _conv_patches_bwd(stride, precision, residuals, g):
    x, kernel = residuals
    kh, kw, cin, cout = kernel.shape
    h, w = x.shape[1:3]
    ho, wo = g.shape[1:3]
    # Input gradient: the cotangent dilated by the stride and padded by the kernel's reach, against
    # the flipped kernel (a forward convolution).
    rest_h, rest_w = h - ((ho - 1) * stride + kh), w - ((wo - 1) * stride + kw)
    padded = lax.pad(g, jnp.zeros((), g.dtype),
                     ((0, 0, 0), (kh - 1, kh - 1 + rest_h, stride - 1), (kw - 1, kw - 1 + rest_w, stride - 1),
                      (0, 0, 0)))
    dx = _conv(padded, jnp.flip(kernel, (0, 1)).transpose(0, 1, 3, 2), 1, precision)
    # Kernel gradient: patches^T · cotangent, as a batched product over row blocks (a single long
    # contraction runs on one core).
    rows = g.shape[0] * ho * wo
    blocks = next(b for b in (16, 8, 4, 2, 1) if rows % b == 0)
    p = patches(x, (kh, kw), stride, (ho, wo)).reshape(blocks, rows // blocks, kh * kw * cin)
    g_blocks = g.reshape(blocks, rows // blocks, cout)
    if precision == "bf16":     # plain products; the cotangent's O channels are fewer than the patches' kh·kw·C
        dk = weight_gradient(p, g_blocks).sum(0)
    else:
        dk = lax.dot_general(p, g_blocks, (((1,), (1,)), ((0,), (0,)))).sum(0)
    return dx.astype(x.dtype), dk.reshape(kernel.shape).astype(kernel.dtype)


_conv_patches.defvjp(_conv_patches_fwd, _conv_patches_bwd)


def conv2d(x: jax.Array, kernel: jax.Array, stride: int = 1, gradient: str = "patches",
           precision: str = "f32") -> jax.Array:
    """VALID convolution of x [N, H, W, C] with kernel [kh, kw, C, O]; the forward pass is
    lax.conv either way, `gradient` picks how the kernel gradient is formed, `precision` the
    inputs' rounding (float32 output either way)."""
    if gradient not in GRADIENTS:
        raise ValueError(f"unknown convolution gradient {gradient!r}; choose one of {', '.join(GRADIENTS)}")
    if gradient == "lax":
        return _conv(x, kernel, stride, precision)
    return _conv_patches(x, kernel, stride, precision)


def upsample_input(x: jax.Array, kernel_size: int, stride: int, output_padding: int = 0) -> jax.Array:
    """x dilated by `stride` and padded by the kernel's reach (plus `output_padding` below and
    right): a VALID convolution of it is a transposed convolution of x, as PyTorch's
    ConvTranspose2d (output side (H − 1)·stride + kernel_size + output_padding)."""
    reach = kernel_size - 1
    return lax.pad(x, jnp.zeros((), x.dtype), ((0, 0, 0), (reach, reach + output_padding, stride - 1),
                                               (reach, reach + output_padding, stride - 1), (0, 0, 0)))
