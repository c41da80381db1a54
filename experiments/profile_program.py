"""Issue 6's profile of the training program (walker_run_v1, SAC, CPU defaults, 200-step chunks):
A/B timings interleaved in one process, because this machine's speed drifts between runs.
The numbers are written up in experiments/results/README.md (Benchmark, "Profile").

    python experiments/profile_program.py [SECTION ...]     # all five by default
"""

import sys

import jax
import jax.numpy as jnp

import envs
import hipjax
from hipjax import bench, trainer
from hipjax import replay as replay_lib
from hipjax.program import Program

K, ROUNDS = 200, 4
SECTIONS = tuple(int(a) for a in sys.argv[1:]) or (1, 2, 3, 4, 5)


def interleaved(runs: dict) -> None:
    """runs: name -> (fn, state) with state = fn(state); prints min and median seconds of
    ROUNDS rounds (the bench's timers: a warm-up call each, then one call of each per round)."""
    timers = {n: bench.timer(f, s) for n, (f, s) in runs.items()}
    for n, v in bench.interleaved(timers, ROUNDS).items():
        print(f"  {n:<34} min {min(v):.3f} s  median {sorted(v)[len(v) // 2]:.3f} s", flush=True)


def chunk_runner(program: Program):
    state = program.init(jax.random.PRNGKey(0))
    chunk = program.train_chunk.lower(state).compile()
    state, _ = chunk(state)                     # the warm-up chunk: every later chunk is all updates
    return (lambda s: chunk(s)[0]), state


def main() -> None:
    cfg = bench.bench_config(hipjax.Config(), K)
    base = trainer.build(cfg)
    fam = base.family
    members = base.train_members
    algo = base.algo
    fixed = bench.random_batch(jax.random.PRNGKey(1), (len(members), cfg.batch_size), fam.obs_spec,
                               fam.action_size, members)

    if 1 in SECTIONS:
        print(f"1. the family step, {K} steps of {len(members)} members: auto-reset every step vs none")

        def sim(family):
            model, _ = family.members_model(members)
            state = jax.jit(lambda k: family.reset_members(model, k, members))(jax.random.PRNGKey(0))

            @jax.jit
            def run(carry):
                state, key = carry
                key, sub = jax.random.split(key)
                # The reset that `Family.step_members` does in its batch-wide cond, done every step.
                step = lambda s, a: family.reset_done(model, family.step_members(model, s, a, auto_reset=False))
                shape = (len(members), family.action_size)
                body = lambda s, k: (step(s, jax.random.uniform(k, shape, minval=-1, maxval=1)), None)
                return jax.lax.scan(body, state, jax.random.split(sub, K))[0], key
            return run, (state, jax.random.PRNGKey(1))

        plain = envs.make(cfg.env.name, action_repeat=fam.action_repeat, auto_reset=False)
        model, _ = plain.members_model(members)

        def sim_plain():
            state = jax.jit(lambda k: plain.reset_members(model, k, members))(jax.random.PRNGKey(0))

            @jax.jit
            def run(carry):
                state, key = carry
                key, sub = jax.random.split(key)
                body = lambda s, k: (plain.step_members(model, s, jax.random.uniform(
                    k, (len(members), plain.action_size), minval=-1, maxval=1)), None)
                return jax.lax.scan(body, state, jax.random.split(sub, K))[0], key
            return run, (state, jax.random.PRNGKey(1))

        interleaved({"reset computed every step": sim(fam), "no reset": sim_plain()})

    if 2 in SECTIONS:
        print("2. the program: replay capacity 100 000 vs 1 000 per member")
        interleaved({"capacity 100000": chunk_runner(Program(cfg, fam)),
                     "capacity 1000": chunk_runner(Program(hipjax.replace(cfg, replay_capacity=1000), fam))})

    if 3 in SECTIONS:
        print("3. the program: sampled batch, fixed batch, sampling without update")
        class FixedBatch(Program):
            def _updates(self, algo, agent, replay, acting, key, step):
                return algo.update(agent, fixed, key, step)

        class SampleOnly(Program):
            def _updates(self, algo, agent, replay, acting, key, step):
                b = replay_lib.sample(replay, key, cfg.batch_size)
                agent = jax.tree.map(lambda p: (p + 1e-9 * b.reward.mean()).astype(p.dtype), agent)
                return agent, {"critic_loss": b.obs.mean()}

        interleaved({"program": chunk_runner(Program(cfg, fam)),
                     "program, fixed batch": chunk_runner(FixedBatch(cfg, fam)),
                     "program, sampling, no update": chunk_runner(SampleOnly(cfg, fam))})

    if 4 in SECTIONS:
        print(f"4. the update alone, {K} in a scan: plain, in a size-1 seed vmap, and also in the warm-up cond")
        def update_runner(vmapped: bool, in_cond: bool):
            def one(a, k, s):
                f = lambda a: algo.update(a, fixed, k, s)[0]
                return jax.lax.cond(s >= 0, f, lambda a: a, a) if in_cond else f(a)

            @jax.jit
            def run(carry):
                agent, key = carry
                key, sub = jax.random.split(key)

                def body(a, xs):
                    k, s = xs
                    return (jax.vmap(one, in_axes=(0, 0, None))(a, k[None], s) if vmapped else one(a, k, s)), None
                agent, _ = jax.lax.scan(body, agent, (jax.random.split(sub, K), jnp.arange(K, dtype=jnp.int32)))
                return agent, key
            agent = jax.jit(algo.init)(jax.random.PRNGKey(0))
            if vmapped:
                agent = jax.tree.map(lambda x: x[None], agent)
            return run, (agent, jax.random.PRNGKey(2))

        interleaved({"update": update_runner(False, False), "update, seed vmap": update_runner(True, False),
                     "update, seed vmap + cond": update_runner(True, True)})

    if 5 in SECTIONS:
        print(f"5. the simulation and the update in one scan body, independent of each other, {K} steps: "
              "the marginal cost of a second simulation or a second update")

        w = jax.random.normal(jax.random.PRNGKey(3), (256, 256)) / 16

        def body_runner(n_sim: int, n_update: int, matmuls: int = 0):
            env = jax.jit(lambda k: fam.reset_members(base.train_model, k, members))(jax.random.PRNGKey(0))
            agent = jax.jit(algo.init)(jax.random.PRNGKey(0))

            @jax.jit
            def run(carry):
                env, agent, key, step = carry
                key, sub = jax.random.split(key)

                def body(c, k):
                    env, agent, step = c
                    k_act, k_update = jax.random.split(k)
                    action = jax.random.uniform(k_act, (len(members), fam.action_size), minval=-1, maxval=1)
                    for _ in range(n_sim):
                        env = fam.step_members(base.train_model, env, action, auto_reset=False)
                    for i in range(n_update):
                        agent = algo.update(agent, fixed, jax.random.fold_in(k_update, i), step)[0]
                    if matmuls:     # no hipjax code: a chain of [512, 256] @ [256, 256] products on the carry
                        x = fixed.obs.reshape(-1, fixed.obs.shape[-1])[:, :1] * (1.0 + 1e-6 * step) * jnp.ones((1, 256))
                        for _ in range(matmuls):
                            x = jnp.tanh(x @ w)
                        agent = jax.tree.map(lambda p: (p + 1e-9 * x.mean()).astype(p.dtype), agent)
                    return (env, agent, step + 1), None
                (env, agent, step), _ = jax.lax.scan(body, (env, agent, step), jax.random.split(sub, K))
                return env, agent, key, step
            return run, (env, agent, jax.random.PRNGKey(2), jnp.int32(0))

        interleaved({"simulation": body_runner(1, 0), "simulation x2": body_runner(2, 0),
                     "update": body_runner(0, 1), "update x2": body_runner(0, 2),
                     "simulation + update": body_runner(1, 1), "simulation x2 + update": body_runner(2, 1),
                     "simulation + update x2": body_runner(1, 2),
                     "16 matmuls": body_runner(0, 0, 16), "simulation + 16 matmuls": body_runner(1, 0, 16)})


if __name__ == "__main__":
    main()
