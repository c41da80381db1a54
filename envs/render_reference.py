"""hipjax's frames against MuJoCo's own renderer (`mujoco.Renderer`, C MuJoCo through OpenGL,
headless with MUJOCO_GL=egl or osmesa) on the same physical states.

    rows = compare(family, size=64)   # members A and H, after random controls

Per member: the share of pixels where both see the same geom (or both the sky), the depth
error on pixels where they agree on a geom, and the mean colour error in 8-bit levels.
"""

from __future__ import annotations

import dataclasses

import jax
import mujoco
import numpy as np
from mujoco import mjx

from envs import render


@dataclasses.dataclass
class Comparison:
    member: str
    agreement: float          # same geom (or both sky) per pixel
    depth_max: float          # metres, on pixels that agree on a geom
    depth_mean: float
    colour_mean: float        # mean |difference| over pixels and channels, 8-bit levels
    reference: np.ndarray     # MuJoCo's rgb frame
    frame: np.ndarray         # hipjax's rgb frame


def reference_frames(mj_model, qpos, *, height: int, width: int, camera: int = 0):
    """MuJoCo's rgb, depth and geom id (-1: nothing) for the model at qpos."""
    data = mujoco.MjData(mj_model)
    data.qpos[:] = qpos
    mujoco.mj_forward(mj_model, data)
    with mujoco.Renderer(mj_model, height, width) as renderer:
        renderer.update_scene(data, camera=camera)
        rgb = renderer.render().copy()
        renderer.enable_depth_rendering()
        renderer.update_scene(data, camera=camera)
        depth = renderer.render().copy()
        renderer.disable_depth_rendering()
        renderer.enable_segmentation_rendering()
        renderer.update_scene(data, camera=camera)
        seg = renderer.render().copy()
    geom = np.where(seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM), seg[..., 0], -1)
    return rgb, depth, geom


def random_state(mj_model, seed: int, steps: int = 20) -> mujoco.MjData:
    """A state after `steps` uniformly random controls from the model's reset (C MuJoCo)."""
    rng = np.random.default_rng(seed)
    data = mujoco.MjData(mj_model)
    mujoco.mj_resetData(mj_model, data)
    low, high = mj_model.actuator_ctrlrange.T
    for _ in range(steps):
        data.ctrl[:] = rng.uniform(low, high)
        mujoco.mj_step(mj_model, data)
    mujoco.mj_forward(mj_model, data)
    return data


def compare(family, *, size: int, members=("A", "H"), camera: int = 0, seed: int = 0, steps: int = 20):
    """hipjax's frame (the family's member model, drawn inside jit) and MuJoCo's on the same
    states, per member."""
    same = family.render_spec is not None and family.image_size == size and family.camera == camera
    spec = family.render_spec if same else render.RenderSpec.of(
        family.mj_models[0], height=size, width=size, camera=camera)
    draw = jax.jit(lambda m, d: render.render(spec, m, d))
    rows = []
    for member in members:
        i = family.member_index(member)
        mj_model = family.mj_models[i]
        model = family.member_model(i)
        data = random_state(mj_model, seed + i, steps)
        frame = draw(model, mjx.put_data(mj_model, data, impl="jax"))
        rgb, depth, geom = reference_frames(mj_model, data.qpos, height=size, width=size, camera=camera)
        ours_geom, ours_depth = np.asarray(frame.geom), np.asarray(frame.depth)
        agree = ours_geom == geom
        both = agree & (geom >= 0)
        depth_err = np.abs(ours_depth - depth)[both]
        rows.append(Comparison(
            member=family.members[i], agreement=float(agree.mean()),
            depth_max=float(depth_err.max()) if depth_err.size else 0.0,
            depth_mean=float(depth_err.mean()) if depth_err.size else 0.0,
            colour_mean=float(np.abs(np.asarray(frame.rgb, np.float64) - rgb).mean()),
            reference=rgb, frame=np.asarray(frame.rgb)))
    return rows


def side_by_side(rows, scale: int = 1) -> np.ndarray:
    """MuJoCo's frame | hipjax's frame, one row per member, uint8 [H * n, 2 W, 3]."""
    panel = np.concatenate([np.concatenate([r.reference, r.frame], 1) for r in rows], 0)
    return np.repeat(np.repeat(panel, scale, 0), scale, 1)

