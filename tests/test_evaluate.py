"""Few-shot θ adaptation and k-step model error (hipjax/evaluate.py) on a small random agent."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hipjax
from hipjax import evaluate
from hipjax.agents.hipbmdp import Parts

TRAIN = (1, 2, 5, 6)
M, K, L, O, A = 8, 12, 10, 6, 2


@pytest.fixture(scope="module")
def setup():
    config = hipjax.replace(hipjax.Config(), algo="hipbmdp", **{
        "sac.hidden": (16, 16), "hipbmdp.encoder_hidden": 16, "hipbmdp.model_hidden": 16,
        "hipbmdp.latent_dim": 8, "hipbmdp.theta_dim": 4, "hipbmdp.psi_hidden": 8})
    parts = Parts(config, O, A, TRAIN)
    agent = parts.init(jax.random.PRNGKey(0))
    k1, k2, k3, k4, k5 = jax.random.split(jax.random.PRNGKey(1), 5)
    data = dict(obs=jax.random.normal(k1, (K + 1, M, O)), action=jax.random.uniform(k2, (K, M, A), minval=-1, maxval=1),
                reward=jax.random.uniform(k3, (K, M)), eval_obs=jax.random.normal(k4, (L + 1, M, O)),
                eval_action=jax.random.uniform(k5, (L, M, A), minval=-1, maxval=1))
    return parts, agent, data


def test_k_step_error_matches_a_plain_unroll(setup):
    parts, agent, data = setup
    theta = parts.theta_table(agent)
    z = parts.encoder.apply(agent.encoder_params, data["eval_obs"])
    for k in (1, 3, L):
        got = np.asarray(evaluate.k_step_error(parts, agent, theta, z, data["eval_action"], k))
        want = np.zeros(M)
        starts = range(L - k + 1)
        for s in starts:
            z_hat, errs = z[s], []
            for t in range(k):
                z_hat = parts.dynamics.apply(agent.dynamics_params, z_hat, data["eval_action"][s + t], theta)[0]
                errs.append(np.linalg.norm(np.asarray(z_hat - z[s + t + 1]), axis=-1))
            want += np.mean(errs, axis=0) / len(starts)
        np.testing.assert_allclose(got, want, rtol=2e-5, atol=1e-6)


def _loss(parts, agent, theta, data):
    z = parts.encoder.apply(agent.encoder_params, data["obs"])
    th = jnp.broadcast_to(theta, z[:-1].shape[:-1] + theta.shape[-1:])
    mean, _ = parts.dynamics.apply(agent.dynamics_params, z[:-1], data["action"], th)
    r = parts.reward.apply(agent.reward_params, jnp.concatenate([mean, th], -1))[..., 0]
    return np.asarray((jnp.sum((mean - z[1:]) ** 2, -1) + (r - data["reward"]) ** 2).mean(0))


def test_fewshot_adaptation_fits_theta_per_member_and_changes_nothing_else(setup):
    parts, agent, data = setup
    before = [np.asarray(x) for x in jax.tree.leaves(agent)]
    theta0 = parts.theta_table(agent)
    theta, curves = jax.jit(lambda a, t0: evaluate.adapt_theta(
        parts, a, t0, data["obs"], data["action"], data["reward"], data["eval_obs"], data["eval_action"],
        steps=50, lr=1e-2, horizons=(5, L)))(agent, theta0)
    # Only θ moves, and it lowers every member's own model loss.
    assert theta.shape == theta0.shape and np.all(np.abs(np.asarray(theta - theta0)).max(-1) > 0)
    assert np.all(_loss(parts, agent, theta, data) < _loss(parts, agent, theta0, data))
    for a, b in zip(before, jax.tree.leaves(agent)):
        np.testing.assert_array_equal(a, np.asarray(b))
    # Members are fitted independently: member 3's θ ignores member 0's data.
    poisoned = dict(data, reward=data["reward"].at[:, 0].set(100.0))
    theta_p, _ = evaluate.adapt_theta(parts, agent, theta0, poisoned["obs"], poisoned["action"], poisoned["reward"],
                                      data["eval_obs"], data["eval_action"], steps=50, lr=1e-2, horizons=(5,))
    np.testing.assert_allclose(np.asarray(theta_p[3]), np.asarray(theta[3]), rtol=1e-5, atol=1e-6)
    assert not np.allclose(np.asarray(theta_p[0]), np.asarray(theta[0]))
    # The curves start at the zero-shot θ's error and have one entry per step.
    z = parts.encoder.apply(agent.encoder_params, data["eval_obs"])
    start = evaluate.k_step_error(parts, agent, theta0, z, data["eval_action"], 5)
    assert curves["model_error_k5"].shape == (51, M) and curves[f"model_error_k{L}"].shape == (51, M)
    assert np.all(np.isfinite(np.asarray(curves[f"model_error_k{L}"])))
    np.testing.assert_allclose(np.asarray(curves["model_error_k5"][0]), np.asarray(start), rtol=1e-5)
    # The adapted θ is what the few-shot policy acts with; the zero-shot table gives the usual policy.
    obs, member = data["obs"][0], jnp.arange(M)
    key = jax.random.PRNGKey(2)
    np.testing.assert_array_equal(parts.act(agent, obs, member, key, True, theta_table=theta0),
                                  parts.act(agent, obs, member, key, True))
    assert not np.allclose(parts.act(agent, obs, member, key, True, theta_table=theta),
                           parts.act(agent, obs, member, key, True))
