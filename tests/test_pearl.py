"""PEARL and PEARL + HiP-BMDP: the posterior and KL against closed forms, z learning to tell
members apart, the gradient paths (none to the actor through z), the encoder buffer's members and
phases, the few-shot adaptation, and the config's defaults and refusals."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
import hipjax
from hipjax import algorithms, evaluate
from hipjax.agents import pearl, sac
from hipjax.config import ConfigError
from hipjax.types import Transition

OBS, ACT, EPISODE = 2, 1, 10
ENV = algorithms.EnvSpec((OBS,), jnp.float32, ACT, EPISODE)


def _config(algo="pearl", **overrides):
    small = {"sac.hidden": (32, 32), "pearl.context_hidden": (32,), "pearl.model_hidden": 32,
             "pearl.context_size": 16, "batch_size": 32, **overrides}
    return hipjax.Config.preset("cpu", algo=algo, **small)


def _transitions(rng, t, n, reward, member):
    obs = rng.normal(size=(t, n, OBS)).astype(np.float32)
    return Transition(obs=jnp.asarray(obs), action=jnp.asarray(rng.uniform(-1, 1, (t, n, ACT)), jnp.float32),
                      reward=jnp.broadcast_to(jnp.asarray(reward, jnp.float32)[:, None], (t, n)),
                      next_obs=jnp.asarray(obs + 0.1), terminated=jnp.ones((t, n)), truncated=jnp.zeros((t, n)),
                      member=jnp.broadcast_to(jnp.asarray(member, jnp.int32)[:, None], (t, n)))


# -- closed forms -------------------------------------------------------------------------------

def test_product_of_gaussians_against_the_closed_form():
    rng = np.random.default_rng(0)
    m, v = rng.normal(size=(2, 3)), rng.uniform(0.1, 2.0, size=(2, 3))
    mean, var = pearl.product_of_gaussians(jnp.asarray(m, jnp.float32), jnp.asarray(v, jnp.float32))
    # Two factors: σ² = v1 v2 / (v1 + v2), μ = (m1 v2 + m2 v1) / (v1 + v2).
    np.testing.assert_allclose(var, v[0] * v[1] / (v[0] + v[1]), rtol=1e-5)
    np.testing.assert_allclose(mean, (m[0] * v[1] + m[1] * v[0]) / (v[0] + v[1]), rtol=1e-5, atol=1e-6)
    # One factor is itself; none (all masked) is the prior N(0, I).
    one_mean, one_var = pearl.product_of_gaussians(jnp.asarray(m[:1], jnp.float32), jnp.asarray(v[:1], jnp.float32))
    np.testing.assert_allclose(one_mean, m[0], rtol=1e-6)
    np.testing.assert_allclose(one_var, v[0], rtol=1e-6)
    masked = pearl.product_of_gaussians(jnp.asarray(m, jnp.float32), jnp.asarray(v, jnp.float32), jnp.zeros(2))
    np.testing.assert_array_equal(masked[0], 0.0)
    np.testing.assert_array_equal(masked[1], 1.0)
    # A mask keeping the first factor only is the one-factor product.
    first = pearl.product_of_gaussians(jnp.asarray(m, jnp.float32), jnp.asarray(v, jnp.float32), jnp.array([1.0, 0.0]))
    np.testing.assert_allclose(first[0], one_mean, rtol=1e-6)
    np.testing.assert_allclose(first[1], one_var, rtol=1e-6)


def test_kl_to_the_standard_normal_against_quadrature():
    mean, var = np.array([0.7, -1.3]), np.array([0.4, 2.5])
    x = np.linspace(-15, 15, 200_001)
    total = 0.0
    for m, v in zip(mean, var):     # per dimension, in float64: ∫ p log(p / q)
        p = np.exp(-0.5 * (x - m) ** 2 / v) / np.sqrt(2 * np.pi * v)
        q = np.exp(-0.5 * x ** 2) / np.sqrt(2 * np.pi)
        total += np.trapezoid(p * (np.log(p + 1e-300) - np.log(q)), x)
    got = pearl.kl_to_standard_normal(jnp.asarray(mean, jnp.float32), jnp.asarray(var, jnp.float32))
    np.testing.assert_allclose(got, total, rtol=1e-4)
    assert float(pearl.kl_to_standard_normal(jnp.zeros(3), jnp.ones(3))) == 0.0


# -- learning and gradient paths -----------------------------------------------------------------

def _toy_batches(agent, informative=True):
    """8 batches of two members whose rewards differ only in sign; every transition terminal, so
    the critic's target is the reward. Informative contexts are each member's own; the others
    show both members one context."""
    out = []
    for i in range(8):
        r = np.random.default_rng(i)
        rl = _transitions(r, 2, 32, [1.0, -1.0], [0, 1])
        ctx = _transitions(r, 2, 16, [1.0, -1.0], [0, 1])
        if not informative:
            ctx = jax.tree.map(lambda x: jnp.broadcast_to(x[:1], x.shape), ctx)
        out.append(pearl.PEARLBatch(rl=rl, context=agent.context_vector(ctx)))
    return jax.tree.map(lambda *x: jnp.stack(x), *out)


@pytest.fixture(scope="module")
def toy():
    agent = pearl.PEARL(_config("pearl_hipbmdp"), ENV, (0, 1))
    return agent, _toy_batches(agent)


def test_z_separates_members_whose_rewards_differ(toy):
    """Trained on contexts that show the reward's sign, q_φ gives the members distinct z and the
    critic fits both signs through z; on contexts that do not show it, it cannot."""
    agent, batches = toy

    @jax.jit
    def train(batches, key):
        def body(state, i):
            b = jax.tree.map(lambda x: x[i % 8], batches)
            return agent.update(state, b, jax.random.fold_in(key, i), i)[0], None
        return jax.lax.scan(body, agent.init(jax.random.PRNGKey(0)), jnp.arange(600))[0]

    _, critic = sac._networks(agent.sac_cfg, ACT)

    def fit(state, batches):
        means = agent.posterior(state.context_params, batches.context)[0]              # [8, 2, Z]
        b = jax.tree.map(lambda x: x[0], batches)
        errors = []
        for i, r in enumerate((1.0, -1.0)):
            feats = agent.with_z(b.rl.obs[i], jnp.broadcast_to(means[0, i], (32, means.shape[-1])))
            errors.append(float(jnp.mean(jnp.abs(critic.apply(state.sac.critic_params, feats, b.rl.action[i])[0] - r))))
        between = float(jnp.linalg.norm(means[:, 0].mean(0) - means[:, 1].mean(0)))
        within = float(jnp.linalg.norm(means.std(0), axis=-1).mean())
        return errors, between, within

    errors, between, within = fit(train(batches, jax.random.PRNGKey(2)), batches)
    assert max(errors) < 0.25 and between > 3 * within, (errors, between, within)
    blind = _toy_batches(agent, informative=False)
    errors, between, _ = fit(train(blind, jax.random.PRNGKey(2)), blind)
    assert between == 0.0 and np.mean(errors) > 0.6, (errors, between)


def test_no_gradient_reaches_the_actor_through_z(toy):
    agent, batches = toy
    state = jax.jit(agent.init)(jax.random.PRNGKey(0))      # jitted here: eagerly, hundreds of op compiles
    b = jax.tree.map(lambda x: x[0], batches)
    noise = jax.random.normal(jax.random.PRNGKey(3), (2, agent.p.latent_size))

    def actor_loss(context_params):
        _, _, z = agent._posterior_z(context_params, b.context, noise)
        return sac.actor_loss_fn(state.sac.actor_params, state.sac, agent.sac_cfg, agent.actor_features(b.rl, z),
                                 jax.random.PRNGKey(4))[0]

    grads = jax.jit(jax.grad(actor_loss))(state.context_params)
    assert all(bool(jnp.all(g == 0)) for g in jax.tree.leaves(grads))
    # ... while the critic's loss, the KL and the HiP-BMDP term do reach q_φ, and T learns.
    _, g_context, g_dynamics = jax.jit(jax.grad(lambda *p: agent.objective(*p, state, b, jax.random.PRNGKey(5))[0],
                                                argnums=(0, 1, 2)))(state.sac.critic_params, state.context_params,
                                                                    state.dynamics_params)
    assert sum(float(jnp.abs(g).sum()) for g in jax.tree.leaves(g_context)) > 0
    assert sum(float(jnp.abs(g).sum()) for g in jax.tree.leaves(g_dynamics)) > 0


def test_the_bisim_target_carries_no_gradient_into_t(toy):
    agent, batches = toy
    state = jax.jit(agent.init)(jax.random.PRNGKey(0))
    b = jax.tree.map(lambda x: x[0], batches)
    mean, _ = jax.jit(agent.posterior)(state.context_params, b.context)
    grads = jax.jit(jax.grad(agent.bisim_loss))(state.dynamics_params, mean, b.rl, jax.random.PRNGKey(6))
    assert all(bool(jnp.all(g == 0)) for g in jax.tree.leaves(grads))


# -- the encoder buffer ----------------------------------------------------------------------------

def test_contexts_come_from_the_members_own_prior_episodes():
    agent = pearl.PEARL(_config(**{"pearl.prior_episodes": 1, "pearl.posterior_episodes": 1}), ENV, (3, 5))
    state = agent.init(jax.random.PRNGKey(0))
    member = jnp.array([3, 5], jnp.int32)
    acting = agent.init_acting(state, member, jax.random.PRNGKey(1))
    zs = []
    for t in range(3 * EPISODE):
        episode = t // EPISODE
        # obs carries the member and the episode; the last step of each episode ends it.
        obs = jnp.stack([member.astype(jnp.float32), jnp.full((2,), float(episode))], -1)
        tr = Transition(obs=obs, action=jnp.zeros((2, ACT)), reward=jnp.zeros(2), next_obs=obs,
                        terminated=jnp.zeros(2), truncated=jnp.full((2,), float(t % EPISODE == EPISODE - 1)),
                        member=member)
        acting = agent.observe(state, acting, tr)
        zs.append(np.asarray(acting.z))
        if t == 2 * EPISODE - 1:   # after the posterior episode: the buffer holds episode 0 only
            np.testing.assert_array_equal(np.asarray(acting.context)[:, :, 1], 0.0)
    np.testing.assert_array_equal(np.asarray(acting.written), [2 * EPISODE] * 2)
    np.testing.assert_array_equal(np.asarray(acting.context)[:, :, 1], 2.0)   # episode 2 replaced episode 0
    # z is held within an episode and redrawn when one ends.
    assert all(np.array_equal(zs[t], zs[t - 1]) for t in range(1, 3 * EPISODE) if t % EPISODE != EPISODE - 1)
    assert not np.array_equal(zs[EPISODE - 1], zs[EPISODE - 2])
    context = agent.draw_context(acting, jax.random.PRNGKey(2))
    np.testing.assert_array_equal(np.asarray(context)[..., 0], np.asarray(member)[:, None] * np.ones((1, 16)))
    # The program's sample: each row's context is its member's.
    from hipjax import replay as replay_lib
    replay = replay_lib.init(2, 8, jax.ShapeDtypeStruct((OBS,), jnp.float32), ACT)
    replay = replay_lib.add(replay, tr)
    batch = agent.sample(replay, jax.random.PRNGKey(3), 4, acting)
    rows = np.asarray(batch.rl.member)[:, :1] * np.ones((1, 16))
    np.testing.assert_array_equal(np.asarray(batch.context)[..., 0], rows)


# -- the few-shot evaluation -------------------------------------------------------------------------

def test_adaptation_infers_z_only_and_the_policy_is_the_trained_actors():
    family = envs.make("cartpole_swingup_v0")
    config = _config(**{"env.name": family.name, "pearl.adapt_steps": 20, "pearl.adapt_points": 3})
    algo = algorithms.make(config, algorithms.EnvSpec.of(family), family.split["train"])
    agent = algo.init(jax.random.PRNGKey(0))
    rollouts = evaluate.Rollouts(family, 1)
    model = pearl.PEARL(config, algorithms.EnvSpec.of(family), family.split["train"])

    @jax.jit
    def run(agent, key):
        policy, records = algo.adapt(agent, rollouts, key)
        obs = jax.random.normal(jax.random.PRNGKey(7), (8, family.obs_size))
        return policy(obs, jnp.arange(8), jax.random.PRNGKey(8)), obs, records

    actions, obs, records = run(agent, jax.random.PRNGKey(1))
    # The adapted policy is the untouched actor at the posterior's mean.
    expected = sac.act(agent.sac, model.sac_cfg, model.with_z(obs, records["z_fewshot"]), None, True)
    np.testing.assert_allclose(actions, expected, rtol=1e-6)
    assert records["adaptation_returns"].shape == (2, 8)
    np.testing.assert_array_equal(records["adaptation_steps"], [0, 10, 20])
    # 20 factors narrow the posterior from the prior's unit variance.
    assert float(records["z_fewshot_variance"].max()) < 1.0


# -- config ------------------------------------------------------------------------------------------

def test_presets_give_pearls_hyper_parameters_and_the_variants_refuse_contradictions():
    c = hipjax.Config.preset("cpu", algo="pearl")
    assert (c.sac.hidden, c.sac.actor_lr, c.sac.critic_tau, c.batch_size, c.update) == ((300,) * 3, 3e-4, 0.005,
                                                                                        256, "joint")
    assert (c.pearl.latent_size, c.pearl.context_size, c.pearl.kl_weight) == (5, 64, 0.1)
    paper = hipjax.Config.preset("paper", algo="pearl_hipbmdp", **{"env.name": "walker_walk_v1"})
    assert (paper.batch_size, paper.updates_per_step, paper.replay_capacity, paper.sac.hidden) == (
        256, 1, 1_000_000, (300,) * 3)
    assert pearl.alpha_phi(paper) == 0.01 and pearl.alpha_phi(hipjax.replace(paper, algo="pearl")) == 0.0
    assert pearl.alpha_phi(hipjax.replace(paper, **{"env.name": "walker_stand_v1"})) == 0.001
    # A user's value still wins over the preset's.
    assert hipjax.Config.preset("cpu", algo="pearl", batch_size=64).batch_size == 64
    with pytest.raises(ConfigError, match=r"pearl\.alpha_phi"):
        hipjax.Config(algo="pearl", pearl=hipjax.config.PEARLConfig(alpha_phi=0.01))
    with pytest.raises(ConfigError, match=r"env\.obs"):
        hipjax.Config.preset("cpu", algo="pearl", **{"env.obs": "pixels"})
    with pytest.raises(ConfigError, match="update"):
        hipjax.Config.preset("cpu", algo="pearl_hipbmdp", update="per_task")
    with pytest.raises(ConfigError, match="adapt_points"):
        hipjax.Config(pearl=hipjax.config.PEARLConfig(adapt_steps=3, adapt_points=5))
    with pytest.raises(ConfigError, match="at least two"):
        pearl.PEARL(_config("pearl_hipbmdp", **{"env.train_members": (1,)}), ENV, (1,))
