"""Why the pipeline costs where the update dominates (issue 16, item 5): does a device that waits at
a `ppermute` slow the other device's update?

In a process with two host devices, K SAC updates at the original's schedule (walker_walk_v0, one
joint update of 4 x 32 rows, actor and target every step) at width W, timed in interleaved rounds:
- on one device alone (the bench's update ceiling);
- on device 1 of two, device 0 idle (its branch of a `lax.cond` does nothing), no exchange;
- the same, with device 0 meeting device 1 at a `ppermute` of one scalar after every update, as
  the pipeline's simulator does once it has stepped the envs.
Beside each, the CPU time each thread of the process used (`timing.with_thread_cpu`): whether the
waiting device spins, and whether the update alone works on both cores.

    python experiments/pipeline_wait_probe.py [--width 1024] [--precision f32] [--updates 50] [--rounds 5]

Prints ms per update (median of the rounds) and writes
<--out>/pipeline_wait-w<W>-<precision>-pool<N>.txt, N the intra-op pool's threads (PJRT_NPROC, else the
cores: the process's environment sets it).
"""

from __future__ import annotations

import os

os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=2".strip()

import argparse
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

import hipjax
from hipjax import distributed, trainer
from hipjax.bench import measure, timing
from hipjax.bench.precision import ORIGINAL_SCHEDULE


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--width", type=int, default=1024)
    ap.add_argument("--precision", default="f32", choices=("f32", "bf16"))
    ap.add_argument("--updates", type=int, default=50)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--out", default=os.path.join("experiments", "results", "bench"))
    args = ap.parse_args()
    n = args.updates
    base = hipjax.replace(hipjax.Config(), **{"env.name": "walker_walk_v0", **ORIGINAL_SCHEDULE, "devices": 1,
                                              "sac.hidden": (args.width,) * 2, "sac.precision": args.precision})
    program = trainer.build(measure.bench_config(base, n))
    algo = program.algo
    run, (agent, key), batch = measure.update_scan(program, n, jax.random.PRNGKey(0))
    mesh = Mesh(np.array(jax.devices()[:2]), ("pipe",))
    no_metrics = jax.tree.map(lambda m: jnp.zeros(m.shape, m.dtype),
                              jax.eval_shape(lambda: algo.update(agent, batch, key, jnp.int32(0))[1]))

    def on_device_1(exchange: bool):
        def chunk(agent, key):
            learner = jax.lax.axis_index("pipe") == 1

            def body(carry, i):
                agent, key = carry
                key, k = jax.random.split(key)
                agent, _ = jax.lax.cond(learner, lambda a: algo.update(a, batch, k, i), lambda a: (a, no_metrics),
                                        agent)
                if exchange:
                    sent = jax.lax.ppermute(agent.log_alpha, "pipe", [(1, 0)])
                    agent = agent.replace(log_alpha=jnp.where(learner, agent.log_alpha, sent))
                return (agent, key), None

            return jax.lax.scan(body, (agent, key), jnp.arange(n))[0]

        fn = jax.jit(jax.shard_map(chunk, mesh=mesh, in_specs=P(), out_specs=P(), check_vma=False))
        state = [jax.block_until_ready(fn(*jax.device_put((agent, key), NamedSharding(mesh, P()))))]

        def call() -> float:
            t0 = time.perf_counter()
            state[0] = jax.block_until_ready(fn(*state[0]))
            return time.perf_counter() - t0

        return call

    timers = {"on device 1, device 0 idle, no exchange": on_device_1(False),
              "on device 1, device 0 waiting at a ppermute each update": on_device_1(True)}
    timers["on one device alone"] = timing.timer(lambda c: run(c, batch), (agent, key))     # donates `agent`
    cpu: dict[str, list] = {name: [] for name in timers}
    pool = distributed.cpu_pool_threads()
    samples = timing.interleaved({name: timing.with_thread_cpu(call, cpu[name]) for name, call in timers.items()},
                                 args.rounds)
    lines = [f"# python {' '.join(sys.argv)}", f"# commit {timing._commit()}; {timing.machine_info()['cpu']}, "
             f"{jax.device_count()} host devices, {distributed.usable_cores()} cores, an intra-op pool of {pool} "
             "threads; "
             f"{n} updates per call, "
             f"{args.rounds} interleaved rounds",
             "# CPU: user + system seconds of each thread during the call (/proc/self/task), per update; the "
             "threads that used at least 1 ms per update, busiest first"]
    for name, seconds in samples.items():
        ms = [1e3 * s / n for s in seconds]
        last = cpu[name][-1]
        per_thread = {t: statistics.median(1e3 * r.get(t, ("", 0.0))[1] / n for r in cpu[name]) for t in last}
        total = statistics.median(1e3 * sum(c for _, c in r.values()) / n for r in cpu[name])
        busy = sorted((t for t in per_thread if per_thread[t] >= 1.0), key=lambda t: -per_thread[t])
        lines.append(f"{name:<56} ms per update: median {statistics.median(ms):.2f} "
                     f"(rounds {' '.join(f'{x:.2f}' for x in ms)}); CPU ms per update {total:.2f}: "
                     + ", ".join(f"{last[t][0]} {per_thread[t]:.1f}" for t in busy))
    text = "\n".join(lines) + "\n"
    print(text)
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, f"pipeline_wait-w{args.width}-{args.precision}-pool{pool}.txt"), "w") as f:
        f.write(text)


if __name__ == "__main__":
    main()
