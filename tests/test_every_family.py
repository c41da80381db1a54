"""Breadth: every registered family resets, steps and auto-resets through the public API, and
every algorithm's training chunk and evaluation trace on every family. Tracing with
`jax.eval_shape` checks shapes, dtypes and tree structures without compiling (seconds, not
the tens of seconds of a compile); the numbers are checked by the other tests.

The grid traces one run, whose chunk has no runs axis (`Program._vmaps_seeds`). The runs axis
is traced for every algorithm on the first family: vmapping over runs is the same code for every
family, and it costs ~15% more trace time (experiments/results/trace_time_seeds.txt: walker_walk_v0's
algorithms in 23.9–24.8 s with two runs, 20.4–21.0 s with one)."""

import jax
import jax.numpy as jnp
import pytest

import envs
import hipjax
from hipjax.config import ALGOS
from hipjax.program import Program

# Half the families here, the other half in test_every_family_other_half.py: the suite runs a
# file per worker (`--dist loadfile`), and this is its longest file.
FAMILIES = envs.names()[0::2]
CHUNK = 4


@pytest.fixture(scope="module", params=FAMILIES)
def family(request):
    return envs.make(request.param)


def _structure(tree):
    return jax.tree.structure(tree), [(x.shape, x.dtype) for x in jax.tree.leaves(tree)]


def test_family_resets_steps_and_auto_resets(family):
    state = jax.eval_shape(family.reset, jax.random.PRNGKey(0))
    assert state.obs.shape == (8, family.obs_size) and state.obs.dtype == jnp.float32
    # A step (whose auto-reset branch is traced too) returns the reset's tree structure, shapes
    # and dtypes: Playground states that hold Python scalars are normalised to arrays.
    action = jnp.zeros((8, family.action_size))
    assert _structure(jax.eval_shape(family.step, state, action)) == _structure(state)
    model = family.members_model((1, 5))[0]
    sub = jax.eval_shape(lambda k: family.reset_members(model, k, (1, 5)), jax.random.PRNGKey(1))
    stepped = jax.eval_shape(lambda s: family.step_members(model, s, action[:2], auto_reset=False), sub)
    assert _structure(stepped) == _structure(sub)
    assert _structure(jax.eval_shape(lambda s: family.reset_ended(model, s), stepped)) == _structure(sub)


def _config(name, algo, seeds):
    return hipjax.replace(hipjax.Config(), algo=algo, seeds=seeds, steps=CHUNK, chunk_steps=CHUNK,
                          eval_every=CHUNK, checkpoint_every=CHUNK, warmup_steps=2, batch_size=4,
                          replay_capacity=16, eval_episodes=1, **{"env.name": name})


def _trace_every_algorithm(fam, seeds):
    for algo in ALGOS:
        program = Program(_config(fam.name, algo, seeds), fam)
        assert program._vmaps_seeds() == (seeds > 1)
        state = jax.eval_shape(program._init, jax.random.PRNGKey(0))
        after, summary = jax.eval_shape(program._train_chunk, state)
        assert _structure(after) == _structure(state), algo
        assert summary["last_return"].shape == (seeds, 4) and summary["finite"].shape == (seeds,), algo
        out = jax.eval_shape(program._evaluate, state)
        assert out["returns"].shape == (seeds, 8), algo
        if algo in ("hipbmdp", "hipbmdp_nobisim"):
            assert out["fewshot_returns"].shape == (seeds, 8)
            assert out["theta"].shape == (seeds, 8, program.config.hipbmdp.theta_dim)
            assert out["model_error_k100"].shape == (seeds, program.config.hipbmdp.fewshot_steps + 1, 8)
        if algo in ("pearl", "pearl_hipbmdp"):
            p = program.config.pearl
            assert out["fewshot_returns"].shape == (seeds, 8)
            assert out["adaptation_returns"].shape == (seeds, p.adapt_points - 1, 8)
            assert out["z_fewshot"].shape == (seeds, 8, p.latent_size)


def test_every_algorithm_traces_on_the_family(family):
    _trace_every_algorithm(family, seeds=1)


@pytest.mark.parametrize("family", FAMILIES[:1], indirect=True)
def test_every_algorithm_traces_with_a_runs_axis(family):
    _trace_every_algorithm(family, seeds=2)
