import os

os.environ.setdefault("MUJOCO_GL", "egl")
# LLVM's optimisation level 0 roughly halves every CPU compile, and compiles are most of this
# suite's time. No test times anything, and every comparison is between programs compiled alike.
os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0").strip()

import shutil
import tempfile

import jax
import jax.numpy as jnp

from hipjax.types import Transition

# One compilation cache for the whole run, shared by the xdist workers (the controller makes
# it before they start, and they inherit its path): a program that two tests, or two workers,
# build alike compiles once. A hit returns the executable a compile would make, so no result
# changes; the cache starts empty on every run, so a fresh clone's timing is what CI sees.
# HIPJAX_TEST_CACHE=0 turns it off.
_MADE_HERE = "HIPJAX_TEST_JAX_CACHE" not in os.environ
if os.environ.get("HIPJAX_TEST_CACHE", "1") != "0":
    if _MADE_HERE:
        os.environ["HIPJAX_TEST_JAX_CACHE"] = tempfile.mkdtemp(prefix="hipjax-test-jax-cache-")
    jax.config.update("jax_compilation_cache_dir", os.environ["HIPJAX_TEST_JAX_CACHE"])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


def pytest_unconfigure(config):
    if _MADE_HERE and "HIPJAX_TEST_JAX_CACHE" in os.environ:
        shutil.rmtree(os.environ.pop("HIPJAX_TEST_JAX_CACHE"), ignore_errors=True)


def random_batch(key, members, batch: int, obs_size: int, action_size: int) -> Transition:
    """A [T, B] update batch of random transitions whose row t belongs to members[t]."""
    t = len(members)
    k = jax.random.split(key, 4)
    return Transition(obs=jax.random.normal(k[0], (t, batch, obs_size)),
                      action=jax.random.uniform(k[1], (t, batch, action_size), minval=-1, maxval=1),
                      reward=jax.random.normal(k[2], (t, batch)),
                      next_obs=jax.random.normal(k[3], (t, batch, obs_size)),
                      terminated=jnp.zeros((t, batch)), truncated=jnp.zeros((t, batch)),
                      member=jnp.broadcast_to(jnp.asarray(members, jnp.int32)[:, None], (t, batch)))
