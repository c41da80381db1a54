"""The program's and agents' schedule switches: periodic steps keyed on the shared loop step,
and a cond that returns zero metrics on the branch not taken."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import chex
import jax
import jax.numpy as jnp


def periodic(step: jax.Array, period: int) -> jax.Array | bool:
    """Whether loop step `step` is one of the periodic (actor, target) steps. `step` is the
    program's loop step, shared by all seeds, so a `lax.cond` on this stays a real branch under
    the seed vmap; a per-seed counter would be batched and make XLA run both branches. With
    period 1 every step is one: the Python `True`, so `when` and `cond_or_zero_metrics` call
    the step directly and XLA gets no cond to keep (no speed-up measured beside Brax:
    experiments/results/README.md, Speed, section 6)."""
    chex.assert_shape(step, ())
    if period == 1:
        return True
    return step % period == 0


def when(pred: jax.Array | bool, fn: Callable[[Any], Any], operand):
    """`fn(operand)` where `pred`, else the operand unchanged: a `lax.cond`, or the call itself
    when `pred` is the static `True` of `periodic`."""
    if pred is True:
        return fn(operand)
    return jax.lax.cond(pred, fn, lambda operand: operand, operand)


def cond_or_zero_metrics(pred: jax.Array | bool, fn: Callable[..., tuple[Any, dict]], operand, *args):
    """`fn(operand, *args) -> (operand, metrics)` where `pred`; elsewhere the operand unchanged
    and the metrics as zeros of the same structure, in one `lax.cond` (`fn` itself when `pred`
    is the static `True` of `periodic`)."""
    if pred is True:
        return fn(operand, *args)
    taken_metrics = []

    def taken(operand, *args):
        operand, metrics = fn(operand, *args)
        taken_metrics.append(jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), metrics))
        return operand, metrics

    def skip(operand, *args):
        # `lax.cond` traces the taken branch first, so its metrics' shapes are known here. A
        # second trace of `fn` (eval_shape) doubled the tracing of every update, and nested
        # conds (the program's update around an agent's actor step) compounded it.
        shapes = taken_metrics[-1] if taken_metrics else jax.eval_shape(fn, operand, *args)[1]
        return operand, jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), shapes)

    return jax.lax.cond(pred, taken, skip, operand, *args)
