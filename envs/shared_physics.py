"""MJX's step and forward pass, each jitted once per process, so that families with the same model
structure share their traces.

A Playground task calls `mjx.step` (through `mjx_env.step`) and `mjx.forward` inside its own
step and reset. Traced inline, they are traced anew for every Family, because every Family's
jitted functions are its own. Yet families of one domain differ only in the task's reward
(walker_walk_v0, walker_run_v0, walker_stand_v0) or also in which model fields their members vary
(walker_*_v1). Through one jit each, the trace is cached by the mjx.Model's tree structure, whose
static fields MJX compares by content (mujoco/mjx/_src/dataclasses.py), and by the leaves' shapes
and dtypes. So a family whose model has the same structure reuses the trace, and its batching
under the members' vmap when the same fields are batched. A trace is never shared between models
that differ in any static field.

XLA inlines the calls. The compiled program is not the same, instruction for instruction, as with
the physics traced inline: on the 30-step, eight-member scans of experiments/shared_physics_ab.py
the optimised HLO has 11 to 329 fewer instructions (of 35k to 68k), and the results are the same
bit for bit on three of four families and within float32 round-off (4.8e-7) on cartpole
(experiments/results/shared_physics.txt).
"""

from __future__ import annotations

import contextlib

import jax
from mujoco import mjx

# The names Playground's tasks look up on the `mujoco.mjx` module at call time.
_SHARED = {"step": jax.jit(mjx.step), "forward": jax.jit(mjx.forward)}


@contextlib.contextmanager
def routed():
    """While open, `mjx.step` and `mjx.forward` are the shared jits, for the task code a Family
    traces. The module's attributes are swapped only while a Family traces its task (as the
    task's model is, `Family._with_model`), and put back after, so MJX as other code sees it is
    unchanged; a caller in another thread tracing at the same moment would get the same
    functions, jitted."""
    old = {name: getattr(mjx, name) for name in _SHARED}
    for name, fn in _SHARED.items():
        setattr(mjx, name, fn)
    try:
        yield
    finally:
        for name, fn in old.items():
            setattr(mjx, name, fn)
