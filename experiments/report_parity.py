"""Tabulates an `experiments/parity.sh` run: per algorithm, the knob's second value against its
first at every evaluation, per split as mean ± standard error over seeds and seed by seed, the
difference of the means against its standard error, parameters, gradient steps and wall-clock;
copies the raw files and the curves into experiments/results/<the run's folder name>/.

    python experiments/report_parity.py runs/update_order_cartpole_swingup_v0
"""

import json
import math
import os
import shutil
import subprocess
import sys

import numpy as np

SPLITS = ("train", "interpolation", "extrapolation")
KEEP = ("config.json", "eval.jsonl", "eval.csv", "metrics.jsonl", "parameters.json", "summary.txt", "curves.png")


def _evals(run):
    return [json.loads(line) for line in open(os.path.join(run, "eval.jsonl"))]


def _gradient_steps(run):
    """Per seed: loop steps that updated × the updates each made (one per member per_task)."""
    cfg = json.load(open(os.path.join(run, "config.json")))
    members = len(cfg["env"]["train_members"] or (1, 2, 5, 6))
    per_loop_step = cfg["updates_per_step"] * (members if cfg["update"] == "per_task" else 1)
    updating = sum(c["updates"] for c in map(json.loads, open(os.path.join(run, "metrics.jsonl"))))
    return int(updating) * per_loop_step


def main(root: str) -> None:
    name = os.path.basename(os.path.normpath(root))
    spec_file = os.path.join(root, "parity.json")
    # Runs from before parity.json (the precision runs, made at c295c8a) compared sac.precision.
    spec = json.load(open(spec_file)) if os.path.exists(spec_file) else {
        "knob": "sac.precision", "values": ["f32", "bf16"], "env": name.removeprefix("precision_"),
        "command": "experiments/precision_parity.sh"}
    if len(spec["values"]) != 2:
        raise SystemExit(f"report_parity compares two values of {spec['knob']}; the run has {spec['values']}")
    knob, (first, second), env = spec["knob"], spec["values"], spec["env"]
    out = os.path.join("experiments", "results", name)
    os.makedirs(out, exist_ok=True)
    wall = dict(line.split()[0:2] for line in open(os.path.join(root, "wall_clock.txt"))) \
        if os.path.exists(os.path.join(root, "wall_clock.txt")) else {}
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    lines = [f"# {env}: {second} against {first} (`{knob}`)", "",
             f"Made by `python experiments/report_parity.py {root}` at commit {commit} from the runs of "
             f"`{spec['command']}`" + (f" at commit {spec['commit']}" if "commit" in spec else "")
             + " (their configs are copied beside this file). Deterministic "
             "policy, 2 episodes per member; mean ± standard error over seeds, members averaged per seed; "
             f"held-out members zero-shot. Δ = {second} − {first} of the means, in units of the standard error "
             "of that difference (√(se₁² + se₂²)).", ""]
    suffix = f"-{first}"                               # runs are <algo>-<value>
    algos = sorted(d[:-len(suffix)] for d in os.listdir(root) if d.endswith(suffix)
                   and os.path.isdir(os.path.join(root, d)))
    for algo in algos:
        runs = {p: os.path.join(root, f"{algo}-{p}") for p in (first, second)}
        if not all(os.path.exists(os.path.join(r, "eval.jsonl")) for r in runs.values()):
            continue
        evals = {p: _evals(r) for p, r in runs.items()}
        params = {p: json.load(open(os.path.join(r, "parameters.json")))["total"] for p, r in runs.items()}
        lines += [f"## {algo}", "",
                  f"| {knob} | parameters | gradient steps per seed | wall-clock |", "|---|---:|---:|---:|"]
        for p, r in runs.items():
            lines.append(f"| {p} | {params[p]:,} | {_gradient_steps(r):,} | {wall.get(f'{algo}-{p}', '?').split('=')[-1]} s |")
        lines += ["", f"| loop step | split | {first} | {second} | Δ / se | {first} per seed | {second} per seed |",
                  "|---:|---|---|---|---:|---|---|"]
        for a, b in zip(evals[first], evals[second]):
            assert a["step"] == b["step"], (a["step"], b["step"])
            for split in SPLITS:
                x, y = a["split"][split], b["split"][split]
                se = math.hypot(x["stderr"], y["stderr"])
                z = (y["mean"] - x["mean"]) / se if se > 0 else float("nan")
                seeds = lambda s: ", ".join(f"{v:.0f}" for v in s["per_seed"])
                lines.append(f"| {a['step']} | {split} | {x['mean']:.1f} ± {x['stderr']:.1f} | "
                             f"{y['mean']:.1f} ± {y['stderr']:.1f} | {z:+.2f} | {seeds(x)} | {seeds(y)} |")
        last = {p: np.array([evals[p][-1]["split"][s]["mean"] for s in SPLITS]) for p in runs}
        lines += ["", f"Last evaluation, {second} / {first} of the split means: "
                  + ", ".join(f"{s} {r:.2f}" for s, r in zip(SPLITS, last[second] / last[first])), ""]
        for p, r in runs.items():
            dest = os.path.join(out, f"{algo}-{p}")
            os.makedirs(dest, exist_ok=True)
            for kept in KEEP:
                if os.path.exists(os.path.join(r, kept)):
                    shutil.copy(os.path.join(r, kept), dest)
    with open(os.path.join(out, "table.md"), "w") as f:
        f.write("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main(sys.argv[1])
