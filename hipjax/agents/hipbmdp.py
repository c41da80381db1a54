"""HiP-BMDP (Zhang et al., 2021) and the agents that share its parts.

    hipbmdp          encoder φ, task encoder ψ(id) -> θ, Gaussian dynamics T(z, a, θ), reward model,
                     task-bisimulation loss weighted by α_ψ; actor and critic read [φ(o), sg(θ)]
    hipbmdp_nobisim  the same with α_ψ = 0
    deepmdp          no ψ: φ, T(z, a), reward model on the aggregated data of all training members

The SAC parts (critic, actor, temperature, targets) are `agents.sac`'s, fed with features.
The encoder learns from the critic loss and from the model losses, as in SAC-AE/mtrl: two
Adam states for one set of parameters.
"""

from __future__ import annotations

from typing import Any

import chex
import jax
import jax.numpy as jnp
import optax
from flax import struct

import envs
from hipjax import losses
from hipjax.agents import sac
from hipjax.algorithms import Algorithm
from hipjax.config import Config
from hipjax.networks import GaussianDynamics, MLP, StateEncoder, TaskEncoder
from hipjax.types import Transition

NUM_IDS = len(envs.MEMBERS)


@struct.dataclass
class HiPBMDPState:
    sac: sac.SACState
    encoder_params: Any
    target_encoder_params: Any
    psi_params: Any               # {} for deepmdp
    dynamics_params: Any
    reward_params: Any
    encoder_opt_state: Any        # the critic loss's Adam state for φ
    model_opt_state: Any          # Adam over {φ, ψ, T, R} for the model losses


class Parts:
    """The modules and optimisers of one config; pure functions of explicit parameters."""

    def __init__(self, config: Config, obs_size: int, action_size: int, train_members: tuple[int, ...]):
        h = config.hipbmdp
        self.config, self.h, self.sac_cfg = config, h, config.sac
        self.obs_size, self.action_size = obs_size, action_size
        self.train_members = tuple(train_members)
        self.uses_task_encoder = config.algo != "deepmdp"
        self.theta_dim = h.theta_dim if self.uses_task_encoder else 0
        self.alpha_psi = config.alpha_psi() if self.uses_task_encoder else 0.0
        if self.alpha_psi > 0 and len(self.train_members) < 2:
            raise ValueError(f"{config.algo}: the task-bisimulation loss pairs two different training "
                             f"members, but env.train_members has {len(self.train_members)}; train on "
                             "at least two members or use hipbmdp_nobisim")
        self.encoder = StateEncoder((h.encoder_hidden,), h.latent_dim)
        self.psi = TaskEncoder(NUM_IDS, h.theta_dim, h.psi_hidden, h.theta_dim)
        self.dynamics = GaussianDynamics(h.model_hidden, h.latent_dim, learn_std=h.model_loss == "nll")
        self.reward = MLP((h.model_hidden,), 1)
        self.encoder_opt = optax.adam(self.sac_cfg.critic_lr)
        self.model_opt = optax.adam(h.model_lr)

    # -- parameters -------------------------------------------------------------------------
    def init(self, key: jax.Array) -> HiPBMDPState:
        k_sac, k_enc, k_psi, k_dyn, k_rew = jax.random.split(key, 5)
        h = self.h
        z, a = jnp.zeros((1, h.latent_dim)), jnp.zeros((1, self.action_size))
        theta = jnp.zeros((1, self.theta_dim))
        encoder_params = self.encoder.init(k_enc, jnp.zeros((1, self.obs_size)))
        psi_params = self.psi.init(k_psi, jnp.zeros((1,), jnp.int32)) if self.uses_task_encoder else {}
        dynamics_params = self.dynamics.init(k_dyn, z, a, theta)
        reward_params = self.reward.init(k_rew, jnp.concatenate([z, theta], -1))
        model_params = self._model_params(encoder_params, psi_params, dynamics_params, reward_params)
        return HiPBMDPState(
            sac=sac.init(k_sac, h.latent_dim + self.theta_dim, self.action_size, self.sac_cfg),
            encoder_params=encoder_params, target_encoder_params=encoder_params, psi_params=psi_params,
            dynamics_params=dynamics_params, reward_params=reward_params,
            encoder_opt_state=self.encoder_opt.init(encoder_params),
            model_opt_state=self.model_opt.init(model_params))

    @staticmethod
    def _model_params(encoder, psi, dynamics, reward) -> dict:
        return {"encoder": encoder, "psi": psi, "dynamics": dynamics, "reward": reward}

    # -- θ ----------------------------------------------------------------------------------
    def theta(self, psi_params, member: jax.Array) -> jax.Array:
        if not self.uses_task_encoder:
            return jnp.zeros(member.shape + (0,), jnp.float32)
        return self.psi.apply(psi_params, member)

    def theta_table(self, agent: HiPBMDPState) -> jax.Array:
        """θ per member id [8, θ]: own ψ for training members, the mean over training members'
        ψ for held-out ones (zero-shot)."""
        table = self.theta(agent.psi_params, jnp.arange(NUM_IDS, dtype=jnp.int32))
        trained = jnp.zeros((NUM_IDS,), bool).at[jnp.asarray(self.train_members)].set(True)
        mean = table[jnp.asarray(self.train_members)].mean(0)
        return jnp.where(trained[:, None], table, mean)

    def features(self, encoder_params, obs, theta) -> jax.Array:
        return jnp.concatenate([self.encoder.apply(encoder_params, obs), jax.lax.stop_gradient(theta)], -1)

    def act(self, agent, obs, member, key, deterministic: bool, theta_table=None):
        table = self.theta_table(agent) if theta_table is None else theta_table
        return sac.act(agent.sac, self.sac_cfg, self.features(agent.encoder_params, obs, table[member]),
                       key, deterministic)

    # -- the model ----------------------------------------------------------------------------
    def partner_members(self, key, member: jax.Array) -> jax.Array:
        """For each id, another training member drawn uniformly: a pair is never one member."""
        train = jnp.asarray(self.train_members, jnp.int32)
        n = len(self.train_members)
        position = jnp.argmax(member[..., None] == train, axis=-1)
        shift = jax.random.randint(key, member.shape, 1, max(n, 2))
        return train[(position + shift) % n]

    def per_sample_model_losses(self, dynamics_params, reward_params, z, action, theta, z_next, reward):
        """(L_T, L_R) per sample: T's MSE on the mean (or Gaussian NLL) against the next latent,
        and the reward model's squared error; shared by training and few-shot θ fitting."""
        mean, std = self.dynamics.apply(dynamics_params, z, action, theta)
        if self.h.model_loss == "nll":
            transition = losses.gaussian_nll(mean, std, z_next)
        else:
            transition = jnp.sum((mean - z_next) ** 2, axis=-1)
        reward_pred = self.reward.apply(reward_params, jnp.concatenate([mean, theta], -1))[..., 0]
        return transition, (reward_pred - reward) ** 2

    def model_losses(self, model_params, batch: Transition, key) -> tuple[jax.Array, dict]:
        """model_weight·L_T + reward_weight·L_R + α_ψ·L_bisim on a [T, B] batch."""
        h = self.h
        enc = lambda o: self.encoder.apply(model_params["encoder"], o)
        z, z_next = enc(batch.obs), jax.lax.stop_gradient(enc(batch.next_obs))
        theta = self.theta(model_params["psi"], batch.member)
        transition, reward = self.per_sample_model_losses(
            model_params["dynamics"], model_params["reward"], z, batch.action, theta, z_next, batch.reward)
        transition, reward = jnp.mean(transition), jnp.mean(reward)
        total = h.model_weight * transition + h.reward_weight * reward
        metrics = {"model_loss": transition, "reward_loss": reward}
        if self.uses_task_encoder:
            bisim = self.bisim_loss(model_params, z, batch, theta, key)
            total = total + self.alpha_psi * bisim
            metrics["bisim_loss"] = bisim
        return total, metrics

    def bisim_loss(self, model_params, z, batch: Transition, theta, key) -> jax.Array:
        """Pairs of different members; the W2 target carries no gradient (only ψ learns here)."""
        dyn = lambda z, a, th: self.dynamics.apply(jax.lax.stop_gradient(model_params["dynamics"]), z, a, th)
        z = jax.lax.stop_gradient(z)
        if self.h.pairing == "same_latent":
            # eq. 2 / the original: one latent and action, θ swapped between the pair.
            partner = self.partner_members(key, batch.member)
            theta2 = self.theta(model_params["psi"], partner)
            z2, a2 = z, batch.action
        else:
            # eq. 3 as printed: each member's own states; rows of the [T, B] batch are members.
            shift = jax.random.randint(key, (), 1, max(batch.reward.shape[0], 2))
            roll = lambda x: jnp.roll(x, -shift, axis=0)
            theta2, z2, a2 = roll(theta), roll(z), roll(batch.action)
        m1, s1 = dyn(z, batch.action, jax.lax.stop_gradient(theta))
        m2, s2 = dyn(z2, a2, jax.lax.stop_gradient(theta2))
        w2 = losses.w2_diagonal_gaussians(m1, s1, m2, s2)
        flat = lambda x: x.reshape((-1, x.shape[-1]))
        return losses.task_bisim_loss(flat(theta), flat(theta2), w2.reshape(-1))

    # -- the update ---------------------------------------------------------------------------
    def update(self, agent: HiPBMDPState, batch: Transition, key, step) -> tuple[HiPBMDPState, dict]:
        chex.assert_rank(batch.reward, 2)
        k_critic, k_actor, k_model = jax.random.split(key, 3)
        flat = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), batch)
        theta = self.theta(agent.psi_params, flat.member)
        next_features = jax.lax.stop_gradient(self.features(agent.target_encoder_params, flat.next_obs, theta))

        def critic_loss(critic_params, encoder_params):
            return sac.critic_loss_fn(critic_params, agent.sac, self.sac_cfg,
                                      self.features(encoder_params, flat.obs, theta), flat.action,
                                      flat.reward, flat.terminated, next_features, k_critic)

        (critic_loss_value, q_mean), (g_critic, g_encoder) = jax.value_and_grad(
            critic_loss, argnums=(0, 1), has_aux=True)(agent.sac.critic_params, agent.encoder_params)
        upd_enc, encoder_opt_state = self.encoder_opt.update(g_encoder, agent.encoder_opt_state)
        encoder_params = optax.apply_updates(agent.encoder_params, upd_enc)
        sac_state = sac.apply_critic_grads(agent.sac, self.sac_cfg, g_critic)

        # The actor reads the encoder's output but does not train it (the original's detach).
        features = jax.lax.stop_gradient(self.features(encoder_params, flat.obs, theta))
        sac_state, actor_metrics = sac.actor_and_alpha_step(sac_state, self.sac_cfg, features, k_actor, step)
        target_encoder = jax.lax.cond(
            sac.periodic(step, self.sac_cfg.target_update_period),
            lambda: losses.polyak(agent.target_encoder_params, encoder_params, self.h.encoder_tau),
            lambda: agent.target_encoder_params)
        sac_state = sac.target_step(sac_state, self.sac_cfg, step)

        model_params = self._model_params(encoder_params, agent.psi_params, agent.dynamics_params,
                                          agent.reward_params)
        (_, model_metrics), g_model = jax.value_and_grad(self.model_losses, has_aux=True)(
            model_params, batch, k_model)
        upd_model, model_opt_state = self.model_opt.update(g_model, agent.model_opt_state)
        model_params = optax.apply_updates(model_params, upd_model)

        agent = HiPBMDPState(
            sac=sac_state, encoder_params=model_params["encoder"], target_encoder_params=target_encoder,
            psi_params=model_params["psi"], dynamics_params=model_params["dynamics"],
            reward_params=model_params["reward"], encoder_opt_state=encoder_opt_state,
            model_opt_state=model_opt_state)
        metrics = {"critic_loss": critic_loss_value, "q_mean": q_mean, "alpha": jnp.exp(sac_state.log_alpha),
                   **actor_metrics, **model_metrics}
        return agent, jax.tree.map(lambda x: x.astype(jnp.float32), metrics)


def algorithm(config: Config, obs_size: int, action_size: int, train_members) -> Algorithm:
    parts = Parts(config, obs_size, action_size, train_members)
    return Algorithm(name=config.algo, init=parts.init,
                     act=lambda agent, obs, member, key, deterministic: parts.act(agent, obs, member, key, deterministic),
                     update=parts.update, parts=parts)
