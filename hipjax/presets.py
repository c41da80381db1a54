"""The presets: "cpu", the small defaults, and "paper", the original's values.

"paper" is what the paper ran (shared/REFERENCE.md), on state
observations: 1M loop steps, 10 seeds, 1 500 warm-up steps, evaluation every 10k on 10
episodes, dm_control's physics, actor and critic 1024×2, one shared buffer of 1e6 split
over the training members, Algorithm 1's per-member updates of 128. The learning rates,
τs, periods, temperature and α_ψ / Distral α per family are the defaults already.
PCGrad and GradNorm combine per-member gradients of one stratified batch, so they run
update="joint" with as many gradient steps per loop step as the per-member methods take
(one per training member) on as many samples each (128 = members × batch_size).

Both presets then apply the algorithm's own published defaults (`algorithms.Entry.defaults`):
PEARL's SAC for pearl and pearl_hipbmdp, one update of 256 per member per loop step.
"""

from __future__ import annotations

from hipjax.algorithms import REGISTRY
from hipjax.config import JOINT_ONLY_ALGOS, Config, ConfigError, EnvConfig, SACConfig, replace

# The original's one shared replay buffer and its batch (shared/REFERENCE.md).
PAPER_REPLAY = 1_000_000
PAPER_BATCH = 128
PRESETS = ("cpu", "paper")


def preset(name: str, **overrides) -> Config:
    """The preset `name` with `overrides` (dotted names) applied."""
    algo = overrides.get("algo", "sac")
    own = REGISTRY[algo].defaults if algo in REGISTRY else {}
    if name == "cpu":
        return replace(Config(), **{**own, **overrides})
    if name == "paper":
        import envs

        env = overrides.get("env")
        env_name = env.name if isinstance(env, EnvConfig) else env if isinstance(env, str) else \
            overrides.get("env.name", EnvConfig().name)
        members = overrides.get("env.train_members", env.train_members if isinstance(env, EnvConfig) else None)
        num_train = len(members) if members is not None else len(envs.families.get(env_name).split["train"])
        batch = PAPER_BATCH
        schedule = dict(update="per_task", batch_size=batch, updates_per_step=1)
        if algo in JOINT_ONLY_ALGOS:
            schedule = dict(update="joint", batch_size=max(1, batch // num_train), updates_per_step=num_train)
            if "batch_size" in own:    # an algorithm of its own batch: one update per loop step
                schedule = dict(update="joint", updates_per_step=1)
        # An EnvConfig given whole is taken as it is; otherwise dm_control's physics.
        env = env if isinstance(env, EnvConfig) else EnvConfig(name=env_name, fidelity="dmc", image_size=84)
        base = Config(env=env, steps=1_000_000, seeds=10,
                      replay_capacity=PAPER_REPLAY // num_train, warmup_steps=1_500, eval_every=10_000,
                      eval_episodes=10, checkpoint_every=10_000, **schedule,
                      sac=SACConfig(hidden=(1024, 1024), encoder_hidden=(1024,)))
        own = {**own, **REGISTRY[algo].paper_defaults} if algo in REGISTRY else own
        return replace(base, **{**own, **{k: v for k, v in overrides.items() if k not in ("env", "env.name")}})
    raise ConfigError(f"unknown preset {name!r}; presets: {', '.join(PRESETS)}")
