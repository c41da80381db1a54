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


def tanh_gaussian_sample(key: jax.Array, mean: jax.Array,
                         log_std: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """A reparameterised sample a = tanh(u), u = mean + std·ε: (a, u, log density of a)."""
    chex.assert_equal_shape([mean, log_std])
    noise = jax.random.normal(key, mean.shape, mean.dtype)
    u = mean + jnp.exp(log_std) * noise
    # The Gaussian term from ε itself: (u - mean)/std loses precision when std is ~e^-10.
    return jnp.tanh(u), u, _log_prob(u, noise, log_std)


def tanh_gaussian_sample_and_log_prob(key: jax.Array, mean: jax.Array,
                                      log_std: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(a, log density of a) of `tanh_gaussian_sample`."""
    action, _, log_prob = tanh_gaussian_sample(key, mean, log_std)
    return action, log_prob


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


def w2_diagonal_gaussians(mean1: jax.Array, std1: jax.Array, mean2: jax.Array, std2: jax.Array) -> jax.Array:
    """2-Wasserstein distance between N(m1, diag σ1²) and N(m2, diag σ2²) over the last axis:
    W2² = ‖m1 − m2‖² + ‖σ1 − σ2‖² (the general ‖Σ1^½ − Σ2^½‖_F² term for commuting covariances)."""
    chex.assert_equal_shape([mean1, std1, mean2, std2])
    sq = jnp.sum((mean1 - mean2) ** 2, axis=-1) + jnp.sum((std1 - std2) ** 2, axis=-1)
    return _safe_sqrt(sq)


def _safe_sqrt(x: jax.Array) -> jax.Array:
    # sqrt has an infinite derivative at 0; a pair of equal embeddings must not produce NaN.
    safe = jnp.where(x > 0, x, 1.0)
    return jnp.where(x > 0, jnp.sqrt(safe), 0.0)


def euclidean_distance(x: jax.Array, y: jax.Array) -> jax.Array:
    return _safe_sqrt(jnp.sum((x - y) ** 2, axis=-1))


def task_bisim_loss(theta1: jax.Array, theta2: jax.Array, w2: jax.Array) -> jax.Array:
    """MSE(‖ψ(I1) − ψ(I2)‖₂, W2(T(·, ψ(I1)), T(·, ψ(I2)))) with the W2 term a fixed target: the
    task embedding's distances are pulled towards the dynamics' distances, not the reverse."""
    chex.assert_rank([theta1, theta2, w2], [2, 2, 1])
    return jnp.mean((euclidean_distance(theta1, theta2) - jax.lax.stop_gradient(w2)) ** 2)


def task_bisim_loss_batch_frobenius(theta1: jax.Array, theta2: jax.Array, w2: jax.Array) -> jax.Array:
    """The original code's form: (‖Θ1 − Θ2‖_F − ‖w2‖₂)², one norm over the whole batch of N pairs.
    With d the per-pair θ distances, this is (‖d‖ − ‖w2‖)² ≤ ‖d − w2‖² = N·task_bisim_loss,
    with equality when d and w2 are proportional."""
    chex.assert_rank([theta1, theta2, w2], [2, 2, 1])
    frobenius = _safe_sqrt(jnp.sum((theta1 - theta2) ** 2))
    return (frobenius - jax.lax.stop_gradient(_safe_sqrt(jnp.sum(w2 ** 2)))) ** 2


def gaussian_nll(mean: jax.Array, std: jax.Array, target: jax.Array) -> jax.Array:
    """Per sample diagonal Gaussian negative log-likelihood, averaged over the last axis (the
    scale of a per-dimension MSE), constant dropped."""
    chex.assert_equal_shape([mean, std, target])
    return jnp.mean(0.5 * ((target - mean) / std) ** 2 + jnp.log(std), axis=-1)


def dequantised_frames(key: jax.Array, frames: jax.Array, bits: int = 5) -> jax.Array:
    """The reconstruction target of SAC-AE and the original: uint8 frames quantised to `bits`
    bits, uniform noise within each bin, shifted to [-0.5, 0.5)."""
    bins = 2 ** bits
    x = jnp.floor(frames.astype(jnp.float32) / 2 ** (8 - bits)) / bins
    return x + jax.random.uniform(key, frames.shape) / bins - 0.5
