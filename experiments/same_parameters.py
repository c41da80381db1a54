"""Whether two checkouts train the same algorithm: a tiny cartpole program (2 seeds, warm-up 6,
two 20-step chunks), its actor and critic parameters pickled, then compared.

    (cd OLD_CHECKOUT && python /path/to/experiments/same_parameters.py run sac /tmp/old.pkl)
    python experiments/same_parameters.py run sac /tmp/new.pkl
    python experiments/same_parameters.py compare /tmp/old.pkl /tmp/new.pkl   # max |difference|

Run from each checkout's root (it imports that checkout's hipjax). Used for the refactors of
issue 6 (experiments/results/README.md, Benchmark, profile item 1)."""

import pickle
import sys

import jax
import numpy as np


def run(algo: str, out: str) -> None:
    import hipjax
    from hipjax import trainer

    cfg = hipjax.Config(algo=algo, env=hipjax.EnvConfig(name="cartpole_swingup_v0", episode_length=25),
                        batch_size=8, replay_capacity=64, warmup_steps=6, eval_episodes=1, chunk_steps=20,
                        steps=40, seeds=2, sac=hipjax.SACConfig(hidden=(16, 16)))
    program = trainer.build(cfg)
    state = program.init(jax.random.PRNGKey(0))
    for _ in range(2):
        state, _ = program.train_chunk(state)
    agent = state.seeds.agent
    sac_like = agent.tasks if hasattr(agent, "tasks") else getattr(agent, "sac", agent)
    with open(out, "wb") as f:
        pickle.dump(jax.device_get({"actor": sac_like.actor_params, "critic": sac_like.critic_params}), f)


def compare(a: str, b: str) -> None:
    with open(a, "rb") as fa, open(b, "rb") as fb:
        x, y = pickle.load(fa), pickle.load(fb)
    print(max(jax.tree.leaves(jax.tree.map(lambda p, q: float(np.max(np.abs(p - q))), x, y))))


if __name__ == "__main__":
    {"run": run, "compare": compare}[sys.argv[1]](*sys.argv[2:])
