"""Issue 16, item 5: the one-step policy lag on two host devices (`pipeline`), A/B in one process.

The process makes two host devices (XLA_FLAGS=--xla_force_host_platform_device_count=2, set here
before JAX starts) and times, in interleaved rounds, K loop steps of three training chunks of one
config, one seed, all updates after a warm-up chunk:
- plain: the default program, on one device;
- lag: `policy_lag=True` on one device (its chunk compiler options, region analysis);
- pipeline: `policy_lag=True, pipeline=True`: device 0 acts and steps the envs while device 1 updates.
Beside them, on device 0, the simulation alone (the bench's simulation ceiling: K family steps of
random actions) and the update alone (K updates on a random batch): a loop step cannot beat the
slower of the two.

Schedules: `original` (walker_walk_v0 at the original's: one joint update of 4 x 32 rows per loop
step, actor and target every step), `peer` (walker_run_v1 at Brax's SAC schedule, the bench's
"program, peer schedule"), `paper` (walker_run_v1 at the config's defaults).

    python experiments/pipeline_ab.py [--schedule original] [--width 256] [--precision bf16]
        [--encoder auto] [--steps 200] [--rounds 7] [--out DIR]

Writes DIR/pipeline-<schedule>-w<W>-<precision>-<encoder>.{json,md} (default DIR:
experiments/results/bench).
"""

from __future__ import annotations

import os

os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=2".strip()

import argparse
import statistics
import sys

import jax

import hipjax
from hipjax import distributed, trainer
from hipjax.bench import measure, timing
from hipjax.bench.suite import EXPERIMENT_SCHEDULES as SCHEDULES

VARIANTS = {"plain": {}, "lag": {"policy_lag": True}, "pipeline": {"policy_lag": True, "pipeline": True}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--schedule", default="original", choices=sorted(SCHEDULES))
    ap.add_argument("--width", type=int, default=256)
    ap.add_argument("--precision", default="bf16", choices=("f32", "bf16"))
    ap.add_argument("--encoder", default="auto", choices=("auto", "none"))
    ap.add_argument("--steps", type=int, default=200, help="K, loop steps per timed call")
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--variants", default=",".join(VARIANTS), help="which of " + ",".join(VARIANTS))
    ap.add_argument("--parts", default="true", choices=("true", "false"), help="time the simulation and update alone")
    ap.add_argument("--out", default=os.path.join("experiments", "results", "bench"))
    args = ap.parse_args()
    variants = {name: VARIANTS[name] for name in args.variants.split(",")}
    if args.parts == "true" and "plain" not in variants:
        ap.error("--parts true times the plain program's parts: add plain to --variants")
    base = hipjax.replace(hipjax.Config(), **{**SCHEDULES[args.schedule], "sac.hidden": (args.width,) * 2,
                                              "sac.precision": args.precision, "sac.encoder": args.encoder,
                                              "devices": 1})
    key = jax.random.PRNGKey(0)
    timers, compiles, programs = {}, {}, {}
    for name, overrides in variants.items():
        programs[name] = trainer.build(measure.bench_config(hipjax.replace(base, **overrides), args.steps))
        timers[name], compiles[name] = measure.program_timer(programs[name], key, with_eval_compile=False)
        print(f"{name:<10} chunk compile {compiles[name]['compile_chunk_s']:.1f} s", flush=True)
    first = next(iter(programs.values()))
    if args.parts == "true":
        timers["simulation alone"] = measure.simulation_timer(programs["plain"], args.steps, key)
        timers["update alone"] = measure.update_timer(programs["plain"], args.steps, key)[0]
    samples = timing.interleaved(timers, args.rounds)
    ms = {n: [1e3 * s / args.steps for s in v] for n, v in samples.items()}
    ratio = lambda a, b: [x / y for x, y in zip(a, b)]
    per_round = {f"{a} / {b}": ratio(ms[a], ms[b]) for a, b in (("plain", "lag"), ("plain", "pipeline"),
                                                                ("lag", "pipeline")) if a in ms and b in ms}
    if "simulation alone" in ms:
        parts = list(zip(ms["simulation alone"], ms["update alone"]))
        if "pipeline" in ms:
            per_round["max(simulation, update) / pipeline"] = [max(s, u) / p
                                                               for (s, u), p in zip(parts, ms["pipeline"])]
        if "plain" in ms:
            per_round["(simulation + update) / plain"] = [(s + u) / p for (s, u), p in zip(parts, ms["plain"])]
    members = len(first.train_members)
    pool = distributed.cpu_pool_threads()
    command = "python " + " ".join(sys.argv)
    lines = [f"# The pipeline beside the plain and the lagged program ({args.schedule} schedule, width {args.width}, "
             f"{args.precision}, encoder {args.encoder})", "",
             f"`{command}` at commit {timing._commit()}, {timing.machine_info()['cpu']}, "
             f"{jax.device_count()} host devices, an intra-op pool of {pool} threads on {distributed.usable_cores()} "
             f"cores. K = {args.steps} loop steps per call, {args.rounds} interleaved rounds, {members} training "
             "members, one seed.", "",
             "| call | ms per loop step, median (min-max) | env-steps/s at the median |", "|---|---|---:|"]
    for n, v in ms.items():
        lines.append(f"| {n} | {timing.spread(v)} | "
                     f"{1e3 * members / statistics.median(v):.0f} |")
    lines += [""] + timing.ratio_table(per_round, "rounds")
    text = "\n".join(lines) + "\n"
    print(text)
    record = {"command": command, "commit": timing._commit(), "machine": timing.machine_info(),
              "schedule": args.schedule, "width": args.width, "precision": args.precision, "encoder": args.encoder,
              "K": args.steps, "rounds": args.rounds, "members": members, "pool_threads": pool,
              "pool_threads_counted": timing.pool_threads_counted(), "compile_s": compiles,
              "ms_per_loop_step": ms, "ratios_per_round": per_round}
    timing.write_record(os.path.join(args.out, f"pipeline-{args.schedule}-w{args.width}-{args.precision}-"
                                                f"{args.encoder}"), text, record)


if __name__ == "__main__":
    main()
