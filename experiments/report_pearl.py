"""pearl vs pearl_hipbmdp: few-shot returns, adaptation curves and steps to the threshold.

    python experiments/report_pearl.py RUN [RUN ...] --out DIR

Each RUN is a run directory of pearl or pearl_hipbmdp. Runs are grouped by family. For each
family it writes:
- DIR/<family>.png, DIR/<family>_members.png and DIR/<family>_adaptation.png (`hipjax plot`);
- DIR/<family>-<algo>/, a copy of each run's records.

DIR/table.md gives, per family and method:
- the parameters and gradient steps;
- the last evaluation's zero-shot and few-shot returns per held-out split, mean ± standard error
  over seeds, then each seed's;
- the loop step at which the few-shot return first reaches the run's `pearl.threshold`, for the
  seed mean and for each seed;
- how far apart the members' few-shot posterior means are: per seed, the norm of their standard
  deviation over the eight members, over the posterior's mean standard deviation.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil

import numpy as np

from hipjax import plot, records

FILES = ("config.json", "eval.jsonl", "eval.csv", "metrics.jsonl", "metrics.csv", "summary.txt", "parameters.json",
         "timings.json")
SPLITS = ("interpolation", "extrapolation")


def _read(run, name):
    with open(os.path.join(run, name)) as f:
        return json.load(f)


def _evals(run):
    with open(os.path.join(run, "eval.jsonl")) as f:
        return [json.loads(line) for line in f if line.strip()]


def _cell(values):
    v = np.asarray(values, dtype=float)
    se = v.std(ddof=1) / np.sqrt(len(v)) if len(v) > 1 else 0.0
    return f"{v.mean():.0f} ± {se:.0f} ({', '.join(f'{x:.0f}' for x in v)})"


def _z_spread(ev):
    z, var = np.asarray(ev["z_fewshot"]), np.asarray(ev["z_fewshot_variance"])     # [S, 8, Z]
    ratio = np.linalg.norm(z.std(1), axis=-1) / np.sqrt(var).mean((1, 2))
    return ", ".join(f"{r:.1f}" for r in ratio)


def _passing(evals, split, threshold, seeds):
    mean = records.first_passing(evals, split, threshold)
    per_seed = [records.first_passing(evals, split, threshold, seed=s) for s in range(seeds)]
    show = lambda s: "not reached" if s is None else str(s)
    reached = [s for s in per_seed if s is not None]
    spread = ""
    if len(reached) > 1:
        spread = f"; reaching seeds {np.mean(reached):.0f} ± {np.std(reached, ddof=1) / np.sqrt(len(reached)):.0f}"
    return f"{show(mean)} (seeds: {', '.join(map(show, per_seed))}{spread})"


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+")
    parser.add_argument("--out", required=True)
    args = parser.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    families: dict[str, list] = {}
    for run in args.runs:
        config = _read(run, "config.json")
        families.setdefault(config["env"]["name"], []).append((run, config))
    lines = []
    for family, runs in families.items():
        runs.sort(key=lambda rc: rc[1]["algo"])
        for run, config in runs:
            dest = os.path.join(args.out, f"{family}-{config['algo']}")
            os.makedirs(dest, exist_ok=True)
            for file in FILES:
                if os.path.exists(os.path.join(run, file)):
                    shutil.copy(os.path.join(run, file), os.path.join(dest, file))
        plot.plot_runs([os.path.join(args.out, f"{family}-{c['algo']}") for _, c in runs],
                       os.path.join(args.out, f"{family}.png"), overwrite=True)
        threshold = runs[0][1]["pearl"]["threshold"]
        lines += [f"## {family}", "", f"Threshold {threshold:g} (fixed before the runs).", "",
                  "| method | parameters | gradient steps | last eval | split | zero-shot | few-shot after "
                  f"{runs[0][1]['pearl']['adapt_steps']} steps | few-shot first >= threshold at loop step "
                  "| z spread over members / posterior std, per seed |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for run, config in runs:
            evals = _evals(run)
            last = evals[-1]
            params = _read(run, "parameters.json")["total"]
            updates = max(0, last["step"] - config["warmup_steps"]) * config["updates_per_step"]
            for split in SPLITS:
                lines.append(f"| {config['algo']} | {params:,} | {updates:,} | {last['step']} | {split} "
                             f"| {_cell(last['split'][split]['per_seed'])} "
                             f"| {_cell(last['fewshot']['split'][split]['per_seed'])} "
                             f"| {_passing(evals, split, threshold, config['seeds'])} | {_z_spread(last)} |")
        lines += ["", "Few-shot return per evaluation (held-out split, mean ± standard error over seeds):", "",
                  "| loop step | " + " | ".join(f"{c['algo']} {s}" for _, c in runs for s in SPLITS) + " |",
                  "|---|" + "---|" * (2 * len(runs))]
        by_step = [{e["step"]: e for e in _evals(run)} for run, _ in runs]
        for step in sorted(set().union(*by_step)):
            cells = [_cell(t[step]["fewshot"]["split"][s]["per_seed"]) if step in t else "" for t in by_step
                     for s in SPLITS]
            lines.append(f"| {step} | " + " | ".join(cells) + " |")
        lines.append("")
    with open(os.path.join(args.out, "table.md"), "w") as f:
        f.write("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
