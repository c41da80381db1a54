"""The compiled program, replay and host loop on a tiny cartpole config (compiled once)."""

import dataclasses
import json
import os
import re

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.stats

import envs
import hipjax
from hipjax import checkpoint, cli, records
from hipjax import replay as replay_lib
from hipjax import trainer as train_lib
from hipjax.config import ConfigError
from hipjax.types import Transition


def _transition(t, value, member):
    return Transition(obs=jnp.full((t, 3), value, jnp.float32), action=jnp.full((t, 2), value, jnp.float32),
                      reward=jnp.full((t,), value, jnp.float32), next_obs=jnp.full((t, 3), value + 0.5, jnp.float32),
                      terminated=jnp.zeros((t,)), truncated=jnp.zeros((t,)), member=member)


def test_ring_buffer_wraps_around():
    r = replay_lib.init(2, 5, jax.ShapeDtypeStruct((3,), jnp.float32), 2)
    for i in range(7):
        r = replay_lib.add(r, _transition(2, float(i), jnp.array([4, 6], jnp.int32)))
    assert int(r.index) == 2 and int(r.size) == 5
    np.testing.assert_array_equal(r.data.reward[0], [5, 6, 2, 3, 4])  # 0 and 1 overwritten by 5 and 6
    np.testing.assert_array_equal(r.data.next_obs[1, :, 0], [5.5, 6.5, 2.5, 3.5, 4.5])


def test_sampling_draws_only_each_members_own_filled_slots():
    r = replay_lib.init(3, 16, jax.ShapeDtypeStruct((3,), jnp.float32), 2)
    for i in range(10):  # 10 of 16 slots filled; member m's value encodes m
        member = jnp.array([0, 3, 7], jnp.int32)
        r = replay_lib.add(r, _transition(3, float(i), member).replace(
            obs=jnp.broadcast_to((member * 100 + i)[:, None], (3, 3)).astype(jnp.float32)))
    batch = replay_lib.sample(r, jax.random.PRNGKey(0), 512)
    assert batch.obs.shape == (3, 512, 3)
    for row, m in enumerate([0, 3, 7]):
        assert np.all(np.asarray(batch.member[row]) == m)
        slots = np.asarray(batch.obs[row, :, 0]) - m * 100
        assert slots.min() >= 0 and slots.max() <= 9      # never an empty slot
        assert len(np.unique(slots)) == 10                # every filled slot reachable


# Trained on A, C, D (not the paper's split): B lies between trained values (interpolation),
# E..H beyond them (extrapolation).
TINY = hipjax.Config(
    env=hipjax.EnvConfig(name="cartpole_swingup_v0", episode_length=25, train_members=(0, 2, 3)),
    steps=40, chunk_steps=20,
    eval_every=20, checkpoint_every=20, warmup_steps=10, batch_size=8, replay_capacity=32, seeds=2,
    eval_episodes=1, sac=hipjax.SACConfig(hidden=(16, 16)))


@pytest.fixture(scope="module")
def program():
    return train_lib.build(TINY)


def _leaves(state):
    return [np.asarray(x) for x in jax.tree.leaves(jax.device_get(state))]


@pytest.mark.slow
def test_resume_reaches_the_same_state_as_an_uninterrupted_run(program, tmp_path):
    straight = hipjax.train(dataclasses.replace(TINY, out=str(tmp_path / "a")), progress=False, program=program)
    run = str(tmp_path / "b")
    first = hipjax.train(dataclasses.replace(TINY, steps=20, out=run), progress=False, program=program)
    assert int(first.state.step) == 20
    # `--resume --out b --steps 40`: the saved config (not the defaults), with the one change.
    config, changes = train_lib.resume_config(run, {"steps": 40})
    assert config == dataclasses.replace(TINY, out=run) and changes == {"steps": (20, 40)}
    resumed = hipjax.train(config, resume=True, progress=False, program=program)
    assert int(resumed.state.step) == 40
    # The change is recorded beside the start's config.json, which is kept, and summarised.
    assert json.load(open(os.path.join(run, "config.json")))["steps"] == 20
    assert [(r["step"], r["changes"]) for r in hipjax.logging.read(run, "resumes")] == [(20, {"steps": [20, 40]})]
    assert "resumed at loop step 20, changing steps 20 -> 40" in resumed.summary
    # Anything else is refused by name, from the library and from the command line.
    with pytest.raises(ConfigError, match=r"--sac.actor_lr \(saved 0.001, given 0.0003\)"):
        train_lib.resume_config(run, {"sac.actor_lr": 3e-4, "eval_every": 40})
    assert cli.main(["train", "--out", run, "--resume", "--quiet", "--sac.actor_lr", "3e-4"]) == cli.EXIT_USAGE
    assert cli.main(["train", "--out", run, "--resume", "--quiet"]) == 0      # at 40 of 40: nothing to do
    # The replay wrapped (40 steps > capacity 32), episodes were truncated (length 25), and
    # updates ran, so equality covers buffer, simulators, RNG, optimiser and parameters.
    assert int(resumed.state.seeds.replay.size[0]) == 32
    for a, b in zip(_leaves(straight.state), _leaves(resumed.state)):
        np.testing.assert_array_equal(a, b)
    assert resumed.evaluations[-1]["returns"] == straight.evaluations[-1]["returns"]
    # The reset (a branch outside the seed vmap) ran exactly at the episode end: loop step 24's
    # transition is truncated and the next one starts from a fresh state, not from its next_obs.
    env, data = straight.state.seeds.env, straight.state.seeds.replay.data
    np.testing.assert_array_equal(np.asarray(env.t), 40 - 25)
    assert np.all(np.asarray(data.truncated[:, :, 24]) == 1) and np.all(np.asarray(data.truncated).sum(-1) == 1)
    np.testing.assert_array_equal(np.asarray(data.next_obs[:, :, 10]), np.asarray(data.obs[:, :, 11]))
    assert np.all(np.abs(np.asarray(data.next_obs[:, :, 24]) - np.asarray(data.obs[:, :, 25])).max(-1) > 1e-3)
    assert np.all(np.isfinite(np.asarray(straight.state.seeds.last_return)))
    # Metrics and evaluations were written for each chunk.
    assert len(hipjax.logging.read(str(tmp_path / "a"), "metrics")) == 2
    assert os.path.exists(tmp_path / "a" / "metrics.csv")


def _size_one_batched_dots(fn, *args) -> int:
    """The networks' dot_generals in fn's jaxpr (16 wide, TINY's hidden width) batched over a
    leading axis of size 1, what a 1-seed vmap leaves."""
    text = str(jax.make_jaxpr(fn)(*args))
    pattern = r":\w+\[1,[\d,]*,16\] = dot_general\[\s*dimension_numbers=\(\(\[[\d, ]*\], \[[\d, ]*\]\), \(\[0"
    return len(re.findall(pattern, text))


@pytest.mark.slow
def test_one_seed_runs_unbatched_and_follows_the_same_trajectory_as_a_seed_of_the_vmapped_program(program):
    """seeds=1 skips the seed vmap (under a size-1 vmap every product stays a batched dot). Seed
    0 of the 2-seed program, run alone from the same state, must take the same path."""
    from hipjax.program import Program

    one = Program(dataclasses.replace(TINY, seeds=1), program.family)
    state = program.init(jax.random.PRNGKey(3))
    alone = jax.tree.map(lambda x: jnp.array(x[:1] if x.ndim else x), state)     # copies: state is donated
    size_one_vmap = lambda s: jax.vmap(one._iteration, in_axes=(None, 0))(s.step, s.seeds)
    assert _size_one_batched_dots(size_one_vmap, alone) > 0 and _size_one_batched_dots(one._train_chunk, alone) == 0
    (both, _), (single, _) = program.train_chunk(state), one.train_chunk(alone)
    assert int(single.step) == 20
    # Same branches (warm-up ends at 10, then updates) and the same RNG: replay, simulator and
    # parameters agree to float rounding (a batched and a plain dot may round differently).
    first = jax.tree.map(lambda x: x[:1], both.seeds)
    for a, b in zip(_leaves(first), _leaves(single.seeds)):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)
    assert not np.allclose(_leaves(first.agent)[0], _leaves(jax.tree.map(lambda x: x[1:], both.seeds.agent))[0])


def test_warmup_acts_randomly_and_does_not_update(program, tmp_path):
    result = hipjax.train(dataclasses.replace(TINY, out=str(tmp_path / "w")), progress=False, program=program)
    assert result.metrics[0]["updates"] == 10 and result.metrics[1]["updates"] == 20
    # After the first chunk (no wrap yet), the warm-up's actions (slots 0..9: 2 seeds x 3 members
    # x 10 steps) are uniform on [-1, 1]; the policy's that follow (a tanh-Gaussian with small σ
    # at the start) are not.
    first = hipjax.train(dataclasses.replace(TINY, steps=20, out=str(tmp_path / "w1")), progress=False,
                         program=program)
    actions = np.asarray(first.state.seeds.replay.data.action)
    assert scipy.stats.kstest(actions[:, :, :TINY.warmup_steps].reshape(-1), "uniform", args=(-1, 2)).pvalue > 1e-3
    assert scipy.stats.kstest(actions[:, :, TINY.warmup_steps:20].reshape(-1), "uniform", args=(-1, 2)).pvalue < 1e-3


def test_split_labels_follow_the_members_trained(program, tmp_path):
    """Held-out means not trained on: with train_members (A, C, D), B is an interpolation and
    E..H are extrapolations, in eval.jsonl, eval.csv and the summary."""
    assert records.evaluation_split(program.family.values, (0, 2, 3)) == {
        "train": (0, 2, 3), "interpolation": (1,), "extrapolation": (4, 5, 6, 7)}
    assert records.evaluation_split(program.family.values, (1, 2, 5, 6)) == dict(envs.PAPER_SPLIT)
    run = str(tmp_path / "s")
    result = hipjax.train(dataclasses.replace(TINY, steps=20, out=run), progress=False, program=program)
    record = hipjax.logging.read(run, "eval")[-1]
    assert record["members_by_split"] == {"train": [0, 2, 3], "interpolation": [1], "extrapolation": [4, 5, 6, 7]}
    returns = np.asarray(record["returns"])                       # [S, 8]
    for name, members in record["members_by_split"].items():
        np.testing.assert_allclose(record["split"][name]["per_seed"], returns[:, members].mean(1), rtol=1e-6)
    with open(os.path.join(run, "eval.csv")) as f:
        header, row = f.readline().strip().split(","), f.readline().strip().split(",")
    np.testing.assert_allclose(float(row[header.index("split/train/mean")]), returns[:, [0, 2, 3]].mean(), rtol=1e-5)
    # Parameters by hand (cartpole: 5 observations, 1 action; encoder 5 -> 256 -> 50 + LayerNorm,
    # actor 50 -> 16 -> 16 -> 2, two critic heads 51 -> 16 -> 16 -> 1).
    encoder = (5 * 256 + 256) + (256 * 50 + 50) + 2 * 50
    actor = (50 * 16 + 16) + (16 * 16 + 16) + (16 * 2 + 2)
    critic = 2 * ((51 * 16 + 16) + (16 * 16 + 16) + (16 + 1))
    assert result.parameters == {"total": encoder + actor + critic, "by_part": {
        "actor_params": actor, "critic_params": critic, "encoder_params": encoder}}
    assert json.load(open(os.path.join(run, "parameters.json"))) == result.parameters
    text = result.summary
    # hipjax.train writes what the CLI's run writes, and returns the summary the CLI prints.
    assert open(os.path.join(run, "summary.txt")).read() == text + "\n"
    assert all(os.path.getsize(os.path.join(run, f)) > 1000 for f in ("curves.png", "members.png"))
    assert f"{encoder + actor + critic:,} parameters" in text
    assert "train (A,C,D)" in text and "interpolation (B)" in text and "extrapolation (E,F,G,H)" in text
    assert "±" in text      # 2 seeds: standard errors are shown


def test_per_task_updates_see_one_member_each_and_train_the_actor_on_each():
    """update="per_task" (Algorithm 1): one update per training member on that member's rows
    only, all at the loop step, so on an actor step the actor steps once per member."""
    config = dataclasses.replace(TINY, update="per_task", seeds=1)
    program = train_lib.build(config)
    real = program.algo.update

    def spy(agent, batch, key, step):
        agent, metrics = real(agent, batch, key, step)
        member = batch.member.reshape(-1)
        return agent, dict(metrics, one_member=jnp.all(member == member[0]).astype(jnp.float32),
                           member_code=(2 ** member[0]).astype(jnp.float32), rows=jnp.float32(member.size),
                           actor_stepped=(metrics["actor_loss"] != 0).astype(jnp.float32))

    program.algo = program.algo._replace(update=spy)
    state = program.init(jax.random.PRNGKey(0))
    seed = jax.tree.map(lambda x: x[0], state.seeds)
    replay = seed.replay
    for i in range(12):
        member = jnp.asarray((0, 2, 3), jnp.int32)
        replay = replay_lib.add(replay, _transition(3, float(i), member).replace(
            obs=jnp.zeros((3, program.family.obs_size)), next_obs=jnp.zeros((3, program.family.obs_size)),
            action=jnp.zeros((3, 1))))
    updates = lambda agent, replay, step: program._updates(program.algo, agent, replay, seed.acting,
                                                           jax.random.PRNGKey(1), step)
    metrics = jax.jit(updates)(seed.agent, replay, jnp.int32(0))[1]      # loop step 0 is an actor step
    # Means over the three per-member updates: each saw B rows of one member, every member once.
    assert float(metrics["one_member"]) == 1.0 and float(metrics["rows"]) == TINY.batch_size
    assert float(metrics["member_code"]) * 3 == pytest.approx(2 ** 0 + 2 ** 2 + 2 ** 3)
    assert float(metrics["actor_stepped"]) == 1.0


def test_checkpoint_of_another_state_layout_is_refused_and_kept(program, tmp_path):
    # Same config, another layout of the state (as an older hipjax's agent would have).
    run = str(tmp_path / "l")
    state = program.init(jax.random.PRNGKey(0))
    other = state.replace(seeds=state.seeds.replace(episode_return=jnp.zeros((2, 5))))   # 3 members
    mgr = checkpoint.manager(run)
    checkpoint.save(mgr, other, TINY)
    with pytest.raises(checkpoint.CheckpointMismatch, match=r"another layout.*\[2, 5\].*\[2, 3\]"):
        checkpoint.restore(mgr, state, TINY)
    assert checkpoint.manager(run).latest_step() == 0
    restored = checkpoint.restore(mgr, other, TINY)
    np.testing.assert_array_equal(np.asarray(restored.seeds.episode_return), np.zeros((2, 5)))


def test_checkpoint_of_another_config_is_refused_and_kept(program, tmp_path):
    run = str(tmp_path / "c")
    hipjax.train(dataclasses.replace(TINY, steps=20, out=run), progress=False, program=program)
    other = hipjax.replace(TINY, out=run, batch_size=16, **{"sac.actor_lr": 3e-4})
    with pytest.raises(checkpoint.CheckpointMismatch, match="batch_size: 8 != 16") as err:
        hipjax.train(other, resume=True, progress=False)
    assert "sac.actor_lr" in str(err.value)
    assert checkpoint.manager(run).latest_step() == 20
    with pytest.raises(ConfigError, match="--resume"):
        hipjax.train(dataclasses.replace(TINY, out=run), progress=False, program=program)


def test_non_finite_training_stops_with_a_clear_message_and_keeps_the_checkpoint(program, tmp_path):
    run = str(tmp_path / "n")
    hipjax.train(dataclasses.replace(TINY, steps=20, out=run), progress=False, program=program)
    # Poison the saved parameters as a diverged update would, then resume.
    mgr = checkpoint.manager(run)
    state = checkpoint.restore(mgr, program.init(jax.random.PRNGKey(0)), TINY)
    poisoned = state.replace(seeds=state.seeds.replace(agent=jax.tree.map(
        lambda x: x * jnp.nan if jnp.issubdtype(x.dtype, jnp.floating) else x, state.seeds.agent)))
    import shutil
    shutil.rmtree(os.path.join(run, "checkpoints"))
    mgr = checkpoint.manager(run)
    checkpoint.save(mgr, poisoned, dataclasses.replace(TINY, out=run))
    with pytest.raises(hipjax.TrainingDiverged, match="non-finite"):
        hipjax.train(dataclasses.replace(TINY, out=run), resume=True, progress=False, program=program)
    assert checkpoint.manager(run).latest_step() == 20


@pytest.mark.parametrize("overrides, field", [
    (dict(algo="ppo"), "algo"), (dict(steps=0), "steps"), (dict(batch_size=64, replay_capacity=32), "batch_size"),
    (dict(update="sometimes"), "update"), (dict(eval_every=30), "eval_every"),
    ({"sac.discount": 1.5}, "sac.discount"), ({"sac.hidden": (0,)}, "sac.hidden"),
    ({"env.sticky_p": -0.1}, "env.sticky_p"), ({"env.name": "walker_fly"}, "env.name"),
    ({"env.train_members": (1, 1)}, "env.train_members"),
    (dict(policy_lag=True, warmup_steps=0), "warmup_steps"),
])
def test_config_validation_names_the_field(overrides, field):
    with pytest.raises(ValueError, match=f"config field '{field}'"):
        hipjax.replace(TINY, **overrides)


def test_unknown_family_lists_the_known_ones():
    with pytest.raises(ValueError, match="walker_run_v1"):
        hipjax.EnvConfig(name="walker_fly")


def test_sigterm_mid_run_saves_the_newest_state_and_resume_continues(program, tmp_path):
    import signal
    import threading
    import time

    run = str(tmp_path / "i")
    # Far more steps than the test waits for, so the signal always lands mid-run.
    total = 2_000_000
    long = dataclasses.replace(TINY, steps=total, eval_every=total, checkpoint_every=total, out=run)
    hipjax.train(dataclasses.replace(long, steps=20), progress=False, program=program)  # compiled, saved at 20

    def signal_once_the_loop_runs():
        """SIGTERM once the resumed run has written a chunk's record: then the loop, with its handler,
        is running. (A timer raced the restore: on a loaded machine it killed the process first.)"""
        path = os.path.join(run, "metrics.jsonl")
        while True:
            with open(path) as f:
                if f.read().count("\n") >= 2:
                    break
            time.sleep(0.05)
        os.kill(os.getpid(), signal.SIGTERM)

    threading.Thread(target=signal_once_the_loop_runs, daemon=True).start()
    with pytest.raises(KeyboardInterrupt):
        hipjax.train(long, resume=True, progress=False, program=program)
    saved = checkpoint.manager(run).latest_step()
    assert 20 < saved < total and saved % TINY.chunk_steps == 0
    resumed = hipjax.train(dataclasses.replace(long, steps=saved + 20), resume=True, progress=False,
                           program=program)
    assert int(resumed.state.step) == saved + 20


@pytest.mark.slow
def test_warmup_burst_policy_lag_and_the_protocol_hooks_the_program_runs_through():
    """Two programs, the original's warm-up burst in both, without and with policy_lag (one
    compile each, where two tests apart took three). A spy beside the real SAC agent counts the
    updates and records the replay fill each one read (which `sample` writes into the rewards),
    so every update read `sample`'s batch, given the acting state; `init_acting`'s state is
    carried through `observe` into `act`.
    - The burst: at loop step warmup_steps, warmup_steps updates at once, then one per loop step.
    - policy_lag: the update at loop step t samples the replay holding t transitions per member
      (not t + 1); the number of updates and of stored transitions are the unlagged program's, and
      so are the compiled chunk's copies of replay-sized arrays (XLA's default copy insertion
      added one of the buffer every loop step)."""
    seen, copies = {}, {}
    for lag in (False, True):
        program = train_lib.build(dataclasses.replace(TINY, seeds=1, warmup_burst=True, policy_lag=lag))
        real = program.algo

        def sample(replay, key, b, acting, real=real):
            chex.assert_shape(acting, (3,))                # the training members' acting state
            return real.sample(replay, key, b, acting).replace(reward=jnp.full((3, b), replay.size, jnp.float32))

        def update(agent, batch, key, step, real=real):
            inner, metrics = real.update(agent["agent"], batch, key, step)
            fill = batch.reward[0, 0].astype(jnp.int32)
            return {"agent": inner, "updates": agent["updates"] + 1, "first": jnp.minimum(agent["first"], fill),
                    "last": jnp.maximum(agent["last"], fill)}, metrics

        def act(agent, obs, member, key, deterministic, acting, real=real):
            chex.assert_shape(acting, member.shape)        # the acting state of these members
            return real.act(agent["agent"], obs, member, key, deterministic)

        program.algo = real._replace(
            init=lambda key, real=real: {"agent": real.init(key), "updates": jnp.zeros((), jnp.int32),
                                         "first": jnp.int32(1 << 30), "last": jnp.int32(0)},
            act=act, update=update, sample=sample,
            init_acting=lambda agent, member, key: jnp.zeros(member.shape, jnp.int32),
            observe=lambda agent, acting, transition: acting + (transition.member >= 0))
        state = jax.jit(program._init)(jax.random.PRNGKey(0))
        chunk = jax.jit(program._train_chunk).lower(state).compile(
            compiler_options=program.chunk_compiler_options())
        copies[lag] = sorted(re.findall(rf"= (f32\[3,{TINY.replay_capacity}[\],][^ ]*) copy\(", chunk.as_text()))
        state, summary = chunk(state)
        agent = state.seeds.agent
        seen[lag] = (int(agent["updates"][0]), int(agent["first"][0]), int(agent["last"][0]),
                     int(summary["updates"][0]), int(state.seeds.replay.size[0]))
        np.testing.assert_array_equal(np.asarray(state.seeds.acting), [[TINY.chunk_steps] * 3])   # one per step
    w, k = TINY.warmup_steps, TINY.chunk_steps
    # Loop steps w..k-1 update: w at step w (the burst), then one at each of w+1..k-1. Unlagged,
    # step t's updates read the replay after its transition (t + 1 per member); lagged, before it.
    updates = w + (k - w - 1)
    assert seen == {False: (updates, w + 1, k, k - w, k), True: (updates, w, k - 1, k - w, k)}
    assert copies[True] == copies[False]


def test_the_pipeline_sends_the_actor_and_encoder_each_loop_step_not_the_critics_targets_or_moments(program):
    """What acting reads of the agent (`Program._acting_reads`, from act's and observe's jaxpr) is
    what the pipeline's updating device sends every loop step: for SAC with φ, every leaf of the
    actor and of φ, and nothing else (the critics, the targets, α, the optimisers' moments)."""
    seeds = jax.eval_shape(program._init, jax.random.PRNGKey(0)).seeds
    one = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape[1:], x.dtype), seeds)
    key = jax.ShapeDtypeStruct((2,), jnp.uint32)
    read = program._acting_reads(program.algo, one, key)
    paths = [jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_flatten_with_path(one.agent)[0]]
    sent = {p for p, r in zip(paths, read, strict=True) if r}
    acting = {p for p in paths if p.startswith((".actor_params", ".encoder_params"))}
    assert acting and sent == acting, sorted(sent ^ acting)


def test_resume_without_a_checkpoint_and_out_on_a_used_directory_are_refused(tmp_path):
    """Neither compiles nor writes: the checks come before any work."""
    empty = tmp_path / "empty"
    with pytest.raises(ConfigError, match="holds no checkpoint to continue"):
        hipjax.train(dataclasses.replace(TINY, out=str(empty)), resume=True, progress=False)
    used = tmp_path / "used"
    used.mkdir()
    (used / "config.json").write_text(TINY.to_json())
    with pytest.raises(ConfigError, match=r"already holds a run.*--resume"):
        hipjax.train(dataclasses.replace(TINY, out=str(used)), progress=False)
    assert sorted(os.listdir(used)) == ["config.json"]
    a_file = tmp_path / "file"
    a_file.write_text("")
    with pytest.raises(ConfigError, match="is a file"):
        hipjax.train(dataclasses.replace(TINY, out=str(a_file)), progress=False)


def test_runs_that_would_not_update_or_evaluate_are_warned_about():
    assert train_lib.schedule_warnings(TINY) == []
    quiet = train_lib.schedule_warnings(dataclasses.replace(TINY, steps=20, warmup_steps=20, eval_every=40,
                                                            checkpoint_every=20))
    assert len(quiet) == 2 and "does no update" in quiet[0] and "only evaluation is the one at the end" in quiet[1]


def test_start_up_failures_are_usage_errors_that_leave_no_run_directory(program, tmp_path, capsys):
    # A config refused while building (hipbmdp's unroll cannot fit TINY's 25-step episodes).
    run = tmp_path / "never"
    with pytest.raises(ConfigError, match="end inside that window"):
        hipjax.train(hipjax.replace(TINY, algo="hipbmdp", out=str(run)), progress=False)
    assert not run.exists()
    # A train state bigger than the memory: its size and the fields that set it.
    key = jax.random.PRNGKey(0)
    memory = train_lib.memory_check(program, key)                 # TINY fits this machine
    state = program.init(key)
    need = sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(state))
    assert memory["state_bytes"] == need
    # Per member and seed: capacity × (2 observations of 5 floats, 1 action, 4 scalars) × 4 bytes.
    assert memory["replay_bytes_per_member"] == TINY.replay_capacity * (2 * 5 + 1 + 4) * 4
    with pytest.raises(ConfigError, match=r"replay_capacity 32 x 3 members x 2 run.*lower --replay_capacity"):
        train_lib.memory_check(program, key, available=need)
    # Ctrl-C while compiling says so, and that nothing was written.
    with pytest.raises(KeyboardInterrupt), train_lib._phase(print, "compiling the training chunk"):
        raise KeyboardInterrupt
    assert "interrupted while compiling the training chunk: nothing was trained or written" in capsys.readouterr().out


@pytest.mark.slow
def test_video_draws_each_members_recorded_episode_with_mujoco(program, tmp_path):
    """`hipjax video RUN --member A,H`: one panel per member, episode_length + 1 frames, each
    panel MuJoCo's frame of that member's recorded state; bad input is refused by name."""
    import imageio.v2 as imageio

    from hipjax import video

    run = str(tmp_path / "v")
    with pytest.raises(ConfigError, match="holds no checkpoint"):
        os.makedirs(run)
        video.make_video(run, log=lambda _: None)
    os.rmdir(run)
    hipjax.train(dataclasses.replace(TINY, steps=20, out=run), progress=False, program=program)
    with pytest.raises(ConfigError, match="unknown member 'Z'"):
        video.make_video(run, members=["Z"], log=lambda _: None)
    path = video.make_video(run, members=["A", "H"], size=32, out=str(tmp_path / "v.mp4"), log=lambda _: None)
    frames = np.stack(imageio.mimread(path, memtest=False))
    length = TINY.env.episode_length
    assert frames.shape == (length + 1, 32, 64, 3)
    # The episodes again, from the checkpoint through the fixture's program (the run's config
    # but for steps and out: a second build of it cost a trace of its init).
    _, state, _ = video._restore_agents(run, program=program)
    agent = jax.tree.map(lambda x: x[0], state.seeds.agent)
    qpos, _, _ = video.record_episodes(program, agent, [0, 7], 1, jax.random.PRNGKey(TINY.seed + 1))
    for panel, member in ((0, 0), (1, 7)):
        expected = video._mujoco_frames(program.family.mj_models[member], qpos[-1:, panel], 32, 0)[0]
        got = frames[-1, :, 32 * panel:32 * (panel + 1)]
        below_label = slice(16, None)    # the label covers the top rows
        assert np.abs(got[below_label].astype(int) - expected[below_label]).mean() < 6  # H.264 loss
