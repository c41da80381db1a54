"""Devices and hosts, through JAX's own runtime: the runs (seeds × sweep points) are sharded over
a one-axis `Mesh` of `Config.devices` devices, which may span hosts (`jax.distributed`).

Each device runs its own runs as the one-device program would (`jax.shard_map`): nothing crosses
devices inside a chunk, and the loop-step counter is replicated. With one device in one process
there is no mesh and the program is the plain jitted one. The host reads what a chunk returns with
`fetch` (every process gets every run's values, gathered across processes) and only process 0
writes records (`is_writer`); checkpoints go through Orbax's multi-process path, where each host
writes its own shards.
"""

from __future__ import annotations

import os

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from hipjax.knobs import ConfigError

AXIS = "runs"
RUNS = P(AXIS)          # leaves [runs, ...] split over the mesh
REPLICATED = P()
PIPE = "pipe"           # config.pipeline's two devices: 0 acts and steps the envs, 1 updates


def make_mesh(config, runs: int) -> Mesh | None:
    """The mesh the runs are sharded over; None for one device in one process. Refused when the
    runs do not divide over the devices, naming both numbers and the fix."""
    available = jax.device_count()
    if config.pipeline and jax.process_count() > 1:
        raise ConfigError("config field 'pipeline': runs on two devices of one process; drop --pipeline for a "
                          "multi-host run")
    # The pipeline's two devices serve one set of runs (pipeline_mesh).
    count = config.devices or (1 if config.pipeline else available)
    if count > available:
        raise ConfigError(f"config field 'devices': {count} devices asked for, but this run sees {available} "
                          f"({jax.default_backend()}); use --devices {available} or fewer (on a CPU, "
                          "XLA_FLAGS=--xla_force_host_platform_device_count=N makes N host devices)")
    if jax.process_count() > 1 and count != available:
        raise ConfigError(f"config field 'devices': a multi-host run shards over every device of every host "
                          f"({available}), got --devices {count}; drop --devices")
    if runs % count:
        divisors = [d for d in range(1, count + 1) if runs % d == 0]
        raise ConfigError(
            f"config field 'devices': {runs} run(s) (seeds x sweep points) do not divide over {count} devices; use "
            f"--devices {divisors[-1]} (a divisor of {runs}), or --seeds so that the runs are a multiple of {count}")
    if count == 1 and jax.process_count() == 1:
        return None
    return Mesh(np.array(jax.devices()[:count]), (AXIS,))


# XLA's CPU client sizes its intra-op thread pool from these, the first one set, else the cores.
POOL_VARIABLES = ("PJRT_NPROC", "NPROC")
FORCED_DEVICES = "--xla_force_host_platform_device_count"


def usable_cores() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def cpu_pool_threads() -> int:
    """The threads of the intra-op pool XLA's CPU client makes when it starts in this process."""
    for name in POOL_VARIABLES:
        if os.environ.get(name, "").strip().isdigit():
            return int(os.environ[name])
    return usable_cores()


def prepare_pipeline_process(pipeline: bool) -> None:
    """What a pipelined run (config.pipeline) needs of a CPU process, set while JAX's backends
    have not started (they read it when they start): two host devices, unless XLA_FLAGS or
    jax_num_cpu_devices say how many. They stay for the rest of the process: a later run there with
    `devices` unset shards its runs over both. Once the backends run nothing changes here, and
    pipeline_mesh refuses too few devices.

    The intra-op pool is left as the process has it (PJRT_NPROC, else one thread per core). Both
    devices run on it, and the device that waits at the swap holds a thread: on 2 cores, one thread
    more made the pipeline 1.11-1.48x faster where the update dominates (though no faster than the
    plain program with the default pool), and 0.87x where the simulation and the update take about
    as long (ABBA order; 0.67x in a first run; docs/speed.md, pipeline)."""
    # No public way to ask whether the backends have started.
    from jax._src import xla_bridge

    if not pipeline or xla_bridge.backends_are_initialized():
        return
    if jax.config.jax_num_cpu_devices < 0 and FORCED_DEVICES not in os.environ.get("XLA_FLAGS", ""):
        jax.config.update("jax_num_cpu_devices", 2)


def pipeline_mesh(config) -> Mesh | None:
    """config.pipeline's two devices, axis PIPE (None without it); refused, with the fix, where this
    process has fewer than two (and across hosts by `make_mesh`, which runs first)."""
    if not config.pipeline:
        return None
    local = jax.local_devices()
    if len(local) < 2:
        raise ConfigError(f"config field 'pipeline': needs two devices, and this process sees {len(local)} "
                          f"({jax.default_backend()}). On a CPU the run makes two host devices only when it is the "
                          "first to start JAX in the process (a resume from Python reads its checkpoint first); "
                          f"otherwise start the process with XLA_FLAGS={FORCED_DEVICES}=2 (two host devices sharing "
                          "its cores), or drop --pipeline")
    return Mesh(np.array(local[:2]), (PIPE,))


def over_runs(fn, runs: int):
    """`fn` of one run, applied to leaves [runs, ...] (this device's runs). One run goes without
    the vmap, its axis sliced off and put back. For the init and the evaluation this is trace time:
    a size-1 vmap batches everything traced under it once more, MJX's step and its scans with it
    (~0.56x the breadth grid's program traces; the evaluation's runtime was unchanged). The chunk
    drops the axis for its speed too (`Program._vmaps_seeds`). experiments/results/README.md,
    Speed, sections 3 and 17."""
    if runs > 1:
        return jax.vmap(fn)
    return lambda *args: jax.tree.map(lambda x: x[None], fn(*jax.tree.map(lambda x: x[0], args)))


def replicated(mesh: Mesh | None, value: np.ndarray) -> jax.Array:
    """A host value every process holds alike, as an input replicated over the mesh."""
    value = np.asarray(value)
    if mesh is None:
        return jax.numpy.asarray(value)
    return jax.make_array_from_callback(value.shape, NamedSharding(mesh, REPLICATED), lambda index: value[index])


def fetch(tree):
    """Host numpy values of a chunk's or an evaluation's outputs, every run's (gathered from the
    other processes' devices in a multi-host run)."""
    if jax.process_count() == 1:
        return jax.device_get(tree)
    from jax.experimental import multihost_utils

    return multihost_utils.process_allgather(tree, tiled=True)


def scalar(x: jax.Array) -> int:
    """A replicated scalar (the loop-step counter) read from this process's own copy."""
    return int(np.asarray(x.addressable_data(0)) if isinstance(x, jax.Array) else x)


def is_writer() -> bool:
    """Process 0 writes the run directory's records; every process writes its checkpoint shards."""
    return jax.process_index() == 0


def barrier(name: str) -> None:
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)


def initialize(coordinator: str | None = None, num_processes: int | None = None, process_id: int | None = None,
               auto: bool = False) -> None:
    """Joins a multi-host run before any JAX computation: with `coordinator` (HOST:PORT, process 0's
    address) and this process's id of `num_processes`, or with `auto` from the cluster's environment
    (SLURM, Open MPI, ...; `jax.distributed.initialize()`'s detection)."""
    if coordinator is None and not auto:
        if num_processes is not None or process_id is not None:
            raise ConfigError("--num_processes and --process_id need --coordinator HOST:PORT (or --distributed "
                              "on a cluster that JAX detects)")
        return
    if coordinator is not None and (num_processes is None or process_id is None):
        raise ConfigError("--coordinator needs --num_processes P and --process_id I (0 <= I < P)")
    if coordinator is not None and not 0 <= process_id < num_processes:
        raise ConfigError(f"--process_id must lie in [0, {num_processes}), got {process_id}")
    if coordinator is None:
        jax.distributed.initialize()
    else:
        jax.distributed.initialize(coordinator_address=coordinator, num_processes=num_processes,
                                   process_id=process_id)
