"""Physics options: Playground's fast solver settings or dm_control's.

Playground's DMC XMLs trade accuracy for speed (2-4 solver iterations, Euler damping off, other
integrators); dm_control runs MuJoCo's defaults. `fidelity="dmc"` restores dm_control's options
from its XMLs (dm_control/suite/*.xml) so the dynamics match the original benchmark.
Measured distances to dm_control are in docs/fidelity.md.

Besides the options, "dmc" also reproduces what dm_control *reports* after a step:

- dm_control's (legacy) `Physics.step` ends with `mj_step1`, so positions, velocities and the
  position/velocity sensors it reads for observation and reward belong to the new state. MJX's
  `step` is forward-then-integrate, so after it `xpos`, `xmat` and the sensors still describe the
  state one substep earlier (Playground reads its observation from there). `after_step` runs
  the same position and velocity stages (`sync`) and recomputes observation and reward; this
  changes no dynamics (the next `mjx.step` recomputes them anyway, warm start untouched).
  Acceleration-stage sensors (touch) stay from the last substep, as in dm_control.
- Playground's walker observation puts the torso's zz orientation where dm_control has the
  torso height; "dmc" restores the height.
"fast" keeps Playground's behaviour unchanged.
"""

from __future__ import annotations

import jax
import mujoco
from mujoco import mjx

FIDELITIES = ("fast", "dmc")

# dm_control's <option> per task (physics timestep, integrator, cone, iterations, flags) and
# any geometry Playground changed for speed.
_DMC_OPTIONS = {
    "Walker": dict(timestep=0.0025),
    "Cheetah": dict(timestep=0.01),
    "Cartpole": dict(timestep=0.01, integrator=mujoco.mjtIntegrator.mjINT_RK4,
                     disable=(mujoco.mjtDisableBit.mjDSBL_CONTACT,)),
    "Finger": dict(timestep=0.01, cone=mujoco.mjtCone.mjCONE_ELLIPTIC, iterations=200,
                   disable=(mujoco.mjtDisableBit.mjDSBL_GRAVITY,),
                   colliding_geoms=("proximal_decoration", "spinner_decoration")),
}


def _dmc_options(task: str) -> dict:
    for prefix, options in _DMC_OPTIONS.items():
        if task.startswith(prefix):
            return options
    raise ValueError(f"no dm_control physics options known for task {task!r}; use fidelity='fast'")


def sim_dt(task: str, fidelity: str, playground_sim_dt: float) -> float:
    check(fidelity)
    return playground_sim_dt if fidelity == "fast" else _dmc_options(task)["timestep"]


def check(fidelity: str) -> None:
    if fidelity not in FIDELITIES:
        raise ValueError(f"fidelity must be one of {FIDELITIES}, got {fidelity!r}")


def apply(spec: mujoco.MjSpec, task: str, fidelity: str) -> None:
    """Sets `spec`'s physics options for `fidelity` ("fast" keeps Playground's XML)."""
    check(fidelity)
    if fidelity == "fast":
        return
    options = _dmc_options(task)
    default = mujoco.MjSpec().option
    opt = spec.option
    opt.timestep = options["timestep"]
    opt.integrator = options.get("integrator", default.integrator)
    opt.cone = options.get("cone", default.cone)
    opt.iterations = options.get("iterations", default.iterations)
    opt.ls_iterations = options.get("ls_iterations", default.ls_iterations)
    opt.disableflags = 0
    for bit in options.get("disable", ()):
        opt.disableflags |= int(bit)
    for name in options.get("colliding_geoms", ()):
        geom = spec.geom(name)
        geom.contype, geom.conaffinity = 1, 1


# -- what dm_control reports after a step (fidelity="dmc" only) ---------------------------------

# Jitted once per process, so families with one model structure share its trace (as the task's
# own step and forward pass, envs/shared_physics.py).
@jax.jit
def sync(model: mjx.Model, data: mjx.Data) -> mjx.Data:
    """MJX's equivalent of `mj_step1`: position and velocity stages plus their sensors."""
    data = mjx.fwd_position(model, data)
    data = mjx.sensor_pos(model, data)
    data = mjx.fwd_velocity(model, data)
    return mjx.sensor_vel(model, data)


def _walker_height(task_env, data, obs):
    # dm_control: [orientations (xx, xz of bodies 1..), torso height z, qvel]; Playground put
    # the torso's xmat zz where the height goes.
    index = 2 * (task_env.mj_model.nbody - 1)
    return obs.at[index].set(data.xpos[task_env.mj_model.body("torso").id, 2])


_DMC_OBSERVATION_FIXES = {"Walker": _walker_height}


def _dmc_observation(task: str, task_env, data, obs):
    for prefix, fix in _DMC_OBSERVATION_FIXES.items():
        if task.startswith(prefix):
            return fix(task_env, data, obs)
    return obs


def after_reset(task: str, fidelity: str, task_env, env):
    """The Playground reset state `env` as dm_control would observe it (no-op for "fast")."""
    if fidelity == "fast":
        return env
    return env.replace(obs=_dmc_observation(task, task_env, env.data, env.obs))


def after_step(task: str, fidelity: str, task_env, env, action):
    """The Playground state `env` after `task_env.step(..., action)`, with data, observation and
    reward as dm_control reports them (no-op for "fast"). `task_env` holds the member's model."""
    if fidelity == "fast":
        return env
    data = sync(task_env.mjx_model, env.data)
    reward = task_env._get_reward(data, action, env.info, env.metrics)
    obs = _dmc_observation(task, task_env, data, task_env._get_obs(data, env.info))
    return env.replace(data=data, obs=obs, reward=reward)
