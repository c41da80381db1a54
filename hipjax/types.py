"""Pytrees shared by replay, agents and the program."""

from __future__ import annotations

import chex
import jax
from flax import struct


@struct.dataclass
class Transition:
    """One transition per leading index. Leaves share leading dims, e.g. [T, B] in an update
    batch (T training members, B samples each) or [M, C] in the replay.

    obs [..., O] float32, action [..., A] float32 in [-1, 1], reward [...] float32,
    next_obs [..., O] (the true next observation, before any auto-reset),
    terminated [...] float32 (1: no bootstrap), truncated [...] float32 (time limit: bootstrap),
    member [...] int32 (the member's id 0..7; the only task information an agent gets).
    """

    obs: jax.Array
    action: jax.Array
    reward: jax.Array
    next_obs: jax.Array
    terminated: jax.Array
    truncated: jax.Array
    member: jax.Array


def check_update_batch(batch: Transition) -> None:
    """An update batch: every leaf [N, B, ...] (N rows of one member each, B samples)."""
    chex.assert_rank(batch.reward, 2)
    chex.assert_tree_shape_prefix(batch, batch.reward.shape)
