"""Issue 16, item 5: what the intra-op pool's threads buy the update and the simulation alone.

Alternates child processes (ABBA) whose XLA CPU pool has each of the given sizes (PJRT_NPROC, one
host device), and in each times K updates alone (`algo.update` on a random batch) and K family
steps alone, interleaved, with the CPU time of every thread of the process over each call. On two
cores the pipeline runs the simulation and the update at once, one per core at best: whether the
update gains from a second thread, and at what CPU cost, says what the pipeline can expect.

    python experiments/update_pool_probe.py [--schedule original] [--width 256] [--precision f32]
        [--encoder auto] [--pools 1,2] [--alternations 4] [--rounds 5] [--steps 200] [--out DIR]

Writes DIR/update_pool-<schedule>-w<W>-<precision>-<encoder>.{json,md} (default DIR:
experiments/results/bench).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys

from hipjax.bench.suite import EXPERIMENT_SCHEDULES  # no backend starts in this process, only in the children


def child(args) -> dict:
    import jax

    import hipjax
    from hipjax import distributed, trainer
    from hipjax.bench import measure, timing
    schedule = EXPERIMENT_SCHEDULES[args.schedule]
    cfg = hipjax.replace(hipjax.Config(), **{**schedule, "sac.hidden": (args.width,) * 2,
                                             "sac.precision": args.precision, "sac.encoder": args.encoder,
                                             "devices": 1})
    program = trainer.build(measure.bench_config(cfg, args.steps))
    key = jax.random.PRNGKey(0)
    run, carry, batch = measure.update_scan(program, args.steps, key)     # no FLOP count: only timed here
    timers = {"update alone": measure.timer(lambda c: run(c, batch), carry),
              "simulation alone": measure.simulation_timer(program, args.steps, key)}
    cpu: dict[str, list] = {}
    counted = {name: timing.with_thread_cpu(t, cpu.setdefault(name, [])) for name, t in timers.items()}
    samples = timing.interleaved(counted, args.rounds)
    per_step = lambda seconds: 1e3 * seconds / args.steps
    return {"pool_threads": distributed.cpu_pool_threads(), "pool_threads_counted": timing.pool_threads_counted(),
            "ms": {n: statistics.median(per_step(s) for s in v) for n, v in samples.items()},
            "cpu_ms": {n: statistics.median(per_step(sum(c for _, c in d.values())) for d in v)
                       for n, v in cpu.items()}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--schedule", default="original", choices=sorted(EXPERIMENT_SCHEDULES))
    ap.add_argument("--width", type=int, default=256)
    ap.add_argument("--precision", default="f32", choices=("f32", "bf16"))
    ap.add_argument("--encoder", default="auto", choices=("auto", "none"))
    ap.add_argument("--pools", default="1,2", help="A,B: the two pool sizes")
    ap.add_argument("--alternations", type=int, default=4, help="even, so that each order runs as often")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--out", default=os.path.join("experiments", "results", "bench"))
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(child(args)))
        return
    from hipjax.bench.timing import _commit, machine_info, ratio_table, write_record
    from hipjax.distributed import POOL_VARIABLES

    pools = tuple(int(p) for p in args.pools.split(","))
    if len(pools) != 2 or min(pools) < 1 or pools[0] == pools[1]:
        ap.error(f"--pools takes two different sizes of at least 1, not {args.pools}")
    results: dict[int, list[dict]] = {p: [] for p in pools}
    for a in range(args.alternations):
        for pool in pools if a % 2 == 0 else pools[::-1]:
            env = {k: v for k, v in os.environ.items() if k not in POOL_VARIABLES}
            done = subprocess.run([sys.executable, os.path.abspath(__file__), "--child", *sys.argv[1:]],
                                  env={**env, "PJRT_NPROC": str(pool)}, capture_output=True, text=True)
            if done.returncode != 0:
                sys.exit(f"child failed:\n{done.stderr[-3000:]}")
            result = json.loads(done.stdout.strip().splitlines()[-1])
            assert result["pool_threads_counted"] == pool, result
            results[pool].append(result)
            print(f"alternation {a} pool {pool}: {result['ms']} CPU {result['cpu_ms']}", flush=True)
    low, high = pools
    names = ("update alone", "simulation alone")
    ratios = {f"{n}, pool {low} / pool {high}": [x["ms"][n] / y["ms"][n] for x, y in zip(results[low], results[high])]
              for n in names}
    command = "python " + " ".join(sys.argv)
    stem = f"{args.schedule}-w{args.width}-{args.precision}-{args.encoder}"
    lines = [f"# The update and the simulation alone under two pool sizes ({stem})", "",
             f"`{command}` at commit {_commit()}, {machine_info()['cpu']}, cpu family/model "
             f"{machine_info().get('cpu_family_model', '')}. {args.alternations} alternations (ABBA) of processes "
             f"with PJRT_NPROC = {low} and {high}, one host device, each timing K = {args.steps} updates and family "
             f"steps in {args.rounds} interleaved rounds; a process's value is its median, in ms per loop step. "
             "CPU: the process's threads together, over the call.", "",
             "| pool threads | " + " | ".join(f"{n}, wall | {n}, CPU" for n in names) + " |",
             "|---:|" + "---|---|" * len(names)]
    for pool in pools:
        lines.append(f"| {pool} | " + " | ".join(
            " ".join(f"{r['ms'][n]:.3f}" for r in results[pool]) + " | " +
            " ".join(f"{r['cpu_ms'][n]:.3f}" for r in results[pool]) for n in names) + " |")
    lines += [""] + ratio_table(ratios, "per alternation")
    text = "\n".join(lines) + "\n"
    print(text)
    write_record(os.path.join(args.out, f"update_pool-{stem}"), text,
                 {"command": command, "commit": _commit(), "machine": machine_info(), "pools": pools,
                  "results": {str(p): v for p, v in results.items()}, "ratios": ratios})


if __name__ == "__main__":
    main()
