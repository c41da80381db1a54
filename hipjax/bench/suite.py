"""`run`: every row of the bench in one process, and the targets."""

from __future__ import annotations

import dataclasses
import datetime
import itertools
import os
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from hipjax import config as config_lib
from hipjax.bench import scale
from hipjax.bench.measure import (
    bench_config,
    compile_chunk,
    matmul_ceiling,
    program_rates,
    program_timer,
    schedule_period,
    simulation_timer,
    steps_or_default,
    update_timer,
    updates_per_loop_step,
)
from hipjax.bench.peer import peer_rates
from hipjax.bench.precision import ORIGINAL_SCHEDULE
from hipjax.bench.report import _command, _fmt, _row, _span, _target, text_table, write
from hipjax.bench.timing import in_last_rounds, interleaved, machine_info, median, timed
from hipjax.config import Config, ConfigError
from hipjax.program import Program, TrainState

SEED_COUNTS = (1, 2, 4, 8)
QUICK_SEED_COUNTS = (1, 2)
# The bench's K unless --steps: in one hour's 8 alternating rounds, K = 500's efficiency spread no
# wider than K = 1000's (IQR 0.16 against 0.30 of the median, experiments/round_length_ab.py), and
# the full bench took 26-28 minutes in slow hours against 39 at K = 1000 (experiments/results/
# README.md, Speed sections 27 and 28).
FULL_STEPS = 500
QUICK_STEPS = 250          # --quick's K unless --steps is given: half the full rounds' time
SEED_ROUNDS = 3            # the last rounds (of `repeats`) that time the rows of several runs
DEFAULT_OUT = os.path.join("experiments", "results", "bench")
# Forced host devices are threads of one process on the same cores: no hardware is added.
DEVICES_NOTE = ("host devices share this machine's {cores} cores, so the ratio says how well two device programs "
                "use them against one program's own threads, not what more hardware would give")
# Issue 16's: efficiency >= 0.9 as the median of rounds, >= 1.2x Brax; the compile is this project's.
TARGETS = {"efficiency": 0.9, "peer_ratio": 1.2, "compile_chunk_s": 60.0}
PEER_SCHEDULE = {"sac.actor_update_period": 1, "sac.target_update_period": 1, "sac.update_order": "parallel"}
# The schedules that the speed experiments set side by side (experiments/pipeline_ab.py and others):
# the original's on walker_walk_v0 (the side-by-side), Brax's and the paper's on walker_run_v1.
EXPERIMENT_SCHEDULES = {"original": {"env.name": "walker_walk_v0", **ORIGINAL_SCHEDULE},
                        "peer": {"env.name": "walker_run_v1", "algo": "sac", **PEER_SCHEDULE},
                        "paper": {"env.name": "walker_run_v1", "algo": "sac"}}


def peer_schedule_changes(cfg: Config) -> dict:
    """The fields (dotted names) that put `cfg` at Brax's SAC schedule, with their values there."""
    return {name: v for name, v in PEER_SCHEDULE.items() if config_lib.get(cfg, name) != v}


def peer_schedule_program(program: Program) -> Program | None:
    """The program of the peer-schedule row on the same family: None for an algorithm other than
    SAC (Brax's peer is SAC) and for a config already at Brax's schedule, whose row is its own."""
    changes = peer_schedule_changes(program.config)
    if program.config.algo != "sac" or not changes:
        return None
    return Program(config_lib.replace(program.config, **changes), program.family)


def _schedule_text(cfg: Config) -> str:
    s = cfg.sac
    return (f"actor every {s.actor_update_period} and target every {s.target_update_period} loop step(s), "
            f"{s.update_order}")


def bench_steps(steps: int | None, quick: bool) -> int:
    """K: `--steps`, else --quick's or the full bench's default."""
    return steps_or_default(steps, QUICK_STEPS if quick else FULL_STEPS)


def round_efficiency(simulation_s: float, update_s: float, program_s: float, k: int, kc: int) -> float:
    """One round's efficiency: the ceilings' seconds for kc loop steps, scaled to the program's K,
    over the program's seconds."""
    return (simulation_s + update_s) * (k / kc) / program_s


def ceiling_steps(k: int, period: int) -> int:
    """The loop steps of a ceiling call: K / 2, scaled back to K in the efficiency (~1 minute of
    the full bench; per step, K / 2 cost what K did to within the rounds' noise, medians 1.03 and
    1.01, experiments/ceiling_length_ab.py), or K where K / 2 would not be a whole number of the
    actor/target schedule's `period`s, so that each step of the period comes as often as in the
    program's chunk."""
    return k // 2 if k % 2 == 0 and (k // 2) % period == 0 else k


def runs_steps(k: int, runs: int) -> int:
    """The chunk of a row that trains `runs` > 1 runs at once: K / (2 runs) loop steps, and at
    least 2 (or K), so that its warm-up (at most half a chunk, `bench_config`) ends inside its
    first. One run is the program row's own chunk of K."""
    return k if runs == 1 else max(min(k, 2), k // (2 * runs))


def runs_config(cfg: Config, runs: int) -> Config:
    """The bench config of a row that trains `runs` runs at once (its seeds or sweep set apart)."""
    return bench_config(cfg, runs_steps(cfg.chunk_steps, runs))


def seeds_program(program: Program, n: int) -> Program:
    """The program of the seeds n row, on the bench program's family."""
    return Program(dataclasses.replace(runs_config(program.config, n), seeds=n), program.family)


@jax.jit
def _stack_runs(parts: list[TrainState]) -> TrainState:
    seeds = jax.tree.map(lambda *xs: jnp.concatenate(xs), *[p.seeds for p in parts])
    return TrainState(step=parts[0].step, seeds=seeds)


def _avals(tree) -> tuple:
    leaves, treedef = jax.tree.flatten(tree)
    return treedef, [(x.shape, x.dtype, getattr(x, "weak_type", False)) for x in leaves]


def runs_init(one_run: Program, runs: Program, key) -> TrainState:
    """An init state of `runs`, the seeds row of n > 1 seeds of the 1-seed bench program `one_run`
    (`seeds_program(one_run, n)`), made by one_run's init, compiled already: run s is
    one_run.init(key s of split(key, n)). The n-seed program's own init would be a compile of its
    own (17.9 s of a --quick run on a Zen 1, experiments/bench_census.py). The runs start from
    other keys than runs.init(key)'s, by the same function: the init reads none of the fields that
    the rows change (chunk_steps, steps, warmup_steps, seeds, eval and checkpoint periods;
    tests/test_bench.py), and the shapes and dtypes are checked against runs.init's (a trace)."""
    n = runs.config.seeds
    if one_run.mesh is not None or runs.mesh is not None:
        raise ValueError("runs_init: the bench's seeds rows run on one device; got a program over a mesh")
    expected = seeds_program(one_run, n).config if one_run.runs == 1 and n > 1 else None
    if expected is None or runs.config != expected or runs.family is not one_run.family:
        differs = config_lib.differences(expected, runs.config) if expected is not None else {}
        raise ValueError(f"runs_init: `runs` must be seeds_program(one_run, n) for a 1-run one_run and n > 1 "
                         f"seeds, on the same family; got runs {one_run.runs} and {runs.runs}"
                         + (f", config differences {differs}" if differs else ""))
    state = _stack_runs([one_run.init(k) for k in jax.random.split(key, n)])
    if _avals(state) != _avals(runs.abstract_init(key)):
        raise ValueError(f"runs_init: the {n}-seed program's init state has other shapes or dtypes than "
                         f"{n} of the 1-seed program's")
    return state


def per_k(rates: dict, samples: list[float], k: int) -> dict:
    """A row's rates with its seconds per run, best and median, scaled from its own chunk to K
    loop steps."""
    scale = k / (rates["runs"] * rates["loop_steps"])
    return {**rates, "seconds_per_seed": min(samples) * scale, "seconds_per_seed_median": median(samples) * scale}


def run(config: Config, *, steps: int | None = None, quick: bool = False, peer: bool = True,
        repeats: int | None = None, out_dir: str | None = DEFAULT_OUT, command: str | None = None,
        program: Program | None = None, seed_counts: tuple[int, ...] | None = None,
        sweep_row: bool | None = None, log: Callable[[str], None] | None = print) -> dict:
    """Runs every row in this process and returns the record (also written under `out_dir`
    as <env>-<algo>.json/.md unless out_dir is None). `program` may be a Program built with
    `bench_config(config, bench_steps(steps, quick))` to reuse its family.
    `quick` is 2 rounds at K = QUICK_STEPS (unless `steps`), seeds rows 1 and 2, no sweep or
    devices rows, and no evaluation compile; `sweep_row` overrides whether the sweep row runs."""
    from hipjax import trainer

    cfg = bench_config(config, bench_steps(steps, quick))
    sweep_row = (not quick) if sweep_row is None else sweep_row
    repeats = int(repeats or (2 if quick else 5))
    if repeats < 1:
        raise ConfigError(f"--repeats must be >= 1, got {repeats}")
    seed_counts = tuple(seed_counts or (QUICK_SEED_COUNTS if quick else SEED_COUNTS))
    if 1 not in seed_counts or any(n < 1 for n in seed_counts):
        raise ValueError(f"seed_counts must hold 1 (the program row) and counts >= 1, got {seed_counts}")
    seed_counts = tuple(sorted(set(seed_counts)))
    say = log or (lambda _msg: None)
    phases: dict[str, float] = {}
    clock = [time.perf_counter()]

    def phase(name):
        now = time.perf_counter()
        phases[name] = now - clock[0]
        clock[0] = now

    if program is None:
        program = trainer.build(cfg)
        phase("build")
    elif program.config != cfg:
        raise ValueError("bench: `program` was built from another config; build it from "
                         "bench_config(config, bench_steps(steps, quick))")
    fam = program.family
    k, t = cfg.chunk_steps, len(program.train_members)
    kc = ceiling_steps(k, schedule_period(cfg))
    u = updates_per_loop_step(cfg, t)
    key = jax.random.PRNGKey(cfg.seed)
    k_sim, k_upd, k_mm, k_prog, k_seeds = jax.random.split(key, 5)
    record: dict = {
        "env": cfg.env.name, "algo": cfg.algo, "command": command or _command(),
        "date": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
        "machine": machine_info(), "loop_steps": k, "members": t, "updates_per_loop_step": u,
        "repeats": repeats, "quick": quick,
        "statistic": "rates: best of repeats (min time); ratios: median of per-round (per epoch pair) ratios",
        "config": cfg.to_dict(),
    }

    say(f"bench: {cfg.algo} on {cfg.env.name}, K={k} loop steps x {t} members, {u} update(s) per loop "
        f"step, {repeats} interleaved rounds")
    with_eval_compile = not quick
    say("  compiling the simulation, the update and the program (chunk"
        + (" and evaluation" if with_eval_compile else "") + ") ...")
    # One init serves three rows: the simulation starts from its run 0's members (their reset is
    # compiled once), and the peer-schedule program from a copy of it (its init is the same
    # function of the same key: the schedule is not in the state). Both in one jit: eagerly, leaf
    # by leaf, they compiled 186 tiny programs (2.8 s against 0.4 s, walker_run_v1). The copy is
    # an op of its own, so its buffers are new: the program's chunk donates `init`.
    init = program.init(k_prog)
    schedule_program, peer_changes = peer_schedule_program(program), peer_schedule_changes(cfg)
    copy = schedule_program is not None
    sim_start, schedule_init = jax.jit(lambda s: (jax.tree.map(lambda x: x[0], s.seeds.env),
                                                  jax.tree.map(jnp.copy, s) if copy else None))(init)
    timers = {"simulation": simulation_timer(program, kc, k_sim, state=sim_start)}
    phase("compile_simulation")
    timers["update"], upd_info = update_timer(program, kc * u, k_upd)
    phase("compile_update")
    timers["program"], compile_times = program_timer(program, k_prog, with_eval_compile=with_eval_compile,
                                                     state=init)
    phase("compile_program")
    # Brax's SAC steps its actor, temperature and target on every update, all three from the
    # parameters before the update; the paper's schedule (ours by default) every second loop
    # step, the actor after the critic. The same program at Brax's schedule and order is Brax's
    # algorithm, equal in the FLOPs too, so the peer ratio is reported both ways.
    # A config already at the peer's schedule is its own peer-schedule row: no second compile.
    if schedule_program is not None:
        timers["program, peer schedule"], _ = program_timer(schedule_program, k_prog, with_eval_compile=False,
                                                            state=schedule_init)
        phase("compile_peer_schedule")
    del init, schedule_init, sim_start

    shape = upd_info.pop("kernel_shapes")
    say("  matmul ceiling ...")
    rows_n = int(np.prod(upd_info["batch_shape"]))
    mm = matmul_ceiling(shape, rows_n, repeats, k_mm, cfg.sac.precision)
    phase("matmul_ceiling")

    # The seeds rows: n > 1 runs time a chunk of K / (2n) loop steps, so that every call costs
    # about half a 1-seed chunk (at K each, the rows took 17.5 of the full bench's 38 minutes; at
    # K / n, 12 of 45 on a Zen 1). The per-call cost that the scaling back to K leaves in is ~0.3%
    # of a K / 8 chunk (experiments/seeds_chunk_length_ab.py), so ~0.6% of the 8 seeds' K / 16.
    # The 1-seed row is the program row's own calls.
    seed_repeats = min(repeats, SEED_ROUNDS)
    record["seed_rounds"] = seed_repeats
    row_name = lambda n: "sweep" if n == "sweep" else f"seeds {n}"
    seed_programs, seed_compile, seed_timers = {1: program}, {1: {}}, {}
    with_devices = not quick
    devices_chunk = None                # the seeds 2 row's chunk, loaded by the devices rows' 1 device
    for n in seed_counts:
        if n > 1:
            say(f"  compiling the chunk of {n} seeds ({runs_steps(k, n)} loop steps) ...")
            seed_programs[n] = seeds_program(program, n)
            state = runs_init(program, seed_programs[n], k_seeds)
            lowered, chunk, seconds = compile_chunk(seed_programs[n], state)
            if n == 2 and with_devices:
                try:
                    devices_chunk = scale.SharedChunk.of(lowered, chunk)
                except Exception as e:     # not serialisable here: the devices subprocess compiles its own
                    say(f"  (the devices rows will compile their 1-device chunk: {type(e).__name__}: {e})")
            seed_timers[n], _ = program_timer(seed_programs[n], k_seeds, with_eval_compile=False, state=state,
                                              chunk=chunk)
            seed_compile[n] = {"compile_chunk_s": seconds}
            del state, lowered, chunk
    # A sweep of as many values as a seeds row (up to 4, to keep the bench's time), one seed each:
    # the same number of runs and loop steps.
    points = max(n for n in seed_counts if n <= 4)
    if sweep_row and points > 1:
        say(f"  compiling the chunk of a {points}-value sweep ({runs_steps(k, points)} loop steps) ...")
        seed_programs["sweep"] = Program(scale.sweep_config(runs_config(cfg, points), points), fam)
        seed_timers["sweep"], seed_compile["sweep"] = program_timer(seed_programs["sweep"], k_seeds,
                                                                    with_eval_compile=False)
    if seed_timers:
        phase("seeds_compile")
    # The rows of several runs are timed in the last `seed_repeats` rounds only (None before),
    # after the others, so that the rounds' first calls keep their place beside Brax's epochs.
    # Their 1-seed row's calls therefore come first in a round and theirs last.
    timers.update({row_name(n): in_last_rounds(call, repeats, seed_repeats) for n, call in seed_timers.items()})

    # With the peer, its epochs are the rounds: after each, one call of every timer, our programs
    # first (the pairs of Brax's epoch). One set of calls then gives the efficiency, the peer
    # ratios and the seeds rows; rounds of their own cost 7.5 of the full bench's 45 minutes on a
    # Zen 1 (at 1baafd2), and the seeds rows' 1-seed calls 1.5 of 36 (at cd9e5bc).
    order = sorted(timers, key=lambda name: not name.startswith("program"))     # stable: the seeds rows stay last
    if peer and cfg.algo != "sac":
        peer_rec = {"skipped": f"Brax's peer is SAC; this bench's algorithm is {cfg.algo}"}
    elif peer:
        say(f"  peer: Brax SAC, {repeats} timed epochs, each followed by a round of: " + ", ".join(order) + " ...")
        peer_rec = peer_rates(program, repeats, beside={name: timers[name] for name in order})
        samples = peer_rec["beside_s"]
        phase("peer")
        if cfg.env.fidelity != "fast":
            peer_rec["note"] = f"fidelity={cfg.env.fidelity}'s observation/reward hooks are not applied in Brax's loop"
    else:
        peer_rec = {"skipped": "--no_peer"}
    record["rounds"] = "the peer's timed epochs"
    if "skipped" in peer_rec:
        record["rounds"] = "interleaved"
        say(f"  {repeats} rounds of: " + ", ".join(order) + " ...")
        samples = interleaved({name: timers[name] for name in order}, repeats)
        phase("rounds")
    seed_samples = {n: samples["program"][-seed_repeats:] if n == 1 else timed(samples[row_name(n)])
                    for n in seed_programs}

    sim = {"env_steps_per_s": kc * t / min(samples["simulation"]), "seconds": samples["simulation"],
           "loop_steps": kc, "members": t}
    upd = {"updates_per_s": kc * u / min(samples["update"]), "seconds": samples["update"], "loop_steps": kc, **upd_info,
           "kernel_shapes": [{"in": a, "out": b, "count": c} for (a, b), c in sorted(shape.items())]}
    prog = {**program_rates(program, samples["program"]), **compile_times}
    schedule_row = "program" if schedule_program is None else "program, peer schedule"
    peer_schedule = ({**program_rates(schedule_program or program, samples[schedule_row]), "changes": peer_changes,
                      "same_program": schedule_program is None} if cfg.algo == "sac" else None)
    del schedule_program

    seeds = []
    for n in seed_counts:
        seeds.append({**per_k(program_rates(seed_programs[n], seed_samples[n]), seed_samples[n], k),
                      **seed_compile[n]})
    sweep_rec = None
    if "sweep" in seed_programs:
        sweep_rec = {**per_k(program_rates(seed_programs["sweep"], seed_samples["sweep"]), seed_samples["sweep"], k),
                     **seed_compile["sweep"], "sweep": seed_programs["sweep"].config.sweep,
                     "over_seeds": [a / b for a, b in zip(seed_samples["sweep"], seed_samples[points])]}
    del timers, seed_timers, seed_programs
    devices = None if with_devices else {"skipped": "--quick"}
    if with_devices:
        say("  devices 1 and 2 on forced host devices (a subprocess) ...")
        devices = scale.devices_rows(runs_config(cfg, 2), seed_repeats, shared=devices_chunk)
        phase("devices")
    del devices_chunk

    # -- derived ----------------------------------------------------------------------------------
    # Ratios within a round (or an epoch pair), then their median: the drift cancels. The
    # ceilings' calls of kc loop steps are scaled to the program's K.
    to_k = k / kc
    per_round = [round_efficiency(a, b, c, k, kc)
                 for a, b, c in zip(samples["simulation"], samples["update"], samples["program"])]
    efficiency = median(per_round)
    predicted = (min(samples["simulation"]) + min(samples["update"])) * to_k
    flops = upd["flops_per_update"]
    achieved = flops * upd["updates_per_s"] / 1e9 if flops else None
    mm_ratio = achieved / mm["gflops"] if achieved else None
    peer_rate = peer_rec.get("env_steps_per_s")

    def paired(name):
        """program/peer per Brax epoch and our chunk timed right after it."""
        if not peer_rate:
            return []
        return [(k * t / ours) / (n / theirs) for ours, n, theirs in
                zip(peer_rec["beside_s"][name], peer_rec["agent_steps_per_epoch"], peer_rec["seconds"])]

    peer_pairs, schedule_pairs = paired("program"), (paired(schedule_row) if peer_schedule else [])
    peer_ratio = median(peer_pairs) if peer_pairs else None
    schedule_ratio = median(schedule_pairs) if schedule_pairs else None
    record["rows"] = {"simulation_ceiling": sim, "update_ceiling": upd, "matmul_ceiling": mm,
                      "program": prog, "peer": peer_rec, "program_peer_schedule": peer_schedule, "seeds": seeds,
                      "sweep": sweep_rec, "devices": devices,
                      "efficiency": {"value": efficiency, "per_round": per_round,
                                     "from_best_calls": predicted / min(samples["program"])},
                      "peer_ratio": {"program_pairs": peer_pairs, "peer_schedule_pairs": schedule_pairs},
                      "update_gflops": {"achieved": achieved, "over_matmul_ceiling": mm_ratio},
                      "compile": {"chunk_s": prog["compile_chunk_s"], "evaluation_s": prog.get("compile_eval_s")}}

    table = [
        _row("simulation ceiling", sim["env_steps_per_s"], "env-steps/s",
             f"family step of {t} members alone, random actions, {kc} steps in a scan"),
        _row("update ceiling", upd["updates_per_s"], "updates/s",
             f"algo.update alone on a random batch {upd['batch_shape']}, {kc * u} in a scan"),
        _row("matmul ceiling", mm["gflops"], "GFLOP/s",
             f"{mm['precision']} [{rows_n}, in]@[in, out] over {len(mm['shapes'])} kernel shape(s) "
             f"(peak {_fmt(mm['peak_gflops'], 'GFLOP/s')}); "
             + (f"update {flops / 1e9:.3g} GFLOP ({upd['flops_note']}) -> {achieved:.3g} GFLOP/s = "
                f"{mm_ratio:.2f} of ceiling" if flops else "no XLA cost analysis")),
        _row("program", prog["env_steps_per_s"], "env-steps/s",
             f"train_chunk, {prog['updates_per_s']:.4g} updates/s ({k} loop steps x {t} members, 1 seed)"),
        _row("efficiency", efficiency, "x",
             f"(simulation + update s{f' x {to_k:g}' if kc != k else ''}) / program s, median of {len(per_round)} "
             f"rounds ({_span(per_round)}); best calls: {predicted:.3g} s / {min(samples['program']):.3g} s per "
             f"{k} loop steps"),
        _row("peer", peer_rate, "env-steps/s",
             peer_rec["skipped"] if "skipped" in peer_rec else
             f"Brax {record['machine']['brax']} SAC, {peer_rec['settings']['num_envs']} envs, batch "
             f"{peer_rec['settings']['batch_size']}, {peer_rec['settings']['grad_updates_per_step']} update(s) "
             f"per step; program/peer = {peer_ratio:.2f}, median of {len(peer_pairs)} epoch pairs "
             f"({_span(peer_pairs)})"),
    ]
    if peer_schedule is not None:
        table.append(_row(
            "program, peer schedule", peer_schedule["env_steps_per_s"], "env-steps/s",
            "train_chunk with actor, temperature and target stepped every update, all from the parameters "
            "before it (sac.update_order=parallel), as Brax's SAC does"
            + ("; the program row's own chunk: its config is at this schedule" if peer_schedule["same_program"] else "")
            + (f"; program/peer = {schedule_ratio:.2f}, median of {len(schedule_pairs)} epoch pairs "
               f"({_span(schedule_pairs)})" if schedule_ratio else "")))
    table += [
        _row("compile", prog["compile_chunk_s"], "s",
             "training chunk; evaluation " + (f"{prog['compile_eval_s']:.1f} s" if with_eval_compile
                                                else "not compiled (--quick)")),
    ]
    for rec in seeds:
        table.append(_row(f"seeds {rec['seeds']}", rec["env_steps_per_s"], "env-steps/s",
                          f"all seeds together, chunks of {rec['loop_steps']} loop steps; "
                          f"{rec['seconds_per_seed']:.3g} s per seed per {k} loop steps (median "
                          f"{rec['seconds_per_seed_median']:.3g} s)"
                          + (f", chunk compile {rec['compile_chunk_s']:.1f} s" if rec["seeds"] > 1 else "")))
    if sweep_rec is not None:
        table.append(_row(f"sweep {points}", sweep_rec["env_steps_per_s"], "env-steps/s",
                          f"one program training {sweep_rec['sweep']} x 1 seed, chunks of {sweep_rec['loop_steps']} "
                          f"loop steps; {sweep_rec['seconds_per_seed']:.3g} s per run per {k} loop steps; "
                          f"time over seeds {points}: {median(sweep_rec['over_seeds']):.2f} "
                          f"({_span(sweep_rec['over_seeds'])}), chunk compile {sweep_rec['compile_chunk_s']:.1f} s "
                          f"(one compile for all {points} values)"))
    if devices and "skipped" not in devices:
        table.append(_row("speed, devices 2 / 1", devices["ratio"], "x",
                          f"2 runs (seeds 2, chunks of {devices['loop_steps']} loop steps) sharded over 2 "
                          f"forced host devices against 1 device, median of "
                          f"{len(devices['ratios'])} rounds ({_span(devices['ratios'])}); "
                          + DEVICES_NOTE.format(**devices)))
        table.append(_row("speed, pipeline / 1 device", devices["pipeline_ratio"], "x",
                          f"the same 2 runs with the one-step policy lag pipelined on the 2 forced host devices "
                          f"(--policy_lag true --pipeline true: one steps the envs while the other updates) against "
                          f"the unlagged program on 1 device, median of {len(devices['pipeline_ratios'])} rounds "
                          f"({_span(devices['pipeline_ratios'])})"))
    elif devices:
        table.append(_row("speed, devices 2 / 1", None, "x", devices["skipped"]))
        table.append(_row("speed, pipeline / 1 device", None, "x", devices["skipped"]))
    record["table"] = table
    record["phase_wall_s"] = phases

    per_seed = [rec["seconds_per_seed_median"] for rec in seeds]
    falls = all(b < a for a, b in itertools.pairwise(per_seed))
    record["targets"] = [
        _target(f"efficiency >= {TARGETS['efficiency']}", efficiency >= TARGETS["efficiency"], f"{efficiency:.2f}"),
        _target("program >= 1.2 x peer", None if peer_ratio is None else peer_ratio >= TARGETS["peer_ratio"],
                "peer skipped" if peer_ratio is None else f"{peer_ratio:.2f} x"
                + f", the program at its config's schedule ({_schedule_text(cfg)})"
                + (", which is the peer's" if peer_schedule and peer_schedule["same_program"] else "")),
        *([_target("program >= 1.2 x peer at the peer's schedule",
                   None if schedule_ratio is None else schedule_ratio >= TARGETS["peer_ratio"],
                   "peer skipped" if schedule_ratio is None else f"{schedule_ratio:.2f} x")]
          if peer_schedule else []),
        _target("chunk compile <= 60 s", prog["compile_chunk_s"] <= TARGETS["compile_chunk_s"],
                f"{prog['compile_chunk_s']:.1f} s"),
        *([_target(f"a {points}-value sweep costs what {points} seeds do (within 15%)",
                   median(sweep_rec["over_seeds"]) <= 1.15, f"{median(sweep_rec['over_seeds']):.2f} x")]
          if sweep_rec else []),
        _target("per-seed cost falls with seeds", falls,
                f"median s per seed per {k} loop steps, "
                + ", ".join(f"{rec['seeds']}: {rec['seconds_per_seed_median']:.3g}" for rec in seeds)),
    ]
    record["wall_s"] = sum(phases.values())
    say(text_table(record))
    if out_dir is not None:
        record["files"] = write(record, out_dir)
        say("wrote " + ", ".join(record["files"]))
    return record
