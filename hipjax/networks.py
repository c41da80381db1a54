"""Flax modules. Actor and critic take any feature vector, so an agent may feed raw observations
(SAC) or [φ(o), θ] (HiP-BMDP) to the same actor and critic; the encoders map observations
(state vectors or stacked frames) to φ(o)."""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from hipjax import conv
from hipjax.precision import bf16_matmul


# The original (SAC-AE, mtrl) initialises linear layers orthogonally. Orthogonal init needs a
# LAPACK QR, which on jaxlib 0.10.2's CPU backend takes ~0.2 s per 256x256 matrix and, vmapped
# over seeds inside a jitted init, intermittently never returned (all XLA threads idle in a
# futex wait). So: fan-in variance scaling (LeCun normal), zero bias.
def _dense(features: int, precision: str = "f32") -> nn.Module:
    if precision == "bf16":
        return Dense(features)
    return nn.Dense(features, kernel_init=nn.initializers.lecun_normal(), bias_init=nn.initializers.zeros)


class Dense(nn.Module):
    """nn.Dense's parameters (the same names, shapes and init, so a checkpoint reads in either
    precision) with the product in bf16 (hipjax.precision)."""

    features: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (x.shape[-1], self.features))
        bias = self.param("bias", nn.initializers.zeros, (self.features,))
        return bf16_matmul(x, kernel) + bias


class MLP(nn.Module):
    hidden: tuple[int, ...]
    out: int
    activate_final: bool = False
    precision: str = "f32"

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for width in self.hidden:
            x = nn.relu(_dense(width, self.precision)(x))
        x = _dense(self.out, self.precision)(x)
        return nn.relu(x) if self.activate_final else x


class TanhGaussianActor(nn.Module):
    """(mean, log_std) of the Gaussian before the tanh squashing."""

    hidden: tuple[int, ...]
    action_size: int
    log_std_min: float
    log_std_max: float
    precision: str = "f32"

    @nn.compact
    def __call__(self, features: jax.Array) -> tuple[jax.Array, jax.Array]:
        mlp = MLP(self.hidden, 2 * self.action_size, precision=self.precision)
        mean, raw = jnp.split(mlp(features), 2, axis=-1)
        # A smooth squashing rather than a clip keeps a gradient at the bounds (original's choice).
        log_std = self.log_std_min + 0.5 * (self.log_std_max - self.log_std_min) * (jnp.tanh(raw) + 1)
        return mean, log_std


class TwinCritic(nn.Module):
    """Two independent Q heads; the minimum of both curbs over-estimation."""

    hidden: tuple[int, ...]
    precision: str = "f32"

    @nn.compact
    def __call__(self, features: jax.Array, action: jax.Array) -> tuple[jax.Array, jax.Array]:
        x = jnp.concatenate([features, action], axis=-1)
        q1, q2 = (MLP(self.hidden, 1, precision=self.precision)(x) for _ in range(2))
        return q1[..., 0], q2[..., 0]


class StateEncoder(nn.Module):
    """φ(o): MLP -> latent -> LayerNorm -> tanh (the output head of the original's pixel encoder,
    after an MLP instead of its convolutions)."""

    hidden: tuple[int, ...]
    latent_dim: int
    precision: str = "f32"

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        return jnp.tanh(nn.LayerNorm()(MLP(self.hidden, self.latent_dim, precision=self.precision)(obs)))


class TaskEncoder(nn.Module):
    """ψ(id) -> θ: embedding table -> ReLU -> Linear -> ReLU -> Linear (the original's)."""

    num_ids: int
    embedding_dim: int
    hidden: int
    theta_dim: int
    precision: str = "f32"

    @nn.compact
    def __call__(self, member: jax.Array) -> jax.Array:
        x = nn.Embed(self.num_ids, self.embedding_dim)(member)
        return MLP((self.hidden,), self.theta_dim, precision=self.precision)(nn.relu(x))


class GaussianDynamics(nn.Module):
    """T(z, a, θ) -> (mean, std) of a diagonal Gaussian over the next latent. With `learn_std`
    off the model is deterministic (σ = 1, the original's), so W2 is the distance of means."""

    hidden: int
    latent_dim: int
    learn_std: bool
    std_min: float = 1e-4
    std_max: float = 10.0
    precision: str = "f32"

    @nn.compact
    def __call__(self, z: jax.Array, action: jax.Array, theta: jax.Array) -> tuple[jax.Array, jax.Array]:
        x = jnp.concatenate([z, action, theta], axis=-1)
        out = MLP((self.hidden, self.hidden), 2 * self.latent_dim if self.learn_std else self.latent_dim,
                  precision=self.precision)(x)
        if not self.learn_std:
            return out, jnp.ones_like(out)
        mean, raw = jnp.split(out, 2, axis=-1)
        return mean, self.std_min + (self.std_max - self.std_min) * nn.sigmoid(raw)


def _conv_kernel(module: nn.Module, name: str, cin: int, cout: int) -> tuple[jax.Array, jax.Array]:
    kernel = module.param(name, nn.initializers.lecun_normal(), (3, 3, cin, cout))
    return kernel, module.param(f"{name}_bias", nn.initializers.zeros, (cout,))


class PixelEncoder(nn.Module):
    """φ(o) on stacked frames (uint8 [..., H, W, 3k]), the original's: /255, conv 3×3 with
    `filters` filters (stride 2, then stride 1), ReLU after each, flatten, linear to the latent,
    LayerNorm, tanh. `gradient` picks the kernel-gradient formulation (hipjax.conv)."""

    filters: int
    layers: int
    latent_dim: int
    gradient: str = "patches"
    precision: str = "f32"

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        lead = obs.shape[:-3]
        x = obs.reshape((-1,) + obs.shape[-3:]).astype(jnp.float32) / 255.0
        for i in range(self.layers):
            kernel, bias = _conv_kernel(self, f"conv_{i}", x.shape[-1], self.filters)
            x = nn.relu(conv.conv2d(x, kernel, 2 if i == 0 else 1, self.gradient, self.precision) + bias)
        x = _dense(self.latent_dim, self.precision)(x.reshape(x.shape[0], -1))
        return jnp.tanh(nn.LayerNorm()(x)).reshape(lead + (self.latent_dim,))


def conv_output_side(image_size: int, layers: int) -> int:
    """Side of PixelEncoder's last feature map: stride 2, then layers − 1 of stride 1."""
    return (image_size - 3) // 2 + 1 - 2 * (layers - 1)


class PixelDecoder(nn.Module):
    """The original's reconstruction decoder (SAC-AE's): linear to `filters` maps of the
    encoder's last side, ReLU, transposed convs 3×3 of stride 1 with ReLU, and a last one of
    stride 2 to the frames' side, `channels` wide (the whole stack). Output in [-0.5, 0.5]
    units, unbounded."""

    filters: int
    layers: int
    image_size: int
    channels: int
    gradient: str = "patches"
    precision: str = "f32"

    @nn.compact
    def __call__(self, z: jax.Array) -> jax.Array:
        side = conv_output_side(self.image_size, self.layers)
        lead = z.shape[:-1]
        x = nn.relu(_dense(self.filters * side * side, self.precision)(z.reshape(-1, z.shape[-1])))
        x = x.reshape(-1, side, side, self.filters)
        for i in range(self.layers - 1):
            kernel, bias = _conv_kernel(self, f"deconv_{i}", self.filters, self.filters)
            x = nn.relu(conv.conv2d(conv.upsample_input(x, 3, 1), kernel, 1, self.gradient, self.precision) + bias)
        # Stride 2 back to the frames' side: output_padding 1 for an even side (84 -> 41 -> 84).
        first_side = (self.image_size - 3) // 2 + 1
        kernel, bias = _conv_kernel(self, f"deconv_{self.layers - 1}", self.filters, self.channels)
        x = conv.conv2d(conv.upsample_input(x, 3, 2, self.image_size - 2 * first_side - 1), kernel, 1,
                        self.gradient, self.precision) + bias
        return x.reshape(lead + x.shape[1:])
