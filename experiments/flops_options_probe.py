"""FLOP counts and compile seconds of the update ceiling's two one-update compiles (walker_run_v1 SAC, width 256,
no φ, the bench's K = 250 config) under XLA's defaults, LLVM level 0, and level 0 with the elemental emitters,
in 2 rounds whose order alternates.

    python experiments/flops_options_probe.py

Run once (2026-12-25, Zen 5) from /tmp as a probe, then committed with only its layout changed for the
linter; its output: experiments/results/bench/amd_epyc_zen5/flops_options.txt."""
import time

import jax
import jax.numpy as jnp

import hipjax
from hipjax import config as config_lib
from hipjax import trainer
from hipjax.bench import measure

cfg = config_lib.replace(hipjax.Config(), **{"env.name": "walker_run_v1", "algo": "sac", "sac.encoder": "none"})
program = trainer.build(measure.bench_config(cfg, 250))
algo = program.algo
run, (agent, k_run), batch = measure.update_scan(program, 10, jax.random.PRNGKey(0))
OPTIONS = {"default": {}, "level 0": {"xla_backend_optimization_level": 0},
           "level 0 + elemental emitters": {"xla_backend_optimization_level": 0, "xla_cpu_use_fusion_emitters": False}}
order = list(OPTIONS)
for rnd in range(2):
    for name in (order if rnd == 0 else order[::-1]):
        seconds, counts = 0.0, []
        for s in range(2):
            # a new function each time (tag), so that no compile comes from JAX's cache
            step = jax.jit(lambda a, b, k, s=s, tag=(rnd, name): algo.update(a, b, k, jnp.int32(s)))
            lowered = step.lower(agent, batch, k_run)
            t0 = time.perf_counter()
            c = lowered.compile(compiler_options=OPTIONS[name])
            seconds += time.perf_counter() - t0
            ca = c.cost_analysis()
            ca = ca[0] if isinstance(ca, (list, tuple)) else ca
            counts.append((ca["flops"], ca.get("bytes accessed")))
        print(f"round {rnd} {name:30s} {seconds:5.2f} s  (flops, bytes) per loop step {counts}", flush=True)
