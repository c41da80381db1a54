"""Distral (Teh et al., 2017) as the paper's code (mtrl `agent/distral.py`) builds it on SAC: one
SAC agent per training member (twin critics, actor, temperature: `agents.sac`'s networks, every
leaf stacked on a leading [T] axis and vmapped, row t <-> train_members[t]) plus a distilled
central policy π0 (same actor network, no member input).

    task i's soft target  r + γ(1 - d)(min Q'_i(s', a') + α_d log π0(a'|s') − (α_d + α_i) log π_i(a'|s')),
                          a' ~ π_i(·|s')   (mtrl: alpha/beta "from paper" with β = 1/(α_d + α_i),
                          so the table's β = 1 never enters)
    task i's actor        SAC's α_i log π_i − min Q_i (mtrl's); `baselines.distral_regularise_actor`
                          adds the Distral terms: (α_i + α_d) log π_i − α_d log π0 − min Q_i
    π0                    α_d · KL(π0 ‖ π_i) on task i's states, per action dimension between the
                          Gaussians before the tanh (equal to the KL of the squashed policies: tanh
                          is a bijection). mtrl's `gaussian_kld` is the same expression evaluated
                          on the tanh-squashed means with the pre-tanh σ, which is the KL of neither
                          pair of distributions; here it is the pre-tanh KL.
                          `distral_kl="task_to_central"` uses KL(π_i ‖ π0), the Distral paper's
                          max-likelihood of task actions. One Adam step on the mean over the tasks
                          in the batch on every actor step (mtrl steps π0 in each task's actor step).

α_d per family: DISTRAL_ALPHA (finger 0.05, cheetah 0.01, walker-run v0 0.05, v1 0.01;
else 0.01) unless `baselines.distral_alpha` is set.

Every task SAC has its own encoder φ_i (`agents.sac`'s: trained by its critic, read by its
actor with the gradient stopped), and π0 has its own φ_0, trained with π0 by the distillation
loss, so every policy and critic reads the same kind of features as the other methods'.

Acting: a member in train_members uses its own π_i; any other (held-out) member uses π0. With
`distral_eval_policy="central"` deterministic acting (evaluation) uses π0 for every member, as
mtrl's `select_action` did.

An update batch is [N, B] with row n all one member's transitions: N = T under update="joint",
N = 1 under "per_task"; each row is routed by its member id to that member's SAC, so only the
rows present change. With `baselines.distral_data="shared"` (mtrl's: every task learner samples
the one shared buffer) each task learner instead gets B transitions drawn from all N·B rows.
"""

from __future__ import annotations

from typing import Any

import chex
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

import envs
from hipjax import losses, sweep
from hipjax.agents import family_value, sac
from hipjax.algorithms import Algorithm
from hipjax.config import Config
from hipjax.optim import gradient_step
from hipjax.schedule import periodic, when
from hipjax.types import Transition, check_update_batch

NUM_IDS = len(envs.MEMBERS)

# Distral's α per family: the paper's table; every other family 0.01.
DISTRAL_ALPHA = {"finger_spin_v0": 0.05, "finger_spin_v1": 0.05, "cheetah_run_v0": 0.01,
                 "walker_run_v0": 0.05, "walker_run_v1": 0.01}
DISTRAL_ALPHA_DEFAULT = 0.01


def distral_alpha(config: Config) -> float:
    if config.baselines.distral_alpha is not None:
        return sweep.number(config.baselines.distral_alpha)
    return family_value(DISTRAL_ALPHA, config.env.name, DISTRAL_ALPHA_DEFAULT)


def distral_target(reward: jax.Array, terminated: jax.Array, next_q1: jax.Array, next_q2: jax.Array,
                   next_log_prob: jax.Array, next_log_prob_central: jax.Array, alpha: jax.Array,
                   alpha_distral: float, discount: float) -> jax.Array:
    """r + γ(1 - terminated)(min Q' + α_d log π0(a'|s') − (α_d + α) log π_i(a'|s'))."""
    chex.assert_equal_shape([reward, terminated, next_q1, next_q2, next_log_prob, next_log_prob_central])
    next_value = (jnp.minimum(next_q1, next_q2) + alpha_distral * next_log_prob_central
                  - (alpha_distral + alpha) * next_log_prob)
    return reward + discount * (1.0 - terminated) * next_value


def gaussian_kl(mean_p: jax.Array, log_std_p: jax.Array, mean_q: jax.Array, log_std_q: jax.Array) -> jax.Array:
    """KL(N(mean_p, σ_p²) ‖ N(mean_q, σ_q²)) of diagonal Gaussians, summed over the last axis."""
    var_p, var_q = jnp.exp(2 * log_std_p), jnp.exp(2 * log_std_q)
    return jnp.sum(log_std_q - log_std_p + (var_p + (mean_p - mean_q) ** 2) / (2 * var_q) - 0.5, axis=-1)


@struct.dataclass
class DistralState:
    tasks: sac.SACState       # every leaf [T, ...]; row t is train_members[t]'s SAC
    central_params: Any       # π0: {"encoder": φ_0, "actor": ...}
    central_opt_state: Any


class Distral:
    """The task SACs, π0 and their losses for one config."""

    def __init__(self, config: Config, obs_spec, action_size: int, train_members: tuple[int, ...]):
        self.cfg, self.b = config.sac, config.baselines
        self.obs_spec, self.action_size = obs_spec, action_size
        self.train_members = tuple(int(m) for m in train_members)
        self.num_tasks = len(self.train_members)
        self.alpha_distral = distral_alpha(config)
        self.actor, self.critic = sac._networks(self.cfg, action_size)
        self.central_opt = optax.adam(self.cfg.actor_lr)
        table = np.full((NUM_IDS,), -1, np.int32)
        table[list(self.train_members)] = np.arange(self.num_tasks)
        self.row_of_member = table            # member id -> row, -1 for held-out members

    def init(self, key: jax.Array) -> DistralState:
        k_tasks, k_central = jax.random.split(key)
        tasks = jax.vmap(lambda k: sac.init(k, self.obs_spec, self.action_size, self.cfg))(
            jax.random.split(k_tasks, self.num_tasks))
        k_encoder, k_actor = jax.random.split(k_central)
        central = {"encoder": sac.init_encoder(k_encoder, self.obs_spec, self.cfg),
                   "actor": self.actor.init(k_actor, jnp.zeros((1, sac.feature_size(self.cfg, self.obs_spec))))}
        return DistralState(tasks=tasks, central_params=central, central_opt_state=self.central_opt.init(central))

    def central_policy(self, central_params, obs: jax.Array):
        """π0's (mean, log_std) before the tanh, on its own encoder's φ_0(o)."""
        return self.actor.apply(central_params["actor"], sac.encode(self.cfg, central_params["encoder"], obs))

    def task_policy(self, s: sac.SACState, obs: jax.Array, actor_params=None):
        """π_i's (mean, log_std) on its own φ_i(o), the gradient into φ_i stopped."""
        actor_params = s.actor_params if actor_params is None else actor_params
        return self.actor.apply(actor_params, sac.actor_features(s, self.cfg, obs))

    # -- acting ---------------------------------------------------------------------------------
    def act(self, agent: DistralState, obs: jax.Array, member: jax.Array, key: jax.Array, deterministic: bool):
        """π_i for training members, π0 for held-out ones; obs [..., O], member [...]."""
        row = jnp.asarray(self.row_of_member)[member]                              # [...]
        mean_t, log_std_t = jax.vmap(lambda s: self.task_policy(s, obs))(agent.tasks)  # [T, ..., A]
        onehot = jax.nn.one_hot(jnp.maximum(row, 0), self.num_tasks, dtype=mean_t.dtype)[..., None]  # [..., T, 1]
        pick = lambda x: jnp.sum(jnp.moveaxis(x, 0, -2) * onehot, axis=-2)
        mean0, log_std0 = self.central_policy(agent.central_params, obs)
        use_task = row >= 0
        if deterministic and self.b.distral_eval_policy == "central":
            use_task = jnp.zeros_like(use_task)
        mean = jnp.where(use_task[..., None], pick(mean_t), mean0)
        log_std = jnp.where(use_task[..., None], pick(log_std_t), log_std0)
        if deterministic:
            return jnp.tanh(mean)
        return losses.tanh_gaussian_sample_and_log_prob(key, mean, log_std)[0]

    # -- one task's SAC step --------------------------------------------------------------------
    def critic_loss_fn(self, params, s: sac.SACState, central_params, row: Transition, key: jax.Array):
        """Twin-critic MSE to the Distral target, differentiable in params = (critic, φ_i); row
        leaves [B, ...]. Returns (loss, mean Q)."""
        critic_params, encoder_params = params
        next_action, u, next_log_prob = losses.tanh_gaussian_sample(key, *self.task_policy(s, row.next_obs))
        next_log_prob_central = losses.tanh_gaussian_log_prob(u, *self.central_policy(central_params, row.next_obs))
        next_features = sac.features(self.cfg, s.target_encoder_params, row.next_obs)
        next_q1, next_q2 = self.critic.apply(s.target_critic_params, next_features, next_action)
        target = jax.lax.stop_gradient(distral_target(
            row.reward, row.terminated, next_q1, next_q2, next_log_prob, next_log_prob_central,
            jnp.exp(s.log_alpha), self.alpha_distral, self.cfg.discount))
        q1, q2 = self.critic.apply(critic_params, sac.features(self.cfg, encoder_params, row.obs), row.action)
        return jnp.mean((q1 - target) ** 2) + jnp.mean((q2 - target) ** 2), 0.5 * jnp.mean(q1 + q2)

    def actor_loss_fn(self, actor_params, s: sac.SACState, central_params, obs: jax.Array, key: jax.Array):
        action, u, log_prob = losses.tanh_gaussian_sample(key, *self.task_policy(s, obs, actor_params))
        q1, q2 = self.critic.apply(s.critic_params, sac.actor_features(s, self.cfg, obs), action)
        alpha = jnp.exp(s.log_alpha)
        loss = alpha * log_prob - jnp.minimum(q1, q2)
        if self.b.distral_regularise_actor:
            log_prob_central = losses.tanh_gaussian_log_prob(u, *self.central_policy(central_params, obs))
            loss = loss + self.alpha_distral * (log_prob - log_prob_central)
        return jnp.mean(loss), log_prob

    def distill_loss_fn(self, central_params, task: sac.SACState, obs: jax.Array):
        """α_d · mean over states of KL between π0 and the (fixed) task policy."""
        mean0, log_std0 = self.central_policy(central_params, obs)
        mean_i, log_std_i = jax.lax.stop_gradient(self.task_policy(task, obs))
        if self.b.distral_kl == "central_to_task":
            kl = gaussian_kl(mean0, log_std0, mean_i, log_std_i)
        else:
            kl = gaussian_kl(mean_i, log_std_i, mean0, log_std0)
        return self.alpha_distral * jnp.mean(kl)

    def task_update(self, s: sac.SACState, central_params, row: Transition, key: jax.Array, step: jax.Array):
        """One SAC step of one task (unbatched SACState, row leaves [B, ...]); also returns π0's
        distillation gradient on this task's states."""
        cfg = self.cfg
        k_critic, k_actor = jax.random.split(key)
        (critic_loss, q_mean), (g_critic, g_encoder) = jax.value_and_grad(self.critic_loss_fn, has_aux=True)(
            (s.critic_params, s.encoder_params), s, central_params, row, k_critic)
        before, s = s, sac.apply_critic_grads(s, cfg, g_critic, g_encoder)

        # π0 steps with the task actor (mtrl), so it distils the task policy that step reads.
        distill_loss, distill_grad = jax.value_and_grad(self.distill_loss_fn)(
            central_params, sac.actor_reads(before, s, cfg), row.obs)

        def learn(s):
            (actor_loss, log_prob), g = jax.value_and_grad(self.actor_loss_fn, has_aux=True)(
                s.actor_params, s, central_params, row.obs, k_actor)
            return (sac.apply_actor_and_alpha_grads(s, cfg, g, log_prob),
                    sac.actor_metrics(actor_loss, s.log_alpha, log_prob, -float(self.action_size)))

        s, actor_metrics = sac.actor_step_in_order(before, s, cfg,
                                                   lambda s: sac.on_actor_steps(step, cfg, learn, s))
        s = sac.target_step(s, cfg, step)
        out = {"critic_loss": critic_loss, "q_mean": q_mean, "alpha": jnp.exp(s.log_alpha),
               "distill_loss": distill_loss, **actor_metrics}
        return s, out, distill_grad

    # -- update ---------------------------------------------------------------------------------
    def update(self, agent: DistralState, batch: Transition, key: jax.Array,
               step: jax.Array) -> tuple[DistralState, dict]:
        check_update_batch(batch)
        n = batch.reward.shape[0]
        rows = jnp.maximum(jnp.asarray(self.row_of_member)[batch.member[:, 0]], 0)   # [N]
        key, k_shared = jax.random.split(key)
        if self.b.distral_data == "shared":
            # Each task learner gets B rows drawn from all members' N·B (the shared buffer).
            flat = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), batch)
            pick = jax.random.randint(k_shared, batch.reward.shape, 0, flat.reward.shape[0])
            batch = jax.tree.map(lambda x: x[pick], flat)
        sub = jax.tree.map(lambda x: x[rows], agent.tasks)
        sub, metrics, distill_grads = jax.vmap(self.task_update, in_axes=(0, None, 0, 0, None))(
            sub, agent.central_params, batch, jax.random.split(key, n), step)
        tasks = jax.tree.map(lambda full, part: full.at[rows].set(part), agent.tasks, sub)
        grad = jax.tree.map(lambda g: jnp.mean(g, axis=0), distill_grads)

        def step_central(args):
            return gradient_step(self.central_opt, grad, args[1], args[0])

        # π0 steps with the task actors (mtrl steps it in each task's actor step).
        central, central_opt_state = when(periodic(step, self.cfg.actor_update_period), step_central,
                                          (agent.central_params, agent.central_opt_state))
        agent = DistralState(tasks=tasks, central_params=central, central_opt_state=central_opt_state)
        return agent, jax.tree.map(lambda x: jnp.mean(x).astype(jnp.float32), metrics)


def algorithm(config: Config, env, train_members) -> Algorithm:
    """The registry's builder."""
    agent = Distral(config, env.obs_spec, env.action_size, train_members)
    return Algorithm(init=agent.init, update=agent.update,
                     act=lambda state, obs, member, key, deterministic, acting=(): agent.act(
                         state, obs, member, key, deterministic))
