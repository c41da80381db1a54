"""Videos of a run's policy: deterministic evaluation episodes from the latest checkpoint,
one panel per member, drawn by MuJoCo's renderer (`mujoco.Renderer`, 256x256 by default).

    python -m hipjax video RUN_DIR [--member H] [--episodes 1] [--agent_view]

The episodes run on MJX exactly as the evaluation runs them (the program's own family and
policy, zero-shot θ for held-out members); MuJoCo then draws each recorded qpos. With
`agent_view` each panel also shows hipjax's own frame at the family's camera and the pixel
size the agent would see (84x84 unless the run says otherwise).
"""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from hipjax import checkpoint, sweep
from hipjax.config import ConfigError

AGENT_VIEW_SIZE = 84


def _members(family, members) -> list[int]:
    if not members:
        return list(range(len(family.members)))
    try:
        return [family.member_index(m.strip()) for m in members]
    except ValueError as err:
        raise ConfigError(f"--member: {err}") from err


def _restore_agents(run_dir: str, program=None):
    """(program, state, step) of the run's latest checkpoint; `program`, if given, is one built
    from a config the checkpoint's is compatible with (the run's own is built otherwise)."""
    from hipjax import trainer

    if not os.path.isdir(run_dir):
        raise ConfigError(f"{run_dir} is not a run directory; point at the --out of a training run")
    if not trainer.has_checkpoint(run_dir):
        raise ConfigError(f"{run_dir} holds no checkpoint yet; a video needs one (training writes one every "
                          "--checkpoint_every loop steps and at the end)")
    mgr = checkpoint.manager(run_dir)
    config = checkpoint.saved_config(mgr)
    if program is None:
        program = trainer.build(config)
    else:
        config = program.config
    abstract = program.abstract_init(jax.random.PRNGKey(config.seed))
    state = checkpoint.restore(mgr, abstract, config)
    # Zero-size leaves are not stored; they come back as shapes.
    state = jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype) if isinstance(x, jax.ShapeDtypeStruct) else x, state)
    return program, state, int(mgr.latest_step())


def record_episodes(program, agent, members: list[int], episodes: int, key, agent_view: int | None = None,
                    hyper=None):
    """qpos [T + 1, N, nq] of N = members x episodes deterministic episodes (member-major), their
    returns [N], and with `agent_view` hipjax's frames [T + 1, N, S, S, 3] at that size."""
    from envs import render

    family, algo = program.family, program.algo_for(hyper)
    ids = np.repeat(np.asarray(members), episodes)
    model, _ = family.members_model(ids)
    spec = None if agent_view is None else render.RenderSpec.of(
        family.mj_models[0], height=agent_view, width=agent_view, camera=family.camera)
    frame = jax.vmap(lambda m, env: render.render(spec, m, env.data).rgb,
                     in_axes=(family.model_axes, 0))

    def run(key):
        k_reset, k_act = jax.random.split(key)
        state = family.reset_members(model, k_reset, ids)
        acting = algo.init_acting(agent, state.member, jax.random.fold_in(k_reset, 1))

        def body(carry, k):
            state, total, alive = carry
            action = algo.act(agent, state.obs, state.member, k, True, acting)
            state = family.step_members(model, state, action, auto_reset=False)
            total = total + jnp.where(alive, state.reward, 0.0)
            alive = alive & ~(state.terminated | state.truncated)
            seen = frame(model, state.env) if spec is not None else None
            return (state, total, alive), (state.env.data.qpos, seen)

        zeros = jnp.zeros(state.t.shape, jnp.float32)
        (_, total, _), (qpos, frames) = jax.lax.scan(
            body, (state, zeros, jnp.ones(state.t.shape, bool)), jax.random.split(k_act, family.episode_length))
        qpos = jnp.concatenate([state.env.data.qpos[None], qpos])
        if spec is not None:
            frames = jnp.concatenate([frame(model, state.env)[None], frames])
        return qpos, total, frames

    qpos, total, frames = jax.jit(run)(key)
    return np.asarray(qpos), np.asarray(total), None if frames is None else np.asarray(frames)


def _mujoco_frames(mj_model, qpos: np.ndarray, size: int, camera: int) -> np.ndarray:
    """MuJoCo's frames of one member's qpos sequence [T, nq] -> uint8 [T, size, size, 3]."""
    data = mujoco.MjData(mj_model)
    out = np.empty((len(qpos), size, size, 3), np.uint8)
    with mujoco.Renderer(mj_model, size, size) as renderer:
        for t, q in enumerate(qpos):
            data.qpos[:] = q
            mujoco.mj_forward(mj_model, data)
            renderer.update_scene(data, camera=camera)
            out[t] = renderer.render()
    return out


def _label(panel: np.ndarray, text: str) -> np.ndarray:
    from PIL import Image, ImageDraw

    image = Image.fromarray(panel)
    draw = ImageDraw.Draw(image)
    draw.rectangle([0, 0, 7 * len(text) + 6, 14], fill=(0, 0, 0))
    draw.text((3, 1), text, fill=(255, 255, 255))
    return np.asarray(image)


def _grid(panels: list[np.ndarray], columns: int) -> np.ndarray:
    """Panels [T, H, W, 3] side by side in rows of `columns` (blank where a row runs short)."""
    rows = []
    for start in range(0, len(panels), columns):
        row = panels[start:start + columns]
        row = row + [np.zeros_like(panels[0])] * (columns - len(row)) if len(panels) > columns else row
        rows.append(np.concatenate(row, axis=2))
    return np.concatenate(rows, axis=1)


def write(frames: np.ndarray, path: str, fps: float) -> str:
    """uint8 [T, H, W, 3] as MP4 (ffmpeg through imageio) or GIF (Pillow), by the extension."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    if path.endswith(".gif"):
        from PIL import Image

        images = [Image.fromarray(f) for f in frames]
        images[0].save(path, save_all=True, append_images=images[1:], duration=round(1000 / fps), loop=0)
        return path
    import imageio.v2 as imageio

    # H.264 needs even sides; the panels are, but pad to be safe.
    pad = [(0, 0), (0, frames.shape[1] % 2), (0, frames.shape[2] % 2), (0, 0)]
    imageio.mimwrite(path, np.pad(frames, pad), fps=fps, codec="libx264", quality=8, macro_block_size=1)
    return path


def make_video(run_dir: str, *, members=None, episodes: int = 1, size: int = 256, out: str | None = None,
               seed: int = 0, agent_view: bool = False, log=print) -> str:
    """Writes the video and returns its path (see the module docstring)."""
    if episodes < 1:
        raise ConfigError(f"--episodes must be >= 1, got {episodes}")
    if size < 16:
        raise ConfigError(f"--size must be >= 16 pixels, got {size}")
    program, state, step = _restore_agents(run_dir)
    config, family = program.config, program.family
    chosen = _members(family, members)
    if not 0 <= seed < program.runs:
        raise ConfigError(f"--seed {seed} is not in this run, which trained "
                          + (f"runs 0..{program.runs - 1} (seed r % {config.seeds} of sweep point r // "
                             f"{config.seeds})" if config.sweep else f"seeds 0..{config.seeds - 1}"))
    agent, hyper = jax.tree.map(lambda x: x[seed], (state.seeds.agent, state.seeds.hyper))
    which = sweep.run_name(config, seed) if not config.sweep else f"run {seed}: {sweep.run_name(config, seed)}"
    log(f"hipjax: {len(chosen)} member(s) x {episodes} episode(s) of {family.episode_length} steps from loop "
        f"step {step} ({which}) ...")
    view = None
    if agent_view:
        view = family.image_size if family.obs != "state" else AGENT_VIEW_SIZE
    qpos, returns, seen = record_episodes(program, agent, chosen, episodes, jax.random.PRNGKey(config.seed + 1), view,
                                          hyper)
    panels, index = [], 0
    splits = {m: name for name, ids in family.split.items() for m in ids}
    for member in chosen:
        mj_model = family.mj_models[member]
        per_episode = []
        for _ in range(episodes):
            frames = _mujoco_frames(mj_model, qpos[:, index], size, family.camera)
            if seen is not None:
                # The agent's view, scaled up by nearest neighbour to the panel's height.
                scale = max(1, size // view)
                small = np.repeat(np.repeat(seen[:, index], scale, 1), scale, 2)
                pad = size - small.shape[1]
                small = np.pad(small, [(0, 0), (pad // 2, pad - pad // 2), (0, 0), (0, 0)])
                frames = np.concatenate([frames, small], axis=2)
            text = (f"{family.members[member]} {family.values[member]:g} {splits.get(member, '')} "
                    f"return {returns[index]:.1f}")
            per_episode.append(np.stack([_label(f, text) for f in frames]))
            index += 1
        panels.append(np.concatenate(per_episode, 0))
    video = _grid(panels, columns=min(4, len(panels)))
    if out is None:
        names = "".join(family.members[m] for m in chosen)
        ext = ".mp4" if _has_imageio_ffmpeg() else ".gif"
        out = os.path.join(run_dir, "videos", f"step{step}_{names}_seed{seed}{ext}")
    path = write(video, out, fps=min(60.0, 1.0 / family.control_dt))
    log(f"hipjax: wrote {path} ({video.shape[0]} frames, {video.shape[2]}x{video.shape[1]})")
    return path


def _has_imageio_ffmpeg() -> bool:
    try:
        import imageio_ffmpeg

        return bool(imageio_ffmpeg.get_ffmpeg_exe())
    except Exception:
        return False
