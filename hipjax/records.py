"""What a run directory's records say: the evaluation splits, per-evaluation records, parameter
counts and the closing summary (shared by the trainer, the plots and `hipjax.train`'s caller)."""

from __future__ import annotations

import dataclasses
import math

import jax
import numpy as np

import envs


def split_returns(returns: np.ndarray, split: dict) -> dict:
    """returns [S, 8] -> {split: {"mean", "stderr", "per_seed"}} (members averaged per seed)."""
    out = {}
    for name, members in split.items():
        per_seed = returns[:, list(members)].mean(axis=1)
        stderr = per_seed.std(ddof=1) / np.sqrt(len(per_seed)) if len(per_seed) > 1 else 0.0
        out[name] = {"mean": float(per_seed.mean()), "stderr": float(stderr), "per_seed": per_seed.tolist()}
    return out


def evaluation_split(values, train_members) -> dict:
    """{train, interpolation, extrapolation} -> member ids, from the members actually trained:
    a held-out member is an interpolation when its parameter lies between the smallest and the
    largest trained value, else an extrapolation (the paper's split for B, C, F, G). Empty
    splits are left out."""
    trained = sorted(int(m) for m in train_members)
    lo, hi = min(values[m] for m in trained), max(values[m] for m in trained)
    held = [m for m in range(len(values)) if m not in trained]
    split = {"train": tuple(trained),
             "interpolation": tuple(m for m in held if lo < values[m] < hi),
             "extrapolation": tuple(m for m in held if not lo < values[m] < hi)}
    return {k: v for k, v in split.items() if v}


def evaluation_record(step: int, out: dict, split: dict) -> dict:
    """Per seed and member as computed; per split averaged over members, then over seeds.
    `split` comes from `evaluation_split` (the members trained), and is stored with the record."""
    returns = np.asarray(out["returns"])
    ev = {"step": step, "returns": returns.tolist(), "member_mean": returns.mean(0).tolist(),
          "members_by_split": {k: list(v) for k, v in split.items()}, "split": split_returns(returns, split)}
    for key in ("theta", "theta_fewshot", "z_fewshot", "z_fewshot_variance"):
        if key in out:
            ev[key] = np.asarray(out[key]).tolist()          # [S, 8, θ]: zero-shot θ table, fitted θ
    if "fewshot_returns" in out:
        few = np.asarray(out["fewshot_returns"])
        ev["fewshot"] = {"returns": few.tolist(), "member_mean": few.mean(0).tolist(),
                         "split": split_returns(few, split)}
        if "adaptation_returns" in out:
            # The return after each adaptation step measured; the last point is the few-shot return.
            curve = np.concatenate([np.asarray(out["adaptation_returns"]), few[:, None]], 1)   # [S, P, 8]
            ev["adaptation"] = {"steps": np.asarray(out["adaptation_steps"])[0].tolist(), "returns": curve.tolist(),
                                "split": {name: curve[:, :, list(members)].mean(2).tolist()
                                          for name, members in split.items()}}
        ev["model_error"] = {}
        for key, curve in out.items():
            if key.startswith("model_error_"):
                curve = np.asarray(curve)                     # [S, steps + 1, 8]
                ev["model_error"][key[len("model_error_"):]] = {
                    name: curve[:, :, list(members)].mean(2).tolist() for name, members in split.items()}
    return ev


def runs_of(tree, runs: slice):
    """Every leaf's rows of some runs (the leading axis): one sweep point's."""
    return jax.tree.map(lambda x: np.asarray(x)[runs], tree)


def chunk_record(step: int, summary: dict, speed: dict, evaluation: dict | None = None) -> dict:
    """One chunk's metrics record from the chunk's summary (leaves [runs, ...]): each metric's
    mean over runs and its value per run ("per_seed"), the mean return of the episodes that
    ended, and the evaluation's split means when the chunk ended with one."""
    scalars = {k: v for k, v in summary.items() if k not in ("finite", "finite_by_part", "last_return")}
    ended = np.isfinite(summary["last_return"]).any()
    record = {"step": step, **speed, **{k: np.mean(v) for k, v in scalars.items()},
              "last_return": np.nanmean(summary["last_return"], axis=0) if ended else None,
              "per_seed": {k: np.asarray(v).tolist() for k, v in scalars.items()}}
    if evaluation is not None:
        record["eval"] = evaluation
    return record


def first_passing(evaluations: list[dict], split: str, threshold: float, seed: int | None = None) -> int | None:
    """The loop step of the first evaluation whose few-shot return on `split` (mean over seeds,
    or of one `seed`) is at least `threshold`; None if none is."""
    for ev in evaluations:
        cell = ev.get("fewshot", {}).get("split", {}).get(split)
        if cell is not None and (cell["mean"] if seed is None else cell["per_seed"][seed]) >= threshold:
            return int(ev["step"])
    return None


def parameter_count(agent) -> dict:
    """Trainable parameters of one seed's agent: every `*params` field of its state (nested
    states included), target copies excluded. {"total": n, "by_part": {path: n}}."""
    parts = {}

    def walk(node, prefix):
        if dataclasses.is_dataclass(node):
            for f in dataclasses.fields(node):
                if f.name.endswith("params") and not f.name.startswith("target"):
                    leaves = jax.tree.leaves(getattr(node, f.name))
                    parts[prefix + f.name] = int(sum(math.prod(x.shape) for x in leaves))
                elif dataclasses.is_dataclass(getattr(node, f.name)):
                    walk(getattr(node, f.name), f"{prefix}{f.name}.")

    walk(agent, "")
    return {"total": sum(parts.values()), "by_part": {k: v for k, v in parts.items() if v}}


def sweep_table(config, evaluation: dict) -> list[str]:
    """One line per sweep point: each split's mean ± standard error over that point's seeds (the
    rows of the point's runs in `evaluation`; each point's own records are in <run>/sweep/)."""
    from hipjax import sweep

    returns = np.asarray(evaluation["returns"])
    split = {k: tuple(v) for k, v in evaluation["members_by_split"].items()}
    lines = []
    for index, point in enumerate(sweep.grid(config)):
        cells = split_returns(returns[sweep.runs_of_point(config, index)], split)
        lines.append(f"  {sweep.label(point):<32} " + "  ".join(
            f"{name} {v['mean']:.1f}" + (f" ± {v['stderr']:.1f}" if config.seeds >= 2 else "")
            for name, v in cells.items()))
    return lines


def summary_text(config, *, parameters: dict, evaluations: list[dict], timings: dict, chunks: int,
                 run_dir: str, changes: dict | None = None) -> str:
    """The closing summary: the last evaluation per split (± standard errors only with two or
    more seeds; few-shot beside zero-shot where the agent has it), per member, the speed, and
    what a resume changed."""
    cfg = config
    lines = [f"hipjax: {cfg.algo} on {cfg.env.name}, {cfg.steps} loop steps x {cfg.seeds} seed(s)"
             + (f" x {cfg.runs // cfg.seeds} sweep points ({cfg.sweep})" if cfg.sweep else "")
             + f", {parameters['total']:,} parameters"]
    if changes:
        lines.append(f"resumed at loop step {timings.get('resumed_at', '?')}, changing "
                     + ", ".join(f"{k} {a!r} -> {b!r}" for k, (a, b) in changes.items())
                     + " (recorded in resumes.jsonl; config.json keeps the start's)")
    if evaluations and cfg.sweep:
        # Means over all runs would mix the swept values: each point's own, and its records' place.
        lines.append(f"evaluation at loop step {evaluations[-1]['step']} ({cfg.eval_episodes} episode(s) per "
                     "member; mean" + (" ± standard error over seeds" if cfg.seeds >= 2 else " of the one seed")
                     + f"; each point's records in {run_dir}/sweep/):")
        lines += sweep_table(cfg, evaluations[-1])
    elif evaluations:
        last = evaluations[-1]
        spread = cfg.seeds >= 2
        few = last.get("fewshot")
        how = (f"z inferred online from {last['adaptation']['steps'][-1]} transitions per member"
               if "adaptation" in last else "θ fitted on held-out transitions")
        lines.append(f"evaluation at loop step {last['step']} ({cfg.eval_episodes} episode(s) per member, mean"
                     + (" ± standard error over seeds" if spread else " of the one seed")
                     + (f"; few-shot: {how}" if few else "") + "):")
        label = lambda name: f"{name} ({','.join(envs.MEMBERS[m] for m in last['members_by_split'][name])})"
        cell = lambda v: f"{v['mean']:8.1f}" + (f" ± {v['stderr']:.1f}" if spread else "")
        for name, v in last["split"].items():
            shot = few["split"].get(name) if few else None
            fewshot = f"   few-shot {cell(shot)}" if shot and name != "train" else ""
            lines.append(f"  {label(name):<26} {cell(v)}{fewshot}")
        row = lambda means: "  ".join(f"{m}:{r:.0f}" for m, r in zip(envs.MEMBERS, means))
        lines.append(f"  per member     {row(last['member_mean'])}")
        if few:
            lines.append(f"  few-shot       {row(few['member_mean'])}")
        threshold = getattr(cfg, "pearl", None) and cfg.pearl.threshold
        if few and threshold is not None:
            passed = {name: first_passing(evaluations, name, threshold) for name in ("interpolation", "extrapolation")
                      if name in last["split"]}
            lines.append(f"  few-shot mean first >= {threshold:g}: " + ", ".join(
                f"{name} at loop step {step}" if step is not None else f"{name} not yet"
                for name, step in passed.items()))
    if "state_bytes" in timings:
        mib = lambda b: f"{b / 2**20:,.1f} MiB"
        devices = timings.get("devices", 1)
        share = timings["replay_bytes"] / max(timings["state_bytes"], 1)
        lines.append(f"memory: train state {mib(timings['state_bytes'])}"
                     + (f" ({mib(timings['state_bytes_per_device'])} per device on {devices})" if devices > 1 else "")
                     + f", of it the replay {mib(timings['replay_bytes'])} ({share:.0%}; "
                     f"{mib(timings['replay_bytes_per_member'])} per member and run at replay_capacity "
                     f"{cfg.replay_capacity})")
    if timings.get("train_s"):
        sps = chunks * cfg.chunk_steps / timings["train_s"]
        runs = timings.get("runs", cfg.seeds)
        lines.append(f"speed: {sps:.0f} loop steps/s = {sps * timings['train_members']:.0f} env-steps/s "
                     f"({timings['train_members']} members"
                     + (f"; each of the {runs} runs, {sps * timings['train_members'] * runs:.0f} in all" if runs > 1
                        else "") + f"), excluding compile ({timings['compile_chunk_s']:.0f} s "
                     f"chunk, {timings['compile_eval_s']:.0f} s evaluation); evaluation took {timings['eval_s']:.0f} s")
    lines.append(f"run directory: {run_dir}")
    return "\n".join(lines)
