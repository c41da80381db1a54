"""Learning curves per split: mean ± standard error over seeds (members averaged per seed)."""

from __future__ import annotations

import json
import os

import numpy as np

from hipjax import logging as runlog

SPLITS = ("train", "interpolation", "extrapolation")


def _label(run_dir: str) -> str:
    try:
        with open(os.path.join(run_dir, "config.json")) as f:
            return json.load(f)["algo"]
    except (OSError, KeyError, json.JSONDecodeError):
        return os.path.basename(os.path.normpath(run_dir))


def learning_curves(run_dirs: list[str], out: str | None = None) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(SPLITS), figsize=(4.2 * len(SPLITS), 3.4), sharey=True)
    drawn = False
    for run_dir in run_dirs:
        evals = runlog.read(run_dir, "eval")
        if not evals:
            continue
        steps = np.array([e["step"] for e in evals])
        for ax, split in zip(axes, SPLITS):
            if split not in evals[0]["split"]:
                continue
            per_seed = np.array([e["split"][split]["per_seed"] for e in evals])  # [E, S]
            mean = per_seed.mean(1)
            se = per_seed.std(1, ddof=1) / np.sqrt(per_seed.shape[1]) if per_seed.shape[1] > 1 else 0 * mean
            ax.plot(steps, mean, label=_label(run_dir))
            ax.fill_between(steps, mean - se, mean + se, alpha=0.25)
            drawn = True
    if not drawn:
        plt.close(fig)
        raise ValueError(f"no evaluations found in {', '.join(run_dirs)} (eval.jsonl is missing or empty)")
    for ax, split in zip(axes, SPLITS):
        ax.set_title(split)
        ax.set_xlabel("loop steps")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("evaluation return")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    out = out or os.path.join(run_dirs[0], "curves.png")
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return [out]
