"""The program's and agents' schedule switches: periodic steps keyed on the shared loop step,
and a cond that returns zero metrics on the branch not taken."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import chex
import jax
import jax.numpy as jnp


def periodic(step: jax.Array, period: int) -> jax.Array:
    """Whether loop step `step` is one of the periodic (actor, target) steps. `step` is the
    program's loop step, shared by all seeds, so a `lax.cond` on this stays a real branch under
    the seed vmap; a per-seed counter would be batched and make XLA run both branches."""
    chex.assert_shape(step, ())
    return step % period == 0


def cond_or_zero_metrics(pred: jax.Array, fn: Callable[..., tuple[Any, dict]], operand, *args):
    """`fn(operand, *args) -> (operand, metrics)` where `pred`; elsewhere the operand unchanged
    and the metrics as zeros of the same structure, in one `lax.cond`."""
    def skip(operand, *args):
        shapes = jax.eval_shape(fn, operand, *args)[1]
        return operand, jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), shapes)

    return jax.lax.cond(pred, fn, skip, operand, *args)
