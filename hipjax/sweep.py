"""Hyper-parameter sweeps in one compile.

`Config.sweep = "hipbmdp.alpha_psi=0,0.01,0.1,1"` trains every value × every seed in one
program (several fields, separated by spaces, sweep their grid). A swept value is not a Python
constant of the compiled code but a per-run float32 leaf of the train state (`SeedState.hyper`),
as rejax carries its hyper-parameters: the agent is rebuilt inside the traced per-run function
from a config whose field holds that leaf. So only float fields that the agents use as numbers
can be swept; a field that shapes arrays or decides Python control flow (widths, periods, the
algorithm, a loss switched off at 0 on pixels) is refused, by name, before anything runs.

The runs are laid out value-major: run r is grid point r // seeds with seed r % seeds, and every
grid point's seed s starts from the same key as seed s of a run without the sweep, so each
point's runs are those a separate run at that value would make (to float rounding: the runs are
batched together).
"""

from __future__ import annotations

import contextlib
import copy
import itertools
import os
import types
import typing

import numpy as np

from hipjax.knobs import ConfigError

# The sections whose float fields are hyper-parameters of the agent; env.* builds the family.
SECTIONS = ("sac", "hipbmdp", "baselines", "pearl")
NOT_HYPER_PARAMETERS = {"pearl.threshold": "a line drawn in the plots and read by the summary"}


def parse(text: str | None) -> tuple[tuple[str, tuple[float, ...]], ...]:
    """"a.b=1,2 c.d=3e-4,1e-3" -> (("a.b", (1.0, 2.0)), ("c.d", (3e-4, 1e-3)))."""
    if not text:
        return ()
    out, seen = [], set()
    for entry in text.split():
        name, sep, values = entry.partition("=")
        if not sep or not name or not values:
            raise ConfigError(f"config field 'sweep': {entry!r} is not FIELD=V1,V2,... (e.g. --sweep "
                              "hipbmdp.alpha_psi=0,0.01,0.1,1)")
        try:
            parsed = tuple(float(v) for v in values.split(",") if v)
        except ValueError:
            raise ConfigError(f"config field 'sweep': the values of {name} must be numbers, got {values!r}") from None
        if name in seen:
            raise ConfigError(f"config field 'sweep': {name} is swept twice; give its values once")
        if len(set(parsed)) != len(parsed) or not parsed:
            raise ConfigError(f"config field 'sweep': {name} needs distinct values, got {values!r}")
        seen.add(name)
        out.append((name, parsed))
    return tuple(out)


def _float_field(kind) -> bool:
    return kind is float or (typing.get_origin(kind) in (typing.Union, types.UnionType)
                             and set(typing.get_args(kind)) == {float, type(None)})


def sweepable_fields(sections=SECTIONS) -> list[str]:
    """Every field a sweep may vary, of the given sections."""
    from hipjax import config as config_lib

    return [name for name, kind, *_ in config_lib.fields() if name.split(".")[0] in sections
            and _float_field(kind) and name not in NOT_HYPER_PARAMETERS]


def check(config) -> None:
    """Refuses a sweep of an unknown or structural field, or of a value its field refuses."""
    from hipjax import config as config_lib

    kinds = {name: kind for name, kind, *_ in config_lib.fields()}
    for name, values in parse(config.sweep):
        if name not in kinds:
            raise ConfigError(f"config field 'sweep': config has no field {name!r} (e.g. hipbmdp.alpha_psi)")
        if name in NOT_HYPER_PARAMETERS:
            raise ConfigError(f"config field 'sweep': {name} is {NOT_HYPER_PARAMETERS[name]}, not a hyper-parameter "
                              "of the agent; set it once with --" + name)
        if name.split(".")[0] not in SECTIONS or not _float_field(kinds[name]):
            raise ConfigError(
                f"config field 'sweep': {name} is not a float hyper-parameter of the agent (of "
                f"{', '.join(SECTIONS)}): it shapes the program (widths, periods, schedule, the family, the "
                "algorithm), so each value needs its own compile; start one run per value (e.g. with --out per value)")
        for value in values:
            try:
                config_lib.replace(config, sweep=None, **{name: value})   # each value as its field validates it
            except ConfigError as err:
                raise ConfigError(f"config field 'sweep': the value {value:g} of {name} is refused: {err}") from None


def grid(config) -> list[dict[str, float]]:
    """The grid points, in the runs' order: [{}] without a sweep."""
    entries = parse(config.sweep)
    return [dict(zip([n for n, _ in entries], point)) for point in itertools.product(*[v for _, v in entries])]


def label(point: dict[str, float]) -> str:
    """"field=value ...", each value in its shortest exact form (distinct values, distinct labels)."""
    short = lambda v: f"{v:g}" if float(f"{v:g}") == v else repr(v)
    return " ".join(f"{name}={short(value)}" for name, value in point.items())


def point_dirs(config, run_dir: str) -> list[str]:
    """Each point's run directory, <run>/sweep/<field>=<value>[_<field>=<value>...]; [] without a sweep."""
    if not config.sweep:
        return []
    return [os.path.join(run_dir, "sweep", label(p).replace(" ", "_")) for p in grid(config)]


def point_configs(config) -> list:
    """One config per grid point: what a separate run at those values would be."""
    from hipjax import config as config_lib

    return [config_lib.replace(config, sweep=None, **point) for point in grid(config)]


def run_name(config, run: int) -> str:
    """"seed s", or in a sweep "seed s at field=value": what run `run` of the runs axis is."""
    run = int(run)
    if not config.sweep:
        return f"seed {run}"
    return f"seed {run % config.seeds} at {label(grid(config)[run // config.seeds])}"


def runs_of_point(config, index: int) -> slice:
    return slice(index * config.seeds, (index + 1) * config.seeds)


def hyper_table(config) -> dict[str, np.ndarray]:
    """{field: float32 [runs]}, value-major, each grid point repeated once per seed."""
    points = grid(config)
    return {name: np.repeat(np.array([p[name] for p in points], np.float32), config.seeds)
            for name in (points[0] if points else {})}


def with_values(config, hyper: dict):
    """`config` with the swept fields holding `hyper`'s (traced) values and no sweep. Set without
    the fields' validation, which `check` did on every concrete value."""
    config = copy.copy(config)
    object.__setattr__(config, "sweep", None)
    for name, value in hyper.items():
        head, field = name.split(".")
        section = copy.copy(getattr(config, head))
        object.__setattr__(section, field, value)
        object.__setattr__(config, head, section)
    return config


def number(value):
    """A float hyper-parameter as the agents compute with it: a Python float, or a swept run's
    traced leaf as it is."""
    return value if is_traced(value) else float(value)


def is_traced(value) -> bool:
    return hasattr(value, "dtype") and not isinstance(value, np.ndarray | np.generic)


@contextlib.contextmanager
def refusing_structural(config):
    """Turns the error of a swept value used as a Python bool or shape while tracing into one that
    names the swept fields (each is checked as a float by `check`, but only tracing shows how the
    agent reads it)."""
    import jax

    if not config.sweep:
        yield
        return
    try:
        yield
    except (jax.errors.ConcretizationTypeError, jax.errors.TracerBoolConversionError,
            jax.errors.TracerIntegerConversionError) as err:
        names = ", ".join(n for n, _ in parse(config.sweep))
        raise ConfigError(
            f"config field 'sweep': {config.algo} uses {names} to decide its structure or control flow (not only "
            f"as a number), so its values cannot share one compile; start one run per value "
            f"(JAX: {str(err).splitlines()[0]})") from err
