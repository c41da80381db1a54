"""What one jnp op outside a jit costs: its lowering and its XLA compile, per new shape.

    python experiments/eager_op_cost.py [XLA_FLAG ...]

Lowers and compiles `a + 1.0` on 200 new shapes, with the test suite's XLA flags (LLVM level 0,
the elemental emitters) plus any given, and prints the mean of each. Each eager op on a new shape
pays this once; the compile census (experiments/compile_census.py) counts how often the suite does.
"""

import os
import sys
import time

os.environ["XLA_FLAGS"] = ("--xla_backend_optimization_level=0 --xla_cpu_use_fusion_emitters=false "
                           + " ".join(sys.argv[1:]))

import jax  # after XLA_FLAGS: read once, at import
import jax.numpy as jnp

SHAPES = 200


def main():
    lower = compile_ = 0.0
    for n in range(1, SHAPES + 1):
        x = jax.ShapeDtypeStruct((n, 3), jnp.float32)
        t0 = time.perf_counter()
        lowered = jax.jit(lambda a: a + 1.0).lower(x)
        t1 = time.perf_counter()
        lowered.compile()
        lower, compile_ = lower + t1 - t0, compile_ + time.perf_counter() - t1
    print(" ".join(sys.argv[1:]) or "suite flags",
          f"lower {lower / SHAPES * 1e3:.1f} ms, compile {compile_ / SHAPES * 1e3:.1f} ms")


if __name__ == "__main__":
    main()
