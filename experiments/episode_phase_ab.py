"""Does a loop step cost the same at every point of an episode, in our program and in Brax's SAC?
And does Brax's prefill, which shifts its epochs against our chunks, move the bench's ratio?

Without its prefill (hipjax.bench.peer at c4681d5, since reverted), Brax's SAC read program / Brax
0.89-0.94 at Brax's schedule in two `--quick` runs, against 1.07-1.10 with it in two others,
alternating, within 17 minutes on one machine (a Zen 5). With the prefill (min_replay_size =
members x warm-up steps), Brax's timed epochs start that many loop steps later in its episodes than
our chunks do in ours. If a loop step's cost depends on where it falls in an episode (the walker
upright or on the ground, its contacts), the pairs compare different work.

This times our program (at the config's own schedule, the paper's, not Brax's) in chunks of P loop
steps (an episode is a whole number of them) after each epoch of Brax's SAC of P loop steps, as the
bench pairs them (`peer.peer_rates`), once with Brax's prefill at `--prefill` loop steps and once
without, each for R timed epochs. Each record row gives the loop steps the two covered, the episode
phase, both seconds and their ratio; `brax_agent_steps_per_epoch` is summed over the members.

    python experiments/episode_phase_ab.py [--chunk 125] [--rounds 8] [--prefill 125] [--env walker_run_v1]

Writes DIR/episode_phase-<env>.json (default DIR: experiments/results/bench/episode_phase; the records here were
written with --out under /tmp and copied into experiments/results/bench/amd_epyc_zen5/).
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import sys
from unittest import mock

import jax

import hipjax
from hipjax import trainer
from hipjax.bench import measure, peer, timing


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--env", default="walker_run_v1")
    ap.add_argument("--chunk", type=int, default=125, help="P: loop steps of a chunk and of a Brax epoch")
    ap.add_argument("--rounds", type=int, default=8)
    ap.add_argument("--prefill", type=int, default=125, help="Brax's prefill in loop steps, in its run with one")
    ap.add_argument("--out", default=os.path.join("experiments", "results", "bench", "episode_phase"))
    args = ap.parse_args(argv)
    if args.chunk < 2 or args.rounds < 1 or args.prefill < 1:
        raise SystemExit("--chunk must be >= 2, --rounds and --prefill >= 1")
    started = datetime.datetime.now().astimezone().isoformat(timespec="seconds")
    base = hipjax.replace(hipjax.Config(), **{"env.name": args.env, "algo": "sac", "sac.encoder": "none"})
    program = trainer.build(measure.bench_config(base, args.chunk))
    episode = program.family.episode_length
    t = len(program.train_members)
    timer, compile_s = measure.program_timer(program, jax.random.PRNGKey(0), with_eval_compile=False)
    made = [0]                    # our timed chunks so far; the warm-up chunk before them covers [0, P)

    def program_call():
        made[0] += 1
        return timer()

    settings = peer.peer_settings
    runs = {}
    for prefill in (args.prefill, 0):
        first_ours = made[0] + 1              # our next chunk covers [first_ours P, (first_ours + 1) P)
        with mock.patch.object(peer, "peer_settings",
                               lambda p, n=prefill: {**settings(p), "min_replay_size": n * t}):
            rec = peer.peer_rates(program, args.rounds, beside={"program": program_call})
        rows = []
        for r, (brax_s, ours_s) in enumerate(zip(rec["seconds"], rec["beside_s"]["program"])):
            ours_start = (first_ours + r) * args.chunk
            brax_start = prefill + (r + 1) * args.chunk          # its epoch 0 holds the compile
            rows.append({"round": r, "ours_loop_steps": [ours_start, ours_start + args.chunk],
                         "brax_loop_steps": [brax_start, brax_start + args.chunk],
                         "ours_phase": (ours_start % episode) / episode, "brax_phase": (brax_start % episode) / episode,
                         "ours_s": ours_s, "brax_s": brax_s, "ours_over_brax_speed": brax_s / ours_s})
            print(f"prefill {prefill}: {json.dumps(rows[-1])}", flush=True)
        runs[str(prefill)] = {"rows": rows, "brax_agent_steps_per_epoch": rec["agent_steps_per_epoch"],
                              "median_ours_over_brax_speed": timing.median([x["ours_over_brax_speed"] for x in rows]),
                              "brax_wall_s": rec["wall_s"]}
        print(f"prefill {prefill}: median ours / Brax speed {runs[str(prefill)]['median_ours_over_brax_speed']:.3f}",
              flush=True)
    record = {"command": " ".join([os.path.basename(sys.executable), *sys.argv]), "started": started,
              "machine": timing.machine_info(), "env": args.env, "chunk": args.chunk, "episode_loop_steps": episode,
              "members": t, "compile_s": compile_s, "runs": runs}
    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, f"episode_phase-{args.env}.json")
    with open(path, "w") as f:
        json.dump(record, f, indent=1)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
