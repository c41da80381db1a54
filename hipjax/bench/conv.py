"""The convolution rows: the pixel encoder's forward pass and its parameter gradient under each
kernel-gradient formulation (`hipjax.conv.GRADIENTS`), timed in interleaved rounds at the
config's update batch, and how far their gradients differ.

    python -m hipjax bench --conv [--env.image_size 64] [--batch_size 32] [--sac.precision bf16] ...

The encoder is the config's (filters, layers, latent), on random uint8 stacks of the config's
frames; each timed call is a jitted step params -> params - 1e-3 * gradient, so consecutive
calls depend on each other and nothing is hoisted. The forward row times φ(o) alone.
"""

from __future__ import annotations

import datetime
import json
import os
from collections.abc import Callable

import jax
import jax.numpy as jnp

from hipjax import conv, networks
from hipjax.bench.measure import update_batch_shape
from hipjax.bench.report import _command
from hipjax.bench.timing import _commit, interleaved, machine_info, median, timer


def conv_rows(config, *, repeats: int = 3, log: Callable[[str], None] = print, out_dir: str | None = None) -> dict:
    import envs

    members = len(config.env.train_members or envs.families.get(config.env.name).split["train"])
    t, b = update_batch_shape(config, members)
    rows = t * b
    size, channels = config.env.image_size, 3 * config.env.frame_stack
    obs = jax.random.randint(jax.random.PRNGKey(0), (rows, size, size, channels), 0, 256).astype(jnp.uint8)
    c = config.sac
    timers, grads = {}, {}
    for gradient in conv.GRADIENTS:
        encoder = networks.PixelEncoder(c.conv_filters, c.conv_layers, c.latent_dim, gradient, c.precision)
        params = encoder.init(jax.random.PRNGKey(1), obs[:1])
        loss = lambda p, encoder=encoder: jnp.mean(encoder.apply(p, obs) ** 2)
        grad = jax.jit(jax.grad(loss))
        step = jax.jit(lambda p, grad=grad: jax.tree.map(lambda x, g: x - 1e-3 * g, p, grad(p)))
        grads[gradient] = grad(params)
        timers[f"gradient, {gradient}"] = timer(step, params)
        if gradient == "lax":   # the same forward pass for both
            forward = jax.jit(lambda p, encoder=encoder: jax.tree.map(
                lambda x: x + 1e-9 * jnp.mean(encoder.apply(p, obs)), p))
            timers["forward"] = timer(forward, params)
    log(f"  conv rows: encoder on [{rows}, {size}, {size}, {channels}] uint8, {repeats} interleaved rounds ...")
    samples = interleaved(timers, repeats)
    worst = max(float(jnp.max(jnp.abs(a - b)) / jnp.maximum(jnp.max(jnp.abs(b)), 1e-30))
                for a, b in zip(jax.tree.leaves(grads["patches"]), jax.tree.leaves(grads["lax"])))
    ratio = median([lax / patches for lax, patches in zip(samples["gradient, lax"], samples["gradient, patches"])])
    record = {"command": _command(), "commit": _commit(),
              "date": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
              "machine": machine_info(), "batch_rows": rows, "image_size": size, "channels": channels,
              "filters": c.conv_filters, "layers": c.conv_layers, "precision": c.precision, "repeats": repeats,
              "seconds": samples, "lax_over_patches": ratio, "max_relative_gradient_difference": worst,
              "statistic": "seconds: every call; the ratio: median of per-round ratios"}
    log(f"    forward {median(samples['forward']):.3g} s; gradient lax {median(samples['gradient, lax']):.3g} s, "
        f"patches {median(samples['gradient, patches']):.3g} s: lax/patches = {ratio:.2f}; gradients differ by "
        f"{worst:.1e} of their largest entry")
    if out_dir is not None:
        os.makedirs(out_dir, exist_ok=True)
        stem = os.path.join(out_dir, "conv" if c.precision == "f32" else f"conv-{c.precision}")
        with open(stem + ".json", "w") as f:
            json.dump(record, f, indent=2, default=str)
        with open(stem + ".md", "w") as f:
            f.write(markdown(record))
    return record


def markdown(record: dict) -> str:
    s = record["seconds"]
    return "\n".join([
        f"# Convolution rows ({record['date']}, commit {record['commit']})", "",
        f"`{record['command']}`", "",
        f"{record['machine'].get('cpu', '')}; the pixel encoder ({record['layers']} convs of {record['filters']} "
        f"filters, {record.get('precision', 'f32')} products) on "
        f"[{record['batch_rows']}, {record['image_size']}, {record['image_size']}, {record['channels']}] "
        f"uint8, {record['repeats']} interleaved rounds. {record['statistic']}.", "",
        "| call | median s | calls (s) |", "|---|---|---|",
        *[f"| {name} | {median(v):.3g} | {', '.join(f'{x:.3g}' for x in v)} |" for name, v in s.items()], "",
        f"Gradient lax / patches: **{record['lax_over_patches']:.2f}x** (median of per-round ratios). The two "
        f"gradients differ by at most {record['max_relative_gradient_difference']:.1e} of a leaf's largest entry.",
        ""])
