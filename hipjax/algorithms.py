"""The algorithm protocol, and the one registry of algorithms by name.

An `Algorithm` is what the program and the evaluation know of an agent, pure functions over
pytrees:

    init(key) -> agent
    act(agent, obs[M, ...], member[M], key, deterministic, acting) -> action[M, A]
    update(agent, batch, key, step) -> (agent, metrics: dict of scalars)
    sample(replay, key, batch_size, acting) -> batch  what `update` reads (default: per-member
                                                      [T, B] transitions, `replay.sample`)
    init_acting(agent, member[M], key) -> acting      state carried per acting env in the train
    observe(agent, acting, transition) -> acting      state (default: none), e.g. PEARL's z and
                                                      its encoder buffer
    adapt(agent, rollouts, key) -> (policy, outputs)  what held-out members do before they are
                                                      evaluated (None: nothing), e.g. few-shot θ

`step` is the loop step (int32 scalar, shared by all seeds) that drives the periodic actor and
target steps. Metrics named `actor_*` are measured on actor steps only (zeros elsewhere); the
program averages them over those steps. `member` is the member id, the only task information an
agent gets (HiP-MDP); an agent that conditions on θ maps ids of held-out members to its
zero-shot θ itself. `policy(obs, member, key) -> action` is a deterministic evaluation policy.

A registry entry names the module whose `algorithm(config, env, train_members, **options)`
builds the agent, and a variant is a partial config of another entry's agent (nobisim is
hipbmdp with α_ψ = 0, deepmdp is hipbmdp without ψ): adding an algorithm is one agent module,
one line here and one test.
"""

from __future__ import annotations

import dataclasses
import importlib
from collections.abc import Callable
from typing import Any, NamedTuple

from hipjax import replay as replay_lib


def sample_replay(replay, key, batch_size, acting=()):
    return replay_lib.sample(replay, key, batch_size)


def no_acting_state(agent, member, key=None):
    return ()


def keep_acting_state(agent, acting, transition):
    return acting


class Algorithm(NamedTuple):
    init: Callable[..., Any]
    act: Callable[..., Any]
    update: Callable[..., Any]
    sample: Callable[..., Any] = sample_replay
    init_acting: Callable[..., Any] = no_acting_state
    observe: Callable[..., Any] = keep_acting_state
    adapt: Callable[..., Any] | None = None
    # (key, rl_batch [T, B]) -> what `update` reads, for a batch not drawn from a replay (the
    # bench's update ceiling); None: the RL batch itself.
    random_batch: Callable[..., Any] | None = None


class EnvSpec(NamedTuple):
    """What an agent is built for: the observation's shape and dtype, the action width, the
    episode length in agent steps."""
    obs_shape: tuple[int, ...]
    obs_dtype: Any
    action_size: int
    episode_length: int

    @property
    def obs_spec(self):
        import jax

        return jax.ShapeDtypeStruct(self.obs_shape, self.obs_dtype)

    @classmethod
    def of(cls, family) -> EnvSpec:
        spec = family.obs_spec
        return cls(tuple(spec.shape), spec.dtype, family.action_size, family.episode_length)


@dataclasses.dataclass(frozen=True)
class Entry:
    module: str                                   # its `algorithm(config, env, train_members, **options)`
    config: dict = dataclasses.field(default_factory=dict)   # a variant's partial config (dotted names)
    options: dict = dataclasses.field(default_factory=dict)  # keyword arguments of the builder
    joint_only: bool = False      # combines per-task gradients of one task-stratified batch
    latent_model: bool = False    # learns T(z, a) on the encoder φ's latents
    state_only: bool = False      # reads state observations only
    sections: tuple[str, ...] = ()  # the config sections it reads beyond env, sac and the run's
    # Its own published defaults, set by the presets (`Config.preset`, so the CLI's defaults) and
    # still overridable, unlike `config`'s fixed values.
    defaults: dict = dataclasses.field(default_factory=dict)
    paper_defaults: dict = dataclasses.field(default_factory=dict)   # the paper preset's, on top


# PEARL's SAC (katerakelly/oyster: configs/default.py, launch_experiment.py): three hidden layers
# of net_size 300, policy_lr = qf_lr = 3e-4, soft_target_tau 0.005, batch_size 256, every network
# stepped on every update; its fixed entropy weight 1 at reward_scale 5 is an α of 0.2, here the
# learned temperature's start.
PEARL_DEFAULTS = {"sac.hidden": (300, 300, 300), "sac.actor_lr": 3e-4, "sac.critic_lr": 3e-4,
                  "sac.critic_tau": 0.005, "sac.actor_update_period": 1, "sac.target_update_period": 1,
                  "sac.init_temperature": 0.2, "batch_size": 256}
PEARL_PAPER = {"replay_capacity": 1_000_000}   # oyster's replay_buffer_size, per task


REGISTRY = {
    "sac": Entry("hipjax.agents.sac"),
    "hipbmdp": Entry("hipjax.agents.hipbmdp", latent_model=True, sections=("hipbmdp",)),
    "hipbmdp_nobisim": Entry("hipjax.agents.hipbmdp", {"hipbmdp.alpha_psi": 0.0}, latent_model=True,
                             sections=("hipbmdp",)),
    "deepmdp": Entry("hipjax.agents.hipbmdp", {"hipbmdp.task_encoder": False}, latent_model=True,
                     sections=("hipbmdp",)),
    "pcgrad": Entry("hipjax.agents.baselines", options={"combiner": "pcgrad"}, joint_only=True,
                    sections=("baselines",)),
    "gradnorm": Entry("hipjax.agents.baselines", options={"combiner": "gradnorm"}, joint_only=True,
                      sections=("baselines",)),
    "distral": Entry("hipjax.agents.distral", sections=("baselines",)),
    "pearl": Entry("hipjax.agents.pearl", {"pearl.alpha_phi": 0.0, "sac.encoder": "none"}, joint_only=True,
                   state_only=True, sections=("pearl",), defaults=PEARL_DEFAULTS,
                   paper_defaults=PEARL_PAPER),
    "pearl_hipbmdp": Entry("hipjax.agents.pearl", {"sac.encoder": "none"}, joint_only=True, state_only=True,
                           sections=("pearl",), defaults=PEARL_DEFAULTS, paper_defaults=PEARL_PAPER),
}
ALGOS = tuple(REGISTRY)


def resolved(config):
    """`config` with its algorithm's variant applied (hipbmdp_nobisim: α_ψ = 0, ...)."""
    from hipjax import config as config_lib

    return config_lib.replace(config, **REGISTRY[config.algo].config)


def make(config, env: EnvSpec, train_members: tuple[int, ...]) -> Algorithm:
    entry = REGISTRY[config.algo]
    module = importlib.import_module(entry.module)
    return module.algorithm(resolved(config), env, tuple(train_members), **entry.options)
