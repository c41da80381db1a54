"""Pixel SAC beside state SAC at the same loop steps, and beside the published 100k-step scores.

    python experiments/report_pixels.py PIXEL_RUN STATE_RUN --out DIR

Copies each run's config, eval and metrics records into DIR/<pixels|state>/ and writes
DIR/curves.png (the training members' mean return per evaluation, every seed's own line) and
DIR/table.md. The published rows are CURL's Table 1 (Laskin, Srinivas, Abbeel 2020), DMC
cartpole swingup at 100k environment steps, mean ± standard deviation over its seeds: another
cartpole (pole mass 0.1, action repeat 8, 84x84 frames), drawn at 100k environment steps per
member for scale only.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

PUBLISHED_100K = {"CURL": (582, 146), "pixel SAC": (419, 40), "SAC+AE": (311, 11), "state SAC": (835, 22)}
FILES = ("config.json", "eval.jsonl", "eval.csv", "metrics.jsonl", "metrics.csv", "summary.txt", "parameters.json")


def _evals(run):
    with open(os.path.join(run, "eval.jsonl")) as f:
        return [json.loads(line) for line in f if line.strip()]


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("pixel_run")
    parser.add_argument("state_run")
    parser.add_argument("--out", required=True)
    args = parser.parse_args(argv)
    runs = {"pixels": args.pixel_run, "state": args.state_run}
    os.makedirs(args.out, exist_ok=True)
    fig, ax = plt.subplots(figsize=(7, 4.2))
    rows = {}
    repeat = None
    for (name, run), colour in zip(runs.items(), ("tab:blue", "tab:orange")):
        os.makedirs(os.path.join(args.out, name), exist_ok=True)
        for file in FILES:
            if os.path.exists(os.path.join(run, file)):
                shutil.copy(os.path.join(run, file), os.path.join(args.out, name, file))
        with open(os.path.join(run, "config.json")) as f:
            repeat = json.load(f)["env"]["action_repeat"]
        evals = _evals(run)
        steps = [e["step"] for e in evals]
        per_seed = list(zip(*[e["split"]["train"]["per_seed"] for e in evals]))
        for i, seed in enumerate(per_seed):
            ax.plot([s * repeat for s in steps], seed, "o-", color=colour,
                    label=f"{name} (hipjax, train members, seed {i})")
        rows[name] = {e["step"]: e["split"] for e in evals}
    for (label, (mean, _)), style in zip(PUBLISHED_100K.items(), (":", "--", "-.", (0, (1, 3)))):
        ax.axhline(mean, color="grey", linestyle=style, linewidth=1, label=f"{label}, DMC cartpole at 100k (CURL Table 1)")
    ax.set_xlabel("environment steps per member (loop steps x action repeat)")
    ax.set_ylabel("deterministic return")
    ax.set_ylim(0, 1000)
    ax.legend(fontsize=7, loc="upper left")
    ax.set_title("SAC on cartpole_swingup_v0: pixels (64x64, 3 frames) vs state")
    fig.tight_layout()
    fig.savefig(os.path.join(args.out, "curves.png"), dpi=120)
    lines = ["| loop steps | env steps per member | " + " | ".join(
        f"{n} {split}" for n in runs for split in ("train", "interpolation", "extrapolation")) + " |",
             "|---|---|" + "---|" * (3 * len(runs))]
    for step in sorted(set().union(*[set(r) for r in rows.values()])):
        cells = []
        for name in runs:
            split = rows[name].get(step)
            for key in ("train", "interpolation", "extrapolation"):
                cells.append("" if split is None else " / ".join(f"{v:.0f}" for v in split[key]["per_seed"]))
        lines.append(f"| {step} | {step * repeat} | " + " | ".join(cells) + " |")
    with open(os.path.join(args.out, "table.md"), "w") as f:
        f.write("Deterministic returns per evaluation, one value per seed (members of each split averaged).\n\n"
                + "\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
