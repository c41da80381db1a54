"""The Brax SAC peer on the same family and work, with its JAX-compatibility shim contained in
`_brax_device_put_replicated`, and its evaluations left out by `_brax_without_evaluation` (both
entered for the peer's run only)."""

from __future__ import annotations

import contextlib
import functools
import itertools
import time

import jax
import jax.numpy as jnp
import numpy as np

from hipjax.bench.measure import update_batch_shape, updates_per_loop_step
from hipjax.bench.timing import Timer
from hipjax.program import Program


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


class _TrainingMetricsOnly:
    """Stands in for Brax's `acting.Evaluator`: `run_evaluation` returns the training metrics it
    is given, which hold the training clock that the bench reads. Brax's clock excludes its
    evaluations, so leaving them out changes no number. They cost a reset and an unroll compile
    and then, at each of the epochs + 1 evaluations, an episode of the eval envs: ~170 s of the
    full bench on a Zen 1 (the record of e3fb973, at 1baafd2)."""

    def __init__(self, *args, **kwargs):
        pass

    def run_evaluation(self, policy_params, training_metrics, aggregate_episodes=True):
        return dict(training_metrics)


@contextlib.contextmanager
def _brax_without_evaluation():
    from brax.training import acting

    evaluator = acting.Evaluator
    acting.Evaluator = _TrainingMetricsOnly
    try:
        yield
    finally:
        acting.Evaluator = evaluator


def peer_settings(program: Program) -> dict:
    """Brax SAC arguments that give it our work per env step."""
    cfg, fam = program.config, program.family
    t = len(program.train_members)
    rows = update_batch_shape(cfg, t)
    return {
        "num_envs": t, "num_eval_envs": t,           # Brax's argument; nothing evaluates (_brax_without_evaluation)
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
    each timed epoch, Brax's progress callback times one call of each `beside` timer, in order, so
    that every timed Brax epoch has the first of them right after it, under the same machine speed;
    Brax's epoch clock excludes the callback. The calls after the compile epoch would pair with
    nothing, so they are not made. A timer may make no call in a round and return None
    (`timing.in_last_rounds`). `points` records each callback: its step, Brax's clock, whether the
    metrics held an evaluation's (never: `_brax_without_evaluation`), and the calls made."""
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
                 "sps": float(metrics.get("training/sps", float("nan"))),
                 "evaluated": any(name.startswith("eval/") for name in metrics)}
        if any(p["step"] > 0 for p in points):          # after a timed epoch
            point["beside_s"] = {name: call() for name, call in beside.items()}
        points.append(point)

    t0 = time.perf_counter()
    with _brax_device_put_replicated(), _brax_without_evaluation():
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
    seconds = [b["walltime"] - a["walltime"] for a, b in itertools.pairwise(trained)]
    steps = [(b["step"] - a["step"]) // ar for a, b in itertools.pairwise(trained)]
    if not seconds:
        raise RuntimeError(f"bench: Brax reported {len(points)} progress points; need two after training")
    rates = [n / sec for n, sec in zip(steps, seconds)]
    best = max(rates)
    return {"env_steps_per_s": best, "updates_per_s": best / t * s["grad_updates_per_step"],
            "seconds": seconds, "agent_steps_per_epoch": steps,
            # beside_s[name][i]: the call timed right after the epoch of seconds[i] (None: no call)
            "beside_s": {name: [p["beside_s"][name] for p in trained[1:]] for name in beside},
            "evaluations": "left out: Brax's training clock excludes them", "points": points,
            "brax_sps_over_action_repeat": [p["sps"] / ar for p in trained[1:]],
            "wall_s": total, "first_epoch_walltime_s": trained[0]["walltime"],
            "differences": [
                f"Brax steps its actor and temperature every update and its target every update; ours every "
                f"{cfg.sac.actor_update_period} and {cfg.sac.target_update_period}",
                f"Brax's actor step reads the critic before the update's critic step; ours "
                f"{'the same' if cfg.sac.update_order == 'parallel' else 'the one just updated'} "
                f"(sac.update_order={cfg.sac.update_order})",
                "Brax's auto-reset returns to a cached first state; ours resets afresh",
                "Brax's SAC samples one replay index set per loop step (all updates), ours per update"],
            "settings": {k_: list(v) if isinstance(v, tuple) else v for k_, v in s.items()}}
