import os

os.environ.setdefault("MUJOCO_GL", "egl")
# LLVM's optimisation level 0 roughly halves every CPU compile, and compiles are most of this
# suite's time. No test times anything, and every comparison is between programs compiled alike.
os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0").strip()

import jax
import jax.numpy as jnp
import pytest

from hipjax.types import Transition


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


@pytest.hookimpl(tryfirst=True)   # before xdist's own hook reads the groups
def pytest_collection_modifyitems(config, items):
    """xdist groups (`--dist loadgroup`): a module's tests stay on one worker, so its module
    fixtures compile once, except the breadth test, whose families (the suite's longest file)
    are spread over the workers one family at a time."""
    for item in items:
        group = item.module.__name__
        if group == "test_every_family":
            group += "-" + str(item.callspec.params["family"])
        item.add_marker(pytest.mark.xdist_group(group))
