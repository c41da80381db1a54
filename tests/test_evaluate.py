"""Few-shot θ adaptation, k-step model error and the few-shot collection (hipjax/evaluate.py)
on a small random agent: against plain unrolls, and never across an episode."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
import hipjax
from hipjax import evaluate
from hipjax.agents.hipbmdp import HiPBMDP
from hipjax.config import ConfigError
from hipjax.types import Transition

TRAIN = (1, 2, 5, 6)
M, K, L, O, A = 8, 12, 10, 6, 2


def _trajectory(key, length, done_at=()):
    """[length, M] transitions of one continuous trajectory per member (next_obs[t] = obs[t + 1]),
    except that after each step in `done_at` a new episode starts from an unrelated observation."""
    k1, k2, k3, k4 = jax.random.split(key, 4)
    states = jax.random.normal(k1, (length + 1, M, O))
    fresh = jax.random.normal(k4, (length + 1, M, O))
    obs, next_obs = states[:-1], states[1:]
    done = np.zeros((length, M), np.float32)
    for t in done_at:
        done[t] = 1.0
        obs = obs.at[t + 1].set(fresh[t + 1])      # the next episode's first observation
    return Transition(obs=obs, action=jax.random.uniform(k2, (length, M, A), minval=-1, maxval=1),
                      reward=jax.random.uniform(k3, (length, M)), next_obs=next_obs,
                      terminated=jnp.zeros((length, M)), truncated=jnp.asarray(done),
                      member=jnp.broadcast_to(jnp.arange(M, dtype=jnp.int32), (length, M)))


@pytest.fixture(scope="module")
def setup():
    config = hipjax.replace(hipjax.Config(), algo="hipbmdp", **{
        "sac.hidden": (16, 16), "sac.encoder_hidden": (16,), "hipbmdp.model_hidden": 16,
        "sac.latent_dim": 8, "hipbmdp.theta_dim": 4, "hipbmdp.psi_hidden": 8})
    parts = HiPBMDP(config, jax.ShapeDtypeStruct((O,), jnp.float32), A, TRAIN)
    agent = jax.jit(parts.init)(jax.random.PRNGKey(0))     # jitted: eagerly, hundreds of op compiles
    return parts, agent, _trajectory(jax.random.PRNGKey(1), K), _trajectory(jax.random.PRNGKey(2), L)


# Jitted once per module (parts and k static): eagerly, each call was hundreds of op compiles.
@functools.partial(jax.jit, static_argnums=0)
def _encode(parts, params, obs):
    return parts.encode(params, obs)


@functools.partial(jax.jit, static_argnums=0)
def _dynamics_step(parts, params, z, action, theta):
    return parts.dynamics.apply(params, z, action, theta)[0]


def _plain_error(parts, agent, theta, held, k, done=()):
    """The k-step error by hand: windows that contain an episode end before their last step are skipped."""
    z = np.asarray(_encode(parts, agent.sac.encoder_params, held.obs))
    z_next = np.asarray(_encode(parts, agent.sac.encoder_params, held.next_obs))
    starts = [s for s in range(L - k + 1) if not any(s <= t < s + k - 1 for t in done)]
    want = np.zeros(M)
    for s in starts:
        z_hat, errs = z[s], []
        for t in range(k):
            z_hat = _dynamics_step(parts, agent.dynamics_params, z_hat, held.action[s + t], theta)
            errs.append(np.linalg.norm(np.asarray(z_hat) - z_next[s + t], axis=-1))
        want += np.mean(errs, axis=0) / len(starts)
    return want


@functools.partial(jax.jit, static_argnums=(0, 4))
def _k_step_error(parts, agent, theta, held, k):
    encode = lambda o: parts.encode(agent.sac.encoder_params, o)
    return evaluate.k_step_error(parts, agent, theta, encode(held.obs), encode(held.next_obs),
                                 held.action, k, jnp.maximum(held.terminated, held.truncated))


def _k_step(parts, agent, theta, held, k):
    return np.asarray(_k_step_error(parts, agent, theta, held, k))


def test_k_step_error_matches_a_plain_unroll(setup):
    parts, agent, _, held = setup
    theta = parts.theta_table(agent)
    for k in (1, 3, L):
        np.testing.assert_allclose(_k_step(parts, agent, theta, held, k), _plain_error(parts, agent, theta, held, k),
                                   rtol=2e-5, atol=1e-6)


def test_k_step_error_leaves_out_windows_across_an_episode_end(setup):
    parts, agent, _, _ = setup
    theta = parts.theta_table(agent)
    held = _trajectory(jax.random.PRNGKey(2), L, done_at=(4,))
    for k in (1, 3, 5):
        got = _k_step(parts, agent, theta, held, k)
        np.testing.assert_allclose(got, _plain_error(parts, agent, theta, held, k, done=(4,)), rtol=2e-5, atol=1e-6)
    # Had the window from step 3 run on into the next episode's observation, the error would differ.
    assert not np.allclose(_k_step(parts, agent, theta, held, 3), _plain_error(parts, agent, theta, held, 3))
    # No window of L steps lies in one episode: NaN, never a number made across episodes.
    assert np.all(np.isnan(_k_step(parts, agent, theta, held, L)))
    np.testing.assert_array_equal(np.asarray(evaluate.window_starts(jnp.asarray(held.truncated), 3))[:, 0],
                                  [True, True, True, False, False, True, True, True])


@functools.partial(jax.jit, static_argnums=0)
def _loss(parts, agent, theta, fit):
    """Each member's own model loss by hand: mean over latent dims of the squared error, plus the reward's."""
    z = parts.encode(agent.sac.encoder_params, fit.obs)
    z_next = parts.encode(agent.sac.encoder_params, fit.next_obs)
    th = jnp.broadcast_to(theta, z.shape[:-1] + theta.shape[-1:])
    mean, _ = parts.dynamics.apply(agent.dynamics_params, z, fit.action, th)
    r = parts.reward.apply(agent.reward_params, jnp.concatenate([mean, th], -1))[..., 0]
    return (jnp.mean((mean - z_next) ** 2, -1) + (r - fit.reward) ** 2).mean(0)


def test_fewshot_adaptation_fits_theta_per_member_and_changes_nothing_else(setup):
    parts, agent, fit, held = setup
    before = [np.asarray(x) for x in jax.tree.leaves(agent)]
    theta0 = parts.theta_table(agent)
    theta, curves = jax.jit(lambda a, t0: evaluate.adapt_theta(
        parts, a, t0, fit, held, steps=50, lr=1e-2, horizons=(5, L)))(agent, theta0)
    # Only θ moves, and it lowers every member's own model loss.
    assert theta.shape == theta0.shape and np.all(np.abs(np.asarray(theta - theta0)).max(-1) > 0)
    assert np.all(_loss(parts, agent, theta, fit) < _loss(parts, agent, theta0, fit))
    for a, b in zip(before, jax.tree.leaves(agent)):
        np.testing.assert_array_equal(a, np.asarray(b))
    # Members are fitted independently: member 3's θ ignores member 0's data.
    poisoned = fit.replace(reward=fit.reward.at[:, 0].set(100.0))
    theta_p, _ = evaluate.adapt_theta(parts, agent, theta0, poisoned, held, steps=50, lr=1e-2, horizons=(5,))
    np.testing.assert_allclose(np.asarray(theta_p[3]), np.asarray(theta[3]), rtol=1e-5, atol=1e-6)
    assert not np.allclose(np.asarray(theta_p[0]), np.asarray(theta[0]))
    # θ is fitted on (o, a, o') with o' the true next observation: the next episode's first
    # observation after an episode end never enters.
    crossed = _trajectory(jax.random.PRNGKey(1), K, done_at=(5,))
    np.testing.assert_array_equal(crossed.next_obs, fit.next_obs)
    theta_c, _ = evaluate.adapt_theta(parts, agent, theta0, crossed.replace(obs=fit.obs), held, steps=50,
                                      lr=1e-2, horizons=(5,))
    np.testing.assert_allclose(np.asarray(theta_c), np.asarray(
        evaluate.adapt_theta(parts, agent, theta0, fit, held, steps=50, lr=1e-2, horizons=(5,))[0]), rtol=1e-6)
    # The curves start at the zero-shot θ's error and have one entry per step.
    assert curves["model_error_k5"].shape == (51, M) and curves[f"model_error_k{L}"].shape == (51, M)
    assert np.all(np.isfinite(np.asarray(curves[f"model_error_k{L}"])))
    np.testing.assert_allclose(np.asarray(curves["model_error_k5"][0]), _k_step(parts, agent, theta0, held, 5),
                               rtol=1e-5)
    # The adapted θ is what the few-shot policy acts with; the zero-shot table gives the usual policy.
    obs, member = fit.obs[0], jnp.arange(M)
    key = jax.random.PRNGKey(2)
    np.testing.assert_array_equal(parts.act(agent, obs, member, key, True, theta_table=theta0),
                                  parts.act(agent, obs, member, key, True))
    assert not np.allclose(parts.act(agent, obs, member, key, True, theta_table=theta),
                           parts.act(agent, obs, member, key, True))


def test_collect_keeps_the_true_next_observation_at_episode_ends():
    """On a real family with 4-step episodes: next_obs is the stepped observation, and the
    following obs is the next episode's first (a reset), so pairing obs[t] with obs[t + 1]
    would cross an episode; collect's records never do."""
    fam = envs.make("cartpole_swingup_v0", episode_length=4)
    act = lambda obs, member, k: jax.random.uniform(k, obs.shape[:-1] + (fam.action_size,), minval=-1, maxval=1)
    data = jax.jit(lambda key: evaluate.collect(fam, fam.model, act, key, 10))(jax.random.PRNGKey(0))
    done = np.asarray(jnp.maximum(data.terminated, data.truncated))
    np.testing.assert_array_equal(done[:, 0], [0, 0, 0, 1, 0, 0, 0, 1, 0, 0])
    obs, next_obs = np.asarray(data.obs), np.asarray(data.next_obs)
    for t in range(9):
        same = np.allclose(next_obs[t], obs[t + 1])
        assert same == (not done[t, 0]), t
    # A reset cartpole stands near the bottom at rest: cos(angle) ≈ -1 and tiny velocities.
    fresh = obs[4]
    assert np.all(np.abs(fresh[:, -2:]) < 0.1)


@pytest.mark.parametrize("episode_length, refused", [(50, True), (125, True), (150, True), (100, False),
                                                     (200, False), (500, False)])
def test_task_encoder_evaluation_refuses_episodes_that_end_inside_the_unroll(episode_length, refused):
    """The 100-step unroll runs over transitions [100, 200) of one rollout from a reset; an episode
    that ends inside it (at 125, say) would leave no valid window and a NaN model error."""
    config = hipjax.replace(hipjax.Config(), algo="hipbmdp", **{"env.name": "cartpole_swingup_v0",
                                                                "env.episode_length": episode_length})
    if refused:
        with pytest.raises(ConfigError, match="end inside that window"):
            evaluate.check_unroll_window(config, episode_length)
    else:
        evaluate.check_unroll_window(config, episode_length)


@pytest.mark.slow
def test_program_evaluation_of_hipbmdp_end_to_end():
    """The compiled evaluation of a HiP-BMDP program: the zero-shot θ table it records is the
    agent's, few-shot fitting moves every member's θ, and the model-error curves start at the
    k-step error of the zero-shot θ on the member's own collected transitions; the record splits
    them by the members trained."""
    config = hipjax.replace(hipjax.Config(), algo="hipbmdp", seeds=1, eval_episodes=1, steps=10, chunk_steps=10,
                            eval_every=10, checkpoint_every=10, warmup_steps=5, batch_size=4, replay_capacity=16,
                            **{"env.name": "cartpole_swingup_v0", "sac.hidden": (16, 16), "sac.encoder_hidden": (16,),
                               "sac.latent_dim": 8, "hipbmdp.theta_dim": 4, "hipbmdp.psi_hidden": 8,
                               "hipbmdp.model_hidden": 16, "hipbmdp.fewshot_steps": 3})
    program = hipjax.trainer.build(config)
    fam, h = program.family, config.hipbmdp
    parts = HiPBMDP(config, fam.obs_spec, fam.action_size, program.train_members)   # the program's modules
    state = program.init(jax.random.PRNGKey(0))
    agent = jax.tree.map(lambda x: x[0], state.seeds.agent)

    def reference(seed_key):
        key = jax.random.fold_in(seed_key, state.step)
        _, k_collect, _ = jax.random.split(key, 3)
        sample = lambda obs, member, k: program.algo.act(agent, obs, member, k, False, ())
        data = evaluate.collect(fam, fam.model, sample, k_collect, h.fewshot_transitions + 100)
        held = jax.tree.map(lambda x: x[h.fewshot_transitions:], data)
        encode = lambda o: parts.encode(agent.sac.encoder_params, o)
        return evaluate.k_step_error(parts, agent, parts.theta_table(agent), encode(held.obs), encode(held.next_obs),
                                     held.action, 5, jnp.maximum(held.terminated, held.truncated))

    out = jax.jit(program._evaluate)(state)          # conftest compiles everything at level 0
    want = jax.jit(reference)(state.seeds.key[0])
    np.testing.assert_allclose(np.asarray(out["theta"][0]), np.asarray(parts.theta_table(agent)), rtol=1e-6)
    moved = np.abs(np.asarray(out["theta_fewshot"][0] - out["theta"][0])).max(-1)
    assert np.all(moved > 0)
    for k in (5, 100):
        curve = np.asarray(out[f"model_error_k{k}"])
        assert curve.shape == (1, h.fewshot_steps + 1, 8) and np.all(np.isfinite(curve)) and np.all(curve > 0)
    np.testing.assert_allclose(np.asarray(out["model_error_k5"][0, 0]), np.asarray(want), rtol=1e-5)
    assert out["fewshot_returns"].shape == (1, 8) and np.all(np.isfinite(np.asarray(out["fewshot_returns"])))
    split = hipjax.records.evaluation_split(fam.values, program.train_members)
    record = hipjax.records.evaluation_record(10, jax.device_get(out), split)
    assert set(record["fewshot"]["split"]) == set(split) == set(record["model_error"]["k100"])
    interpolation = np.asarray(out["model_error_k5"][0])[:, list(split["interpolation"])].mean(-1)
    np.testing.assert_allclose(record["model_error"]["k5"]["interpolation"][0], interpolation, rtol=1e-6)
    assert np.asarray(record["theta"]).shape == (1, 8, h.theta_dim)
