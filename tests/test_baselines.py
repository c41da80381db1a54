"""PCGrad, GradNorm and Distral: the combiners against their defining properties and a NumPy
reference, Distral's target by hand, and each agent's jitted update on a random [T, B] batch."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hipjax
from conftest import random_batch
from hipjax import algorithms, losses, optim
from hipjax.agents import distral
from hipjax.config import BaselineConfig, Config, SACConfig

OBS, ACT, T, B = 5, 2, 4, 8
OBS_SPEC = jax.ShapeDtypeStruct((OBS,), jnp.float32)   # one state observation
TRAIN = (0, 2, 5, 7)   # member ids != rows, so routing by id is exercised
ENV = algorithms.EnvSpec((OBS,), jnp.float32, ACT, 500)


def _tree_equal(a, b):
    return all(jax.tree.leaves(jax.tree.map(lambda x, y: bool(jnp.array_equal(x, y)), a, b)))


def _finite(tree):
    return all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(tree))


# -- PCGrad -------------------------------------------------------------------------------------

def _conflicting_grads(seed, t=T, d=12):
    rng = np.random.default_rng(seed)
    g = rng.normal(size=(t, d)).astype(np.float32)
    g[1] = -g[0] + 0.1 * g[1]       # rows 0 and 1 conflict strongly
    return jnp.asarray(g)


def _reference_project(flat, partners):
    """mtrl's loop: g_i -= min(g_i·ĝ_j, 0) ĝ_j over i's partners in order, ĝ_j the original, normalised."""
    flat, partners = np.asarray(flat, np.float64), np.asarray(partners)
    out = flat.copy()
    for i in range(flat.shape[0]):
        for j in partners[i]:
            unit = flat[j] / np.linalg.norm(flat[j])
            out[i] -= min(out[i] @ unit, 0.0) * unit
    return out


@pytest.mark.parametrize("mode", ["one", "all"])
def test_pcgrad_partners_are_other_tasks(mode):
    partners = np.asarray(optim.pcgrad_partners(jax.random.PRNGKey(3), T, mode))
    assert partners.shape == (T, 1 if mode == "one" else T - 1)
    for i, row in enumerate(partners):
        assert i not in row and np.all((row >= 0) & (row < T)) and len(set(row)) == len(row)
        if mode == "all":
            assert set(row) == set(range(T)) - {i}


@pytest.mark.parametrize("mode", ["one", "all"])
def test_pcgrad_projection_removes_the_conflict_and_matches_reference(mode):
    seen_conflict = False
    for seed in range(6):
        flat = _conflicting_grads(seed)
        partners = optim.pcgrad_partners(jax.random.PRNGKey(seed), T, mode)
        projected, conflicts = jax.jit(optim.pcgrad_project)(flat, partners)
        projected, flat_np, partners = np.asarray(projected), np.asarray(flat), np.asarray(partners)
        np.testing.assert_allclose(projected, _reference_project(flat_np, partners), rtol=1e-4, atol=1e-5)
        for i in range(T):
            last = partners[i, -1]    # the last projection leaves g_i orthogonal or aligned to g_last
            scale = np.linalg.norm(flat_np[i]) * np.linalg.norm(flat_np[last])
            assert projected[i] @ flat_np[last] >= -1e-5 * scale
            if mode == "one" and flat_np[i] @ flat_np[last] >= 0:
                np.testing.assert_array_equal(projected[i], flat_np[i])   # no conflict: untouched
        seen_conflict |= bool(np.any(conflicts))
    assert seen_conflict


@pytest.mark.parametrize("mode", ["one", "all"])
def test_pcgrad_without_conflict_is_the_plain_mean(mode):
    rng = np.random.default_rng(0)
    grads = {"w": jnp.asarray(np.abs(rng.normal(size=(T, 3, 2))), jnp.float32),   # all dots > 0
             "b": jnp.asarray(np.abs(rng.normal(size=(T, 2))), jnp.float32)}
    flat, _ = optim.flatten_tasks(grads)
    projected, conflicts = optim.pcgrad_project(flat, optim.pcgrad_partners(jax.random.PRNGKey(1), T, mode))
    np.testing.assert_array_equal(np.asarray(projected), np.asarray(flat))
    assert not np.any(np.asarray(conflicts))
    combined, metrics = jax.jit(lambda g, k: optim.pcgrad(g, k, mode))(grads, jax.random.PRNGKey(1))
    for name in grads:
        np.testing.assert_allclose(combined[name], grads[name].mean(0), rtol=1e-6)
    assert float(metrics["conflict_frac"]) == 0.0


def test_pcgrad_by_hand():
    # g0 = [1, 0], g1 = [-1, 1]: g0' = g0 + ½ g1 = [.5, .5], g1' = g1 + g0 = [0, 1]; mean [.25, .75].
    grads = {"x": jnp.array([[1.0, 0.0], [-1.0, 1.0]])}
    for mode in ("one", "all"):
        combined, metrics = optim.pcgrad(grads, jax.random.PRNGKey(0), mode)
        np.testing.assert_allclose(combined["x"], [0.25, 0.75], rtol=1e-6)
        assert float(metrics["conflict_frac"]) == 1.0


# -- GradNorm -----------------------------------------------------------------------------------

@pytest.mark.parametrize("weights", [[-5.0, 1e-9, 100.0, 3.0], [1e-3, 1e-3, 1e-3, 50.0], [0.9, 1.1, 1.0, 1.0],
                                     [-1.0, -2.0, -3.0, -4.0], [1e6, 1e-7, 1e-7, 1e-7]])
def test_clamp_and_renormalise_stays_above_clamp_and_sums_to_t(weights):
    m = 0.2   # large, so clamping then a plain renormalisation would dip below it
    w = np.asarray(optim.clamp_and_renormalise(jnp.asarray(weights, jnp.float32), m))
    assert np.all(w >= m * (1 - 1e-5)), w
    np.testing.assert_allclose(w.sum(), len(weights), rtol=1e-5)
    free = w > m * (1 + 1e-4)     # the unclamped ones keep their ratios (one common scale)
    v = np.maximum(np.asarray(weights), m)[free]
    if free.sum() > 1:
        np.testing.assert_allclose(w[free] / v, (w[free] / v)[0], rtol=1e-4)


def test_gradnorm_weights_under_adversarial_gradients():
    m = 0.05
    norms = jnp.array([1e3, 1e-3, 1.0, 0.0])   # wildly different gradient norms, one zero

    def step(state, k):
        losses = jnp.abs(jax.random.normal(k, (T,))) * jnp.array([1.0, 100.0, 1e-3, 1.0]) + 1e-6
        grads = {"kernel": norms[:, None, None] * jnp.ones((T, 3, 2)) / np.sqrt(6.0)}
        state, _ = optim.gradnorm_step(state, losses, grads, alpha=1.0, lr=0.5, min_weight=m)
        return state, state.weights

    state, history = jax.jit(lambda s, ks: jax.lax.scan(step, s, ks))(
        optim.gradnorm_init(T, 0.5), jax.random.split(jax.random.PRNGKey(0), 200))
    history = np.asarray(history)
    assert np.all(np.isfinite(history))
    assert np.all(history >= m * (1 - 1e-5)), history.min()
    np.testing.assert_allclose(history.sum(1), T, rtol=1e-5)
    assert int(state.count) == 200
    assert history[-1, 0] < 1.0 and history[:, 0].min() <= m * 1.01   # the huge-norm task pushed to the clamp


def test_gradnorm_first_step_direction_and_default_init():
    state = optim.gradnorm_init(2)
    np.testing.assert_array_equal(state.weights, [1.0, 1.0])
    grads = {"kernel": jnp.array([[3.0], [1.0]])}          # equal loss ratios at step 0: targets = mean norm 2
    new, _ = optim.gradnorm_step(state, jnp.array([2.0, 5.0]), grads, lr=1e-2)
    assert float(new.weights[0]) < 1.0 < float(new.weights[1])   # larger-norm task down-weighted
    np.testing.assert_allclose(new.reference_loss, [2.0, 5.0])    # L(0) recorded on the first step
    new2, _ = optim.gradnorm_step(new, jnp.array([1.0, 1.0]), grads, lr=1e-2)
    np.testing.assert_allclose(new2.reference_loss, [2.0, 5.0])   # "initial": kept


def test_gradnorm_combiner_by_hand():
    """∇ (1/T) Σ w_i L_i: with w = (2, 0.5) and per-task gradients g_1, g_2 of a tree."""
    weights = jnp.array([2.0, 0.5])
    grads = {"a": jnp.array([[1.0, -2.0], [4.0, 6.0]]), "b": {"c": jnp.array([[3.0], [-8.0]])}}
    got = optim.gradnorm_combine(weights, grads)
    np.testing.assert_allclose(got["a"], [(2 * 1 + 0.5 * 4) / 2, (2 * -2 + 0.5 * 6) / 2])
    np.testing.assert_allclose(got["b"]["c"], [(2 * 3 + 0.5 * -8) / 2])
    # Equal weights give the plain mean of the tasks' gradients.
    np.testing.assert_allclose(optim.gradnorm_combine(jnp.ones(2), grads)["a"], [2.5, 2.0])


def test_gradnorm_reads_the_critic_heads_not_the_encoder(agents, batch):
    """The encoder is shared by the tasks, so it is combined with the critic, but GradNorm's
    'last shared layer' is the critic heads' output layers, as without an encoder."""
    _, agent, update = agents["gradnorm"]
    assert agent.sac.encoder_params["params"]["MLP_0"]["Dense_0"]["kernel"].shape[0] == OBS
    new, metrics = update(agent, batch, jax.random.PRNGKey(0), 0)
    assert not _tree_equal(new.sac.encoder_params, agent.sac.encoder_params)
    assert np.isfinite(float(metrics["critic_loss"]))


def test_last_dense_layers_picks_output_layers():
    params = {"params": {"MLP_0": {f"Dense_{i}": {"kernel": i} for i in range(11)},
                         "MLP_1": {"Dense_0": {"kernel": 0}, "Dense_1": {"kernel": 1}}}}
    assert optim.last_dense_layers(params) == {"params": {"MLP_0": {"Dense_10": {"kernel": 10}},
                                                          "MLP_1": {"Dense_1": {"kernel": 1}}}}


# -- Distral pieces -----------------------------------------------------------------------------

def test_distral_target_by_hand():
    target = distral.distral_target(
        reward=jnp.array([1.0, 2.0, -0.5]), terminated=jnp.array([0.0, 1.0, 0.0]),
        next_q1=jnp.array([3.0, 5.0, -1.0]), next_q2=jnp.array([4.0, 2.0, -2.0]),
        next_log_prob=jnp.array([-1.0, 7.0, 0.5]), next_log_prob_central=jnp.array([-2.0, 3.0, -4.0]),
        alpha=0.2, alpha_distral=0.05, discount=0.9)
    # row 0: 1 + .9 (3 + .05·(-2) - .25·(-1)) = 1 + .9·3.15; row 1 terminal; row 2: -.5 + .9 (-2 - .2 - .125)
    np.testing.assert_allclose(target, [3.835, 2.0, -0.5 + 0.9 * (-2.325)], rtol=1e-6)


def test_gaussian_kl_by_hand():
    # KL(N(0, 1) ‖ N(1, 2²)) = log 2 + (1 + 1)/8 - 1/2 per dimension.
    kl = distral.gaussian_kl(jnp.zeros((1, 2)), jnp.zeros((1, 2)), jnp.ones((1, 2)), jnp.full((1, 2), np.log(2.0)))
    np.testing.assert_allclose(kl, [2 * (np.log(2.0) + 0.25 - 0.5)], rtol=1e-6)


def test_distral_alpha_per_family():
    expect = {"finger_spin_v0": 0.05, "cheetah_run_v0": 0.01, "walker_run_v0": 0.05, "walker_run_v1": 0.01,
              "cartpole_swingup_v0": 0.01}
    for name, value in expect.items():
        assert distral.distral_alpha(Config(env=name, algo="distral")) == value
    cfg = Config(algo="distral", baselines=BaselineConfig(distral_alpha=0.3))
    assert distral.distral_alpha(cfg) == 0.3


def test_config_validation():
    for algo in ("pcgrad", "gradnorm"):
        with pytest.raises(ValueError, match="update"):
            Config(algo=algo, update="per_task")
        Config(algo=algo, update="joint")
    Config(algo="distral", update="per_task")
    with pytest.raises(ValueError, match="gradnorm_min_weight"):
        BaselineConfig(gradnorm_min_weight=1.5)
    with pytest.raises(ValueError, match="pcgrad_mode"):
        BaselineConfig(pcgrad_mode="some")
    cfg = hipjax.config.replace(Config(algo="gradnorm"), **{"baselines.gradnorm_lr": 1e-3})
    assert Config.from_dict(cfg.to_dict()) == cfg


# -- agents -------------------------------------------------------------------------------------

def _config(algo):
    return Config(algo=algo, update="joint", sac=SACConfig(hidden=(16,)),
                  env=hipjax.EnvConfig(name="walker_run_v0", train_members=TRAIN))


@pytest.fixture(scope="module")
def batch():
    return random_batch(jax.random.PRNGKey(1), tuple(TRAIN), B, OBS, ACT)


@pytest.fixture(scope="module")
def agents():
    out = {}
    for algo in ("pcgrad", "gradnorm", "distral"):
        a = algorithms.make(_config(algo), ENV, TRAIN)
        out[algo] = (a, jax.jit(a.init)(jax.random.PRNGKey(0)), jax.jit(a.update))
    return out


ACT_OBS = jax.random.normal(jax.random.PRNGKey(4), (8, 3, OBS))
ACT_MEMBER = jnp.broadcast_to(jnp.arange(8, dtype=jnp.int32)[:, None], (8, 3))


def _act_both(algo):
    """Deterministic and sampled actions for all eight members (ids 0..7 along axis 0), one compile."""
    return jax.jit(lambda agent, key: (algo.act(agent, ACT_OBS, ACT_MEMBER, key, True),
                                       algo.act(agent, ACT_OBS, ACT_MEMBER, key, False)))


@pytest.mark.parametrize("algo", ["pcgrad", "gradnorm", "distral"])
def test_update_runs_jitted_with_finite_metrics(agents, batch, algo):
    algo_, agent, update = agents[algo]
    new, metrics = update(agent, batch, jax.random.PRNGKey(2), 0)      # step 0: actor learns
    new2, metrics2 = update(new, batch, jax.random.PRNGKey(3), 1)      # step 1: actor skipped
    for m in (metrics, metrics2):
        assert set(m) >= {"critic_loss", "q_mean", "alpha", "actor_loss", "actor_alpha_loss", "actor_entropy"}
        for name, v in m.items():
            assert v.shape == () and v.dtype == jnp.float32 and np.isfinite(float(v)), (name, v)
    assert set(metrics) == set(metrics2)
    assert all(float(v) == 0.0 for k, v in metrics2.items() if k.startswith("actor_"))
    assert _finite(new2)
    get = (lambda s: s.tasks) if algo == "distral" else (lambda s: s.sac)
    assert not _tree_equal(get(new).critic_params, get(agent).critic_params)
    assert not _tree_equal(get(new).actor_params, get(agent).actor_params)
    assert _tree_equal(get(new2).actor_params, get(new).actor_params)   # actor_update_period = 2
    if algo == "gradnorm":
        for w in (new2.critic_weights.weights, new2.actor_weights.weights):
            np.testing.assert_allclose(float(jnp.sum(w)), T, rtol=1e-5)
    for action in _act_both(algo_)(new2, jax.random.PRNGKey(5)):
        assert action.shape == (8, 3, ACT) and bool(jnp.all(jnp.abs(action) <= 1))


def test_distral_has_t_independent_copies(agents, batch):
    algo, agent, update = agents["distral"]
    assert agent.tasks.critic_params["params"]["MLP_0"]["Dense_0"]["kernel"].shape[0] == T
    # Distinct initialisations per row.
    k = agent.tasks.critic_params["params"]["MLP_0"]["Dense_0"]["kernel"]
    assert not np.allclose(k[0], k[1])

    rows_differ = lambda a, b: [not _tree_equal(jax.tree.map(lambda x: x[i], a), jax.tree.map(lambda x: x[i], b))
                                for i in range(T)]
    # A per-task [1, B] batch of member TRAIN[0] changes row 0 only.
    update_one = jax.jit(algo.update)
    new, metrics = update_one(agent, jax.tree.map(lambda x: x[:1], batch), jax.random.PRNGKey(2), 0)
    assert rows_differ(new.tasks.critic_params, agent.tasks.critic_params) == [True, False, False, False]
    assert rows_differ(new.tasks.actor_params, agent.tasks.actor_params) == [True, False, False, False]
    assert _finite(metrics)
    # The row of member TRAIN[2] (row 2) alone.
    new, _ = update_one(agent, jax.tree.map(lambda x: x[2:3], batch), jax.random.PRNGKey(2), 0)
    assert rows_differ(new.tasks.critic_params, agent.tasks.critic_params) == [False, False, True, False]

    # Joint: row 0's new critic depends on row 0's data only (same key -> same per-row keys).
    joint, _ = update(agent, batch, jax.random.PRNGKey(7), 0)
    other = batch.replace(reward=batch.reward.at[1:].add(10.0), obs=batch.obs.at[1:].multiply(-1.0))
    joint2, _ = update(agent, other, jax.random.PRNGKey(7), 0)
    changed = rows_differ(joint.tasks.critic_params, joint2.tasks.critic_params)
    assert changed == [False, True, True, True]


def test_distral_acting_routes_members(agents):
    algo, agent, _ = agents["distral"]
    parts = distral.Distral(_config("distral"), OBS_SPEC, ACT, TRAIN)
    task_policy, central_policy = jax.jit(parts.task_policy), jax.jit(parts.central_policy)
    action, _ = _act_both(algo)(agent, jax.random.PRNGKey(0))
    for member in range(8):
        if member in TRAIN:   # π_i on its own encoder φ_i
            mean, _ = task_policy(jax.tree.map(lambda x: x[TRAIN.index(member)], agent.tasks), ACT_OBS[member])
        else:                 # held-out member: π0 on φ_0
            mean, _ = central_policy(agent.central_params, ACT_OBS[member])
        np.testing.assert_allclose(action[member], jnp.tanh(mean), rtol=1e-5, atol=1e-6)
    # Each policy reads its own encoder: another task's φ gives another action.
    other = jax.tree.map(lambda x: x[1], agent.tasks).replace(encoder_params=agent.central_params["encoder"])
    assert not np.allclose(task_policy(other, ACT_OBS[TRAIN[1]])[0],
                           task_policy(jax.tree.map(lambda x: x[1], agent.tasks), ACT_OBS[TRAIN[1]])[0])
    central = algorithms.make(dataclasses.replace(
        _config("distral"), baselines=BaselineConfig(distral_eval_policy="central")), ENV, TRAIN)
    action, _ = _act_both(central)(agent, jax.random.PRNGKey(0))
    np.testing.assert_allclose(action, jnp.tanh(central_policy(agent.central_params, ACT_OBS)[0]),
                               rtol=1e-5, atol=1e-6)


def test_gradnorm_last_shared_layer_of_the_real_networks(agents):
    _, agent, _ = agents["gradnorm"]
    critic = optim.last_dense_layers(agent.sac.critic_params)["params"]
    assert sorted(critic) == ["MLP_0", "MLP_1"] and all(list(v) == ["Dense_1"] for v in critic.values())
    actor = optim.last_dense_layers(agent.sac.actor_params)["params"]
    assert list(actor) == ["MLP_0"] and list(actor["MLP_0"]) == ["Dense_1"]
    assert agent.critic_weights.weights.shape == (T,) and float(agent.critic_weights.weights.sum()) == T


def test_distral_loss_options(agents, batch):
    _, agent, _ = agents["distral"]
    cfg = dataclasses.replace(_config("distral"), baselines=BaselineConfig(
        distral_kl="task_to_central", distral_regularise_actor=True))
    plain, reg = distral.Distral(_config("distral"), OBS_SPEC, ACT, TRAIN), distral.Distral(cfg, OBS_SPEC, ACT, TRAIN)
    row = jax.tree.map(lambda x: x[0], agent.tasks)
    obs, key = batch.obs[0], jax.random.PRNGKey(3)
    m0, s0 = plain.central_policy(agent.central_params, obs)
    mi, si = plain.task_policy(row, obs)
    a_d = plain.alpha_distral
    assert a_d == 0.05    # walker_run_v0
    np.testing.assert_allclose(plain.distill_loss_fn(agent.central_params, row, obs),
                               a_d * distral.gaussian_kl(m0, s0, mi, si).mean(), rtol=1e-5)
    np.testing.assert_allclose(reg.distill_loss_fn(agent.central_params, row, obs),
                               a_d * distral.gaussian_kl(mi, si, m0, s0).mean(), rtol=1e-5)
    # The regularised actor loss adds α_d (log π_i − log π0) at the same sampled actions.
    loss_plain, log_prob = plain.actor_loss_fn(row.actor_params, row, agent.central_params, obs, key)
    loss_reg, _ = reg.actor_loss_fn(row.actor_params, row, agent.central_params, obs, key)
    _, u, lp = losses.tanh_gaussian_sample(key, mi, si)
    np.testing.assert_allclose(lp, log_prob, rtol=1e-6)
    lp0 = losses.tanh_gaussian_log_prob(u, m0, s0)
    np.testing.assert_allclose(loss_reg - loss_plain, a_d * jnp.mean(lp - lp0), rtol=1e-4, atol=1e-5)
