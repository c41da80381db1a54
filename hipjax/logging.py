"""Run outputs: metrics as JSONL and CSV, a progress bar, optional TensorBoard."""

from __future__ import annotations

import csv
import json
import math
import os
import time

import numpy as np


def _flat(record: dict, prefix: str = "") -> dict:
    out = {}
    for key, value in record.items():
        if isinstance(value, dict):
            out.update(_flat(value, f"{prefix}{key}/"))
        else:
            out[f"{prefix}{key}"] = value
    return out


def to_python(x):
    if isinstance(x, dict):
        return {k: to_python(v) for k, v in x.items()}
    arr = np.asarray(x)
    if arr.ndim == 0:
        v = arr.item()
        return None if isinstance(v, float) and not math.isfinite(v) else v
    return [to_python(v) for v in arr]


class RunLog:
    """Appends one record per chunk (and per evaluation) to metrics.jsonl / eval.jsonl and CSVs."""

    def __init__(self, run_dir: str, tensorboard: bool = False):
        self.run_dir = run_dir
        os.makedirs(run_dir, exist_ok=True)
        self._writer = None
        if tensorboard:
            try:
                from flax.metrics import tensorboard as tb
                self._writer = tb.SummaryWriter(os.path.join(run_dir, "tensorboard"))
            except Exception as err:  # TensorBoard is optional; say why it is off
                print(f"TensorBoard disabled: {err}")

    def write(self, kind: str, record: dict) -> None:
        record = to_python(record)
        with open(os.path.join(self.run_dir, f"{kind}.jsonl"), "a") as f:
            f.write(json.dumps(record) + "\n")
        flat = {k: v for k, v in _flat(record).items() if not isinstance(v, list)}
        path = os.path.join(self.run_dir, f"{kind}.csv")
        new = not os.path.exists(path)
        with open(path, "a", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=list(flat), extrasaction="ignore")
            if new:
                writer.writeheader()
            writer.writerow(flat)
        if self._writer is not None:
            for key, value in flat.items():
                if isinstance(value, (int, float)) and key != "step":
                    self._writer.scalar(f"{kind}/{key}", value, record["step"])
            self._writer.flush()


def read(run_dir: str, kind: str) -> list[dict]:
    path = os.path.join(run_dir, f"{kind}.jsonl")
    if not os.path.exists(path):
        return []
    with open(path) as f:
        return [json.loads(line) for line in f if line.strip()]


class Progress:
    """A tqdm bar over loop steps with env-steps/s, ETA and the last returns."""

    def __init__(self, total: int, start: int, env_steps_per_loop_step: int):
        from tqdm import tqdm

        self.bar = tqdm(total=total, initial=start, unit="step", dynamic_ncols=True, mininterval=1.0)
        self.per_step = env_steps_per_loop_step
        self.t0, self.s0 = time.perf_counter(), start

    def update(self, step: int, **postfix) -> float:
        self.bar.update(step - self.bar.n)
        elapsed = time.perf_counter() - self.t0
        sps = (step - self.s0) * self.per_step / max(elapsed, 1e-9)
        self.bar.set_postfix(env_sps=f"{sps:.0f}", **postfix)
        return sps

    def close(self):
        self.bar.close()
