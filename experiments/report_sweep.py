"""Tabulates a sweep's run directory by point: each split's mean ± standard error and per-seed
values at the last evaluation (few-shot beside zero-shot where the agent has it), from the
point directories the trainer writes (<run>/sweep/<field>=<value>/); copies the records and the
figures into OUT. Usage: python experiments/report_sweep.py runs/sweep_alpha_psi_cartpole_swingup_v0 OUT"""

import json
import os
import shutil
import sys

from hipjax import logging as runlog
from hipjax import plot


def cell(split) -> str:
    seeds = ", ".join(f"{v:.0f}" for v in split["per_seed"])
    spread = f" ± {split['stderr']:.1f}" if len(split["per_seed"]) > 1 else ""
    return f"{split['mean']:.1f}{spread} ({seeds})"


def main(run_dir: str, out: str) -> None:
    points = plot.sweep_points(run_dir)
    if not points:
        raise SystemExit(f"{run_dir} is not a sweep's run directory")
    with open(os.path.join(run_dir, "config.json")) as f:
        config = json.load(f)
    last = [runlog.read(p, "eval")[-1] for p in points]
    splits = list(last[0]["split"])
    few = "fewshot" in last[0]
    head = ["point", "loop steps"] + splits + ([f"few-shot {s}" for s in splits if s != "train"] if few else [])
    lines = [f"# Sweep `{config['sweep']}`: {config['algo']} on {config['env']['name']}", "",
             f"Last evaluation per point: mean ± standard error over {config['seeds']} seeds (per seed in "
             "brackets), members averaged per seed; every point's runs trained in one program.", "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for point, ev in zip(points, last):
        row = [os.path.basename(point), str(ev["step"])] + [cell(ev["split"][s]) for s in splits]
        if few:
            row += [cell(ev["fewshot"]["split"][s]) for s in splits if s != "train"]
        lines.append("| " + " | ".join(row) + " |")
    os.makedirs(out, exist_ok=True)
    with open(os.path.join(out, "table.md"), "w") as f:
        f.write("\n".join(lines) + "\n")
    for name in ("config.json", "summary.txt", "timings.json", "wall_clock.txt", "curves.png", "members.png",
                 "model_error.png", "points.png"):
        if os.path.exists(os.path.join(run_dir, name)):
            shutil.copy(os.path.join(run_dir, name), out)
    for point in points:
        target = os.path.join(out, "sweep", os.path.basename(point))
        os.makedirs(target, exist_ok=True)
        for name in ("config.json", "eval.jsonl", "metrics.jsonl"):
            shutil.copy(os.path.join(point, name), target)
    print("\n".join(lines))


if __name__ == "__main__":
    main(*sys.argv[1:3])
