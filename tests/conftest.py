import inspect
import os
import shutil
import tempfile
import uuid

os.environ.setdefault("MUJOCO_GL", "egl")
# Compiles are most of this suite's time. With LLVM's optimisation level 0 and XLA's older
# elemental emitters (instead of its fusion emitters) the tiny cartpole chunk compiled in 5.4 s,
# against 9.7 s with level 0 alone and 13.7 s with XLA's defaults (experiments/compile_time.py).
# LLVM's code in one module rather than split for parallel codegen: the two workers already fill
# both cores, and the tiny chunk, init and evaluation compiled in a median 0.93x the CPU time
# (experiments/results/test_suite_time.txt). No test times anything, and every comparison is
# between programs compiled alike: a test's subprocess extends this process's XLA_FLAGS.
os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0"
                           " --xla_cpu_use_fusion_emitters=false --xla_cpu_parallel_codegen_split_count=1").strip()

# One XLA compilation cache for the session, both workers and the tests' subprocesses: tests in
# different files compile the same programs (the tiny cartpole chunk, its evaluation, eager ops).
# A fresh directory per run, named by the controller (the workers inherit its environment) and
# removed at its end, so nothing compiled by an older checkout is read back; a user's own
# JAX_COMPILATION_CACHE_DIR is neither read nor touched. A caller may name one for several runs of
# the same checkout (.ci/run: both tiers), and removes it.
os.environ.setdefault("HIPJAX_TESTS_XLA_CACHE_OWNED", "0" if "HIPJAX_TESTS_XLA_CACHE" in os.environ else "1")
os.environ.setdefault("HIPJAX_TESTS_XLA_CACHE",
                      os.path.join(tempfile.gettempdir(), f"hipjax-tests-xla-cache-{uuid.uuid4().hex}"))
os.environ["JAX_COMPILATION_CACHE_DIR"] = os.environ["HIPJAX_TESTS_XLA_CACHE"]
os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
os.environ["JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"] = "0"

import jax
import jax.numpy as jnp
import pytest

import envs
from hipjax.types import Transition

# One Family per worker for each registered name and set of build options, shared by the tests
# that build it (directly or through `trainer.build`): a family's build (eight MuJoCo compiles,
# eight put_models, a trace of one member's reset) and the traces of its jitted reset and step,
# seconds each, are then paid once per worker rather than once per test. A Family is not changed
# after its build (its jitted functions cache traces per input shape); the one test that swaps a
# method in (test_envs.py, to count traces) puts it back.
# A failed build raises and stores nothing; user-registered names are built anew. Options are
# keyed with their defaults filled in, so `envs.make(name)` and `trainer.build`'s explicit
# defaults are one family.
_BUILT_IN = frozenset(envs.names())
_FAMILIES: dict = {}
_build_family = envs.make
_FAMILY_OPTIONS = inspect.signature(envs.Family)


def _shared_family(name: str, **options) -> envs.Family:
    if name not in _BUILT_IN:
        return _build_family(name, **options)
    bound = _FAMILY_OPTIONS.bind(None, **options)
    bound.apply_defaults()
    key = (name, tuple((k, v) for k, v in bound.arguments.items() if k != "spec"))
    if key not in _FAMILIES:
        _FAMILIES[key] = _build_family(name, **options)
    return _FAMILIES[key]


envs.make = _shared_family


def random_batch(key, members, batch: int, obs_size: int, action_size: int) -> Transition:
    """A [T, B] update batch of random transitions whose row t belongs to members[t]."""
    t = len(members)
    k = jax.random.split(key, 4)
    return Transition(obs=jax.random.normal(k[0], (t, batch, obs_size)),
                      action=jax.random.uniform(k[1], (t, batch, action_size), minval=-1, maxval=1),
                      reward=jax.random.normal(k[2], (t, batch)),
                      next_obs=jax.random.normal(k[3], (t, batch, obs_size)),
                      terminated=jnp.zeros((t, batch)), truncated=jnp.zeros((t, batch)),
                      member=jnp.broadcast_to(jnp.asarray(members, jnp.int32)[:, None], (t, batch)))


# The longest files first, roughly by their measured seconds on the AMD EPYC
# (experiments/results/test_suite_time.txt), so that the two workers finish together: per tier,
# since the slow tier's tests are few files' longest. xdist's default orders files by their number
# of tests, which left the breadth grid and the bench's fixture (minutes each) for the end. Files
# not named here follow in their usual order.
SLOWEST_FIRST = {
    "default": ("test_every_family.py", "test_envs.py", "test_pixels.py", "test_program.py",
                "test_every_family_other_half.py", "test_render.py", "test_sac.py", "test_hipbmdp.py",
                "test_baselines.py", "test_pearl.py", "test_precision.py", "test_evaluate.py", "test_scale.py"),
    "slow": ("test_scale.py", "test_bench.py", "test_program.py", "test_pixels.py", "test_evaluate.py",
             "test_render.py", "test_replay.py"),
}


def pytest_collection_modifyitems(config, items):
    _deselect_the_slow_tier(config, items)
    order = SLOWEST_FIRST["slow" if config.option.markexpr == "slow" else "default"]
    rank = {name: i for i, name in enumerate(order)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))     # stable within a file


def _deselect_the_slow_tier(config, items):
    """`make test` (plain `pytest`) leaves out the tests marked slow: the whole training programs
    compiled end to end (exact resume, the sweep over devices, the bench's rows), ~40% of the
    suite's seconds. `make test-slow` (`-m slow`) runs them, and CI (.ci/run) runs both. A `-m`
    expression decides alone, and a test named by its node id on the command line always runs."""
    if config.option.markexpr:
        return
    named = {arg for arg in config.args if "::" in arg}
    slow = {item for item in items if item.get_closest_marker("slow") and not _named(item, named)}
    if slow:
        config.hook.pytest_deselected(items=[item for item in items if item in slow])
        items[:] = [item for item in items if item not in slow]


@pytest.hookimpl(trylast=True)
def pytest_terminal_summary(terminalreporter, config):
    # Under xdist the workers deselect, so the controller's summary would not count the slow tier.
    if not config.option.markexpr and not hasattr(config, "workerinput"):
        terminalreporter.write_line("The tests marked slow were left out (but for any named by node id): "
                                    "`make test-slow` (pytest -m slow) runs them; CI runs both tiers.")


def _named(item, named) -> bool:
    """Whether a command-line node id names the item: from the root, from inside tests/ or as an
    absolute path, with or without its parameters."""
    ids = (item.nodeid, item.nodeid.split("[")[0])
    return any(arg.endswith(i) or i.endswith(arg) for arg in named for i in ids)


def pytest_sessionfinish(session):
    # The controller, after its workers, removes the cache it named; one named by the caller (CI
    # shares it between `make test` and `make test-slow`) is the caller's to remove.
    if not hasattr(session.config, "workerinput") and os.environ["HIPJAX_TESTS_XLA_CACHE_OWNED"] == "1":
        shutil.rmtree(os.environ["HIPJAX_TESTS_XLA_CACHE"], ignore_errors=True)


# HIPJAX_TESTS_COMPILE_CENSUS=DIR: every worker writes, per test, each jaxpr trace, lowering and
# backend compile (a persistent-cache hit or a miss) with its function name and seconds, as JSON
# lines; experiments/compile_census.py sums them. The suite's time is mostly these, and a miss
# that another test also pays is a program two tests could share. Use a fresh DIR per run: the
# files are appended to, one per worker process.
_CENSUS_DIR = os.environ.get("HIPJAX_TESTS_COMPILE_CENSUS")
if _CENSUS_DIR:
    import json

    from jax._src import dispatch, monitoring

    _census = {"test": "collection", "hit": False, "file": None}
    _CENSUS_EVENTS = {dispatch.JAXPR_TRACE_EVENT: "trace", dispatch.JAXPR_TO_MLIR_MODULE_EVENT: "lower",
                      dispatch.BACKEND_COMPILE_EVENT: "compile"}

    def _census_event(event, **_):
        if event == "/jax/compilation_cache/cache_hits":
            _census["hit"] = True        # recorded just before the same compile's duration

    def _census_duration(event, seconds, **kwargs):
        kind = _CENSUS_EVENTS.get(event)
        if kind is None:
            return
        row = {"test": _census["test"], "kind": kind, "fun": str(kwargs.get("fun_name", "")), "s": round(seconds, 4)}
        if kind == "compile":
            row["hit"], _census["hit"] = _census["hit"], False
        if _census["file"] is None:
            os.makedirs(_CENSUS_DIR, exist_ok=True)
            _census["file"] = open(os.path.join(_CENSUS_DIR, f"{os.getpid()}.jsonl"), "a")
        _census["file"].write(json.dumps(row) + "\n")
        _census["file"].flush()

    monitoring.register_event_listener(_census_event)
    monitoring.register_event_duration_secs_listener(_census_duration)

    @pytest.hookimpl(tryfirst=True)
    def pytest_runtest_setup(item):
        _census["test"] = item.nodeid

    @pytest.hookimpl(tryfirst=True)
    def pytest_runtest_teardown(item):
        _census["test"] = item.nodeid + "::teardown"
