"""PEARL (Rakelly et al., 2019) and PEARL + HiP-BMDP (the paper's Algorithm 3), on state.

    pearl          an inference network q_φ(z | c): each context transition c_t = (s, a, r, s')
                   gives a Gaussian factor N(μ_t, σ_t²), q is their product, with β·KL(q ‖ N(0, I));
                   SAC reads [s, z]: the critic's loss trains q_φ through z, the actor reads z with
                   the gradient stopped
    pearl_hipbmdp  + α_φ·L_bisim on q_φ: for member i and a batch of another member j, the
                   distance of their posterior means ‖μ_i − μ_j‖ against W2 of a Gaussian dynamics
                   T(s, a, z) on their own transitions (the W2 target carries no gradient, as in
                   the HiP-BMDP agent), plus T's own fit (eq. 3's model term)

Collection (Algorithm 3's inner loop), per member, in the acting state: a z held for a whole
episode, drawn from the prior for `prior_episodes`, then from q(z | c) for `posterior_episodes`
(c from the member's encoder buffer), in a cycle. Only prior episodes write the encoder buffer,
a ring of the member's last `prior_episodes` episodes: PEARL's separate encoder buffer, which
it clears and refills with prior-z transitions each time it collects for a task. RL batches come
from the member's whole replay. Evaluation adapts online (`adapt`): start from the prior, act,
and update the posterior after every transition.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from hipjax import algorithms, losses, sweep
from hipjax import replay as replay_lib
from hipjax.agents import family_value, sac
from hipjax.algorithms import Algorithm
from hipjax.config import Config, ConfigError
from hipjax.evaluate import collect_online
from hipjax.networks import MLP, GaussianDynamics
from hipjax.optim import gradient_step
from hipjax.types import Transition, check_update_batch

# α_φ: the paper's 0.01 for every family but walker stand's 0.001 (appendix, hyper-parameters).
ALPHA_PHI = {"walker_stand_v0": 0.001, "walker_stand_v1": 0.001}
ALPHA_PHI_DEFAULT = 0.01
VARIANCE_MIN = 1e-7     # oyster's clamp of the factors' variances


def alpha_phi(config: Config) -> float:
    config = algorithms.resolved(config)
    if config.pearl.alpha_phi is not None:
        return sweep.number(config.pearl.alpha_phi)
    return family_value(ALPHA_PHI, config.env.name, ALPHA_PHI_DEFAULT)


# -- the posterior ------------------------------------------------------------------------------
def product_of_gaussians(mean: jax.Array, variance: jax.Array, mask: jax.Array | None = None):
    """The product of the factors N(mean_t, variance_t) over axis -2 ([..., N, Z] -> [..., Z]),
    normalised: precision Σ 1/σ_t², mean σ²·Σ μ_t/σ_t². `mask` [..., N] keeps some factors; with
    none kept the result is the prior N(0, I)."""
    precision = factor_precision(variance)
    if mask is not None:
        precision = precision * mask[..., None]
    return gaussian_of_sums(precision.sum(-2), (precision * mean).sum(-2))


def factor_precision(variance: jax.Array) -> jax.Array:
    """1/σ_t², the variance clamped as oyster does."""
    return 1.0 / jnp.maximum(variance, VARIANCE_MIN)


def gaussian_of_sums(precision: jax.Array, weighted: jax.Array):
    """(mean, variance) of a product of factors from its sums Σ 1/σ_t² and Σ μ_t/σ_t²; with no
    factor (a zero precision) the prior N(0, I)."""
    some = precision > 0
    var = jnp.where(some, 1.0 / jnp.where(some, precision, 1.0), 1.0)
    return jnp.where(some, var * weighted, 0.0), var


def kl_to_standard_normal(mean: jax.Array, variance: jax.Array) -> jax.Array:
    """KL(N(mean, diag variance) ‖ N(0, I)) over the last axis."""
    return 0.5 * jnp.sum(variance + mean ** 2 - 1.0 - jnp.log(variance), axis=-1)


def per_sample(z: jax.Array, rl: Transition) -> jax.Array:
    """A member's z [T, Z] for each of its samples [T, B, Z]."""
    return jnp.broadcast_to(z[:, None], rl.obs.shape[:2] + z.shape[-1:])


@struct.dataclass
class PEARLState:
    sac: sac.SACState             # actor and critics read [s, z]; no encoder of observations
    context_params: dict          # q_φ
    context_opt_state: optax.OptState
    dynamics_params: dict         # T(s, a, z); {} for pearl
    model_opt_state: optax.OptState


@struct.dataclass
class PEARLActing:
    """Per acting member: its z and its encoder buffer of prior-episode context transitions."""
    z: jax.Array            # [M, Z]
    context: jax.Array      # [M, W, D] ring of the last W prior-episode transitions
    written: jax.Array      # [M] int32: transitions written to the ring
    episode: jax.Array      # [M] int32: episodes ended
    key: jax.Array          # this state's PRNG key


@struct.dataclass
class PEARLBatch:
    rl: Transition          # [T, B]: each member's RL batch
    context: jax.Array      # [T, C, D]: each member's context, from its own encoder buffer


class PEARL:
    def __init__(self, config: Config, env, train_members: tuple[int, ...]):
        config = algorithms.resolved(config)
        if len(env.obs_shape) != 1 or sac.is_frames(env.obs_dtype):
            raise ConfigError(f"{config.algo} reads state vectors; set env.obs='state'")
        p = config.pearl
        self.config, self.p, self.sac_cfg = config, p, config.sac
        self.obs_size, self.action_size = env.obs_shape[0], env.action_size
        self.train_members = tuple(train_members)
        self.alpha_phi = alpha_phi(config)
        # T and its loss exist when α_φ > 0, and in every run of an α_φ sweep (one structure for
        # all its values; a 0 among them trains T without letting it act on q_φ).
        self.uses_model = sweep.is_traced(self.alpha_phi) or self.alpha_phi > 0
        if len(self.train_members) < 2 and self.uses_model:
            raise ConfigError(f"{config.algo}: the HiP-BMDP loss pairs two different training members, but "
                              f"env.train_members has {len(self.train_members)}; train on at least two or use pearl")
        self.context_dim = self.obs_size * (2 if p.next_obs_in_context else 1) + self.action_size + 1
        self.buffer_size = p.prior_episodes * env.episode_length
        precision = config.sac.precision
        self.q = MLP(p.context_hidden, 2 * p.latent_size, precision=precision)
        self.dynamics = GaussianDynamics(p.model_hidden, self.obs_size, learn_std=p.model_loss == "nll",
                                         precision=precision)
        self.context_opt, self.model_opt = optax.adam(p.context_lr), optax.adam(p.model_lr)

    # -- parameters -------------------------------------------------------------------------
    def init(self, key) -> PEARLState:
        k_sac, k_q, k_dyn = jax.random.split(key, 3)
        z = self.p.latent_size
        obs_spec = jax.ShapeDtypeStruct((self.obs_size + z,), jnp.float32)
        sac_state = sac.init(k_sac, obs_spec, self.action_size, self.sac_cfg)
        context_params = self.q.init(k_q, jnp.zeros((1, self.context_dim)))
        dynamics_params = {}
        if self.uses_model:
            dynamics_params = self.dynamics.init(k_dyn, jnp.zeros((1, self.obs_size)),
                                                 jnp.zeros((1, self.action_size)), jnp.zeros((1, z)))
        return PEARLState(sac=sac_state, context_params=context_params,
                          context_opt_state=self.context_opt.init(context_params),
                          dynamics_params=dynamics_params, model_opt_state=self.model_opt.init(dynamics_params))

    # -- q_φ ----------------------------------------------------------------------------------
    def context_vector(self, tr: Transition) -> jax.Array:
        """c_t = [s, a, r, s'] (or [s, a, r]) [..., D]."""
        parts = [tr.obs, tr.action, tr.reward[..., None]] + ([tr.next_obs] if self.p.next_obs_in_context else [])
        return jnp.concatenate(parts, -1)

    def factors(self, context_params, context: jax.Array):
        """Each transition's Gaussian factor (μ_t, σ_t²) [..., Z] (oyster: softplus variance)."""
        mean, raw = jnp.split(self.q.apply(context_params, context), 2, axis=-1)
        return mean, jax.nn.softplus(raw)

    def posterior(self, context_params, context: jax.Array, mask=None):
        """q(z | c) [..., Z] for contexts [..., N, D]."""
        return product_of_gaussians(*self.factors(context_params, context), mask)

    # -- acting -------------------------------------------------------------------------------
    def with_z(self, obs, z):
        return jnp.concatenate([obs, z], -1)

    def act(self, agent: PEARLState, obs, member, key, deterministic: bool, acting: PEARLActing):
        return sac.act(agent.sac, self.sac_cfg, self.with_z(obs, acting.z), key, deterministic)

    def init_acting(self, agent, member, key) -> PEARLActing:
        """z = the prior's mean until the first episode ends: the evaluation's zero-shot z, and
        in training the first episode's (acted with warm-up's random actions)."""
        m = member.shape[0]
        return PEARLActing(z=jnp.zeros((m, self.p.latent_size)),
                           context=jnp.zeros((m, self.buffer_size, self.context_dim)),
                           written=jnp.zeros((m,), jnp.int32), episode=jnp.zeros((m,), jnp.int32), key=key)

    def prior_phase(self, episode):
        return episode % (self.p.prior_episodes + self.p.posterior_episodes) < self.p.prior_episodes

    def draw_context(self, acting: PEARLActing, key) -> jax.Array:
        """[M, C, D]: per member, C transitions drawn uniformly from its own encoder buffer."""
        filled = jnp.maximum(jnp.minimum(acting.written, self.buffer_size), 1)
        slots = jax.random.randint(key, (acting.written.shape[0], self.p.context_size), 0, filled[:, None])
        return jnp.take_along_axis(acting.context, slots[..., None], axis=1)

    def observe(self, agent: PEARLState, acting: PEARLActing, tr: Transition) -> PEARLActing:
        """Prior episodes write the encoder buffer; at an episode's end the next one's z is drawn
        from the prior or from the posterior of a context of the member's buffer."""
        writing = self.prior_phase(acting.episode)
        slot = acting.written % self.buffer_size
        rows = jnp.arange(slot.shape[0])
        context = acting.context.at[rows, slot].set(
            jnp.where(writing[:, None], self.context_vector(tr), acting.context[rows, slot]))
        written = acting.written + writing.astype(jnp.int32)
        ended = (tr.terminated > 0) | (tr.truncated > 0)
        episode = acting.episode + ended.astype(jnp.int32)
        key, k_prior, k_context, k_post = jax.random.split(acting.key, 4)
        acting = acting.replace(context=context, written=written, episode=episode, key=key)
        mean, var = self.posterior(agent.context_params, self.draw_context(acting, k_context))
        posterior_z = mean + jnp.sqrt(var) * jax.random.normal(k_post, mean.shape)
        prior_z = jax.random.normal(k_prior, mean.shape)
        next_z = jnp.where(self.prior_phase(episode)[:, None], prior_z, posterior_z)
        return acting.replace(z=jnp.where(ended[:, None], next_z, acting.z))

    def sample(self, replay, key, batch_size, acting: PEARLActing) -> PEARLBatch:
        k_rl, k_context = jax.random.split(key)
        return PEARLBatch(rl=replay_lib.sample(replay, k_rl, batch_size), context=self.draw_context(acting, k_context))

    def random_batch(self, key, rl: Transition) -> PEARLBatch:
        return PEARLBatch(rl=rl, context=jax.random.normal(key, (rl.reward.shape[0], self.p.context_size,
                                                                 self.context_dim)))

    # -- the losses ---------------------------------------------------------------------------
    def model_error(self, dynamics_params, obs, action, z, next_obs):
        mean, std = self.dynamics.apply(dynamics_params, obs, action, z)
        if self.p.model_loss == "nll":
            return jnp.mean(losses.gaussian_nll(mean, std, next_obs))
        return jnp.mean((mean - next_obs) ** 2)

    def bisim_loss(self, dynamics_params, z_mean, rl: Transition, key):
        """Member i against member j = i + shift (mod T), each on its own batch: MSE of
        ‖μ_i − μ_j‖ to W2(T(s_i, a_i, μ_i), T(s_j, a_j, μ_j)), the W2 a fixed target."""
        shift = jax.random.randint(key, (), 1, max(rl.reward.shape[0], 2))
        roll = lambda x: jnp.roll(x, -shift, axis=0)
        tile = lambda z: per_sample(z, rl)
        frozen = jax.lax.stop_gradient(dynamics_params)
        dyn = lambda s, a, z: self.dynamics.apply(frozen, s, a, jax.lax.stop_gradient(z))
        m1, s1 = dyn(rl.obs, rl.action, tile(z_mean))
        m2, s2 = dyn(roll(rl.obs), roll(rl.action), tile(roll(z_mean)))
        w2 = losses.w2_diagonal_gaussians(m1, s1, m2, s2)                         # [T, B]
        distance = losses.euclidean_distance(z_mean, roll(z_mean))                # [T]
        return jnp.mean((distance[:, None] - jax.lax.stop_gradient(w2)) ** 2)

    def actor_features(self, rl: Transition, z: jax.Array) -> jax.Array:
        """[s, sg(z)] [T·B, O + Z], what the actor reads: no gradient reaches q_φ through it."""
        features = jax.lax.stop_gradient(self.with_z(rl.obs, per_sample(z, rl)))
        return features.reshape((-1, features.shape[-1]))

    def _posterior_z(self, context_params, context, noise):
        mean, var = self.posterior(context_params, context)
        return mean, var, mean + jnp.sqrt(var) * noise                            # [T, Z] each

    def objective(self, critic_params, context_params, dynamics_params, agent: PEARLState, batch: PEARLBatch,
                  key):
        """critic loss + β·KL + α_φ·(L_bisim + T's fit on q's z) and T's own fit on sg(z): one
        scalar whose gradients are each part's (critic: its loss; q_φ: all but T's own fit; T:
        its fit). Returns (loss, (metrics, z [T, Z]))."""
        rl = batch.rl
        k_noise, k_critic, k_pair = jax.random.split(key, 3)
        mean, var, z = self._posterior_z(context_params, batch.context, jax.random.normal(k_noise, (
            rl.reward.shape[0], self.p.latent_size)))
        tile = lambda v: per_sample(v, rl)
        flat = lambda x: x.reshape((-1,) + x.shape[2:])
        critic_loss, q_mean = sac.critic_loss_fn(
            critic_params, agent.sac, self.sac_cfg, flat(self.with_z(rl.obs, tile(z))), flat(rl.action),
            flat(rl.reward), flat(rl.terminated), flat(self.with_z(rl.next_obs, jax.lax.stop_gradient(tile(z)))),
            k_critic)
        kl = jnp.sum(kl_to_standard_normal(mean, var))          # summed over members, as oyster
        total = critic_loss + self.p.kl_weight * kl
        metrics = {"critic_loss": critic_loss, "q_mean": q_mean, "kl": kl, "z_variance": jnp.mean(var)}
        if self.uses_model:
            bisim = self.bisim_loss(dynamics_params, mean, rl, k_pair)
            fit_on_q = self.model_error(jax.lax.stop_gradient(dynamics_params), rl.obs, rl.action, tile(mean),
                                        rl.next_obs)
            fit = self.model_error(dynamics_params, rl.obs, rl.action, jax.lax.stop_gradient(tile(mean)), rl.next_obs)
            total = total + self.alpha_phi * (bisim + fit_on_q) + fit
            metrics.update(bisim_loss=bisim, model_loss=fit)
        return total, (metrics, z)

    # -- the update ---------------------------------------------------------------------------
    def update(self, agent: PEARLState, batch: PEARLBatch, key, step):
        """Algorithm 3's step on every training member at once: q_φ, the critics and T from one
        objective, then (on actor steps) the actor and temperature on [s, sg(z)], then targets."""
        check_update_batch(batch.rl)
        k_obj, k_actor = jax.random.split(key)
        (_, (metrics, z)), (g_critic, g_context, g_dynamics) = jax.value_and_grad(
            self.objective, argnums=(0, 1, 2), has_aux=True)(
            agent.sac.critic_params, agent.context_params, agent.dynamics_params, agent, batch, k_obj)
        sac_state = sac.apply_critic_grads(agent.sac, self.sac_cfg, g_critic)
        context_params, context_opt_state = gradient_step(self.context_opt, g_context, agent.context_opt_state,
                                                          agent.context_params)
        dynamics_params, model_opt_state = gradient_step(self.model_opt, g_dynamics, agent.model_opt_state,
                                                         agent.dynamics_params)
        sac_state, actor_metrics = sac.actor_step_in_order(agent.sac, sac_state, self.sac_cfg, lambda s: (
            sac.actor_and_alpha_step(s, self.sac_cfg, self.actor_features(batch.rl, z), k_actor, step)))
        sac_state = sac.target_step(sac_state, self.sac_cfg, step)
        agent = PEARLState(sac=sac_state, context_params=context_params, context_opt_state=context_opt_state,
                           dynamics_params=dynamics_params, model_opt_state=model_opt_state)
        metrics = {**metrics, "alpha": jnp.exp(sac_state.log_alpha), **actor_metrics}
        return agent, jax.tree.map(lambda x: x.astype(jnp.float32), metrics)

    # -- the few-shot evaluation ----------------------------------------------------------------
    def adaptation_steps(self) -> np.ndarray:
        return np.linspace(0, self.p.adapt_steps, self.p.adapt_points).round().astype(np.int32)

    def adapt(self, agent: PEARLState, rollouts, key):
        """Per member, from the prior: `adapt_steps` transitions collected online with the
        deterministic policy and z drawn from the posterior of the transitions so far (updated
        after each); q_φ, actor and critics are not changed. The adapted policy acts with the
        posterior mean. Records the return after each of the earlier `adaptation_steps` (the last
        is the few-shot return itself) and the posterior."""
        k_collect, k_returns = jax.random.split(key)
        members = len(rollouts.family.members)
        z_size = self.p.latent_size

        def act(carry, obs, member, k):
            mean, var = gaussian_of_sums(*carry)          # running sums of the factors so far
            k_z, k_act = jax.random.split(k)
            z = mean + jnp.sqrt(var) * jax.random.normal(k_z, mean.shape)
            return sac.act(agent.sac, self.sac_cfg, self.with_z(obs, z[member]), k_act, True)

        def observe(carry, tr):
            mean, var = self.factors(agent.context_params, self.context_vector(tr))    # [M, Z]
            precision = factor_precision(var)
            return carry[0] + precision, carry[1] + precision * mean

        zeros = jnp.zeros((members, z_size))
        _, data = collect_online(rollouts.family, rollouts.family.model, act, observe, (zeros, zeros), k_collect,
                                 self.p.adapt_steps)                                     # [K, M, ...]
        steps = self.adaptation_steps()
        context = jnp.swapaxes(self.context_vector(data), 0, 1)                           # [M, K, D]
        kept = jnp.arange(self.p.adapt_steps)[None, :] < jnp.asarray(steps)[:, None]      # [P, K]
        means, variances = jax.vmap(lambda mask: self.posterior(
            agent.context_params, context, jnp.broadcast_to(mask, context.shape[:2])))(kept)   # [P, M, Z]

        def policy_at(z_table):
            return lambda obs, member, k: sac.act(agent.sac, self.sac_cfg, self.with_z(obs, z_table[member]), k, True)

        keys = jax.random.split(k_returns, len(steps) - 1)
        curve = jax.lax.map(lambda xs: rollouts.returns(policy_at(xs[0]), xs[1]), (means[:-1], keys))   # [P-1, M]
        records = {"adaptation_returns": curve, "adaptation_steps": jnp.asarray(steps),
                   "z_fewshot": means[-1], "z_fewshot_variance": variances[-1]}
        return policy_at(means[-1]), records


def algorithm(config: Config, env, train_members) -> Algorithm:
    """The registry's builder (pearl, pearl_hipbmdp)."""
    agent = PEARL(config, env, train_members)
    return Algorithm(init=agent.init, act=agent.act, update=agent.update, sample=agent.sample,
                     init_acting=agent.init_acting, observe=agent.observe, adapt=agent.adapt,
                     random_batch=agent.random_batch)
