"""Per-program XLA compiler options, A/B in one process: each option set's compile time and speed.

walker_run_v1 SAC (by default), 4 training members, batch 4 x 128, no encoder φ, one seed, K loop
steps per call (all updates after a warm-up chunk). The training chunk is compiled once per
variant, ahead of time, with `compile(compiler_options=...)`: the options reach that program only.
The evaluation is compiled per variant too, for its compile time. The chunks are then timed in
interleaved rounds (`hipjax.bench.interleaved`); each ratio is the default's seconds over the
variant's within a round (> 1: the variant is faster).

    python experiments/xla_options_ab.py [--width 256] [--rounds 5] [--steps 100] [--env walker_run_v1]
        [--variant NAME=OPTION:VALUE[,OPTION:VALUE]] ...

Without --variant it compares the default with `xla_cpu_use_fusion_emitters=false`. Writes
DIR/xla_options-<env>-w<W>.json (default DIR: experiments/results/bench).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import jax
import numpy as np

import hipjax
from hipjax import bench, trainer
from hipjax.bench import timing

DEFAULT_VARIANTS = ["elemental emitters=xla_cpu_use_fusion_emitters:false"]


def parse_variant(text: str) -> tuple[str, dict]:
    name, _, options = text.partition("=")
    parsed = {}
    for item in options.split(","):
        option, colon, value = item.partition(":")
        if not (name and option and colon):
            raise SystemExit(f"--variant {text!r}: expected NAME=OPTION:VALUE[,OPTION:VALUE], "
                             "e.g. 'region=xla_cpu_copy_insertion_use_region_analysis:true'")
        parsed[option] = {"true": True, "false": False}.get(value.lower(), value)
    return name, parsed


def build(env: str, width: int, steps: int, **overrides):
    """The A/B's program: SAC without φ at `width`, one seed, K = `steps` loop steps a chunk, all
    updates after the first loop step."""
    return trainer.build(hipjax.replace(hipjax.Config(), **{
        "env.name": env, "algo": "sac", "sac.encoder": "none", "sac.hidden": (width,) * 2,
        "chunk_steps": steps, "steps": steps, "eval_every": steps, "checkpoint_every": steps,
        "warmup_steps": 1, **overrides}))


def compiled_timer(program, options, *, evaluation: bool = True):
    """A timer of the training chunk compiled with `options` (the untimed first call warms up),
    and the compile seconds of the chunk and, if asked, of the evaluation."""
    state = program.init(jax.random.PRNGKey(0))
    t0 = time.perf_counter()
    chunk = program.train_chunk.lower(state).compile(compiler_options=options)
    compile_s = {"chunk_s": time.perf_counter() - t0}
    if evaluation:
        t1 = time.perf_counter()
        program.evaluate.lower(state).compile(compiler_options=options)
        compile_s["evaluation_s"] = time.perf_counter() - t1
    return bench.timer(lambda s: chunk(s)[0], state), compile_s


def speedups(samples: dict[str, list[float]], baseline: str, steps: int) -> dict:
    """Per round, the baseline's seconds over each variant's (> 1: faster), printed with the
    best ms per loop step."""
    ms = {n: [1e3 * s / steps for s in v] for n, v in samples.items()}
    ratios = {n: [b / s for b, s in zip(samples[baseline], v)] for n, v in samples.items()}
    for name, r in ratios.items():
        print(f"{name:<30} speed-up median {np.median(r):.3f} ({min(r):.2f}-{max(r):.2f}), "
              f"best {min(ms[name]):.2f} ms per loop step", flush=True)
    return {"ms_per_loop_step": ms, f"speedup_over_{baseline.replace(' ', '_')}": ratios}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--width", type=int, default=256)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--env", default="walker_run_v1")
    ap.add_argument("--variant", action="append", help="NAME=OPTION:VALUE[,OPTION:VALUE]")
    ap.add_argument("--out", default="experiments/results/bench")
    args = ap.parse_args()
    variants = {"default": {}, **dict(parse_variant(v) for v in args.variant or DEFAULT_VARIANTS)}
    program = build(args.env, args.width, args.steps)
    timers, compiles = {}, {}
    for name, options in variants.items():
        timers[name], compiles[name] = compiled_timer(program, options or None)
        print(f"{name:<24} compile: chunk {compiles[name]['chunk_s']:.1f} s, "
              f"evaluation {compiles[name]['evaluation_s']:.1f} s", flush=True)
    samples = bench.interleaved(timers, args.rounds)
    record = {"command": "python " + " ".join(sys.argv), "machine": timing.machine_info(), "env": args.env,
              "width": args.width, "K": args.steps, "rounds": args.rounds, "variants": variants,
              "compile_s": compiles, **speedups(samples, "default", args.steps)}
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, f"xla_options-{args.env}-w{args.width}.json"), "w") as f:
        json.dump(record, f, indent=1)


if __name__ == "__main__":
    main()
