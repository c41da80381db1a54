"""Multi-task SAC (the paper's SAC baseline): an encoder φ, twin critics, tanh-Gaussian actor,
learned temperature. It never sees the member id; a [T, B] batch is just T·B transitions.

The encoder is SAC-AE's structure, the one the paper's baselines share with HiP-BMDP: φ(o) is
trained by the critic loss (its own Adam at the critic's rate), the actor reads φ(o) with the
gradient stopped, the target critic reads a Polyak-averaged target φ (τ = `encoder_tau`).
`encoder="none"` feeds raw observations instead. Agents built on these helpers (HiP-BMDP,
PCGrad, GradNorm, Distral) get the same encoder; HiP-BMDP appends a `context` (its θ, with the
gradient stopped) to φ(o).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import chex
import jax
import jax.numpy as jnp
import optax
from flax import struct

from hipjax import losses
from hipjax.algorithms import Algorithm
from hipjax.config import SACConfig
from hipjax.networks import PixelEncoder, StateEncoder, TanhGaussianActor, TwinCritic
from hipjax.optim import gradient_step
from hipjax.schedule import cond_or_zero_metrics, periodic, when
from hipjax.types import Transition, check_update_batch


@struct.dataclass
class SACState:
    actor_params: dict
    critic_params: dict
    target_critic_params: dict
    log_alpha: jax.Array            # [] float32
    actor_opt_state: optax.OptState
    critic_opt_state: optax.OptState
    alpha_opt_state: optax.OptState
    encoder_params: Any             # {} with encoder="none"
    target_encoder_params: Any
    encoder_opt_state: optax.OptState
    # Static: the actor's output width and the target entropy -action_size depend on it.
    action_size: int = struct.field(pytree_node=False)


def _networks(cfg: SACConfig, action_size: int) -> tuple[TanhGaussianActor, TwinCritic]:
    return (TanhGaussianActor(cfg.hidden, action_size, cfg.log_std_min, cfg.log_std_max, cfg.precision),
            TwinCritic(cfg.hidden, cfg.precision))


def _optimizers(cfg: SACConfig):
    return (optax.adam(cfg.actor_lr), optax.adam(cfg.critic_lr),
            optax.adam(cfg.alpha_lr, b1=cfg.alpha_beta1))


def _encoder_optimizer(cfg: SACConfig):
    # The critic loss's step on φ, at the critic's rate (SAC-AE: φ is in the critic's optimiser).
    return optax.adam(cfg.critic_lr)


def is_frames(obs_dtype) -> bool:
    """Stacked camera frames arrive as uint8; state vectors as floats."""
    return jnp.dtype(obs_dtype) == jnp.uint8


def encoder_kind(cfg: SACConfig, obs_dtype) -> str:
    """`sac.encoder`, or with "auto" the observation's own: conv for frames, mlp for state."""
    if cfg.encoder != "auto":
        return cfg.encoder
    return "conv" if is_frames(obs_dtype) else "mlp"


def encoder_module(cfg: SACConfig, obs_dtype=jnp.float32):
    if encoder_kind(cfg, obs_dtype) == "conv":
        return PixelEncoder(cfg.conv_filters, cfg.conv_layers, cfg.latent_dim, cfg.conv_gradient, cfg.precision)
    return StateEncoder(cfg.encoder_hidden, cfg.latent_dim, cfg.precision)


def feature_size(cfg: SACConfig, obs_spec: jax.ShapeDtypeStruct) -> int:
    """Width of φ(o): the latent, or the observation itself without an encoder."""
    return obs_spec.shape[-1] if encoder_kind(cfg, obs_spec.dtype) == "none" else cfg.latent_dim


def init_encoder(key: jax.Array, obs_spec: jax.ShapeDtypeStruct, cfg: SACConfig):
    if encoder_kind(cfg, obs_spec.dtype) == "none":
        return {}
    return encoder_module(cfg, obs_spec.dtype).init(key, jnp.zeros((1,) + tuple(obs_spec.shape), obs_spec.dtype))


def encode(cfg: SACConfig, encoder_params, obs: jax.Array) -> jax.Array:
    """φ(o) [..., F]."""
    if encoder_kind(cfg, obs.dtype) == "none":
        return obs
    return encoder_module(cfg, obs.dtype).apply(encoder_params, obs)


def features(cfg: SACConfig, encoder_params, obs: jax.Array, context: jax.Array | None = None) -> jax.Array:
    """[φ(o), stop_gradient(context)]: what actor and critic read."""
    z = encode(cfg, encoder_params, obs)
    return z if context is None else jnp.concatenate([z, jax.lax.stop_gradient(context)], -1)


def init(key: jax.Array, obs_spec: jax.ShapeDtypeStruct, action_size: int, cfg: SACConfig,
         context_size: int = 0) -> SACState:
    """Networks for observations of `obs_spec` (one observation's shape and dtype), plus
    `context_size` extra features."""
    actor, critic = _networks(cfg, action_size)
    actor_key, critic_key, encoder_key = jax.random.split(key, 3)
    width = feature_size(cfg, obs_spec) + context_size
    feats, action = jnp.zeros((1, width)), jnp.zeros((1, action_size))
    actor_params = actor.init(actor_key, feats)
    critic_params = critic.init(critic_key, feats, action)
    encoder_params = init_encoder(encoder_key, obs_spec, cfg)
    log_alpha = jnp.log(jnp.float32(cfg.init_temperature))
    actor_opt, critic_opt, alpha_opt = _optimizers(cfg)
    return SACState(actor_params=actor_params, critic_params=critic_params,
                    target_critic_params=critic_params, log_alpha=log_alpha,
                    actor_opt_state=actor_opt.init(actor_params),
                    critic_opt_state=critic_opt.init(critic_params),
                    alpha_opt_state=alpha_opt.init(log_alpha),
                    encoder_params=encoder_params, target_encoder_params=encoder_params,
                    encoder_opt_state=_encoder_optimizer(cfg).init(encoder_params), action_size=action_size)


def actor_features(agent: SACState, cfg: SACConfig, obs: jax.Array, context: jax.Array | None = None) -> jax.Array:
    """What the actor reads: φ(o) of the online encoder with the gradient stopped (the original's
    detach: the actor does not train the encoder)."""
    return jax.lax.stop_gradient(features(cfg, agent.encoder_params, obs, context))


def act(agent: SACState, cfg: SACConfig, obs: jax.Array, key: jax.Array, deterministic: bool,
        context: jax.Array | None = None) -> jax.Array:
    """Actions [..., A] in (-1, 1) for observations [..., O]; `deterministic` is a Python bool."""
    actor, _ = _networks(cfg, agent.action_size)
    mean, log_std = actor.apply(agent.actor_params, actor_features(agent, cfg, obs, context))
    if deterministic:
        return jnp.tanh(mean)
    return losses.tanh_gaussian_sample_and_log_prob(key, mean, log_std)[0]


def critic_loss_fn(critic_params, agent: SACState, cfg: SACConfig, obs: jax.Array, action: jax.Array,
                   reward: jax.Array, terminated: jax.Array, next_obs: jax.Array, key: jax.Array,
                   encoder_params=None, context: jax.Array | None = None,
                   next_context: jax.Array | None = None) -> tuple[jax.Array, jax.Array]:
    """Sum of both critics' MSE to the soft Bellman target; returns (loss, mean Q).
    obs/next_obs [N, ...], action [N, A], reward/terminated [N], context [N, C] or None.
    Differentiable in `critic_params` and `encoder_params` (default: the agent's); the target
    reads the target critic on the target encoder's φ(o'), a' ~ π(·|φ(o')) of the online one."""
    chex.assert_rank([action, reward, terminated], [2, 1, 1])
    chex.assert_equal_shape_prefix([obs, action, reward, terminated, next_obs], 1)
    chex.assert_equal_shape([obs, next_obs])
    encoder_params = agent.encoder_params if encoder_params is None else encoder_params
    actor, critic = _networks(cfg, agent.action_size)
    next_action, next_log_prob = losses.tanh_gaussian_sample_and_log_prob(
        key, *actor.apply(agent.actor_params, actor_features(agent, cfg, next_obs, next_context)))
    next_features = jax.lax.stop_gradient(features(cfg, agent.target_encoder_params, next_obs, next_context))
    next_q1, next_q2 = critic.apply(agent.target_critic_params, next_features, next_action)
    target = jax.lax.stop_gradient(losses.soft_bellman_target(
        reward, terminated, next_q1, next_q2, next_log_prob, jnp.exp(agent.log_alpha), cfg.discount))
    q1, q2 = critic.apply(critic_params, features(cfg, encoder_params, obs, context), action)
    loss = jnp.mean((q1 - target) ** 2) + jnp.mean((q2 - target) ** 2)
    return loss, 0.5 * jnp.mean(q1 + q2)


def actor_loss_fn(actor_params, agent: SACState, cfg: SACConfig, features: jax.Array,
                  key: jax.Array) -> tuple[jax.Array, jax.Array]:
    """mean(α logπ - min Q); returns (loss, logπ [N]). Differentiated in actor_params only, so
    α and the critic (read from `agent`) stay fixed."""
    chex.assert_rank(features, 2)
    actor, critic = _networks(cfg, agent.action_size)
    action, log_prob = losses.tanh_gaussian_sample_and_log_prob(key, *actor.apply(actor_params, features))
    q1, q2 = critic.apply(agent.critic_params, features, action)
    return jnp.mean(jnp.exp(agent.log_alpha) * log_prob - jnp.minimum(q1, q2)), log_prob


def alpha_loss_fn(log_alpha: jax.Array, log_prob: jax.Array, target_entropy: float) -> jax.Array:
    """mean(−log α · sg(log π + H̄)), H̄ = −|A|: its gradient in log α is −mean(log π + H̄), so α
    rises while the entropy is below the target. SAC-AE/mtrl write mean(α · sg(−log π − H̄)),
    whose gradient in log α is α times this one; under Adam the two differ only through how
    that factor changes between steps. Here the log-α form (softlearning's)."""
    return jnp.mean(-log_alpha * jax.lax.stop_gradient(log_prob + target_entropy))


def on_actor_steps(step: jax.Array, cfg: SACConfig, learn: Callable[[Any], tuple[Any, dict]], operand):
    """`learn(operand) -> (operand, metrics)` on actor steps; on the others the operand unchanged
    and zero metrics. The program averages `actor_*` metrics over actor steps only (the original
    logs them only there), so nothing is computed just to be logged."""
    return cond_or_zero_metrics(periodic(step, cfg.actor_update_period), learn, operand)


def actor_metrics(actor_loss: jax.Array, log_alpha: jax.Array, log_prob: jax.Array, target_entropy: float) -> dict:
    return {"actor_loss": actor_loss, "actor_alpha_loss": alpha_loss_fn(log_alpha, log_prob, target_entropy),
            "actor_entropy": -jnp.mean(log_prob)}


def apply_critic_grads(agent: SACState, cfg: SACConfig, grads, encoder_grads=None) -> SACState:
    """One Adam step of the critic, and of the encoder where `encoder_grads` is given."""
    _, critic_opt, _ = _optimizers(cfg)
    params, opt_state = gradient_step(critic_opt, grads, agent.critic_opt_state, agent.critic_params)
    agent = agent.replace(critic_params=params, critic_opt_state=opt_state)
    if encoder_grads is None:
        return agent
    params, opt_state = gradient_step(_encoder_optimizer(cfg), encoder_grads, agent.encoder_opt_state,
                                      agent.encoder_params)
    return agent.replace(encoder_params=params, encoder_opt_state=opt_state)


def critic_step(agent: SACState, cfg: SACConfig, obs, action, reward, terminated, next_obs, key,
                context=None, next_context=None) -> tuple[SACState, jax.Array, jax.Array]:
    """One critic (and encoder) step on flat [N, ...] data; returns (agent, loss, mean Q)."""
    loss = lambda critic_params, encoder_params: critic_loss_fn(
        critic_params, agent, cfg, obs, action, reward, terminated, next_obs, key,
        encoder_params=encoder_params, context=context, next_context=next_context)
    (critic_loss, q_mean), (g_critic, g_encoder) = jax.value_and_grad(loss, argnums=(0, 1), has_aux=True)(
        agent.critic_params, agent.encoder_params)
    return apply_critic_grads(agent, cfg, g_critic, g_encoder), critic_loss, q_mean


def apply_actor_and_alpha_grads(agent: SACState, cfg: SACConfig, actor_grads, log_prob: jax.Array) -> SACState:
    """One Adam step of the actor on `actor_grads` and of the temperature on its loss at `log_prob`."""
    actor_opt, _, alpha_opt = _optimizers(cfg)
    actor_params, actor_opt_state = gradient_step(actor_opt, actor_grads, agent.actor_opt_state, agent.actor_params)
    alpha_grad = jax.grad(alpha_loss_fn)(agent.log_alpha, log_prob, -float(agent.action_size))
    log_alpha, alpha_opt_state = gradient_step(alpha_opt, alpha_grad, agent.alpha_opt_state, agent.log_alpha)
    return agent.replace(actor_params=actor_params, actor_opt_state=actor_opt_state,
                         log_alpha=log_alpha, alpha_opt_state=alpha_opt_state)


def actor_and_alpha_step(agent: SACState, cfg: SACConfig, features: jax.Array, key: jax.Array,
                         step: jax.Array) -> tuple[SACState, dict]:
    """One actor and temperature step when `step` is an actor step, else nothing."""
    def learn(agent):
        (actor_loss, log_prob), grads = jax.value_and_grad(actor_loss_fn, has_aux=True)(
            agent.actor_params, agent, cfg, features, key)
        return (apply_actor_and_alpha_grads(agent, cfg, grads, log_prob),
                actor_metrics(actor_loss, agent.log_alpha, log_prob, -float(agent.action_size)))

    return on_actor_steps(step, cfg, learn, agent)


def actor_reads(before: SACState, after_critic: SACState, cfg: SACConfig) -> SACState:
    """The agent the actor step reads under `cfg.update_order`: the one after the critic step
    (sequential, the original's) or the one before it (parallel, Brax's, which frees the actor's
    gradient from waiting for the critic's)."""
    return after_critic if cfg.update_order == "sequential" else before


def actor_step_in_order(before: SACState, after_critic: SACState, cfg: SACConfig,
                        actor_step: Callable[[SACState], tuple[SACState, Any]]) -> tuple[SACState, Any]:
    """`actor_step(agent) -> (agent, aux)` on `actor_reads(...)`; returns `after_critic` with the
    actor and temperature that step produced."""
    stepped, aux = actor_step(actor_reads(before, after_critic, cfg))
    return after_critic.replace(actor_params=stepped.actor_params, actor_opt_state=stepped.actor_opt_state,
                                log_alpha=stepped.log_alpha, alpha_opt_state=stepped.alpha_opt_state), aux


def target_step(agent: SACState, cfg: SACConfig, step: jax.Array) -> SACState:
    """Polyak-average the target critic (τ = critic_tau) and target encoder (τ = encoder_tau)
    towards the online ones on target steps."""
    def move(agent):
        return agent.replace(
            target_critic_params=losses.polyak(agent.target_critic_params, agent.critic_params, cfg.critic_tau),
            target_encoder_params=losses.polyak(agent.target_encoder_params, agent.encoder_params, cfg.encoder_tau))

    return when(periodic(step, cfg.target_update_period), move, agent)


def update(agent: SACState, cfg: SACConfig, batch: Transition, key: jax.Array,
           step: jax.Array) -> tuple[SACState, dict]:
    """Critic step, then (on periodic loop steps) actor + temperature and target steps; the actor
    reads the critic of `cfg.update_order`. Batch leaves are [T, B, ...]; `step` is the loop step
    (int32 scalar; the original's `step % actor_update_freq`)."""
    check_update_batch(batch)
    flat = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), batch)
    critic_key, actor_key = jax.random.split(key)
    stepped, critic_loss, q_mean = critic_step(agent, cfg, flat.obs, flat.action, flat.reward, flat.terminated,
                                               flat.next_obs, critic_key)
    agent, actor_step_metrics = actor_step_in_order(agent, stepped, cfg, lambda a: actor_and_alpha_step(
        a, cfg, actor_features(a, cfg, flat.obs), actor_key, step))
    agent = target_step(agent, cfg, step)
    metrics = {"critic_loss": critic_loss, "q_mean": q_mean, "alpha": jnp.exp(agent.log_alpha),
               **actor_step_metrics}
    return agent, jax.tree.map(lambda x: x.astype(jnp.float32), metrics)


def algorithm(config, env, train_members) -> Algorithm:
    """The registry's builder: SAC on the observations of `env` (an algorithms.EnvSpec)."""
    cfg = config.sac
    return Algorithm(
        init=lambda key: init(key, env.obs_spec, env.action_size, cfg),
        act=lambda agent, obs, member, key, deterministic, acting=(): act(agent, cfg, obs, key, deterministic),
        update=lambda agent, batch, key, step: update(agent, cfg, batch, key, step))
