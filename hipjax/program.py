"""The compiled program: one pytree state, `train_chunk` = scan over K loop steps of
act -> step all training members -> store -> sample and update, runs vmapped (one run per device
goes without the axis), through the algorithm protocol (`hipjax.algorithms`) only; the
evaluation is `hipjax.evaluate`'s.

A run is one seed at one point of the sweep (`hipjax.sweep`): the runs axis is seeds × sweep
points, each run's swept values are leaves of its state, and over several devices the axis is
sharded (`hipjax.distributed`), each device running its own runs.

With `pipeline` (and `policy_lag`), the chunk runs on two devices at once: one acts and steps the
envs while the other updates, and they swap the transition and the acting weights every loop step
(`_pipelined_iteration`).

The loop-step counter lives outside the seed axis: every seed is at the same step, so the
warm-up switch and the agents' periodic actor and target steps (driven by the same counter) are
real `lax.cond`s even with seeds vmapped (a batched predicate would make XLA compute both
branches).
"""

from __future__ import annotations

import contextlib
import time
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct
from jax.sharding import NamedSharding

import envs
from hipjax import algorithms, distributed, sweep
from hipjax import evaluate as evaluate_lib
from hipjax import replay as replay_lib
from hipjax.config import Config
from hipjax.schedule import cond_or_zero_metrics, periodic
from hipjax.types import Transition


@struct.dataclass
class SeedState:
    env: envs.FamilyState      # the training members, leaves [T, ...]
    agent: Any
    replay: replay_lib.Replay
    key: jax.Array
    episode_return: jax.Array  # [T] return of the running episode
    last_return: jax.Array     # [T] return of the last finished episode (NaN before the first)
    acting: Any = ()           # the algorithm's per-member acting state (`init_acting`, `observe`)
    hyper: Any = None          # {swept field: float32 []} of this run; None without a sweep


@struct.dataclass
class TrainState:
    step: jax.Array            # int32 scalar: loop steps done, shared by all runs
    seeds: SeedState           # leaves [R, ...], R = runs (seeds x sweep points)


STATE_SPEC = TrainState(step=distributed.REPLICATED, seeds=distributed.RUNS)


def _is_simulator() -> jax.Array:
    """On the pipeline's devices: True on device 0 (it steps the envs), False on device 1 (it updates)."""
    return jax.lax.axis_index(distributed.PIPE) == 0


def _pick(on_simulator, on_learner):
    """Per leaf, the simulator's value on device 0 and the learner's on device 1."""
    simulator = _is_simulator()
    return jax.tree.map(lambda a, b: jnp.where(simulator, a, b), on_simulator, on_learner)


def _tree_all_finite(tree) -> jax.Array:
    leaves = [jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree)
              if jnp.issubdtype(x.dtype, jnp.floating)]
    return jnp.all(jnp.stack(leaves)) if leaves else jnp.array(True)


class Program:
    """Builds the compiled functions of one config on one family."""

    def __init__(self, config: Config, family: envs.Family):
        self.config = config
        self.family = family
        self.train_members = tuple(config.env.train_members or family.split["train"])
        self.spec = algorithms.EnvSpec.of(family)
        self.algo = algorithms.make(config, self.spec, self.train_members)
        self.runs = config.runs
        self.mesh = distributed.make_mesh(config, self.runs)
        self.devices = 1 if self.mesh is None else self.mesh.size
        self.local_runs = self.runs // self.devices
        self.train_model, _ = family.members_model(self.train_members)
        self.rollouts = evaluate_lib.Rollouts(family, config.eval_episodes)
        self.pipe_mesh = distributed.pipeline_mesh(config)
        if self.pipe_mesh is not None:
            # Both devices run the chunk on the whole state (`_pipelined_iteration`) and end it alike.
            self.train_chunk = jax.jit(jax.shard_map(
                self._train_chunk, mesh=self.pipe_mesh, in_specs=(distributed.REPLICATED,),
                out_specs=(distributed.REPLICATED, distributed.REPLICATED), check_vma=False), donate_argnums=0)
        else:
            self.train_chunk = self._per_device(self._train_chunk, STATE_SPEC, (STATE_SPEC, distributed.RUNS),
                                                donate=True)
        self.evaluate = self._per_device(self._evaluate, STATE_SPEC, distributed.RUNS)
        self._init_jit = self._per_device(self._init, distributed.REPLICATED, STATE_SPEC)
        self._compiled = None

    def _per_device(self, fn, in_spec, out_spec, donate: bool = False):
        """`fn` jitted; over a mesh, run by every device on its own runs (the runs axis of its
        inputs and outputs split over the devices, the rest replicated)."""
        if self.mesh is not None:
            fn = jax.shard_map(fn, mesh=self.mesh, in_specs=(in_spec,), out_specs=out_spec, check_vma=False)
        return jax.jit(fn, donate_argnums=0 if donate else ())

    def init(self, key: jax.Array) -> TrainState:
        """Every run's state from one PRNG key (placed on the mesh when there is one)."""
        with sweep.refusing_structural(self.config):
            state = self._init_jit(distributed.replicated(self.mesh, jax.device_get(key)))
        if self.pipe_mesh is not None:       # the same state on both of the pipeline's devices
            state = jax.device_put(state, NamedSharding(self.pipe_mesh, distributed.REPLICATED))
        return state

    def abstract_init(self, key: jax.Array) -> TrainState:
        """The shapes, dtypes and (over a mesh) shardings of `init(key)`, allocating nothing."""
        with sweep.refusing_structural(self.config):
            return jax.eval_shape(self._init_jit, key)

    def algo_for(self, hyper) -> algorithms.Algorithm:
        """The algorithm of one run: built from the config with that run's swept values."""
        if not hyper:
            return self.algo
        return algorithms.make(sweep.with_values(self.config, hyper), self.spec, self.train_members)

    def step_of(self, state: TrainState) -> int:
        return distributed.scalar(state.step)

    def chunk_compiler_options(self) -> dict | None:
        """XLA options for this program's training chunk only, not process-wide. With policy_lag
        the update reads the replay that the loop step then writes, and XLA's default copy
        insertion copied the whole buffer every loop step for it (2.8x the step); its region
        analysis orders the reads before the write instead (docs/speed.md)."""
        if self.config.policy_lag and jax.default_backend() == "cpu":
            return {"xla_cpu_copy_insertion_use_region_analysis": True}
        return None

    def compiled(self, state: TrainState, phase=None):
        """(chunk, evaluate, compile seconds), compiled ahead of time once per Program.
        `phase(text)`, a context manager, frames each compile (the trainer's progress lines)."""
        if self._compiled is None:
            phase = phase or (lambda text: contextlib.nullcontext())
            with phase(f"compiling the training chunk ({self.config.chunk_steps} loop steps)"), \
                    sweep.refusing_structural(self.config):
                t0 = time.perf_counter()
                chunk = self.train_chunk.lower(state).compile(compiler_options=self.chunk_compiler_options())
            with phase("compiling the evaluation"):
                t1 = time.perf_counter()
                evaluate = self.evaluate.lower(state).compile()
            self._compiled = (chunk, evaluate, {"compile_chunk_s": t1 - t0,
                                                "compile_eval_s": time.perf_counter() - t1})
        return self._compiled

    # -- state --------------------------------------------------------------------------------
    def _init_seed(self, key: jax.Array, hyper) -> SeedState:
        cfg, fam, algo = self.config, self.family, self.algo_for(hyper)
        k_env, k_agent, key = jax.random.split(key, 3)
        t = len(self.train_members)
        # The chunk steps this state before anything reads its contacts, forces or accelerations:
        # without them the init compiles ~40% less code.
        env = fam.reset_members(self.train_model, k_env, self.train_members, derived=False)
        agent = algo.init(k_agent)
        return SeedState(
            env=env, agent=agent,
            replay=replay_lib.init(t, cfg.replay_capacity, fam.obs_spec, fam.action_size,
                                  episode_length=fam.episode_length),
            key=key,
            episode_return=jnp.zeros((t,), jnp.float32),
            last_return=jnp.full((t,), jnp.nan, jnp.float32),
            acting=algo.init_acting(agent, env.member, jax.random.fold_in(k_agent, 1)),
            hyper=hyper or None,
        )

    def _init(self, key: jax.Array) -> TrainState:
        """Seed s of every sweep point starts from the key of seed s of a run without the sweep."""
        keys = jnp.tile(jax.random.split(key, self.config.seeds), (self.runs // self.config.seeds, 1))
        hyper = {name: jnp.asarray(v) for name, v in sweep.hyper_table(self.config).items()}
        if self.mesh is not None:      # this device's runs
            first = jax.lax.axis_index(distributed.AXIS) * self.local_runs
            keys, hyper = jax.tree.map(lambda x: jax.lax.dynamic_slice_in_dim(x, first, self.local_runs),
                                       (keys, hyper))
        seeds = distributed.over_runs(self._init_seed, self.local_runs)(keys, hyper)
        return TrainState(step=jnp.zeros((), jnp.int32), seeds=seeds)

    # -- one loop step of one run -------------------------------------------------------------
    def _updates(self, algo, agent, replay, acting, key, step):
        cfg = self.config

        def one_update(agent, key):
            k_sample, k_update = jax.random.split(key)
            batch = algo.sample(replay, k_sample, cfg.batch_size, acting)
            if cfg.update == "joint":
                return algo.update(agent, batch, k_update, step)
            # Algorithm 1: one update per training member, each on that member's data, all at
            # this loop step (the original's update(replay, L, step) reads the loop step).
            keys = jax.random.split(k_update, batch.reward.shape[0])
            per_task = lambda agent, xs: algo.update(
                agent, jax.tree.map(lambda x: x[None], xs[0]), xs[1], step)
            agent, metrics = jax.lax.scan(per_task, agent, (batch, keys))
            return agent, jax.tree.map(jnp.mean, metrics)

        agent, metrics = jax.lax.scan(one_update, agent, jax.random.split(key, cfg.updates_per_step))
        return agent, jax.tree.map(jnp.mean, metrics)

    def _action(self, algo, step, s: SeedState, k_act, k_random) -> jax.Array:
        policy_action = algo.act(s.agent, s.env.obs, s.env.member, k_act, False, s.acting)
        random_action = jax.random.uniform(k_random, policy_action.shape, minval=-1.0, maxval=1.0)
        return jnp.where(step < self.config.warmup_steps, random_action, policy_action)

    @staticmethod
    def _transition(s: SeedState, action, env: envs.FamilyState) -> Transition:
        return Transition(obs=s.env.obs, action=action, reward=env.reward, next_obs=env.next_obs,
                          terminated=env.terminated.astype(jnp.float32), truncated=env.truncated.astype(jnp.float32),
                          member=env.member)

    def _learn(self, algo, step, agent, sampled, acting, key):
        """The loop step's updates on the replay `sampled`: none in warm-up, then the regular ones
        (or, with warmup_burst, warmup_steps of them at once when warm-up ends)."""
        cfg = self.config
        updating = step >= cfg.warmup_steps
        updates = lambda agent, key: self._updates(algo, agent, sampled, acting, key, step)
        regular = lambda agent, key: cond_or_zero_metrics(updating, updates, agent, key)
        if cfg.warmup_burst and cfg.warmup_steps > 0:
            # The original's: when warm-up ends, warmup_steps updates at once (all at this loop step).
            def burst(agent, key):
                agent, metrics = jax.lax.scan(updates, agent, jax.random.split(key, cfg.warmup_steps))
                return agent, jax.tree.map(jnp.mean, metrics)

            return jax.lax.cond(step == cfg.warmup_steps, burst, regular, agent, key)
        return regular(agent, key)

    def _finish(self, algo, step, s: SeedState, env, agent, replay, transition: Transition, key, metrics):
        """The loop step's state and metrics once its transition is stored and its update made."""
        done = (transition.terminated + transition.truncated) > 0
        episode_return = s.episode_return + transition.reward
        s = SeedState(env=env, agent=agent, replay=replay, key=key,
                      episode_return=jnp.where(done, 0.0, episode_return),
                      last_return=jnp.where(done, episode_return, s.last_return),
                      acting=algo.observe(agent, s.acting, transition), hyper=s.hyper)
        updating = step >= self.config.warmup_steps
        actor_step = updating & periodic(step, self.config.sac.actor_update_period)
        metrics = dict(metrics, updated=updating.astype(jnp.float32), actor_updated=actor_step.astype(jnp.float32),
                       reward=jnp.mean(transition.reward))
        return s, metrics

    def _iteration(self, step, s: SeedState):
        fam, algo = self.family, self.algo_for(s.hyper)
        key, k_act, k_random, k_update = jax.random.split(s.key, 4)
        action = self._action(algo, step, s, k_act, k_random)
        env = fam.step_members(self.train_model, s.env, action, auto_reset=False)   # reset: _train_chunk
        transition = self._transition(s, action, env)
        replay = replay_lib.add(s.replay, transition, episode_step=s.env.t)
        # With policy_lag the update reads the replay before this step's transition: nothing of
        # the env step feeds it (and the pipeline runs the two on two devices at once).
        sampled = s.replay if self.config.policy_lag else replay
        agent, metrics = self._learn(algo, step, s.agent, sampled, s.acting, k_update)
        return self._finish(algo, step, s, env, agent, replay, transition, key, metrics)

    def _pipelined_iteration(self, step, s: SeedState):
        """policy_lag's loop step (`_iteration`) split over the pipeline's two devices
        (config.pipeline), the same values up to float rounding: device 0 acts, with the acting
        weights of the last update, and steps the envs, while device 1 updates on the replay
        before this step's transition. Then device 0 sends the transition and device 1 the
        acting weights. Both store the transition, so they hold the same replay, key, acting
        state and episode returns; the env state is device 0's and the rest of the agent device
        1's until the chunk's end (`_pipeline_merge`)."""
        fam, algo = self.family, self.algo_for(s.hyper)
        key, k_act, k_random, k_update = jax.random.split(s.key, 4)
        simulator = _is_simulator()

        def simulate(s):
            action = self._action(algo, step, s, k_act, k_random)
            return fam.step_members(self.train_model, s.env, action, auto_reset=False), action

        def idle(s):
            # Device 1 reads nothing of the envs; flags cleared, so its reset branch is never taken.
            no = jnp.zeros_like(s.env.terminated)
            return (s.env.replace(terminated=no, truncated=no),
                    jnp.zeros(s.env.t.shape + (fam.action_size,), jnp.float32))

        env, action = jax.lax.cond(simulator, simulate, idle, s)
        learn = lambda agent, k: self._learn(algo, step, agent, s.replay, s.acting, k)
        agent, metrics = cond_or_zero_metrics(~simulator, learn, s.agent, k_update)
        # Both parts before either swap: a swap scheduled between them would make each device
        # wait for the other's part, one after the other.
        env, action, agent = jax.lax.optimization_barrier((env, action, agent))
        own = (self._transition(s, action, env), s.env.t)
        sent = jax.lax.ppermute(own, distributed.PIPE, [(0, 1)])
        transition, episode_step = _pick(own, sent)
        leaves, treedef = jax.tree.flatten(agent)
        read = self._acting_reads(algo, s, k_act)
        fresh = iter(jax.lax.ppermute([x for x, r in zip(leaves, read) if r], distributed.PIPE, [(1, 0)]))
        agent = treedef.unflatten([_pick(next(fresh), x) if r else x for x, r in zip(leaves, read)])
        replay = replay_lib.add(s.replay, transition, episode_step=episode_step)
        return self._finish(algo, step, s, env, agent, replay, transition, key, metrics)

    def _acting_reads(self, algo, s: SeedState, key) -> tuple[bool, ...]:
        """Per leaf of the agent, whether acting reads it (`algo.act` and `algo.observe`, from
        their jaxpr): what the pipeline's updating device sends each loop step (the actor, not
        the critics, targets or optimiser moments)."""
        abstract = lambda tree: jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), tree)
        leaves, treedef = jax.tree.flatten(s.agent)

        def acting(leaves, s, key):
            agent = treedef.unflatten(leaves)
            action = algo.act(agent, s.env.obs, s.env.member, key, False, s.acting)
            return action, algo.observe(agent, s.acting, self._transition(s, action, s.env))

        jaxpr = jax.make_jaxpr(acting)(abstract(leaves), abstract(s), abstract(key)).jaxpr
        read = {id(v) for eqn in jaxpr.eqns for v in eqn.invars} | {id(v) for v in jaxpr.outvars}
        return tuple(id(v) in read for v in jaxpr.invars[:len(leaves)])

    def _pipeline_merge(self, seeds: SeedState, metrics):
        """At the chunk's end, device 0's env state to device 1 and device 1's agent and update
        metrics to device 0: both then hold the whole state (the chunk's output is replicated)."""
        env = jax.lax.ppermute(seeds.env, distributed.PIPE, [(0, 1)])
        agent, learnt = jax.lax.ppermute((seeds.agent, metrics), distributed.PIPE, [(1, 0)])
        return seeds.replace(env=_pick(seeds.env, env), agent=_pick(agent, seeds.agent)), _pick(learnt, metrics)

    def _vmaps_seeds(self) -> bool:
        """One run (per device) goes without the runs axis: under a size-1 vmap XLA's CPU
        backend keeps every product a batched dot_general, measured slower than the plain one
        (experiments/results/README.md, Speed). The axis is dropped for the whole scan, not per
        loop step: slicing it off and back on inside the body cost a copy of the carry (the
        replay) every step. Same values either way up to float rounding (tests/test_program.py)."""
        return self.local_runs > 1

    def _train_chunk(self, state: TrainState):
        vmapped = self._vmaps_seeds()
        one = self._pipelined_iteration if self.pipe_mesh is not None else self._iteration
        iteration = jax.vmap(one, in_axes=(None, 0)) if vmapped else one

        def body(carry, _):
            step, seeds = carry
            seeds, metrics = iteration(step, seeds)
            # Outside the seed vmap, so the reset stays a branch taken only when an episode ended.
            env = self.family.reset_ended(self.train_model, seeds.env, seed_axis=vmapped)
            return (step + 1, seeds.replace(env=env)), metrics

        seeds = state.seeds if vmapped else jax.tree.map(lambda x: x[0], state.seeds)
        (step, seeds), metrics = jax.lax.scan(body, (state.step, seeds), None, length=self.config.chunk_steps)
        if self.pipe_mesh is not None:
            seeds, metrics = self._pipeline_merge(seeds, metrics)
        if not vmapped:
            seeds, metrics = jax.tree.map(lambda x: x[None], seeds), jax.tree.map(lambda x: x[:, None], metrics)
        masks = {"updated": metrics.pop("updated"), "actor": metrics.pop("actor_updated")}   # [K, S]
        summary, finite = {"reward": metrics.pop("reward").mean(0)}, {}
        for k, v in metrics.items():
            # actor_* metrics exist on actor steps only; a chunk without one reports NaN for them.
            mask = masks["actor" if k.startswith("actor_") else "updated"]
            count = mask.sum(0)
            summary[k] = jnp.where(count > 0, (v * mask).sum(0) / jnp.maximum(count, 1.0), jnp.nan)
            finite[k] = jnp.isfinite(summary[k]) | (count == 0)
        finite["reward"] = jnp.isfinite(summary["reward"])
        finite["agent parameters"] = jax.vmap(_tree_all_finite)(seeds.agent)
        summary["finite_by_part"] = finite                     # each [S]
        summary["finite"] = jnp.all(jnp.stack(list(finite.values())), 0)
        summary["updates"] = masks["updated"].sum(0)
        summary["last_return"] = seeds.last_return             # [S, T]
        return TrainState(step=step, seeds=seeds), summary

    # -- evaluation (hipjax/evaluate.py) ------------------------------------------------------
    def _evaluate(self, state: TrainState) -> dict:
        """Per seed: deterministic-policy return per member [S, 8] (zero-shot θ for held-out
        members); with the algorithm's `adapt` hook also the adapted returns and its records."""
        return evaluate_lib.evaluate(self.algo_for, self.rollouts, state)
