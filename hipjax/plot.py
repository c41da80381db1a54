"""Figures of one or more run directories: learning curves per split (zero-shot solid, few-shot
dashed, the few-shot threshold green), the last evaluation per member, the latent model error
against θ adaptation, and the return against online adaptation steps (PEARL).
Mean ± standard error over seeds (members averaged per seed); no band with one seed."""

from __future__ import annotations

import json
import os

import numpy as np

from hipjax import logging as runlog
from hipjax.algorithms import REGISTRY
from hipjax.config import RESUMABLE_FIELDS, Config, ConfigError, differences

SPLITS = ("train", "interpolation", "extrapolation")
MEMBERS = "ABCDEFGH"
# Legend names of the fields a comparison varies most often.
_SHORT = {"hipbmdp.alpha_psi": "α_ψ", "baselines.distral_alpha": "α_distral"}
# Sections only some algorithms read (the registry says which); left out of the others' legends.
_ALGORITHM_SECTIONS = ("hipbmdp", "baselines", "pearl")


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _config(run_dir: str) -> Config | None:
    try:
        with open(os.path.join(run_dir, "config.json")) as f:
            return Config.from_dict(json.load(f))
    except (OSError, ValueError):
        return None


def run_labels(run_dirs: list[str]) -> list[str]:
    """Each run named by its algorithm and the config fields in which the runs differ (length
    and cadence left out), e.g. "hipbmdp α_ψ=0.1", "sac update=per_task"; the directory's name
    where configs are missing or equal."""
    configs = [_config(d) for d in run_dirs]
    known = [c for c in configs if c is not None]
    varied = sorted({k for c in known[1:] for k in differences(known[0], c)
                     if k not in RESUMABLE_FIELDS and k != "algo"})
    labels = []
    for run_dir, config in zip(run_dirs, configs):
        if config is None:
            labels.append(os.path.basename(os.path.normpath(run_dir)))
            continue
        parts = [config.algo]
        for name in varied:
            section = name.split(".")[0]
            if section in _ALGORITHM_SECTIONS and section not in REGISTRY[config.algo].sections:
                continue
            value = config.to_dict()
            for part in name.split("."):
                value = value[part]
            value = "default" if value is None else ",".join(map(str, value)) if isinstance(value, list) else value
            parts.append(f"{_SHORT.get(name, name.split('.')[-1])}={value}")
        labels.append(" ".join(parts))
    if len(set(labels)) < len(labels):
        labels = [f"{label} ({os.path.basename(os.path.normpath(d))})" for label, d in zip(labels, run_dirs)]
    return labels


def _mean_se(per_seed: np.ndarray, axis: int):
    mean = per_seed.mean(axis)
    n = per_seed.shape[axis]
    return mean, (per_seed.std(axis, ddof=1) / np.sqrt(n) if n > 1 else None)


def _band(ax, x, mean, se, **style):
    style = {"marker": "o", "markersize": 3, **style}   # points too: one evaluation still shows
    line, = ax.plot(x, mean, **style)
    if se is not None:
        ax.fill_between(x, mean - se, mean + se, alpha=0.2, color=line.get_color())
    return line


def learning_curves(run_dirs: list[str], labels: list[str], out: str) -> str:
    plt = _pyplot()
    fig, axes = plt.subplots(1, len(SPLITS), figsize=(4.2 * len(SPLITS), 3.4), sharey=True)
    members, fewshot = {}, False
    for run_dir, label in zip(run_dirs, labels):
        evals = runlog.read(run_dir, "eval")
        members.update(evals[-1].get("members_by_split", {}))
        steps = np.array([e["step"] for e in evals])
        color = None
        for ax, split in zip(axes, SPLITS):
            if split not in evals[0]["split"]:
                continue
            mean, se = _mean_se(np.array([e["split"][split]["per_seed"] for e in evals], dtype=float), 1)   # [E, S]
            color = _band(ax, steps, mean, se, label=label, color=color).get_color()
            few = [e for e in evals if "fewshot" in e]
            if few and split != "train":
                mean, se = _mean_se(np.array([e["fewshot"]["split"][split]["per_seed"] for e in few], dtype=float), 1)
                _band(ax, np.array([e["step"] for e in few]), mean, se, color=color, linestyle="--",
                      label=f"{label} few-shot")
                fewshot = True
    threshold = _threshold(run_dirs)
    for ax, split in zip(axes, SPLITS):
        if threshold is not None and fewshot and split != "train":
            ax.axhline(threshold, color="green", linewidth=1.2, label=f"threshold {threshold:g}")
        ids = members.get(split)     # the splits follow the members trained; the title says which
        ax.set_title(f"{split} ({','.join(MEMBERS[i] for i in ids)})" if ids else f"{split} (none)")
        ax.set_xlabel("loop steps")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("evaluation return")
    axes[-1 if fewshot else 0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out


def _threshold(run_dirs: list[str]) -> float | None:
    """The first run's `pearl.threshold` (the few-shot plots' green line), if it has one."""
    configs = [c for c in map(_config, run_dirs) if c is not None]
    return configs[0].pearl.threshold if configs else None


def adaptation_curves(run_dirs: list[str], labels: list[str], out: str) -> str | None:
    """The last evaluation's return against online adaptation steps (PEARL's few-shot), per
    held-out split, with the threshold line. None when no run adapts online."""
    runs = [(label, e[-1]) for d, label in zip(run_dirs, labels)
            if (e := runlog.read(d, "eval")) and e[-1].get("adaptation")]
    if not runs:
        return None
    plt = _pyplot()
    splits = ("interpolation", "extrapolation")
    fig, axes = plt.subplots(1, len(splits), figsize=(4.4 * len(splits), 3.4), sharey=True)
    threshold = _threshold(run_dirs)
    for label, ev in runs:
        for ax, split in zip(axes, splits):
            if split in ev["adaptation"]["split"]:
                mean, se = _mean_se(np.array(ev["adaptation"]["split"][split], dtype=float), 0)   # [S, P]
                _band(ax, np.array(ev["adaptation"]["steps"]), mean, se, label=f"{label} (step {ev['step']})")
    for ax, split in zip(axes, splits):
        if threshold is not None:
            ax.axhline(threshold, color="green", linewidth=1.2, label=f"threshold {threshold:g}")
        ax.set_title(split)
        ax.set_xlabel("adaptation steps (online transitions)")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("return with the posterior mean z")
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out


def member_returns(run_dirs: list[str], labels: list[str], out: str) -> str:
    """The last evaluation of each run, per member A..H (trained members marked)."""
    import envs

    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7.0, 3.6))
    x = np.arange(len(MEMBERS))
    ticks = list(MEMBERS)
    for run_dir, label in zip(run_dirs, labels):
        last = runlog.read(run_dir, "eval")[-1]
        mean, se = _mean_se(np.array(last["returns"], dtype=float), 0)                  # [S, 8]
        line = _band(ax, x, mean, se, label=f"{label} (step {last['step']})")
        if "fewshot" in last:
            mean, se = _mean_se(np.array(last["fewshot"]["returns"], dtype=float), 0)
            _band(ax, x, mean, se, color=line.get_color(), linestyle="--", label=f"{label} few-shot")
        trained = last["members_by_split"]["train"]
        ax.plot(x[trained], np.asarray(mean)[trained], "s", markersize=8, markerfacecolor="none",
                color=line.get_color())
        config = _config(run_dir)
        if config is not None and config.env.name in envs.names():
            values = envs.families.get(config.env.name).values
            ticks = [f"{m}\n{v:g}" for m, v in zip(MEMBERS, values)]
    ax.set_xticks(x, ticks)
    ax.set_xlabel("member (parameter value); squares: trained")
    ax.set_ylabel("evaluation return")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out


def model_error_curves(run_dirs: list[str], labels: list[str], out: str) -> str | None:
    """The last evaluation's latent model error against θ-adaptation steps, per held-out split
    and horizon (k = 5, 100). None when no run has a latent model."""
    runs = [(label, e[-1]) for d, label in zip(run_dirs, labels)
            if (e := runlog.read(d, "eval")) and e[-1].get("model_error")]
    if not runs:
        return None
    plt = _pyplot()
    horizons = sorted(runs[0][1]["model_error"], key=lambda k: int(k[1:]))
    splits = ("interpolation", "extrapolation")
    fig, axes = plt.subplots(len(horizons), len(splits), figsize=(4.4 * len(splits), 3.0 * len(horizons)),
                             squeeze=False)
    for label, ev in runs:
        for row, horizon in enumerate(horizons):
            for col, split in enumerate(splits):
                if split not in ev["model_error"][horizon]:
                    continue
                mean, se = _mean_se(np.array(ev["model_error"][horizon][split], dtype=float), 0)   # [S, steps + 1]
                ax = axes[row, col]
                _band(ax, np.arange(len(mean)), mean, se, label=label, markersize=0)
                ax.set_title(f"{split}, {horizon[1:]}-step unroll")
                ax.set_xlabel("θ adaptation steps")
                ax.grid(alpha=0.3)
    for row in range(len(horizons)):
        axes[row, 0].set_ylabel("latent error per step")
    axes[0, 0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out


def _figures(run_dirs: list[str], curves: str, members: str, model_error: str, adaptation: str) -> list[str]:
    labels = run_labels(run_dirs)
    paths = [learning_curves(run_dirs, labels, curves), member_returns(run_dirs, labels, members)]
    extra = [model_error_curves(run_dirs, labels, model_error), adaptation_curves(run_dirs, labels, adaptation)]
    return paths + [p for p in extra if p]


def run_figures(run_dir: str) -> list[str]:
    """A run's own figures, in its directory: curves.png, members.png and, with a latent model,
    model_error.png, with online adaptation adaptation.png (written by the trainer; nothing when
    nothing was evaluated)."""
    if not runlog.read(run_dir, "eval"):
        return []
    return _figures(sweep_points(run_dir) or [run_dir], *(os.path.join(run_dir, f) for f in
                                                          ("curves.png", "members.png", "model_error.png",
                                                           "adaptation.png")))


def sweep_points(run_dir: str) -> list[str]:
    """A sweep's point directories (<run>/sweep/<field=value>, each a run directory of that
    point's runs), in the sweep's order; [] for a run without a sweep."""
    from hipjax import sweep

    config = _config(run_dir)
    return [] if config is None else sweep.point_dirs(config, run_dir)


def default_out(run_dirs: list[str]) -> str:
    names = "+".join(os.path.basename(os.path.normpath(d)) for d in run_dirs)
    return os.path.join("plots", (names if len(names) <= 100 else names[:90] + f"+{len(run_dirs)}runs") + ".png")


def plot_runs(run_dirs: list[str], out: str | None = None, *, overwrite: bool = False) -> list[str]:
    """`hipjax plot`: the figures comparing `run_dirs`, at `out` (default plots/<names>.png, and
    beside it <stem>_members.png, <stem>_model_error.png, <stem>_adaptation.png). A file inside an
    input run directory is never overwritten unless `overwrite`."""
    for run_dir in run_dirs:
        if not os.path.isdir(run_dir):
            raise ConfigError(f"plot: {run_dir} is not a directory; give run directories (e.g. runs/<name>)")
        if not runlog.read(run_dir, "eval"):
            raise ConfigError(f"plot: {run_dir} holds no evaluation yet (eval.jsonl is missing or empty)")
    out = out or default_out(run_dirs)
    stem = out[:-4] if out.endswith(".png") else out
    targets = [stem + ".png", stem + "_members.png", stem + "_model_error.png", stem + "_adaptation.png"]
    inputs = [os.path.realpath(d) + os.sep for d in run_dirs]
    clobbered = [t for t in targets if os.path.exists(t)
                 and any(os.path.realpath(t).startswith(d) for d in inputs)]
    if clobbered and not overwrite:
        raise ConfigError(f"plot: {clobbered[0]} belongs to an input run and exists; pass --overwrite to replace "
                          "it, or choose another --out")
    os.makedirs(os.path.dirname(out) or ".", exist_ok=True)
    return _figures(run_dirs, *targets)
