"""Tests of the HiP-BMDP families (envs/).

Cost on the 2-core CPU machine is dominated by XLA compiles, so: every family is built at most
once (module-scoped cache), only two families are ever stepped (walker_run_v1 with
fidelity="dmc" and cartpole_swingup_v0 with episode_length=5), plus one cartpole family with
action_repeat=2 and sticky_p=0.3 whose reset is never compiled (it steps the other cartpole's
reset state; the FamilyState pytrees are the same). All other families are checked on their
compiled MjModels and the stacked mjx.Model only, which is cheap.
"""

from __future__ import annotations

import dataclasses
import functools
import re

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

import envs
from envs import families, shared_physics
from envs import family as family_lib

# --------------------------------------------------------------------------------------------
# Building each family once
# --------------------------------------------------------------------------------------------

# Options per family for the one build of it in this module; the options change no MjModel
# field that differs across members (fidelity only changes opt, identical across members).
_BUILD_OPTIONS = {
    "walker_run_v1": dict(fidelity="dmc"),
    "cartpole_swingup_v0": dict(episode_length=5),
}


@pytest.fixture(scope="module")
def built():
    cache: dict[str, envs.Family] = {}

    def get(name: str) -> envs.Family:
        if name not in cache:
            cache[name] = envs.make(name, **_BUILD_OPTIONS.get(name, {}))
        return cache[name]

    return get


@pytest.fixture(scope="module")
def walker(built):
    return built("walker_run_v1")  # fidelity="dmc"


@pytest.fixture(scope="module")
def cartpole(built):
    return built("cartpole_swingup_v0")  # episode_length=5, action_repeat=1, sticky_p=0


@pytest.fixture(scope="module")
def cartpole_repeat_sticky():
    # Action repeat and sticky observations do not interact (the reward is the physics' and the
    # stickiness acts on what is seen), so one family serves both tests and saves a compile.
    return envs.make("cartpole_swingup_v0", action_repeat=2, sticky_p=0.3)


@pytest.fixture(scope="module")
def cartpole_reset(cartpole):
    return cartpole.reset(jax.random.key(0))


# --------------------------------------------------------------------------------------------
# Members differ in the intended MjModel fields, and in nothing else
# --------------------------------------------------------------------------------------------

# What a one-geom size edit changes once MuJoCo's compiler has run: the geom's size and
# bounding volumes, its body's mass and inertia and everything derived from those (subtree
# masses, invweights, the joint-space inertia at qpos0, actuator acc0, the subtree-COM-relative
# poses of trackcom cameras and lights, the per-dof length scale).
_GEOM_SIZE_EDIT = {
    "geom_size", "geom_rbound", "geom_aabb", "bvh_aabb",
    "body_mass", "body_inertia", "body_subtreemass", "body_invweight0",
    "dof_invweight0", "dof_M0", "dof_length", "actuator_acc0", "cam_poscom0", "light_poscom0",
}
# A mass edit: no geometry changes, only mass and what follows from it.
_MASS_EDIT = {
    "body_mass", "body_inertia", "body_subtreemass", "body_invweight0",
    "dof_invweight0", "dof_M0", "actuator_acc0", "cam_poscom0", "light_poscom0",
}
EXPECTED_DIFFERING_MJMODEL_FIELDS = {
    # Friction only: no derived quantity depends on it.
    **{f"walker_{t}_v0": {"geom_friction"} for t in ("run", "walk", "stand")},
    # The left foot's body holds only that capsule, whose centre does not move: no body_ipos.
    **{f"walker_{t}_v1": _GEOM_SIZE_EDIT for t in ("run", "walk", "stand")},
    "cartpole_swingup_v0": _MASS_EDIT,
    # The torso body also holds the (tilted) head capsule: a longer torso moves the body's COM
    # and turns its principal axes (body_ipos, body_iquat).
    "cheetah_run_v0": _GEOM_SIZE_EDIT | {"body_ipos", "body_iquat"},
    # Touch-sensor sites: nothing physical.
    "finger_spin_v0": {"site_size"},
    # Each finger body holds the decoration cylinder too: thicker capsules move the COM.
    "finger_spin_v1": _GEOM_SIZE_EDIT | {"body_ipos"},
}
# Fields only mjx.Model has, derived from the MjModel's masses and sizes (mjx precomputes them).
_MJX_ONLY_DERIVED = {"meaninertia", "meanmass", "meansize", "center"}
# Static NumPy copies in mjx.Model that may differ across members without consequence: the
# bounding radius used only for height-field collisions (these models have no height field).
_HARMLESS_STATIC = {"_impl.geom_rbound_hfield"}


def _model_arrays(model: mujoco.MjModel) -> dict[str, np.ndarray]:
    out = {}
    for name in dir(model):
        if name.startswith("_"):
            continue
        value = getattr(model, name, None)
        if isinstance(value, np.ndarray):
            out[name] = value
    return out


def _differing(arrays: list[dict[str, np.ndarray]]) -> set[str]:
    first = arrays[0]
    return {name for name in first
            if any(a[name].shape != first[name].shape or not np.array_equal(a[name], first[name])
                   for a in arrays[1:])}


def _option_values(model: mujoco.MjModel) -> dict:
    opt = model.opt
    return {name: np.array(getattr(opt, name)) for name in dir(opt) if not name.startswith("_")
            and not callable(getattr(opt, name))}


def test_expected_table_covers_every_registered_family():
    assert set(EXPECTED_DIFFERING_MJMODEL_FIELDS) == set(envs.names())


@pytest.mark.parametrize("name", envs.names())
def test_members_differ_in_exactly_the_intended_mjmodel_fields(built, name):
    fam = built(name)
    assert len(fam.mj_models) == len(envs.MEMBERS) == 8
    differing = _differing([_model_arrays(m) for m in fam.mj_models])
    assert differing == EXPECTED_DIFFERING_MJMODEL_FIELDS[name]
    # Physics options identical across members.
    opts = [_option_values(m) for m in fam.mj_models]
    for key in opts[0]:
        for o in opts[1:]:
            np.testing.assert_array_equal(o[key], opts[0][key], err_msg=f"opt.{key}")
    # Every differing field changes between consecutive members (values strictly increase).
    for field in differing:
        for i in range(7):
            a, b = getattr(fam.mj_models[i], field), getattr(fam.mj_models[i + 1], field)
            assert not np.array_equal(a, b), (field, i)


def _capsule_mass(radius, half_length, density=1000.0):
    return density * (np.pi * radius ** 2 * 2 * half_length + 4 / 3 * np.pi * radius ** 3)


def _ids(model, kind, names):
    return [getattr(model, kind)(n).id for n in names]


@pytest.mark.parametrize("name", envs.names())
def test_edited_value_is_the_members_value(built, name):
    fam = built(name)
    values = np.asarray(fam.values)
    ms = fam.mj_models
    m0 = ms[0]
    if name.startswith("walker") and name.endswith("_v0"):
        for m, v in zip(ms, values):
            assert m.ngeom == 8
            np.testing.assert_allclose(m.geom_friction[:, 0], v)           # every geom, floor too
            np.testing.assert_allclose(m.geom_friction[:, 1:], m0.geom_friction[:, 1:])
            np.testing.assert_allclose(m0.geom_friction[:, 1:], 0.1)
    elif name.startswith("walker") and name.endswith("_v1"):
        foot = m0.geom("left_foot").id
        body = m0.geom_bodyid[foot]
        others = [g for g in range(m0.ngeom) if g != foot]
        for m, v in zip(ms, values):
            assert m.geom_size[foot, 1] == pytest.approx(v)
            assert m.geom_size[foot, 0] == pytest.approx(0.05)            # radius kept
            np.testing.assert_array_equal(m.geom_size[others], m0.geom_size[others])
            assert m.body_mass[body] == pytest.approx(_capsule_mass(0.05, v), rel=1e-9)
            np.testing.assert_array_equal(np.delete(m.body_mass, body), np.delete(m0.body_mass, body))
        assert values[0] == pytest.approx(0.10)                            # member A is the DMC walker
    elif name == "cartpole_swingup_v0":
        pole = m0.body("pole_1").id
        for m, v in zip(ms, values):
            assert m.body_mass[pole] == pytest.approx(v)
            np.testing.assert_array_equal(np.delete(m.body_mass, pole), np.delete(m0.body_mass, pole))
            np.testing.assert_array_equal(m.geom_size, m0.geom_size)
    elif name == "cheetah_run_v0":
        torso = m0.geom("torso").id
        bthigh, fthigh = _ids(m0, "body", ("bthigh", "fthigh"))
        for m, v in zip(ms, values):
            assert m.geom_size[torso, 1] == pytest.approx(v)
            assert m.geom_size[torso, 0] == pytest.approx(0.046)          # radius kept
            # Thighs stay attached at +-0.5 along the torso.
            assert m.body_pos[bthigh, 0] == pytest.approx(-0.5)
            assert m.body_pos[fthigh, 0] == pytest.approx(0.5)
            # cheetah.xml has <compiler settotalmass="14">: the total stays 14, so a longer
            # torso takes a growing share of it (and every other link gets lighter).
            assert m.body_mass.sum() == pytest.approx(14.0)
        torso_share = [m.body_mass[m0.body("torso").id] / 14 for m in ms]
        assert np.all(np.diff(torso_share) > 0)
    elif name == "finger_spin_v0":
        touch = _ids(m0, "site", ("touchtop", "touchbottom"))
        others = [s for s in range(m0.nsite) if s not in touch]
        for m, v in zip(ms, values):
            np.testing.assert_allclose(m.site_size[touch, 0], v)
            np.testing.assert_array_equal(m.site_size[touch, 1:], m0.site_size[touch, 1:])
            np.testing.assert_array_equal(m.site_size[others], m0.site_size[others])
    elif name == "finger_spin_v1":
        geoms = _ids(m0, "geom", ("proximal", "distal", "fingertip"))
        dmc = ms[int(np.argmin(np.abs(values - 1.0)))]                    # member C, radius x1
        assert values[2] == 1.0
        np.testing.assert_allclose(dmc.geom_size[geoms, 0], [0.03, 0.028, 0.03])  # finger.xml
        others = [g for g in range(m0.ngeom) if g not in geoms]
        for m, v in zip(ms, values):
            np.testing.assert_allclose(m.geom_size[geoms, 0], v * dmc.geom_size[geoms, 0])
            np.testing.assert_array_equal(m.geom_size[geoms, 1], m0.geom_size[geoms, 1])
            np.testing.assert_array_equal(m.geom_size[others], m0.geom_size[others])
    else:  # pragma: no cover - a new family needs its own check here
        pytest.fail(f"no edited-value check for family {name!r}")


def _static_arrays(obj, prefix=""):
    """The NumPy (static, not traced) fields of an mjx.Model, recursively."""
    out = {}
    for field in dataclasses.fields(obj):
        value = getattr(obj, field.name)
        if isinstance(value, np.ndarray):
            out[prefix + field.name] = value
        elif dataclasses.is_dataclass(value) and not isinstance(value, type):
            out.update(_static_arrays(value, prefix + field.name + "."))
    return out


def _leaf_name(path) -> str:
    return jax.tree_util.keystr(path).split(".")[-1].strip("[]'\"")


@pytest.mark.parametrize("name", envs.names())
def test_member_differences_reach_the_batched_mjx_model(built, name):
    """What the simulation actually reads: every member's values must be in the stacked model.

    mjx.Model keeps some fields as static NumPy metadata (tree structure, not leaves);
    `stack_models` takes those from member 0, so a member difference living only there would be
    silently dropped and the members would simulate identically."""
    fam = built(name)
    expected = EXPECTED_DIFFERING_MJMODEL_FIELDS[name]
    leaves = {_leaf_name(p): leaf for p, leaf in jax.tree_util.tree_flatten_with_path(fam.model)[0]}
    assert set(fam.differing_fields) <= expected | _MJX_ONLY_DERIVED
    assert (expected & set(leaves)) <= set(fam.differing_fields)
    # The batched leaves hold each member's own values (float32).
    for field in sorted(expected & set(fam.differing_fields)):
        batched = np.asarray(leaves[field])
        assert batched.shape[0] == 8, field
        for i, m in enumerate(fam.mj_models):
            np.testing.assert_allclose(batched[i], getattr(m, field), rtol=1e-6, atol=1e-7,
                                       err_msg=f"{field}, member {i}")
    # No member difference hides in the static metadata unannounced: the only one is
    # finger_spin_v0's site_size, which the family reports (and warns about) as unbatched.
    statics = [_static_arrays(mjx.put_model(m, impl="jax")) for m in fam.mj_models]
    hidden = _differing(statics) - _HARMLESS_STATIC
    assert all(m.nhfield == 0 for m in fam.mj_models)
    assert hidden == set(fam.unbatched_fields) == ({"site_size"} if name == "finger_spin_v0" else set()), (
        f"{name}: members differ in static mjx.Model fields {sorted(hidden)}, which the stacked model "
        "takes from member 0 (the members then simulate identically there)")


# --------------------------------------------------------------------------------------------
# Trajectories of members differ; one compiled step
# --------------------------------------------------------------------------------------------

def _same_state_for_all(state):
    """Every member starts from member 0's state (its own model and member id kept)."""
    member = state.member
    state = jax.tree.map(lambda x: x[jnp.zeros(x.shape[0], jnp.int32)], state)
    return state.replace(member=member)


def test_members_trajectories_diverge_from_the_same_state(walker):
    start = _same_state_for_all(walker.reset(jax.random.key(3)))
    rng = np.random.default_rng(3)
    # The same action for every member at each step.
    actions = np.repeat(rng.uniform(-1, 1, (20, 1, walker.action_size)), 8, axis=1).astype(np.float32)

    def rollout(state):
        obs = []
        for a in actions:
            state = walker.step(state, jnp.asarray(a))
            obs.append(np.asarray(state.next_obs))
        return np.stack(obs)

    first, again = rollout(start), rollout(start)
    np.testing.assert_array_equal(first, again)                           # a member equals itself
    assert np.all(np.isfinite(first))
    # At the start all members see the same thing ...
    np.testing.assert_array_equal(np.asarray(start.obs), np.asarray(start.obs)[:1].repeat(8, 0))
    # ... and after 20 steps every member is far from member A and from each other.
    final = first[-1]
    gaps = np.abs(final[:, None] - final[None]).max(-1)
    off_diagonal = gaps[~np.eye(8, dtype=bool)]
    assert off_diagonal.min() > 1e-3, gaps


# MuJoCo's simulation state (mjtState's physics state and inputs) as mjx.Data fields, and the
# sensors: an auto-reset must take every one from the fresh episode.
_STATE_AND_SENSORS = ("time", "qpos", "qvel", "act", "history", "qacc_warmstart", "plugin_state", "ctrl",
                      "qfrc_applied", "xfrc_applied", "eq_active", "mocap_pos", "mocap_quat", "userdata", "sensordata")
# The fields of MJX's JAX-backend data in the pinned version, all derived: NOT_READ_BY_A_STEP takes
# every one under `_impl.` from the ended episode, so an MJX that adds a field must be checked first.
_DATA_JAX_FIELDS = {"M", "actuator_moment", "actuator_velocity", "cacc", "cfrc_ext", "cfrc_int", "cinert", "contact",
                    "crb", "efc_D", "efc_J", "efc_aref", "efc_force", "efc_frictionloss", "efc_margin", "efc_pos",
                    "efc_type", "ncon", "ne", "nefc", "nf", "nl", "qLD", "qLDiagInv", "solver_niter",
                    "subtree_angmom", "subtree_linvel", "ten_J", "ten_velocity", "ten_wrapadr", "ten_wrapnum",
                    "wrap_obj", "wrap_xpos"}


def _poisoned(data, value):
    """`data` with every field that a step does not read (NOT_READ_BY_A_STEP) set to `value`
    (float fields) or, where `value` is not 0, -1 (integer fields)."""
    poison = lambda x: jnp.full_like(x, value if jnp.issubdtype(x.dtype, jnp.floating) or value == 0 else -1)
    return jax.tree_util.tree_map_with_path(lambda p, x: poison(x) if family_lib.not_read_by_a_step(p) else x, data)


@pytest.mark.parametrize("name", ["walker", "cartpole"])
def test_a_step_reads_none_of_the_fields_an_auto_reset_leaves_stale(request, name):
    """An auto-reset keeps the ended episode's contacts, constraint rows, forces and accelerations
    instead of computing the fresh episode's (envs/family.py: NOT_READ_BY_A_STEP). With them all
    NaN, or all 1e6, the next steps are the same bit for bit: from a fresh reset, and from three
    steps into an episode (where the warm start and contacts are live), on the dmc walker and on
    cartpole, whose second start crosses its time limit (episode_length 5), so an auto-reset,
    with the fields no step writes still poisoned. The zeros of `reset_members(derived=False)`,
    the training program's first state, are a third poison."""
    fam = request.getfixturevalue(name)
    start = fam.reset(jax.random.key(4))
    light = jax.jit(lambda k: fam.reset_members(fam.model, k, np.arange(8), derived=False))(jax.random.key(4))
    # The unread fields are zeros; the rest is the full reset's, to float32 round-off (XLA fuses
    # the smaller program differently).
    zeroed = start.replace(env=start.env.replace(data=_poisoned(start.env.data, 0)))
    as_numbers = lambda x: np.asarray(jax.random.key_data(x) if jnp.issubdtype(x.dtype, jax.dtypes.prng_key) else x)
    for x, y in zip(jax.tree.leaves(light), jax.tree.leaves(zeroed), strict=True):
        np.testing.assert_allclose(as_numbers(x), as_numbers(y), rtol=1e-6, atol=1e-6)
    unread = [x for p, x in jax.tree_util.tree_flatten_with_path(light.env.data)[0] if family_lib.not_read_by_a_step(p)]
    assert unread and not any(np.asarray(x).any() for x in unread)
    leaves = jax.tree_util.tree_flatten_with_path(start.env.data)[0]
    names = {jax.tree_util.keystr(p, simple=True, separator="."): family_lib.not_read_by_a_step(p) for p, _ in leaves}
    assert set(_STATE_AND_SENSORS) <= set(names) and not any(names[n] for n in _STATE_AND_SENSORS)
    assert {f.name for f in dataclasses.fields(type(start.env.data._impl))} == _DATA_JAX_FIELDS
    actions = jnp.asarray(np.random.default_rng(4).uniform(-1, 1, (7, 8, fam.action_size)), jnp.float32)
    mid_episode = start
    for a in actions[:3]:
        mid_episode = fam.step(mid_episode, a)

    def split(s):
        """(what a step must reproduce, the unread fields)"""
        leaves = jax.tree_util.tree_flatten_with_path(s.env.data)[0]
        read = [x for p, x in leaves if not family_lib.not_read_by_a_step(p)]
        unread = [x for p, x in leaves if family_lib.not_read_by_a_step(p)]
        return [s.obs, s.next_obs, s.reward, s.t, s.truncated, s.env.obs, s.env.reward, read], unread

    poisons = (np.nan, 1e6, 0)
    for first in (start, mid_episode):
        runs = {None: first, **{v: first.replace(env=first.env.replace(data=_poisoned(first.env.data, v)))
                                for v in poisons}}
        assert np.isnan(np.asarray(runs[np.nan].env.data._impl.efc_force)).all()
        poisoned_unread = {v: split(runs[v])[1] for v in poisons}
        for a in actions[3:]:
            runs = {v: fam.step(s, a) for v, s in runs.items()}
            clean, clean_unread = split(runs[None])
            for v in poisons:
                must, unread = split(runs[v])
                for x, y in zip(jax.tree.leaves(clean), jax.tree.leaves(must), strict=True):
                    np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
                # An unread field is either written by the step (the clean run's value) or untouched.
                for c, d, p in zip(clean_unread, unread, poisoned_unread[v], strict=True):
                    assert np.array_equal(d, c) or np.array_equal(d, p, equal_nan=True)
    if name == "cartpole":
        np.testing.assert_array_equal(np.asarray(runs[None].t), 2)       # an auto-reset came between


def test_batched_step_is_one_compiled_function(cartpole, cartpole_reset):
    state = cartpole.step(cartpole_reset, jnp.zeros((8, 1)))                # compiled (or cached)
    traces = []
    original = cartpole._step_one

    def counting(*args):
        traces.append(1)
        return original(*args)

    cartpole._step_one = counting
    try:
        rng = np.random.default_rng(0)
        for _ in range(6):
            state = cartpole.step(state, jnp.asarray(rng.uniform(-1, 1, (8, 1)), jnp.float32))
        jax.block_until_ready(state.obs)
        assert cartpole.step._cache_size() == 1
        # A NumPy action adds a dispatch-cache entry (argument placement) but is not traced or
        # compiled again.
        state = cartpole.step(state, np.ones((8, 1), np.float32))
        jax.block_until_ready(state.obs)
    finally:
        del cartpole._step_one
    assert traces == []


# --------------------------------------------------------------------------------------------
# dm_control equivalence of fidelity="dmc"
# --------------------------------------------------------------------------------------------

# MJX runs float32, dm_control's MuJoCo float64. One control step of walker is 10 substeps of a
# contact solve; measured for these states (and for 16 more in experiments/fidelity.py): max
# |obs error| 4e-5 (velocities of a few m/s or rad/s, i.e. ~1e-5 relative), reward error <1e-7.
# The tolerances leave ~10x (obs) and ~100x (reward) headroom over that and stay far below
# what a wrong physics option or observation costs: Playground's solver settings ("fast")
# give 0.17 in qvel and 2e-3 in reward after one step, positions read one substep stale give
# 3e-2, the height slot without the fix 1.9.
OBS_ATOL = 5e-4
REWARD_ATOL = 1e-5


def _dm_walker(xml: str | None):
    from dm_control import suite
    from dm_control.rl import control
    from dm_control.suite import common
    from dm_control.suite import walker as dm_walker

    if xml is None:
        return suite.load("walker", "run")
    physics = dm_walker.Physics.from_xml_string(xml, common.ASSETS)
    task = dm_walker.PlanarWalker(move_speed=dm_walker._RUN_SPEED)
    return control.Environment(physics, task, control_timestep=dm_walker._CONTROL_TIMESTEP)


def _flat(observation) -> np.ndarray:
    return np.concatenate([np.ravel(v) for v in observation.values()])


def test_dmc_fidelity_matches_dm_control_walker(walker):
    assert walker.fidelity == "dmc"
    references = {0: _dm_walker(None), 7: _dm_walker(walker.member_xml("H"))}  # A: DMC; H: foot .17
    # The XML path gives dm_control the member's model.
    h = references[7].physics.model
    assert h.geom_size[h.name2id("left_foot", "geom"), 1] == pytest.approx(0.17)
    np.testing.assert_allclose(h.body_mass, walker.mj_models[7].body_mass)
    assert h.opt.timestep == walker.mj_models[7].opt.timestep == 0.0025
    assert h.opt.iterations == walker.mj_models[7].opt.iterations == 100

    errors = {"reset_obs": 0.0, "obs": 0.0, "reward": 0.0}
    for seed in (1, 2):
        state = walker.reset(jax.random.key(seed))
        actions = np.random.default_rng(seed).uniform(-1, 1, (8, walker.action_size)).astype(np.float32)
        stepped = walker.step(state, jnp.asarray(actions))
        for i, env in references.items():
            env.reset()
            physics = env.physics
            with physics.reset_context():
                physics.data.qpos[:] = np.asarray(state.env.data.qpos[i], np.float64)
                physics.data.qvel[:] = np.asarray(state.env.data.qvel[i], np.float64)
            reset_obs = _flat(env.task.get_observation(physics))
            step = env.step(actions[i].astype(np.float64))
            errors["reset_obs"] = max(errors["reset_obs"], np.abs(reset_obs - np.asarray(state.obs[i])).max())
            errors["obs"] = max(errors["obs"], np.abs(_flat(step.observation) - np.asarray(stepped.next_obs[i])).max())
            errors["reward"] = max(errors["reward"], abs(step.reward - float(stepped.reward[i])))
            np.testing.assert_allclose(np.asarray(state.obs[i]), reset_obs, atol=OBS_ATOL, rtol=0,
                                       err_msg=f"reset observation, member {i}, seed {seed}")
            np.testing.assert_allclose(np.asarray(stepped.next_obs[i]), _flat(step.observation),
                                       atol=OBS_ATOL, rtol=0, err_msg=f"observation, member {i}, seed {seed}")
            assert float(stepped.reward[i]) == pytest.approx(step.reward, abs=REWARD_ATOL), (i, seed)
    print("walker dmc vs dm_control, max abs errors:", errors)


# --------------------------------------------------------------------------------------------
# Wrappers: sticky observations, time limit, action repeat
# --------------------------------------------------------------------------------------------

def test_sticky_observations_repeat_at_rate_p(cartpole_repeat_sticky, cartpole_reset):
    fam = cartpole_repeat_sticky
    p, steps = 0.3, 400
    rng = np.random.default_rng(0)
    state = cartpole_reset
    repeated = moved = 0
    for _ in range(steps):
        previous = state
        state = fam.step(state, jnp.asarray(rng.uniform(-1, 1, (8, 1)), jnp.float32))
        seen, true = np.asarray(state.obs), np.asarray(state.env.obs)
        physics_moved = np.any(np.asarray(state.env.data.qpos) != np.asarray(previous.env.data.qpos), -1)
        same = np.all(seen == np.asarray(previous.obs), -1)
        assert not np.any(np.asarray(state.truncated) | np.asarray(state.terminated))
        # Not repeated -> the agent sees the true observation.
        np.testing.assert_array_equal(seen[~same], true[~same])
        repeated += int(np.sum(same & physics_moved))
        moved += int(np.sum(physics_moved))
    assert moved >= 0.99 * steps * 8
    rate = repeated / moved
    standard_error = np.sqrt(p * (1 - p) / moved)                         # ~0.008 for 3200 draws
    assert abs(rate - p) < 4 * standard_error, (rate, standard_error)


def test_time_limit_truncates_and_resets(cartpole, cartpole_reset):
    assert cartpole.episode_length == 5
    state = cartpole_reset
    for t in range(1, 8):
        state = cartpole.step(state, jnp.full((8, 1), 0.5, jnp.float32))
        truncated, terminated = np.asarray(state.truncated), np.asarray(state.terminated)
        assert not terminated.any()
        if t == 5:
            assert truncated.all()
            np.testing.assert_array_equal(np.asarray(state.t), 0)
            # The transition's last observation is kept apart from the new episode's first.
            gap = np.abs(np.asarray(state.next_obs) - np.asarray(state.obs)).max(-1)
            assert np.all(gap > 1e-3)
            # The same value, up to rounding: under the suite's compile flags (conftest) XLA
            # computes it in two fusions, 2e-9 apart; with its defaults they are equal.
            np.testing.assert_allclose(np.asarray(state.obs), np.asarray(state.env.obs), rtol=1e-6, atol=1e-7)
        else:
            assert not truncated.any(), t
            np.testing.assert_array_equal(np.asarray(state.t), t % 5)
            np.testing.assert_array_equal(np.asarray(state.next_obs), np.asarray(state.obs))


def test_action_repeat_sums_the_rewards_of_single_steps(cartpole, cartpole_repeat_sticky, cartpole_reset):
    assert cartpole_repeat_sticky.action_repeat == 2 and cartpole.action_repeat == 1
    assert cartpole_repeat_sticky.control_dt == pytest.approx(2 * cartpole.control_dt)
    action = jnp.asarray(np.random.default_rng(5).uniform(-1, 1, (8, 1)), jnp.float32)
    once = cartpole.step(cartpole_reset, action)
    twice = cartpole.step(once, action)
    repeated = cartpole_repeat_sticky.step(cartpole_reset, action)
    np.testing.assert_allclose(np.asarray(repeated.reward), np.asarray(once.reward + twice.reward),
                               rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(np.asarray(repeated.env.data.qpos), np.asarray(twice.env.data.qpos),
                               rtol=1e-6, atol=1e-6)
    assert not np.allclose(np.asarray(once.reward), 0)
    np.testing.assert_array_equal(np.asarray(repeated.t), 1)             # one agent step


# --------------------------------------------------------------------------------------------
# Bad input
# --------------------------------------------------------------------------------------------

def test_unknown_family_lists_the_known_ones():
    with pytest.raises(ValueError, match="unknown family") as info:
        envs.make("walker_fly_v9")
    for name in envs.names():
        assert name in str(info.value)


def test_family_spec_needs_eight_values():
    with pytest.raises(ValueError, match="exactly 8 values"):
        envs.FamilySpec(name="x", task="CartpoleSwingup", edit=lambda spec, v: None,
                        values=(0.1, 0.2, 0.3), parameter="nothing")


@pytest.mark.parametrize("p", [-0.1, 1.5])
def test_sticky_p_must_be_a_probability(p):
    with pytest.raises(ValueError, match="sticky_p"):
        envs.make("cartpole_swingup_v0", sticky_p=p)


@pytest.mark.parametrize("shape", [(8, 2), (7, 1), (8,)])
def test_action_of_the_wrong_shape(cartpole_repeat_sticky, cartpole_reset, shape):
    with pytest.raises(ValueError, match=re.escape("(8, 1)")):
        cartpole_repeat_sticky.step(cartpole_reset, jnp.zeros(shape))


# --------------------------------------------------------------------------------------------
# A user's own family
# --------------------------------------------------------------------------------------------

def test_user_registered_family(monkeypatch):
    # MuJoCo's forward pass and step, through the shared jits (envs/shared_physics.py), counted.
    traced = {"forward": 0, "step": 0}

    def counted(physics, fn, model, data):
        traced[physics] += 1
        return fn(model, data)

    for physics in traced:
        monkeypatch.setitem(shared_physics._SHARED, physics,
                            jax.jit(functools.partial(counted, physics, getattr(mjx, physics))))
    name = "user_cartpole_cart_mass"
    values = (0.5, 0.7, 0.9, 1.1, 1.3, 1.5, 1.7, 1.9)

    def cart_mass(spec: mujoco.MjSpec, value: float) -> None:
        spec.geom("cart").mass = value

    spec = envs.FamilySpec(name=name, task="CartpoleSwingup", edit=cart_mass, values=values,
                           parameter="mass of the cart", dmc_default=1.0)
    assert name not in envs.names()
    try:
        envs.register(spec)
        assert name in envs.names()
        with pytest.raises(ValueError, match="already registered"):
            envs.register(spec)
        fam = envs.make(name)
        cart = fam.mj_models[0].body("cart").id
        np.testing.assert_allclose([m.body_mass[cart] for m in fam.mj_models], values)
        assert "body_mass" in fam.differing_fields
        np.testing.assert_allclose(np.asarray(fam.model.body_mass)[:, cart], values, rtol=1e-6)
        assert _differing([_model_arrays(m) for m in fam.mj_models]) == _MASS_EDIT
        # The build traced one member's reset through the jitted function that the program's
        # resets batch, so the first reset of the training members (raw keys, as the program's)
        # does not run the task's reset again.
        calls = []
        task_reset = fam._task.reset
        fam._task.reset = lambda key: calls.append(1) or task_reset(key)
        train = fam.split["train"]
        jax.eval_shape(lambda k: fam.reset_members(fam.members_model(train)[0], k, train), jax.random.PRNGKey(0))
        assert calls == []
        # Another family with the same model structure (other values of the same field) traces
        # neither MuJoCo's forward pass (its build's reset) nor its step again.
        heavier = envs.Family(dataclasses.replace(spec, name=name + "_heavier", values=tuple(2 * v for v in values)))
        assert traced == {"forward": 1, "step": 0}
        for f in (fam, heavier):
            jax.eval_shape(f.step, jax.eval_shape(f.reset, jax.random.PRNGKey(0)), jnp.zeros((8, 1)))
        assert traced == {"forward": 1, "step": 1}
    finally:
        families._REGISTRY.pop(name, None)
    assert name not in envs.names()


def test_reset_resets_only_the_envs_whose_episode_ended(cartpole, cartpole_reset):
    # Members 4..7 are one step from the time limit, 0..3 are not. The reset is one branch for the
    # whole batch (taken here because some episode ends) and must leave the others untouched.
    state = cartpole_reset.replace(t=jnp.array([0, 1, 2, 3, 4, 4, 4, 4], jnp.int32))
    action = jnp.full((8, 1), 0.5, jnp.float32)
    plain = jax.jit(lambda s, a: cartpole.step_members(cartpole.model, s, a, auto_reset=False))(state, action)
    auto = cartpole.step(state, action)
    ended = np.arange(8) >= 4
    np.testing.assert_array_equal(np.asarray(plain.truncated), ended)
    np.testing.assert_array_equal(np.asarray(auto.t), np.where(ended, 0, [1, 2, 3, 4, 5, 5, 5, 5]))
    np.testing.assert_array_equal(np.asarray(auto.next_obs), np.asarray(plain.next_obs))
    np.testing.assert_array_equal(np.asarray(auto.reward), np.asarray(plain.reward))
    np.testing.assert_array_equal(np.asarray(auto.obs)[~ended], np.asarray(plain.obs)[~ended])
    np.testing.assert_array_equal(np.asarray(auto.env.data.qpos)[~ended], np.asarray(plain.env.data.qpos)[~ended])
    gap = np.abs(np.asarray(auto.obs) - np.asarray(plain.obs)).max(-1)
    assert np.all(gap[ended] > 1e-3)
    # The fresh episodes start from a reset state of their own member's model.
    np.testing.assert_array_equal(np.asarray(auto.obs), np.asarray(auto.env.obs))
