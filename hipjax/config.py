"""Every knob of a run, as frozen dataclasses validated on construction.

`Config` is the whole run; `Config.preset("paper")` gives the original's values
(shared/REFERENCE.md). Each field's `knob` carries its help text and, where it has them, its
choices: the CLI (`python -m hipjax train --help`) and the validation are generated from them.
"""

from __future__ import annotations

import dataclasses
import json
from typing import Any

from hipjax.algorithms import ALGOS, REGISTRY
from hipjax.knobs import ConfigError, _in_range, _is_int, _positive, _positive_ints, _require, _validate, _widths, knob

# Baselines whose gradient combiners need every task's rows in one batch.
JOINT_ONLY_ALGOS = tuple(name for name, entry in REGISTRY.items() if entry.joint_only)
UPDATE_SCHEDULES = ("per_task", "joint")
# Fields a resumed run may change: how far it goes and how it reports (everything else would
# make the continued run a different experiment from the one its first steps belong to).
RESUMABLE_FIELDS = ("steps", "eval_every", "checkpoint_every", "tensorboard", "out")

__all__ = ["ALGOS", "ConfigError", "knob"]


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

    theta_dim: int = knob(50, "size of θ = ψ(id); ψ is an embedding -> ReLU -> psi_hidden -> ReLU -> theta_dim")
    psi_hidden: int = knob(100, "hidden width of the task encoder ψ")
    model_hidden: int = knob(200, "hidden width of the dynamics T and the reward model")
    alpha_psi: float | None = knob(None, "weight α_ψ of the task-bisimulation loss; none: the family's value "
                                            "(the paper's table, else 0.01)")
    model_loss: str = knob("mse", "L_T's form: per-dim MSE (eq. 3), half of it (the original code), or Gaussian "
                                  "NLL", choices=("mse", "half_mse", "nll"))
    bisim_loss: str = knob("per_sample", "mean over pairs (eq. 3) or the original's one norm over the batch",
                           choices=("per_sample", "batch_frobenius"))
    pairing: str = knob("same_latent", "W2 between two tasks' predictions from the same latents (eq. 2, the "
                                       "original) or from each task's own states (eq. 3; needs update=joint)",
                        choices=("same_latent", "own_states"))
    w2_action: str = knob("buffer", "action at which W2 is taken: the buffer's (the original) or π(s) (eq. 3)",
                          choices=("buffer", "policy"))
    freeze_psi: bool = knob(False, "ψ never steps (the original's nobisim, whose ψ optimiser never steps)")
    task_encoder: bool = knob(True, "learn ψ and condition on θ (false: DeepMDP, --algo deepmdp)")
    model_lr: float = knob(1e-3, "Adam learning rate of φ, ψ, T and the reward model on the model losses")
    model_weight: float = knob(1.0, "weight of the dynamics loss L_T")
    reward_weight: float = knob(1.0, "weight of the reward loss")
    decoder_weight: float = knob(1.0, "weight of the next-frame reconstruction loss on pixels (the original's: the "
                                      "stack decoded from T's predicted latent, MSE to its 5-bit dequantised target)")
    fewshot_transitions: int = knob(100, "transitions collected per held-out member to fit θ few-shot")
    fewshot_steps: int = knob(100, "gradient steps of the few-shot θ fit")
    fewshot_lr: float = knob(1e-2, "Adam learning rate of the few-shot θ fit")

    def __post_init__(self):
        _validate(self, "hipbmdp.", [
            *_positive_ints(self, "theta_dim", "psi_hidden", "model_hidden", "fewshot_transitions", "fewshot_steps"),
            *([] if self.alpha_psi is None else [_in_range(self, "alpha_psi", 0.0, float("inf"), hi_open=True)]),
            *_positive(self, "model_lr", "fewshot_lr"),
            _in_range(self, "model_weight", 0.0, float("inf"), hi_open=True),
            _in_range(self, "reward_weight", 0.0, float("inf"), hi_open=True),
            _in_range(self, "decoder_weight", 0.0, float("inf"), hi_open=True),
        ])


@dataclasses.dataclass(frozen=True)
class BaselineConfig:
    """The multi-task baselines' knobs (pcgrad, gradnorm, distral); their SAC is `sac`'s."""

    pcgrad_mode: str = knob("one", "PCGrad projects against one random other task per update (the paper) or "
                                   "against all (PCGrad's paper)", choices=("one", "all"))
    gradnorm_alpha: float = knob(1.0, "GradNorm's asymmetry α")
    gradnorm_lr: float = knob(1e-6, "Adam learning rate of GradNorm's task weights")
    gradnorm_min_weight: float = knob(1e-3, "GradNorm's weights are clamped below this, then renormalised to sum "
                                            "to the number of tasks")
    gradnorm_reference: str = knob("initial", "GradNorm's loss ratio against L_i(0) or against the last update's "
                                              "(mtrl's code)", choices=("initial", "previous"))
    distral_alpha: float | None = knob(None, "Distral's α; none: the family's value (the paper's table)")
    distral_kl: str = knob("central_to_task", "π0's loss: KL(π0‖π_i) (mtrl's code) or KL(π_i‖π0) (Distral's "
                                              "paper)", choices=("central_to_task", "task_to_central"))
    distral_regularise_actor: bool = knob(False, "the task actors also minimise -α log π0 + α log π_i (mtrl: the "
                                                 "plain SAC actor loss)")
    distral_eval_policy: str = knob("task", "Distral's deterministic policy on training members: π_i or π0 "
                                            "(mtrl's)", choices=("task", "central"))
    distral_data: str = knob("own", "each task learner's batch: its own member's rows, or rows of all members "
                                    "(mtrl's shared buffer; needs update=joint)", choices=("own", "shared"))

    def __post_init__(self):
        _validate(self, "baselines.", [
            _in_range(self, "gradnorm_alpha", 0.0, float("inf"), hi_open=True), *_positive(self, "gradnorm_lr"),
            _in_range(self, "gradnorm_min_weight", 0.0, 1.0, lo_open=True),
            *([] if self.distral_alpha is None else
              [_in_range(self, "distral_alpha", 0.0, float("inf"), hi_open=True)]),
        ])


@dataclasses.dataclass(frozen=True)
class PEARLConfig:
    """PEARL (Rakelly et al., 2019) and PEARL + HiP-BMDP (the paper's Algorithm 3): the inference
    network q_φ(z | c), a product of per-transition Gaussians, and the meta-RL evaluation. Values
    are katerakelly/oyster's (configs/default.py, launch_experiment.py) unless said otherwise; its
    SAC values (widths 300x3, learning rates 3e-4, τ 0.005, batch 256) are `sac`'s and come with
    the presets (`Config.preset("cpu", algo="pearl")`, the CLI's default)."""

    latent_size: int = knob(5, "size of z (oyster's latent_size)")
    context_size: int = knob(64, "transitions per context c, drawn from the member's encoder buffer (oyster's "
                                 "embedding_batch_size)")
    context_hidden: tuple[int, ...] = knob((200, 200, 200), "hidden widths of q_φ (oyster's MlpEncoder)")
    context_lr: float = knob(3e-4, "Adam learning rate of q_φ (oyster's context_lr)")
    kl_weight: float = knob(0.1, "weight β of KL(q(z | c) ‖ N(0, I)), summed over members (oyster's kl_lambda)")
    next_obs_in_context: bool = knob(True, "a context transition is (s, a, r, s'), not (s, a, r): the members "
                                           "share their reward function, so only s' tells them apart (oyster's "
                                           "use_next_obs_in_context, whose default is false)")
    prior_episodes: int = knob(1, "per member, episodes acted with z ~ N(0, I); their transitions fill the encoder "
                                  "buffer (oyster: num_steps_prior)")
    posterior_episodes: int = knob(1, "then episodes acted with z ~ q(z | c), c from the encoder buffer; RL data "
                                      "only (oyster: num_extra_rl_steps_posterior, as many steps as the prior's)")
    alpha_phi: float | None = knob(None, "weight α_φ of the HiP-BMDP loss on q_φ (pearl_hipbmdp); none: the "
                                         "paper's 0.01, 0.001 for walker stand")
    model_hidden: int = knob(200, "hidden width of the dynamics T(s, a, z) of the HiP-BMDP loss")
    model_lr: float = knob(3e-4, "Adam learning rate of T")
    model_loss: str = knob("mse", "T's fit: per-dim MSE with σ = 1 (as hipbmdp's default) or Gaussian NLL with "
                                  "σ learned", choices=("mse", "nll"))
    adapt_steps: int = knob(100, "few-shot evaluation: transitions collected online per member, the posterior "
                                 "updated after each (the paper's 100 adaptation steps)")
    adapt_points: int = knob(5, "adaptation steps at which the adapted return is measured, evenly from 0 to "
                                "adapt_steps (the last is the few-shot return)")
    threshold: float | None = knob(None, "a return drawn in the few-shot plots; the summary gives the first "
                                         "evaluation whose held-out few-shot mean passes it")

    def __post_init__(self):
        object.__setattr__(self, "context_hidden", tuple(self.context_hidden))
        _validate(self, "pearl.", [
            _widths(self, "context_hidden"),
            *_positive_ints(self, "latent_size", "context_size", "model_hidden", "adapt_steps", "prior_episodes"),
            ("posterior_episodes", _is_int(self.posterior_episodes, 0),
             f"must be an integer >= 0, got {self.posterior_episodes!r}"),
            ("adapt_points", _is_int(self.adapt_points, 2) and self.adapt_points <= self.adapt_steps + 1,
             f"must be an integer in [2, adapt_steps + 1 = {self.adapt_steps + 1}], got {self.adapt_points!r}"),
            *_positive(self, "context_lr", "model_lr"),
            _in_range(self, "kl_weight", 0.0, float("inf"), hi_open=True),
            *([] if self.alpha_phi is None else [_in_range(self, "alpha_phi", 0.0, float("inf"), hi_open=True)]),
        ])


@dataclasses.dataclass(frozen=True)
class Config:
    """One run: `steps` loop steps, each stepping every training member once."""

    env: EnvConfig = knob(None, "the family and its wrappers", factory=EnvConfig)
    algo: str = knob("sac", "the agent", choices=ALGOS)
    steps: int = knob(20_000, "loop steps; each steps every training member once (agent steps per member)")
    seeds: int = knob(1, "independent seeds, vmapped in the same program")
    seed: int = knob(0, "the first PRNG seed")
    batch_size: int = knob(128, "samples per training member per update")
    replay_capacity: int = knob(100_000, "replay transitions kept per training member")
    warmup_steps: int = knob(1_000, "loop steps of uniform random actions before the first update")
    warmup_burst: bool = knob(False, "the original's: at loop step warmup_steps, warmup_steps updates at once")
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
