"""Issue 16, item 4: what stepping a batched physics model costs the family's simulation.

A family's members differ in one parameter, so the fields that differ (and those MuJoCo derives
from them) are stacked over the members' axis and vmapped (`envs.family.stack_models`), while
Brax's SAC steps one model for all its envs. This times K family steps of the training members
with the batched model against the same step with one member's model shared by all of them
(vmap in_axes None over the model), in interleaved rounds, from the same reset state and with the
same random actions: the work is the same but for the batching.

    python experiments/batched_model_probe.py [--env walker_run_v1] [--rounds 8] [--steps 200] [--out DIR]

Writes DIR/batched_model-<env>.{md,json} (default DIR: experiments/results/bench).
"""

from __future__ import annotations

import argparse
import os
import sys

import jax

import hipjax
from hipjax import trainer
from hipjax.bench import measure, timing


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--env", default="walker_run_v1")
    ap.add_argument("--rounds", type=int, default=8)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--out", default=os.path.join("experiments", "results", "bench"))
    args = ap.parse_args()
    program = trainer.build(hipjax.replace(hipjax.Config(), **{"env.name": args.env, "devices": 1}))
    fam, model, members = program.family, program.train_model, program.train_members
    key = jax.random.PRNGKey(0)
    state = jax.jit(lambda k: fam.reset_members(model, k, members, derived=False))(key)
    shared = fam.member_model(members[0])
    one_model = jax.vmap(fam._step_one_traced, in_axes=(None, 0, 0))

    def scan_of(step):
        @jax.jit
        def run(carry):
            s, k = carry
            k, sub = jax.random.split(k)

            def body(s, k_step):
                action = jax.random.uniform(k_step, (len(members), fam.action_size), minval=-1.0, maxval=1.0)
                return step(s, action), None
            s, _ = jax.lax.scan(body, s, jax.random.split(sub, args.steps))
            return s, k
        return measure.timer(run, (state, key))

    timers = {"batched model": scan_of(lambda s, a: fam.step_members(model, s, a, auto_reset=False)),
              f"member {members[0]}'s model, shared": scan_of(lambda s, a: one_model(shared, s, a))}
    samples = timing.interleaved(timers, args.rounds)
    ms = {n: [1e3 * x / args.steps for x in v] for n, v in samples.items()}
    names = list(ms)
    command = "python " + " ".join(sys.argv)
    lines = [f"# The family step with a batched model and with one shared model ({args.env})", "",
             f"`{command}` at commit {timing._commit()}, {timing.machine_info()['cpu']}, cpu family/model "
             f"{timing.machine_info().get('cpu_family_model', '')}. K = {args.steps} steps of the training members "
             f"{tuple(members)} per call, random actions, {args.rounds} interleaved rounds. Fields stacked over the "
             f"members: {', '.join(fam.differing_fields)}.", "",
             "| model | ms per step, median (min-max) |", "|---|---|"]
    lines += [f"| {n} | {timing.spread(v)} |" for n, v in ms.items()]
    lines += [""] + timing.ratio_table({f"{names[0]} / {names[1]}": [a / b for a, b in zip(ms[names[0]],
                                                                                         ms[names[1]])]}, "rounds")
    text = "\n".join(lines) + "\n"
    print(text)
    timing.write_record(os.path.join(args.out, f"batched_model-{args.env}"), text,
                        {"command": command, "commit": timing._commit(), "machine": timing.machine_info(),
                         "members": list(members), "differing_fields": list(fam.differing_fields), "K": args.steps,
                         "rounds": args.rounds, "ms_per_step": ms})


if __name__ == "__main__":
    main()
