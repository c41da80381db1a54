"""Physics options: Playground's fast solver settings or dm_control's.

Playground's DMC XMLs trade accuracy for speed (2-4 solver iterations, Euler damping off, other
integrators); dm_control runs MuJoCo's defaults. `fidelity="dmc"` restores dm_control's options
from its XMLs (dm_control/suite/*.xml) so the dynamics match the original benchmark.
Measured distances to dm_control are in docs/fidelity.md.
"""

from __future__ import annotations

import mujoco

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
