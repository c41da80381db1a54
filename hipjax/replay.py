"""A ring buffer per member, carried inside the train state (so a checkpoint holds it and
resume is exact). All members are written together, so one write index serves them all."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
from flax import struct

from hipjax.types import Transition


@struct.dataclass
class Replay:
    data: Transition      # leaves [T, C, ...]: T members, capacity C
    index: jax.Array      # int32: next slot to write
    size: jax.Array       # int32: filled slots, <= C

    @property
    def capacity(self) -> int:
        return self.data.reward.shape[1]


def init(num_members: int, capacity: int, obs_spec: jax.ShapeDtypeStruct, action_size: int,
         batch_shape=()) -> Replay:
    """An empty buffer whose observations follow `obs_spec` (one member's observation: shape
    and dtype); `batch_shape` prefixes every leaf (e.g. (seeds,))."""
    tc = tuple(batch_shape) + (num_members, capacity)
    obs = lambda: jnp.zeros(tc + tuple(obs_spec.shape), obs_spec.dtype)
    data = Transition(
        obs=obs(),
        action=jnp.zeros(tc + (action_size,), jnp.float32),
        reward=jnp.zeros(tc, jnp.float32),
        next_obs=obs(),
        terminated=jnp.zeros(tc, jnp.float32),
        truncated=jnp.zeros(tc, jnp.float32),
        member=jnp.zeros(tc, jnp.int32),
    )
    scalar = jnp.zeros(tuple(batch_shape), jnp.int32)
    return Replay(data=data, index=scalar, size=scalar)


def add(replay: Replay, transition: Transition) -> Replay:
    """Writes one transition per member (leaves [T, ...]) at the write index, wrapping around."""
    chex.assert_equal_shape_prefix([transition.reward, replay.data.reward[:, 0]], 1)

    def write(buf, x):
        x = jnp.asarray(x, buf.dtype)[:, None]
        return jax.lax.dynamic_update_slice_in_dim(buf, x, replay.index, axis=1)

    data = jax.tree.map(write, replay.data, transition)
    capacity = replay.capacity
    return Replay(data=data, index=(replay.index + 1) % capacity,
                  size=jnp.minimum(replay.size + 1, capacity))


def sample(replay: Replay, key: jax.Array, batch_size: int) -> Transition:
    """B uniform draws from each member's own filled slots: leaves [T, B, ...], so member t's
    rows hold only member t's transitions (Algorithm 1's per-task batches)."""
    t = replay.data.reward.shape[0]
    idx = jax.random.randint(key, (t, batch_size), 0, jnp.maximum(replay.size, 1))
    return jax.tree.map(lambda buf: jnp.take_along_axis(
        buf, idx.reshape(idx.shape + (1,) * (buf.ndim - 2)), axis=1), replay.data)
