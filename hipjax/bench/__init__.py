"""`python -m hipjax bench`: where a training run's time goes, measured in one process.

    python -m hipjax bench --env walker_run_v1 --algo sac [--steps N] [--quick] [--no_peer]

K = the loop steps of one measurement (`--steps`, default 500; `--quick` 250); the
program is built with chunk_steps = K, one seed (the `seeds` rows cover 1, 2, 4, 8 seeds) and
a warm-up of at most K/2 loop steps, so every chunk after the first is all updates. The rows
that train n > 1 runs at once (seeds, sweep, devices) time chunks of K / 2n loop steps instead. Every
timed call comes after a warm-up call (compile excluded); all samples are kept in the JSON.

This machine's speed drifts by tens of percent over minutes, so each ratio is taken between
calls made next to each other: the simulation, update and program rows are timed in
interleaved rounds (one call of each per round). With the peer, its training epochs are the
rounds: after each, Brax's progress callback (which its own epoch clock excludes) makes the
round's calls, our programs first, so each pairs with the epoch right before it. A ratio row
reports the median over rounds (or epoch pairs) of the per-round ratio; a rate row reports its
best call.

- simulation ceiling: the batched family step of the training members alone, random actions,
  K / 2 steps in one jitted `lax.scan` (K where K / 2 is not a whole number of the actor/target
  schedule's periods; `suite.ceiling_steps`).
- update ceiling: `program.algo.update` alone, on a fixed random batch of the shape the
  program passes ([T, B] for update="joint", [1, B] for "per_task"), K / 2 * updates-per-loop-step
  updates in one scan (the same loop steps as the simulation ceiling).
- matmul ceiling: float32 GFLOP/s of jitted [N, in] @ [in, out] matmuls for every Dense kernel
  shape of the agent (N = the update's rows), combined weighted by each shape's FLOPs; the
  update's FLOPs from XLA's cost analysis (of compiles made only to be counted, at LLVM level 0,
  which acts after the optimised HLO that it reads), and achieved update GFLOP/s over that ceiling.
- program: `program.train_chunk` (compiled ahead of time), loop steps * T / s and updates/s.
- efficiency: (simulation seconds + update seconds) / program seconds for the same work (the
  ceilings' seconds scaled to K loop steps), per round.
- peer: Brax's SAC on the same family (Playground's domain-randomisation wrapper holding our
  stacked training-member model), same envs, batch rows, updates per env step, widths, action
  repeat and episode length; program/peer per pair of a Brax epoch and the chunk right after it.
- program, peer schedule (SAC): the program with actor, temperature and target stepped on every
  update, as Brax's SAC does, instead of the paper's every second loop step: the same FLOPs as
  the peer, so program/peer is reported both ways. A config already at that schedule is timed
  once: the row is the program row's own chunk (`same_program`).
- compile: chunk and evaluation compile seconds (`Program.compiled`; no evaluation under --quick).
- seeds n: total env-steps/s of the chunk with n seeds vmapped, and seconds per seed per K loop
  steps. Each row of n > 1 times chunks of K / 2n loop steps, scaled to K, so every call costs
  about half a 1-seed chunk; the sweep row is scaled alike. These rows are timed in the same
  rounds, after the other calls, in the last min(repeats, 3) of them; the 1-seed row is the
  program row's calls of those rounds. A seeds row starts from n states of the 1-seed program's
  init, compiled already (`suite.runs_init`), not from a compile of its own. The devices rows
  (2 runs) time chunks of K / 4 too, in a subprocess whose 1-device program is the seeds 2 row's
  compiled chunk, loaded when it lowers to the same program, and report their ratio unscaled.

Other row sets, each instead of these: `--render` (hipjax.bench.render), `--conv`
(hipjax.bench.conv), `--precision` (hipjax.bench.precision: products, update and program in
float32 and bf16 at widths 256 and 1024, at the original's schedule).

No assertion on speed anywhere: targets are printed as PASS/MISS.
"""

from __future__ import annotations

from hipjax.bench.measure import _flops, bench_config, random_batch, update_batch_shape, updates_per_loop_step
from hipjax.bench.peer import _brax_device_put_replicated, peer_rates
from hipjax.bench.report import markdown, text_table, write
from hipjax.bench.suite import DEFAULT_OUT, run
from hipjax.bench.timing import interleaved, timer

__all__ = ["DEFAULT_OUT", "_brax_device_put_replicated", "_flops", "bench_config", "interleaved", "markdown",
           "peer_rates", "random_batch", "run", "text_table", "timer", "update_batch_shape",
           "updates_per_loop_step", "write"]
