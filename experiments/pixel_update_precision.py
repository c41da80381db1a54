"""Issue 16: does bf16 speed up a pixel agent's whole update? float32 and bf16, interleaved.

The pixel encoder's convolutions gain nothing from bf16 on a CPU (experiments/results/README.md,
Speed, sections 9 and 13), while its MLP heads do. This times N updates of each algorithm's
`algo.update` alone, in one scan on a random batch (hipjax.bench.update_timer, the bench's update
ceiling), with `--env.obs pixels`, in both precisions, in interleaved rounds.

    python experiments/pixel_update_precision.py [--algos sac,hipbmdp] [--image_size 64] [--batch_size 128]
        [--updates 5] [--rounds 5]
"""

from __future__ import annotations

import argparse

import jax

import hipjax
from hipjax import trainer
from hipjax.bench import measure, timing


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--env", default="cartpole_swingup_v0")
    ap.add_argument("--algos", default="sac")
    ap.add_argument("--image_size", type=int, default=64)
    ap.add_argument("--batch_size", type=int, default=128)
    ap.add_argument("--updates", type=int, default=5)
    ap.add_argument("--rounds", type=int, default=5)
    args = ap.parse_args()
    timers = {}
    for algo in args.algos.split(","):
        for precision in ("f32", "bf16"):
            config = hipjax.replace(hipjax.Config(), algo=algo, batch_size=args.batch_size, **{
                "env.name": args.env, "env.obs": "pixels", "env.image_size": args.image_size,
                "sac.precision": precision})
            program = trainer.build(measure.bench_config(config, args.updates))
            timers[algo, precision], info = measure.update_timer(program, args.updates, jax.random.PRNGKey(0))
            print(f"compiled {algo} {precision}: batch {info['batch_shape']}, "
                  f"{info['flops_per_update'] / 1e9:.1f} GFLOP per update", flush=True)
    samples = timing.interleaved(timers, args.rounds)
    m = timing.machine_info()
    print(f"\n{m['cpu']}, {m['cores']} cores, bf16 units: {m['bf16_units']}, commit {m['commit']}; {args.env} pixels "
          f"{args.image_size}x{args.image_size}, batch {args.batch_size}, {args.updates} updates per call, "
          f"{args.rounds} interleaved rounds\n")
    print("| algorithm | f32 s per update | bf16 s per update | f32 / bf16 per round: median (range) |")
    print("|---|---:|---:|---|")
    for algo in args.algos.split(","):
        f32, bf16 = ([s / args.updates for s in samples[algo, p]] for p in ("f32", "bf16"))
        ratio = [a / b for a, b in zip(f32, bf16)]
        print(f"| {algo} | {timing.median(f32):.3f} | {timing.median(bf16):.3f} | {timing.median(ratio):.2f} "
              f"({min(ratio):.2f}-{max(ratio):.2f}) |")


if __name__ == "__main__":
    main()
