"""Bit-identical check across a refactoring: for every algorithm, a tiny program's parameters
after one training chunk, and its evaluation's outputs, hashed (SHA-256 of every leaf's bytes).

    python experiments/same_parameters.py --write experiments/results/same_parameters.json   # before
    python experiments/same_parameters.py --check experiments/results/same_parameters.json   # after

Every compile runs at XLA's backend optimisation level 0 (fast to compile; the comparison is
between programs compiled alike). --check exits 1 and names each algorithm whose hashes differ.

The hashes depend on the machine as well as the code (XLA's CPU code generation): on a machine
other than the one that wrote the file, write the reference at the old commit first (e.g. from
a `git worktree` of it), then check the new one. The committed file was written on the
project's machine on 2026-12-17, at the commit it names.
"""

from __future__ import annotations

import os

os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0").strip()

import argparse
import hashlib
import json
import subprocess
import sys

import jax
import numpy as np

import hipjax
from hipjax import trainer
from hipjax.config import ALGOS


def tiny(algo: str) -> hipjax.Config:
    """Small enough to compile in seconds, long enough that every update path runs: warm-up
    ends inside the chunk, the actor and targets step, episodes of 100 fit the 100-step unroll."""
    return hipjax.Config(
        env=hipjax.EnvConfig(name="cartpole_swingup_v0", episode_length=100), algo=algo, steps=30,
        chunk_steps=30, eval_every=30, checkpoint_every=30, warmup_steps=10, batch_size=8, replay_capacity=64,
        seeds=2, eval_episodes=1, sac=hipjax.SACConfig(hidden=(16, 16), encoder_hidden=(16,), latent_dim=8),
        hipbmdp=hipjax.HiPBMDPConfig(theta_dim=4, psi_hidden=8, model_hidden=16, fewshot_transitions=100,
                                     fewshot_steps=3))


def digest(tree) -> str:
    h = hashlib.sha256()
    for leaf in jax.tree.leaves(jax.device_get(tree)):
        leaf = np.ascontiguousarray(leaf)
        h.update(str((leaf.shape, leaf.dtype)).encode())
        h.update(leaf.tobytes())
    return h.hexdigest()


def hashes(algo: str) -> dict:
    program = trainer.build(tiny(algo))
    state = program.init(jax.random.PRNGKey(0))
    chunk, evaluate, _ = program.compiled(state)
    state, _ = chunk(state)
    return {"agent": digest(state.seeds.agent), "replay": digest(state.seeds.replay),
            "evaluation": digest(evaluate(state))}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    mode = parser.add_mutually_exclusive_group(required=True)
    mode.add_argument("--write", metavar="JSON")
    mode.add_argument("--check", metavar="JSON")
    parser.add_argument("--algos", nargs="+", default=list(ALGOS), choices=ALGOS)
    args = parser.parse_args(argv)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    now = {}
    for algo in args.algos:
        now[algo] = hashes(algo)
        print(algo, now[algo], flush=True)
    if args.write:
        with open(args.write, "w") as f:
            json.dump({"commit": commit, "jax": jax.__version__, "hashes": now}, f, indent=2)
        return 0
    with open(args.check) as f:
        saved = json.load(f)
    new = [algo for algo in now if algo not in saved["hashes"]]
    differ = [f"{algo}.{part}" for algo in now if algo not in new for part in now[algo]
              if saved["hashes"][algo][part] != now[algo][part]]
    print(f"against {args.check} (commit {saved['commit']}): "
          + ("identical" if not differ else "DIFFERENT: " + ", ".join(differ))
          + (f"; no saved hashes for {', '.join(new)} (new since)" if new else ""))
    return 1 if differ else 0


if __name__ == "__main__":
    sys.exit(main())
