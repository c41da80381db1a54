"""The precision and width rows: matrix products, the update ceiling and the whole program in
float32 and bf16 (`sac.precision`) at widths 256 and 1024 (the CPU default and the paper's), at
the original's schedule (facebookresearch/mtrl's multi-task SAC: 4 training envs, one joint
update of 4 x 32 samples per loop step, actor and target every step, α0 = 1).

    python -m hipjax bench --precision --env walker_walk_v0 [--steps 200] [--repeats 3]

- products: GFLOP/s of [N, W] @ [W, W] (N = the update's rows) in each layout autodiff makes,
  `x @ w` (forward), `x.T @ g` (weight gradient), `g @ w.T` (input gradient), bf16's
  materialised transposes (hipjax.precision: the transpose, then a plain product, both timed),
  and the input gradient as the bf16 VJP computes it (which side it transposes depends on W).
- update: `algo.update` alone, K in a scan, per width and precision.
- program: `train_chunk` of one seed, K loop steps, per width and precision; and in float32
  with the seed axis kept as a size-1 vmap (the layout before issue 16), beside the unbatched
  one.
Every call is timed in interleaved rounds; a ratio is the median of its per-round ratios.
"""

from __future__ import annotations

import datetime
import json
import math
import os
from collections.abc import Callable

import jax
import jax.numpy as jnp

from hipjax import config as config_lib
from hipjax.bench.measure import bench_config, program_timer, steps_or_default, update_batch_shape, update_timer
from hipjax.bench.report import _command, _jsonable
from hipjax.bench.timing import _commit, interleaved, machine_info, median, timer
from hipjax.precision import input_gradient, materialised_transpose
from hipjax.program import Program

ORIGINAL_SCHEDULE = {"algo": "sac", "update": "joint", "batch_size": 32, "sac.actor_update_period": 1,
                     "sac.target_update_period": 1, "sac.init_temperature": 1.0}
WIDTHS = (256, 1024)
PRODUCT_FLOPS_PER_CALL = 2e9
LAYOUTS = ("x @ w", "x.T @ g", "g @ w.T", "x.T @ g, transpose materialised", "g @ w.T, transpose materialised")
VJP_INPUT_GRADIENT = "g @ w.T, as the bf16 VJP computes it"
BF16_ONLY = ("x.T @ g, transpose materialised", "g @ w.T, transpose materialised", VJP_INPUT_GRADIENT)


class VmappedOneSeed(Program):
    """The program's chunk with its seed axis always vmapped, one seed included (the layout before
    issue 16; only the chunk is timed)."""

    def _vmaps_seeds(self) -> bool:
        return True


def _product_scan(layout: str, width: int, rows: int, dtype, key):
    """(run, state, flops): R products of one layout per call of `run(state) -> state`.

    The operands are passed in as arguments and carried from step to step through a barrier, so
    that every step computes its transposes afresh as the update does: a weight that is a
    compile-time constant has its transpose folded at compile time, one that XLA sees unchanged in
    every step has it hoisted out of the loop, and operands cycled through a stack (`ws[i % 4]`)
    make every product and transpose read a dynamic slice, which ran them at half speed or below
    (measured on an AMD EPYC)."""
    k_x, k_w, k_g = jax.random.split(key, 3)
    x = jax.random.normal(k_x, (rows, width)).astype(dtype)
    w = (jax.random.normal(k_w, (width, width)) / math.sqrt(width)).astype(dtype)
    g = jax.random.normal(k_g, (rows, width)).astype(dtype)
    r = int(max(4, math.ceil(PRODUCT_FLOPS_PER_CALL / (2.0 * rows * width * width))))

    @jax.jit
    def run(state):
        def body(carry, _):
            acc, operands = carry
            return (acc + _product(layout, *operands).sum(), jax.lax.optimization_barrier(operands)), None

        return jax.lax.scan(body, state, None, length=r)[0]

    return run, (jnp.zeros((), jnp.float32), (x, w, g)), r * 2.0 * rows * width * width


def _product_timer(layout: str, width: int, rows: int, dtype, key):
    run, state, flops = _product_scan(layout, width, rows, dtype, key)
    return timer(run, state), flops


def _product(layout: str, x, w, g):
    if layout == VJP_INPUT_GRADIENT:
        return input_gradient(g, w)
    a, b = _operands(layout, x, w, g)
    return jax.lax.dot_general(a, b, (((1,), (0,)), ((), ())), preferred_element_type=jnp.float32)


def _operands(layout: str, x, w, g):
    """The two operands of a layout as a plain [N, K] @ [K, M] product reads them."""
    return {"x @ w": (x, w), "x.T @ g": (x.T, g), "g @ w.T": (g, w.T),
            "x.T @ g, transpose materialised": (materialised_transpose(x), g),
            "g @ w.T, transpose materialised": (g, materialised_transpose(w))}[layout]


def precision_rows(config, *, widths=WIDTHS, steps: int | None = None, repeats: int = 3,
                   log: Callable[[str], None] = print, out_dir: str | None = None) -> dict:
    from hipjax import trainer

    base = config_lib.replace(config, **ORIGINAL_SCHEDULE)
    k = steps_or_default(steps, 200)
    fam = trainer.build(bench_config(base, k)).family
    members = len(base.env.train_members or fam.split["train"])
    rows_n = math.prod(update_batch_shape(base, members))
    key = jax.random.PRNGKey(base.seed)
    timers, flops, programs = {}, {}, {}
    log(f"precision rows: {base.env.name}, the original's schedule, widths {', '.join(map(str, widths))}, "
        f"K = {k} loop steps, {repeats} interleaved rounds")
    for width in widths:
        for dtype in (jnp.float32, jnp.bfloat16):
            for layout in LAYOUTS + (VJP_INPUT_GRADIENT,):
                if layout in BF16_ONLY and dtype == jnp.float32:
                    continue
                name = f"product {jnp.dtype(dtype).name} {layout}, width {width}"
                timers[name], flops[name] = _product_timer(layout, width, rows_n, dtype, jax.random.fold_in(key, width))
        for precision in ("f32", "bf16"):
            at = {"sac.hidden": (width, width), "sac.precision": precision}
            cfg = bench_config(config_lib.replace(base, **at), k)
            log(f"  compiling the update and the program, width {width}, {precision} ...")
            program = Program(cfg, fam)
            timers[f"update {precision}, width {width}"], _ = update_timer(program, k, jax.random.fold_in(key, 1))
            timers[f"program {precision}, width {width}"], _ = program_timer(program, jax.random.fold_in(key, 2),
                                                                            with_eval_compile=False)
            programs[width, precision] = cfg
            if precision == "f32":
                log(f"  compiling the program with a size-1 seed vmap, width {width} ...")
                timers[f"program f32 seed-vmapped, width {width}"], _ = program_timer(
                    VmappedOneSeed(cfg, fam), jax.random.fold_in(key, 2), with_eval_compile=False)
    log(f"  {repeats} rounds of {len(timers)} calls ...")
    samples = interleaved(timers, repeats)

    def ratio(a, b):
        return median([x / y for x, y in zip(samples[a], samples[b])])

    products = [{"name": name, "gflops": flops[name] / min(samples[name]) / 1e9} for name in flops]
    table = []
    for width in widths:
        for precision in ("f32", "bf16"):
            upd, prog = f"update {precision}, width {width}", f"program {precision}, width {width}"
            table.append({"width": width, "precision": precision,
                          "updates_per_s": k / min(samples[upd]),
                          "env_steps_per_s": k * members / min(samples[prog]),
                          "program_over_update_s": ratio(prog, upd)})
        table[-1]["bf16_update_speedup"] = ratio(f"update f32, width {width}", f"update bf16, width {width}")
        table[-1]["bf16_program_speedup"] = ratio(f"program f32, width {width}", f"program bf16, width {width}")
        vmapped = f"program f32 seed-vmapped, width {width}"
        table[-2]["unbatched_over_vmapped_speedup"] = ratio(vmapped, f"program f32, width {width}")
        table[-2]["seed_vmapped_env_steps_per_s"] = k * members / min(samples[vmapped])
    record = {"command": _command(), "commit": _commit(),
              "date": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
              "machine": machine_info(), "env": base.env.name, "loop_steps": k, "members": members,
              "update_rows": rows_n, "schedule": ORIGINAL_SCHEDULE, "repeats": repeats,
              "statistic": "rates: best call; ratios: median of per-round ratios",
              "products": products, "rows": table, "seconds": samples,
              "configs": {f"{w}-{p}": c.to_dict() for (w, p), c in programs.items()}}
    log(markdown(record))
    if out_dir is not None:
        os.makedirs(out_dir, exist_ok=True)
        stem = os.path.join(out_dir, f"precision-{base.env.name}")
        with open(stem + ".json", "w") as f:
            json.dump(_jsonable(record), f, indent=2, default=str)
        with open(stem + ".md", "w") as f:
            f.write(markdown(record))
        record["files"] = [stem + ".json", stem + ".md"]
    return record


def markdown(record: dict) -> str:
    m = record["machine"]
    lines = [f"# Precision and width rows: {record['env']} ({record['date']}, commit {record['commit']})", "",
             "```", record["command"], "```", "",
             f"{m.get('cpu', '')}, {m.get('cores')} cores, bf16 matrix units: {m.get('bf16_units', '?')}; "
             f"the original's schedule ({record['members']} members, one joint update of {record['update_rows']} "
             f"rows per loop step, actor and target every step), K = {record['loop_steps']} loop steps, "
             f"{record['repeats']} interleaved rounds; {record['statistic']}.", "",
             f"Products [{record['update_rows']}, W] @ [W, W]:", "",
             "| product | GFLOP/s |", "|---|---:|",
             *[f"| {p['name']} | {p['gflops']:.0f} |" for p in record["products"]], "",
             "| width | precision | updates/s (update alone) | env-steps/s (program, 1 seed) | program s / update s | "
             "bf16 speed-up (update, program) | unbatched / size-1 vmap (program) |",
             "|---:|---|---:|---:|---:|---|---|"]
    for r in record["rows"]:
        bf16 = (f"{r['bf16_update_speedup']:.2f}x, {r['bf16_program_speedup']:.2f}x"
                if "bf16_update_speedup" in r else "")
        vmap = (f"{r['unbatched_over_vmapped_speedup']:.2f}x ({r['seed_vmapped_env_steps_per_s']:.0f} env-steps/s "
                "vmapped)") if "unbatched_over_vmapped_speedup" in r else ""
        lines.append(f"| {r['width']} | {r['precision']} | {r['updates_per_s']:.1f} | {r['env_steps_per_s']:.0f} | "
                     f"{r['program_over_update_s']:.2f} | {bf16} | {vmap} |")
    return "\n".join(lines) + "\n"
