"""Algorithms by name: each is (init, act, update) over pure pytrees.

    init(key) -> agent
    act(agent, obs[..., O], member[...], key, deterministic) -> action[..., A]
    update(agent, batch: Transition[T, B, ...], key, step) -> (agent, metrics: dict of scalars)

`step` is the loop step (int32 scalar, shared by all seeds) that drives the periodic actor and
target steps. Metrics named `actor_*` are measured on actor steps only (zeros elsewhere); the
program averages them over those steps.

`member` is the member id, the only task information an agent gets (HiP-MDP); an agent that
conditions on θ maps ids of held-out members to its zero-shot θ itself.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple


class Algorithm(NamedTuple):
    name: str
    init: Callable[..., Any]
    act: Callable[..., Any]
    update: Callable[..., Any]
    parts: Any = None   # the model parts (φ, ψ, T, R) of agents that have them, for evaluations


def make(config, obs_size: int, action_size: int, train_members: tuple[int, ...]) -> Algorithm:
    name = config.algo
    if name == "sac":
        from hipjax.agents import sac

        cfg = config.sac
        return Algorithm(
            name=name,
            init=lambda key: sac.init(key, obs_size, action_size, cfg),
            act=lambda agent, obs, member, key, deterministic: sac.act(agent, cfg, obs, key, deterministic),
            update=lambda agent, batch, key, step: sac.update(agent, cfg, batch, key, step),
        )
    if name in ("hipbmdp", "hipbmdp_nobisim", "deepmdp"):
        from hipjax.agents import hipbmdp

        return hipbmdp.algorithm(config, obs_size, action_size, train_members)
    if name in ("pcgrad", "gradnorm"):
        from hipjax.agents import baselines

        return baselines.algorithm(config, obs_size, action_size, train_members)
    if name == "distral":
        from hipjax.agents import distral

        return distral.algorithm(config, obs_size, action_size, train_members)
    raise ValueError(f"unknown algorithm {name!r}")
