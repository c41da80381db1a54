"""Issue 16, item 3: the float32 product rates of the original's torch and of hipjax's XLA on this
machine, for the SAC update's products at width W: [128, W] @ [W, W] (forward), x.T @ g (weight
gradient) and g @ w.T (input gradient), 128 rows as in the original's batch.

Each round times the three products in this process (XLA, a jitted scan of R products on 4
distinct inputs, best of 3 calls) and then in a subprocess of the original's Python (torch.mm,
R products, torch.set_num_threads(2), best of 3), so each ratio is taken within a round. A
ratio above 1 means XLA's product is faster.

    python experiments/torch_xla_products.py --torch_python /work/orig/venv/bin/python [--widths 1024,256] [--rounds 3]
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time

import jax
import jax.numpy as jnp

from hipjax.bench.timing import _commit, machine_info

ROWS = 128
LAYOUTS = ("x @ w", "x.T @ g", "g @ w.T")

TORCH_SCRIPT = """
import json, sys, time, torch
torch.set_num_threads(2)
rows, w, r = int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3])
g = torch.Generator().manual_seed(0)
xs = [torch.randn(rows, w, generator=g) for _ in range(4)]
gs = [torch.randn(rows, w, generator=g) for _ in range(4)]
k = torch.randn(w, w, generator=g) / w ** 0.5
calls = {"x @ w": lambda i: torch.mm(xs[i % 4], k), "x.T @ g": lambda i: torch.mm(xs[i % 4].t(), gs[i % 4]),
         "g @ w.T": lambda i: torch.mm(gs[i % 4], k.t())}
out = {}
with torch.no_grad():
    for name, f in calls.items():
        best = float("inf")
        for _ in range(4):                       # the first call is a warm-up
            t0 = time.perf_counter()
            for i in range(r):
                y = f(i)
            best = min(best, time.perf_counter() - t0)
        out[name] = r * 2.0 * rows * w * w / best / 1e9
print(json.dumps({"gflops": out, "torch": torch.__version__, "threads": torch.get_num_threads()}))
"""


def xla_rates(w: int, r: int) -> dict[str, float]:
    keys = jax.random.split(jax.random.PRNGKey(0), 3)
    xs = jax.random.normal(keys[0], (4, ROWS, w))
    gs = jax.random.normal(keys[1], (4, ROWS, w))
    k = jax.random.normal(keys[2], (w, w)) / w ** 0.5
    products = {"x @ w": (lambda x, g: x @ k, (ROWS, w)), "x.T @ g": (lambda x, g: x.T @ g, (w, w)),
                "g @ w.T": (lambda x, g: g @ k.T, (ROWS, w))}
    out = {}
    for name, (product, shape) in products.items():
        @jax.jit
        def run(acc, product=product):
            def body(acc, i):
                pick = lambda a: jax.lax.dynamic_index_in_dim(a, i % 4, keepdims=False)
                return acc + product(pick(xs), pick(gs)), None
            return jax.lax.scan(body, acc, jnp.arange(r))[0]

        acc = jax.block_until_ready(run(jnp.zeros(shape)))       # compile and warm up
        best = float("inf")
        for _ in range(3):
            t0 = time.perf_counter()
            acc = jax.block_until_ready(run(acc))
            best = min(best, time.perf_counter() - t0)
        out[name] = r * 2.0 * ROWS * w * w / best / 1e9
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--torch_python", default="/work/orig/venv/bin/python")
    ap.add_argument("--widths", default="1024,256")
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
    widths = [int(w) for w in args.widths.split(",")]
    print(f"# python {' '.join(sys.argv)}\n"
          f"# commit {_commit()}, {time.strftime('%Y-%m-%d %H:%M %Z')}\n# machine {json.dumps(machine_info())}\n"
          f"# GFLOP/s of float32 [{ROWS}, W] products, best of 3 calls of R products; one XLA and one torch "
          "measurement per round and width", flush=True)
    rates = {(lib, w): [] for lib in ("xla", "torch") for w in widths}
    for rnd in range(args.rounds):
        for w in widths:
            r = max(20, int(4e9 / (2.0 * ROWS * w * w)))           # ~4 GFLOP per call (5.4 at width 1024)
            rates["xla", w].append(xla_rates(w, r))
            done = subprocess.run([args.torch_python, "-c", TORCH_SCRIPT, str(ROWS), str(w), str(r)],
                                  check=True, capture_output=True, text=True)
            torch = json.loads(done.stdout)
            rates["torch", w].append(torch["gflops"])
            print(f"round {rnd} width {w:4d} " + "  ".join(
                f"{name}: xla {rates['xla', w][-1][name]:.0f} torch {torch['gflops'][name]:.0f}" for name in LAYOUTS)
                + f"  (torch {torch['torch']}, {torch['threads']} threads)", flush=True)
    print("\n| width | product | XLA GFLOP/s | torch GFLOP/s | XLA / torch, per round |\n|---:|---|---:|---:|---|")
    for w in widths:
        for name in LAYOUTS:
            xla = [r[name] for r in rates["xla", w]]
            torch = [r[name] for r in rates["torch", w]]
            ratios = [a / b for a, b in zip(xla, torch)]
            print(f"| {w} | `{name}` | {statistics.median(xla):.0f} | {statistics.median(torch):.0f} | "
                  f"**{statistics.median(ratios):.2f}** ({', '.join(f'{x:.2f}' for x in ratios)}) |")


if __name__ == "__main__":
    main()
