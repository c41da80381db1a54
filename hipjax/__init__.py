"""hipjax: Hidden-Parameter Block MDPs (Zhang et al., ICLR 2021) in JAX/MJX.

    import hipjax
    result = hipjax.train(hipjax.Config(env="walker_run_v1", algo="sac", steps=20_000, seeds=3))
    result.metrics, result.evaluations, result.run_dir, result.state
"""

import os

# MuJoCo reads MUJOCO_GL when it is imported: its renderer (videos, the render checks) needs a
# headless GL outside a desktop session, and EGL is the one that works here (osmesa also does).
# A value already set is kept; the Makefile exports the same default.
os.environ.setdefault("MUJOCO_GL", "egl")

from hipjax.config import Config, EnvConfig, HiPBMDPConfig, SACConfig, replace
from hipjax.trainer import Result, TrainingDiverged, train

__all__ = ["Config", "EnvConfig", "HiPBMDPConfig", "Result", "SACConfig", "TrainingDiverged", "replace", "train"]
