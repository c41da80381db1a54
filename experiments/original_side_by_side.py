"""Issue 16, item 3: hipjax beside the original PyTorch code, run on this machine, interleaved.

The original (facebookresearch/mtrl + mtenv) is not part of this repository: it must be set up
apart, with a runner that prints `CHUNK k loop_steps [a,b] wall_s S env_steps_per_s R` per
200 loop steps after warm-up (see experiments/results/README.md, Speed, section 10, for
how the one used here was built). Both programs run multi-task state SAC on walker-walk-friction
(`walker_walk_v0`) at the original's schedule: 4 training envs, one update of 128 samples per
loop step, actor and target every step, alpha0 = 1, action repeat 2, 200 warm-up loop steps.
hipjax runs the command of the issue, once per precision of `--precisions` (f32 and bf16 unless
told), and with `--equal_parameters` once more in the last of them with `--sac.encoder none`:
the original's state SAC has no encoder φ, so that run trains the original's parameter count
(24 -> W -> W -> 12 and 2 x (30 -> W -> W -> 1)):

    python -m hipjax train --env walker_walk_v0 --algo sac --update joint --batch_size 32 \
      --sac.hidden W,W --sac.actor_update_period 1 --sac.target_update_period 1 \
      --sac.init_temperature 1.0 --steps 1200 --warmup_steps 200 --chunk_steps 200 [--sac.precision bf16]

The statistic is the same for both: env-steps/s of each 200-loop-step chunk after warm-up,
leaving out the first one (the original runs 200 updates at once at the end of warm-up, inside
it), and the median of the rest. Each round runs every (program, width) once, in a fixed order;
a ratio is the median of its per-round ratios.

    python experiments/original_side_by_side.py --runner /work/orig/run_original.sh [--rounds 3] [--precisions f32,bf16]
        [--equal_parameters] [--pipeline]

--pipeline adds hipjax with the one-step policy lag on two host devices (`--policy_lag true --pipeline
true`): the same loop steps, updates and batches, the acting policy one update behind the data.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time

from hipjax.bench.timing import _commit, machine_info

WARMUP, CHUNK = 200, 200
CHUNK_LINE = re.compile(r"^CHUNK (\d+) loop_steps \[(\d+),(\d+)\] wall_s ([0-9.]+) env_steps_per_s ([0-9.]+)")


PIPELINE_FLAGS = ["--policy_lag", "true", "--pipeline", "true"]
TWO_HOST_DEVICES = "--xla_force_host_platform_device_count=2"


def hipjax_command(width: int, precision: str, steps: int, out: str, encoder: str = "auto",
                   pipelined: bool = False) -> list[str]:
    return [sys.executable, "-m", "hipjax", "train", "--env", "walker_walk_v0", "--algo", "sac",
            "--update", "joint", "--batch_size", "32", "--sac.hidden", f"{width},{width}",
            "--sac.actor_update_period", "1", "--sac.target_update_period", "1",
            "--sac.init_temperature", "1.0", "--steps", str(steps), "--warmup_steps", str(WARMUP),
            "--chunk_steps", str(CHUNK), "--sac.precision", precision, "--sac.encoder", encoder, "--out", out
            ] + (PIPELINE_FLAGS if pipelined else [])


def hipjax_chunk_rates(width: int, precision: str, steps: int, encoder: str = "auto",
                       pipelined: bool = False) -> list[float]:
    """env-steps/s of the chunks that end after warm-up + one chunk, from metrics.jsonl. Pipelined:
    the one-step policy lag on two host devices (`--pipeline`), in a process that has them."""
    env = dict(os.environ)
    if pipelined:
        env["XLA_FLAGS"] = f"{env.get('XLA_FLAGS', '')} {TWO_HOST_DEVICES}".strip()
    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "run")
        subprocess.run(hipjax_command(width, precision, steps, out, encoder, pipelined), check=True,
                       stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env)
        with open(os.path.join(out, "metrics.jsonl")) as f:
            rows = [json.loads(line) for line in f]
    return [r["env_steps_per_s"] for r in rows if r["step"] > WARMUP + CHUNK]


def original_chunk_rates(runner: str, width: int, steps: int) -> tuple[list[float], str]:
    """The runner's chunks after the first (chunk 0 holds the warm-up burst), and its torch line."""
    done = subprocess.run([runner, str(width), str(steps)], check=True, capture_output=True, text=True)
    rates = [float(m.group(5)) for m in map(CHUNK_LINE.match, done.stdout.splitlines()) if m and int(m.group(1)) > 0]
    torch = " ".join(line for line in done.stdout.splitlines() if line.startswith("TORCH_"))
    if not rates:
        raise RuntimeError(f"{runner} printed no CHUNK lines after chunk 0:\n{done.stdout[-2000:]}")
    return rates, torch


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runner", default=os.environ.get("HIPJAX_ORIGINAL_RUNNER", "/work/orig/run_original.sh"))
    ap.add_argument("--widths", default="1024,256")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--steps", type=int, default=1200)
    ap.add_argument("--precisions", default="f32,bf16",
                    help="hipjax's --sac.precision values, one program each (f32 alone on a CPU without bf16 units)")
    ap.add_argument("--equal_parameters", action="store_true",
                    help="also run hipjax without φ (--sac.encoder none), the original's parameter count, in the "
                         "last of --precisions")
    ap.add_argument("--pipeline", action="store_true",
                    help="also run hipjax pipelined (--policy_lag true --pipeline true, two host devices) in each of "
                         "--precisions, and (with --equal_parameters) without φ in the last")
    args = ap.parse_args()
    widths = [int(w) for w in args.widths.split(",")]
    precisions = args.precisions.split(",")
    last = precisions[-1]
    programs = (["original"] + [f"hipjax {p}" for p in precisions]
                + ([f"hipjax {last} no-φ"] if args.equal_parameters else [])
                + ([f"hipjax {p} pipelined" for p in precisions] if args.pipeline else [])
                + ([f"hipjax {last} no-φ pipelined"] if args.pipeline and args.equal_parameters else []))
    medians = {(p, w): [] for p in programs for w in widths}
    torch_line = ""
    print(f"# {' '.join(sys.argv)}\n# commit {_commit()}, {time.strftime('%Y-%m-%d %H:%M %Z')}\n"
          f"# machine {json.dumps(machine_info())}")
    print(f"# {args.rounds} rounds, {args.steps} loop steps per run, widths {widths}; "
          f"statistic: median env-steps/s of the chunks ending after loop step {WARMUP + CHUNK}", flush=True)
    for r in range(args.rounds):
        for w in widths:
            for p in programs:
                t0 = time.perf_counter()
                if p == "original":
                    rates, torch_line = original_chunk_rates(args.runner, w, args.steps)
                else:
                    rates = hipjax_chunk_rates(w, p.split()[1], args.steps, "none" if "no-φ" in p else "auto",
                                               pipelined="pipelined" in p)
                medians[p, w].append(statistics.median(rates))
                print(f"round {r} width {w:4d} {p:12s} chunks {' '.join(f'{x:.1f}' for x in rates)} "
                      f"median {medians[p, w][-1]:.1f} ({time.perf_counter() - t0:.0f} s)", flush=True)
    print(f"\noriginal: {torch_line}")
    hipjax_programs = programs[1:]
    print("\n| width | " + " | ".join(programs) + " | "
          + " | ".join(f"{p[7:]} / original" for p in hipjax_programs) + " |")
    print("|---:|" + "---:|" * len(programs) + "---|" * len(hipjax_programs))
    cell = lambda xs: f"{statistics.median(xs):.0f} ({min(xs):.0f}–{max(xs):.0f})"
    ratio = lambda xs: f"**{statistics.median(xs):.2f}×** ({min(xs):.2f}–{max(xs):.2f})"
    for w in widths:
        o = medians["original", w]
        ratios = [[x / y for x, y in zip(medians[p, w], o)] for p in hipjax_programs]
        print(f"| {w} | " + " | ".join(cell(medians[p, w]) for p in programs) + " | "
              + " | ".join(ratio(r) for r in ratios) + " |")


if __name__ == "__main__":
    main()
