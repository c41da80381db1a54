"""The bench's table as text, markdown and JSON."""

from __future__ import annotations

import json
import math
import os
import shlex
import sys

import numpy as np


def _row(name, value, unit, detail=""):
    return {"name": name, "value": value, "unit": unit, "detail": detail}


def _fmt(value, unit=""):
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    if unit in ("", "x") or abs(value) < 10:
        return f"{value:.3g}" if unit != "s" else f"{value:.1f}"
    return f"{value:,.0f}"



def _span(values) -> str:
    return f"{min(values):.2f}-{max(values):.2f}" if values else "-"


def _target(name, ok, detail):
    return {"target": name, "status": "SKIP" if ok is None else ("PASS" if ok else "MISS"), "detail": detail}


def _command() -> str:
    argv = sys.argv[1:] if sys.argv and sys.argv[0].endswith(("__main__.py", "hipjax")) else sys.argv
    return "python -m hipjax " + " ".join(shlex.quote(a) for a in argv)



def text_table(record: dict) -> str:
    rows = record["table"]
    w_name = max(len(r["name"]) for r in rows)
    w_val = max(len(_fmt(r["value"], r["unit"])) for r in rows)
    w_unit = max(len(r["unit"]) for r in rows)
    lines = [f"{'row':<{w_name}}  {'value':>{w_val}}  {'unit':<{w_unit}}  detail"]
    lines += [f"{r['name']:<{w_name}}  {_fmt(r['value'], r['unit']):>{w_val}}  {r['unit']:<{w_unit}}  {r['detail']}"
              for r in rows]
    lines.append("targets:")
    lines += [f"  {t['status']:<4}  {t['target']} ({t['detail']})" for t in record["targets"]]
    return "\n".join(lines)


def markdown(record: dict) -> str:
    m = record["machine"]
    lines = [f"# Bench: {record['algo']} on {record['env']}", "",
             f"- date: {record['date']}",
             f"- machine: {m['cpu']}"
             + (f" (cpu family/model {m['cpu_family_model']})" if m.get("cpu_family_model") else "")
             + f", {m['cores']} cores"
             + (f" ({m['cores_usable']} usable)" if "cores_usable" in m else "")
             + (f", load average {', '.join(f'{x:.1f}' for x in m['load_average'])} at the start"
                if "load_average" in m else ""),
             f"- commit: {m.get('commit') or 'not recorded'}",
             f"- versions: jax {m['jax']}, jaxlib {m['jaxlib']}, brax {m['brax']}, mujoco {m['mujoco']}, "
             f"Python {m['python']}, backend {m['backend']}",
             f"- work: K = {record['loop_steps']} loop steps x {record['members']} training members, "
             f"{record['updates_per_loop_step']} update(s) per loop step; {record['statistic']}, "
             f"{record['repeats']} repeats after a warm-up call (compile excluded); the rows of n runs (seeds, "
             f"sweep, devices) time chunks of K / 2n loop steps (n > 1); the seeds and sweep rows in the last "
             f"{record['seed_rounds']} rounds, after the other calls (the 1-seed row: the program's calls "
             "there)"
             + ("" if "skipped" in (record["rows"].get("devices") or {"skipped": ""})
                else "; the devices rows in rounds of their own, in a subprocess")
             + ("; the rounds are the peer's timed epochs, each followed by one call of every timer (of the seeds "
                "and sweep rows in those last rounds only)"
                if record.get("rounds") == "the peer's timed epochs" else ""),
             "", "```", record["command"], "```", "",
             "| row | value | unit | detail |", "|---|---:|---|---|"]
    lines += [f"| {r['name']} | {_fmt(r['value'], r['unit'])} | {r['unit']} | {r['detail']} |" for r in record["table"]]
    lines += ["", "| target | status | measured |", "|---|---|---|"]
    lines += [f"| {t['target']} | {t['status']} | {t['detail']} |" for t in record["targets"]]
    return "\n".join(lines) + "\n"


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.generic,)):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def write(record: dict, out_dir: str) -> list[str]:
    os.makedirs(out_dir, exist_ok=True)
    stem = os.path.join(out_dir, f"{record['env']}-{record['algo']}")
    with open(stem + ".json", "w") as f:
        json.dump(_jsonable({k: v for k, v in record.items() if k != "files"}), f, indent=2)
    with open(stem + ".md", "w") as f:
        f.write(markdown(record))
    return [stem + ".json", stem + ".md"]
