"""Sweeps in one compile, and the runs sharded over devices: a sweep point's runs are the runs a
separate run at that value makes; four devices compute what one does; the refusals name the
numbers and the fix. Breadth (every algorithm × every sweepable field) is traced, not compiled."""

import json
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hipjax
from hipjax import algorithms, checkpoint, distributed, plot, presets, records, sweep, trainer
from hipjax import config as config_lib
from hipjax import logging as runlog
from hipjax.config import ConfigError
from hipjax.program import Program

TINY = hipjax.Config(
    env=hipjax.EnvConfig(name="cartpole_swingup_v0", episode_length=25, train_members=(0, 2, 3)),
    steps=20, chunk_steps=20, eval_every=20, checkpoint_every=20, warmup_steps=10, batch_size=8,
    replay_capacity=32, seeds=2, eval_episodes=1, sac=hipjax.SACConfig(hidden=(16, 16)))
SWEEP = "sac.actor_lr=0.001,0.01"
# The sweep test's config: its own actor_lr is a value no point has, so that a read of the config's
# value where the run's is due shows in point 0, which is checked against a separate run at 0.001.
SWEPT = {"sweep": SWEEP, "sac.actor_lr": 0.0005}


def _max_difference(a, b) -> float:
    return max(float(np.max(np.abs(np.asarray(x) - np.asarray(y)))) for x, y in
               zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True))


def test_a_sweep_is_a_value_major_grid_and_structural_or_bad_values_are_refused():
    cfg = config_lib.replace(TINY, sweep="sac.actor_lr=0.001,0.01 sac.discount=0.9,0.99,0.999", seeds=3)
    assert cfg.runs == 3 * 2 * 3
    grid = sweep.grid(cfg)
    assert grid[0] == {"sac.actor_lr": 0.001, "sac.discount": 0.9} and grid[-1] == {"sac.actor_lr": 0.01,
                                                                                      "sac.discount": 0.999}
    table = sweep.hyper_table(cfg)
    assert table["sac.discount"].dtype == np.float32 and table["sac.discount"].shape == (18,)
    # run r is point r // seeds: seeds of one point are adjacent, points in the grid's order
    assert table["sac.discount"][:6].tolist() == pytest.approx([0.9] * 3 + [0.99] * 3)
    assert [c.sac.discount for c in sweep.point_configs(cfg)][:3] == [0.9, 0.99, 0.999]
    for text, match in [("sac.hidden=64,128", "sac.hidden is not a float hyper-parameter"),
                        ("env.sticky_p=0,0.1", "env.sticky_p is not a float hyper-parameter"),
                        ("sac.actor_lr", "is not FIELD=V1,V2"), ("sac.nope=1,2", "no field 'sac.nope'"),
                        ("sac.actor_lr=1,x", "must be numbers"), ("sac.actor_lr=1,1", "distinct values"),
                        ("sac.discount=0.9,1.5", r"the value 1.5 of sac.discount is refused.*\[0.0, 1.0\)"),
                        ("pearl.threshold=1,2", "not a hyper-parameter of the agent")]:
        with pytest.raises(ConfigError, match=match):
            config_lib.replace(TINY, sweep=text)
    with pytest.raises(ConfigError, match=r"hipbmdp_nobisim is hipbmdp with hipbmdp\.alpha_psi=0\.0"):
        presets.preset("cpu", algo="hipbmdp_nobisim", sweep="hipbmdp.alpha_psi=0,1")
    # The summary of a sweep: the per-run and total speed, the memory per device.
    timings = {"train_s": 10.0, "train_members": 4, "runs": 18, "devices": 2, "compile_chunk_s": 3.0,
               "compile_eval_s": 2.0, "eval_s": 1.0, "state_bytes": 2**21, "state_bytes_per_device": 2**20,
               "replay_bytes": 2**20, "replay_bytes_per_member": 2**10}
    text = records.summary_text(cfg, parameters={"total": 1}, evaluations=[], timings=timings, chunks=2, run_dir="r")
    assert "x 3 seed(s) x 6 sweep points" in text and "{" not in text
    assert "16 env-steps/s (4 members; each of the 18 runs, 288 in all)" in text
    assert "(1.0 MiB per device on 2), of it the replay 1.0 MiB (50%;" in text
    # A swept value the agent reads as a Python bool cannot share a compile: said by field name.
    with pytest.raises(ConfigError, match=r"uses sac\.actor_lr to decide its structure"), \
            sweep.refusing_structural(config_lib.replace(TINY, sweep=SWEEP)):
        jax.jit(lambda x: x if x > 0 else -x)(1.0)


@pytest.mark.parametrize("algo", algorithms.ALGOS)
def test_every_float_hyper_parameter_of_every_algorithm_traces_as_a_per_run_value(algo):
    """Every field `sweep` accepts for an algorithm is read as a number by its init, act and
    update: traced with all of them as per-run leaves of two runs at once. This is also the
    breadth grid's check that every algorithm's own functions trace under a runs axis
    (test_every_family.py traces the whole program with one only for each program path)."""
    cfg = presets.preset("cpu", env="cartpole_swingup_v0", algo=algo)
    names = [n for n in sweep.sweepable_fields(("sac", *algorithms.REGISTRY[algo].sections))
             if n not in algorithms.REGISTRY[algo].config]          # a variant's fixed value is refused
    env, members = algorithms.EnvSpec((5,), jnp.float32, 1, 500), (1, 2, 5, 6)
    base = algorithms.make(cfg, env, members)
    batch = jax.eval_shape(lambda: _batch(base))

    def run(hyper, key, batch):
        algo_ = algorithms.make(sweep.with_values(cfg, hyper), env, members)
        agent = algo_.init(key)
        acting = algo_.init_acting(agent, jnp.arange(4), key)
        action = algo_.act(agent, jnp.zeros((4, 5)), jnp.arange(4), key, False, acting)
        greedy = algo_.act(agent, jnp.zeros((4, 5)), jnp.arange(4), key, True, acting)     # as evaluated
        return action, greedy, algo_.update(agent, batch, key, jnp.int32(0))

    hyper = {n: jax.ShapeDtypeStruct((2,), jnp.float32) for n in names}
    action, greedy, (_, metrics) = jax.eval_shape(jax.vmap(run, in_axes=(0, 0, None)), hyper,
                                                  jax.ShapeDtypeStruct((2, 2), jnp.uint32), batch)
    assert action.shape == greedy.shape == (2, 4, 1) and all(m.shape == (2,) for m in metrics.values())
    assert len(names) >= 10


def _batch(algo):
    from hipjax.bench.measure import random_batch

    batch = random_batch(jax.random.PRNGKey(0), (4, 8), jax.ShapeDtypeStruct((5,), jnp.float32), 1, (1, 2, 5, 6))
    return algo.random_batch(jax.random.PRNGKey(1), batch) if algo.random_batch else batch


DEVICES_SCRIPT = textwrap.dedent("""
    import os, sys, jax, numpy as np, hipjax
    from hipjax import config as config_lib, distributed, trainer
    from hipjax.config import ConfigError
    sys.path.insert(0, sys.argv[2])
    from test_scale import TINY, SWEEP, SWEPT
    assert jax.device_count() == 4
    cfg = config_lib.replace(TINY, **SWEPT, out=sys.argv[1], devices=4)
    four = hipjax.train(cfg, progress=False)
    key, replay = four.state.seeds.key, four.state.seeds.replay.data.obs
    assert key.sharding.spec == distributed.RUNS and len(key.sharding.device_set) == 4
    assert {s.data.shape[0] for s in replay.addressable_shards} == {1}
    assert four.state.step.sharding.is_fully_replicated
    np.savez(os.path.join(sys.argv[1], "agent.npz"), *jax.tree.leaves(jax.device_get(four.state.seeds.agent)))
    def no_family(*args, **kwargs):
        raise AssertionError("a device layout refusal came after the family's build")
    trainer.envs.make = no_family        # refused before seconds of MuJoCo compiles
    for devices, values in ((2, "sac.actor_lr=1,2,3"), (5, SWEEP)):
        try:
            trainer.build(config_lib.replace(cfg, devices=devices, seeds=1, sweep=values))
        except ConfigError as err:
            print("refused", err)
""")


def _forced_host_devices(n: int) -> dict:
    """A subprocess's environment: the suite's compile flags (conftest's XLA_FLAGS) and n forced
    CPU devices."""
    return {**os.environ, "XLA_FLAGS": f"{os.environ['XLA_FLAGS']} --xla_force_host_platform_device_count={n}",
            "JAX_PLATFORMS": "cpu"}


@pytest.mark.slow
def test_a_sweep_trains_every_point_as_its_own_run_in_one_program_shards_over_devices_and_resumes(tmp_path):
    """One test, so that the four-device run is checked against the one-device run of the same
    sweep that the sweep's own checks train (a second one-device compile cost ~30 s)."""
    cfg = config_lib.replace(TINY, **SWEPT, out=str(tmp_path / "sweep"))
    program = trainer.build(cfg)
    assert program.runs == 4
    result = hipjax.train(cfg, progress=False, program=program)
    # Point 0 (actor_lr 0.001): its two runs are what a separate two-seed run at 0.001 computes.
    # That run is test_program.py's TINY program (`steps` is not in the chunk), so its compile is
    # a persistent-cache hit where that file ran first.
    assert TINY.sac.actor_lr == 0.001 != cfg.sac.actor_lr
    alone = Program(TINY, program.family)                              # the same family
    state, _ = alone.train_chunk(alone.init(jax.random.PRNGKey(TINY.seed)))
    point = jax.tree.map(lambda x: x[0:2], result.state.seeds.agent)
    assert _max_difference(point, state.seeds.agent) < 1e-5
    other = jax.tree.map(lambda x: x[2:4], result.state.seeds.agent)
    assert _max_difference(other, state.seeds.agent) > 1e-3          # the swept value acts
    # Records grouped by value: each point a run directory of its own two seeds.
    points = [tmp_path / "sweep" / "sweep" / f"sac.actor_lr={v}" for v in ("0.001", "0.01")]
    for directory, lr in zip(points, (0.001, 0.01)):
        with open(directory / "config.json") as f:
            saved = json.load(f)
        assert saved["sac"]["actor_lr"] == lr and saved["sweep"] is None
        ev = runlog.read(str(directory), "eval")[-1]
        assert np.asarray(ev["returns"]).shape == (2, 8)
    full = runlog.read(cfg.out, "eval")[-1]
    assert runlog.read(str(points[1]), "eval")[-1]["returns"] == full["returns"][2:4]
    assert "sac.actor_lr=0.001" in result.summary and "sac.actor_lr=0.01" in result.summary
    assert os.path.exists(os.path.join(cfg.out, "curves.png"))
    assert plot.run_labels([str(p) for p in points]) == ["sac actor_lr=0.001", "sac actor_lr=0.01"]

    # Four devices (a subprocess with four forced CPU devices), one run each and so without the
    # runs axis, compute what one device computes with the four runs vmapped; their checkpoint
    # restores in this one-device process (--devices may change on --resume) bit for bit.
    four_dir = tmp_path / "four"
    out = subprocess.run([sys.executable, "-c", DEVICES_SCRIPT, str(four_dir), os.path.dirname(__file__)],
                         env=_forced_host_devices(4), capture_output=True, text=True, timeout=900)
    assert out.returncode == 0, out.stderr[-3000:]
    four_agent = np.load(four_dir / "agent.npz")
    four_agent = [four_agent[f"arr_{i}"] for i in range(len(four_agent.files))]
    restored = checkpoint.restore(checkpoint.manager(str(four_dir)), program.abstract_init(jax.random.PRNGKey(0)),
                                  config_lib.replace(cfg, out=str(four_dir)))
    assert len(restored.seeds.key.sharding.device_set) == 1
    assert _max_difference(four_agent, jax.tree.leaves(restored.seeds.agent)) == 0.0
    assert _max_difference(four_agent, jax.tree.leaves(result.state.seeds.agent)) < 1e-5
    refusals = [line for line in out.stdout.splitlines() if line.startswith("refused")]
    assert "3 run(s) (seeds x sweep points) do not divide over 2 devices; use --devices 1" in refusals[0]
    assert "5 devices asked for, but this run sees 4" in refusals[1]

    # A sweep resumes like any run; its point directories gain the new records.
    resumed = hipjax.train(config_lib.replace(cfg, steps=40), resume=True, progress=False, program=program)
    assert distributed.scalar(resumed.state.step) == 40
    assert [e["step"] for e in runlog.read(str(points[0]), "eval")] == [20, 40]
    # Memory: a sweep too big for a device is refused before allocation, with the runs that fit.
    need = trainer.memory_check(program, jax.random.PRNGKey(0))["state_bytes"]
    with pytest.raises(ConfigError, match=r"2 run\(s\) per device would fit: lower --seeds or the sweep's values"):
        trainer.memory_check(program, jax.random.PRNGKey(0), available=int(need * 0.7))


def test_the_pipeline_is_refused_without_the_lag_with_runs_over_devices_and_on_one_device(monkeypatch):
    """Each refusal names the fix; the device count is checked before the family's build."""
    with pytest.raises(ConfigError, match=r"pipeline.*add --policy_lag true"):
        config_lib.replace(TINY, pipeline=True)
    with pytest.raises(ConfigError, match=r"pipeline.*drop --devices 2 or --pipeline"):
        config_lib.replace(TINY, pipeline=True, policy_lag=True, devices=2)

    def no_family(*args, **kwargs):
        raise AssertionError("the pipeline's device refusal came after the family's build")

    monkeypatch.setattr(trainer.envs, "make", no_family)
    assert jax.device_count() == 1
    with pytest.raises(ConfigError, match=r"needs two devices, and this process sees 1 \(cpu\)\. On a CPU the run "
                                          r"makes two host devices only when it is the first to start JAX in the "
                                          r"process .*; otherwise start the process with "
                                          r"XLA_FLAGS=--xla_force_host_platform_device_count=2 "):
        trainer.build(config_lib.replace(TINY, pipeline=True, policy_lag=True))


POOL_SCRIPT = textwrap.dedent("""
    import sys, jax, jax.numpy as jnp
    sys.path.insert(0, sys.argv[1])
    from test_scale import TINY
    from hipjax import config as config_lib, distributed
    from hipjax.bench import timing
    distributed.prepare_pipeline_process(config_lib.replace(TINY, policy_lag=True, pipeline=True).pipeline)
    (jnp.ones((256, 256)) @ jnp.ones((256, 256))).block_until_ready()
    print(jax.device_count(), timing.pool_threads_counted(), distributed.cpu_pool_threads())
""")


def test_the_pipeline_makes_its_two_host_devices_and_keeps_the_users_device_count_and_pool():
    """In a fresh process, the run's preparation before JAX's backends start makes two host
    devices; a device count the user set (XLA_FLAGS) is kept, and so is the intra-op pool
    (PJRT_NPROC, else NPROC, else one thread per core): its threads, counted among the process's,
    are what `cpu_pool_threads` says."""
    cores = distributed.usable_cores()
    fresh = {**{k: v for k, v in os.environ.items() if k not in distributed.POOL_VARIABLES}, "JAX_PLATFORMS": "cpu"}
    user = {**fresh, **_forced_host_devices(3), "NPROC": str(cores + 1), "PJRT_NPROC": str(cores + 2)}
    cases = [(fresh, (2, cores)), (user, (3, cores + 2))]                  # PJRT_NPROC wins over NPROC
    for env, (devices, pool) in cases:
        out = subprocess.run([sys.executable, "-c", POOL_SCRIPT, os.path.dirname(__file__)], env=env,
                             capture_output=True, text=True, timeout=300)
        assert out.returncode == 0, out.stderr[-3000:]
        assert [int(x) for x in out.stdout.split()[-3:]] == [devices, pool, pool], env.get("XLA_FLAGS")


def test_a_resume_reads_the_runs_pipeline_from_its_records_without_jax(tmp_path):
    """What the CLI's --resume reads before the checkpoint's reader starts JAX: config.json's value,
    then the last change in resumes.jsonl; None for a directory without a run."""
    assert trainer.recorded_value(str(tmp_path), "pipeline") is None
    (tmp_path / "config.json").write_text(config_lib.replace(TINY, policy_lag=True, pipeline=True).to_json())
    assert trainer.recorded_value(str(tmp_path), "pipeline") is True
    log = runlog.RunLog(str(tmp_path))
    log.write("resumes", {"step": 20, "changes": {"pipeline": [True, False]}})
    log.write("resumes", {"step": 40, "changes": {"steps": [40, 60]}})
    assert trainer.recorded_value(str(tmp_path), "pipeline") is False


# The seed-vmapped program, and the one-run program (no runs axis) with the original's warm-up burst.
PIPELINE_CASES = {"two_seeds": {}, "one_seed_burst": {"seeds": 1, "warmup_burst": True}}
PIPELINE_SCRIPT = textwrap.dedent("""
    import os, sys, jax, numpy as np, hipjax
    from hipjax import config as config_lib
    sys.path.insert(0, sys.argv[2])
    from test_scale import TINY, PIPELINE_CASES
    assert jax.device_count() == 2
    for case, overrides in PIPELINE_CASES.items():
        lag = config_lib.replace(TINY, steps=40, policy_lag=True, devices=1, **overrides)
        for name, cfg in (("lag", lag), ("pipeline", config_lib.replace(lag, pipeline=True))):
            out = os.path.join(sys.argv[1], case, name)
            result = hipjax.train(config_lib.replace(cfg, out=out), progress=False)
            state = result.state
            if name == "pipeline":
                # Both devices end each chunk with the whole state, alike.
                for leaf in jax.tree.leaves(state):
                    assert leaf.sharding.is_fully_replicated and len(leaf.sharding.device_set) == 2
                    first, second = (np.asarray(s.data) for s in leaf.addressable_shards)
                    assert np.array_equal(first, second, equal_nan=True)
            else:
                assert len(state.seeds.key.sharding.device_set) == 1
            np.savez(os.path.join(out, "state.npz"), *jax.tree.leaves(jax.device_get(state)))
    # Every algorithm's pipelined chunk traces, with a sweep (each run's own hyper-parameters).
    from hipjax import algorithms, presets, trainer
    from hipjax.program import Program
    family = None
    for algo in algorithms.ALGOS:
        cfg = presets.preset("cpu", env="cartpole_swingup_v0", algo=algo, seeds=2, devices=1, policy_lag=True,
                             pipeline=True, sweep="sac.actor_lr=0.001,0.01")
        family = family or trainer.build(cfg).family
        program = Program(cfg, family)
        jax.eval_shape(program.train_chunk, program.abstract_init(jax.random.PRNGKey(0)))
        print("traced", algo)
""")


@pytest.mark.slow
def test_the_pipeline_computes_the_lagged_programs_run_on_two_devices_and_its_checkpoint_restores_on_one(tmp_path):
    """Two chunks of `pipeline` (device 0 steps the envs while device 1 updates, swapping the
    transition and the acting weights every loop step) against policy_lag's one-device program,
    both trained by `hipjax.train` in a subprocess with two forced CPU devices: the same replay,
    agent, env state, metrics and evaluations up to float rounding (the two are separate compiles),
    with seeds vmapped and, with the warm-up burst, for one run without the runs axis.
    There, every algorithm's pipelined chunk traces too, with a sweep.
    The pipelined run's checkpoint restores here, on one device, for its config without the pipeline
    (`pipeline` may change on --resume)."""
    out = subprocess.run([sys.executable, "-c", PIPELINE_SCRIPT, str(tmp_path), os.path.dirname(__file__)],
                         env=_forced_host_devices(2), capture_output=True, text=True, timeout=900)
    assert out.returncode == 0, out.stderr[-3000:]
    assert [line.split()[1] for line in out.stdout.splitlines() if line.startswith("traced")] == list(algorithms.ALGOS)
    for case, overrides in PIPELINE_CASES.items():
        loaded = {name: np.load(tmp_path / case / name / "state.npz") for name in ("lag", "pipeline")}
        lag, pipe = ([f[f"arr_{i}"] for i in range(len(f.files))] for f in loaded.values())
        assert len(lag) == len(pipe)
        for a, b in zip(lag, pipe):
            if a.dtype.kind == "f":
                np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-5, err_msg=case)
            else:
                np.testing.assert_array_equal(b, a, err_msg=case)     # steps, keys, replay positions, members
        records_of = {name: (runlog.read(str(tmp_path / case / name), "metrics"),
                             runlog.read(str(tmp_path / case / name), "eval")) for name in ("lag", "pipeline")}
        (lag_metrics, lag_evals), (pipe_metrics, pipe_evals) = records_of["lag"], records_of["pipeline"]
        assert [m["step"] for m in pipe_metrics] == [20, 40]
        for m_lag, m_pipe in zip(lag_metrics, pipe_metrics, strict=True):
            assert len(m_pipe["per_seed"]["critic_loss"]) == overrides.get("seeds", TINY.seeds)
            for name in ("critic_loss", "actor_loss", "reward"):
                np.testing.assert_allclose(m_pipe["per_seed"][name], m_lag["per_seed"][name], rtol=1e-4, atol=1e-5,
                                           err_msg=case)
        np.testing.assert_allclose(pipe_evals[-1]["returns"], lag_evals[-1]["returns"], rtol=1e-4, atol=1e-3,
                                   err_msg=case)
    run = tmp_path / "two_seeds" / "pipeline"
    config = config_lib.replace(TINY, steps=40, policy_lag=True, devices=1, out=str(run),      # pipeline off
                                **PIPELINE_CASES["two_seeds"])
    program = trainer.build(config)
    restored = checkpoint.restore(checkpoint.manager(str(run)), program.abstract_init(jax.random.PRNGKey(0)), config)
    assert len(restored.seeds.key.sharding.device_set) == 1
    pipe = np.load(run / "state.npz")
    for saved, back in zip([pipe[f"arr_{i}"] for i in range(len(pipe.files))], jax.tree.leaves(restored), strict=True):
        np.testing.assert_array_equal(np.asarray(back), saved)
    # The CLI resumes the pipelined run in a fresh process with no device count set: it reads the
    # run's `pipeline` from its records and makes the two host devices before the checkpoint's
    # reader starts JAX.
    fresh = {**{k: v for k, v in os.environ.items() if k not in distributed.POOL_VARIABLES}, "JAX_PLATFORMS": "cpu"}
    out = subprocess.run([sys.executable, "-m", "hipjax", "train", "--resume", "--out", str(run), "--steps", "60",
                          "--quiet"], env=fresh, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    assert [m["step"] for m in runlog.read(str(run), "metrics")] == [20, 40, 60]


TINY_FLAGS = ["--env", "cartpole_swingup_v0", "--env.episode_length", "25", "--env.train_members", "0,2,3",
              "--chunk_steps", "20", "--eval_every", "20", "--checkpoint_every", "20", "--warmup_steps", "10",
              "--batch_size", "8", "--replay_capacity", "32", "--seeds", "2", "--eval_episodes", "1",
              "--sac.hidden", "16,16", "--sac.actor_lr", "0.001", "--quiet"]


def _two_hosts(run_dir, *flags):
    """The same train command in two local processes of one forced CPU device each."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = _forced_host_devices(1)
    procs = [subprocess.Popen([sys.executable, "-m", "hipjax", "train", *TINY_FLAGS, *flags, "--out", str(run_dir),
                               "--coordinator", f"127.0.0.1:{port}", "--num_processes", "2", "--process_id", str(i)],
                              env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for i in range(2)]
    outs = [p.communicate(timeout=900) for p in procs]
    for p, (_, err) in zip(procs, outs):
        assert p.returncode == 0, err[-3000:]
    return [out for out, _ in outs]


@pytest.mark.skipif(os.environ.get("HIPJAX_TEST_MULTIHOST") != "1",
                    reason="two processes compile the program (~4 min on 2 cores); HIPJAX_TEST_MULTIHOST=1 runs it")
def test_two_processes_train_and_resume_one_run_as_one_process_does(tmp_path):
    run = tmp_path / "hosts"
    outs = _two_hosts(run, "--steps", "20")
    assert "run directory" in outs[0] and "run directory" not in outs[1]   # process 0 alone reports ...
    outs = _two_hosts(run, "--steps", "40", "--resume")               # ... and a resume spans both hosts
    metrics = runlog.read(str(run), "metrics")
    assert [m["step"] for m in metrics] == [20, 40]                   # ... and writes the records, once
    state_dir = run / "checkpoints" / "40" / "state"
    assert {"ocdbt.process_0", "ocdbt.process_1"} <= set(os.listdir(state_dir))   # each host its shards
    alone = hipjax.train(config_lib.replace(TINY, steps=40, out=str(tmp_path / "alone"),
                                            **{"sac.actor_lr": 0.001}), progress=False)
    for hosts, one in zip(metrics, alone.metrics):
        for name in ("critic_loss", "actor_loss", "reward"):
            np.testing.assert_allclose(hosts["per_seed"][name], one["per_seed"][name], rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(runlog.read(str(run), "eval")[-1]["returns"], alone.evaluations[-1]["returns"],
                               rtol=1e-4, atol=1e-3)
