"""HiP-BMDP, its nobisim ablation and DeepMDP: the W2 and bisimulation losses against references,
where the task-bisimulation gradient may go, the pairing of members, zero-shot θ, and that the
latent model learns. Few-shot adaptation is tested elsewhere."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

import hipjax
from hipjax import losses
from hipjax.agents import hipbmdp
from hipjax.types import Transition

OBS, ACT, B = 6, 2, 16
TRAIN = (1, 2, 5, 6)
HELD_OUT = (0, 3, 4, 7)
T = len(TRAIN)
ALPHA = 1.0
SMALL = {"sac.hidden": (32, 32), "hipbmdp.encoder_hidden": 32, "hipbmdp.model_hidden": 32,
         "hipbmdp.latent_dim": 8, "hipbmdp.theta_dim": 8, "hipbmdp.psi_hidden": 16}


def _parts(algo="hipbmdp", **overrides):
    config = hipjax.replace(hipjax.Config(), algo=algo, **{**SMALL, **overrides})
    return hipbmdp.Parts(config, obs_size=OBS, action_size=ACT, train_members=TRAIN)


def _model_params(agent):
    return hipbmdp.Parts._model_params(agent.encoder_params, agent.psi_params, agent.dynamics_params,
                                       agent.reward_params)


def _leaves_with_paths(tree):
    return jax.tree_util.tree_flatten_with_path(tree)[0]


def _has_psi(path):
    return any(getattr(k, "key", None) == "psi" or getattr(k, "name", None) == "psi_params" for k in path)


def _make_batch(key, learnable=False):
    k = jax.random.split(key, 4)
    obs = jax.random.normal(k[0], (T, B, OBS))
    action = jax.random.uniform(k[1], (T, B, ACT), minval=-1, maxval=1)
    member = jnp.broadcast_to(jnp.asarray(TRAIN, jnp.int32)[:, None], (T, B))
    if learnable:
        # A deterministic, member-dependent system the model can learn.
        gain = (1.0 + 0.1 * member.astype(jnp.float32))[..., None]
        next_obs = 0.8 * obs + gain * jnp.pad(action, ((0, 0), (0, 0), (0, OBS - ACT)))
        reward = jnp.tanh(obs[..., 0] + action[..., 1])
    else:
        next_obs = jax.random.normal(k[2], (T, B, OBS))
        reward = jax.random.normal(k[3], (T, B))
    return Transition(obs=obs, action=action, reward=reward, next_obs=next_obs,
                      terminated=jnp.zeros((T, B)), truncated=jnp.zeros((T, B)), member=member)


# -- module fixtures: one Parts, one agent and one jitted update per config ---------------------

CONFIGS = {
    "alpha": dict(algo="hipbmdp", **{"hipbmdp.alpha_psi": ALPHA}),
    "zero": dict(algo="hipbmdp", **{"hipbmdp.alpha_psi": 0.0}),
    "nobisim": dict(algo="hipbmdp_nobisim"),
    "deepmdp": dict(algo="deepmdp"),
    "nll": dict(algo="hipbmdp", **{"hipbmdp.alpha_psi": ALPHA, "hipbmdp.model_loss": "nll"}),
    "own": dict(algo="hipbmdp", update="joint", **{"hipbmdp.alpha_psi": ALPHA, "hipbmdp.pairing": "own_states"}),
}


@pytest.fixture(scope="module")
def parts():
    return {name: _parts(**kw) for name, kw in CONFIGS.items()}


@pytest.fixture(scope="module")
def agent(parts):
    """One initial agent for every config whose parameters have the same shapes (alpha, zero,
    nobisim, own): the comparisons start from literally the same agent."""
    return jax.jit(parts["alpha"].init)(jax.random.PRNGKey(0))


@pytest.fixture(scope="module")
def updates(parts):
    return {name: jax.jit(parts[name].update) for name in ("alpha", "zero", "nobisim")}


@pytest.fixture(scope="module")
def batch():
    return _make_batch(jax.random.PRNGKey(1))


@pytest.fixture(scope="module")
def warm_agent(updates, agent, batch):
    """Two α_ψ = 0 updates in: Adam's moments are non-zero (its first step is ~lr·sign(g), which
    would hide a changed gradient magnitude) and the next update trains actor and targets."""
    return _run(updates["zero"], agent, batch, 2, seed=20)[0]


@pytest.fixture(scope="module")
def nll_model(parts):
    p = parts["nll"]
    return jax.jit(lambda key: _model_params(p.init(key)))(jax.random.PRNGKey(0))


# -- 1. W2 of diagonal Gaussians ----------------------------------------------------------------

def _w2_general(m1, s1, m2, s2):
    """W2² = ‖m1−m2‖² + tr(Σ1 + Σ2 − 2(Σ2^½ Σ1 Σ2^½)^½), float64, Σ = diag σ²."""
    c1, c2 = np.diag(s1 ** 2), np.diag(s2 ** 2)
    r2 = scipy.linalg.sqrtm(c2)
    cross = scipy.linalg.sqrtm(r2 @ c1 @ r2)
    sq = np.sum((m1 - m2) ** 2) + np.trace(c1 + c2 - 2 * np.real(cross))
    return np.sqrt(max(sq, 0.0))


@pytest.mark.parametrize("dim", [1, 2, 5, 17])
def test_w2_diagonal_against_general_formula(dim):
    rng = np.random.default_rng(dim)
    n = 6
    m1, m2 = rng.normal(size=(n, dim)), rng.normal(size=(n, dim)) * 2
    s1, s2 = rng.uniform(0.05, 3.0, size=(n, dim)), rng.uniform(0.05, 3.0, size=(n, dim))
    # One pair with equal means, so the σ term alone is checked.
    m2[0] = m1[0]
    got = np.asarray(losses.w2_diagonal_gaussians(*(jnp.asarray(x, jnp.float32) for x in (m1, s1, m2, s2))))
    want = np.array([_w2_general(m1[i], s1[i], m2[i], s2[i]) for i in range(n)])
    assert got.shape == (n,)
    np.testing.assert_allclose(got, want, rtol=2e-5, atol=1e-5)
    assert want[0] > 0.1  # the σ term is not negligible


def test_w2_of_identical_gaussians_is_zero_with_finite_gradient():
    m, s = jnp.ones((3, 4)), jnp.full((3, 4), 0.5)
    assert np.all(np.asarray(losses.w2_diagonal_gaussians(m, s, m, s)) == 0)
    g = jax.grad(lambda m2: losses.w2_diagonal_gaussians(m, s, m2, s).sum())(m)
    assert np.all(np.isfinite(np.asarray(g)))


def test_task_bisim_loss_by_hand():
    rng = np.random.default_rng(0)
    t1, t2, w2 = rng.normal(size=(7, 3)), rng.normal(size=(7, 3)), rng.uniform(0, 2, size=7)
    want = np.mean((np.linalg.norm(t1 - t2, axis=-1) - w2) ** 2)
    got = losses.task_bisim_loss(*(jnp.asarray(x, jnp.float32) for x in (t1, t2, w2)))
    np.testing.assert_allclose(float(got), want, rtol=1e-5)


def test_bisim_loss_same_latent_by_hand(parts, agents, batch):
    """eq. 2 as coded: one (z, a), θ of the member and of its partner; W2 of T's predictions."""
    p, agent = parts["nll"], agents["nll"]  # nll: σ is learned, so W2 has its σ term
    mp = _model_params(agent)
    key = jax.random.PRNGKey(7)
    z = p.encoder.apply(mp["encoder"], batch.obs)
    theta = p.theta(mp["psi"], batch.member)
    got = p.bisim_loss(mp, z, batch, theta, key)
    partner = p.partner_members(key, batch.member)
    theta2 = p.theta(mp["psi"], partner)
    m1, s1 = p.dynamics.apply(mp["dynamics"], z, batch.action, theta)
    m2, s2 = p.dynamics.apply(mp["dynamics"], z, batch.action, theta2)
    m1, s1, m2, s2, th1, th2 = (np.asarray(x, np.float64).reshape(T * B, -1)
                                for x in (m1, s1, m2, s2, theta, theta2))
    w2 = np.sqrt(np.sum((m1 - m2) ** 2, -1) + np.sum((s1 - s2) ** 2, -1))
    want = np.mean((np.linalg.norm(th1 - th2, axis=-1) - w2) ** 2)
    np.testing.assert_allclose(float(got), want, rtol=1e-4)


# -- 2. the task-bisimulation gradient goes only into ψ -----------------------------------------

@pytest.mark.parametrize("name", ["alpha", "nll", "own"])
def test_bisim_gradient_reaches_only_psi(parts, agents, batch, name):
    p = parts[name]

    def weighted_bisim(mp):
        z = p.encoder.apply(mp["encoder"], batch.obs)
        theta = p.theta(mp["psi"], batch.member)
        return p.alpha_psi * p.bisim_loss(mp, z, batch, theta, jax.random.PRNGKey(3))

    grads = jax.jit(jax.grad(weighted_bisim))(_model_params(agents[name]))
    assert set(grads) == {"encoder", "psi", "dynamics", "reward"}
    for group in ("encoder", "dynamics", "reward"):
        for path, leaf in _leaves_with_paths(grads[group]):
            assert np.all(np.asarray(leaf) == 0), (group, jax.tree_util.keystr(path))
    psi_norm = sum(float(jnp.sum(g ** 2)) for g in jax.tree.leaves(grads["psi"]))
    assert psi_norm > 0


def _run(update, agent, batch, n, seed=2):
    for key in jax.random.split(jax.random.PRNGKey(seed), n):
        agent, metrics = update(agent, batch, key)
    return agent, metrics


def test_bisim_weight_changes_only_psi_in_the_full_update(updates, agents, batch):
    """α_ψ = ALPHA vs 0 from one agent, batch and keys: everything but ψ (and ψ's Adam moments)
    is bit-identical after several updates, so no gradient path of the bisimulation term leaks
    out of ψ, not even through the shared model optimiser."""
    assert agents["alpha"] is not agents["zero"]
    same_init = jax.tree.map(lambda a, b: bool(jnp.array_equal(a, b)), agents["alpha"], agents["zero"])
    assert all(jax.tree.leaves(same_init))
    with_bisim, m_alpha = _run(updates["alpha"], agents["alpha"], batch, 3)
    without, m_zero = _run(updates["zero"], agents["zero"], batch, 3)
    a, b = _leaves_with_paths(with_bisim), _leaves_with_paths(without)
    assert [pa for pa, _ in a] == [pb for pb, _ in b]
    psi_diff, non_psi = 0.0, 0
    for (path, x), (_, y) in zip(a, b):
        x, y = np.asarray(x), np.asarray(y)
        if _has_psi(path):
            psi_diff = max(psi_diff, float(np.max(np.abs(x.astype(np.float64) - y)))) if x.size else psi_diff
        else:
            non_psi += 1
            assert np.array_equal(x, y), jax.tree_util.keystr(path)
    # Every group the brief names is among the leaves compared exactly.
    names = {jax.tree_util.keystr(p) for p, _ in a if not _has_psi(p)}
    for field in ("encoder_params", "target_encoder_params", "dynamics_params", "reward_params",
                  "actor_params", "critic_params", "target_critic_params"):
        assert any(field in n for n in names), field
    assert non_psi > 0 and psi_diff > 1e-5
    assert float(m_alpha["bisim_loss"]) > 0
    for key in ("model_loss", "reward_loss", "critic_loss", "actor_loss"):
        assert float(m_alpha[key]) == float(m_zero[key]), key


# -- 3. pairs are two different training members ----------------------------------------------

def test_partner_is_another_training_member_uniformly(parts):
    p = parts["alpha"]
    member = jnp.broadcast_to(jnp.asarray(TRAIN, jnp.int32)[:, None], (T, 64))
    keys = jax.random.split(jax.random.PRNGKey(5), 200)
    partner = np.asarray(jax.jit(jax.vmap(lambda k: p.partner_members(k, member)))(keys))
    own = np.broadcast_to(np.asarray(member), partner.shape)
    assert partner.dtype == np.int32
    assert not np.any(partner == own)
    assert set(np.unique(partner)) <= set(TRAIN)
    for t, m in enumerate(TRAIN):
        values, counts = np.unique(partner[:, t], return_counts=True)
        assert set(values) == set(TRAIN) - {m}
        freq = counts / counts.sum()
        np.testing.assert_allclose(freq, 1 / (T - 1), atol=0.02)  # 12 800 draws per member


# -- 4. zero-shot θ -----------------------------------------------------------------------------

def test_theta_table_zero_shot_mean(parts, agents):
    p, agent = parts["alpha"], agents["alpha"]
    table = np.asarray(jax.jit(p.theta_table)(agent))
    assert table.shape == (len(hipbmdp.envs.MEMBERS), p.theta_dim)
    own = np.stack([np.asarray(p.theta(agent.psi_params, jnp.asarray([i], jnp.int32)))[0] for i in range(8)])
    for i in TRAIN:
        np.testing.assert_allclose(table[i], own[i], rtol=1e-6, atol=1e-7)
    mean = own[list(TRAIN)].astype(np.float64).mean(0)
    for i in HELD_OUT:
        np.testing.assert_allclose(table[i], mean, rtol=1e-6, atol=1e-7)
        assert np.array_equal(table[i], table[HELD_OUT[0]])  # one zero-shot θ for all
        assert not np.allclose(table[i], own[i], atol=1e-4)    # not the untrained ψ(id)
    # The training members' θ are distinct, so the mean is not one of them.
    for i in TRAIN:
        assert not np.allclose(table[HELD_OUT[0]], own[i], atol=1e-4)


def test_act_uses_zero_shot_theta_for_held_out_members(parts, agents):
    p, agent = parts["alpha"], agents["alpha"]
    obs = jax.random.normal(jax.random.PRNGKey(4), (8, OBS))
    act = jax.jit(lambda obs, member: p.act(agent, obs, member, jax.random.PRNGKey(0), True))
    a_held = np.asarray(act(obs, jnp.asarray([0, 3, 4, 7, 0, 3, 4, 7], jnp.int32)))
    a_other = np.asarray(act(obs, jnp.asarray([7, 4, 3, 0, 7, 4, 3, 0], jnp.int32)))
    np.testing.assert_array_equal(a_held, a_other)  # held-out ids all map to the same θ
    a_train = np.asarray(act(obs, jnp.asarray(TRAIN + TRAIN, jnp.int32)))
    assert not np.allclose(a_held, a_train)          # and θ does reach the actor


# -- 5. α_ψ = 0 is the nobisim ablation ----------------------------------------------------------

def test_alpha_zero_is_nobisim(parts, updates, agents, batch):
    assert parts["nobisim"].alpha_psi == 0.0 and parts["zero"].alpha_psi == 0.0
    assert parts["alpha"].alpha_psi == ALPHA
    a, _ = _run(updates["zero"], agents["zero"], batch, 2)
    b, _ = _run(updates["nobisim"], agents["nobisim"], batch, 2)
    la, lb = _leaves_with_paths(a), _leaves_with_paths(b)
    assert [p for p, _ in la] == [p for p, _ in lb]
    for (path, x), (_, y) in zip(la, lb):
        assert np.array_equal(np.asarray(x), np.asarray(y)), jax.tree_util.keystr(path)


# -- 6. DeepMDP ---------------------------------------------------------------------------------

def test_deepmdp_has_no_psi_and_its_model_learns(parts, agents):
    p, agent = parts["deepmdp"], agents["deepmdp"]
    assert p.theta_dim == 0 and not p.uses_task_encoder and p.alpha_psi == 0.0
    assert agent.psi_params == {}
    assert jax.jit(p.theta_table)(agent).shape == (8, 0)
    batch = _make_batch(jax.random.PRNGKey(11), learnable=True)

    @jax.jit
    def train(agent):
        def step(agent, key):
            agent, metrics = p.update(agent, batch, key)
            return agent, metrics
        return jax.lax.scan(step, agent, jax.random.split(jax.random.PRNGKey(12), 100))

    trained, metrics = train(agent)
    assert "bisim_loss" not in metrics
    for k, v in metrics.items():
        assert np.all(np.isfinite(np.asarray(v))), k
    model, reward = np.asarray(metrics["model_loss"]), np.asarray(metrics["reward_loss"])
    assert model[-5:].mean() < 0.5 * model[:5].mean()
    assert reward[-5:].mean() < 0.5 * reward[:5].mean()

    # T and R learned, not only the encoder: the trained φ with the initial T and R is much worse.
    losses_of = jax.jit(lambda mp: p.model_losses(mp, batch, jax.random.PRNGKey(0))[1])
    trained_mp = _model_params(trained)
    fresh_models = {**trained_mp, "dynamics": agent.dynamics_params, "reward": agent.reward_params}
    got, fresh = losses_of(trained_mp), losses_of(fresh_models)
    assert float(got["model_loss"]) < 0.5 * float(fresh["model_loss"])
    assert float(got["reward_loss"]) < 0.5 * float(fresh["reward_loss"])


# -- 7. own_states pairing ----------------------------------------------------------------------

def test_own_states_needs_joint_update():
    with pytest.raises(ValueError, match="pairing"):
        hipjax.replace(hipjax.Config(), algo="hipbmdp", update="per_task", **{"hipbmdp.pairing": "own_states"})


def test_own_states_pairs_each_row_with_another_members_row(parts, agents, batch, monkeypatch):
    """eq. 3: row t (member TRAIN[t]) is paired with row s ≠ t: that member's θ, states and actions."""
    p, agent = parts["own"], agents["own"]
    mp = _model_params(agent)
    seen = {}
    real_w2, real_bisim = losses.w2_diagonal_gaussians, losses.task_bisim_loss

    def w2_spy(m1, s1, m2, s2):
        seen["w2_args"] = (m1, s1, m2, s2)
        return real_w2(m1, s1, m2, s2)

    def bisim_spy(theta1, theta2, w2):
        seen["theta"] = (theta1, theta2)
        return real_bisim(theta1, theta2, w2)

    monkeypatch.setattr(losses, "w2_diagonal_gaussians", w2_spy)
    monkeypatch.setattr(losses, "task_bisim_loss", bisim_spy)
    z = p.encoder.apply(mp["encoder"], batch.obs)
    theta = p.theta(mp["psi"], batch.member)
    # Row t's own prediction and the prediction for every other row with that row's data.
    own_mean = np.asarray(p.dynamics.apply(mp["dynamics"], z, batch.action, theta)[0])
    theta_np = np.asarray(theta)
    shifts = []
    for key in jax.random.split(jax.random.PRNGKey(9), 12):
        p.bisim_loss(mp, z, batch, theta, key)
        th1, th2 = (np.asarray(x).reshape(T, B, -1) for x in seen["theta"])
        m1, _, m2, _ = (np.asarray(x) for x in seen["w2_args"])
        np.testing.assert_array_equal(th1, theta_np)
        rows = []
        for t in range(T):
            match = [s for s in range(T) if np.array_equal(th2[t], theta_np[s])]
            assert len(match) == 1, t
            s = match[0]
            assert s != t and TRAIN[s] != TRAIN[t]
            # The partner's own states and actions, not row t's.
            np.testing.assert_allclose(m2[t], own_mean[s], rtol=1e-5, atol=1e-6)
            np.testing.assert_allclose(m1[t], own_mean[t], rtol=1e-5, atol=1e-6)
            rows.append(s)
        shift = (rows[0] - 0) % T
        assert rows == [(t + shift) % T for t in range(T)]  # a permutation (a roll) of the rows
        shifts.append(shift)
    assert set(shifts) == set(range(1, T))


def test_own_states_update_runs(updates, agents, batch):
    _, metrics = _run(updates["own"], agents["own"], batch, 1)
    assert np.isfinite(float(metrics["bisim_loss"])) and float(metrics["bisim_loss"]) > 0


# -- 8. model_loss="nll" learns σ ----------------------------------------------------------------

def test_gaussian_nll_by_hand():
    rng = np.random.default_rng(3)
    mean, target = rng.normal(size=(5, 3)), rng.normal(size=(5, 3))
    std = rng.uniform(0.1, 2.0, size=(5, 3))
    want = np.mean(np.sum(0.5 * ((target - mean) / std) ** 2 + np.log(std), axis=-1))
    got = losses.gaussian_nll(*(jnp.asarray(x, jnp.float32) for x in (mean, std, target)))
    np.testing.assert_allclose(float(got), want, rtol=1e-5)
    # Differs from the exact log-density only by the dropped constant 0.5·log 2π per dimension.
    from scipy.stats import norm
    exact = -np.mean(np.sum(norm.logpdf(target, mean, std), axis=-1))
    np.testing.assert_allclose(want + 3 * 0.5 * np.log(2 * np.pi), exact, rtol=1e-10)


def test_mse_model_has_unit_std(parts, agents, batch):
    p, mp = parts["alpha"], _model_params(agents["alpha"])
    z = p.encoder.apply(mp["encoder"], batch.obs)
    _, std = p.dynamics.apply(mp["dynamics"], z, batch.action, p.theta(mp["psi"], batch.member))
    assert np.all(np.asarray(std) == 1.0)


def test_nll_model_learns_sigma(parts, agents):
    p, agent = parts["nll"], agents["nll"]
    batch = _make_batch(jax.random.PRNGKey(13), learnable=True)
    mp0 = _model_params(agent)

    def prediction(mp):
        z = p.encoder.apply(mp["encoder"], batch.obs)
        z_next = p.encoder.apply(mp["encoder"], batch.next_obs)
        return (*p.dynamics.apply(mp["dynamics"], z, batch.action, p.theta(mp["psi"], batch.member)), z_next)

    # model_loss of model_losses is the Gaussian NLL of the encoded next observation.
    mean, std, z_next = (np.asarray(x, np.float64) for x in prediction(mp0))
    _, metrics = p.model_losses(mp0, batch, jax.random.PRNGKey(0))
    want = np.mean(np.sum(0.5 * ((z_next - mean) / std) ** 2 + np.log(std), axis=-1))
    np.testing.assert_allclose(float(metrics["model_loss"]), want, rtol=1e-4)
    assert np.all(std > 0) and np.std(std) > 1e-3 and not np.allclose(std, 1.0)

    # A few Adam steps on the model losses: σ moves (towards the small residuals) and the NLL falls.
    opt = p.model_opt

    @jax.jit
    def fit(mp):
        def step(carry, key):
            mp, state = carry
            (_, m), g = jax.value_and_grad(p.model_losses, has_aux=True)(mp, batch, key)
            upd, state = opt.update(g, state)
            return (jax.tree.map(lambda a, u: a + u, mp, upd), state), m["model_loss"]
        return jax.lax.scan(step, (mp, opt.init(mp)), jax.random.split(jax.random.PRNGKey(1), 150))

    (mp1, _), nll = fit(mp0)
    nll = np.asarray(nll)
    _, std1, _ = (np.asarray(x) for x in prediction(mp1))
    assert nll[-1] < nll[0] - 1.0
    assert np.mean(std1) < 0.8 * np.mean(std)
    assert np.std(std1) > 1e-4
