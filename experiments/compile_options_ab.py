"""The suite's compiles under per-compile XLA options, interleaved in one process.

    .venv/bin/python experiments/compile_options_ab.py [--rounds 5] \
        [--variant 'split1=xla_cpu_parallel_codegen_split_count:1' ...]

Lowers tests/test_program.py's TINY program (its init, training chunk and evaluation) once, at
the suite's XLA_FLAGS (tests/conftest.py's, before the option under test), then compiles the
three again and again, each variant in turn ("base": none of the options), and prints each
round's wall and process CPU seconds and the CPU ratio of each variant to the base. Per-compile options
(`Lowered.compile(compiler_options=...)`) let both sides share one process and one machine speed;
a dump option that no compile reads differs per round, so that none is served from JAX's
in-memory executable cache. CPU time is what the suite pays: its two workers fill both cores.
"""

import argparse
import os
import resource
import sys
import time

os.environ["XLA_FLAGS"] = "--xla_backend_optimization_level=0 --xla_cpu_use_fusion_emitters=false"
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests"))

import jax
from xla_options_ab import parse_variant  # experiments/, the script's folder

from hipjax import trainer


def _cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--variant", action="append", default=None,
                        help="NAME=OPTION:VALUE[,OPTION:VALUE]; default: split1 (parallel codegen off)")
    args = parser.parse_args()
    variants = dict([("base", {})] + [parse_variant(v) for v in
                                       (args.variant or ["split1=xla_cpu_parallel_codegen_split_count:1"])])
    from test_program import TINY

    program = trainer.build(TINY)
    state = jax.eval_shape(program._init, jax.random.PRNGKey(0))
    lowered = [jax.jit(fn).trace(arg).lower() for fn, arg in
               ((program._init, jax.random.PRNGKey(0)), (program._train_chunk, state), (program._evaluate, state))]
    cpu = {name: [] for name in variants}
    for r in range(args.rounds):
        for name, options in variants.items():
            c0, t0 = _cpu_s(), time.perf_counter()
            for one in lowered:
                one.compile(compiler_options={**options, "xla_dump_max_hlo_modules": 1000 + r})
            cpu[name].append(_cpu_s() - c0)
            print(f"round {r} {name}: wall {time.perf_counter() - t0:.2f} s, cpu {cpu[name][-1]:.2f} s", flush=True)
    first = next(iter(variants))
    for name in variants:
        ratios = sorted(b / a for a, b in zip(cpu[first], cpu[name]))
        print(f"{name} {variants[name]}: cpu / {first} per round, sorted {[round(x, 3) for x in ratios]}, "
              f"median {ratios[len(ratios) // 2]:.3f}")


if __name__ == "__main__":
    main()
