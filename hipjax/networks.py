"""Flax modules. Each takes any feature vector, so an agent may feed raw observations (SAC) or
[φ(o), θ] (HiP-BMDP) to the same actor and critic."""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp


# The original (SAC-AE, mtrl) initialises linear layers orthogonally. Orthogonal init needs a
# LAPACK QR, which on jaxlib 0.10.2's CPU backend takes ~0.2 s per 256x256 matrix and, vmapped
# over seeds inside a jitted init, intermittently never returned (all XLA threads idle in a
# futex wait). So: fan-in variance scaling (LeCun normal), zero bias.
def _dense(features: int) -> nn.Dense:
    return nn.Dense(features, kernel_init=nn.initializers.lecun_normal(), bias_init=nn.initializers.zeros)


class MLP(nn.Module):
    hidden: tuple[int, ...]
    out: int
    activate_final: bool = False

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for width in self.hidden:
            x = nn.relu(_dense(width)(x))
        x = _dense(self.out)(x)
        return nn.relu(x) if self.activate_final else x


class TanhGaussianActor(nn.Module):
    """(mean, log_std) of the Gaussian before the tanh squashing."""

    hidden: tuple[int, ...]
    action_size: int
    log_std_min: float
    log_std_max: float

    @nn.compact
    def __call__(self, features: jax.Array) -> tuple[jax.Array, jax.Array]:
        mean, raw = jnp.split(MLP(self.hidden, 2 * self.action_size)(features), 2, axis=-1)
        # A smooth squashing rather than a clip keeps a gradient at the bounds (original's choice).
        log_std = self.log_std_min + 0.5 * (self.log_std_max - self.log_std_min) * (jnp.tanh(raw) + 1)
        return mean, log_std


class TwinCritic(nn.Module):
    """Two independent Q heads; the minimum of both curbs over-estimation."""

    hidden: tuple[int, ...]

    @nn.compact
    def __call__(self, features: jax.Array, action: jax.Array) -> tuple[jax.Array, jax.Array]:
        x = jnp.concatenate([features, action], axis=-1)
        return MLP(self.hidden, 1)(x)[..., 0], MLP(self.hidden, 1)(x)[..., 0]


class StateEncoder(nn.Module):
    """φ(o): MLP -> latent -> LayerNorm -> tanh (the output head of the original's pixel encoder,
    after an MLP instead of its convolutions)."""

    hidden: tuple[int, ...]
    latent_dim: int

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        return jnp.tanh(nn.LayerNorm()(MLP(self.hidden, self.latent_dim)(obs)))


class TaskEncoder(nn.Module):
    """ψ(id) -> θ: embedding table -> ReLU -> Linear -> ReLU -> Linear (the original's)."""

    num_ids: int
    embedding_dim: int
    hidden: int
    theta_dim: int

    @nn.compact
    def __call__(self, member: jax.Array) -> jax.Array:
        x = nn.Embed(self.num_ids, self.embedding_dim)(member)
        return MLP((self.hidden,), self.theta_dim)(nn.relu(x))


class GaussianDynamics(nn.Module):
    """T(z, a, θ) -> (mean, std) of a diagonal Gaussian over the next latent. With `learn_std`
    off the model is deterministic (σ = 1, the original's), so W2 is the distance of means."""

    hidden: int
    latent_dim: int
    learn_std: bool
    std_min: float = 1e-4
    std_max: float = 10.0

    @nn.compact
    def __call__(self, z: jax.Array, action: jax.Array, theta: jax.Array) -> tuple[jax.Array, jax.Array]:
        x = jnp.concatenate([z, action, theta], axis=-1)
        out = MLP((self.hidden, self.hidden), 2 * self.latent_dim if self.learn_std else self.latent_dim)(x)
        if not self.learn_std:
            return out, jnp.ones_like(out)
        mean, raw = jnp.split(out, 2, axis=-1)
        return mean, self.std_min + (self.std_max - self.std_min) * nn.sigmoid(raw)
