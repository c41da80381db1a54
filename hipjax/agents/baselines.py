"""PCGrad and GradNorm baselines: the multi-task SAC of `agents.sac` (encoder φ, twin critics,
tanh-Gaussian actor, one learned temperature) whose critic (with φ) and actor gradients are
per-task gradients combined by `hipjax.optim`.

    pcgrad    each task's gradient projected against conflicting other tasks' (one random partner
              per update, the paper's variant; `baselines.pcgrad_mode="all"` for PCGrad's), mean
    gradnorm  gradient of (1/T) Σ_i w_i L_i; weights learned by GradNorm at the last shared layer
              (the output layer of the actor, of both critic heads; not φ's), clamped and renormalised

Like the SAC baseline (and mtrl's hipbmdp setup: no task encoder, no task info in actor or
critic) the networks never see the member id. The batch must be task-stratified, [T, B] with
row t holding only member t's transitions (update="joint"); task i's loss is the mean over its
B rows, per-task gradients come from one `jax.vmap` over the rows. The critic and the actor
each have their own combiner (GradNorm: their own weights), as in mtrl; the temperature's
gradient is the plain mean over all T·B rows.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from hipjax import optim
from hipjax.agents import sac
from hipjax.algorithms import Algorithm
from hipjax.config import Config
from hipjax.types import Transition, check_update_batch


@struct.dataclass
class CombinedSACState:
    sac: sac.SACState
    critic_weights: Any   # optim.GradNormState (gradnorm) or {} (pcgrad)
    actor_weights: Any


class GradientCombinedSAC:
    """Multi-task SAC whose per-task gradients are combined by `combiner` (pcgrad, gradnorm)."""

    def __init__(self, config: Config, obs_spec, action_size: int, train_members: tuple[int, ...],
                 combiner: str):
        if combiner not in ("pcgrad", "gradnorm"):
            raise ValueError(f"the combiner is pcgrad or gradnorm, not {combiner!r}")
        self.kind, self.cfg, self.b = combiner, config.sac, config.baselines
        self.obs_spec, self.action_size = obs_spec, action_size
        self.train_members = tuple(train_members)
        self.num_tasks = len(self.train_members)

    def init(self, key: jax.Array) -> CombinedSACState:
        state = sac.init(key, self.obs_spec, self.action_size, self.cfg)
        if self.kind == "gradnorm":
            weights = lambda: optim.gradnorm_init(self.num_tasks, self.b.gradnorm_lr)
            return CombinedSACState(sac=state, critic_weights=weights(), actor_weights=weights())
        return CombinedSACState(sac=state, critic_weights={}, actor_weights={})

    def act(self, agent: CombinedSACState, obs, member, key, deterministic):
        return sac.act(agent.sac, self.cfg, obs, key, deterministic)

    # -- combining ------------------------------------------------------------------------------
    def combine(self, per_task_grads, task_losses, weights, key, last_shared=lambda g: g):
        """(gradient, new combiner state, metrics) from per-task gradients [T, ...];
        GradNorm reads the last Dense layers of `last_shared(per_task_grads)`."""
        if self.kind == "pcgrad":
            grad, metrics = optim.pcgrad(per_task_grads, key, self.b.pcgrad_mode)
            return grad, weights, metrics
        grad = optim.gradnorm_combine(weights.weights, per_task_grads)
        weights, metrics = optim.gradnorm_step(
            weights, task_losses, optim.last_dense_layers(last_shared(per_task_grads)), alpha=self.b.gradnorm_alpha,
            lr=self.b.gradnorm_lr, min_weight=self.b.gradnorm_min_weight, reference=self.b.gradnorm_reference)
        return grad, weights, metrics

    # -- update ---------------------------------------------------------------------------------
    def update(self, agent: CombinedSACState, batch: Transition, key: jax.Array,
               step: jax.Array) -> tuple[CombinedSACState, dict]:
        check_update_batch(batch)
        t = batch.reward.shape[0]
        if self.kind == "gradnorm" and t != self.num_tasks:
            raise ValueError(f"gradnorm needs the [T={self.num_tasks}, B] batch of update='joint', got T={t}")
        cfg, s = self.cfg, agent.sac
        k_critic, k_actor, k_comb_critic, k_comb_actor = jax.random.split(key, 4)

        def task_critic_loss(params, row, k):
            critic_params, encoder_params = params
            return sac.critic_loss_fn(critic_params, s, cfg, row.obs, row.action, row.reward, row.terminated,
                                      row.next_obs, k, encoder_params=encoder_params)

        # The encoder is shared by all tasks, so its gradient is combined with the critic's.
        (critic_losses, q_means), grads = jax.vmap(
            jax.value_and_grad(task_critic_loss, has_aux=True), in_axes=(None, 0, 0))(
            (s.critic_params, s.encoder_params), batch, jax.random.split(k_critic, t))
        (g_critic, g_encoder), critic_weights, critic_metrics = self.combine(
            grads, critic_losses, agent.critic_weights, k_comb_critic, last_shared=lambda g: g[0])
        stepped = sac.apply_critic_grads(s, cfg, g_critic, g_encoder)

        s, (actor_weights, actor_metrics) = sac.actor_step_in_order(
            s, stepped, cfg, lambda s: self._actor_and_alpha_step(
                s, agent.actor_weights, sac.actor_features(s, cfg, batch.obs), k_actor, k_comb_actor, step))
        s = sac.target_step(s, cfg, step)
        metrics = {"critic_loss": jnp.mean(critic_losses), "q_mean": jnp.mean(q_means),
                   "alpha": jnp.exp(s.log_alpha), **actor_metrics,
                   **{f"critic_{k}": v for k, v in critic_metrics.items()}}
        agent = CombinedSACState(sac=s, critic_weights=critic_weights, actor_weights=actor_weights)
        return agent, jax.tree.map(lambda x: x.astype(jnp.float32), metrics)

    def _actor_and_alpha_step(self, s: sac.SACState, weights, features: jax.Array, key: jax.Array,
                              comb_key: jax.Array, step: jax.Array):
        """As `sac.actor_and_alpha_step`, with the actor gradient combined across tasks; returns
        (agent, (weights, metrics))."""
        cfg = self.cfg
        keys = jax.random.split(key, features.shape[0])

        def learn(operand):
            s, weights = operand
            (losses, log_prob), grads = jax.vmap(
                jax.value_and_grad(sac.actor_loss_fn, has_aux=True), in_axes=(None, None, None, 0, 0))(
                s.actor_params, s, cfg, features, keys)
            grad, new_weights, comb_metrics = self.combine(grads, losses, weights, comb_key)
            log_prob = log_prob.reshape(-1)
            metrics = {**sac.actor_metrics(jnp.mean(losses), s.log_alpha, log_prob, -float(s.action_size)),
                       **{f"actor_{k}": v for k, v in comb_metrics.items()}}
            return (sac.apply_actor_and_alpha_grads(s, cfg, grad, log_prob), new_weights), metrics

        (s, weights), metrics = sac.on_actor_steps(step, cfg, learn, (s, weights))
        return s, (weights, metrics)


def algorithm(config: Config, env, train_members, combiner: str) -> Algorithm:
    """The registry's builder of pcgrad and gradnorm."""
    agent = GradientCombinedSAC(config, env.obs_spec, env.action_size, train_members, combiner)
    return Algorithm(init=agent.init, update=agent.update,
                     act=lambda state, obs, member, key, deterministic, acting=(): agent.act(
                         state, obs, member, key, deterministic))
