"""Does XLA's CPU runtime run two independent parts of one program at once? (issue 16, item 5)

The four training members' env steps, K per call in a jitted scan, three ways, timed in interleaved
rounds: one vmap over the four (the program's way); two halves of two members, each in a scan of its
own, independent of each other; and one scan whose body steps the two halves apart. If XLA ran
independent parts side by side on the two cores, the halves would be faster.

    python experiments/simulation_halves_probe.py [ENV] [K] [ROUNDS] > RECORD.txt
"""
import statistics
import sys

import jax
import jax.numpy as jnp
import numpy as np

import hipjax
from hipjax import trainer
from hipjax.bench.timing import _commit, interleaved, machine_info, timer

env = sys.argv[1] if len(sys.argv) > 1 else "walker_walk_v0"
K = int(sys.argv[2]) if len(sys.argv) > 2 else 50
rounds = int(sys.argv[3]) if len(sys.argv) > 3 else 7
cfg = hipjax.replace(hipjax.Config(), **{"env.name": env, "algo": "sac", "sac.encoder": "none"})
program = trainer.build(cfg)
fam, model, members = program.family, program.train_model, program.train_members
axes = fam.model_axes
t = len(members)
take = lambda idx: jax.tree.map(lambda leaf, ax: leaf if ax is None else leaf[np.asarray(idx)], model, axes,
                                is_leaf=lambda x: x is None)
state = jax.jit(lambda kk: fam.reset_members(model, kk, members, derived=False))(jax.random.PRNGKey(1))
halves = [list(range(0, t // 2)), list(range(t // 2, t))]
models = [take(h) for h in halves]

def split_state(s, h):
    return jax.tree.map(lambda x: x[np.asarray(h)], s)

def actions(k):
    return jax.random.uniform(k, (t, fam.action_size), minval=-1.0, maxval=1.0)

@jax.jit
def whole(carry):
    s, key = carry
    key, sub = jax.random.split(key)
    def body(s, k):
        return fam.step_members(model, s, actions(k), auto_reset=False), None
    s, _ = jax.lax.scan(body, s, jax.random.split(sub, K))
    return s, key

@jax.jit
def two_halves(carry):
    s, key = carry
    key, sub = jax.random.split(key)
    ks = jax.random.split(sub, K)
    acts = jax.vmap(actions)(ks)       # [K, t, A]
    outs = []
    for h, m in zip(halves, models):
        def body(sh, a, m=m):
            return fam.step_members(m, sh, a, auto_reset=False), None
        sh, _ = jax.lax.scan(body, split_state(s, h), acts[:, np.asarray(h)])
        outs.append(sh)
    s = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), *outs)
    return s, key

@jax.jit
def one_scan_halves(carry):
    """One scan, each body steps the two halves separately (independent in the body)."""
    s, key = carry
    key, sub = jax.random.split(key)
    def body(s, k):
        a = actions(k)
        parts = [fam.step_members(m, split_state(s, h), a[np.asarray(h)], auto_reset=False)
                 for h, m in zip(halves, models)]
        return jax.tree.map(lambda x, y: jnp.concatenate([x, y]), *parts), None
    s, _ = jax.lax.scan(body, s, jax.random.split(sub, K))
    return s, key

timers = {n: timer(f, (state, jax.random.PRNGKey(2))) for n, f in
          [("whole", whole), ("two scans", two_halves), ("one scan, halves", one_scan_halves)]}
samples = interleaved(timers, rounds)
print(f"# python {' '.join(sys.argv)}\n# commit {_commit()}; {machine_info()['cpu']}; {env}, K = {K}, {rounds} rounds")
for n, s in samples.items():
    r = [a / b for a, b in zip(samples["whole"], s)]
    print(f"{n:20s} median {statistics.median(s)*1e3/K:.3f} ms/loop step  whole/this per round "
          f"{' '.join(f'{x:.2f}' for x in r)}  median {statistics.median(r):.2f}")
