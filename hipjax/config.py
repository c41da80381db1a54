"""Every knob of a run, as frozen dataclasses validated on construction.

`Config` is the whole run; `Config.preset("paper")` gives the original's values
(shared/REFERENCE.md). Each field's `knob` carries its help text and, where it has them, its
choices: the CLI (`python -m hipjax train --help`) and the validation are generated from them.
"""

from __future__ import annotations

import dataclasses
import json
from typing import Any

from hipjax import sweep as sweep_lib
from hipjax.algorithms import ALGOS, REGISTRY
from hipjax.knobs import ConfigError, _in_range, _is_int, _positive, _positive_ints, _require, _validate, _widths, knob
from hipjax.precision import PRECISIONS
from hipjax.sections import BaselineConfig, HiPBMDPConfig, PEARLConfig

# Baselines whose gradient combiners need every task's rows in one batch.
JOINT_ONLY_ALGOS = tuple(name for name, entry in REGISTRY.items() if entry.joint_only)
UPDATE_SCHEDULES = ("per_task", "joint")
# Fields a resumed run may change: how far it goes and how it reports (everything else would
# make the continued run a different experiment from the one its first steps belong to).
RESUMABLE_FIELDS = ("steps", "eval_every", "checkpoint_every", "tensorboard", "devices", "pipeline", "out")

__all__ = ["ALGOS", "BaselineConfig", "ConfigError", "HiPBMDPConfig", "PEARLConfig", "knob"]


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """The family and its wrappers."""

    name: str = knob("walker_run_v1", "the family: one DMC task, eight members A..H (see README)")
    fidelity: str = knob("fast", "physics options: Playground's solver settings (fast) or dm_control's (dmc)",
                         choices=("fast", "dmc"))
    action_repeat: int = knob(2, "physics steps per agent step; rewards are summed over them (the original's 2)")
    episode_length: int | None = knob(None, "agent steps per episode; none: the task's 1000 control steps / "
                                               "action_repeat")
    sticky_p: float = knob(0.0, "probability of seeing the previous observation again (the paper's sticky "
                                "observations)")
    train_members: tuple[int, ...] | None = knob(None, "member indices (0..7 for A..H) to train on; none: the "
                                                          "family's split, B,C,F,G")
    obs: str = knob("state", "what the agent sees: the task's state or camera frames (pixels; both together only "
                             "through envs.make)",
                    choices=("state", "pixels", "pixels+state"))
    image_size: int = knob(64, "side of the camera frames in pixels (the paper's 84; smaller is cheaper on a CPU)")
    camera: int = knob(0, "the model camera the frames come from (the original's camera 0)")
    frame_stack: int = knob(3, "frames stacked in one pixel observation (the paper's 3)")

    def __post_init__(self):
        import envs

        if self.train_members is not None:
            object.__setattr__(self, "train_members", tuple(self.train_members))
        members = self.train_members
        _validate(self, "env.", [
            ("name", self.name in envs.names(), f"unknown family {self.name!r}; known: {', '.join(envs.names())}"),
            *_positive_ints(self, "action_repeat"),
            *([] if self.episode_length is None else _positive_ints(self, "episode_length")),
            _in_range(self, "sticky_p", 0.0, 1.0),
            *_positive_ints(self, "frame_stack"),
            ("image_size", _is_int(self.image_size, 8), f"must be an integer >= 8, got {self.image_size!r}"),
            ("camera", _is_int(self.camera, 0), f"must be a camera index >= 0, got {self.camera!r}"),
            ("obs", self.obs != "pixels+state",
             "'pixels+state': the agents read one observation, state or pixels; train on either, or take "
             "both from envs.make(name, obs='pixels+state') directly"),
            ("train_members", members is None or (len(members) >= 1 and len(set(members)) == len(members)
                                                  and all(_is_int(i, 0) and i < 8 for i in members)),
             f"must be distinct member indices in 0..7, got {members}"),
        ])


@dataclasses.dataclass(frozen=True)
class SACConfig:
    """Soft actor-critic: twin critics, tanh-Gaussian actor, learned temperature, and the encoder
    φ in front of actor and critic that every method shares (SAC-AE's structure)."""

    hidden: tuple[int, ...] = knob((256, 256), "hidden widths of the actor and of each critic")
    actor_lr: float = knob(1e-3, "Adam learning rate of the actor")
    critic_lr: float = knob(1e-3, "Adam learning rate of the critics and of the encoder φ")
    alpha_lr: float = knob(1e-4, "Adam learning rate of the log-temperature")
    alpha_beta1: float = knob(0.5, "Adam β1 of the log-temperature (the original's 0.5)")
    init_temperature: float = knob(0.1, "initial entropy temperature α")
    discount: float = knob(0.99, "discount γ of the soft Bellman target")
    critic_tau: float = knob(0.01, "Polyak rate of the target critics")
    actor_update_period: int = knob(2, "loop steps between actor and temperature updates")
    target_update_period: int = knob(2, "loop steps between target updates (critics and φ)")
    log_std_min: float = knob(-10.0, "lower bound of the actor's log standard deviation")
    log_std_max: float = knob(2.0, "upper bound of the actor's log standard deviation")
    encoder: str = knob("auto", "φ(o), trained by the critic (and the model losses): mlp = state -> encoder_hidden -> "
                                "latent_dim -> LayerNorm -> tanh; conv = frames -> the paper's conv_layers 3x3 convs "
                                "-> latent_dim -> LayerNorm -> tanh; none = raw state; auto = conv on pixels, mlp on "
                                "state", choices=("auto", "mlp", "conv", "none"))
    conv_filters: int = knob(32, "filters of each 3x3 conv of the pixel encoder (and decoder)")
    conv_layers: int = knob(4, "3x3 convs of the pixel encoder: one of stride 2, then stride 1")
    conv_gradient: str = knob("patches", "how a conv's kernel gradient is formed: image patches and a batched matrix "
                                         "product, or XLA's own (slower on CPU; make bench --pixels)",
                              choices=("patches", "lax"))
    encoder_hidden: tuple[int, ...] = knob((256,), "hidden widths of the encoder φ")
    latent_dim: int = knob(50, "size of the latent state z = φ(o)")
    encoder_tau: float = knob(0.05, "Polyak rate of the target encoder (the original's 0.05)")
    update_order: str = knob("sequential", "what the actor and temperature step reads: sequential = the critic and "
                                           "encoder just stepped (the original's order); parallel = the parameters "
                                           "before the critic step, so the steps are independent (Brax's order; "
                                           "docs/speed.md)", choices=("sequential", "parallel"))
    precision: str = knob("f32", "matrix products of every network of the agent (actor, critics, φ, ψ, T, R, q_φ, "
                                 "convs): f32, or bf16 inputs with float32 accumulation, parameters, optimiser and "
                                 "losses (updates 1.6-1.9x faster on a Xeon with AMX, slower on a CPU without bf16 "
                                 "units: README, Precision)",
                          choices=PRECISIONS)

    def __post_init__(self):
        object.__setattr__(self, "hidden", tuple(self.hidden))
        object.__setattr__(self, "encoder_hidden", tuple(self.encoder_hidden))
        _validate(self, "sac.", [
            _widths(self, "hidden"), _widths(self, "encoder_hidden"),
            *_positive_ints(self, "latent_dim", "conv_filters", "conv_layers"),
            _in_range(self, "encoder_tau", 0.0, 1.0, lo_open=True),
            *_positive(self, "actor_lr", "critic_lr", "alpha_lr", "init_temperature"),
            _in_range(self, "alpha_beta1", 0.0, 1.0, hi_open=True), _in_range(self, "discount", 0.0, 1.0, hi_open=True),
            _in_range(self, "critic_tau", 0.0, 1.0, lo_open=True),
            *_positive_ints(self, "actor_update_period", "target_update_period"),
            ("log_std_min", self.log_std_min < self.log_std_max,
             f"must be below log_std_max ({self.log_std_min} >= {self.log_std_max})"),
        ])


@dataclasses.dataclass(frozen=True)
class Config:
    """One run: `steps` loop steps, each stepping every training member once."""

    env: EnvConfig = knob(None, "the family and its wrappers", factory=EnvConfig)
    algo: str = knob("sac", "the agent", choices=ALGOS)
    steps: int = knob(20_000, "loop steps; each steps every training member once (agent steps per member)")
    seeds: int = knob(1, "independent seeds, vmapped in the same program")
    seed: int = knob(0, "the first PRNG seed")
    sweep: str | None = knob(None, "hyper-parameter values trained together in one compile, every value x every "
                                   "seed: FIELD=V1,V2,... (float fields of sac, hipbmdp, baselines, pearl); several "
                                   "fields, space-separated, sweep their grid (e.g. hipbmdp.alpha_psi=0,0.01,0.1,1)")
    devices: int | None = knob(None, "devices the runs (seeds x sweep values) are sharded over; none: every device "
                                     "of the run (all local ones, or all hosts' in a multi-host run)")
    batch_size: int = knob(128, "samples per training member per update")
    replay_capacity: int = knob(100_000, "replay transitions kept per training member")
    warmup_steps: int = knob(1_000, "loop steps of uniform random actions before the first update")
    warmup_burst: bool = knob(False, "the original's: at loop step warmup_steps, warmup_steps updates at once")
    policy_lag: bool = knob(False, "each update samples the replay as it was before this loop step's transition, "
                            "so the env step and the update are independent and XLA may run them at once; the "
                            "acting policy then lags the data by one step; measured slower on a 2-core CPU "
                            "(docs/speed.md)")
    pipeline: bool = knob(False, "policy_lag's loop step on two devices at once: one acts and steps the envs while "
                          "the other updates, and they swap the transition and the acting weights each step; "
                          "needs policy_lag and two local devices (on a CPU the run makes two host devices when it "
                          "starts JAX), and holds the train state once per device; pays where the envs and the "
                          "update take about as long, costs where the update dominates (docs/speed.md)")
    update: str = knob("joint", "per_task: one update per training member per loop step, on its own samples "
                                "(Algorithm 1); joint: one update on a task-stratified batch", choices=UPDATE_SCHEDULES)
    updates_per_step: int = knob(1, "gradient updates per loop step")
    chunk_steps: int = knob(1_000, "loop steps per call of the compiled chunk (metrics are logged per chunk)")
    eval_every: int = knob(5_000, "loop steps between evaluations (a multiple of chunk_steps)")
    eval_episodes: int = knob(2, "deterministic evaluation episodes per member")
    checkpoint_every: int = knob(10_000, "loop steps between checkpoints (a multiple of chunk_steps)")
    out: str | None = knob(None, "run directory; none: runs/<env>-<algo>-<date>")
    tensorboard: bool = knob(False, "also write TensorBoard summaries under <out>/tensorboard")
    sac: SACConfig = knob(None, "SAC and the encoder φ", factory=SACConfig)
    hipbmdp: HiPBMDPConfig = knob(None, "HiP-BMDP's model parts", factory=HiPBMDPConfig)
    baselines: BaselineConfig = knob(None, "the multi-task baselines", factory=BaselineConfig)
    pearl: PEARLConfig = knob(None, "PEARL's inference network and meta-RL evaluation", factory=PEARLConfig)

    def __post_init__(self):
        if isinstance(self.env, str):
            object.__setattr__(self, "env", EnvConfig(name=self.env))
        _validate(self, "", [
            *_positive_ints(self, "steps", "seeds", "batch_size", "replay_capacity", "updates_per_step",
                            "chunk_steps", "eval_every", "eval_episodes", "checkpoint_every"),
            ("seed", _is_int(self.seed, 0), f"must be an integer >= 0, got {self.seed!r}"),
            ("warmup_steps", _is_int(self.warmup_steps, 0), f"must be an integer >= 0, got {self.warmup_steps!r}"),
            ("devices", self.devices is None or _is_int(self.devices),
             f"must be an integer >= 1, got {self.devices!r}"),
        ])
        for name, value in REGISTRY[self.algo].config.items():
            # A variant fixes these fields; a different value given with it is another experiment.
            given, default = get(self, name), get(_defaults(), name)
            _require(given in (value, default), name,
                     f"{self.algo} is {REGISTRY[self.algo].module.split('.')[-1]} with {name}={value!r}; drop "
                     f"--{name} {given!r}, or use another --algo")
        _validate(self, "", [
            ("batch_size", self.batch_size <= self.replay_capacity,
             f"({self.batch_size}) cannot exceed replay_capacity ({self.replay_capacity})"),
            ("warmup_steps", self.warmup_steps >= 1 or self.batch_size <= 1,
             "must be >= 1 so the replay holds data before the first update"),
            ("warmup_steps", self.warmup_steps >= 1 or not self.policy_lag,
             "must be >= 1 with policy_lag: the first update reads the replay before that step's transition"),
            ("pipeline", not self.pipeline or self.policy_lag,
             "runs policy_lag's loop step (the update reads the replay before the step's transition): add "
             "--policy_lag true"),
            ("pipeline", not self.pipeline or self.devices in (None, 1),
             f"takes two devices for one set of runs; sharding the runs over devices as well is not built: drop "
             f"--devices {self.devices} or --pipeline"),
            ("hipbmdp.pairing", self.hipbmdp.pairing != "own_states" or self.update == "joint",
             "'own_states' pairs rows of a task-stratified batch and needs update='joint'"),
            ("update", self.algo not in JOINT_ONLY_ALGOS or self.update == "joint",
             f"{self.algo} combines per-task gradients of one task-stratified batch and needs update='joint'"),
            ("baselines.distral_data", self.baselines.distral_data != "shared" or self.update == "joint",
             "'shared' draws each task learner's batch from all members' rows and needs update='joint'"),
            ("env.obs", not REGISTRY[self.algo].state_only or self.env.obs == "state",
             f"{self.algo} is the paper's meta-RL setting, on state observations: set env.obs='state'"),
            ("sac.encoder", not REGISTRY[self.algo].latent_model or self.sac.encoder != "none",
             f"{self.algo}'s latent model needs an encoder: set sac.encoder='auto'"),
            ("sac.encoder", self.sac.encoder in ("auto", "conv" if self.env.obs == "pixels" else "mlp")
             or (self.sac.encoder == "none" and self.env.obs == "state"),
             f"{self.sac.encoder!r} cannot read env.obs={self.env.obs!r}: frames need 'conv', state 'mlp' or "
             "'none' ('auto' picks)"),
            ("sac.conv_layers", self.env.obs != "pixels" or networks_fit(self),
             f"({self.sac.conv_layers}) leaves no feature map on {self.env.image_size}-pixel frames; use fewer "
             "layers or a larger env.image_size"),
            ("steps", self.steps % self.chunk_steps == 0,
             f"must be a multiple of chunk_steps ({self.chunk_steps}), got {self.steps}"),
            ("eval_every", self.eval_every % self.chunk_steps == 0,
             f"must be a multiple of chunk_steps ({self.chunk_steps}), got {self.eval_every}"),
            ("checkpoint_every", self.checkpoint_every % self.chunk_steps == 0,
             f"must be a multiple of chunk_steps ({self.chunk_steps}), got {self.checkpoint_every}"),
        ])
        sweep_lib.check(self)

    @property
    def runs(self) -> int:
        """Trained together: every seed at every grid point of the sweep."""
        return self.seeds * len(sweep_lib.grid(self))

    # -- presets and (de)serialisation ----------------------------------------------------------
    @classmethod
    def preset(cls, name: str, **overrides) -> Config:
        """A preset's config with `overrides` (dotted names): "cpu", the small defaults, or
        "paper", what the paper ran (hipjax/presets.py)."""
        from hipjax import presets

        return presets.preset(name, **overrides)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> Config:
        return _from_dict(cls, data)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)


def networks_fit(config: Config) -> bool:
    """Whether the pixel encoder's convolutions leave at least a 1x1 feature map."""
    from hipjax.networks import conv_output_side

    return conv_output_side(config.env.image_size, config.sac.conv_layers) >= 1


def _from_dict(cls, data: dict):
    kwargs = {}
    fields = {f.name: f for f in dataclasses.fields(cls)}
    for key, value in data.items():
        if key not in fields:
            raise ConfigError(f"config has no field {key!r} (in {cls.__name__})")
        sub = _dataclass_type(fields[key])
        if sub is not None and isinstance(value, dict):
            value = _from_dict(sub, value)
        elif isinstance(value, list):
            value = tuple(value)
        kwargs[key] = value
    return cls(**kwargs)


_SUBCONFIGS = {"env": EnvConfig, "sac": SACConfig, "hipbmdp": HiPBMDPConfig, "baselines": BaselineConfig,
               "pearl": PEARLConfig}


def _dataclass_type(field) -> Any:
    return _SUBCONFIGS.get(field.name)


def replace(config: Config, **overrides) -> Config:
    """`dataclasses.replace` that also takes dotted names: replace(c, **{"sac.actor_lr": 3e-4})."""
    nested: dict[str, dict] = {}
    flat = {}
    for key, value in overrides.items():
        if "." in key:
            head, tail = key.split(".", 1)
            nested.setdefault(head, {})[tail] = value
        else:
            flat[key] = value
    for head, sub in nested.items():
        if head not in _SUBCONFIGS:
            raise ConfigError(f"config has no section {head!r}; sections: {', '.join(_SUBCONFIGS)}")
        flat[head] = _replace(flat.get(head, getattr(config, head)), f"{head}.", sub)
    return _replace(config, "", flat)


def _replace(obj, section: str, changes: dict):
    names = {f.name for f in dataclasses.fields(obj)}
    unknown = sorted(set(changes) - names)
    if unknown:
        raise ConfigError(f"config has no field {section + unknown[0]!r}; the fields of "
                          f"{section.rstrip('.') or 'Config'} are: {', '.join(sorted(names))}")
    return dataclasses.replace(obj, **changes)


def fields(cls=None, prefix: str = ""):
    """(dotted name, type hint, dataclasses.Field, section class) of every leaf field of a config
    class, sections flattened: what the CLI and the help are generated from."""
    import typing

    cls = cls or Config
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        sub = _SUBCONFIGS.get(f.name) if not prefix else None
        if sub is not None:
            yield from fields(sub, f"{f.name}.")
        else:
            yield f"{prefix}{f.name}", hints[f.name], f, cls


def _defaults() -> Config:
    return Config()


def get(config, dotted: str):
    """The value of a dotted field name: get(c, "sac.actor_lr")."""
    for part in dotted.split("."):
        config = getattr(config, part)
    return config


def differences(a: Config, b: Config) -> dict[str, tuple]:
    """{dotted field name: (value in a, value in b)} for every field whose values differ."""
    out = {}

    def walk(x, y, prefix):
        for key in sorted(set(x) | set(y)):
            vx, vy = x.get(key), y.get(key)
            if isinstance(vx, dict) and isinstance(vy, dict):
                walk(vx, vy, f"{prefix}{key}.")
            elif vx != vy:
                out[prefix + key] = (vx, vy)

    walk(a.to_dict(), b.to_dict(), "")
    return out
