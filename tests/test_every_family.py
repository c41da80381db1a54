"""Breadth: every registered family resets, steps and auto-resets through the public API, and
every algorithm trains and evaluates on every family. Tracing with `jax.eval_shape` checks
shapes, dtypes and tree structures without compiling (seconds, not the tens of seconds of a
compile); the numbers are checked by the other tests.

On every family, every algorithm's own functions (init, act, sample, update, observe) are traced
on that family's shapes, as the training loop and the evaluation call them, and so is the whole
program (training chunk and evaluation) of one algorithm per path the program takes through an
agent (`PROGRAM_PATHS`). Both are traced once per process for the families that share those
shapes (`_parts_signature`); every family traces the first path's whole program, which calls the
family's reset, step and auto-reset as every path does (the evaluation's auto-resetting collect
is the family's own `step`, traced by the reset-and-step test). On the first family, the whole
program of every algorithm with one run, and of every path with a runs axis. The other algorithms
differ from their path's by their losses and updates, which their own functions hold; the program
code around them is the same (experiments/results/README.md, Speed, section 14). Under a runs axis
those functions of every algorithm (init, acting, both ways of acting, update) are traced by
test_scale.py's sweep breadth, with its hyper-parameters as per-run values.

One run's program has no runs axis: its chunk (`Program._vmaps_seeds`), its init and its
evaluation (`distributed.over_runs`). Vmapping over runs is the same code for every family. Before
the init and the evaluation dropped the axis too, two runs cost ~15% more trace time than one
(experiments/results/trace_time_seeds.txt: walker_walk_v0's algorithms in 23.9–24.8 s with two
runs, 20.4–21.0 s with one); since, one run's program paths trace in ~0.56x their time
(trace_time_over_runs.txt)."""

import jax
import jax.numpy as jnp
import pytest

import envs
import hipjax
from hipjax import algorithms
from hipjax import replay as replay_lib
from hipjax.config import ALGOS
from hipjax.program import Program
from hipjax.types import Transition

# The walkers in test_every_family_other_half.py, the other families here: the suite runs a file
# per worker (`--dist loadfile`), and agents' functions are traced once per process for each
# shape signature (`_parts_signature`). The six walkers share one, the others have three, so this
# split traces four signatures where alternate names traced six (~12 s each).
WALKERS = tuple(name for name in envs.names() if name.startswith("walker_"))
FAMILIES = [name for name in envs.names() if name not in WALKERS]
CHUNK = 4
# What the program does differently by agent (`_program_path`): the plain path (sac, deepmdp,
# distral, the gradient combiners), held-out members' adaptation of θ (hipbmdp and its nobisim
# ablation), and an acting state with its own replay sampling and adaptation of z (both pearls).
PROGRAM_PATHS = ("sac", "hipbmdp", "pearl_hipbmdp")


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
    # A subset of members: the training ones, whose shapes the training program's steps reuse
    # (the family's jitted, batched steps are traced once per shape).
    train = family.split["train"]
    model = family.members_model(train)[0]
    sub = jax.eval_shape(lambda k: family.reset_members(model, k, train), jax.random.PRNGKey(1))
    stepped = jax.eval_shape(lambda s: family.step_members(model, s, action[:len(train)], auto_reset=False), sub)
    assert _structure(stepped) == _structure(sub)
    assert _structure(jax.eval_shape(lambda s: family.reset_ended(model, s), stepped)) == _structure(sub)


def _config(name, algo, seeds):
    return hipjax.replace(hipjax.Config(), algo=algo, seeds=seeds, steps=CHUNK, chunk_steps=CHUNK,
                          eval_every=CHUNK, checkpoint_every=CHUNK, warmup_steps=2, batch_size=4,
                          replay_capacity=16, eval_episodes=1, **{"env.name": name})


def _trace_programs(fam, seeds, algos):
    for algo in algos:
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


def _trace_algorithm_parts(fam, name):
    """The agent's own functions, called as the program's training loop and its evaluation call
    them, on the family's shapes."""
    program = Program(_config(fam.name, name, 1), fam)
    algo, cfg, t = program.algo, program.config, len(program.train_members)
    key, member = jax.random.PRNGKey(0), jnp.asarray(program.train_members, jnp.int32)
    step = jax.ShapeDtypeStruct((), jnp.int32)                      # the loop step, traced
    agent = jax.eval_shape(algo.init, key)
    acting = jax.eval_shape(lambda a: algo.init_acting(a, member, key), agent)
    obs = jax.ShapeDtypeStruct((t, *fam.obs_spec.shape), fam.obs_spec.dtype)
    action = jax.eval_shape(lambda a, o, s: algo.act(a, o, member, key, False, s), agent, obs, acting)
    assert (action.shape, action.dtype) == ((t, fam.action_size), jnp.float32), name
    replay = jax.eval_shape(lambda: replay_lib.init(t, cfg.replay_capacity, fam.obs_spec, fam.action_size,
                                                    episode_length=fam.episode_length))
    batch = jax.eval_shape(lambda r, s: algo.sample(r, key, cfg.batch_size, s), replay, acting)
    after, metrics = jax.eval_shape(lambda a, b, n: algo.update(a, b, key, n), agent, batch, step)
    assert _structure(after) == _structure(agent), name
    assert metrics and all(m.shape == () for m in jax.tree.leaves(metrics)), name
    per_env = jax.ShapeDtypeStruct((t,), jnp.float32)
    transition = Transition(obs=obs, action=action, reward=per_env, next_obs=obs, terminated=per_env,
                            truncated=per_env, member=jax.ShapeDtypeStruct((t,), jnp.int32))
    assert _structure(jax.eval_shape(algo.observe, agent, acting, transition)) == _structure(acting), name
    # Evaluation (evaluate.evaluate_seed): every member's envs, held-out ones too, deterministic.
    members = jnp.asarray(program.rollouts.members)
    eval_obs = jax.ShapeDtypeStruct((len(members), *fam.obs_spec.shape), fam.obs_spec.dtype)
    eval_acting = jax.eval_shape(lambda a: algo.init_acting(a, members, key), agent)
    action = jax.eval_shape(lambda a, o, s: algo.act(a, o, members, key, True, s), agent, eval_obs, eval_acting)
    assert action.shape == (len(members), fam.action_size), name


# The agents' own functions see a family only through algorithms.make's arguments: its EnvSpec
# (observation spec, action width, episode length), its training members and, in evaluation, its
# member count; the family's name picks only float weights (hipbmdp's, pearl's, distral's α),
# constants of the same trace. Families that agree on these (six walkers, two fingers) trace the
# same functions, so each such signature is traced once per test process. The program around an
# agent sees a family through those and the family's own reset and step, which differ by family
# (which model fields its members vary) but not by path: every family traces them in the first
# path's program, the other paths once per signature.
_PARTS_TRACED = set()


def _parts_signature(fam) -> tuple:
    return algorithms.EnvSpec.of(fam), tuple(fam.split["train"]), len(fam.members)


def test_every_algorithm_traces_on_the_family(family):
    signature = _parts_signature(family)
    first = signature not in _PARTS_TRACED
    if first:
        for name in ALGOS:
            _trace_algorithm_parts(family, name)
        _PARTS_TRACED.add(signature)
    _trace_programs(family, 1, PROGRAM_PATHS if first else PROGRAM_PATHS[:1])


def _hook(fn) -> str | None:
    """The function behind a protocol hook (through partials and bound methods), by name."""
    if fn is None:
        return None
    fn = getattr(fn, "func", fn)
    fn = getattr(fn, "__func__", fn)
    return f"{fn.__module__}.{fn.__qualname__}"


def _program_path(algo) -> tuple[str | None, ...]:
    """The protocol's hooks into the program by the function behind each: the program code an agent
    runs beyond its own init, act and update."""
    return tuple(_hook(h) for h in (algo.sample, algo.init_acting, algo.observe, algo.adapt))


@pytest.mark.parametrize("family", FAMILIES[:1], indirect=True)
def test_program_paths_cover_every_algorithms_hooks(family):
    path = {name: _program_path(Program(_config(family.name, name, 1), family).algo) for name in ALGOS}
    missing = {name for name in ALGOS if path[name] not in {path[p] for p in PROGRAM_PATHS}}
    assert not missing, f"{sorted(missing)} take a path through the program that no PROGRAM_PATHS entry traces"
    assert len({path[p] for p in PROGRAM_PATHS}) == len(PROGRAM_PATHS)      # one algorithm per path


@pytest.mark.parametrize("family", FAMILIES[:1], indirect=True)
def test_every_algorithms_whole_program_traces_on_the_first_family(family):
    # With one run, PROGRAM_PATHS' programs are traced by the test above.
    _trace_programs(family, 1, [a for a in ALGOS if a not in PROGRAM_PATHS])


@pytest.mark.parametrize("family", FAMILIES[:1], indirect=True)
def test_every_program_path_traces_with_a_runs_axis_on_the_first_family(family):
    _trace_programs(family, 2, PROGRAM_PATHS)
