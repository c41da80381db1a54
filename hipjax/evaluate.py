"""The paper's evaluations of agents with a task encoder, all inside compiled code:

- zero-shot: held-out members act with the mean θ of the training members (`theta_table`);
- few-shot: k transitions per member collected with the zero-shot policy, then θ alone is fitted
  on the model loss (φ, T, R, actor, critic frozen) and the policy is evaluated with it;
- model error: during that fit, T is unrolled in latent space on the next transitions of the
  same member for k = 5 and k = 100 steps; the average per-step error ‖ẑ_t − φ(o_t)‖ is recorded
  after each adaptation step (the paper's model-error-against-adaptation figure).

Nothing here crosses an episode: θ is fitted on (o_t, a_t, o'_t) with o'_t the true next
observation (before any auto-reset), and an unroll window that would run past an episode's end
is left out of the model error.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax

from hipjax.config import ConfigError
from hipjax.types import Transition

HORIZONS = (5, 100)


def collect(family, model, act, key, steps: int) -> Transition:
    """`steps` transitions of every member (one env each) under `act(obs, member, key)`, leaves
    [steps, M, ...]; episodes that end restart, and `next_obs` is always the true next observation."""
    members = jnp.arange(len(family.members))
    k_reset, k_roll = jax.random.split(key)
    state = family.reset_members(model, k_reset, members)

    def body(state, k):
        action = act(state.obs, state.member, k)
        nxt = family.step_members(model, state, action)
        return nxt, Transition(obs=state.obs, action=action, reward=nxt.reward, next_obs=nxt.next_obs,
                               terminated=nxt.terminated.astype(jnp.float32),
                               truncated=nxt.truncated.astype(jnp.float32), member=state.member)

    return jax.lax.scan(body, state, jax.random.split(k_roll, steps))[1]


def window_starts(done: jax.Array, k: int) -> jax.Array:
    """[L - k + 1, M] bool: whether the k transitions from each start lie in one episode, i.e. no
    episode ends before the window's last transition (done [L, M]: the transition ended one)."""
    ended = jnp.concatenate([jnp.zeros_like(done[:1], jnp.int32), jnp.cumsum(done.astype(jnp.int32), 0)], 0)
    starts = jnp.arange(done.shape[0] - k + 1)
    return (ended[starts + k - 1] - ended[starts]) == 0


def k_step_error(parts, agent, theta, z, z_next, action, k: int, done=None):
    """Mean over start points of the average per-step latent error of a k-step unroll of T.
    z, z_next [L, M, Z] encoded observations and true next observations, action [L, M, A],
    theta [M, θ], done [L, M] (None: one episode) -> [M]; windows that cross an episode's end are
    left out (NaN for a member with none left)."""
    length = action.shape[0]
    starts = jnp.arange(length - k + 1)

    def unroll(s):
        def step(z_hat, t):
            mean, _ = parts.dynamics.apply(agent.dynamics_params, z_hat, action[s + t], theta)
            return mean, jnp.linalg.norm(mean - z_next[s + t], axis=-1)

        _, errors = jax.lax.scan(step, z[s], jnp.arange(k))
        return errors.mean(0)

    errors = jax.vmap(unroll)(starts)                                        # [starts, M]
    valid = jnp.ones(errors.shape, bool) if done is None else window_starts(done, k)
    count = valid.sum(0)
    return jnp.where(count > 0, jnp.where(valid, errors, 0.0).sum(0) / jnp.maximum(count, 1), jnp.nan)


def adapt_theta(parts, agent, theta0, fit: Transition, held: Transition, steps: int, lr: float,
                horizons=HORIZONS):
    """Fits θ per member on the model loss of its own transitions `fit` ([K, M, ...]); returns the
    adapted θ [M, θ] and, on the member's next transitions `held`, the model error after each of
    the `steps` (+ the start) for each horizon, [steps + 1, M]."""
    if max(horizons) > held.action.shape[0]:
        raise ConfigError(f"model-error horizons {horizons} need at least {max(horizons)} evaluation "
                         f"transitions, got {held.action.shape[0]}")
    h = parts.h
    encode = lambda obs: parts.encode(agent.sac.encoder_params, obs)
    z, z_next = encode(fit.obs), encode(fit.next_obs)                        # [K, M, Z]
    z_held, z_held_next = encode(held.obs), encode(held.next_obs)
    held_done = jnp.maximum(held.terminated, held.truncated)

    def loss(theta):
        th = jnp.broadcast_to(theta, z.shape[:-1] + theta.shape[-1:])
        transition, reward_err = parts.per_sample_model_losses(
            agent.dynamics_params, agent.reward_params, z, fit.action, th, z_next, fit.reward)
        per = h.model_weight * transition + h.reward_weight * reward_err
        return per.mean(0).sum()   # members independent: the sum keeps each member's gradient its own

    def errors(theta):
        return jnp.stack([k_step_error(parts, agent, theta, z_held, z_held_next, held.action, k, held_done)
                          for k in horizons])

    opt = optax.adam(lr)

    def body(carry, _):
        theta, opt_state = carry
        updates, opt_state = opt.update(jax.grad(loss)(theta), opt_state)
        theta = optax.apply_updates(theta, updates)
        return (theta, opt_state), errors(theta)

    (theta, _), curve = jax.lax.scan(body, (theta0, opt.init(theta0)), None, length=steps)
    curve = jnp.concatenate([errors(theta0)[None], curve], 0)               # [steps + 1, H, M]
    return theta, {f"model_error_k{k}": curve[:, i] for i, k in enumerate(horizons)}
