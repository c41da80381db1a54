"""A family: eight compiled MuJoCo models stacked into one batched mjx.Model, stepped as one.

The Playground task supplies reset, observation and reward; its model attribute is swapped for
each member's inside a vmap (Playground's domain-randomisation pattern), so all members run in
one compiled function.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import warnings
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx

from envs import families, render, shared_physics, wrappers
from envs import fidelity as fidelity_lib

# mjx.Data's derived fields (by path below `data`; a prefix names a group) that a step does not
# read from its input: it writes them from the simulation state (qpos, qvel, act, ctrl,
# qacc_warmstart, ...) before any read (tendons, transmissions, inertias and the mass matrix,
# contacts and constraint rows, the velocity, actuation and acceleration stages, the solver's
# forces), or never touches them (qfrc_inverse; qfrc_constraint in a model without constraint
# rows, where every reset and step leaves it zero). An auto-reset takes them from the ended
# episode's last step instead of the fresh reset's forward pass, so XLA drops the work only they
# needed (on cartpole and walker, the reset's collision, constraint rows and solver). The state,
# the sensors and the kinematics that the observation and the renderer read are the fresh reset's.
# `_impl.` is MJX's JAX-backend data (`DataJAX`), derived only in this MJX version;
# tests/test_envs.py pins its field names and poisons all of these fields to check that the next
# steps are unchanged, bit for bit.
NOT_READ_BY_A_STEP = (
    "ten_length", "actuator_length", "cdof", "cvel", "cdof_dot", "qfrc_bias", "qfrc_gravcomp", "qfrc_fluid",
    "qfrc_passive", "qfrc_actuator", "actuator_force", "act_dot", "qfrc_smooth", "qacc_smooth", "qacc",
    "qfrc_constraint", "qfrc_inverse", "_impl.",
)


def not_read_by_a_step(key_path) -> bool:
    """Whether the mjx.Data leaf at `key_path` (relative to the Data) is in `NOT_READ_BY_A_STEP`."""
    path = jax.tree_util.keystr(key_path, simple=True, separator=".")
    return any(path == field or (field.endswith(".") and path.startswith(field)) for field in NOT_READ_BY_A_STEP)


def with_unread_fields_of(fresh: mjx.Data, stepped: mjx.Data) -> mjx.Data:
    """`fresh` with the fields a step does not read (`NOT_READ_BY_A_STEP`) taken from `stepped`."""
    return jax.tree_util.tree_map_with_path(lambda p, f, s: s if not_read_by_a_step(p) else f, fresh, stepped)


# What the agent sees: the task's state vector, camera frames (uint8 [H, W, 3 * frame_stack],
# the newest frame last), or both as {"pixels": ..., "state": ...}.
OBSERVATIONS = ("state", "pixels", "pixels+state")


@struct.dataclass
class FamilyState:
    """Leaves are [M, ...] or [M, E, ...] (M members, E envs per member).

    obs: what the agent sees now (after auto-reset: the first observation of the new episode);
    an array, or {"pixels", "state"} for obs="pixels+state".
    next_obs: the observation that ended the last transition, before any reset; store this.
    reward: summed over the action repeat. terminated: the physics failed (NaN), do not
    bootstrap. truncated: the time limit, bootstrap. t: agent steps into the episode.
    """

    env: Any
    obs: Any
    next_obs: Any
    reward: jax.Array
    terminated: jax.Array
    truncated: jax.Array
    t: jax.Array
    key: jax.Array
    member: jax.Array


def _load_task(task: str, fidelity: str):
    from mujoco_playground import registry  # heavy import, kept out of `import envs`

    base = registry.dm_control_suite.get_default_config(task)
    sim_dt = fidelity_lib.sim_dt(task, fidelity, float(base.sim_dt))
    # impl="jax": Playground's default "warp" is 10-100x slower on CPU.
    env = registry.load(task, config_overrides={"impl": "jax", "sim_dt": sim_dt})
    return env.unwrapped


def _model_edits_in_code(env) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """What the Playground task changes on its compiled model beyond the XML (e.g. FingerSpin's
    hinge damping, as dm_control's task does at episode start), as (field, indices, values)."""
    plain = mujoco.MjSpec.from_file(env.xml_path).compile()
    edits = []
    for field in dir(plain):
        a, b = getattr(plain, field, None), getattr(env.mj_model, field, None)
        if not isinstance(a, np.ndarray) or not isinstance(b, np.ndarray) or a.shape != b.shape:
            continue
        # array_equal first: isclose on every field (textures are megabytes) took 4 s a family.
        if a.dtype.kind not in "fiu" or np.array_equal(a, b):
            continue
        differ = np.flatnonzero(~np.isclose(a, b, equal_nan=True).reshape(-1))
        if differ.size:
            edits.append((field, differ, b.reshape(-1)[differ]))
    return edits


def stack_models(models: list[mjx.Model]) -> tuple[mjx.Model, Any, tuple[str, ...]]:
    """Stacks the leaves that differ across members under model 0's tree structure.

    Returns the batched model, its vmap in_axes (0 where a field differs, None elsewhere) and
    the names of the fields that differ. A plain tree.map(stack) fails because static NumPy
    metadata (e.g. geom_rbound_hfield) differs between members after geometry edits.
    """
    flat0, treedef = jax.tree_util.tree_flatten_with_path(models[0])
    others = [jax.tree_util.tree_leaves(m) for m in models[1:]]
    leaves, axes, differing = [], [], []
    for i, (path, leaf0) in enumerate(flat0):
        column = [leaf0] + [o[i] for o in others]
        if all(np.array_equal(np.asarray(leaf0), np.asarray(c)) for c in column[1:]):
            leaves.append(leaf0)
            axes.append(None)
        else:
            leaves.append(jnp.stack(column))
            axes.append(0)
            differing.append(jax.tree_util.keystr(path).split(".")[-1].strip("[]'\""))
    treedef = jax.tree_util.tree_structure(models[0])
    return (jax.tree_util.tree_unflatten(treedef, leaves),
            jax.tree_util.tree_unflatten(treedef, axes), tuple(sorted(set(differing))))


def static_differences(models: list[mjx.Model]) -> tuple[str, ...]:
    """Static NumPy fields of the mjx.Model (tree metadata, not leaves) that differ across
    members. MJX needs them static, so the stacked model carries member 0's values."""
    names = []
    for name in type(models[0]).__dataclass_fields__:
        values = [getattr(m, name) for m in models]
        if isinstance(values[0], np.ndarray) and not all(np.array_equal(values[0], v) for v in values[1:]):
            names.append(name)
    return tuple(names)


def _as_arrays(env):
    """Playground states may hold Python scalars as leaves (CheetahRun's metrics and info do);
    every leaf becomes an array, so the reset and step states have one structure and every tree
    operation on them (selects, stacking, the replay) sees arrays with a dtype and a shape."""
    return jax.tree.map(jnp.asarray, env)


# Static differences that do not change these models' simulation: height-field bounding radii
# (no family here has a height field; checked at build).
_INERT_STATIC_FIELDS = ("geom_rbound_hfield",)


class Family:
    """Eight members of one DMC task, reset and stepped together (see `envs.make`)."""

    def __init__(self, spec: families.FamilySpec, *, fidelity: str = "fast", action_repeat: int = 1,
                 episode_length: int | None = None, sticky_p: float = 0.0,
                 envs_per_member: int | None = None, auto_reset: bool = True, obs: str = "state",
                 image_size: int = 64, camera: int = 0, frame_stack: int = 3):
        fidelity_lib.check(fidelity)
        if obs not in OBSERVATIONS:
            raise ValueError(f"unknown obs {obs!r}; choose one of {', '.join(OBSERVATIONS)}")
        if not isinstance(image_size, int) or image_size < 8:
            raise ValueError(f"image_size must be an integer >= 8 pixels, got {image_size!r} (the paper uses 84)")
        if not isinstance(frame_stack, int) or frame_stack < 1:
            raise ValueError(f"frame_stack must be an integer >= 1, got {frame_stack!r} (the paper stacks 3)")
        if not isinstance(action_repeat, int) or action_repeat < 1:
            raise ValueError(f"action_repeat must be an integer >= 1, got {action_repeat!r}")
        if not 0.0 <= sticky_p <= 1.0:
            raise ValueError(f"sticky_p is a probability and must lie in [0, 1], got {sticky_p!r}")
        if envs_per_member is not None and envs_per_member < 1:
            raise ValueError(f"envs_per_member must be >= 1 or None, got {envs_per_member!r}")
        self.spec = spec
        self.name = spec.name
        self.fidelity = fidelity
        self.action_repeat = action_repeat
        self.sticky_p = float(sticky_p)
        self.envs_per_member = envs_per_member
        self.auto_reset = auto_reset
        self.obs = obs
        self.image_size, self.camera, self.frame_stack = image_size, camera, frame_stack
        self.members = families.MEMBERS
        self.values = tuple(float(v) for v in spec.values)
        self.split = {k: tuple(v) for k, v in spec.split.items()}

        self._task = _load_task(spec.task, fidelity)
        task_steps = int(self._task._config.episode_length)
        if episode_length is None:
            episode_length = math.ceil(task_steps / action_repeat)
        if episode_length < 1:
            raise ValueError(f"episode_length must be >= 1 agent step, got {episode_length!r}")
        self.episode_length = int(episode_length)

        code_edits = _model_edits_in_code(self._task)
        self.mj_models = []
        for value in self.values:
            mj_model = self._member_spec(value).compile()
            for field, idx, vals in code_edits:
                if field != "opt_timestep":
                    getattr(mj_model, field).reshape(-1)[idx] = vals
            mj_model.opt.timestep = self._task.sim_dt
            self.mj_models.append(mj_model)
        if not 0 <= camera < self.mj_models[0].ncam:
            raise ValueError(f"camera {camera} does not exist: {spec.task} has {self.mj_models[0].ncam} camera(s), "
                             f"0..{self.mj_models[0].ncam - 1}")
        # Reset reads sizes and joint ranges from the CPU model; identical across members.
        self._task._mj_model = self.mj_models[0]
        # On this process's own device: MJX's default, jax.devices()[0], belongs to process 0 in a
        # multi-host run.
        models = [mjx.put_model(m, impl="jax", device=jax.local_devices()[0]) for m in self.mj_models]
        # The task's own mjx model, for whatever it traces outside `_with_model`, must agree with
        # that CPU model (contact counts, e.g. with fidelity="dmc").
        self._task._mjx_model = models[0]
        self.model, self.model_axes, self.differing_fields = stack_models(models)
        # Member differences MJX cannot batch: the simulation uses member 0's values for them.
        self.unbatched_fields = tuple(
            f for f in static_differences(models)
            if not (f in _INERT_STATIC_FIELDS and self.mj_models[0].nhfield == 0))
        if self.unbatched_fields:
            warnings.warn(
                f"{spec.name}: members differ only in the static mjx.Model field(s) "
                f"{', '.join(self.unbatched_fields)}, which MJX keeps static; the batched step uses "
                "member A's values, so these members simulate alike in MJX (see the family's notes)",
                stacklevel=3)
        self.action_size = int(self._task.action_size)
        self.render_spec = None if obs == "state" else self._render_spec()
        self.reset = jax.jit(self._reset)
        self.step = jax.jit(self._step)
        # One env's reset and step as jitted functions: JAX traces each once per input shape and
        # reuses the jaxpr wherever the family is stepped (the training chunk, its auto-reset, the
        # evaluations), so a program traces MJX's large step a few times instead of many. XLA
        # inlines the calls (a few simplifications may differ from the inline trace's, as measured
        # for the shared physics jits: envs/shared_physics.py).
        self._reset_one_traced = jax.jit(self._reset_one)
        self._step_one_traced = jax.jit(self._step_one)
        # Their batched forms, jitted too (`_vmapped`): batching MJX's jaxpr under a vmap costs
        # about as much as tracing it, so each batch shape is batched once per family (the
        # training members' steps of the init, the chunk and its resets, the 8 members' of the
        # evaluations) rather than at every call.
        self._batched = {}
        # The observation's shape from one member's reset, traced through the jitted function: the
        # family's first reset reuses this trace (seconds for MJX's forward pass) instead of
        # tracing the task's reset a second time.
        first = jax.eval_shape(self._reset_one_traced, self._one_member_abstract(), jax.random.PRNGKey(0),
                               jnp.int32(0))
        state_obs = first.env.obs
        state_spec = jax.ShapeDtypeStruct((int(np.prod(state_obs.shape)),), state_obs.dtype)
        pixel_spec = jax.ShapeDtypeStruct((image_size, image_size, 3 * frame_stack), jnp.uint8)
        # One member's observation, as shapes and dtypes (what replay storage and encoders follow).
        self.obs_spec = {"state": state_spec, "pixels": pixel_spec,
                         "pixels+state": {"pixels": pixel_spec, "state": state_spec}}[obs]
        # The state vector's length (None for pixels only, so no state-sized layer is built on frames).
        self.obs_size = state_spec.shape[0] if obs == "state" else None
        self.n_substeps = int(self._task.n_substeps) * action_repeat
        self.control_dt = float(self._task.dt) * action_repeat

    # -- building -----------------------------------------------------------------------------
    def _member_spec(self, value: float) -> mujoco.MjSpec:
        spec = mujoco.MjSpec.from_file(self._task.xml_path)
        self.spec.edit(spec, float(value))
        fidelity_lib.apply(spec, self.spec.task, self.fidelity)
        return spec

    def _render_spec(self) -> render.RenderSpec:
        """The camera's spec, shared by the members: what differs between them (geom sizes and
        colours) is read from each member's model when a frame is drawn."""
        specs = [render.RenderSpec.of(m, height=self.image_size, width=self.image_size, camera=self.camera)
                 for m in self.mj_models]
        first = specs[0]
        for member, spec in zip(self.members[1:], specs[1:]):
            if not np.array_equal(spec.geoms, first.geoms):
                raise ValueError(f"{self.name}: member {member} draws other geoms than member A; the "
                                 "renderer needs one set of visible geoms for the family")
        skies = [s.sky_fixed for s in specs]
        if any(s is None for s in skies) or not all(np.allclose(s, skies[0], atol=1e-6) for s in skies):
            # The camera's orientation differs between members: look the sky up per frame.
            first = dataclasses.replace(first, sky_fixed=None)
        return first

    def member_index(self, member: str | int) -> int:
        if isinstance(member, (int, np.integer)):
            if not 0 <= member < len(self.members):
                raise ValueError(f"member index must lie in 0..{len(self.members) - 1}, got {member}")
            return int(member)
        if member not in self.members:
            raise ValueError(f"unknown member {member!r}; members are {self.members}")
        return self.members.index(member)

    def member_xml(self, member: str | int) -> str:
        """The member's model as self-contained XML (for MuJoCo's viewer or dm_control).

        The Playground task's edits in code (FingerSpin's hinge damping) are not in the XML;
        dm_control's task applies the same ones at episode start."""
        return self._member_spec(self.values[self.member_index(member)]).to_xml()

    # -- one member, one env ------------------------------------------------------------------
    @contextlib.contextmanager
    def _with_model(self, model):
        old = self._task._mjx_model
        self._task._mjx_model = model
        try:
            with shared_physics.routed():
                yield self._task
        finally:
            self._task._mjx_model = old

    def _reset_one(self, model, key, member):
        key, task_key = jax.random.split(key)
        with self._with_model(model) as task:
            env = task.reset(task_key)
            env = fidelity_lib.after_reset(self.spec.task, self.fidelity, task, env)
        env = _as_arrays(env)
        zero = jnp.zeros((), jnp.float32)
        obs = self._first_observation(model, env)
        return FamilyState(env=env, obs=obs, next_obs=obs, reward=zero,
                           terminated=jnp.zeros((), bool), truncated=jnp.zeros((), bool),
                           t=jnp.zeros((), jnp.int32), key=key, member=member)

    def _step_one(self, model, state: FamilyState, action):
        def physics_step(env, a):
            with self._with_model(model) as task:
                stepped = task.step(env, a)
                return _as_arrays(fidelity_lib.after_step(self.spec.task, self.fidelity, task, stepped, a))

        env, reward, failed = wrappers.repeat_action(physics_step, state.env, action, self.action_repeat)
        key, sticky_key = jax.random.split(state.key)
        # Only the repeat's last frame is drawn; sticky observations repeat the last frame seen.
        seen = wrappers.sticky_observation(sticky_key, self._newest(model, env, failed),
                                           self._last_seen(state.obs), self.sticky_p)
        seen = self._push(state.obs, seen)
        terminated, truncated, t = wrappers.time_limit(failed, state.t, self.episode_length)
        return FamilyState(env=env, obs=seen, next_obs=seen, reward=reward, terminated=terminated,
                           truncated=truncated, t=t, key=key, member=state.member)

    # -- observations ---------------------------------------------------------------------
    def frame(self, model, env) -> jax.Array:
        """The camera frame of one env, uint8 [H, W, 3]."""
        return render.render(self.render_spec, model, env.data).rgb

    def _first_observation(self, model, env):
        if self.obs == "state":
            return env.obs
        # A new episode's stack is its first frame repeated, as frame-stack wrappers do.
        pixels = jnp.tile(self.frame(model, env), (1, 1, self.frame_stack))
        return pixels if self.obs == "pixels" else {"pixels": pixels, "state": env.obs}

    def _newest(self, model, env, failed):
        """What the last step shows, before stacking: the state, the frame, or both."""
        if self.obs == "state":
            return env.obs
        frame = jnp.where(failed, jnp.zeros((), jnp.uint8), self.frame(model, env))
        return frame if self.obs == "pixels" else {"pixels": frame, "state": env.obs}

    def _last_seen(self, obs):
        if self.obs == "state":
            return obs
        last = lambda pixels: pixels[..., -3:]
        return last(obs) if self.obs == "pixels" else {"pixels": last(obs["pixels"]), "state": obs["state"]}

    def _push(self, obs, seen):
        if self.obs == "state":
            return seen
        push = lambda stack, frame: jnp.concatenate([stack[..., 3:], frame], -1)
        if self.obs == "pixels":
            return push(obs, seen)
        return {"pixels": push(obs["pixels"], seen["pixels"]), "state": seen["state"]}

    def _reset_if_done_one(self, model, state: FamilyState):
        key, reset_key = jax.random.split(state.key)
        fresh = self._reset_one_traced(model, reset_key, state.member)
        fresh = fresh.replace(env=fresh.env.replace(data=with_unread_fields_of(fresh.env.data, state.env.data)))
        return wrappers.auto_reset(state.replace(key=key), fresh, state.terminated | state.truncated)

    # -- the batch ----------------------------------------------------------------------------
    def _vmapped(self, fn, nested: bool, batched_args: int = 2):
        """fn over the members' axis (and, nested, each member's envs), jitted once per family."""
        cache_key = (fn, nested, batched_args)
        if cache_key not in self._batched:
            inner = jax.vmap(fn, in_axes=(None,) + (0,) * batched_args) if nested else fn
            self._batched[cache_key] = jax.jit(jax.vmap(inner, in_axes=(self.model_axes,) + (0,) * batched_args))
        return self._batched[cache_key]

    def _one_member_abstract(self) -> mjx.Model:
        """One member's model as the batched functions' inner calls see it: the batched fields as
        shapes and dtypes without the members' axis, the shared ones as they are."""
        strip = lambda leaf, axis: leaf if axis is None else jax.ShapeDtypeStruct(leaf.shape[1:], leaf.dtype)
        return jax.tree.map(strip, self.model, self.model_axes, is_leaf=lambda x: x is None)

    def _take(self, index):
        take = lambda leaf, axis: leaf if axis is None else leaf[index]
        return jax.tree.map(take, self.model, self.model_axes, is_leaf=lambda x: x is None)

    def members_model(self, members) -> tuple[mjx.Model, Any]:
        """The batched model of a subset of members (e.g. the training members), with in_axes."""
        return self._take(np.asarray([self.member_index(m) for m in members])), self.model_axes

    def member_model(self, member) -> mjx.Model:
        """One member's model, unbatched (as `put_model` of its MjModel, with member A's static fields)."""
        return self._take(self.member_index(member))

    def reset_members(self, model, key: jax.Array, members, envs_per_member: int | None = None, *,
                      derived: bool = True) -> FamilyState:
        """Resets the given members (ids, in the order of `model`'s leading axis).

        derived=False: the fields a step does not read (`NOT_READ_BY_A_STEP`: contacts,
        constraint rows, forces, accelerations) are zeros until the first step, and a jitted
        caller's XLA leaves out their computation (the collision and constraint solve). For a state
        that is stepped before anything reads it, such as the training program's first."""
        members = jnp.asarray(members, jnp.int32)
        shape = members.shape if envs_per_member is None else members.shape + (envs_per_member,)
        keys = jax.random.split(key, math.prod(shape)).reshape(shape + key.shape)
        member = jnp.broadcast_to(members.reshape(members.shape + (1,) * (len(shape) - 1)), shape)
        state = self._vmapped(self._reset_one_traced, envs_per_member is not None)(model, keys, member)
        if derived:
            return state
        data = with_unread_fields_of(state.env.data, jax.tree.map(jnp.zeros_like, state.env.data))
        return state.replace(env=state.env.replace(data=data))

    def step_members(self, model, state: FamilyState, action: jax.Array, *,
                     auto_reset: bool | None = None) -> FamilyState:
        """Steps a state made by `reset_members` with the same model; action [members, (E,) A].
        `auto_reset` (default: the family's) continues ended episodes from a fresh reset."""
        expected = tuple(state.t.shape) + (self.action_size,)
        if tuple(action.shape) != expected:
            raise ValueError(
                f"{self.name}: action must have shape {expected} ([members, "
                f"{'envs_per_member, ' if state.t.ndim > 1 else ''}action_size]), got {tuple(action.shape)}"
            )
        step = self._vmapped(self._step_one_traced, state.t.ndim > 1)
        stepped = step(model, state, action.astype(jnp.float32))
        if not (self.auto_reset if auto_reset is None else auto_reset):
            return stepped
        return self.reset_ended(model, stepped)

    def reset_ended(self, model, state: FamilyState, *, seed_axis: bool = False) -> FamilyState:
        """`reset_done` in one `lax.cond` for the whole batch, taken only when some episode ended:
        a reset costs ~15% of a walker control step and is needed only every episode_length-th
        step. Under an outer vmap the cond would become a select that resets every step, so a
        caller with seeds (the training program) steps with auto_reset=False inside its vmap and
        calls this outside it on leaves [S, ...] with `seed_axis=True`."""
        reset = lambda s: self.reset_done(model, s)
        return jax.lax.cond(jnp.any(state.terminated | state.truncated),
                            jax.vmap(reset) if seed_axis else reset, lambda s: s, state)

    def reset_done(self, model, state: FamilyState) -> FamilyState:
        """Envs whose episode ended (terminated or truncated) continue from a fresh reset; the
        transition's reward, flags and `next_obs` are kept so it can still be stored. The fresh
        episode's derived fields that a step does not read (`NOT_READ_BY_A_STEP`: contacts,
        constraint rows, forces, accelerations) hold the ended episode's values until its first
        step; `reset_members` computes them all unless `derived=False`."""
        reset = self._vmapped(self._reset_if_done_one, state.t.ndim > 1, batched_args=1)
        return reset(model, state)

    def _reset(self, key: jax.Array) -> FamilyState:
        return self.reset_members(self.model, key, np.arange(len(self.members)), self.envs_per_member)

    def _step(self, state: FamilyState, action: jax.Array) -> FamilyState:
        return self.step_members(self.model, state, action)

    def __repr__(self):
        return (f"Family({self.name!r}, fidelity={self.fidelity!r}, members={self.members}, "
                f"values={self.values}, action_repeat={self.action_repeat}, "
                f"episode_length={self.episode_length}, sticky_p={self.sticky_p}, obs={self.obs!r}"
                + (f", image_size={self.image_size}, camera={self.camera}, frame_stack={self.frame_stack})"
                   if self.obs != "state" else ")"))
