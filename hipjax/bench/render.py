"""The render rows: frames/s of hipjax's renderer per family and image size, and the frame's
share of a pixel loop step.

    python -m hipjax bench --render [--env FAMILY ...] [--render_sizes 64,84]

Per family and size, three timers in interleaved rounds, each K loop steps of all eight
members in one jitted scan (random actions, auto-reset on):
- state step: the family with state observations (the physics alone);
- pixel step: obs="pixels" at that size, frame_stack 3 (physics, one frame per step, the stack).
The frames' cost is their difference: frames/s = 8 K / (pixel - state seconds), and the frame's
share of a pixel loop step = 1 - state / pixel seconds, each the median over rounds of the
per-round value. (A renderer timed alone on a fixed state inside a scan measures nothing: XLA
hoists the loop-invariant frame out of the loop.)
"""

from __future__ import annotations

import datetime
import json
import os
from collections.abc import Callable

import jax
import numpy as np

from hipjax.bench.report import _command
from hipjax.bench.timing import _commit, interleaved, machine_info, median, timer


def _steps_timer(family, k: int, key):
    state = family.reset(key)

    @jax.jit
    def run(carry):
        state, key = carry
        key, sub = jax.random.split(key)

        def body(s, k_step):
            action = jax.random.uniform(k_step, (len(family.members), family.action_size), minval=-1.0, maxval=1.0)
            return family.step(s, action), None

        state, _ = jax.lax.scan(body, state, jax.random.split(sub, k))
        return state, key

    return timer(run, (state, key))


def render_rows(names, sizes=(64, 84), *, k: int = 20, repeats: int = 3, log: Callable[[str], None] = print,
                out_dir: str | None = None) -> dict:
    """The rows, written to out_dir (if given) after each one, so a long run keeps what it measured."""
    import envs

    key = jax.random.PRNGKey(0)
    rows = []
    record = {"command": _command(), "commit": _commit(),
              "date": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
              "machine": machine_info(), "loop_steps": k, "members": 8, "repeats": repeats,
              "statistic": "medians of per-round values", "rows": rows}
    for name in names:
        state_family = envs.make(name)
        for size in sizes:
            pixels = envs.make(name, obs="pixels", image_size=size)
            log(f"  {name} at {size}x{size}: compiling ...")
            timers = {"state step": _steps_timer(state_family, k, key), "pixel step": _steps_timer(pixels, k, key)}
            samples = interleaved(timers, repeats)
            pairs = list(zip(samples["state step"], samples["pixel step"]))
            row = {"family": name, "size": size,
                   "frames_per_s": median([len(pixels.members) * k / max(p - s, 1e-9) for s, p in pairs]),
                   "frame_share_of_pixel_step": median([1 - s / p for s, p in pairs]),
                   "pixel_loop_steps_per_s": median([k / p for _, p in pairs]),
                   "state_loop_steps_per_s": median([k / s for s, _ in pairs]), "seconds": samples}
            log(f"    {row['frames_per_s']:.0f} frames/s; frame share of a pixel loop step "
                f"{row['frame_share_of_pixel_step']:.0%}")
            rows.append(row)
            if out_dir is not None:
                write(record, out_dir)
    return record


def markdown(record: dict) -> str:
    lines = [f"# Render rows ({record['date']}, commit {record.get('commit', 'unknown')})", "",
             f"`{record['command']}`", "",
             f"{record['machine'].get('cpu', '')}; K = {record['loop_steps']} loop steps x 8 members, "
             f"{record['repeats']} interleaved rounds. {record['statistic']}.", "",
             "| family | size | frames/s | frame share of a pixel loop step | pixel loop steps/s "
             "| state loop steps/s |",
             "|---|---|---|---|---|---|"]
    for r in record["rows"]:
        lines.append(f"| {r['family']} | {r['size']}² | {r['frames_per_s']:.0f} | "
                     f"{r['frame_share_of_pixel_step']:.0%} | {r['pixel_loop_steps_per_s']:.1f} | "
                     f"{r['state_loop_steps_per_s']:.1f} |")
    return "\n".join(lines) + "\n"


def write(record: dict, out_dir: str) -> list[str]:
    os.makedirs(out_dir, exist_ok=True)
    stem = os.path.join(out_dir, "render")
    with open(stem + ".json", "w") as f:
        json.dump(record, f, indent=2, default=lambda x: float(x) if isinstance(x, np.floating) else str(x))
    with open(stem + ".md", "w") as f:
        f.write(markdown(record))
    return [stem + ".json", stem + ".md"]
