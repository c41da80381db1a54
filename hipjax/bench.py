"""`python -m hipjax bench`: where a training run's time goes, measured in one process.

    python -m hipjax bench --env walker_run_v1 --algo sac [--steps N] [--quick] [--no_peer]

K = the loop steps of one measurement (`--steps`, default the config's chunk_steps); the
program is built with chunk_steps = K, one seed (the `seeds` rows cover 1, 2, 4, 8 seeds) and
a warm-up of at most K/2 loop steps, so every chunk after the first is all updates. Every
timed call comes after a warm-up call (compile excluded); all samples are kept in the JSON.

This machine's speed drifts by tens of percent over minutes, so each ratio is taken between
calls made next to each other: the simulation, update and program rows are timed in
interleaved rounds (one call of each per round), and the peer's training epochs alternate with
chunks of our program (timed from Brax's progress callback, which its own epoch clock
excludes). A ratio row reports the median over rounds (or epoch pairs) of the per-round ratio;
a rate row reports its best call.

- simulation ceiling: the batched family step of the training members alone, random actions,
  K steps in one jitted `lax.scan`.
- update ceiling: `program.algo.update` alone, on a fixed random batch of the shape the
  program passes ([T, B] for update="joint", [1, B] for "per_task"), K * updates-per-loop-step
  updates in one scan.
- matmul ceiling: float32 GFLOP/s of jitted [N, in] @ [in, out] matmuls for every Dense kernel
  shape of the agent (N = the update's rows), combined weighted by each shape's FLOPs; the
  update's FLOPs from XLA's cost analysis, and achieved update GFLOP/s over that ceiling.
- program: `program.train_chunk` (compiled ahead of time), loop steps * T / s and updates/s.
- efficiency: (simulation seconds + update seconds) / program seconds for the same work, per
  round.
- peer: Brax's SAC on the same family (Playground's domain-randomisation wrapper holding our
  stacked training-member model), same envs, batch rows, updates per env step, widths, action
  repeat and episode length; program/peer per pair of a Brax epoch and the chunk right after it.
- program, peer schedule (SAC): the program with actor, temperature and target stepped on every
  update, as Brax's SAC does, instead of the paper's every second loop step: the same FLOPs as
  the peer, so program/peer is reported both ways.
- compile: chunk and evaluation compile seconds (`Program.compiled`).
- seeds n: total env-steps/s of the chunk with n seeds vmapped, and seconds per seed-chunk.

No assertion on speed anywhere: targets are printed as PASS/MISS.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime
import functools
import json
import math
import os
import platform
import shlex
import sys
import time
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from hipjax import config as config_lib
from hipjax.config import Config, ConfigError
from hipjax.program import Program
from hipjax.types import Transition

SEED_COUNTS = (1, 2, 4, 8)
QUICK_SEED_COUNTS = (1, 2)
DEFAULT_OUT = os.path.join("experiments", "results", "bench")
TARGETS = {"efficiency": 0.85, "peer_ratio": 1.2, "compile_chunk_s": 60.0}
MATMUL_FLOPS_PER_CALL = 1e10    # work per timed matmul call (~50-100 ms on a CPU core pair)


# -- helpers --------------------------------------------------------------------------------------
Timer = Callable[[], float]


def timer(fn: Callable[[Any], Any], arg: Any) -> Timer:
    """A timed measurement that keeps its own state: calls arg = fn(arg) once untimed (warm-up)
    now, then each call of the returned function runs fn once more and returns its seconds.

    `arg` is first committed to the default device: arrays made eagerly are uncommitted, jit's
    outputs committed, and a jitted function called with both compiles twice (the second time
    inside the first timed call)."""
    state = [jax.block_until_ready(fn(jax.device_put(arg, jax.devices()[0])))]

    def call() -> float:
        t0 = time.perf_counter()
        state[0] = jax.block_until_ready(fn(state[0]))
        return time.perf_counter() - t0

    return call


def interleaved(timers: dict[str, Timer], rounds: int) -> dict[str, list[float]]:
    """Seconds of `rounds` calls of each timer, one call of each per round, so that a ratio of
    two timers can be taken within a round, under the same machine speed."""
    samples: dict[str, list[float]] = {name: [] for name in timers}
    for _ in range(rounds):
        for name, call in timers.items():
            samples[name].append(call())
    return samples


def median(values) -> float:
    return float(np.median(np.asarray(values, dtype=float))) if len(values) else float("nan")


def _flops(compiled) -> float | None:
    """'flops' of a compiled executable's cost analysis (a dict, or a list of dicts in older JAX)."""
    try:
        cost = compiled.cost_analysis()
    except Exception:  # noqa: BLE001 - a backend without cost analysis
        return None
    if isinstance(cost, (list, tuple)):
        cost = cost[0] if cost else None
    if not cost or "flops" not in cost:
        return None
    flops = float(cost["flops"])
    return flops if flops > 0 else None


def bench_config(config: Config, steps: int | None = None) -> Config:
    """The config the bench builds: chunk_steps = K, one seed, warm-up inside the first chunk."""
    k = int(steps or config.chunk_steps)
    if k < 1:
        raise ConfigError(f"--steps must be >= 1, got {k}")
    warmup = max(1, min(config.warmup_steps, k // 2))
    return config_lib.replace(config, chunk_steps=k, steps=k, eval_every=k, checkpoint_every=k,
                              warmup_steps=warmup, seeds=1)


def updates_per_loop_step(config: Config, members: int) -> int:
    return config.updates_per_step * (1 if config.update == "joint" else members)


def update_batch_shape(config: Config, members: int) -> tuple[int, int]:
    """The [T, B] of one `algo.update` call as the program makes it."""
    return (members if config.update == "joint" else 1, config.batch_size)


def random_batch(key, shape, obs_size: int, action_size: int, members) -> Transition:
    k_obs, k_act, k_rew, k_next = jax.random.split(key, 4)
    t, b = shape
    member = jnp.broadcast_to(jnp.asarray(members[:t], jnp.int32)[:, None], (t, b))
    return Transition(obs=jax.random.normal(k_obs, (t, b, obs_size)),
                      action=jax.random.uniform(k_act, (t, b, action_size), minval=-1.0, maxval=1.0),
                      reward=jax.random.normal(k_rew, (t, b)),
                      next_obs=jax.random.normal(k_next, (t, b, obs_size)),
                      terminated=jnp.zeros((t, b)), truncated=jnp.zeros((t, b)), member=member)


def kernel_shapes(agent) -> dict[tuple[int, int], int]:
    """Distinct 2-D Dense kernel shapes (in, out) in the agent's pytree, with their counts
    (parameters, targets and optimiser moments alike, so counts stay proportional to use)."""
    shapes: dict[tuple[int, int], int] = {}
    for path, leaf in jax.tree_util.tree_flatten_with_path(agent)[0]:
        last = path[-1] if path else None
        name = getattr(last, "key", getattr(last, "name", None))
        if name == "kernel" and getattr(leaf, "ndim", 0) == 2:
            shape = tuple(int(d) for d in leaf.shape)
            shapes[shape] = shapes.get(shape, 0) + 1
    return shapes


# -- rows -----------------------------------------------------------------------------------------
def simulation_timer(program: Program, k: int, key) -> Timer:
    """K batched family steps of the training members, random actions, in one jitted scan."""
    fam, model = program.family, program.train_model
    t = len(program.train_members)
    k_reset, k_run = jax.random.split(key)
    # Jitted: run eagerly, MJX's reset compiles op by op (hundreds of tiny compiles).
    state = jax.jit(lambda kk: fam.reset_members(model, kk, program.train_members))(k_reset)

    @jax.jit
    def run(carry):
        state, key = carry
        key, sub = jax.random.split(key)

        def body(s, k_step):
            action = jax.random.uniform(k_step, (t, fam.action_size), minval=-1.0, maxval=1.0)
            return fam.step_members(model, s, action), None

        state, _ = jax.lax.scan(body, state, jax.random.split(sub, k))
        return state, key

    return timer(run, (state, k_run))


def schedule_flops(algo, cfg: Config, agent, batch, key) -> tuple[float | None, str, list]:
    """XLA's FLOPs of one update, averaged over the periodic actor/target schedule. With the
    loop step traced, cost analysis counts each cond's larger branch (an actor step on every
    update); with it a constant, XLA drops the branch not taken, so each step of one period
    is compiled and counted on its own. Returns (mean, how, the count of each loop step)."""
    period = math.lcm(cfg.sac.actor_update_period, cfg.sac.target_update_period)
    if period > 8:
        traced = _flops(jax.jit(algo.update).lower(agent, batch, key, jnp.int32(0)).compile())
        return traced, "XLA, every cond's larger branch", []
    counts = [_flops(jax.jit(lambda a, b, k, s=s: algo.update(a, b, k, jnp.int32(s))).lower(agent, batch, key).compile())
              for s in range(period)]
    if any(c is None for c in counts):
        return None, "no XLA cost analysis", counts
    return sum(counts) / period, f"XLA, mean over the {period} loop steps of the actor/target schedule", counts


def update_timer(program: Program, n_updates: int, key) -> tuple[Timer, dict]:
    """n_updates of `algo.update` alone in one scan; with the batch shape, FLOPs and kernels."""
    cfg, fam, algo = program.config, program.family, program.algo
    t = len(program.train_members)
    shape = update_batch_shape(cfg, t)
    per_loop_step = updates_per_loop_step(cfg, t)
    k_agent, k_batch, k_run = jax.random.split(key, 3)
    agent = jax.jit(algo.init)(k_agent)
    batch = random_batch(k_batch, shape, fam.obs_size, fam.action_size, program.train_members)

    flops, flops_note, flops_by_step = schedule_flops(algo, cfg, agent, batch, k_run)

    @functools.partial(jax.jit, donate_argnums=0)
    def run(carry, batch):
        agent, key = carry
        key, sub = jax.random.split(key)
        # The program's loop steps: per_loop_step updates at each, so the periodic actor and
        # target steps come as often as in training.
        loop_steps = jnp.arange(n_updates, dtype=jnp.int32) // per_loop_step
        agent, metrics = jax.lax.scan(lambda a, xs: algo.update(a, batch, *xs), agent,
                                      (jax.random.split(sub, n_updates), loop_steps))
        return agent, key

    info = {"updates": n_updates, "batch_shape": list(shape), "flops_per_update": flops, "flops_note": flops_note,
            "flops_by_loop_step": flops_by_step,
            "kernel_shapes": kernel_shapes(agent)}
    return timer(lambda c: run(c, batch), (agent, k_run)), info


def matmul_ceiling(shapes: dict[tuple[int, int], int], rows: int, repeats: int, key) -> dict:
    """Per kernel shape (in, out): GFLOP/s of [rows, in] @ [in, out] float32, R products per
    jitted call (each on one of 4 distinct inputs, so nothing is loop-invariant). Combined:
    total FLOPs / total time of one product per kernel occurrence at the measured rates."""
    per_shape = []
    for (din, dout), count in sorted(shapes.items()):
        k_x, k_w, key = jax.random.split(key, 3)
        xs = jax.random.normal(k_x, (4, rows, din), jnp.float32)
        w = jax.random.normal(k_w, (din, dout), jnp.float32) / math.sqrt(din)
        flops_one = 2.0 * rows * din * dout
        r = int(min(20_000, max(4, math.ceil(MATMUL_FLOPS_PER_CALL / flops_one))))

        @jax.jit
        def run(acc, xs=xs, w=w, r=r):
            def body(acc, i):
                x = jax.lax.dynamic_index_in_dim(xs, i % xs.shape[0], keepdims=False)
                return acc + jnp.dot(x, w, precision=jax.lax.Precision.DEFAULT), None

            acc, _ = jax.lax.scan(body, acc, jnp.arange(r))
            return acc

        call = timer(run, jnp.zeros((rows, dout), jnp.float32))
        samples = [call() for _ in range(repeats)]
        per_shape.append({"in": din, "out": dout, "count": count, "products_per_call": r,
                          "gflops": r * flops_one / min(samples) / 1e9, "seconds": samples})
    work = sum(s["count"] * 2.0 * rows * s["in"] * s["out"] for s in per_shape)
    seconds = sum(s["count"] * 2.0 * rows * s["in"] * s["out"] / (s["gflops"] * 1e9) for s in per_shape)
    return {"gflops": work / seconds / 1e9 if seconds else float("nan"),
            "peak_gflops": max((s["gflops"] for s in per_shape), default=float("nan")),
            "rows": rows, "shapes": per_shape}


def program_timer(program: Program, key, *, with_eval_compile: bool) -> tuple[Timer, dict]:
    """Compiles the chunk (and the evaluation if asked) and runs one warm-up chunk; each timed
    chunk after it must be all updates (checked)."""
    k = program.config.chunk_steps
    state = program.init(key)
    jax.block_until_ready(state)
    if with_eval_compile:
        chunk, _, compile_times = program.compiled(state)
    else:
        t0 = time.perf_counter()
        chunk = program.train_chunk.lower(state).compile()
        compile_times = {"compile_chunk_s": time.perf_counter() - t0}
    timed = [False]

    def call(state):
        state, summary = chunk(state)
        seen = np.asarray(jax.device_get(summary["updates"]))
        if timed[0] and not np.all(seen == k):
            raise RuntimeError(f"bench: a timed chunk was not all updates ({seen} of {k} loop steps); "
                               "warmup_steps must end inside the first chunk")
        timed[0] = True
        return state

    return timer(call, state), compile_times


def program_rates(program: Program, samples: list[float]) -> dict:
    cfg = program.config
    k, t = cfg.chunk_steps, len(program.train_members)
    best = min(samples)
    return {"seeds": cfg.seeds, "env_steps_per_s": cfg.seeds * k * t / best,
            "updates_per_s": cfg.seeds * k * updates_per_loop_step(cfg, t) / best, "seconds": samples,
            "seconds_per_seed": best / cfg.seeds}


# -- the Brax peer --------------------------------------------------------------------------------
@contextlib.contextmanager
def _brax_device_put_replicated():
    """Brax 0.14.2 calls `jax.device_put_replicated`, which JAX >= 0.10 no longer has
    (google/brax#671, open upstream). For the peer run only, it becomes a `jax.device_put` of
    stacked copies over a mesh whose axis is named 'i' - Brax's pmap axis name; another name
    makes Brax's evaluator recompile at every evaluation (shared/PITFALLS.md)."""

    def device_put_replicated(x, devices):
        devices = list(devices)
        mesh = jax.sharding.Mesh(np.array(devices), ("i",))
        sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("i"))
        return jax.tree.map(lambda a: jax.device_put(jnp.stack([jnp.asarray(a)] * len(devices)), sharding), x)

    sentinel = object()
    old = vars(jax).get("device_put_replicated", sentinel)
    jax.device_put_replicated = device_put_replicated
    try:
        yield
    finally:
        if old is sentinel:
            del jax.device_put_replicated
        else:
            jax.device_put_replicated = old


def peer_settings(program: Program) -> dict:
    """Brax SAC arguments that give it our work per env step."""
    cfg, fam = program.config, program.family
    t = len(program.train_members)
    rows = update_batch_shape(cfg, t)
    return {
        "num_envs": t, "num_eval_envs": t,
        "batch_size": rows[0] * rows[1],
        "grad_updates_per_step": updates_per_loop_step(cfg, t),
        "hidden_layer_sizes": tuple(cfg.sac.hidden),
        "action_repeat": fam.action_repeat,
        # Brax's EpisodeWrapper counts physics control steps (+action_repeat per agent step).
        "episode_length": fam.episode_length * fam.action_repeat,
        "min_replay_size": t * cfg.warmup_steps,
        "max_replay_size": t * cfg.replay_capacity,
        "learning_rate": cfg.sac.critic_lr, "discounting": cfg.sac.discount, "tau": cfg.sac.critic_tau,
    }


def peer_rates(program: Program, repeats: int, beside: dict[str, Timer] | None = None) -> dict:
    """Brax's SAC for repeats + 1 epochs of K loop steps (the first includes its compile). After
    each epoch, Brax's progress callback times one call of each `beside` timer (our chunks), so
    that every timed Brax epoch has a chunk of ours right after it, under the same machine speed;
    Brax's epoch clock excludes the callback."""
    from brax.training.agents.sac import networks as sac_networks
    from brax.training.agents.sac import train as sac_train
    from mujoco_playground._src import wrapper

    cfg, fam = program.config, program.family
    k = cfg.chunk_steps
    s = peer_settings(program)
    t, ar = s["num_envs"], s["action_repeat"]
    epochs = repeats + 1                                   # the first includes Brax's compile
    prefill_env_steps = -(-s["min_replay_size"] // t) * t * ar
    num_timesteps = prefill_env_steps + epochs * k * t * ar
    model, axes = program.train_model, fam.model_axes
    points = []
    beside = beside or {}

    def progress(step, metrics):
        point = {"step": int(step), "walltime": float(metrics.get("training/walltime", float("nan"))),
                 "sps": float(metrics.get("training/sps", float("nan")))}
        if step > 0:
            point["beside_s"] = {name: call() for name, call in beside.items()}
        points.append(point)

    t0 = time.perf_counter()
    with _brax_device_put_replicated():
        sac_train.train(
            environment=fam._task, num_timesteps=num_timesteps, episode_length=s["episode_length"],
            wrap_env_fn=wrapper.wrap_for_brax_training, action_repeat=ar, num_envs=t,
            num_eval_envs=s["num_eval_envs"], learning_rate=s["learning_rate"],
            discounting=s["discounting"], seed=cfg.seed, batch_size=s["batch_size"],
            num_evals=epochs + 1, normalize_observations=False, tau=s["tau"],
            min_replay_size=s["min_replay_size"], max_replay_size=s["max_replay_size"],
            grad_updates_per_step=s["grad_updates_per_step"], deterministic_eval=True,
            network_factory=functools.partial(sac_networks.make_sac_networks,
                                              hidden_layer_sizes=s["hidden_layer_sizes"]),
            progress_fn=progress,
            # Playground's wrapper swaps this stacked model into the task inside its vmap.
            randomization_fn=lambda sys, rng: (model, axes))
    total = time.perf_counter() - t0
    trained = [p for p in points if p["step"] > 0]         # after each epoch (the first: step 0)
    seconds = [b["walltime"] - a["walltime"] for a, b in zip(trained, trained[1:])]
    steps = [(b["step"] - a["step"]) // ar for a, b in zip(trained, trained[1:])]
    if not seconds:
        raise RuntimeError(f"bench: Brax reported {len(points)} progress points; need two after training")
    rates = [n / sec for n, sec in zip(steps, seconds)]
    best = max(rates)
    return {"env_steps_per_s": best, "updates_per_s": best / t * s["grad_updates_per_step"],
            "seconds": seconds, "agent_steps_per_epoch": steps,
            # beside_s[name][i]: the call timed right after the epoch of seconds[i]
            "beside_s": {name: [p["beside_s"][name] for p in trained[1:]] for name in beside},
            "brax_sps_over_action_repeat": [p["sps"] / ar for p in trained[1:]],
            "wall_s": total, "first_epoch_walltime_s": trained[0]["walltime"],
            "differences": [
                f"Brax steps its actor and temperature every update and its target every update; ours every "
                f"{cfg.sac.actor_update_period} and {cfg.sac.target_update_period}",
                "Brax's auto-reset returns to a cached first state; ours resets afresh",
                "Brax's SAC samples one replay index set per loop step (all updates), ours per update"],
            "settings": {k_: list(v) if isinstance(v, tuple) else v for k_, v in s.items()}}


# -- the whole bench ------------------------------------------------------------------------------
def machine_info() -> dict:
    cpu = platform.processor() or "unknown"
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    import jaxlib

    info = {"cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version(),
            "jax": jax.__version__, "jaxlib": getattr(jaxlib, "__version__", "?"),
            "backend": jax.default_backend(), "devices": [str(d) for d in jax.devices()]}
    try:
        info["cores_usable"] = len(os.sched_getaffinity(0))
    except AttributeError:
        pass
    for mod in ("brax", "mujoco"):
        try:
            info[mod] = __import__(mod).__version__
        except Exception:  # noqa: BLE001
            info[mod] = None
    try:
        info["load_average"] = list(os.getloadavg())
    except OSError:
        pass
    return info


def _row(name, value, unit, detail=""):
    return {"name": name, "value": value, "unit": unit, "detail": detail}


def _fmt(value, unit=""):
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    if unit in ("", "x") or abs(value) < 10:
        return f"{value:.3g}" if unit != "s" else f"{value:.1f}"
    return f"{value:,.0f}"


def run(config: Config, *, steps: int | None = None, quick: bool = False, peer: bool = True,
        repeats: int | None = None, out_dir: str | None = DEFAULT_OUT, command: str | None = None,
        program: Program | None = None, seed_counts: tuple[int, ...] | None = None,
        log: Callable[[str], None] | None = print) -> dict:
    """Runs every row in this process and returns the record (also written under `out_dir`
    as <env>-<algo>.json/.md unless out_dir is None). `program` may be a Program built with
    `bench_config(config, steps)` to reuse its family."""
    from hipjax import trainer

    cfg = bench_config(config, steps)
    repeats = int(repeats or (2 if quick else 5))
    if repeats < 1:
        raise ConfigError(f"--repeats must be >= 1, got {repeats}")
    seed_counts = tuple(seed_counts or (QUICK_SEED_COUNTS if quick else SEED_COUNTS))
    if 1 not in seed_counts or any(n < 1 for n in seed_counts):
        raise ValueError(f"seed_counts must hold 1 (the program row) and counts >= 1, got {seed_counts}")
    seed_counts = tuple(sorted(set(seed_counts)))
    say = log or (lambda _msg: None)
    phases: dict[str, float] = {}
    clock = [time.perf_counter()]

    def phase(name):
        now = time.perf_counter()
        phases[name] = now - clock[0]
        clock[0] = now

    if program is None:
        program = trainer.build(cfg)
        phase("build")
    elif program.config != cfg:
        raise ValueError("bench: `program` was built from another config; build it from bench_config(config, steps)")
    fam = program.family
    k, t = cfg.chunk_steps, len(program.train_members)
    u = updates_per_loop_step(cfg, t)
    key = jax.random.PRNGKey(cfg.seed)
    k_sim, k_upd, k_mm, k_prog, k_seeds = jax.random.split(key, 5)
    record: dict = {
        "env": cfg.env.name, "algo": cfg.algo, "command": command or _command(),
        "date": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
        "machine": machine_info(), "loop_steps": k, "members": t, "updates_per_loop_step": u,
        "repeats": repeats, "quick": quick,
        "statistic": "rates: best of repeats (min time); ratios: median of per-round (per epoch pair) ratios",
        "config": cfg.to_dict(),
    }

    say(f"bench: {cfg.algo} on {cfg.env.name}, K={k} loop steps x {t} members, {u} update(s) per loop "
        f"step, {repeats} interleaved rounds")
    say("  compiling the simulation, the update and the program (chunk and evaluation) ...")
    timers = {"simulation": simulation_timer(program, k, k_sim)}
    timers["update"], upd_info = update_timer(program, k * u, k_upd)
    timers["program"], compile_times = program_timer(program, k_prog, with_eval_compile=True)
    # Brax's SAC steps its actor, temperature and target on every update; the paper's schedule
    # (ours by default) every second loop step. The same program at Brax's schedule makes the
    # work equal in the FLOPs too, so the peer ratio is reported both ways.
    schedule_program = None
    if cfg.algo == "sac" and (cfg.sac.actor_update_period, cfg.sac.target_update_period) != (1, 1):
        schedule_program = Program(config_lib.replace(
            cfg, **{"sac.actor_update_period": 1, "sac.target_update_period": 1}), fam)
        timers["program, peer schedule"], _ = program_timer(schedule_program, k_prog, with_eval_compile=False)
    phase("compile")
    say(f"  {repeats} rounds of: " + ", ".join(timers) + " ...")
    samples = interleaved(timers, repeats)
    phase("rounds")

    shape = upd_info.pop("kernel_shapes")
    say("  matmul ceiling ...")
    rows_n = int(np.prod(upd_info["batch_shape"]))
    mm = matmul_ceiling(shape, rows_n, repeats, k_mm)
    phase("matmul_ceiling")

    programs = [name for name in ("program", "program, peer schedule") if name in timers]
    peer_rec = None
    if peer and cfg.algo != "sac":
        peer_rec = {"skipped": f"Brax's peer is SAC; this bench's algorithm is {cfg.algo}"}
    elif peer:
        say("  peer: Brax SAC, with " + " and ".join(programs) + " timed after each of its epochs ...")
        peer_rec = peer_rates(program, repeats, beside={name: timers[name] for name in programs})
        phase("peer")
        if cfg.env.fidelity != "fast":
            peer_rec["note"] = f"fidelity={cfg.env.fidelity}'s observation/reward hooks are not applied in Brax's loop"
    else:
        peer_rec = {"skipped": "--no_peer"}

    sim = {"env_steps_per_s": k * t / min(samples["simulation"]), "seconds": samples["simulation"],
           "loop_steps": k, "members": t}
    upd = {"updates_per_s": k * u / min(samples["update"]), "seconds": samples["update"], **upd_info,
           "kernel_shapes": [{"in": a, "out": b, "count": c} for (a, b), c in sorted(shape.items())]}
    prog = {**program_rates(program, samples["program"]), **compile_times}
    peer_schedule = program_rates(schedule_program, samples[programs[1]]) if schedule_program else None
    del schedule_program

    # Seeds rows in interleaved rounds too, so per-seed costs are compared at one machine speed.
    seed_repeats = min(repeats, 3)
    seed_timers, seed_programs, seed_compile = {1: timers["program"]}, {1: program}, {1: {}}
    for n in seed_counts:
        if n > 1:
            say(f"  compiling the chunk of {n} seeds ...")
            seed_programs[n] = Program(dataclasses.replace(cfg, seeds=n), fam)
            seed_timers[n], seed_compile[n] = program_timer(seed_programs[n], k_seeds, with_eval_compile=False)
    phase("seeds_compile")
    say(f"  {seed_repeats} rounds of seeds " + ", ".join(map(str, seed_timers)) + " ...")
    seed_samples = interleaved(seed_timers, seed_repeats)
    phase("seeds_rounds")
    seeds = []
    for n in seed_counts:
        rec = {**program_rates(seed_programs[n], seed_samples[n]), **seed_compile[n]}
        rec["seconds_per_seed_median"] = median(seed_samples[n]) / n
        seeds.append(rec)
    del timers, seed_timers, seed_programs

    # -- derived ----------------------------------------------------------------------------------
    # Ratios within a round (or an epoch pair), then their median: the drift cancels.
    per_round = [(a + b) / c for a, b, c in zip(samples["simulation"], samples["update"], samples["program"])]
    efficiency = median(per_round)
    predicted = min(samples["simulation"]) + min(samples["update"])
    flops = upd["flops_per_update"]
    achieved = flops * upd["updates_per_s"] / 1e9 if flops else None
    mm_ratio = achieved / mm["gflops"] if achieved else None
    peer_rate = peer_rec.get("env_steps_per_s") if peer_rec else None

    def paired(name):
        """program/peer per Brax epoch and our chunk timed right after it."""
        if not peer_rate:
            return []
        return [(k * t / ours) / (n / theirs) for ours, n, theirs in
                zip(peer_rec["beside_s"][name], peer_rec["agent_steps_per_epoch"], peer_rec["seconds"])]

    peer_pairs, schedule_pairs = paired("program"), (paired(programs[1]) if peer_schedule else [])
    peer_ratio = median(peer_pairs) if peer_pairs else None
    schedule_ratio = median(schedule_pairs) if schedule_pairs else None
    record["rows"] = {"simulation_ceiling": sim, "update_ceiling": upd, "matmul_ceiling": mm,
                      "program": prog, "peer": peer_rec, "program_peer_schedule": peer_schedule, "seeds": seeds,
                      "efficiency": {"value": efficiency, "per_round": per_round,
                                     "from_best_calls": predicted / min(samples["program"])},
                      "peer_ratio": {"paper_schedule_pairs": peer_pairs, "peer_schedule_pairs": schedule_pairs},
                      "update_gflops": {"achieved": achieved, "over_matmul_ceiling": mm_ratio},
                      "compile": {"chunk_s": prog["compile_chunk_s"], "evaluation_s": prog["compile_eval_s"]}}

    table = [
        _row("simulation ceiling", sim["env_steps_per_s"], "env-steps/s",
             f"family step of {t} members alone, random actions, {k} steps in a scan"),
        _row("update ceiling", upd["updates_per_s"], "updates/s",
             f"algo.update alone on a random batch {upd['batch_shape']}, {k * u} in a scan"),
        _row("matmul ceiling", mm["gflops"], "GFLOP/s",
             f"f32 [{rows_n}, in]@[in, out] over {len(mm['shapes'])} kernel shape(s) (peak {_fmt(mm['peak_gflops'], 'GFLOP/s')}); "
             + (f"update {flops / 1e9:.3g} GFLOP ({upd['flops_note']}) -> {achieved:.3g} GFLOP/s = "
                f"{mm_ratio:.2f} of ceiling" if flops else "no XLA cost analysis")),
        _row("program", prog["env_steps_per_s"], "env-steps/s",
             f"train_chunk, {prog['updates_per_s']:.4g} updates/s ({k} loop steps x {t} members, 1 seed)"),
        _row("efficiency", efficiency, "x",
             f"(simulation + update s) / program s, median of {len(per_round)} rounds ({_span(per_round)}); "
             f"best calls: {predicted:.3g} s / {min(samples['program']):.3g} s per chunk"),
        _row("peer", peer_rate, "env-steps/s",
             peer_rec.get("skipped") if peer_rec and "skipped" in peer_rec else
             f"Brax {record['machine']['brax']} SAC, {peer_rec['settings']['num_envs']} envs, batch "
             f"{peer_rec['settings']['batch_size']}, {peer_rec['settings']['grad_updates_per_step']} update(s) "
             f"per step; program/peer = {peer_ratio:.2f}, median of {len(peer_pairs)} epoch pairs ({_span(peer_pairs)})"),
    ]
    if peer_schedule is not None:
        table.append(_row(
            "program, peer schedule", peer_schedule["env_steps_per_s"], "env-steps/s",
            "train_chunk with actor, temperature and target stepped every update as Brax's SAC does"
            + (f"; program/peer = {schedule_ratio:.2f}, median of {len(schedule_pairs)} epoch pairs "
               f"({_span(schedule_pairs)})" if schedule_ratio else "")))
    table += [
        _row("compile", prog["compile_chunk_s"], "s",
             f"training chunk; evaluation {prog['compile_eval_s']:.1f} s"),
    ]
    for rec in seeds:
        table.append(_row(f"seeds {rec['seeds']}", rec["env_steps_per_s"], "env-steps/s",
                          f"all seeds together; {rec['seconds_per_seed']:.3g} s per seed-chunk (median "
                          f"{rec['seconds_per_seed_median']:.3g} s)"
                          + (f", chunk compile {rec['compile_chunk_s']:.1f} s" if rec["seeds"] > 1 else "")))
    record["table"] = table
    record["phase_wall_s"] = phases

    per_seed = [rec["seconds_per_seed_median"] for rec in seeds]
    falls = all(b < a for a, b in zip(per_seed, per_seed[1:]))
    record["targets"] = [
        _target("efficiency >= 0.85", efficiency >= TARGETS["efficiency"], f"{efficiency:.2f}"),
        _target("program >= 1.2 x peer", None if peer_ratio is None else peer_ratio >= TARGETS["peer_ratio"],
                "peer skipped" if peer_ratio is None else f"{peer_ratio:.2f} x"
                + (", paper schedule (actor and target every 2nd loop step)" if peer_schedule else "")),
        *([_target("program >= 1.2 x peer at the peer's schedule",
                   None if schedule_ratio is None else schedule_ratio >= TARGETS["peer_ratio"],
                   "peer skipped" if schedule_ratio is None else f"{schedule_ratio:.2f} x")]
          if peer_schedule else []),
        _target("chunk compile <= 60 s", prog["compile_chunk_s"] <= TARGETS["compile_chunk_s"],
                f"{prog['compile_chunk_s']:.1f} s"),
        _target("per-seed cost falls with seeds", falls,
                "median per-seed chunk s, " + ", ".join(f"{rec['seeds']}: {rec['seconds_per_seed_median']:.3g}" for rec in seeds)),
    ]
    record["wall_s"] = sum(phases.values())
    say(text_table(record))
    if out_dir is not None:
        record["files"] = write(record, out_dir)
        say("wrote " + ", ".join(record["files"]))
    return record


def _span(values) -> str:
    return f"{min(values):.2f}-{max(values):.2f}" if values else "-"


def _target(name, ok, detail):
    return {"target": name, "status": "SKIP" if ok is None else ("PASS" if ok else "MISS"), "detail": detail}


def _command() -> str:
    argv = sys.argv[1:] if sys.argv and sys.argv[0].endswith(("__main__.py", "hipjax")) else sys.argv
    return "python -m hipjax " + " ".join(shlex.quote(a) for a in argv)


# -- output ---------------------------------------------------------------------------------------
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
             f"- machine: {m['cpu']}, {m['cores']} cores"
             + (f" ({m['cores_usable']} usable)" if "cores_usable" in m else "")
             + (f", load average {', '.join(f'{x:.1f}' for x in m['load_average'])} at the start" if "load_average" in m else ""),
             f"- versions: jax {m['jax']}, jaxlib {m['jaxlib']}, brax {m['brax']}, mujoco {m['mujoco']}, "
             f"Python {m['python']}, backend {m['backend']}",
             f"- work: K = {record['loop_steps']} loop steps x {record['members']} training members, "
             f"{record['updates_per_loop_step']} update(s) per loop step; {record['statistic']}, "
             f"{record['repeats']} repeats after a warm-up call (compile excluded)",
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
