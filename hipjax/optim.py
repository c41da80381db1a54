"""The one optimiser step every learner takes (`gradient_step`), and the gradient combiners
over a leading task axis: PCGrad and GradNorm, as pure functions.

Every per-task argument is a pytree whose leaves carry a leading task axis [T, ...] (the output
of `jax.vmap(jax.grad(task_loss))` over the rows of a [T, B] batch); a combiner returns one
pytree without that axis, ready for an optax update. All of it is traceable: no Python loop
runs over tasks.

PCGrad (Yu et al., 2020), as the paper's code (mtrl `agent/pcgrad.py`) applies it:
    g_i <- g_i - min(g_i·g_j, 0) / ‖g_j‖² · g_j   for each partner j of task i, in turn,
always against the partner's ORIGINAL gradient g_j; the result is the MEAN over tasks of the
projected gradients (mtrl's `modified_grad_vec.mean(dim=0)`, so with no conflict PCGrad's
update is the plain multi-task mean gradient). Partners: `mode="one"` draws ONE other task per
task and update (the paper's variant, appendix "Baselines"); `mode="all"` projects against every
other task in a fresh random order (the original PCGrad).

GradNorm (Chen et al., 2018): the network gradient is that of (1/T) Σ_i w_i L_i; the weights
then take one Adam step on L_grad = mean_i |G_i − Ḡ·r_i^α|, G_i = ‖∇_W w_i L_i‖ at the last
shared layer W, Ḡ = mean_i G_i and the target held fixed, r_i = (L_i/L_i^ref) / mean(L/L^ref).
Afterwards the weights are clamped below at `min_weight` (the paper's fix for weights turning
negative) and renormalised to sum to T (GradNorm's renormalisation) by `clamp_and_renormalise`.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct
from jax.flatten_util import ravel_pytree


def gradient_step(opt: optax.GradientTransformation, grads, opt_state, params, edit_updates=None):
    """(params, opt_state) after one step of `opt` on `grads`; `edit_updates(updates)` may change
    the updates before they are applied (HiP-BMDP's frozen ψ takes none)."""
    updates, opt_state = opt.update(grads, opt_state, params)
    if edit_updates is not None:
        updates = edit_updates(updates)
    return optax.apply_updates(params, updates), opt_state


PCGRAD_MODES = ("one", "all")
GRADNORM_REFERENCES = ("initial", "previous")


# -- flattening ---------------------------------------------------------------------------------

def flatten_tasks(per_task_tree) -> tuple[jax.Array, Any]:
    """([T, D] per-task flat vectors, unravel: [D] -> pytree without the task axis)."""
    flat = jax.vmap(lambda tree: ravel_pytree(tree)[0])(per_task_tree)
    _, unravel = ravel_pytree(jax.tree.map(lambda x: x[0], per_task_tree))
    return flat, unravel


def _num_tasks(per_task_tree) -> int:
    return jax.tree.leaves(per_task_tree)[0].shape[0]


# -- PCGrad -------------------------------------------------------------------------------------

def pcgrad_partners(key: jax.Array, num_tasks: int, mode: str = "one") -> jax.Array:
    """int32 [T, K]: row i lists the tasks that task i's gradient is projected against, in order.
    "one": K = 1, one uniformly drawn other task; "all": K = T - 1, the other tasks in a random
    order. With T = 1, K = 0 (nothing to project against)."""
    if mode not in PCGRAD_MODES:
        raise ValueError(f"pcgrad mode must be one of {PCGRAD_MODES}, got {mode!r}")
    if num_tasks == 1:
        return jnp.zeros((1, 0), jnp.int32)
    tasks = jnp.arange(num_tasks, dtype=jnp.int32)
    if mode == "one":
        shift = jax.random.randint(key, (num_tasks,), 1, num_tasks, dtype=jnp.int32)
        return ((tasks + shift) % num_tasks)[:, None]
    others = jnp.arange(num_tasks - 1, dtype=jnp.int32)

    def row(k, i):
        return jax.random.permutation(k, others + (others >= i))

    return jax.vmap(row)(jax.random.split(key, num_tasks), tasks)


def pcgrad_project(flat: jax.Array, partners: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Project each row of `flat` [T, D] against its partners' original rows, in turn.
    Returns (projected [T, D], conflicts [T, K]: whether each projection was active)."""
    sq_norm = jnp.sum(flat ** 2, axis=1)                                      # [T]

    def step(g, j):                                                           # g [T, D], j [T]
        other = flat[j]                                                       # [T, D]
        dot = jnp.sum(g * other, axis=1)
        n2 = sq_norm[j]
        conflict = (dot < 0) & (n2 > 0)
        coef = jnp.where(conflict, dot / jnp.where(n2 > 0, n2, 1.0), 0.0)
        return g - coef[:, None] * other, conflict

    projected, conflicts = jax.lax.scan(step, flat, partners.T)
    return projected, conflicts.T


def pcgrad(per_task_grads, key: jax.Array, mode: str = "one") -> tuple[Any, dict]:
    """The PCGrad gradient (mean over tasks of the projected per-task gradients) of a pytree with
    leaves [T, ...]; metrics: the fraction of projections that were active."""
    flat, unravel = flatten_tasks(per_task_grads)
    partners = pcgrad_partners(key, flat.shape[0], mode)
    projected, conflicts = pcgrad_project(flat, partners)
    frac = jnp.mean(conflicts.astype(jnp.float32)) if conflicts.size else jnp.float32(0.0)
    return unravel(jnp.mean(projected, axis=0)), {"conflict_frac": frac}


# -- GradNorm -----------------------------------------------------------------------------------

@struct.dataclass
class GradNormState:
    weights: jax.Array          # [T] float32, init 1, kept >= min_weight and summing to T
    opt_state: optax.OptState   # Adam over the weights
    reference_loss: jax.Array   # [T] L_i^ref: the first update's losses ("initial") or the last ones
    count: jax.Array            # [] int32, weight steps taken


def gradnorm_optimizer(lr: float) -> optax.GradientTransformation:
    return optax.adam(lr)


def gradnorm_init(num_tasks: int, lr: float = 1e-6) -> GradNormState:
    weights = jnp.ones((num_tasks,), jnp.float32)
    return GradNormState(weights=weights, opt_state=gradnorm_optimizer(lr).init(weights),
                         reference_loss=jnp.ones((num_tasks,), jnp.float32), count=jnp.int32(0))


def clamp_and_renormalise(weights: jax.Array, min_weight: float) -> jax.Array:
    """w_i = max(s·v_i, m) with v = max(weights, m) and the one scale s > 0 that makes Σ w = T:
    the clamp and the renormalisation at once, so the result both sums to T and stays >= m
    (clamping then dividing by the sum alone can push a clamped weight back under m). Needs
    0 < m <= 1. Exact, by sorting: the k largest weights are scaled, the rest sit at m."""
    t = weights.shape[0]
    m = jnp.asarray(min_weight, weights.dtype)
    v = jnp.maximum(weights, m)
    u = jnp.sort(v)[::-1]                                                     # descending
    k = jnp.arange(1, t + 1, dtype=weights.dtype)
    scale = (t - m * (t - k)) / jnp.cumsum(u)                                 # s_k, k largest free
    valid = scale * u >= m * (1 - 1e-6)                                       # k = 1 always valid (m <= 1)
    s = scale[jnp.max(jnp.where(valid, jnp.arange(t), 0))]
    w = jnp.maximum(s * v, m)
    return w * (t / jnp.sum(w))                                               # rounding only


def last_dense_layers(params):
    """The sub-tree of the last `Dense_i` of every module that has Dense layers (an MLP's output
    layer; both heads of a TwinCritic): GradNorm's "last shared layer"."""
    if not isinstance(params, Mapping):
        return params
    dense = sorted((k for k in params if k.startswith("Dense_")), key=lambda k: int(k.split("_")[1]))
    out = {k: last_dense_layers(v) for k, v in params.items() if isinstance(v, Mapping) and not k.startswith("Dense_")}
    if dense:
        out[dense[-1]] = params[dense[-1]]
    if not jax.tree.leaves(out):
        raise ValueError("no Dense_* layer found for GradNorm's last shared layer")
    return out


def gradnorm_combine(weights: jax.Array, per_task_grads) -> Any:
    """∇ (1/T) Σ_i w_i L_i from the per-task gradients [T, ...]."""
    t = weights.shape[0]
    return jax.tree.map(lambda g: jnp.tensordot(weights, g, axes=1) / t, per_task_grads)


def gradnorm_step(state: GradNormState, task_losses: jax.Array, last_layer_grads, *, alpha: float = 1.0,
                  lr: float = 1e-6, min_weight: float = 1e-3, reference: str = "initial",
                  eps: float = 1e-8) -> tuple[GradNormState, dict]:
    """One weight update from this step's task losses [T] and unweighted last-shared-layer
    gradients (leaves [T, ...]). `reference`: "initial" uses L_i(0), the losses of the first
    update (GradNorm paper); "previous" the last update's losses (mtrl's code overwrote its
    `initial_task_loss` every step). Loss ratios are clipped at eps so a sign change of an
    unbounded loss (the actor's) gives a finite target."""
    if reference not in GRADNORM_REFERENCES:
        raise ValueError(f"gradnorm reference must be one of {GRADNORM_REFERENCES}, got {reference!r}")
    task_losses = jax.lax.stop_gradient(task_losses)
    flat, _ = flatten_tasks(last_layer_grads)
    norms = jnp.sqrt(jnp.sum(flat ** 2, axis=1))                              # ‖∇_W L_i‖ [T]
    ref = jnp.where(state.count == 0, task_losses, state.reference_loss)
    ratio = jnp.maximum(task_losses / jnp.where(jnp.abs(ref) > eps, ref, eps), eps)
    inverse_rate = ratio / (jnp.mean(ratio) + eps)

    def loss(w):
        g = w * norms                                                         # G_i = ‖∇_W w_i L_i‖
        target = jax.lax.stop_gradient(jnp.mean(g) * inverse_rate ** alpha)
        return jnp.mean(jnp.abs(g - target))

    grad_loss, grad_w = jax.value_and_grad(loss)(state.weights)
    weights, opt_state = gradient_step(gradnorm_optimizer(lr), grad_w, state.opt_state, state.weights)
    weights = clamp_and_renormalise(weights, min_weight)
    new = GradNormState(weights=weights, opt_state=opt_state,
                        reference_loss=task_losses if reference == "previous" else ref,
                        count=state.count + 1)
    return new, {"gradnorm_loss": grad_loss, "w_min": jnp.min(weights), "w_max": jnp.max(weights)}
