"""Issue 16, item 5: XLA options for the training chunk alone, A/B in one process.

One config's training chunk is compiled once with its own options (`Program.chunk_compiler_options`)
and once more per option set named here, added to them, and the compiled chunks are timed in
interleaved rounds (K loop steps, all updates, one seed). A ratio is taken within a round, so the
machine's drift meets every set alike. Above 1: the set's chunk is the faster.

An option set is `name=value[,name=value...]`; an empty value is an empty string (as
`xla_cpu_experimental_ynn_fusion_type=` turns XLA's YNN library fusions off). An option may move
float rounding, not the arithmetic: the record gives, per set, the largest relative difference of
the agent after one `algo.update` compiled with the set's options, against the default's. (After a
whole chunk that difference says nothing: the walker's physics and the policy amplify rounding.)

    python experiments/compiler_options_ab.py [--schedule original] [--width 256] [--precision f32]
        [--encoder auto] [--rounds 8] [--steps 200] [--out DIR] SET [SET ...]

Writes DIR/compiler_options-<schedule>-w<W>-<precision>-<encoder>.{json,md} (default DIR:
experiments/results/bench).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys

import jax
import numpy as np

import hipjax
from hipjax import trainer
from hipjax.bench import measure, timing
from hipjax.bench.suite import EXPERIMENT_SCHEDULES as SCHEDULES


def option_set(text: str) -> dict:
    """`a=1,b=true,c=` as XLA compile options: booleans and integers typed, the rest strings."""
    options = {}
    for item in text.split(","):
        name, sep, value = item.partition("=")
        if not sep or not name:
            raise SystemExit(f"compiler_options_ab: {item!r} is not name=value")
        options[name] = {"true": True, "false": False}.get(value, int(value) if value.lstrip("-").isdigit() else value)
    return options


def one_update(program, key, options: dict | None):
    """The agent after one `algo.update` on a random batch, compiled with `options`."""
    run, carry, batch = measure.update_scan(program, 1, key)
    return jax.device_get(run.lower(carry, batch).compile(compiler_options=options or None)(carry, batch)[0])


def largest_difference(a, b) -> float:
    """The largest |a - b| / (1 + |b|) over the floating leaves of two states."""
    worst = 0.0
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        x, y = np.asarray(x), np.asarray(y)
        if np.issubdtype(y.dtype, np.floating) and y.size:
            worst = max(worst, float(np.max(np.abs(x - y) / (1.0 + np.abs(y)))))
    return worst


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("sets", nargs="+", help="option sets, each name=value[,name=value...]")
    ap.add_argument("--schedule", default="original", choices=sorted(SCHEDULES))
    ap.add_argument("--width", type=int, default=256)
    ap.add_argument("--precision", default="f32", choices=("f32", "bf16"))
    ap.add_argument("--encoder", default="auto", choices=("auto", "none"))
    ap.add_argument("--steps", type=int, default=200, help="K, loop steps per timed call")
    ap.add_argument("--rounds", type=int, default=8)
    ap.add_argument("--out", default=os.path.join("experiments", "results", "bench"))
    args = ap.parse_args()
    sets = {"default": {}, **{text: option_set(text) for text in args.sets}}
    cfg = hipjax.replace(hipjax.Config(), **{**SCHEDULES[args.schedule], "sac.hidden": (args.width,) * 2,
                                             "sac.precision": args.precision, "sac.encoder": args.encoder,
                                             "devices": 1})
    program = trainer.build(measure.bench_config(cfg, args.steps))
    key = jax.random.PRNGKey(0)
    lowered = program.train_chunk.lower(program.init(key))
    timers, compiles, differences = {}, {}, {}
    own = program.chunk_compiler_options() or {}
    reference = one_update(program, key, own)
    for name, extra in sets.items():
        options = {**own, **extra}
        chunk = lowered.compile(compiler_options=options or None)
        compiles[name] = options
        differences[name] = largest_difference(one_update(program, key, options), reference)
        timers[name], _ = measure.program_timer(program, key, with_eval_compile=False, chunk=chunk)
        print(f"{name}: compiled; one update's largest relative difference {differences[name]:.2e}", flush=True)
    samples = timing.interleaved(timers, args.rounds)
    ms = {n: [1e3 * s / args.steps for s in v] for n, v in samples.items()}
    per_round = {f"default / {n}": [a / b for a, b in zip(ms["default"], v)] for n, v in ms.items() if n != "default"}
    members = len(program.train_members)
    command = "python " + " ".join(sys.argv)
    lines = [f"# The training chunk under per-program XLA options ({args.schedule} schedule, width {args.width}, "
             f"{args.precision}, encoder {args.encoder})", "",
             f"`{command}` at commit {timing._commit()}, {timing.machine_info()['cpu']}, "
             f"cpu family/model {timing.machine_info().get('cpu_family_model', '')}. "
             f"K = {args.steps} loop steps per call, "
             f"{args.rounds} interleaved rounds, {members} training members, one seed. Each set is added to the "
             "chunk's own options.", "",
             "| options | ms per loop step, median (min-max) | env-steps/s at the median | one update's largest "
             "relative difference |", "|---|---|---:|---:|"]
    for n, v in ms.items():
        lines.append(f"| {n} | {timing.spread(v)} | "
                     f"{1e3 * members / statistics.median(v):.0f} | {differences[n]:.1e} |")
    lines += [""] + timing.ratio_table(per_round, "rounds")
    text = "\n".join(lines) + "\n"
    print(text)
    record = {"command": command, "commit": timing._commit(), "machine": timing.machine_info(),
              "schedule": args.schedule, "width": args.width, "precision": args.precision, "encoder": args.encoder,
              "K": args.steps, "rounds": args.rounds, "members": members, "options": compiles,
              "largest_relative_difference": differences, "ms_per_loop_step": ms, "ratios_per_round": per_round}
    timing.write_record(os.path.join(args.out, f"compiler_options-{args.schedule}-w{args.width}-{args.precision}-"
                                                f"{args.encoder}"), text, record)


if __name__ == "__main__":
    main()
