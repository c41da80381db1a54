"""Tabulates an `experiments/compare.sh` run: returns per split (zero-shot and few-shot), latent
model error before and after θ adaptation, wall-clock; copies the raw files and plots into
experiments/results/compare_<env>/.  Usage: python experiments/report_compare.py runs/compare_walker_run_v1"""

import json
import os
import shutil
import sys

import numpy as np

ALGOS = ("sac", "deepmdp", "hipbmdp_nobisim", "hipbmdp", "distral", "pcgrad", "gradnorm")
SPLITS = ("train", "interpolation", "extrapolation")


def fmt(split):
    if split is None:
        return "—"
    if len(split["per_seed"]) < 2:
        return f"{split['mean']:.1f}"
    return f"{split['mean']:.1f} ± {split['stderr']:.1f}"


def members(record, split):
    """The members a split label stands for in this run (held-out = not trained on)."""
    ids = record.get("members_by_split", {}).get(split, [])
    return ",".join("ABCDEFGH"[i] for i in ids) or "—"


def main(root: str) -> None:
    env = os.path.basename(os.path.normpath(root)).removeprefix("compare_")
    out = os.path.join("experiments", "results", f"compare_{env}")
    os.makedirs(out, exist_ok=True)
    wall = {}
    if os.path.exists(os.path.join(root, "wall_clock.txt")):
        for line in open(os.path.join(root, "wall_clock.txt")):
            algo, value = line.split()
            wall[algo] = int(value.split("=")[1])
    lines = [f"# {env}: methods side by side", "",
             "Last evaluation of each run (deterministic policy, 2 episodes per member; mean ± standard",
             "error over 3 seeds, members averaged per seed). Held-out members act with the mean θ of the",
             "training members (zero-shot); few-shot fits θ alone on 100 transitions.", "",
             "| method | parameters | loop steps | gradient steps | train | interpolation | extrapolation | few-shot interp. | few-shot extrap. | wall-clock |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    errors = ["", "Latent model error per step of a k-step unroll of T on held-out members, at the zero-shot θ",
              "and after 100 θ-adaptation steps (mean over 3 seeds):", "",
              "| method | k | interpolation: zero-shot → adapted | extrapolation: zero-shot → adapted |",
              "|---|---|---|---|"]
    labels = None
    for algo in ALGOS:
        run = os.path.join(root, algo)
        path = os.path.join(run, "eval.jsonl")
        if not os.path.exists(path):
            continue
        evals = [json.loads(line) for line in open(path)]
        last = evals[-1]
        few = last.get("fewshot", {}).get("split", {})
        params_path = os.path.join(run, "parameters.json")
        params = f"{json.load(open(params_path))['total']:,}" if os.path.exists(params_path) else "?"
        chunks = [json.loads(line) for line in open(os.path.join(run, "metrics.jsonl"))]
        config = json.load(open(os.path.join(run, "config.json")))
        # Gradient steps of the critic: one per update, and one per member under per_task.
        per_update = len(last.get("members_by_split", {}).get("train", [])) if config["update"] == "per_task" else 1
        steps = int(sum(c.get("updates", 0) for c in chunks) * config.get("updates_per_step", 1) * per_update)
        lines.append(f"| {algo} | {params} | {last['step']} | {steps:,} | "
                     + " | ".join(fmt(last["split"].get(s)) for s in SPLITS)
                     + f" | {fmt(few.get('interpolation'))} | {fmt(few.get('extrapolation'))}"
                     + f" | {wall.get(algo, '?')} s |")
        labels = {s: members(last, s) for s in SPLITS} if "members_by_split" in last else None
        for k, per_split in sorted(last.get("model_error", {}).items(), key=lambda kv: int(kv[0][1:])):
            cells = []
            for s in ("interpolation", "extrapolation"):
                if s not in per_split:
                    cells.append("—")
                    continue
                curve = np.asarray(per_split[s]).mean(0)
                cells.append(f"{curve[0]:.3f} → {curve[-1]:.3f}")
            errors.append(f"| {algo} | {k[1:]} | " + " | ".join(cells) + " |")
        dest = os.path.join(out, algo)
        os.makedirs(dest, exist_ok=True)
        for name in ("config.json", "eval.jsonl", "metrics.jsonl", "timings.json", "parameters.json"):
            if os.path.exists(os.path.join(run, name)):
                shutil.copy(os.path.join(run, name), dest)
    for name in ("curves.png", "curves_model_error.png"):
        if os.path.exists(os.path.join(root, name)):
            shutil.copy(os.path.join(root, name), out)
    if labels:
        lines.insert(5, "Members: " + "; ".join(f"{s} = {m}" for s, m in labels.items()) + ".")
        lines.insert(6, "")
    text = "\n".join(lines + errors) + "\n"
    with open(os.path.join(out, "table.md"), "w") as f:
        f.write(text)
    print(text)


if __name__ == "__main__":
    main(sys.argv[1])
