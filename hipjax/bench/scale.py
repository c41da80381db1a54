"""The bench's scale rows: a sweep of n values trained in one program against n seeds (one
compile each; the per-run cost), and the same two runs on one and on two devices.

The devices rows run in a subprocess with XLA_FLAGS=--xla_force_host_platform_device_count=2:
host devices are threads of one CPU sharing its cores, so they measure how two device programs use
those cores against one program, not what more hardware would give."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import jax

from hipjax import config as config_lib
from hipjax.bench.measure import program_rates, program_timer
from hipjax.bench.timing import interleaved, median
from hipjax.config import Config
from hipjax.program import Program

SWEPT = "sac.actor_lr"


def sweep_config(cfg: Config, points: int) -> Config:
    """`points` values of the actor's learning rate around the config's, one seed each."""
    values = [cfg.sac.actor_lr * 2.0 ** (i - points // 2) for i in range(points)]
    return config_lib.replace(cfg, seeds=1, sweep=f"{SWEPT}=" + ",".join(f"{v:.6g}" for v in values))


def devices_rows(cfg: Config, repeats: int, timeout_s: float = 1800) -> dict:
    """{"seconds": {1: [...], 2: [...]}, "ratios": [...], ...} of a 2-run program (seeds 2) on one
    and two forced host devices, timed in interleaved rounds in one subprocess."""
    env = {**os.environ, "XLA_FLAGS": (os.environ.get("XLA_FLAGS", "") +
                                       " --xla_force_host_platform_device_count=2").strip()}
    out = subprocess.run([sys.executable, "-m", "hipjax.bench.scale", cfg.to_json(), str(repeats)],
                         env=env, capture_output=True, text=True, timeout=timeout_s)
    if out.returncode != 0:
        return {"skipped": "the devices subprocess failed: " + out.stderr.strip().splitlines()[-1]}
    return json.loads(out.stdout.strip().splitlines()[-1])


def _devices_main(config_json: str, repeats: int) -> None:
    from hipjax import trainer

    cfg = config_lib.replace(Config.from_dict(json.loads(config_json)), seeds=2, sweep=None)
    family = trainer.build(config_lib.replace(cfg, devices=1)).family
    programs = {d: Program(config_lib.replace(cfg, devices=d), family) for d in (1, 2)}
    timers, compiles = {}, {}
    for d, program in programs.items():
        timers[d], compiles[d] = program_timer(program, jax.random.PRNGKey(cfg.seed), with_eval_compile=False)
    samples = interleaved(timers, repeats)
    ratios = [one / two for one, two in zip(samples[1], samples[2])]
    print(json.dumps({"runs": 2, "loop_steps": cfg.chunk_steps, "cores": os.cpu_count(), "devices": jax.device_count(),
                      "seconds": {d: s for d, s in samples.items()}, "ratios": ratios, "ratio": median(ratios),
                      "rates": {d: program_rates(programs[d], samples[d])["env_steps_per_s"] for d in programs},
                      "compile_chunk_s": {d: c["compile_chunk_s"] for d, c in compiles.items()}}))


if __name__ == "__main__":
    _devices_main(sys.argv[1], int(sys.argv[2]))
