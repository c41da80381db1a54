"""Every knob of a run, as frozen dataclasses validated on construction.

`Config` is the whole run; `Config.preset("paper")` gives the original's values
(shared/REFERENCE.md). The CLI (`python -m hipjax train --help`) is generated from these classes.
"""

from __future__ import annotations

import dataclasses
import json
from typing import Any, Optional

ALGOS = ("sac", "hipbmdp", "hipbmdp_nobisim", "deepmdp", "pcgrad", "gradnorm", "distral")
# Baselines whose gradient combiners need every task's rows in one batch.
JOINT_ONLY_ALGOS = ("pcgrad", "gradnorm")
UPDATE_SCHEDULES = ("per_task", "joint")
# The original's one shared replay buffer and its batch (shared/REFERENCE.md).
PAPER_REPLAY = 1_000_000
PAPER_BATCH = 128

def _require(ok: bool, field: str, message: str) -> None:
    if not ok:
        raise ValueError(f"config field {field!r}: {message}")


def _positive_int(obj, *names):
    for name in names:
        value = getattr(obj, name)
        _require(isinstance(value, int) and not isinstance(value, bool) and value >= 1, name,
                 f"must be an integer >= 1, got {value!r}")


def _in_range(obj, name, lo, hi, *, lo_open=False, hi_open=False):
    value = getattr(obj, name)
    ok = isinstance(value, (int, float)) and not isinstance(value, bool)
    ok = ok and (value > lo if lo_open else value >= lo) and (value < hi if hi_open else value <= hi)
    lo_b, hi_b = "(" if lo_open else "[", ")" if hi_open else "]"
    _require(ok, name, f"must lie in {lo_b}{lo}, {hi}{hi_b}, got {value!r}")


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """The family and its wrappers."""

    name: str = "walker_run_v1"
    fidelity: str = "fast"          # "fast" (Playground's solver options) or "dmc" (dm_control's)
    action_repeat: int = 2          # the original's; rewards are summed over repeats
    episode_length: Optional[int] = None  # agent steps; None: the task's 1000 control steps / repeat
    sticky_p: float = 0.0           # probability of seeing the previous observation again
    train_members: Optional[tuple[int, ...]] = None  # None: the family's split["train"]

    def __post_init__(self):
        import envs

        _require(self.name in envs.names(), "env.name",
                 f"unknown family {self.name!r}; known: {', '.join(envs.names())}")
        _require(self.fidelity in envs.FIDELITIES, "env.fidelity",
                 f"must be one of {envs.FIDELITIES}, got {self.fidelity!r}")
        _positive_int(self, "action_repeat")
        if self.episode_length is not None:
            _positive_int(self, "episode_length")
        _in_range(self, "sticky_p", 0.0, 1.0)
        if self.train_members is not None:
            members = tuple(self.train_members)
            object.__setattr__(self, "train_members", members)
            _require(len(members) >= 1 and len(set(members)) == len(members)
                     and all(isinstance(i, int) and 0 <= i < 8 for i in members),
                     "env.train_members", f"must be distinct member indices in 0..7, got {members}")


@dataclasses.dataclass(frozen=True)
class SACConfig:
    """Soft actor-critic: twin critics, tanh-Gaussian actor, learned temperature."""

    hidden: tuple[int, ...] = (256, 256)
    actor_lr: float = 1e-3
    critic_lr: float = 1e-3
    alpha_lr: float = 1e-4
    alpha_beta1: float = 0.5
    init_temperature: float = 0.1
    discount: float = 0.99
    critic_tau: float = 0.01
    actor_update_period: int = 2
    target_update_period: int = 2
    log_std_min: float = -10.0
    log_std_max: float = 2.0
    # φ(o) in front of actor and critic, for every method (SAC-AE's structure, which the paper's
    # baselines share with HiP-BMDP): "mlp" = obs -> encoder_hidden -> latent_dim -> LayerNorm
    # -> tanh, trained by the critic (and by HiP-BMDP/DeepMDP's model losses); "none" = raw obs.
    encoder: str = "mlp"
    encoder_hidden: tuple[int, ...] = (256,)
    latent_dim: int = 50
    encoder_tau: float = 0.05       # the original's encoder τ

    def __post_init__(self):
        object.__setattr__(self, "hidden", tuple(self.hidden))
        object.__setattr__(self, "encoder_hidden", tuple(self.encoder_hidden))
        _require(self.encoder in ("mlp", "none"), "sac.encoder", f"must be 'mlp' or 'none', got {self.encoder!r}")
        _require(all(isinstance(h, int) and h >= 1 for h in self.encoder_hidden), "sac.encoder_hidden",
                 f"must be positive layer widths, got {self.encoder_hidden}")
        _positive_int(self, "latent_dim")
        _in_range(self, "encoder_tau", 0.0, 1.0, lo_open=True)
        _require(len(self.hidden) >= 1 and all(isinstance(h, int) and h >= 1 for h in self.hidden),
                 "sac.hidden", f"must be positive layer widths, got {self.hidden}")
        for name in ("actor_lr", "critic_lr", "alpha_lr", "init_temperature"):
            _in_range(self, name, 0.0, float("inf"), lo_open=True, hi_open=True)
        _in_range(self, "alpha_beta1", 0.0, 1.0, hi_open=True)
        _in_range(self, "discount", 0.0, 1.0, hi_open=True)
        _in_range(self, "critic_tau", 0.0, 1.0, lo_open=True)
        _positive_int(self, "actor_update_period", "target_update_period")
        _require(self.log_std_min < self.log_std_max, "sac.log_std_min",
                 f"must be below log_std_max ({self.log_std_min} >= {self.log_std_max})")


@dataclasses.dataclass(frozen=True)
class HiPBMDPConfig:
    """Task encoder ψ, Gaussian dynamics T(z, a, θ), reward model, and the task-bisimulation
    loss (used by hipbmdp, hipbmdp_nobisim and, without ψ, deepmdp). The encoder φ is `sac`'s.

    Loss scales (per sample, then averaged over the batch):
      model_loss "mse"       L_T = mean over the latent dims of (T(z, a, θ) − φ(o'))²: eq. 3's MSE
                 "half_mse"  0.5 × that: the original code's `0.5 * mean(diff²)` (exactly ½ "mse")
                 "nll"       mean over the latent dims of the Gaussian NLL (σ learned)
      bisim_loss "per_sample"       mean over pairs of (‖θ_i − θ_j‖ − W2_ij)²: eq. 3's MSE
                 "batch_frobenius"  (‖Θ − Θ'‖_F − ‖W‖₂)², the original code's one norm over the
                                    whole batch of N pairs: at most N × "per_sample" (equal when the
                                    θ distances are proportional to the W2 distances)
    """

    theta_dim: int = 50             # ψ(id): embedding 50 -> ReLU -> 100 -> ReLU -> 50
    psi_hidden: int = 100
    model_hidden: int = 200
    alpha_psi: Optional[float] = None  # None: the family's value (agents.hipbmdp.ALPHA_PSI)
    model_loss: str = "mse"
    bisim_loss: str = "per_sample"
    pairing: str = "same_latent"    # "same_latent" (eq. 2, original code) or "own_states" (eq. 3)
    w2_action: str = "buffer"       # W2 at the buffer action (original code) or at π(s) ("policy", eq. 3)
    freeze_psi: bool = False        # ψ never steps (the original's nobisim: contrastive.should_use=False)
    model_lr: float = 1e-3
    model_weight: float = 1.0
    reward_weight: float = 1.0
    fewshot_transitions: int = 100
    fewshot_steps: int = 100
    fewshot_lr: float = 1e-2

    def __post_init__(self):
        _positive_int(self, "theta_dim", "psi_hidden", "model_hidden", "fewshot_transitions", "fewshot_steps")
        if self.alpha_psi is not None:
            _in_range(self, "alpha_psi", 0.0, float("inf"), hi_open=True)
        for name, choices in (("model_loss", ("mse", "half_mse", "nll")),
                              ("bisim_loss", ("per_sample", "batch_frobenius")),
                              ("pairing", ("same_latent", "own_states")), ("w2_action", ("buffer", "policy"))):
            _require(getattr(self, name) in choices, f"hipbmdp.{name}",
                     f"must be one of {choices}, got {getattr(self, name)!r}")
        _require(isinstance(self.freeze_psi, bool), "hipbmdp.freeze_psi", f"must be a bool, got {self.freeze_psi!r}")
        for name in ("model_lr", "fewshot_lr"):
            _in_range(self, name, 0.0, float("inf"), lo_open=True, hi_open=True)
        _in_range(self, "model_weight", 0.0, float("inf"), hi_open=True)
        _in_range(self, "reward_weight", 0.0, float("inf"), hi_open=True)


@dataclasses.dataclass(frozen=True)
class BaselineConfig:
    """The multi-task baselines' knobs (pcgrad, gradnorm, distral); their SAC is `sac`'s."""

    pcgrad_mode: str = "one"        # "one" random other task per update (paper) or "all" (PCGrad's)
    gradnorm_alpha: float = 1.0     # asymmetry α
    gradnorm_lr: float = 1e-6       # Adam on the task weights
    gradnorm_min_weight: float = 1e-3  # weights clamped below here, then renormalised to sum to T
    gradnorm_reference: str = "initial"  # loss ratio against L_i(0) ("initial") or the last update's ("previous", mtrl's code)
    distral_alpha: Optional[float] = None  # None: the family's value (agents.distral.DISTRAL_ALPHA)
    distral_kl: str = "central_to_task"    # π0's loss: KL(π0‖π_i) (mtrl's code) or "task_to_central" KL(π_i‖π0) (Distral paper)
    distral_regularise_actor: bool = False  # task actor also minimises -α_d log π0 + α_d log π_i (mtrl: plain SAC actor loss)
    distral_eval_policy: str = "task"  # deterministic acting on training members: π_i ("task") or π0 ("central", mtrl's)
    distral_data: str = "own"       # each task learner's batch: its own member's rows ("own") or rows of all members ("shared", mtrl's shared buffer)

    def __post_init__(self):
        _require(self.pcgrad_mode in ("one", "all"), "baselines.pcgrad_mode",
                 f"must be 'one' or 'all', got {self.pcgrad_mode!r}")
        _in_range(self, "gradnorm_alpha", 0.0, float("inf"), hi_open=True)
        _in_range(self, "gradnorm_lr", 0.0, float("inf"), lo_open=True, hi_open=True)
        _in_range(self, "gradnorm_min_weight", 0.0, 1.0, lo_open=True)
        _require(self.gradnorm_reference in ("initial", "previous"), "baselines.gradnorm_reference",
                 f"must be 'initial' or 'previous', got {self.gradnorm_reference!r}")
        if self.distral_alpha is not None:
            _in_range(self, "distral_alpha", 0.0, float("inf"), hi_open=True)
        _require(self.distral_kl in ("central_to_task", "task_to_central"), "baselines.distral_kl",
                 f"must be 'central_to_task' or 'task_to_central', got {self.distral_kl!r}")
        _require(isinstance(self.distral_regularise_actor, bool), "baselines.distral_regularise_actor",
                 f"must be a bool, got {self.distral_regularise_actor!r}")
        _require(self.distral_eval_policy in ("task", "central"), "baselines.distral_eval_policy",
                 f"must be 'task' or 'central', got {self.distral_eval_policy!r}")
        _require(self.distral_data in ("own", "shared"), "baselines.distral_data",
                 f"must be 'own' or 'shared', got {self.distral_data!r}")


@dataclasses.dataclass(frozen=True)
class Config:
    """One run: `steps` loop steps, each stepping every training member once."""

    env: EnvConfig = dataclasses.field(default_factory=EnvConfig)
    algo: str = "sac"
    steps: int = 20_000             # loop steps (agent steps per training member)
    seeds: int = 1                  # vmapped in the same program
    seed: int = 0
    batch_size: int = 128           # per training member
    replay_capacity: int = 100_000  # transitions per member
    warmup_steps: int = 1_000       # loop steps of uniform random actions before updates
    warmup_burst: bool = False      # the original's: at loop step warmup_steps, warmup_steps updates at once
    update: str = "joint"           # "per_task" (Algorithm 1) or "joint" (one task-stratified batch)
    updates_per_step: int = 1
    chunk_steps: int = 1_000        # loop steps per compiled chunk call
    eval_every: int = 5_000         # loop steps between evaluations
    eval_episodes: int = 2          # per member, deterministic policy
    checkpoint_every: int = 10_000
    out: Optional[str] = None       # run directory; None: runs/<env>-<algo>-<time>
    tensorboard: bool = False
    sac: SACConfig = dataclasses.field(default_factory=SACConfig)
    hipbmdp: HiPBMDPConfig = dataclasses.field(default_factory=HiPBMDPConfig)
    baselines: BaselineConfig = dataclasses.field(default_factory=BaselineConfig)

    def __post_init__(self):
        if isinstance(self.env, str):
            object.__setattr__(self, "env", EnvConfig(name=self.env))
        _require(self.algo in ALGOS, "algo", f"unknown algorithm {self.algo!r}; known: {', '.join(ALGOS)}")
        _require(self.update in UPDATE_SCHEDULES, "update",
                 f"must be one of {UPDATE_SCHEDULES}, got {self.update!r}")
        _positive_int(self, "steps", "seeds", "batch_size", "replay_capacity", "updates_per_step",
                      "chunk_steps", "eval_every", "eval_episodes", "checkpoint_every")
        _require(isinstance(self.seed, int) and self.seed >= 0, "seed", f"must be an integer >= 0, got {self.seed!r}")
        _require(isinstance(self.warmup_steps, int) and self.warmup_steps >= 0, "warmup_steps",
                 f"must be an integer >= 0, got {self.warmup_steps!r}")
        _require(self.batch_size <= self.replay_capacity, "batch_size",
                 f"({self.batch_size}) cannot exceed replay_capacity ({self.replay_capacity})")
        _require(isinstance(self.warmup_burst, bool), "warmup_burst", f"must be a bool, got {self.warmup_burst!r}")
        _require(self.warmup_steps >= 1 or self.batch_size <= 1, "warmup_steps",
                 "must be >= 1 so the replay holds data before the first update")
        _require(self.hipbmdp.pairing != "own_states" or self.update == "joint", "hipbmdp.pairing",
                 "'own_states' pairs rows of a task-stratified batch and needs update='joint'")
        _require(self.algo not in JOINT_ONLY_ALGOS or self.update == "joint", "update",
                 f"{self.algo} combines per-task gradients of one task-stratified batch and needs update='joint'")
        _require(self.baselines.distral_data != "shared" or self.update == "joint", "baselines.distral_data",
                 "'shared' draws each task learner's batch from all members' rows and needs update='joint'")
        _require(self.algo not in ("hipbmdp", "hipbmdp_nobisim", "deepmdp") or self.sac.encoder != "none",
                 "sac.encoder", f"{self.algo}'s latent model needs an encoder: set sac.encoder='mlp'")
        _require(self.eval_every % self.chunk_steps == 0, "eval_every",
                 f"must be a multiple of chunk_steps ({self.chunk_steps}), got {self.eval_every}")
        _require(self.checkpoint_every % self.chunk_steps == 0, "checkpoint_every",
                 f"must be a multiple of chunk_steps ({self.chunk_steps}), got {self.checkpoint_every}")

    # -- presets and (de)serialisation ----------------------------------------------------------
    @classmethod
    def preset(cls, name: str, **overrides) -> "Config":
        """"cpu": the small defaults. "paper": what the paper ran (shared/REFERENCE.md), on state
        observations: 1M loop steps, 10 seeds, 1 500 warm-up steps, evaluation every 10k on 10
        episodes, dm_control's physics, actor and critic 1024×2, one shared buffer of 1e6 split
        over the training members, Algorithm 1's per-member updates of 128. The learning rates,
        τs, periods, temperature and α_ψ / Distral α per family are the defaults already.
        PCGrad and GradNorm combine per-member gradients of one stratified batch, so they run
        update="joint" with as many gradient steps per loop step as the per-member methods take
        (one per training member) on as many samples each (128 = members × batch_size)."""
        if name == "cpu":
            return replace(cls(), **overrides)
        if name == "paper":
            import envs

            env = overrides.get("env")
            env_name = env.name if isinstance(env, EnvConfig) else env if isinstance(env, str) else \
                overrides.get("env.name", EnvConfig().name)
            members = overrides.get("env.train_members", env.train_members if isinstance(env, EnvConfig) else None)
            num_train = len(members) if members is not None else len(envs.families.get(env_name).split["train"])
            batch = PAPER_BATCH
            algo = overrides.get("algo", "sac")
            schedule = dict(update="per_task", batch_size=batch, updates_per_step=1)
            if algo in JOINT_ONLY_ALGOS:
                schedule = dict(update="joint", batch_size=max(1, batch // num_train), updates_per_step=num_train)
            # An EnvConfig given whole is taken as it is; otherwise dm_control's physics.
            env = env if isinstance(env, EnvConfig) else EnvConfig(name=env_name, fidelity="dmc")
            base = cls(env=env, steps=1_000_000, seeds=10,
                       replay_capacity=PAPER_REPLAY // num_train, warmup_steps=1_500, eval_every=10_000,
                       eval_episodes=10, checkpoint_every=10_000, **schedule,
                       sac=SACConfig(hidden=(1024, 1024), encoder_hidden=(1024,)))
            return replace(base, **{k: v for k, v in overrides.items() if k not in ("env", "env.name")})
        raise ValueError(f"unknown preset {name!r}; presets: cpu, paper")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> "Config":
        return _from_dict(cls, data)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)


def _from_dict(cls, data: dict):
    kwargs = {}
    fields = {f.name: f for f in dataclasses.fields(cls)}
    for key, value in data.items():
        if key not in fields:
            raise ValueError(f"config has no field {key!r} (in {cls.__name__})")
        sub = _dataclass_type(fields[key])
        if sub is not None and isinstance(value, dict):
            value = _from_dict(sub, value)
        elif isinstance(value, list):
            value = tuple(value)
        kwargs[key] = value
    return cls(**kwargs)


_SUBCONFIGS = {"env": EnvConfig, "sac": SACConfig, "hipbmdp": HiPBMDPConfig, "baselines": BaselineConfig}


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
            raise ValueError(f"config has no section {head!r}; sections: {', '.join(_SUBCONFIGS)}")
        flat[head] = dataclasses.replace(flat.get(head, getattr(config, head)), **sub)
    return dataclasses.replace(config, **flat)


def differences(a: Config, b: Config) -> list[str]:
    """Dotted field names whose values differ, for refusing a checkpoint of another config."""
    out = []

    def walk(x, y, prefix):
        for key in sorted(set(x) | set(y)):
            vx, vy = x.get(key), y.get(key)
            if isinstance(vx, dict) and isinstance(vy, dict):
                walk(vx, vy, f"{prefix}{key}.")
            elif vx != vy:
                out.append(f"{prefix}{key}: {vx!r} != {vy!r}")

    walk(a.to_dict(), b.to_dict(), "")
    return out
