"""The paper's evaluations of agents with a task encoder, all inside compiled code:

- zero-shot: held-out members act with the mean θ of the training members (`theta_table`);
- few-shot: k transitions per member collected with the zero-shot policy, then θ alone is fitted
  on the model loss (φ, T, R, actor, critic frozen) and the policy is evaluated with it;
- model error: during that fit, T is unrolled in latent space on the next transitions of the
  same member for k = 5 and k = 100 steps; the average per-step error ‖ẑ_t − φ(o_t)‖ is recorded
  after each adaptation step (the paper's model-error-against-adaptation figure).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax

HORIZONS = (5, 100)


def collect(family, model, act, key, steps: int):
    """`steps` transitions of every member (one env each) under `act(obs, member, key)`:
    obs [steps + 1, M, O], action [steps, M, A], reward [steps, M]."""
    members = jnp.arange(len(family.members))
    k_reset, k_roll = jax.random.split(key)
    state = family.reset_members(model, k_reset, members)

    def body(state, k):
        action = act(state.obs, state.member, k)
        nxt = family.step_members(model, state, action)
        return nxt, (state.obs, action, nxt.reward, nxt.next_obs)

    _, (obs, action, reward, next_obs) = jax.lax.scan(body, state, jax.random.split(k_roll, steps))
    return jnp.concatenate([obs, next_obs[-1:]], 0), action, reward


def k_step_error(parts, agent, theta, z, action, k: int):
    """Mean over start points of the average per-step latent error of a k-step unroll of T.
    z [L + 1, M, Z] encoded observations, action [L, M, A], theta [M, θ] -> [M]."""
    length = action.shape[0]
    starts = jnp.arange(length - k + 1)

    def unroll(s):
        def step(z_hat, t):
            mean, _ = parts.dynamics.apply(agent.dynamics_params, z_hat, action[s + t], theta)
            return mean, jnp.linalg.norm(mean - z[s + t + 1], axis=-1)

        _, errors = jax.lax.scan(step, z[s], jnp.arange(k))
        return errors.mean(0)

    return jax.vmap(unroll)(starts).mean(0)


def adapt_theta(parts, agent, theta0, obs, action, reward, eval_obs, eval_action, steps: int, lr: float,
                horizons=HORIZONS):
    """Fits θ per member on the model loss of its own transitions; returns the adapted θ [M, θ]
    and the model error after each of the `steps` (+ the start) for each horizon, [steps + 1, M]."""
    if max(horizons) > eval_action.shape[0]:
        raise ValueError(f"model-error horizons {horizons} need at least {max(horizons)} evaluation "
                         f"transitions, got {eval_action.shape[0]}")
    h = parts.h
    z = parts.encoder.apply(agent.encoder_params, obs)                      # [K + 1, M, Z]
    z_eval = parts.encoder.apply(agent.encoder_params, eval_obs)

    def loss(theta):
        th = jnp.broadcast_to(theta, z[:-1].shape[:-1] + theta.shape[-1:])
        transition, reward_err = parts.per_sample_model_losses(
            agent.dynamics_params, agent.reward_params, z[:-1], action, th, z[1:], reward)
        per = h.model_weight * transition + h.reward_weight * reward_err
        return per.mean(0).sum()   # members independent: the sum keeps each member's gradient its own

    def errors(theta):
        return jnp.stack([k_step_error(parts, agent, theta, z_eval, eval_action, k) for k in horizons])

    opt = optax.adam(lr)

    def body(carry, _):
        theta, opt_state = carry
        updates, opt_state = opt.update(jax.grad(loss)(theta), opt_state)
        theta = optax.apply_updates(theta, updates)
        return (theta, opt_state), errors(theta)

    (theta, _), curve = jax.lax.scan(body, (theta0, opt.init(theta0)), None, length=steps)
    curve = jnp.concatenate([errors(theta0)[None], curve], 0)               # [steps + 1, H, M]
    return theta, {f"model_error_k{k}": curve[:, i] for i, k in enumerate(horizons)}
