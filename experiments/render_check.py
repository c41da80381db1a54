"""hipjax's frames beside MuJoCo's on members A and H of every family: writes
docs/rendering/<family>.png (rows A, H; MuJoCo left, hipjax right) and the agreement table
into docs/rendering.md between its markers.

    MUJOCO_GL=egl python experiments/render_check.py [--size 84] [--families a,b]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys

os.environ.setdefault("MUJOCO_GL", "egl")

from PIL import Image

import envs
from envs import render_reference

DOC = os.path.join("docs", "rendering.md")
BEGIN, END = "<!-- render_check: begin -->", "<!-- render_check: end -->"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--size", type=int, default=84)
    p.add_argument("--families", default=None)
    args = p.parse_args(argv)
    names = args.families.split(",") if args.families else envs.names()
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    os.makedirs(os.path.join("docs", "rendering"), exist_ok=True)
    lines = [f"Measured at commit `{commit}` by `python experiments/render_check.py --size {args.size}`: "
             f"{args.size}x{args.size}, camera 0, a state after 20 random controls from each member's reset "
             "(C MuJoCo, seed = member index); agreement = share of pixels where both see the same geom "
             "(or both the sky); depth error on the pixels where they agree on a geom; colour error = mean "
             "|difference| per channel in 8-bit levels.", "",
             "| family | member | geom agreement | depth error max / mean (mm) | colour error (levels) |",
             "|---|---|---|---|---|"]
    for name in names:
        family = envs.make(name)
        rows = render_reference.compare(family, size=args.size)
        Image.fromarray(render_reference.side_by_side(rows, scale=2)).save(
            os.path.join("docs", "rendering", f"{name}.png"))
        for r in rows:
            lines.append(f"| {name} | {r.member} | {r.agreement:.2%} | {1e3 * r.depth_max:.1f} / "
                         f"{1e3 * r.depth_mean:.2f} | {r.colour_mean:.1f} |")
            print(lines[-1], flush=True)
    text = open(DOC).read()
    start, stop = text.index(BEGIN) + len(BEGIN), text.index(END)
    with open(DOC, "w") as f:
        f.write(text[:start] + "\n" + "\n".join(lines) + "\n" + text[stop:])
    worst = min(float(line.split("|")[3].strip().rstrip("%")) for line in lines[4:])
    print(f"lowest agreement {worst:.2f}%", file=sys.stderr)
    return 0 if worst >= 97 else 1


if __name__ == "__main__":
    sys.exit(main())
