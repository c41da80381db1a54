"""SAC pieces against hand computations and numerical references, and the update's schedule."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.stats import norm

from conftest import random_batch
from hipjax import losses, schedule
from hipjax.agents import sac
from hipjax.config import SACConfig
from hipjax.networks import MLP, TanhGaussianActor, TwinCritic

OBS, ACT, T, B = 4, 2, 2, 8
OBS_SPEC = jax.ShapeDtypeStruct((OBS,), jnp.float32)   # one state observation
# Distinct periods so a swapped schedule fails: step 2 trains the actor only, step 3 moves the target only.
# The by-hand SAC tests read raw observations; the encoder is tested on its own below.
CFG = SACConfig(hidden=(32, 32), actor_update_period=2, target_update_period=3, encoder="none")


def _tree_equal(a, b):
    return all(jax.tree.leaves(jax.tree.map(lambda x, y: bool(jnp.array_equal(x, y)), a, b)))


@pytest.fixture(scope="module")
def init():
    return jax.jit(lambda key: sac.init(key, OBS_SPEC, ACT, CFG))


@pytest.fixture(scope="module")
def agent(init):
    return init(jax.random.PRNGKey(0))


@pytest.fixture(scope="module")
def update():
    return jax.jit(lambda agent, batch, key, step: sac.update(agent, CFG, batch, key, jnp.int32(step)))


@pytest.fixture(scope="module")
def batch():
    return random_batch(jax.random.PRNGKey(1), tuple(range(T)), B, OBS, ACT)


# -- losses -------------------------------------------------------------------------------------

def test_soft_bellman_target_by_hand():
    target = losses.soft_bellman_target(
        reward=jnp.array([1.0, 2.0, -0.5]), terminated=jnp.array([0.0, 1.0, 0.0]),
        next_q1=jnp.array([3.0, 5.0, -1.0]), next_q2=jnp.array([4.0, 2.0, -2.0]),
        next_log_prob=jnp.array([-1.0, 7.0, 0.5]), alpha=0.2, discount=0.9)
    # row 0: min is q1, 1 + .9(3 + .2); row 1: terminated, reward only; row 2: min is q2, -.5 + .9(-2 - .1)
    np.testing.assert_allclose(target, [3.88, 2.0, -2.39], rtol=1e-6)


def test_tanh_gaussian_density_1d_against_change_of_variables():
    mean, std, h = 0.3, np.exp(-0.5), 1e-4
    x = np.array([-0.95, -0.5, 0.0, 0.4, 0.9, 0.99])
    cdf = lambda a: norm.cdf(np.arctanh(a), mean, std)
    density = (cdf(x + h) - cdf(x)) / h
    u = jnp.arctanh(jnp.asarray(x + h / 2, jnp.float32))[:, None]
    log_prob = losses.tanh_gaussian_log_prob(u, jnp.full_like(u, mean), jnp.full_like(u, -0.5))
    np.testing.assert_allclose(np.exp(log_prob), density, rtol=1e-3)


def test_tanh_gaussian_log_prob_multi_d_against_naive_float64():
    rng = np.random.default_rng(0)
    mean = rng.normal(size=(6, 3))
    log_std = rng.uniform(-2, 1, size=(6, 3))
    u = np.clip(mean + np.exp(log_std) * rng.normal(size=(6, 3)), -6, 6)
    naive = (norm.logpdf(u, mean, np.exp(log_std)) - np.log(1 - np.tanh(u) ** 2)).sum(-1)
    got = losses.tanh_gaussian_log_prob(*(jnp.asarray(v, jnp.float32) for v in (u, mean, log_std)))
    np.testing.assert_allclose(got, naive, rtol=1e-5, atol=1e-4)


def test_tanh_correction_is_finite_where_the_naive_form_is_not():
    u = jnp.array([[30.0, -30.0]])
    got = losses.tanh_gaussian_log_prob(u, jnp.zeros_like(u), jnp.zeros_like(u))
    # log(1 - tanh²u) = -2 log cosh u = 2(log 2 - |u|) to float64 precision at |u| = 30
    expected = norm.logpdf([30.0, -30.0]).sum() - 2 * 2 * (np.log(2) - 30.0)
    np.testing.assert_allclose(got, [expected], rtol=1e-6)


def test_sample_is_reparameterised_and_consistent_with_log_prob():
    key = jax.random.PRNGKey(3)
    mean = jnp.array([[0.1, -2.0, 3.0]] * 4)
    log_std = jnp.array([[-1.0, 0.5, -10.0]] * 4)
    action, log_prob = losses.tanh_gaussian_sample_and_log_prob(key, mean, log_std)
    noise = np.asarray(jax.random.normal(key, mean.shape), np.float64)
    u = np.asarray(mean, np.float64) + np.exp(np.asarray(log_std, np.float64)) * noise
    np.testing.assert_allclose(action, np.tanh(u), rtol=1e-6)
    # Referenced to ε in float64: at std = e^-10, (u - mean)/std in float32 would be off by ~1e-3.
    expected = (norm.logpdf(noise) - np.asarray(log_std, np.float64) - np.log(1 - np.tanh(u) ** 2)).sum(-1)
    assert log_prob.shape == (4,)
    np.testing.assert_allclose(log_prob, expected, rtol=1e-5)


def test_polyak_is_exact():
    target = {"a": jnp.array([0.0, 4.0, -8.0]), "b": {"c": jnp.array(2.0)}}
    online = {"a": jnp.array([4.0, 0.0, 8.0]), "b": {"c": jnp.array(-2.0)}}
    out = losses.polyak(target, online, 0.25)
    np.testing.assert_array_equal(out["a"], [1.0, 3.0, -4.0])
    np.testing.assert_array_equal(out["b"]["c"], 1.0)


# -- networks and the loss functions (each test one jitted call: eager flax is slow here) ------

def test_log_std_bounded_and_tanh_rescaled(agent):
    actor = TanhGaussianActor(CFG.hidden, ACT, CFG.log_std_min, CFG.log_std_max)
    raw = lambda x: MLP(CFG.hidden, 2 * ACT).apply({"params": agent.actor_params["params"]["MLP_0"]}, x)[:, ACT:]
    x = jax.random.normal(jax.random.PRNGKey(1), (64, OBS))
    scales = jnp.array([1.0, 1e6, -1e6, 1e30])[:, None, None]
    log_std, raws = jax.jit(jax.vmap(lambda x: (actor.apply(agent.actor_params, x)[1], raw(x))))(scales * x)
    assert bool(jnp.all((log_std >= CFG.log_std_min) & (log_std <= CFG.log_std_max)))
    expected = CFG.log_std_min + 0.5 * (CFG.log_std_max - CFG.log_std_min) * (jnp.tanh(raws[0]) + 1)
    np.testing.assert_allclose(log_std[0], expected, rtol=1e-6, atol=1e-6)


def test_act_and_twin_heads(agent):
    obs = jax.random.normal(jax.random.PRNGKey(2), (3, 5, OBS))
    k1, k2 = jax.random.split(jax.random.PRNGKey(3))

    @jax.jit
    def run(agent):
        mean, _ = TanhGaussianActor(CFG.hidden, ACT, CFG.log_std_min, CFG.log_std_max).apply(agent.actor_params, obs)
        actions = [sac.act(agent, CFG, obs, k, det) for k, det in ((k1, True), (k2, True), (k1, False), (k2, False))]
        return jnp.tanh(mean), actions, TwinCritic(CFG.hidden).apply(agent.critic_params, obs, actions[0])

    tanh_mean, (d1, d2, a1, a2), (q1, q2) = run(agent)
    np.testing.assert_allclose(d1, tanh_mean, rtol=1e-6)
    np.testing.assert_array_equal(d1, d2)
    assert a1.shape == (3, 5, ACT) and bool(jnp.all(jnp.abs(a1) <= 1)) and not bool(jnp.allclose(a1, a2))
    assert q1.shape == q2.shape == (3, 5) and not bool(jnp.allclose(q1, q2))


def test_loss_functions_read_the_right_parameters(init, agent, batch):
    # A target critic unlike the online one, so reading the wrong one shows.
    agent = agent.replace(target_critic_params=init(jax.random.PRNGKey(10)).critic_params)
    obs, action, reward, next_obs = batch.obs[0], batch.action[0], batch.reward[0], batch.next_obs[0]
    terminated = jnp.array([1.0, 0.0] * (B // 2))
    key = jax.random.PRNGKey(11)

    @jax.jit
    def run(agent):
        actor, critic = TanhGaussianActor(CFG.hidden, ACT, CFG.log_std_min, CFG.log_std_max), TwinCritic(CFG.hidden)
        alpha = jnp.exp(agent.log_alpha)
        sample = lambda x: losses.tanh_gaussian_sample_and_log_prob(key, *actor.apply(agent.actor_params, x))
        next_action, next_log_prob = sample(next_obs)
        next_q = jnp.minimum(*critic.apply(agent.target_critic_params, next_obs, next_action))
        y = reward + CFG.discount * (1 - terminated) * (next_q - alpha * next_log_prob)
        q1, q2 = critic.apply(agent.critic_params, obs, action)
        new_action, log_prob = sample(obs)
        q = jnp.minimum(*critic.apply(agent.critic_params, obs, new_action))
        expected = (jnp.mean((q1 - y) ** 2) + jnp.mean((q2 - y) ** 2), jnp.mean((q1 + q2) / 2),
                    jnp.mean(alpha * log_prob - q), log_prob)
        got = (*sac.critic_loss_fn(agent.critic_params, agent, CFG, obs, action, reward, terminated, next_obs, key),
               *sac.actor_loss_fn(agent.actor_params, agent, CFG, obs, key))
        return expected, got

    for e, g in zip(*run(agent)):
        np.testing.assert_allclose(g, e, rtol=1e-5)


def test_metrics_are_float32_scalars(agent, update, batch):
    _, metrics = update(agent, batch, jax.random.PRNGKey(0), 0)
    assert set(metrics) == {"critic_loss", "actor_loss", "actor_alpha_loss", "alpha", "q_mean", "actor_entropy"}
    assert all(m.shape == () and m.dtype == jnp.float32 and bool(jnp.isfinite(m)) for m in metrics.values())
    # Off actor steps the actor metrics are zeros of the same structure (not computed).
    _, off = update(agent, batch, jax.random.PRNGKey(0), 1)
    assert set(off) == set(metrics)
    assert all(float(v) == 0.0 for k, v in off.items() if k.startswith("actor_"))


def test_periodic_steps_stay_real_branches_under_a_seed_vmap(agent, batch):
    # The loop step is shared by the seeds (unbatched), so vmapping over seeds must keep the
    # actor and target conds as conds; a per-seed counter turns them into selects that run the
    # actor step on every update.
    agents = jax.tree.map(lambda x: jnp.stack([x, x]), agent)
    jaxpr = jax.make_jaxpr(jax.vmap(lambda a, k, step: sac.update(a, CFG, batch, k, step), in_axes=(0, 0, None)))(
        agents, jax.random.split(jax.random.PRNGKey(0), 2), jnp.int32(0))
    assert str(jaxpr).count("cond[") == 2


def test_period_one_steps_without_a_cond_and_computes_what_the_taken_cond_does(agent, update, batch):
    """With actor and target periods of 1 (Brax's and the original's schedule) the update has no
    cond at all; its result is the periodic update's on a step where both conds are taken."""
    every = dataclasses.replace(CFG, actor_update_period=1, target_update_period=1)
    key = jax.random.PRNGKey(6)
    jaxpr = jax.make_jaxpr(lambda a, step: sac.update(a, every, batch, key, step))(agent, jnp.int32(1))
    assert "cond[" not in str(jaxpr)
    direct, _ = jax.jit(lambda a: sac.update(a, every, batch, key, jnp.int32(1)))(agent)
    taken, _ = update(agent, batch, key, 0)          # step 0: CFG's actor and target steps
    assert not _tree_equal(direct.actor_params, agent.actor_params)
    jax.tree.map(lambda x, y: np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-6), direct, taken)


def test_a_cond_with_zero_metrics_traces_its_step_once_and_zeroes_the_metrics_it_skips():
    """`schedule.cond_or_zero_metrics`: the step runs where the predicate holds, else the operand
    is kept and the metrics are zeros of the step's structure; the step is traced once (a second
    trace for the metrics' shapes doubled the update's tracing, four times over when nested)."""
    traces = []

    def step(x, scale):
        traces.append(1)
        return x * scale, {"norm": jnp.sum(x * scale), "count": jnp.ones((2,), jnp.int32)}

    run = jax.jit(lambda pred, x: schedule.cond_or_zero_metrics(pred, step, x, 3.0))
    x = jnp.arange(4.0)
    taken, metrics = run(True, x)
    assert len(traces) == 1
    np.testing.assert_array_equal(taken, 3.0 * x)
    assert float(metrics["norm"]) == 18.0 and metrics["count"].tolist() == [1, 1]
    kept, zeros = run(False, x)
    np.testing.assert_array_equal(kept, x)
    assert float(zeros["norm"]) == 0.0 and zeros["count"].tolist() == [0, 0] and zeros["count"].dtype == jnp.int32
    # Nested, as the program's update around an agent's periodic actor step: still one trace.
    traces.clear()
    jax.make_jaxpr(lambda p, q, x: schedule.cond_or_zero_metrics(
        p, lambda y, s: schedule.cond_or_zero_metrics(q, step, y, s), x, 2.0))(True, True, x)
    assert len(traces) == 1


def test_the_parallel_order_steps_the_actor_on_the_critic_before_its_step(agent, update, batch):
    """update_order=parallel (Brax's): the critic steps as in the original's order, and the actor
    and temperature take the step they would take on the agent before the critic's step."""
    parallel = dataclasses.replace(CFG, update_order="parallel")
    key = jax.random.PRNGKey(7)
    step = jnp.int32(0)                                   # an actor step of CFG
    got, _ = jax.jit(lambda a: sac.update(a, parallel, batch, key, step))(agent)
    sequential, _ = update(agent, batch, key, 0)
    flat = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), batch)
    _, actor_key = jax.random.split(key)
    alone, _ = jax.jit(lambda a: sac.actor_and_alpha_step(a, parallel, sac.actor_features(a, parallel, flat.obs),
                                                          actor_key, step))(agent)
    close = lambda x, y: np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-6)
    jax.tree.map(close, (got.critic_params, got.critic_opt_state), (sequential.critic_params,
                                                                    sequential.critic_opt_state))
    jax.tree.map(close, (got.actor_params, got.actor_opt_state, got.log_alpha),
                 (alone.actor_params, alone.actor_opt_state, alone.log_alpha))
    assert not _tree_equal(sequential.actor_params, alone.actor_params)   # the orders differ


def test_in_the_parallel_order_no_agents_actor_step_waits_for_its_critic_step():
    """For every algorithm: with update_order=parallel, the new actor and temperature (and
    Distral's π0) read neither the critic's nor the encoder's optimiser state (the critic step's
    only inputs of its own), so the actor's gradient need not wait for the critic's step; in the
    original's order they read the critic's."""
    from jax._src.interpreters import partial_eval as pe

    from hipjax import algorithms, presets
    from hipjax.bench.measure import random_batch as bench_batch

    env = algorithms.EnvSpec((5,), jnp.float32, 1, 500)
    members = (1, 2, 5, 6)
    for algo in algorithms.ALGOS:
        reads = {}
        for order in ("sequential", "parallel"):
            cfg = presets.preset("cpu", env="cartpole_swingup_v0", algo=algo, **{"sac.update_order": order})
            built = algorithms.make(cfg, env, members)
            agent = jax.eval_shape(built.init, jax.random.PRNGKey(0))
            def make_batch():
                b = bench_batch(jax.random.PRNGKey(0), (4, 8), jax.ShapeDtypeStruct((5,), jnp.float32), 1, members)
                return built.random_batch(jax.random.PRNGKey(1), b) if built.random_batch else b
            batch = jax.eval_shape(make_batch)
            sac_of = lambda a: a if isinstance(a, sac.SACState) else getattr(a, "sac", None) or a.tasks
            # Distral's π0 steps with the task actors, so it belongs to the actor step too.
            actor_of = lambda a: (sac_of(a).actor_params, sac_of(a).log_alpha, getattr(a, "central_params", ()))
            closed = jax.make_jaxpr(lambda a, b: actor_of(built.update(a, b, jax.random.PRNGKey(2), jnp.int32(0))[0]))(
                agent, batch)
            _, used = pe.dce_jaxpr(closed.jaxpr, [True] * len(closed.jaxpr.outvars))
            inputs = jax.tree_util.tree_flatten_with_path(agent)[0]       # the agent's leaves come first
            reads[order] = {jax.tree_util.keystr(path) for (path, _), u in zip(inputs, used) if u}
        # The critic step's own inputs: the critic's Adam state, and the encoder's (φ steps with
        # the critic; an agent without φ has no such leaves).
        critic_state = lambda names: {n for n in names if "critic_opt_state" in n or "encoder_opt_state" in n}
        assert {n for n in critic_state(reads["sequential"]) if "critic_opt_state" in n}, algo
        assert not critic_state(reads["parallel"]), (algo, sorted(critic_state(reads["parallel"])))


def test_target_moves_only_on_target_steps(agent, update, batch):
    key = jax.random.PRNGKey(4)
    still, _ = update(agent, batch, key, 2)
    assert _tree_equal(still.target_critic_params, agent.target_critic_params)
    assert not _tree_equal(still.critic_params, agent.critic_params)
    moved, _ = update(agent, batch, key, 3)
    assert not _tree_equal(moved.target_critic_params, agent.target_critic_params)
    expected = losses.polyak(agent.target_critic_params, moved.critic_params, CFG.critic_tau)
    jax.tree.map(lambda x, y: np.testing.assert_allclose(x, y, rtol=1e-6, atol=1e-7),
                 moved.target_critic_params, expected)


def test_actor_and_alpha_move_only_on_actor_steps(agent, update, batch):
    key = jax.random.PRNGKey(5)
    still, _ = update(agent, batch, key, 3)
    assert _tree_equal(still.actor_params, agent.actor_params)
    assert _tree_equal(still.log_alpha, agent.log_alpha)
    moved, metrics = update(agent, batch, key, 2)
    assert not _tree_equal(moved.actor_params, agent.actor_params)
    # A first Adam step has size alpha_lr whatever the gradient's scale; α rises iff the entropy
    # is below the target -|A|.
    np.testing.assert_allclose(moved.log_alpha - agent.log_alpha,
                               CFG.alpha_lr * np.sign(-ACT - metrics["actor_entropy"]), rtol=1e-2)


def test_critic_converges_to_constant_terminal_reward(agent, update, batch):
    toy = batch.replace(reward=jnp.ones((T, B)), terminated=jnp.ones((T, B)))
    losses_seen = []
    current = agent
    for i, key in enumerate(jax.random.split(jax.random.PRNGKey(6), 500)):
        current, metrics = update(current, toy, key, i)
        losses_seen.append(float(metrics["critic_loss"]))
    q1, q2 = TwinCritic(CFG.hidden).apply(current.critic_params, toy.obs, toy.action)
    np.testing.assert_allclose(q1, 1.0, atol=0.05)
    np.testing.assert_allclose(q2, 1.0, atol=0.05)
    assert losses_seen[-1] < 1e-2 * losses_seen[0]


def test_truncation_is_ignored_termination_is_not(agent, update, batch):
    key = jax.random.PRNGKey(7)
    base, base_metrics = update(agent, batch, key, 0)
    truncated, truncated_metrics = update(agent, batch.replace(truncated=jnp.ones((T, B))), key, 0)
    assert _tree_equal(base_metrics, truncated_metrics)
    assert _tree_equal(base.critic_params, truncated.critic_params)
    _, terminated_metrics = update(agent, batch.replace(terminated=jnp.ones((T, B))), key, 0)
    assert float(terminated_metrics["critic_loss"]) != float(base_metrics["critic_loss"])


@pytest.mark.parametrize("step", [2, 3])
def test_vmapped_update_matches_per_seed(init, update, batch, step):
    # Seeds share the loop step: step 2 is an actor step, step 3 a target step.
    seeds = [init(jax.random.PRNGKey(8 + i)) for i in range(2)]
    agents = jax.tree.map(lambda *x: jnp.stack(x), *seeds)
    keys = jax.random.split(jax.random.PRNGKey(9), 2)
    batched, _ = jax.vmap(update, in_axes=(0, None, 0, None))(agents, batch, keys, step)
    for i, seed in enumerate(seeds):
        single, _ = update(seed, batch, keys[i], step)
        jax.tree.map(lambda x, y: np.testing.assert_allclose(x[i], y, rtol=1e-5, atol=1e-6), batched, single)


# -- the encoder φ every method has ------------------------------------------------------------

ENC = SACConfig(hidden=(32, 32), actor_update_period=2, target_update_period=3, encoder_hidden=(16,), latent_dim=5)


def test_encoder_trained_by_the_critic_only_and_its_target_by_polyak(batch):
    agent = jax.jit(lambda k: sac.init(k, OBS_SPEC, ACT, ENC))(jax.random.PRNGKey(0))   # eagerly: 100s of op compiles
    assert agent.encoder_params["params"]["MLP_0"]["Dense_0"]["kernel"].shape == (OBS, 16)
    assert agent.actor_params["params"]["MLP_0"]["Dense_0"]["kernel"].shape[0] == ENC.latent_dim
    flat = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), batch)
    key = jax.random.PRNGKey(1)
    # The actor's loss does not reach φ (the original's detach); the critic's does.
    actor_of_encoder = lambda enc: sac.actor_loss_fn(agent.actor_params, agent, ENC, sac.actor_features(
        agent.replace(encoder_params=enc), ENC, flat.obs), key)[0]
    grads = jax.jit(jax.grad(actor_of_encoder))(agent.encoder_params)
    assert all(float(jnp.abs(g).max()) == 0 for g in jax.tree.leaves(grads))
    critic_of_encoder = lambda enc: sac.critic_loss_fn(agent.critic_params, agent, ENC, flat.obs, flat.action,
                                                       flat.reward, flat.terminated, flat.next_obs, key,
                                                       encoder_params=enc)[0]
    grads = jax.jit(jax.grad(critic_of_encoder))(agent.encoder_params)
    assert all(float(jnp.abs(g).max()) > 0 for g in jax.tree.leaves(grads))
    update = jax.jit(lambda a, step: sac.update(a, ENC, batch, key, jnp.int32(step)))
    still, _ = update(agent, 2)                   # actor step, no target step
    assert not _tree_equal(still.encoder_params, agent.encoder_params)
    assert _tree_equal(still.target_encoder_params, agent.target_encoder_params)
    moved, _ = update(agent, 3)                   # target step
    expected = losses.polyak(agent.target_encoder_params, moved.encoder_params, ENC.encoder_tau)
    jax.tree.map(lambda x, y: np.testing.assert_allclose(x, y, rtol=1e-6, atol=1e-7),
                 moved.target_encoder_params, expected)
    # The target reads the target encoder: moving it changes the critic loss.
    shifted = agent.replace(target_encoder_params=jax.tree.map(lambda x: x + 0.1, agent.target_encoder_params))
    loss = jax.jit(lambda a: sac.critic_loss_fn(a.critic_params, a, ENC, flat.obs, flat.action, flat.reward,
                                                flat.terminated, flat.next_obs, key)[0])
    assert float(loss(shifted)) != float(loss(agent))
