"""Flax modules. Each takes any feature vector, so an agent may feed raw observations (SAC) or
[φ(o), θ] (HiP-BMDP) to the same actor and critic."""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

# The original (SAC-AE, mtrl) initialises every linear layer orthogonally with zero bias.
def _dense(features: int) -> nn.Dense:
    return nn.Dense(features, kernel_init=nn.initializers.orthogonal(), bias_init=nn.initializers.zeros)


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
