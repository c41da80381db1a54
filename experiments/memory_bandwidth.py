"""Issue 16, item 3: is the SAC update's optimiser step (experiments/update_parts.py) at this
machine's memory bandwidth?

Times, in interleaved rounds, on float32 arrays of P elements each (P = the width-1024 SAC's
3.33 M trained parameters by default):
- "Adam-like, XLA": one jitted, donated elementwise step of Adam's form (parameters, gradient,
  both moments in; parameters and moments out). XLA's CPU backend compiles it, as it does
  optax's Adam per leaf, to three loop fusions (the first moment, the second, the parameters:
  10 array passes, 40 bytes per element, where one fusion would need 28); GB/s counts the 40;
- "copy, XLA": y = x + 1 (one array in, one out);
- "copy, numpy": np.add(x, 1, out=y), one thread.
Each call runs R steps in a scan (numpy: a loop), so a call takes tens of milliseconds.
GB/s = bytes read and written / seconds, best call.

    python experiments/memory_bandwidth.py [--elements 3330000] [--rounds 5]
"""

from __future__ import annotations

import argparse
import functools

import jax
import jax.numpy as jnp
import numpy as np

from hipjax.bench import timing


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--elements", type=int, default=3_330_000)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--rounds", type=int, default=5)
    args = ap.parse_args()
    p, r = args.elements, args.steps
    keys = jax.random.split(jax.random.PRNGKey(0), 4)
    params, grad, m, v = (jax.random.normal(k, (p,), jnp.float32) for k in keys)
    v = jnp.abs(v)

    def adam_step(params, m, v, g):
        m = 0.9 * m + 0.1 * g
        v = 0.999 * v + 0.001 * g * g
        return params - 1e-4 * m / (jnp.sqrt(v) + 1e-8), m, v

    hlo = jax.jit(adam_step).lower(params, m, v, grad).compile().as_text()
    fusions = sum(" fusion(" in line for line in hlo[hlo.index("ENTRY"):].splitlines())

    @functools.partial(jax.jit, donate_argnums=0)
    def adam_like(state):
        def body(state, i):
            return adam_step(*state, grad * (1.0 + i.astype(jnp.float32) * 1e-6)), None
        return jax.lax.scan(body, state, jnp.arange(r))[0]

    @functools.partial(jax.jit, donate_argnums=0)
    def copy_xla(x):
        return jax.lax.fori_loop(0, r, lambda i, x: x + 1.0, x)

    x_np, y_np = np.asarray(params).copy(), np.empty(p, np.float32)

    def copy_numpy(_):
        for _ in range(r // 2):
            np.add(x_np, 1.0, out=y_np)
            np.add(y_np, 1.0, out=x_np)

    # Each timer owns its arrays: the jitted steps donate theirs.
    timers = {"Adam-like, XLA": timing.timer(adam_like, (params, m, v)),
              "copy, XLA": timing.timer(copy_xla, jnp.asarray(x_np)), "copy, numpy": timing.timer(copy_numpy, None)}
    moved = {"Adam-like, XLA": 10 * 4 * p * r, "copy, XLA": 2 * 4 * p * r, "copy, numpy": 2 * 4 * p * (r // 2 * 2)}
    samples = timing.interleaved(timers, args.rounds)
    print(f"# python experiments/memory_bandwidth.py --elements {p} --steps {r} --rounds {args.rounds}")
    print(f"# {timing.machine_info()['cpu']}, {timing.machine_info().get('cores_usable')} usable cores; "
          f"{p * 4 / 1e6:.1f} MB per array; one Adam-like step compiles to {fusions} loop fusions")
    for name, secs in samples.items():
        per = moved[name] / r / 1e6
        print(f"{name:16s} {per:6.1f} MB moved per step; best {moved[name] / min(secs) / 1e9:5.1f} GB/s, "
              f"{min(secs) / r * 1e3:.2f} ms per step; per round: "
              f"{' '.join(f'{moved[name] / s / 1e9:.1f}' for s in secs)} GB/s")


if __name__ == "__main__":
    main()
