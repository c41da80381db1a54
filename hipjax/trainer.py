"""The host loop: build, compile once, call the chunk until done; evaluate, log, checkpoint."""

from __future__ import annotations

import dataclasses
import datetime
import json
import os
import signal
import sys
import threading
import time
from typing import Any

import jax
import numpy as np

import envs
from hipjax import checkpoint, logging as runlog
from hipjax.config import Config
from hipjax.program import Program


class TrainingDiverged(RuntimeError):
    pass


@dataclasses.dataclass
class Result:
    config: Config
    run_dir: str
    state: Any
    metrics: list[dict]       # one record per chunk
    evaluations: list[dict]   # one record per evaluation
    timings: dict
    parameters: dict          # parameter_count of the agent


class _StopRequest:
    """SIGINT (Ctrl-C) and SIGTERM ask the loop to stop after the chunk in flight, which is then
    logged and saved: a signal that raised inside the chunk's call would find its input donated
    and its output not yet returned. A second signal stops at once. (A job started with `&` from
    a script ignores SIGINT, so there only SIGTERM reaches it.) Off the main thread, where
    handlers cannot be set, Ctrl-C raises as usual."""

    def __init__(self):
        self.signal = None      # the first signal received
        self.saved = False      # the loop stopped on it and saved
        self.previous = {}

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self.previous[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum, frame):
        if self.signal is not None:
            raise KeyboardInterrupt(f"signal {signum} (second)")
        self.signal = signum
        print(f"\nsignal {signum}: stopping after the current chunk (again to stop at once)", file=sys.stderr)

    def __exit__(self, *exc):
        for sig, handler in self.previous.items():
            signal.signal(sig, handler)
        return False


def split_returns(returns: np.ndarray, split: dict) -> dict:
    """returns [S, 8] -> {split: {"mean", "stderr", "per_seed"}} (members averaged per seed)."""
    out = {}
    for name, members in split.items():
        per_seed = returns[:, list(members)].mean(axis=1)
        stderr = per_seed.std(ddof=1) / np.sqrt(len(per_seed)) if len(per_seed) > 1 else 0.0
        out[name] = {"mean": float(per_seed.mean()), "stderr": float(stderr), "per_seed": per_seed.tolist()}
    return out


def evaluation_split(values, train_members) -> dict:
    """{train, interpolation, extrapolation} -> member ids, from the members actually trained:
    a held-out member is an interpolation when its parameter lies between the smallest and the
    largest trained value, else an extrapolation (the paper's split for B, C, F, G). Empty
    splits are left out."""
    trained = sorted(int(m) for m in train_members)
    lo, hi = min(values[m] for m in trained), max(values[m] for m in trained)
    held = [m for m in range(len(values)) if m not in trained]
    split = {"train": tuple(trained),
             "interpolation": tuple(m for m in held if lo < values[m] < hi),
             "extrapolation": tuple(m for m in held if not lo < values[m] < hi)}
    return {k: v for k, v in split.items() if v}


def evaluation_record(step: int, out: dict, split: dict) -> dict:
    """Per seed and member as computed; per split averaged over members, then over seeds.
    `split` comes from `evaluation_split` (the members trained), and is stored with the record."""
    returns = np.asarray(out["returns"])
    ev = {"step": step, "returns": returns.tolist(), "member_mean": returns.mean(0).tolist(),
          "members_by_split": {k: list(v) for k, v in split.items()}, "split": split_returns(returns, split)}
    for key in ("theta", "theta_fewshot"):
        if key in out:
            ev[key] = np.asarray(out[key]).tolist()          # [S, 8, θ]: zero-shot θ table, fitted θ
    if "fewshot_returns" in out:
        few = np.asarray(out["fewshot_returns"])
        ev["fewshot"] = {"returns": few.tolist(), "split": split_returns(few, split)}
        ev["model_error"] = {}
        for key, curve in out.items():
            if key.startswith("model_error_"):
                curve = np.asarray(curve)                     # [S, steps + 1, 8]
                ev["model_error"][key[len("model_error_"):]] = {
                    name: curve[:, :, list(members)].mean(2).tolist() for name, members in split.items()}
    return ev


def schedule_warnings(config: Config) -> list[str]:
    """What a run's schedule will silently not do, said before any work."""
    out = []
    if config.steps <= config.warmup_steps:
        out.append(f"steps ({config.steps}) <= warmup_steps ({config.warmup_steps}): this run acts randomly "
                   "throughout and does no update; raise --steps or lower --warmup_steps")
    if config.eval_every > config.steps:
        out.append(f"eval_every ({config.eval_every}) > steps ({config.steps}): the only evaluation is the "
                   "one at the end")
    return out


def default_run_dir(config: Config) -> str:
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    return os.path.join("runs", f"{config.env.name}-{config.algo}-{stamp}")


def build(config: Config) -> Program:
    env = config.env
    family = envs.make(env.name, fidelity=env.fidelity, action_repeat=env.action_repeat,
                       episode_length=env.episode_length, sticky_p=env.sticky_p)
    return Program(config, family)


def train(config: Config, *, resume: bool = False, progress: bool = True, program: Program | None = None) -> Result:
    """Runs `config` to `config.steps` loop steps; with `resume`, continues the run directory's
    latest checkpoint exactly (refused if it was written by a different config)."""
    if config.steps % config.chunk_steps:
        raise ValueError(f"config field 'steps': must be a multiple of chunk_steps ({config.chunk_steps}), "
                         f"got {config.steps}")
    run_dir = config.out or default_run_dir(config)
    config = dataclasses.replace(config, out=run_dir)
    if os.path.exists(run_dir) and not os.path.isdir(run_dir):
        raise FileExistsError(f"--out {run_dir} is a file, not a run directory; choose another --out")
    holds_run = os.path.exists(os.path.join(run_dir, "config.json"))
    if resume and not os.path.isdir(os.path.join(run_dir, "checkpoints")):
        raise FileNotFoundError(f"--resume: {run_dir} holds no checkpoint to continue; drop --resume to start "
                                "a new run there, or point --out at the run to continue")
    used = FileExistsError(f"{run_dir} already holds a run; pass resume=True (--resume) to continue it, or "
                           "choose another --out (two runs in one directory would mix their records)")
    if not resume and holds_run:
        raise used
    os.makedirs(run_dir, exist_ok=True)
    mgr = checkpoint.manager(run_dir)
    if resume and mgr.latest_step() is None:
        raise FileNotFoundError(f"--resume: {run_dir}/checkpoints holds no checkpoint to continue; drop --resume "
                                "to start a new run there")
    if not resume and mgr.latest_step() is not None:
        raise used
    if resume:
        checkpoint.check_compatible(checkpoint.saved_config(mgr), config)  # before any compile
    for warning in schedule_warnings(config):
        print(f"warning: {warning}", file=sys.stderr)

    if program is not None:
        checkpoint.check_compatible(program.config, config)
    program = program or build(config)
    family = program.family
    split = evaluation_split(family.values, program.train_members)
    timings = {"train_members": len(program.train_members)}
    t0 = time.perf_counter()
    state = program.init(jax.random.PRNGKey(config.seed))
    jax.block_until_ready(state)
    timings["init_s"] = time.perf_counter() - t0
    parameters = parameter_count(jax.tree.map(lambda x: x[0], state.seeds.agent))
    with open(os.path.join(run_dir, "parameters.json"), "w") as f:
        json.dump(parameters, f, indent=2)
    if resume:
        restored = checkpoint.restore(mgr, state, config)
        if restored is not None:
            state = restored
    with open(os.path.join(run_dir, "config.json"), "w") as f:
        f.write(config.to_json())

    chunk, evaluate, compile_times = program.compiled(state)
    timings.update(compile_times)

    log = runlog.RunLog(run_dir, config.tensorboard)
    transitions_per_step = len(program.train_members)
    step = int(jax.device_get(state.step))
    bar = runlog.Progress(config.steps, step, transitions_per_step) if progress else None
    metrics_log, evals = [], []
    train_time = eval_time = 0.0
    stop = _StopRequest()
    try:
        stop.__enter__()
        while step < config.steps:
            t0 = time.perf_counter()
            state, summary = chunk(state)
            summary = jax.device_get(summary)
            train_time += time.perf_counter() - t0
            step = int(jax.device_get(state.step))
            if not np.all(summary["finite"]):
                bad = [k for k, ok in summary["finite_by_part"].items() if not np.all(ok)]
                raise TrainingDiverged(
                    f"training diverged before loop step {step}: non-finite values in "
                    f"{', '.join(bad)} (seeds {np.flatnonzero(~summary['finite']).tolist()}). "
                    f"The last good checkpoint in {run_dir}/checkpoints is kept; lower the learning rates "
                    "or check the rewards, then resume or restart.")
            scalars = {k: v for k, v in summary.items() if k not in ("finite", "finite_by_part", "last_return")}
            record = {"step": step, "env_steps": step * transitions_per_step,
                      "env_steps_per_s": config.chunk_steps * transitions_per_step / max(time.perf_counter() - t0, 1e-9),
                      **{k: np.mean(v) for k, v in scalars.items()},
                      "last_return": np.nanmean(summary["last_return"], axis=0) if np.isfinite(summary["last_return"]).any() else None,
                      "per_seed": {k: np.asarray(v).tolist() for k, v in scalars.items()}}
            if step % config.eval_every == 0 or step == config.steps:
                t0 = time.perf_counter()
                ev = evaluation_record(step, jax.device_get(evaluate(state)), split)
                eval_time += time.perf_counter() - t0
                log.write("eval", ev)
                evals.append(ev)
                record["eval"] = {k: v["mean"] for k, v in ev["split"].items()}
            log.write("metrics", record)
            metrics_log.append(record)
            if step % config.checkpoint_every == 0 or step == config.steps:
                checkpoint.save(mgr, state, config)
            if bar is not None:
                bar.update(step, **{f"R_{k[:5]}": f"{v:.0f}" for k, v in record.get("eval", {}).items()})
            if stop.signal is not None:
                if mgr.latest_step() != step:
                    checkpoint.save(mgr, state, config)
                print(f"interrupted: saved the state at loop step {step} to {run_dir}/checkpoints (its metrics "
                      "are logged); continue with --resume", file=sys.stderr)
                stop.saved = True
                raise KeyboardInterrupt(f"signal {stop.signal}")
    except KeyboardInterrupt:
        # A second signal, or Ctrl-C off the main thread: the state may be a donated buffer.
        if not stop.saved:
            latest = mgr.latest_step()
            print(f"\ninterrupted inside a chunk: nothing new saved; the last checkpoint "
                  f"({'loop step ' + str(latest) if latest is not None else 'none'}) is kept", file=sys.stderr)
        raise
    finally:
        stop.__exit__()
        if bar is not None:
            bar.close()
    timings.update(train_s=train_time, eval_s=eval_time)
    with open(os.path.join(run_dir, "timings.json"), "w") as f:
        json.dump(timings, f, indent=2)
    return Result(config=config, run_dir=run_dir, state=state, metrics=metrics_log, evaluations=evals,
                  timings=timings, parameters=parameters)


def parameter_count(agent) -> dict:
    """Trainable parameters of one seed's agent: every `*params` field of its state (nested
    states included), target copies excluded. {"total": n, "by_part": {path: n}}."""
    parts = {}

    def walk(node, prefix):
        if dataclasses.is_dataclass(node):
            for f in dataclasses.fields(node):
                if f.name.endswith("params") and not f.name.startswith("target"):
                    parts[prefix + f.name] = int(sum(np.size(x) for x in jax.tree.leaves(getattr(node, f.name))))
                elif dataclasses.is_dataclass(getattr(node, f.name)):
                    walk(getattr(node, f.name), f"{prefix}{f.name}.")

    walk(agent, "")
    return {"total": sum(parts.values()), "by_part": {k: v for k, v in parts.items() if v}}


def summary_text(result: Result) -> str:
    cfg = result.config
    lines = [f"hipjax: {cfg.algo} on {cfg.env.name}, {cfg.steps} loop steps x {cfg.seeds} seed(s), "
             f"{result.parameters['total']:,} parameters"]
    if result.evaluations:
        last = result.evaluations[-1]
        spread = cfg.seeds >= 2
        lines.append(f"evaluation at loop step {last['step']} ({cfg.eval_episodes} episode(s) per member, mean"
                     + (" ± standard error over seeds" if spread else " of the one seed") + "):")
        label = lambda name: f"{name} ({','.join(envs.MEMBERS[m] for m in last['members_by_split'][name])})"
        cell = lambda v: f"{v['mean']:8.1f}" + (f" ± {v['stderr']:.1f}" if spread else "")
        for name, v in last["split"].items():
            few = last.get("fewshot", {}).get("split", {}).get(name)
            lines.append(f"  {label(name):<26} {cell(v)}" + (f"   few-shot {cell(few)}" if few and name != "train" else ""))
        members = "  ".join(f"{m}:{r:.0f}" for m, r in zip(envs.MEMBERS, last["member_mean"]))
        lines.append(f"  per member     {members}")
    t = result.timings
    if t.get("train_s"):
        sps = len(result.metrics) * cfg.chunk_steps / t["train_s"]
        lines.append(f"speed: {sps:.0f} loop steps/s = {sps * t['train_members']:.0f} env-steps/s "
                     f"({t['train_members']} members), excluding compile ({t['compile_chunk_s']:.0f} s "
                     f"chunk, {t['compile_eval_s']:.0f} s evaluation); evaluation took {t['eval_s']:.0f} s")
    lines.append(f"run directory: {result.run_dir}")
    return "\n".join(lines)
