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
    drawn, members = False, {}
    for run_dir in run_dirs:
        evals = runlog.read(run_dir, "eval")
        if not evals:
            continue
        members.update(evals[-1].get("members_by_split", {}))
        steps = np.array([e["step"] for e in evals])
        for ax, split in zip(axes, SPLITS):
            if split not in evals[0]["split"]:
                continue
            per_seed = np.array([e["split"][split]["per_seed"] for e in evals])  # [E, S]
            mean = per_seed.mean(1)
            se = per_seed.std(1, ddof=1) / np.sqrt(per_seed.shape[1]) if per_seed.shape[1] > 1 else 0 * mean
            # Points as well as lines: a run with one evaluation still shows.
            ax.plot(steps, mean, marker="o", markersize=3, label=_label(run_dir))
            ax.fill_between(steps, mean - se, mean + se, alpha=0.25)
            drawn = True
    if not drawn:
        plt.close(fig)
        raise ValueError(f"no evaluations found in {', '.join(run_dirs)} (eval.jsonl is missing or empty)")
    for ax, split in zip(axes, SPLITS):
        # Splits follow the members trained (held-out = not trained on); the title says which.
        ids = members.get(split)
        ax.set_title(f"{split} ({','.join('ABCDEFGH'[i] for i in ids)})" if ids else split)
        ax.set_xlabel("loop steps")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("evaluation return")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    out = out or os.path.join(run_dirs[0], "curves.png")
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return [out]


def model_error_curves(run_dirs: list[str], out: str | None = None) -> list[str]:
    """The last evaluation's latent model error against θ-adaptation steps, per held-out split
    and horizon (k = 5, 100): mean ± standard error over seeds."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = [(d, e[-1]) for d in run_dirs if (e := runlog.read(d, "eval")) and "model_error" in e[-1]]
    if not runs:
        return []
    horizons = sorted(runs[0][1]["model_error"], key=lambda k: int(k[1:]))
    splits = ("interpolation", "extrapolation")
    fig, axes = plt.subplots(len(horizons), len(splits), figsize=(4.4 * len(splits), 3.0 * len(horizons)),
                             squeeze=False)
    for run_dir, ev in runs:
        for row, horizon in enumerate(horizons):
            for col, split in enumerate(splits):
                if split not in ev["model_error"][horizon]:
                    continue
                curve = np.array(ev["model_error"][horizon][split])       # [S, steps + 1]
                mean = curve.mean(0)
                se = curve.std(0, ddof=1) / np.sqrt(len(curve)) if len(curve) > 1 else 0 * mean
                ax = axes[row, col]
                ax.plot(np.arange(len(mean)), mean, label=_label(run_dir))
                ax.fill_between(np.arange(len(mean)), mean - se, mean + se, alpha=0.25)
                ax.set_title(f"{split}, {horizon[1:]}-step unroll")
                ax.set_xlabel("θ adaptation steps")
                ax.grid(alpha=0.3)
    for row in range(len(horizons)):
        axes[row, 0].set_ylabel("latent error per step")
    axes[0, 0].legend(fontsize=8)
    fig.tight_layout()
    out = out or os.path.join(run_dirs[0], "model_error.png")
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return [out]
