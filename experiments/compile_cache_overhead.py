"""What the suite's persistent compilation cache costs per compile: 300 new eager-op shapes (900
tiny compiles) and one mid-size program, with the cache off, on with every entry written (the
suite's JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=0) and on for compiles over 1 s only.

    for m in off min0 min1; do python experiments/compile_cache_overhead.py $m; done

Each mode needs a fresh process (JAX reads the cache settings once); the cache directory is new
each time, so every lookup misses, as most of the suite's do.
"""

import os
import sys
import tempfile
import time
import uuid

mode = sys.argv[1]
if mode not in ("off", "min0", "min1"):
    raise SystemExit("mode must be off, min0 or min1")
if mode != "off":
    os.environ["JAX_COMPILATION_CACHE_DIR"] = os.path.join(tempfile.gettempdir(), "cache-overhead-" + uuid.uuid4().hex)
    os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0" if mode == "min0" else "1.0"
    os.environ["JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"] = "0"
os.environ["XLA_FLAGS"] = "--xla_backend_optimization_level=0 --xla_cpu_use_fusion_emitters=false"

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

t = time.perf_counter()
for n in range(1, 301):
    (jnp.ones((n,)) * 2.0 + 1.0).block_until_ready()
small = time.perf_counter() - t


def mid(a):
    for _ in range(200):
        a = jnp.sin(a) @ a.T + a
    return a


t = time.perf_counter()
jax.jit(mid).lower(jnp.ones((8, 8))).compile()
mid_s = time.perf_counter() - t
print(mode, f"300 small op shapes {small:.2f} s; mid program {mid_s:.2f} s")
