"""Issue 16, item 5: the pipeline's intra-op pool, one process against another.

XLA's CPU client sizes its intra-op thread pool once, when the process starts (PJRT_NPROC, else
the cores), and both of the pipeline's host devices run on it. A device waiting at the loop step's
swap holds one of its threads (`pipeline_wait_probe.py`), so one thread more than the cores may
help. Two pool sizes cannot be timed in one process, so this alternates processes: --alternations
times over, `pipeline_ab.py --variants plain,pipeline` with PJRT_NPROC = cores and with cores + 1,
each timing the plain program and the pipeline in R interleaved rounds; the order of the two
alternates (ABBA), as the machine's speed drifts. Ratios across pools are taken between the two
processes of one alternation, run one after the other. Each process's pool is counted among its
threads (XLA names them tf_XLAEigen). With --parts, each process also times the simulation alone
and the update alone (`pipeline_ab.py --parts true`), so that the pool's effect on each part shows.

    python experiments/pool_ab.py [--schedule peer] [--width 256] [--precision f32] [--encoder none]
        [--alternations 3] [--rounds 5] [--steps 200] [--parts] [--out DIR]

Writes DIR/pool-<schedule>-w<W>-<precision>-<encoder>[-parts].{json,md} (default DIR:
experiments/results/bench).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile

from hipjax.bench.timing import _commit, machine_info, ratio_table, write_record
from hipjax.distributed import POOL_VARIABLES, usable_cores

HERE = os.path.dirname(os.path.abspath(__file__))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--schedule", default="peer")
    ap.add_argument("--width", type=int, default=256)
    ap.add_argument("--precision", default="f32")
    ap.add_argument("--encoder", default="none")
    ap.add_argument("--alternations", type=int, default=4, help="even, so that each order runs as often")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--parts", action="store_true", help="also time the simulation alone and the update alone")
    ap.add_argument("--out", default=os.path.join("experiments", "results", "bench"))
    args = ap.parse_args()
    cores = usable_cores()
    pools = (cores, cores + 1)
    config = ["--schedule", args.schedule, "--width", str(args.width), "--precision", args.precision,
              "--encoder", args.encoder, "--rounds", str(args.rounds), "--steps", str(args.steps)]
    stem = f"{args.schedule}-w{args.width}-{args.precision}-{args.encoder}"
    calls = ("plain", "pipeline") + (("simulation alone", "update alone") if args.parts else ())
    ms = {pool: {name: [] for name in calls} for pool in pools}       # per alternation: the process's median
    with tempfile.TemporaryDirectory(prefix="hipjax-pool-") as tmp:
        for a in range(args.alternations):
            for pool in pools if a % 2 == 0 else pools[::-1]:      # ABBA: a drift favours neither
                out = os.path.join(tmp, f"{a}-{pool}")
                env = {k: v for k, v in os.environ.items() if k not in POOL_VARIABLES}
                done = subprocess.run([sys.executable, os.path.join(HERE, "pipeline_ab.py"), *config, "--variants",
                                       "plain,pipeline", "--parts", "true" if args.parts else "false", "--out", out],
                                      env={**env, "PJRT_NPROC": str(pool)}, capture_output=True, text=True)
                if done.returncode != 0:
                    sys.exit(f"pipeline_ab.py failed:\n{done.stderr[-3000:]}")
                with open(os.path.join(out, f"pipeline-{stem}.json")) as f:
                    record = json.load(f)
                assert record["pool_threads_counted"] == pool, record["pool_threads_counted"]
                for name in calls:
                    ms[pool][name].append(statistics.median(record["ms_per_loop_step"][name]))
                print(f"alternation {a} pool {pool}: " + ", ".join(f"{name} {ms[pool][name][-1]:.3f} ms"
                                                                   for name in calls), flush=True)
    low, high = pools
    ratios = {
        f"plain, pool {low} / pipeline, pool {high} (the default run against the pipeline's)":
            (ms[low]["plain"], ms[high]["pipeline"]),
        f"plain, pool {low} / plain, pool {high} (the pool's effect on the plain program)":
            (ms[low]["plain"], ms[high]["plain"]),
        f"pipeline, pool {low} / pipeline, pool {high} (its effect on the pipeline)":
            (ms[low]["pipeline"], ms[high]["pipeline"]),
        f"plain / pipeline, both pool {low} (in one process)": (ms[low]["plain"], ms[low]["pipeline"]),
        f"plain / pipeline, both pool {high} (in one process)": (ms[high]["plain"], ms[high]["pipeline"]),
        **{f"{name}, pool {low} / pool {high}": (ms[low][name], ms[high][name]) for name in calls[2:]}}
    per_alternation = {name: [x / y for x, y in zip(a, b)] for name, (a, b) in ratios.items()}
    command = "python " + " ".join(sys.argv)
    lines = [f"# The pipeline's intra-op pool, process against process ({stem})", "",
             f"`{command}` at commit {_commit()}, {machine_info()['cpu']}, {cores} cores. {args.alternations} "
             f"alternations of two processes (PJRT_NPROC = {low} and {high}, in the order AB, BA, ...), each timing "
             f"K = {args.steps} loop "
             f"steps of the plain program and the pipeline{' and the two parts alone' if args.parts else ''} in "
             f"{args.rounds} interleaved rounds; a process's value is its median.", "",
             "| pool threads | " + " | ".join(f"{name}, ms per loop step per alternation" if i == 0 else name
                                            for i, name in enumerate(calls)) + " |",
             "|---:|" + "---|" * len(calls)]
    for pool in pools:
        lines.append(f"| {pool} | " + " | ".join(" ".join(f"{x:.3f}" for x in ms[pool][name]) for name in calls) + " |")
    lines += [""] + ratio_table(per_alternation, "per alternation")
    text = "\n".join(lines) + "\n"
    print(text)
    write_record(os.path.join(args.out, f"pool-{stem}" + ("-parts" if args.parts else "")), text,
                 {"command": command, "commit": _commit(), "machine": machine_info(), "pools": pools,
                  "ms_per_loop_step": {str(p): v for p, v in ms.items()}, "ratios": per_alternation})


if __name__ == "__main__":
    main()
