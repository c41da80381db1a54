"""Pure loss pieces shared by the agents."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp

_HALF_LOG_2PI = 0.5 * jnp.log(2 * jnp.pi)


def _log1m_tanh_sq(u: jax.Array) -> jax.Array:
    # log(1 - tanh(u)^2) without the cancellation that makes the naive form -inf for |u| >~ 9.
    return 2.0 * (jnp.log(2.0) - u - jax.nn.softplus(-2.0 * u))


def _log_prob(u: jax.Array, noise: jax.Array, log_std: jax.Array) -> jax.Array:
    return jnp.sum(-0.5 * noise ** 2 - log_std - _HALF_LOG_2PI - _log1m_tanh_sq(u), axis=-1)


def tanh_gaussian_log_prob(action_pre_tanh: jax.Array, mean: jax.Array, log_std: jax.Array) -> jax.Array:
    """log density of tanh(u), u ~ N(mean, exp(log_std)^2), at u = action_pre_tanh; sums the last axis."""
    chex.assert_equal_shape([action_pre_tanh, mean, log_std])
    return _log_prob(action_pre_tanh, (action_pre_tanh - mean) * jnp.exp(-log_std), log_std)


def tanh_gaussian_sample_and_log_prob(key: jax.Array, mean: jax.Array,
                                      log_std: jax.Array) -> tuple[jax.Array, jax.Array]:
    """A reparameterised sample a = tanh(mean + std·ε) and its log density, shape mean.shape[:-1]."""
    chex.assert_equal_shape([mean, log_std])
    noise = jax.random.normal(key, mean.shape, mean.dtype)
    u = mean + jnp.exp(log_std) * noise
    # The Gaussian term from ε itself: (u - mean)/std loses precision when std is ~e^-10.
    return jnp.tanh(u), _log_prob(u, noise, log_std)


def soft_bellman_target(reward: jax.Array, terminated: jax.Array, next_q1: jax.Array, next_q2: jax.Array,
                        next_log_prob: jax.Array, alpha: jax.Array, discount: float) -> jax.Array:
    """r + γ(1 - terminated)(min Q'(s', a') - α log π(a'|s')). Truncation is deliberately absent:
    a time-limited transition's next_obs is the true next observation, so it bootstraps."""
    chex.assert_equal_shape([reward, terminated, next_q1, next_q2, next_log_prob])
    next_value = jnp.minimum(next_q1, next_q2) - alpha * next_log_prob
    return reward + discount * (1.0 - terminated) * next_value


def polyak(target, online, tau):
    """tau·online + (1 - tau)·target, leaf by leaf."""
    return jax.tree.map(lambda t, o: tau * o + (1.0 - tau) * t, target, online)
