"""A ring buffer per member, carried inside the train state (so a checkpoint holds it and
resume is exact). All members are written together, so one write index serves them all.

Storage follows the observation spec. A state vector is stored as `obs` and `next_obs`. Stacked
camera frames (uint8 [H, W, 3k]) are not: each frame drawn is kept once, in a frame ring per
member, and a transition keeps the number of its observation's newest frame and how many frames
of its own episode precede it. Stacks are rebuilt when sampled, the first frame of an episode
repeated in place of frames before it (what the family's frame stack shows), so the replay holds
one frame per step, not 2k.
"""

from __future__ import annotations

import math

import chex
import jax
import jax.numpy as jnp
from flax import struct

from hipjax.types import Transition

FRAME_CHANNELS = 3   # one RGB frame; a pixel observation stacks k of them on the channel axis


@struct.dataclass
class FrameStore:
    """Single frames, written once each. Absolute frame numbers count every frame a member has
    written; frame number a lives at slot a % F while a >= written - F."""
    frames: jax.Array     # [T, F, H, W, 3] uint8
    newest: jax.Array     # [T, C] int32: absolute number of the transition's obs's newest frame
    depth: jax.Array      # [T, C] int32: frames of the same episode before it in the stack (< k)
    written: jax.Array    # [T] int32: frames written per member
    stack: int = struct.field(pytree_node=False)


@struct.dataclass
class Replay:
    data: Transition      # leaves [T, C, ...]: T members, capacity C; obs/next_obs None with frames
    index: jax.Array      # int32: next slot to write
    size: jax.Array       # int32: filled slots, <= C
    frames: FrameStore | None = None

    @property
    def capacity(self) -> int:
        return self.data.reward.shape[1]


def stores_frames(obs_spec) -> bool:
    """Whether observations of `obs_spec` are stacked frames (uint8 [H, W, 3k])."""
    return (isinstance(obs_spec, jax.ShapeDtypeStruct) and obs_spec.dtype == jnp.uint8
            and len(obs_spec.shape) == 3 and obs_spec.shape[-1] % FRAME_CHANNELS == 0)


def frame_capacity(capacity: int, episode_length: int, stack: int) -> int:
    """Frames per member: one per transition, one more per episode start (its reset frame), and
    the stack's depth for the oldest transition's earlier frames. Episodes cut short by a failed
    physics step start more often; the oldest transitions whose frames are then gone are not
    sampled (`sample`)."""
    return capacity + math.ceil(capacity / episode_length) + stack + 1


def init(num_members: int, capacity: int, obs_spec, action_size: int, batch_shape=(),
         episode_length: int | None = None) -> Replay:
    """An empty buffer whose observations follow `obs_spec` (one member's observation: shape
    and dtype); `batch_shape` prefixes every leaf (e.g. (seeds,)). Stacked frames need the
    episode length, which sizes the frame ring."""
    if isinstance(obs_spec, dict):
        raise ValueError(f"the replay stores one observation entry, state or frames; got the entries "
                         f"{sorted(obs_spec)}: train on obs='state' or obs='pixels'")
    tc = tuple(batch_shape) + (num_members, capacity)
    frames = None
    if stores_frames(obs_spec):
        if episode_length is None:
            raise ValueError("a frame replay needs episode_length to size its frame ring")
        h, w, channels = obs_spec.shape
        stack = channels // FRAME_CHANNELS
        count = frame_capacity(capacity, episode_length, stack)
        member = tuple(batch_shape) + (num_members,)
        frames = FrameStore(frames=jnp.zeros(member + (count, h, w, FRAME_CHANNELS), jnp.uint8),
                            newest=jnp.zeros(tc, jnp.int32), depth=jnp.zeros(tc, jnp.int32),
                            written=jnp.zeros(member, jnp.int32), stack=stack)
        obs = lambda: None
    else:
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
    return Replay(data=data, index=scalar, size=scalar, frames=frames)


def add(replay: Replay, transition: Transition, episode_step: jax.Array | None = None) -> Replay:
    """Writes one transition per member (leaves [T, ...]) at the write index, wrapping around.

    A frame replay also needs `episode_step` [T], the agent steps into the episode at which
    `transition.obs` was seen (0: a reset's observation), and each member's transitions in the
    order they were stepped: an observation that does not start an episode is the last one's
    `next_obs`, so only the newest frame of `next_obs` is new (and of `obs` too at a reset)."""
    chex.assert_equal_shape_prefix([transition.reward, replay.data.reward[:, 0]], 1)

    def write(buf, x):
        x = jnp.asarray(x, buf.dtype)[:, None]
        return jax.lax.dynamic_update_slice_in_dim(buf, x, replay.index, axis=1)

    frames = replay.frames
    if frames is not None:
        if episode_step is None:
            raise ValueError("a frame replay needs episode_step: which observations start an episode")
        frames = _add_frames(frames, replay.index, transition, episode_step)
        transition = transition.replace(obs=None, next_obs=None)
    data = jax.tree.map(write, replay.data, transition)
    capacity = replay.capacity
    return Replay(data=data, index=(replay.index + 1) % capacity,
                  size=jnp.minimum(replay.size + 1, capacity), frames=frames)


def _add_frames(store: FrameStore, index, transition: Transition, episode_step) -> FrameStore:
    count = store.frames.shape[1]
    first = episode_step == 0                                              # [T]
    obs_newest = transition.obs[..., -FRAME_CHANNELS:]
    next_newest = transition.next_obs[..., -FRAME_CHANNELS:]
    at_first = jnp.where(first[:, None, None, None], obs_newest, next_newest)

    def member_write(buf, written, a, b):
        # Two slots every step: the second holds next_obs's frame when a reset frame came first,
        # else it is overwritten by the next step (`sample` treats it as already taken).
        buf = jax.lax.dynamic_update_index_in_dim(buf, a, written % count, 0)
        return jax.lax.dynamic_update_index_in_dim(buf, b, (written + 1) % count, 0)

    buf = jax.vmap(member_write)(store.frames, store.written, at_first, next_newest)
    newest = jnp.where(first, store.written, store.written - 1)
    depth = jnp.minimum(episode_step, store.stack - 1).astype(jnp.int32)
    put = lambda col, x: jax.lax.dynamic_update_slice_in_dim(col, x[:, None], index, axis=1)
    return store.replace(frames=buf, newest=put(store.newest, newest), depth=put(store.depth, depth),
                         written=store.written + jnp.where(first, 2, 1))


def _stacks(store: FrameStore, newest, depth) -> jax.Array:
    """uint8 [T, B, H, W, 3k] from frame numbers [T, B]: frame k-1-o is `o` frames before the
    newest, or the episode's first where the episode has fewer."""
    count = store.frames.shape[1]
    offsets = jnp.arange(store.stack - 1, -1, -1)                          # oldest first
    numbers = newest[..., None] - jnp.minimum(offsets, depth[..., None])   # [T, B, k]
    slots = numbers % count
    t, b, k = slots.shape
    gathered = jnp.take_along_axis(store.frames, slots.reshape(t, b * k, 1, 1, 1), axis=1)
    h, w = gathered.shape[2:4]
    gathered = gathered.reshape(t, b, k, h, w, FRAME_CHANNELS)
    return jnp.moveaxis(gathered, 2, 4).reshape(t, b, h, w, k * FRAME_CHANNELS)


def sample(replay: Replay, key: jax.Array, batch_size: int) -> Transition:
    """B uniform draws from each member's own filled slots: leaves [T, B, ...], so member t's
    rows hold only member t's transitions (Algorithm 1's per-task batches)."""
    t = replay.data.reward.shape[0]
    store = replay.frames
    if store is None:
        idx = jax.random.randint(key, (t, batch_size), 0, jnp.maximum(replay.size, 1))
    else:
        # Uniform over the newest `usable` slots: those whose frames are all still in the ring
        # (every filled slot, unless failed episodes made resets more frequent than sized for).
        capacity, count = replay.capacity, store.frames.shape[1]
        age = (replay.index - 1 - jnp.arange(capacity)) % capacity             # 0: the newest slot
        usable = ((age < replay.size)[None] &
                  (store.newest - store.depth >= store.written[:, None] + 1 - count)).sum(1)   # [T]
        draw = jax.random.randint(key, (t, batch_size), 0, jnp.maximum(usable, 1)[:, None])
        idx = (replay.index - 1 - draw) % capacity
    take = lambda buf: jnp.take_along_axis(buf, idx.reshape(idx.shape + (1,) * (buf.ndim - 2)), axis=1)
    batch = jax.tree.map(take, replay.data)
    if store is None:
        return batch
    newest, depth = take(store.newest), take(store.depth)
    return batch.replace(obs=_stacks(store, newest, depth),
                         next_obs=_stacks(store, newest + 1, jnp.minimum(depth + 1, store.stack - 1)))

