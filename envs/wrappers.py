"""Episode wrappers as pure functions on one env: action repeat, time limit, sticky
observations, auto-reset. `Family` composes them inside its vmapped step."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def repeat_action(physics_step, env, action, repeat: int):
    """Applies `action` for `repeat` control steps; rewards are summed.

    Returns (env, reward, failed). `failed` marks a physics blow-up (NaN state), the only way a
    DMC episode terminates; its reward is zeroed so no NaN reaches the replay."""

    def body(carry, _):
        env, total = carry
        env = physics_step(env, action)
        return (env, total + env.reward), None

    (env, reward), _ = jax.lax.scan(body, (env, jnp.zeros((), jnp.float32)), None, length=repeat)
    failed = (env.done > 0) | ~jnp.isfinite(reward) | ~jnp.all(jnp.isfinite(env.obs))
    reward = jnp.where(failed, 0.0, reward)
    env = env.replace(obs=jnp.where(failed, 0.0, env.obs))
    return env, reward, failed


def time_limit(failed, t, episode_length: int):
    """(terminated, truncated, t + 1): truncation is the time limit and is kept apart from
    termination, so a learner bootstraps through it."""
    t = t + 1
    terminated = failed
    truncated = (t >= episode_length) & ~terminated
    return terminated, truncated, t


def sticky_observation(key, obs, previous_seen, p: float):
    """With probability p the new observation (a pytree: state, frame or both) is dropped and
    the previous one is seen again (the paper's relaxation of the block assumption)."""
    if p == 0.0:
        return obs
    stick = jax.random.uniform(key) < p
    return jax.tree.map(lambda new, old: jnp.where(stick, old, new), obs, previous_seen)


def auto_reset(stepped, fresh, done):
    """Where `done`, continue from `fresh` (a new episode) but keep the transition's reward,
    flags and `next_obs`, so the finished transition can still be stored."""
    select = lambda a, b: jnp.where(jnp.reshape(done, done.shape + (1,) * (jnp.ndim(a) - done.ndim)), a, b)
    env = jax.tree.map(select, fresh.env, stepped.env)
    return stepped.replace(env=env, obs=jax.tree.map(select, fresh.obs, stepped.obs),
                           t=jnp.where(done, 0, stepped.t), key=stepped.key)
