"""HiP-BMDP (Zhang et al., 2021) and the agents that share its parts.

    hipbmdp          encoder φ, task encoder ψ(id) -> θ, Gaussian dynamics T(z, a, θ), reward model,
                     task-bisimulation loss weighted by α_ψ; actor and critic read [φ(o), sg(θ)]
    hipbmdp_nobisim  the same with α_ψ = 0 (`hipbmdp.freeze_psi` keeps ψ at its initialisation,
                     as the original's nobisim, whose ψ optimiser never steps)
    deepmdp          no ψ: φ, T(z, a), reward model on the aggregated data of all training members

The SAC parts (encoder φ, critic, actor, temperature, targets) are `agents.sac`'s, with θ as
the context appended to φ(o). φ learns from the critic loss and from the model losses, as in
SAC-AE/mtrl: two Adam states for one set of parameters.
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct

import envs
from hipjax import algorithms, evaluate, losses, sweep
from hipjax.agents import family_value, sac
from hipjax.algorithms import Algorithm
from hipjax.config import Config, ConfigError
from hipjax.networks import MLP, GaussianDynamics, PixelDecoder, TaskEncoder
from hipjax.optim import gradient_step
from hipjax.types import Transition, check_update_batch

NUM_IDS = len(envs.MEMBERS)

# α_ψ per family: the paper's table (finger spin, cheetah run, walker run v0/v1); every other
# family gets the original code's single value, 0.01.
ALPHA_PSI = {"finger_spin_v0": 0.1, "finger_spin_v1": 0.1, "cheetah_run_v0": 0.1,
             "walker_run_v0": 1.0, "walker_run_v1": 0.01}
ALPHA_PSI_DEFAULT = 0.01


def alpha_psi(config: Config) -> float:
    """The task-bisimulation weight of a run: `hipbmdp.alpha_psi` (0 for the nobisim variant) or
    the family's."""
    config = algorithms.resolved(config)
    if config.hipbmdp.alpha_psi is not None:
        return sweep.number(config.hipbmdp.alpha_psi)
    return family_value(ALPHA_PSI, config.env.name, ALPHA_PSI_DEFAULT)


@struct.dataclass
class HiPBMDPState:
    sac: sac.SACState             # φ is sac.encoder_params
    psi_params: Any               # {} for deepmdp
    dynamics_params: Any
    reward_params: Any
    model_opt_state: Any          # Adam over {φ, ψ, T, R, D} for the model losses
    decoder_params: Any = None    # D, the next-frame decoder (pixels only; {} on state)


def _norm(tree) -> jax.Array:
    return jnp.sqrt(sum(jnp.sum(x ** 2) for x in jax.tree.leaves(tree)))


class HiPBMDP:
    """HiP-BMDP's modules and optimisers for one config (φ, ψ, T, R and the SAC parts), as pure
    functions of explicit parameters; `task_encoder=False` is DeepMDP."""

    def __init__(self, config: Config, obs_spec, action_size: int, train_members: tuple[int, ...]):
        config = algorithms.resolved(config)     # deepmdp: no ψ; nobisim: α_ψ = 0
        h = config.hipbmdp
        self.config, self.h, self.sac_cfg = config, h, config.sac
        if config.sac.encoder == "none":
            raise ConfigError(f"{config.algo}: the latent model T(z, a, θ) needs an encoder φ; set "
                             "sac.encoder='auto'")
        self.obs_spec, self.action_size = obs_spec, action_size
        self.latent_dim = config.sac.latent_dim
        self.train_members = tuple(train_members)
        self.task_encoder = h.task_encoder
        self.theta_dim = h.theta_dim if self.task_encoder else 0
        self.alpha_psi = alpha_psi(config) if self.task_encoder else 0.0
        if len(self.train_members) < 2 and self.alpha_psi > 0:
            raise ConfigError(f"{config.algo}: the task-bisimulation loss pairs two different training "
                             f"members, but env.train_members has {len(self.train_members)}; train on "
                             "at least two members or use hipbmdp_nobisim")
        precision = config.sac.precision
        self.psi = TaskEncoder(NUM_IDS, h.theta_dim, h.psi_hidden, h.theta_dim, precision)
        self.dynamics = GaussianDynamics(h.model_hidden, self.latent_dim, learn_std=h.model_loss == "nll",
                                         precision=precision)
        self.reward = MLP((h.model_hidden,), 1, precision=precision)
        self.model_opt = optax.adam(h.model_lr)
        # The original's reconstruction (SAC-AE's decoder, also in its DeepMDP): the whole next
        # stack decoded from T's predicted latent, on pixels only.
        self.decoder = None
        if sac.is_frames(obs_spec.dtype) and h.decoder_weight > 0:
            c = config.sac
            self.decoder = PixelDecoder(c.conv_filters, c.conv_layers, obs_spec.shape[0], obs_spec.shape[-1],
                                        c.conv_gradient, precision)

    # -- parameters -------------------------------------------------------------------------
    def init(self, key: jax.Array) -> HiPBMDPState:
        k_sac, k_psi, k_dyn, k_rew = jax.random.split(key, 4)
        z, a = jnp.zeros((1, self.latent_dim)), jnp.zeros((1, self.action_size))
        theta = jnp.zeros((1, self.theta_dim))
        sac_state = sac.init(k_sac, self.obs_spec, self.action_size, self.sac_cfg, context_size=self.theta_dim)
        psi_params = self.psi.init(k_psi, jnp.zeros((1,), jnp.int32)) if self.task_encoder else {}
        dynamics_params = self.dynamics.init(k_dyn, z, a, theta)
        reward_params = self.reward.init(k_rew, jnp.concatenate([z, theta], -1))
        # A key of its own, so the state agents' initialisation is what it was before pixels.
        decoder_params = self.decoder.init(jax.random.fold_in(key, 1), z) if self.decoder is not None else {}
        model_params = self._model_params(sac_state.encoder_params, psi_params, dynamics_params, reward_params,
                                          decoder_params)
        return HiPBMDPState(sac=sac_state, psi_params=psi_params, dynamics_params=dynamics_params,
                            reward_params=reward_params, model_opt_state=self.model_opt.init(model_params),
                            decoder_params=decoder_params)

    @staticmethod
    def _model_params(encoder, psi, dynamics, reward, decoder) -> dict:
        return {"encoder": encoder, "psi": psi, "dynamics": dynamics, "reward": reward, "decoder": decoder}

    def model_params(self, agent: HiPBMDPState) -> dict:
        return self._model_params(agent.sac.encoder_params, agent.psi_params, agent.dynamics_params,
                                  agent.reward_params, agent.decoder_params)

    def encode(self, encoder_params, obs) -> jax.Array:
        return sac.encode(self.sac_cfg, encoder_params, obs)

    # -- θ ----------------------------------------------------------------------------------
    def theta(self, psi_params, member: jax.Array) -> jax.Array:
        if not self.task_encoder:
            return jnp.zeros(member.shape + (0,), jnp.float32)
        return self.psi.apply(psi_params, member)

    def theta_table(self, agent: HiPBMDPState) -> jax.Array:
        """θ per member id [8, θ]: own ψ for training members, the mean over training members'
        ψ for held-out ones (zero-shot)."""
        table = self.theta(agent.psi_params, jnp.arange(NUM_IDS, dtype=jnp.int32))
        trained = jnp.zeros((NUM_IDS,), bool).at[jnp.asarray(self.train_members)].set(True)
        mean = table[jnp.asarray(self.train_members)].mean(0)
        return jnp.where(trained[:, None], table, mean)

    def act(self, agent, obs, member, key, deterministic: bool, theta_table=None):
        table = self.theta_table(agent) if theta_table is None else theta_table
        return sac.act(agent.sac, self.sac_cfg, obs, key, deterministic, context=table[member])

    # -- the model ----------------------------------------------------------------------------
    def partner_members(self, key, member: jax.Array) -> jax.Array:
        """For each id, another training member drawn uniformly: a pair is never one member."""
        train = jnp.asarray(self.train_members, jnp.int32)
        n = len(self.train_members)
        position = jnp.argmax(member[..., None] == train, axis=-1)
        shift = jax.random.randint(key, member.shape, 1, max(n, 2))
        return train[(position + shift) % n]

    def per_sample_model_losses(self, dynamics_params, reward_params, z, action, theta, z_next, reward):
        """(L_T, L_R) per sample: T's error against the next latent, averaged over the latent
        dimensions (`model_loss`: MSE, half MSE or Gaussian NLL; see HiPBMDPConfig), and the
        reward model's squared error; shared by training and few-shot θ fitting."""
        mean, std = self.dynamics.apply(dynamics_params, z, action, theta)
        if self.h.model_loss == "nll":
            transition = losses.gaussian_nll(mean, std, z_next)
        else:
            transition = jnp.mean((mean - z_next) ** 2, axis=-1)
            if self.h.model_loss == "half_mse":
                transition = 0.5 * transition
        reward_pred = self.reward.apply(reward_params, jnp.concatenate([mean, theta], -1))[..., 0]
        return transition, (reward_pred - reward) ** 2

    def fit_losses(self, model_params, batch: Transition, key=None) -> tuple[jax.Array, dict]:
        """model_weight·L_T + reward_weight·L_R (+ decoder_weight·L_rec on pixels) on a [T, B]
        batch (batch means); `key` draws the reconstruction target's dequantisation noise."""
        z = self.encode(model_params["encoder"], batch.obs)
        z_next = jax.lax.stop_gradient(self.encode(model_params["encoder"], batch.next_obs))
        theta = self.theta(model_params["psi"], batch.member)
        transition, reward = self.per_sample_model_losses(
            model_params["dynamics"], model_params["reward"], z, batch.action, theta, z_next, batch.reward)
        transition, reward = jnp.mean(transition), jnp.mean(reward)
        total = self.h.model_weight * transition + self.h.reward_weight * reward
        metrics = {"model_loss": transition, "reward_loss": reward}
        if self.decoder is not None:
            if key is None:
                raise ValueError("the reconstruction loss needs a key for its target's dequantisation noise")
            predicted, _ = self.dynamics.apply(model_params["dynamics"], z, batch.action, theta)
            reconstruction = self.decoder.apply(model_params["decoder"], predicted)
            target = losses.dequantised_frames(key, batch.next_obs)
            metrics["reconstruction_loss"] = jnp.mean((reconstruction - target) ** 2)
            total = total + self.h.decoder_weight * metrics["reconstruction_loss"]
        return total, metrics

    def reconstruction_key(self, key):
        """(key, the reconstruction target's key): split only with a decoder, so the state agents
        draw the same numbers as before pixels."""
        return tuple(jax.random.split(key)) if self.decoder is not None else (key, None)

    def model_losses(self, model_params, batch: Transition, key, sac_state=None) -> tuple[jax.Array, dict]:
        """The whole model objective: fit_losses + α_ψ·L_bisim."""
        key, k_fit = self.reconstruction_key(key)
        total, metrics = self.fit_losses(model_params, batch, k_fit)
        if self.task_encoder:
            bisim = self.bisim_loss(model_params, batch, key, sac_state)
            total = total + self.alpha_psi * bisim
            metrics["bisim_loss"] = bisim
        return total, metrics

    def bisim_loss(self, model_params, batch: Transition, key, sac_state=None) -> jax.Array:
        """Pairs of different members; the W2 target carries no gradient (only ψ learns here).
        `sac_state` supplies π for `w2_action="policy"`."""
        dyn = lambda z, a, th: self.dynamics.apply(jax.lax.stop_gradient(model_params["dynamics"]), z, a, th)
        z = jax.lax.stop_gradient(self.encode(model_params["encoder"], batch.obs))
        theta = self.theta(model_params["psi"], batch.member)
        if self.h.pairing == "same_latent":
            # eq. 2 / the original: one latent, θ swapped between the pair.
            theta2 = self.theta(model_params["psi"], self.partner_members(key, batch.member))
            z2, a2 = z, batch.action
        else:
            # eq. 3 as printed: each member's own states; rows of the [T, B] batch are members.
            shift = jax.random.randint(key, (), 1, max(batch.reward.shape[0], 2))
            roll = lambda x: jnp.roll(x, -shift, axis=0)
            theta2, z2, a2 = roll(theta), roll(batch.obs), roll(batch.action)
            z2 = jax.lax.stop_gradient(self.encode(model_params["encoder"], z2))
        a1 = batch.action
        if self.h.w2_action == "policy":
            # eq. 3's T(s, π(s), ψ(I)): each pair member's deterministic policy action.
            if sac_state is None:
                raise ValueError("hipbmdp.w2_action='policy' needs the SAC state for π")
            actor = sac._networks(self.sac_cfg, self.action_size)[0]
            policy = lambda z, th: jax.lax.stop_gradient(jnp.tanh(actor.apply(
                sac_state.actor_params, jnp.concatenate([z, jax.lax.stop_gradient(th)], -1))[0]))
            a1, a2 = policy(z, theta), policy(z2, theta2)
        m1, s1 = dyn(z, a1, jax.lax.stop_gradient(theta))
        m2, s2 = dyn(z2, a2, jax.lax.stop_gradient(theta2))
        w2 = losses.w2_diagonal_gaussians(m1, s1, m2, s2)
        flat = lambda x: x.reshape((-1, x.shape[-1]))
        if self.h.bisim_loss == "batch_frobenius":
            return losses.task_bisim_loss_batch_frobenius(flat(theta), flat(theta2), w2.reshape(-1))
        return losses.task_bisim_loss(flat(theta), flat(theta2), w2.reshape(-1))

    def model_step(self, agent: HiPBMDPState, batch: Transition, key) -> tuple[HiPBMDPState, dict]:
        """One Adam step of {φ, ψ, T, R} on the model objective. ψ's gradient is split into the fit
        and the bisimulation parts to report the bisimulation term's share of it."""
        model_params = self.model_params(agent)
        key, k_fit = self.reconstruction_key(key)
        (_, metrics), grads = jax.value_and_grad(self.fit_losses, has_aux=True)(model_params, batch, k_fit)
        if self.task_encoder:
            bisim_of_psi = lambda psi: self.bisim_loss({**model_params, "psi": psi}, batch, key, agent.sac)
            bisim, g_bisim = jax.value_and_grad(bisim_of_psi)(model_params["psi"])
            g_bisim = jax.tree.map(lambda g: self.alpha_psi * g, g_bisim)
            fit_norm, bisim_norm = _norm(grads["psi"]), _norm(g_bisim)
            metrics["bisim_loss"] = bisim
            metrics["psi_grad_share_bisim"] = bisim_norm / jnp.maximum(fit_norm + bisim_norm, 1e-12)
            grads["psi"] = jax.tree.map(jnp.add, grads["psi"], g_bisim)
        # A frozen ψ takes no step at all (the original skips ψ's optimiser), not a zero gradient:
        # Adam's moments would still move ψ.
        freeze = lambda updates: {**updates, "psi": jax.tree.map(jnp.zeros_like, updates["psi"])}
        model_params, model_opt_state = gradient_step(
            self.model_opt, grads, agent.model_opt_state, model_params,
            edit_updates=freeze if self.task_encoder and self.h.freeze_psi else None)
        agent = agent.replace(sac=agent.sac.replace(encoder_params=model_params["encoder"]),
                              psi_params=model_params["psi"], dynamics_params=model_params["dynamics"],
                              reward_params=model_params["reward"], model_opt_state=model_opt_state,
                              decoder_params=model_params["decoder"])
        return agent, metrics

    # -- the update ---------------------------------------------------------------------------
    def update(self, agent: HiPBMDPState, batch: Transition, key, step) -> tuple[HiPBMDPState, dict]:
        check_update_batch(batch)
        k_critic, k_actor, k_model = jax.random.split(key, 3)
        flat = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), batch)
        theta = self.theta(agent.psi_params, flat.member)
        sac_state, critic_loss, q_mean = sac.critic_step(
            agent.sac, self.sac_cfg, flat.obs, flat.action, flat.reward, flat.terminated, flat.next_obs,
            k_critic, context=theta, next_context=theta)
        sac_state, actor_metrics = sac.actor_step_in_order(agent.sac, sac_state, self.sac_cfg, lambda s: (
            sac.actor_and_alpha_step(s, self.sac_cfg, sac.actor_features(s, self.sac_cfg, flat.obs, theta),
                                     k_actor, step)))
        sac_state = sac.target_step(sac_state, self.sac_cfg, step)
        agent, model_metrics = self.model_step(agent.replace(sac=sac_state), batch, k_model)
        metrics = {"critic_loss": critic_loss, "q_mean": q_mean, "alpha": jnp.exp(agent.sac.log_alpha),
                   **actor_metrics, **model_metrics}
        return agent, jax.tree.map(lambda x: x.astype(jnp.float32), metrics)


def algorithm(config: Config, env, train_members) -> Algorithm:
    """The registry's builder (hipbmdp and its variants). With ψ, held-out members adapt before
    their evaluation: few-shot θ (`evaluate.fewshot_theta`)."""
    model = HiPBMDP(config, env.obs_spec, env.action_size, train_members)
    adapt = None
    if model.task_encoder:
        evaluate.check_unroll_window(config, env.episode_length)
        adapt = functools.partial(evaluate.fewshot_theta, model)
    return Algorithm(init=model.init, update=model.update, adapt=adapt,
                     act=lambda agent, obs, member, key, deterministic, acting=(): model.act(
                         agent, obs, member, key, deterministic))
