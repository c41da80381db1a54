"""Every evaluation, inside compiled code: rollouts of a policy on the eight members, and the
paper's evaluations of agents with a task encoder.

- returns: each member's mean return over `eval_episodes` episodes of the deterministic policy;
- zero-shot: held-out members act with the mean θ of the training members (`theta_table`);
- adaptation (the algorithm's `adapt` hook): for HiP-BMDP, few-shot θ: k transitions per member
  collected with the zero-shot policy, then θ alone is fitted on the model loss (φ, T, R, actor,
  critic frozen) and the policy is evaluated with it;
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
import numpy as np
import optax

from hipjax import distributed
from hipjax.config import ConfigError
from hipjax.optim import gradient_step
from hipjax.types import Transition

HORIZONS = (5, 100)


def collect(family, model, act, key, steps: int) -> Transition:
    """`steps` transitions of every member (one env each) under `act(obs, member, key)`, leaves
    [steps, M, ...]; episodes that end restart, and `next_obs` is always the true next observation."""
    return collect_online(family, model, lambda carry, obs, member, k: act(obs, member, k),
                          lambda carry, tr: carry, (), key, steps)[1]


def collect_online(family, model, act, observe, carry, key, steps: int):
    """`collect` for a policy that adapts while it acts: act(carry, obs, member, key) -> action,
    then carry = observe(carry, transition) after each step. Returns (carry, transitions [steps, M, ...])."""
    members = jnp.arange(len(family.members))
    k_reset, k_roll = jax.random.split(key)
    state = family.reset_members(model, k_reset, members)

    def body(loop, k):
        state, carry = loop
        action = act(carry, state.obs, state.member, k)
        nxt = family.step_members(model, state, action)
        tr = Transition(obs=state.obs, action=action, reward=nxt.reward, next_obs=nxt.next_obs,
                        terminated=nxt.terminated.astype(jnp.float32), truncated=nxt.truncated.astype(jnp.float32),
                        member=state.member)
        return (nxt, observe(carry, tr)), tr

    (_, carry), data = jax.lax.scan(body, (state, carry), jax.random.split(k_roll, steps))
    return carry, data


def window_starts(done: jax.Array, k: int) -> jax.Array:
    """[L - k + 1, M] bool: whether the k transitions from each start lie in one episode, i.e. no
    episode ends before the window's last transition (done [L, M]: the transition ended one)."""
    ended = jnp.concatenate([jnp.zeros_like(done[:1], jnp.int32), jnp.cumsum(done.astype(jnp.int32), 0)], 0)
    starts = jnp.arange(done.shape[0] - k + 1)
    return (ended[starts + k - 1] - ended[starts]) == 0


def k_step_error(model, agent, theta, z, z_next, action, k: int, done=None):
    """Mean over start points of the average per-step latent error of a k-step unroll of T.
    z, z_next [L, M, Z] encoded observations and true next observations, action [L, M, A],
    theta [M, θ], done [L, M] (None: one episode) -> [M]; windows that cross an episode's end are
    left out (NaN for a member with none left)."""
    length = action.shape[0]
    starts = jnp.arange(length - k + 1)

    def unroll(s):
        def step(z_hat, t):
            mean, _ = model.dynamics.apply(agent.dynamics_params, z_hat, action[s + t], theta)
            return mean, jnp.linalg.norm(mean - z_next[s + t], axis=-1)

        _, errors = jax.lax.scan(step, z[s], jnp.arange(k))
        return errors.mean(0)

    errors = jax.vmap(unroll)(starts)                                        # [starts, M]
    valid = jnp.ones(errors.shape, bool) if done is None else window_starts(done, k)
    count = valid.sum(0)
    return jnp.where(count > 0, jnp.where(valid, errors, 0.0).sum(0) / jnp.maximum(count, 1), jnp.nan)


def adapt_theta(model, agent, theta0, fit: Transition, held: Transition, steps: int, lr: float,
                horizons=HORIZONS):
    """Fits θ per member on the model loss of its own transitions `fit` ([K, M, ...]); returns the
    adapted θ [M, θ] and, on the member's next transitions `held`, the model error after each of
    the `steps` (+ the start) for each horizon, [steps + 1, M]."""
    if max(horizons) > held.action.shape[0]:
        raise ConfigError(f"model-error horizons {horizons} need at least {max(horizons)} evaluation "
                         f"transitions, got {held.action.shape[0]}")
    h = model.h
    encode = lambda obs: model.encode(agent.sac.encoder_params, obs)
    z, z_next = encode(fit.obs), encode(fit.next_obs)                        # [K, M, Z]
    z_held, z_held_next = encode(held.obs), encode(held.next_obs)
    held_done = jnp.maximum(held.terminated, held.truncated)

    def loss(theta):
        th = jnp.broadcast_to(theta, z.shape[:-1] + theta.shape[-1:])
        transition, reward_err = model.per_sample_model_losses(
            agent.dynamics_params, agent.reward_params, z, fit.action, th, z_next, fit.reward)
        per = h.model_weight * transition + h.reward_weight * reward_err
        return per.mean(0).sum()   # members independent: the sum keeps each member's gradient its own

    def errors(theta):
        return jnp.stack([k_step_error(model, agent, theta, z_held, z_held_next, held.action, k, held_done)
                          for k in horizons])

    opt = optax.adam(lr)

    def body(carry, _):
        theta, opt_state = carry
        theta, opt_state = gradient_step(opt, jax.grad(loss)(theta), opt_state, theta)
        return (theta, opt_state), errors(theta)

    (theta, _), curve = jax.lax.scan(body, (theta0, opt.init(theta0)), None, length=steps)
    curve = jnp.concatenate([errors(theta0)[None], curve], 0)               # [steps + 1, H, M]
    return theta, {f"model_error_k{k}": curve[:, i] for i, k in enumerate(horizons)}


def check_unroll_window(config, episode_length: int) -> None:
    """The model error unrolls T over the collected transitions [k, k + H) after the k few-shot
    ones (H the longest horizon), all from one rollout started at a reset: an episode that
    ends inside that window (a time limit at a multiple of the episode length) would leave no
    valid window, and the error would be NaN. Refused here, by name, before any compile."""
    k, horizon = config.hipbmdp.fewshot_transitions, max(HORIZONS)
    ends = range(episode_length - 1, k + horizon - 1, episode_length)      # transitions that end one
    inside = [t for t in ends if k <= t <= k + horizon - 2]
    if inside:
        raise ConfigError(
            f"{config.algo}'s evaluation unrolls the latent model {horizon} steps over the collected transitions "
            f"[{k}, {k + horizon}) after the {k} few-shot ones, but episodes of {episode_length} agent steps end "
            f"inside that window (after transition {inside[0]}); use an env.episode_length of at least "
            f"{k + horizon} (or dividing {k} and at least {horizon}), or set hipbmdp.fewshot_transitions "
            f"to a multiple of the episode length")


def fewshot_theta(model, agent, rollouts: Rollouts, key):
    """HiP-BMDP's `adapt` hook: collect `fewshot_transitions` (+ the longest horizon, for the
    model error) per member with the stochastic zero-shot policy, fit θ on the first ones;
    returns the policy acting with the fitted θ and the records (θ tables, model-error curves)."""
    h = model.h
    sample = lambda obs, member, k: model.act(agent, obs, member, k, False)
    data = rollouts.collect(sample, key, h.fewshot_transitions + max(HORIZONS))
    k = h.fewshot_transitions
    theta0 = model.theta_table(agent)
    theta, curves = adapt_theta(model, agent, theta0, jax.tree.map(lambda x: x[:k], data),
                                jax.tree.map(lambda x: x[k:], data), h.fewshot_steps, h.fewshot_lr)
    policy = lambda obs, member, k: model.act(agent, obs, member, k, True, theta_table=theta)
    return policy, {**curves, "theta": theta0, "theta_fewshot": theta}


class Rollouts:
    """Episodes of a policy on every member of a family: `returns` over `episodes` deterministic
    episodes per member, `collect` for the transitions an adaptation reads."""

    def __init__(self, family, episodes: int):
        self.family, self.episodes = family, episodes
        # One flat axis of members × episodes (member-major) rather than a nested vmap: the
        # collection steps [members] the same way, so JAX traces and batches the MJX step for
        # both once (tracing MJX dominates the build of a program).
        self.members = np.repeat(np.arange(len(family.members)), episodes)
        self.model, _ = family.members_model(self.members)

    def returns(self, policy, key) -> jax.Array:
        """Mean return per member [M] under policy(obs, member, key)."""
        fam = self.family
        k_reset, k_act = jax.random.split(key)
        state = fam.reset_members(self.model, k_reset, self.members)

        def body(carry, k):
            state, total, alive = carry
            # One episode per env: nothing to reset.
            state = fam.step_members(self.model, state, policy(state.obs, state.member, k), auto_reset=False)
            total = total + jnp.where(alive, state.reward, 0.0)
            alive = alive & ~(state.terminated | state.truncated)
            return (state, total, alive), None

        zeros = jnp.zeros(state.t.shape, jnp.float32)
        (_, total, _), _ = jax.lax.scan(body, (state, zeros, jnp.ones(state.t.shape, bool)),
                                        jax.random.split(k_act, fam.episode_length))
        return total.reshape(len(fam.members), self.episodes).mean(axis=1)

    def collect(self, policy, key, steps: int) -> Transition:
        return collect(self.family, self.family.model, policy, key, steps)


def evaluate_seed(algo, rollouts: Rollouts, agent, key) -> dict:
    """One seed: returns per member [8] of the deterministic policy (zero-shot for held-out
    members) and, for an algorithm with an `adapt` hook, of the adapted policy ("fewshot_returns")
    with the hook's records."""
    k_zero, k_adapt, k_adapted = jax.random.split(key, 3)
    acting = algo.init_acting(agent, jnp.asarray(rollouts.members), jax.random.fold_in(k_zero, 1))
    act = lambda obs, member, k: algo.act(agent, obs, member, k, True, acting)
    out = {"returns": rollouts.returns(act, k_zero)}
    if algo.adapt is None:
        return out
    policy, records = algo.adapt(agent, rollouts, k_adapt)
    return {**out, "fewshot_returns": rollouts.returns(policy, k_adapted), **records}


def evaluate(algo_for, rollouts: Rollouts, state) -> dict:
    """Every run of a train state, runs vmapped (one run without the axis); the keys depend on
    the loop step only.
    `algo_for(hyper)` is the algorithm of a run with its swept values (`Program.algo_for`)."""
    keys = jax.vmap(lambda k: jax.random.fold_in(k, state.step))(state.seeds.key)
    one_run = lambda agent, key, hyper: evaluate_seed(algo_for(hyper), rollouts, agent, key)
    return distributed.over_runs(one_run, keys.shape[0])(state.seeds.agent, keys, state.seeds.hyper)
