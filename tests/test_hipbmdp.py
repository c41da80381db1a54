"""HiP-BMDP, its nobisim ablation and DeepMDP: the W2 and bisimulation losses against references,
where the task-bisimulation gradient may go, the pairing of members, zero-shot θ, and that the
latent model learns. Few-shot adaptation is tested elsewhere."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
import scipy.linalg
import scipy.stats

import hipjax
from hipjax import losses
from hipjax.agents import hipbmdp
from hipjax.types import Transition

OBS, ACT, B = 6, 2, 16
OBS_SPEC = jax.ShapeDtypeStruct((OBS,), jnp.float32)   # one state observation
TRAIN = (1, 2, 5, 6)
HELD_OUT = (0, 3, 4, 7)
T = len(TRAIN)
ALPHA = 1.0
SMALL = {"sac.hidden": (32, 32), "sac.encoder_hidden": (32,), "hipbmdp.model_hidden": 32,
         "sac.latent_dim": 8, "hipbmdp.theta_dim": 8, "hipbmdp.psi_hidden": 16}


# Every program here is compiled once; LLVM's optimisation level 0 roughly halves the CPU compile
# time of an update and changes nothing these tests look at (each comparison is between programs
# compiled alike).
def _jit(fun):
    return jax.jit(fun, compiler_options={"xla_backend_optimization_level": 0})


def _parts(algo="hipbmdp", **overrides):
    config = hipjax.replace(hipjax.Config(), algo=algo, **{**SMALL, **overrides})
    return hipbmdp.HiPBMDP(config, obs_spec=OBS_SPEC, action_size=ACT, train_members=TRAIN)


def _model_params(agent):
    return hipbmdp.HiPBMDP._model_params(agent.sac.encoder_params, agent.psi_params, agent.dynamics_params,
                                       agent.reward_params, agent.decoder_params)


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


# -- module fixtures: one HiPBMDP per config; one compiled program for the shared agent and updates --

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
def batch():
    return _make_batch(jax.random.PRNGKey(1))


def _warm(opt_state, key):
    """Non-zero Adam moments and count. Adam's first step is ~lr·sign(g), which would hide a
    gradient that changed in magnitude only; from this state it shows."""
    def warm(adam):
        if not isinstance(adam, optax.ScaleByAdamState):
            return adam
        leaves, tree = jax.tree.flatten(adam.mu)
        keys = jax.random.split(key, 2 * len(leaves))
        mu = [1e-2 * jax.random.normal(k, x.shape) for k, x in zip(keys[::2], leaves)]
        nu = [1e-4 * jax.random.uniform(k, x.shape, minval=0.5, maxval=2.0) for k, x in zip(keys[1::2], leaves)]
        return adam._replace(count=jnp.int32(5), mu=jax.tree.unflatten(tree, mu), nu=jax.tree.unflatten(tree, nu))

    return jax.tree.map(warm, opt_state, is_leaf=lambda x: isinstance(x, optax.ScaleByAdamState))


@pytest.fixture(scope="module")
def compiled(parts, batch):
    """One compiled program for the shared pieces: the initial agent (alpha, zero, nobisim and own
    have parameters of the same shapes, so they all start from literally this agent), the nll
    dynamics, and one update of alpha, zero and nobisim from the same warmed agent, batch and key."""

    @_jit
    def run(key):
        k_init, k_dyn, k_warm, k_upd = jax.random.split(key, 4)
        agent = parts["alpha"].init(k_init)
        p = parts["nll"]
        z, a = jnp.zeros((1, p.latent_dim)), jnp.zeros((1, ACT))
        nll_dynamics = p.dynamics.init(k_dyn, z, a, jnp.zeros((1, p.theta_dim)))
        warm = agent.replace(model_opt_state=_warm(agent.model_opt_state, k_warm))
        # Loop step 0 trains the actor and moves the targets.
        updated = {name: parts[name].update(warm, batch, k_upd, jnp.int32(0)) for name in ("alpha", "zero", "nobisim")}
        return agent, nll_dynamics, warm, updated

    agent, nll_dynamics, warm, updated = run(jax.random.PRNGKey(0))
    return {"agent": agent, "nll_model": {**_model_params(agent), "dynamics": nll_dynamics},
            "warm": warm, "updated": updated}


@pytest.fixture(scope="module")
def agent(compiled):
    return compiled["agent"]


@pytest.fixture(scope="module")
def nll_model(compiled):
    return compiled["nll_model"]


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


def test_bisim_loss_same_latent_by_hand(parts, nll_model, batch):
    """eq. 2 as coded: one (z, a), θ of the member and of its partner; W2 of T's predictions."""
    p, mp = parts["nll"], nll_model  # nll: σ is learned, so W2 has its σ term
    key = jax.random.PRNGKey(7)

    @_jit
    def both(mp):
        z = p.encode(mp["encoder"], batch.obs)
        theta = p.theta(mp["psi"], batch.member)
        theta2 = p.theta(mp["psi"], p.partner_members(key, batch.member))
        m1, s1 = p.dynamics.apply(mp["dynamics"], z, batch.action, theta)
        m2, s2 = p.dynamics.apply(mp["dynamics"], z, batch.action, theta2)
        return p.bisim_loss(mp, batch, key), (m1, s1, m2, s2, theta, theta2)

    got, parts_ = both(mp)
    m1, s1, m2, s2, th1, th2 = (np.asarray(x, np.float64).reshape(T * B, -1) for x in parts_)
    assert np.std(s1) > 1e-3
    w2 = np.sqrt(np.sum((m1 - m2) ** 2, -1) + np.sum((s1 - s2) ** 2, -1))
    want = np.mean((np.linalg.norm(th1 - th2, axis=-1) - w2) ** 2)
    np.testing.assert_allclose(float(got), want, rtol=1e-4)


# -- 2. the task-bisimulation gradient goes only into ψ -----------------------------------------

def test_bisim_gradient_reaches_only_psi(parts, agent, nll_model, batch):
    """d(α_ψ·L_bisim)/d{φ, T, R} is exactly zero, d/dψ is not: same_latent, nll (σ in W2) and own_states."""
    models = {"alpha": _model_params(agent), "nll": nll_model, "own": _model_params(agent)}

    def weighted_bisim(mp, p):
        return p.alpha_psi * p.bisim_loss(mp, batch, jax.random.PRNGKey(3))

    def reference(psi, mp, p):
        """eq. 2 with T red: the W2 between T's predictions is a constant; ψ learns through ‖θ1 − θ2‖ only."""
        key = jax.random.PRNGKey(3)
        z = p.encode(mp["encoder"], batch.obs)
        member2 = p.partner_members(key, batch.member)
        theta1, theta2 = p.theta(psi, batch.member), p.theta(psi, member2)
        const = jax.lax.stop_gradient
        m1, s1 = p.dynamics.apply(mp["dynamics"], z, batch.action, const(theta1))
        m2, s2 = p.dynamics.apply(mp["dynamics"], z, batch.action, const(theta2))
        w2 = const(jnp.sqrt(jnp.sum((m1 - m2) ** 2 + (s1 - s2) ** 2, -1)))
        distance = jnp.sqrt(jnp.sum((theta1 - theta2) ** 2, -1))
        return p.alpha_psi * jnp.mean((distance - w2) ** 2)

    all_grads, ref = _jit(lambda models: (
        {name: jax.grad(weighted_bisim)(mp, parts[name]) for name, mp in models.items()},
        {name: jax.grad(reference)(models[name]["psi"], models[name], parts[name]) for name in ("alpha", "nll")}
    ))(models)
    for name, want in ref.items():
        for (path, x), y in zip(_leaves_with_paths(all_grads[name]["psi"]), jax.tree.leaves(want)):
            np.testing.assert_allclose(x, y, rtol=1e-4, atol=1e-7, err_msg=f"{name} {jax.tree_util.keystr(path)}")
    for name, grads in all_grads.items():
        assert parts[name].alpha_psi == ALPHA
        assert set(grads) == {"encoder", "psi", "dynamics", "reward", "decoder"}   # decoder: {} on state
        for group in ("encoder", "dynamics", "reward"):
            for path, leaf in _leaves_with_paths(grads[group]):
                assert np.all(np.asarray(leaf) == 0), (name, group, jax.tree_util.keystr(path))
        psi_norm = sum(float(jnp.sum(g ** 2)) for g in jax.tree.leaves(grads["psi"]))
        assert psi_norm > 0, name


def test_bisim_weight_changes_only_psi_in_the_full_update(compiled):
    """α_ψ = ALPHA vs 0, one update from the same agent, batch and key: everything but ψ (and
    ψ's Adam moments) is bit-identical, so no gradient path of the bisimulation term leaks out of
    ψ, not even through the model optimiser shared by {φ, ψ, T, R}. (Only one update: from the
    next one on, the changed θ reaches actor and critic through their inputs, by design.)"""
    warm = compiled["warm"]
    with_bisim, m_alpha = compiled["updated"]["alpha"]
    without, m_zero = compiled["updated"]["zero"]
    a, b = _leaves_with_paths(with_bisim), _leaves_with_paths(without)
    before = dict((jax.tree_util.keystr(p), np.asarray(x)) for p, x in _leaves_with_paths(warm))
    assert [pa for pa, _ in a] == [pb for pb, _ in b]
    psi_diff, moved = 0.0, set()
    for (path, x), (_, y) in zip(a, b):
        x, y, name = np.asarray(x), np.asarray(y), jax.tree_util.keystr(path)
        if _has_psi(path):
            if x.size:
                psi_diff = max(psi_diff, float(np.max(np.abs(x.astype(np.float64) - y))))
        else:
            assert np.array_equal(x, y), name
            if not np.array_equal(x, before[name]):
                moved.add(name)
    # Every group the brief names moved in this update and is among the leaves compared exactly.
    for field in ("encoder_params", "target_encoder_params", "dynamics_params", "reward_params",
                  "actor_params", "critic_params", "target_critic_params"):
        assert any(field in n for n in moved), field
    assert psi_diff > 1e-5
    assert float(m_alpha["bisim_loss"]) > 0
    for k in ("model_loss", "reward_loss", "critic_loss", "actor_loss", "bisim_loss"):
        assert float(m_alpha[k]) == float(m_zero[k]), k


# -- 3. pairs are two different training members ----------------------------------------------

def test_partner_is_another_training_member_uniformly(parts):
    p = parts["alpha"]
    member = jnp.broadcast_to(jnp.asarray(TRAIN, jnp.int32)[:, None], (T, 64))
    keys = jax.random.split(jax.random.PRNGKey(5), 200)
    partner = np.asarray(_jit(jax.vmap(lambda k: p.partner_members(k, member)))(keys))
    own = np.broadcast_to(np.asarray(member), partner.shape)
    assert partner.dtype == np.int32 and partner.shape == own.shape
    assert not np.any(partner == own)
    assert set(np.unique(partner)) <= set(TRAIN)
    for t, m in enumerate(TRAIN):
        values, counts = np.unique(partner[:, t], return_counts=True)
        assert set(values) == set(TRAIN) - {m}
        np.testing.assert_allclose(counts / counts.sum(), 1 / (T - 1), atol=0.02)  # 12 800 draws


# -- 4. zero-shot θ -----------------------------------------------------------------------------

def test_theta_table_zero_shot_mean(parts, agent):
    p = parts["alpha"]
    table, own = _jit(lambda psi: (p.theta_table(agent.replace(psi_params=psi)),
                                      jax.vmap(lambda i: p.theta(psi, i[None])[0])(jnp.arange(8))))(agent.psi_params)
    table, own = np.asarray(table), np.asarray(own)
    assert table.shape == (len(hipbmdp.envs.MEMBERS), p.theta_dim) == (8, 8)
    for i in TRAIN:
        np.testing.assert_allclose(table[i], own[i], rtol=1e-6, atol=1e-7)
    mean = own[list(TRAIN)].astype(np.float64).mean(0)
    for i in HELD_OUT:
        np.testing.assert_allclose(table[i], mean, rtol=1e-6, atol=1e-7)
        assert np.array_equal(table[i], table[HELD_OUT[0]])  # one zero-shot θ for all
        assert not np.allclose(table[i], own[i], atol=1e-4)    # not the untrained ψ(id)
    for i in TRAIN:  # the training θ are distinct, so their mean is none of them
        assert not np.allclose(table[HELD_OUT[0]], own[i], atol=1e-4)


def test_act_uses_zero_shot_theta_for_held_out_members(parts, agent):
    p = parts["alpha"]
    obs = jnp.tile(jax.random.normal(jax.random.PRNGKey(4), (4, OBS)), (3, 1))
    members = jnp.asarray((0, 3, 4, 7) + (7, 4, 0, 3) + TRAIN, jnp.int32)
    a = np.asarray(_jit(lambda obs, m: p.act(agent, obs, m, jax.random.PRNGKey(0), True))(obs, members))
    np.testing.assert_array_equal(a[:4], a[4:8])  # every held-out id gets the same θ
    assert not np.allclose(a[:4], a[8:])           # and θ does reach the actor


# -- 5. α_ψ = 0 is the nobisim ablation ----------------------------------------------------------

def test_alpha_zero_is_nobisim(parts, compiled):
    assert parts["nobisim"].alpha_psi == 0.0 and parts["zero"].alpha_psi == 0.0
    assert parts["alpha"].alpha_psi == ALPHA
    la, lb = (_leaves_with_paths(compiled["updated"][n]) for n in ("zero", "nobisim"))
    assert [p for p, _ in la] == [p for p, _ in lb]
    for (path, x), (_, y) in zip(la, lb):
        assert np.array_equal(np.asarray(x), np.asarray(y)), jax.tree_util.keystr(path)


# -- 6. DeepMDP ---------------------------------------------------------------------------------

def test_deepmdp_has_no_psi_and_its_model_learns(parts):
    p = parts["deepmdp"]
    assert p.theta_dim == 0 and not p.task_encoder and p.alpha_psi == 0.0
    batch = _make_batch(jax.random.PRNGKey(11), learnable=True)

    @_jit
    def train(key):
        agent = p.init(key)
        trained, metrics = jax.lax.scan(lambda a, xs: p.update(a, batch, *xs), agent,
                                        (jax.random.split(jax.random.PRNGKey(12), 100), jnp.arange(100)))
        mp = _model_params(trained)
        fresh = {**mp, "dynamics": agent.dynamics_params, "reward": agent.reward_params}
        evaluate = lambda mp: p.model_losses(mp, batch, jax.random.PRNGKey(0))[1]
        latents = (p.encode(agent.sac.encoder_params, batch.next_obs), p.encode(mp["encoder"], batch.next_obs))
        return agent, p.theta_table(agent), metrics, evaluate(mp), evaluate(fresh), latents

    agent, table, metrics, got, fresh, (z0, z1) = train(jax.random.PRNGKey(0))
    assert agent.psi_params == {} and table.shape == (8, 0)
    assert "bisim_loss" not in metrics
    for k, v in metrics.items():
        assert np.all(np.isfinite(np.asarray(v))), k
    model, reward = np.asarray(metrics["model_loss"]), np.asarray(metrics["reward_loss"])
    assert model[-5:].mean() < 0.5 * model[:5].mean()
    assert reward[-5:].mean() < 0.5 * reward[:5].mean()
    # T and R learned, not only the encoder: the trained φ with the initial T and R is much worse.
    assert float(got["model_loss"]) < 0.5 * float(fresh["model_loss"])
    assert float(got["reward_loss"]) < 0.5 * float(fresh["reward_loss"])
    # Not by collapse: a constant φ makes L_T → 0. The latents still spread over the batch as at
    # the start, and T explains most of their spread (L_T is a per-dimension mean, as a variance).
    spread0, spread1 = (np.asarray(z).reshape(-1, z.shape[-1]).var(0).mean() for z in (z0, z1))
    assert spread1 > 0.5 * spread0
    assert float(got["model_loss"]) < 0.5 * spread1


# -- 7. own_states pairing ----------------------------------------------------------------------

def test_own_states_needs_joint_update():
    with pytest.raises(ValueError, match="pairing"):
        hipjax.replace(hipjax.Config(), algo="hipbmdp", update="per_task", **{"hipbmdp.pairing": "own_states"})


def test_own_states_pairs_each_row_with_another_members_row(parts, agent, batch, monkeypatch):
    """eq. 3: row t (member TRAIN[t]) is paired with row s ≠ t: that member's θ, states and actions."""
    p, mp = parts["own"], _model_params(agent)
    seen = {}
    real_w2, real_bisim = losses.w2_diagonal_gaussians, losses.task_bisim_loss

    def w2_spy(m1, s1, m2, s2):
        seen["m"] = (m1, m2)
        return real_w2(m1, s1, m2, s2)

    def bisim_spy(theta1, theta2, w2):
        seen["theta"] = (theta1, theta2)
        return real_bisim(theta1, theta2, w2)

    monkeypatch.setattr(losses, "w2_diagonal_gaussians", w2_spy)
    monkeypatch.setattr(losses, "task_bisim_loss", bisim_spy)

    @_jit
    def pairs(key):
        z = p.encode(mp["encoder"], batch.obs)
        theta = p.theta(mp["psi"], batch.member)
        loss = p.bisim_loss(mp, batch, key)
        own_mean = p.dynamics.apply(mp["dynamics"], z, batch.action, theta)[0]
        return loss, theta, own_mean, seen["theta"], seen["m"]

    shifts = []
    for key in jax.random.split(jax.random.PRNGKey(9), 16):
        loss, theta, own_mean, (th1, th2), (m1, m2) = pairs(key)
        theta, own_mean = np.asarray(theta), np.asarray(own_mean)
        th1, th2 = (np.asarray(x).reshape(T, B, -1) for x in (th1, th2))
        m1, m2 = np.asarray(m1), np.asarray(m2)
        assert np.isfinite(float(loss))
        np.testing.assert_array_equal(th1, theta)
        rows = []
        for t in range(T):
            match = [s for s in range(T) if np.array_equal(th2[t], theta[s])]
            assert len(match) == 1, t
            s = match[0]
            assert s != t and TRAIN[s] != TRAIN[t]
            # The partner's own states and actions, not row t's.
            np.testing.assert_allclose(m2[t], own_mean[s], rtol=1e-5, atol=1e-6)
            np.testing.assert_allclose(m1[t], own_mean[t], rtol=1e-5, atol=1e-6)
            rows.append(s)
        assert rows == [(t + rows[0]) % T for t in range(T)]  # a roll of the rows
        shifts.append(rows[0])
    assert set(shifts) == set(range(1, T))


# -- 8. model_loss="nll" learns σ ----------------------------------------------------------------

def test_gaussian_nll_by_hand():
    rng = np.random.default_rng(3)
    mean, target = rng.normal(size=(5, 3)), rng.normal(size=(5, 3))
    std = rng.uniform(0.1, 2.0, size=(5, 3))
    want = np.mean(0.5 * ((target - mean) / std) ** 2 + np.log(std), axis=-1)   # per-dimension mean
    got = losses.gaussian_nll(*(jnp.asarray(x, jnp.float32) for x in (mean, std, target)))
    np.testing.assert_allclose(np.asarray(got), want, rtol=1e-5)
    # 3 × it differs from the exact negative log-density only by the dropped 0.5·log 2π per dimension.
    exact = -np.sum(scipy.stats.norm.logpdf(target, mean, std), axis=-1)
    np.testing.assert_allclose(3 * want + 3 * 0.5 * np.log(2 * np.pi), exact, rtol=1e-10)


def test_nll_model_learns_sigma_and_mse_model_has_unit_std(parts, agent, nll_model):
    p = parts["nll"]
    batch = _make_batch(jax.random.PRNGKey(13), learnable=True)
    opt = p.model_opt

    def prediction(p, mp):
        z = p.encode(mp["encoder"], batch.obs)
        z_next = p.encode(mp["encoder"], batch.next_obs)
        return (*p.dynamics.apply(mp["dynamics"], z, batch.action, p.theta(mp["psi"], batch.member)), z_next)

    @_jit
    def fit(mp, mse_mp):
        def step(carry, key):
            mp, state = carry
            (_, m), g = jax.value_and_grad(p.model_losses, has_aux=True)(mp, batch, key)
            upd, state = opt.update(g, state)
            return (optax.apply_updates(mp, upd), state), m["model_loss"]
        (mp1, _), nll = jax.lax.scan(step, (mp, opt.init(mp)), jax.random.split(jax.random.PRNGKey(1), 150))
        loss0 = p.model_losses(mp, batch, jax.random.PRNGKey(0))[1]["model_loss"]
        return prediction(p, mp), loss0, nll, prediction(p, mp1), prediction(parts["alpha"], mse_mp)[1]

    (mean, std, z_next), loss0, nll, (_, std1, _), mse_std = fit(nll_model, _model_params(agent))
    # The deterministic (mse) model's σ is exactly 1, so its W2 is the distance of the means.
    assert np.all(np.asarray(mse_std) == 1.0)
    # model_loss of model_losses is the Gaussian NLL of the encoded next observation.
    mean, std, z_next = (np.asarray(x, np.float64) for x in (mean, std, z_next))
    want = np.mean(0.5 * ((z_next - mean) / std) ** 2 + np.log(std))
    np.testing.assert_allclose(float(loss0), want, rtol=1e-4)
    assert np.all(std > 0) and np.std(std) > 1e-3 and not np.allclose(std, 1.0)
    # Adam on the model losses: σ moves (towards the residuals' scale) and the NLL falls.
    nll, std1 = np.asarray(nll), np.asarray(std1)
    assert nll[-1] < nll[0] - 0.1
    assert np.mean(std1) < 0.8 * np.mean(std)
    assert np.std(std1) > 1e-4


# -- 9. loss scales, the original's forms, and the variants -------------------------------------

def test_transition_loss_is_a_per_dimension_mean_and_half_mse_is_half_of_it(parts, agent, batch):
    mp = _model_params(agent)
    p_half = _parts(**{"hipbmdp.alpha_psi": ALPHA, "hipbmdp.model_loss": "half_mse"})
    p = parts["alpha"]
    z, z_next = p.encode(mp["encoder"], batch.obs), p.encode(mp["encoder"], batch.next_obs)
    theta = p.theta(mp["psi"], batch.member)
    mean, _ = p.dynamics.apply(mp["dynamics"], z, batch.action, theta)
    want = np.mean((np.asarray(mean, np.float64) - np.asarray(z_next)) ** 2)      # over samples and dims
    got = float(p.fit_losses(mp, batch)[1]["model_loss"])
    np.testing.assert_allclose(got, want, rtol=1e-5)
    np.testing.assert_allclose(float(p_half.fit_losses(mp, batch)[1]["model_loss"]), 0.5 * want, rtol=1e-5)


def test_batch_frobenius_bisim_against_per_sample():
    """The original's (‖Θ−Θ'‖_F − ‖W‖)² is at most N × the per-sample MSE, equal when the θ
    distances are proportional to the W2 distances."""
    rng = np.random.default_rng(0)
    t1, t2 = rng.normal(size=(6, 3)), rng.normal(size=(6, 3))
    w2 = rng.uniform(0.1, 0.5, size=6)
    f = lambda *x: float(losses.task_bisim_loss_batch_frobenius(*(jnp.asarray(v, jnp.float32) for v in x)))
    per = lambda *x: float(losses.task_bisim_loss(*(jnp.asarray(v, jnp.float32) for v in x)))
    d = np.linalg.norm(t1 - t2, axis=-1)
    np.testing.assert_allclose(f(t1, t2, w2), (np.sqrt((d ** 2).sum()) - np.sqrt((w2 ** 2).sum())) ** 2, rtol=1e-5)
    assert f(t1, t2, w2) <= 6 * per(t1, t2, w2)
    np.testing.assert_allclose(f(t1, t2, 2.5 * d), 6 * per(t1, t2, 2.5 * d), rtol=1e-4)


def test_alpha_psi_per_family_and_the_paper_preset():
    expect = {"finger_spin_v0": 0.1, "finger_spin_v1": 0.1, "cheetah_run_v0": 0.1, "walker_run_v0": 1.0,
              "walker_run_v1": 0.01, "walker_walk_v0": 0.01, "cartpole_swingup_v0": 0.01}
    for name, value in expect.items():
        for preset in ("cpu", "paper"):
            config = hipjax.Config.preset(preset, algo="hipbmdp", **{"env.name": name})
            assert hipbmdp.alpha_psi(config) == value, (name, preset)
            assert hipbmdp.alpha_psi(hipjax.replace(config, algo="hipbmdp_nobisim")) == 0.0
    assert hipbmdp.alpha_psi(hipjax.Config(algo="hipbmdp", hipbmdp=hipjax.HiPBMDPConfig(alpha_psi=0.3))) == 0.3


def test_no_same_member_pair_reaches_the_bisimulation_loss_in_the_full_update(parts, agent, monkeypatch):
    """Inside a whole update, every pair handed to L_bisim has two different training members'
    θ (same_latent and own_states), over many keys."""
    seen = []
    real = losses.task_bisim_loss

    def spy(theta1, theta2, w2):
        # The pair leaves the (differentiated, jitted) update through a host callback.
        jax.debug.callback(lambda a, b: seen.append((np.asarray(a), np.asarray(b))),
                           jax.lax.stop_gradient(theta1), jax.lax.stop_gradient(theta2))
        return real(theta1, theta2, w2)

    monkeypatch.setattr(losses, "task_bisim_loss", spy)
    batch = _make_batch(jax.random.PRNGKey(21))
    table = np.asarray(parts["alpha"].theta(agent.psi_params, jnp.arange(8)))
    for name in ("alpha", "own"):
        p = parts[name]
        run = _jit(lambda key: p.update(agent, batch, key, jnp.int32(0))[1]["bisim_loss"])
        for key in jax.random.split(jax.random.PRNGKey(22), 8):
            seen.clear()
            jax.block_until_ready(run(key))
            assert len(seen) == 1
            th1, th2 = seen[0]
            member_of = lambda th: np.argmin(((th[:, None, :] - table[None]) ** 2).sum(-1), axis=1)
            m1, m2 = member_of(th1), member_of(th2)
            assert set(m1) <= set(TRAIN) and set(m2) <= set(TRAIN)
            assert np.all(m1 != m2), name


def test_bisim_share_of_psi_gradient_and_freeze_psi(compiled, parts, batch):
    """psi_grad_share_bisim is 0 without the term and in (0, 1) with it; freeze_psi keeps ψ."""
    _, m_alpha = compiled["updated"]["alpha"]
    _, m_zero = compiled["updated"]["zero"]
    assert float(m_zero["psi_grad_share_bisim"]) == 0.0
    assert 0.0 < float(m_alpha["psi_grad_share_bisim"]) < 1.0
    frozen = _parts(algo="hipbmdp_nobisim", **{"hipbmdp.freeze_psi": True})
    warm = compiled["warm"]
    after, _ = _jit(lambda a: frozen.update(a, batch, jax.random.PRNGKey(3), jnp.int32(0)))(warm)
    for x, y in zip(jax.tree.leaves(after.psi_params), jax.tree.leaves(warm.psi_params)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert not np.array_equal(np.asarray(jax.tree.leaves(after.dynamics_params)[0]),
                              np.asarray(jax.tree.leaves(warm.dynamics_params)[0]))


def test_w2_at_the_policy_action(parts, agent, batch):
    """w2_action="policy": W2 between T(z, π(z, θ1), θ1) and T(z, π(z, θ2), θ2) (eq. 3's π(s))."""
    p = _parts(**{"hipbmdp.alpha_psi": ALPHA, "hipbmdp.w2_action": "policy"})
    mp, key = _model_params(agent), jax.random.PRNGKey(7)

    @_jit
    def both(mp):
        z = p.encode(mp["encoder"], batch.obs)
        theta = p.theta(mp["psi"], batch.member)
        theta2 = p.theta(mp["psi"], p.partner_members(key, batch.member))
        a1 = jnp.tanh(hipbmdp.sac._networks(p.sac_cfg, ACT)[0].apply(
            agent.sac.actor_params, jnp.concatenate([z, theta], -1))[0])
        a2 = jnp.tanh(hipbmdp.sac._networks(p.sac_cfg, ACT)[0].apply(
            agent.sac.actor_params, jnp.concatenate([z, theta2], -1))[0])
        m1, _ = p.dynamics.apply(mp["dynamics"], z, a1, theta)
        m2, _ = p.dynamics.apply(mp["dynamics"], z, a2, theta2)
        d = jnp.linalg.norm((theta - theta2).reshape(-1, theta.shape[-1]), axis=-1)
        want = jnp.mean((d - jnp.linalg.norm((m1 - m2).reshape(-1, m1.shape[-1]), axis=-1)) ** 2)
        return p.bisim_loss(mp, batch, key, agent.sac), want, parts["alpha"].bisim_loss(mp, batch, key)

    got, want, at_buffer = both(mp)
    np.testing.assert_allclose(float(got), float(want), rtol=1e-4)
    assert float(got) != float(at_buffer)
