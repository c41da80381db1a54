"""The host loop: build, compile once, call the chunk until done; evaluate, log, checkpoint."""

from __future__ import annotations

import contextlib
import dataclasses
import datetime
import json
import os
import signal
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

import jax
import numpy as np

import envs
from hipjax import checkpoint, distributed, precision, records, sweep
from hipjax import config as config_lib
from hipjax import logging as runlog
from hipjax.algorithms import REGISTRY
from hipjax.config import Config, ConfigError
from hipjax.program import Program


class TrainingDiverged(RuntimeError):
    pass


@dataclasses.dataclass
class Result:
    config: Config
    run_dir: str
    state: Any
    metrics: list[dict]       # one record per chunk of this call
    evaluations: list[dict]   # one record per evaluation of this call
    timings: dict
    parameters: dict          # records.parameter_count of the agent
    summary: str = ""         # what the CLI prints; also <run_dir>/summary.txt
    changes: dict = dataclasses.field(default_factory=dict)  # a resume's {field: (saved, new)}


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


def schedule_warnings(config: Config) -> list[str]:
    """What a run's schedule will silently not do, said before any work."""
    out = []
    if config.steps <= config.warmup_steps:
        out.append(f"steps ({config.steps}) <= warmup_steps ({config.warmup_steps}): this run acts randomly "
                   "throughout and does no update; raise --steps or lower --warmup_steps")
    if config.eval_every > config.steps:
        out.append(f"eval_every ({config.eval_every}) > steps ({config.steps}): the only evaluation is the "
                   "one at the end")
    if config.sac.precision == "bf16" and jax.default_backend() == "cpu":
        if precision.cpu_bf16_units() == ():
            out.append("sac.precision=bf16 on a CPU without bf16 matrix units (no amx_bf16 or avx512_bf16 flag): "
                       "XLA converts every bf16 operand back to float32, so this run is slower than in f32, with "
                       "bf16's rounding; use --sac.precision f32 here (README, Precision)")
        elif config.env.obs != "state":
            out.append(f"sac.precision=bf16 with env.obs={config.env.obs}: on a CPU the convolutions gain nothing "
                       "from bf16 and its gradient products cost more, so pixel updates run slower than in f32 "
                       "(0.71-0.89x measured on an AMD EPYC with avx512_bf16); use --sac.precision f32 (README, "
                       "Precision)")
    own = {k: v for k, v in REGISTRY[config.algo].defaults.items() if config_lib.get(config, k) != v}
    if own:
        out.append(f"{config.algo} runs with " + ", ".join(f"{k}={config_lib.get(config, k)!r}" for k in own)
                   + " where its published defaults are " + ", ".join(f"{k}={v!r}" for k, v in own.items())
                   + " (Config.preset('cpu', algo=...) and the CLI start from them)")
    return out


def default_run_dir(config: Config) -> str:
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    return os.path.join("runs", f"{config.env.name}-{config.algo}-{stamp}")


def build(config: Config) -> Program:
    env = config.env
    # An impossible device layout is refused before the family's build (seconds of MuJoCo compiles).
    distributed.prepare_pipeline_process(config.pipeline)
    distributed.make_mesh(config, config.runs)
    distributed.pipeline_mesh(config)
    try:
        family = envs.make(env.name, fidelity=env.fidelity, action_repeat=env.action_repeat,
                           episode_length=env.episode_length, sticky_p=env.sticky_p, obs=env.obs,
                           image_size=env.image_size, camera=env.camera, frame_stack=env.frame_stack)
    except ValueError as err:     # envs stands alone; its refusals are usage errors here
        raise ConfigError(f"env: {err}") from err
    return Program(config, family)


def has_checkpoint(run_dir: str) -> bool:
    path = os.path.join(run_dir, "checkpoints")
    return os.path.isdir(path) and checkpoint.manager(run_dir).latest_step() is not None


def resume_config(run_dir: str, overrides: dict | None = None) -> tuple[Config, dict]:
    """The config to continue `run_dir` with: its latest checkpoint's config with `overrides`
    (dotted names) applied, and {field: (saved, new)} of what they change. Only the fields in
    `config.RESUMABLE_FIELDS` may change; any other is refused by name."""
    check_run_dir(run_dir, resume=True)
    saved = checkpoint.saved_config(checkpoint.manager(run_dir))
    config = config_lib.replace(saved, **{"out": run_dir, **(overrides or {})})
    changes = config_lib.differences(saved, config)
    refused = {k: v for k, v in changes.items() if k not in config_lib.RESUMABLE_FIELDS}
    if refused:
        raise ConfigError(
            f"--resume continues {run_dir} with its saved config, and these flags would change it: "
            + "; ".join(f"--{k} (saved {a!r}, given {b!r})" for k, (a, b) in refused.items())
            + f". A resume may change only {', '.join(config_lib.RESUMABLE_FIELDS)}; for another "
              "experiment start a new run with another --out.")
    return config, {k: v for k, v in changes.items() if k != "out"}


def recorded_value(run_dir: str, name: str):
    """A resumable field's value in the run's latest config, read from its records (config.json,
    then the changes of resumes.jsonl) without starting JAX, as the checkpoint's reader would; None
    where the run has no config.json."""
    try:
        with open(os.path.join(run_dir, "config.json")) as f:
            value = config_lib.get(Config.from_dict(json.load(f)), name)
    except (OSError, ValueError):
        return None
    for resume in runlog.read(run_dir, "resumes"):
        if name in resume.get("changes", {}):
            value = resume["changes"][name][1]
    return value


def check_run_dir(run_dir: str, resume: bool) -> None:
    """Before any work: --out must be a directory that holds a checkpoint with --resume, and no
    run without it (two runs in one directory would mix their records)."""
    if os.path.exists(run_dir) and not os.path.isdir(run_dir):
        raise ConfigError(f"--out {run_dir} is a file, not a run directory; choose another --out")
    if resume and not has_checkpoint(run_dir):
        raise ConfigError(f"--resume: {run_dir} holds no checkpoint to continue; drop --resume to start a new "
                          "run there, or point --out at the run to continue")
    if not resume and (os.path.exists(os.path.join(run_dir, "config.json"))
                       or os.path.isdir(os.path.join(run_dir, "checkpoints"))):
        raise ConfigError(f"{run_dir} already holds a run; pass resume=True (--resume) to continue it, or choose "
                          "another --out (two runs in one directory would mix their records)")


@contextlib.contextmanager
def _phase(log: Callable[[str], None], text: str, timings: dict | None = None, key: str | None = None):
    """One line per start-up phase with its seconds; an interrupt or a failure in it says where."""
    t0 = time.perf_counter()
    log(f"hipjax: {text} ...")
    try:
        yield
    except KeyboardInterrupt:
        log(f"hipjax: interrupted while {text}: nothing was trained or written")
        raise
    seconds = time.perf_counter() - t0
    if timings is not None and key:
        timings[key] = seconds
    log(f"hipjax: {text}: {seconds:.1f} s")


def memory_check(program: Program, key, available: int | None = None) -> dict:
    """Bytes of the train state and of its replay, in all and per device, refused before any
    allocation when a device's runs cannot fit it (`available` bytes per device; default: the
    accelerator's limit, or the host's available memory shared by its CPU devices). The refusal
    says how many runs per device would fit."""
    cfg, devices = program.config, program.devices
    abstract = program.abstract_init(key)
    need = sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(abstract))
    replay = sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(abstract.seeds.replay))
    per_device, per_run = need / devices, need / program.runs
    if available is None:
        device = jax.local_devices()[0]
        available = (device.memory_stats() or {}).get("bytes_limit")
        if available is None and (host := _available_host_memory()) is not None:
            available = host // jax.local_device_count()
    # The chunk donates its input, but its evaluation and checkpoint copies need room too.
    if available is not None and per_device > 0.8 * available:
        budget = 0.8 * available
        # The replay grows linearly with its capacity; the rest of the state does not.
        fits = int(cfg.replay_capacity * (budget - (per_device - replay / devices)) / (replay / devices))
        lower = (f"lower --replay_capacity to at most {fits}" if fits >= cfg.batch_size else "lower --replay_capacity")
        runs_fit = int(budget // per_run)
        what = f"{cfg.seeds} seeds" + (f" x {program.runs // cfg.seeds} sweep points" if cfg.sweep else "")
        raise ConfigError(
            f"the train state needs {per_device / 2**30:.1f} GiB per device ({replay / devices / 2**30:.1f} GiB of it "
            f"the replay: replay_capacity {cfg.replay_capacity} x {len(program.train_members)} members x "
            f"{program.local_runs} run(s); {program.runs} runs = {what} over {devices} device(s)), more than 80% of "
            f"the {available / 2**30:.1f} GiB available per device; "
            + (f"{runs_fit} run(s) per device would fit: lower --seeds or the sweep's values, or use more --devices; "
               if runs_fit >= 1 else "not even one run fits a device; ")
            + f"or {lower}" + (", or --env.image_size" if program.family.obs != "state" else ""))
    stored = sum(x.size * x.dtype.itemsize for x in jax.tree.leaves((abstract.seeds.replay.data,
                                                                       abstract.seeds.replay.frames)))
    per_member = stored // (program.runs * len(program.train_members))
    return {"state_bytes": int(need), "state_bytes_per_device": int(per_device), "replay_bytes": int(replay),
            "replay_bytes_per_member": int(per_member), "devices": devices, "runs": program.runs}


class _Records:
    """The run's metrics and evaluations, written by process 0 only: in the run directory for every
    run, and for a sweep also each point's own runs in its point directory."""

    def __init__(self, run_dir: str, point_dirs: list[str], config: Config, writer: bool):
        self.writer, self.config = writer, config
        self.main = runlog.RunLog(run_dir, config.tensorboard) if writer else None
        self.points = [runlog.RunLog(d) for d in point_dirs] if writer else []
        self.last_eval = {}

    def write(self, kind: str, record: dict, of_point: Callable[[int, slice], dict]) -> None:
        """`record` of every run; `of_point(index, runs)` the same record of one point's runs."""
        if not self.writer:
            return
        self.main.write(kind, record)
        for index, log in enumerate(self.points):
            point = of_point(index, sweep.runs_of_point(self.config, index))
            if kind == "eval":
                self.last_eval[index] = {k: v["mean"] for k, v in point["split"].items()}
            log.write(kind, point)


def _available_host_memory() -> int | None:
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


def train(config: Config, *, resume: bool = False, progress: bool = True, program: Program | None = None) -> Result:
    """Runs `config` to `config.steps` loop steps and writes the run directory (config,
    parameters, metrics and evaluations as JSONL and CSV, checkpoints, curves.png, members.png,
    summary.txt); returns the `Result`, whose `summary` is what the CLI prints. With `resume`,
    continues the run directory's latest checkpoint exactly (refused if it was written by a
    config that differs in more than `config.RESUMABLE_FIELDS`; `resume_config` builds one).
    Nothing is written before the program has compiled."""
    distributed.prepare_pipeline_process(config.pipeline)     # before anything starts JAX's backends
    run_dir = config.out or default_run_dir(config)
    config = dataclasses.replace(config, out=run_dir)
    check_run_dir(run_dir, resume)
    distributed.barrier("hipjax: run directory checked")    # by every process, before process 0 writes there
    writer = distributed.is_writer()
    changes = {}
    if resume:
        saved = checkpoint.saved_config(checkpoint.manager(run_dir))
        checkpoint.check_compatible(saved, config)
        changes = {k: v for k, v in config_lib.differences(saved, config).items() if k != "out"}
    for warning in schedule_warnings(config):
        print(f"warning: {warning}", file=sys.stderr)
    if program is not None:
        checkpoint.check_compatible(program.config, config)
    log = (lambda text: print(text, file=sys.stderr, flush=True)) if progress and writer else (lambda text: None)

    timings = {}
    key = jax.random.PRNGKey(config.seed)
    if program is None:
        with _phase(log, f"building {config.env.name} (8 members, {config.env.fidelity} physics)", timings, "build_s"):
            program = build(config)
    runs = f"{config.seeds} seed(s)" + (f" x {config.runs // config.seeds} sweep points" if config.sweep else "")
    where = f" on {program.devices} devices" if program.devices > 1 else ""
    if program.pipe_mesh is not None:
        cpu = jax.default_backend() == "cpu"
        pool = f", an intra-op pool of {distributed.cpu_pool_threads()} threads" if cpu else ""
        where = f", pipelined on two devices{pool}"
    with _phase(log, f"initialising {runs}{where}", timings, "init_s"):
        timings.update(memory_check(program, key))
        state = program.init(key)
        jax.block_until_ready(state)
    mgr = checkpoint.manager(run_dir) if resume else None
    if resume:
        state = checkpoint.restore(mgr, state, config)
    chunk, evaluate, compile_times = program.compiled(state, phase=lambda text: _phase(log, text))
    timings.update(compile_times)

    if writer:
        os.makedirs(run_dir, exist_ok=True)
    distributed.barrier("hipjax: run directory made")
    mgr = mgr or checkpoint.manager(run_dir)
    parameters = records.parameter_count(jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape[1:], x.dtype),
                                                      state.seeds.agent))
    step = program.step_of(state)
    point_dirs = sweep.point_dirs(config, run_dir)
    if writer:
        with open(os.path.join(run_dir, "parameters.json"), "w") as f:
            json.dump(parameters, f, indent=2)
        if resume:
            timings["resumed_at"] = step
            runlog.RunLog(run_dir).write("resumes", {"step": step, "time": datetime.datetime.now().isoformat(
                timespec="seconds"), "changes": {k: list(v) for k, v in changes.items()}})
        else:
            with open(os.path.join(run_dir, "config.json"), "w") as f:
                f.write(config.to_json())
            # Each sweep point's records as a run directory of its own (config, metrics, evaluations),
            # so the plots and the comparisons group by the swept value.
            for point_dir, point_config in zip(point_dirs, sweep.point_configs(config)):
                os.makedirs(point_dir, exist_ok=True)
                with open(os.path.join(point_dir, "config.json"), "w") as f:
                    f.write(dataclasses.replace(point_config, out=point_dir).to_json())
    elif resume:
        timings["resumed_at"] = step

    split = records.evaluation_split(program.family.values, program.train_members)
    timings["train_members"] = len(program.train_members)
    log_file = _Records(run_dir, point_dirs, config, writer)
    transitions_per_step = len(program.train_members)
    bar = runlog.Progress(config.steps, step, transitions_per_step) if progress else None
    metrics_log, evals = [], []
    train_time = eval_time = 0.0
    stop = _StopRequest()
    try:
        stop.__enter__()
        while step < config.steps:
            t0 = time.perf_counter()
            state, summary = chunk(state)
            summary = distributed.fetch(summary)
            train_time += time.perf_counter() - t0
            step = program.step_of(state)
            if not np.all(summary["finite"]):
                bad = [k for k, ok in summary["finite_by_part"].items() if not np.all(ok)]
                runs = ", ".join(sweep.run_name(config, r) for r in np.flatnonzero(~summary["finite"]))
                raise TrainingDiverged(
                    f"training diverged before loop step {step}: non-finite values in "
                    f"{', '.join(bad)} ({runs}). "
                    f"The last good checkpoint in {run_dir}/checkpoints is kept; lower the learning rates "
                    "or check the rewards, then resume or restart.")
            seconds = max(time.perf_counter() - t0, 1e-9)
            speed = {"env_steps": step * transitions_per_step,
                     "env_steps_per_s": config.chunk_steps * transitions_per_step / seconds}
            record = records.chunk_record(step, summary, speed)
            evaluated = step % config.eval_every == 0 or step == config.steps
            if evaluated:
                t0 = time.perf_counter()
                out = distributed.fetch(evaluate(state))
                eval_time += time.perf_counter() - t0
                ev = records.evaluation_record(step, out, split)
                log_file.write("eval", ev, lambda _, runs: records.evaluation_record(
                    step, records.runs_of(out, runs), split))
                evals.append(ev)
                record["eval"] = {k: v["mean"] for k, v in ev["split"].items()}
            log_file.write("metrics", record, lambda index, runs: records.chunk_record(
                step, records.runs_of(summary, runs), speed, log_file.last_eval.get(index) if evaluated else None))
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
    text = records.summary_text(config, parameters=parameters, evaluations=evals, timings=timings,
                                chunks=len(metrics_log), run_dir=run_dir, changes=changes)
    if writer:
        with open(os.path.join(run_dir, "timings.json"), "w") as f:
            json.dump(timings, f, indent=2)
        with open(os.path.join(run_dir, "summary.txt"), "w") as f:
            f.write(text + "\n")
        from hipjax import plot

        try:
            plot.run_figures(run_dir)
        except Exception as err:
            print(f"warning: the run is saved, but its figures could not be drawn ({type(err).__name__}: {err}); "
                  f"retry with `python -m hipjax plot {run_dir}`", file=sys.stderr)
    return Result(config=config, run_dir=run_dir, state=state, metrics=metrics_log, evaluations=evals,
                  timings=timings, parameters=parameters, summary=text, changes=changes)
