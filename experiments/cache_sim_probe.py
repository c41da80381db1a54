"""Issue 16, item 5: is the scan-body surcharge a cache refill? Counted in a simulated cache.

Section 14 of experiments/results/README.md read the surcharge (what the simulation and the update
cost in one scan body beyond what they cost apart) as the update evicting the simulation's code and
data from L2 at every loop step, but could not count a miss: these VMs expose no hardware counters.
This script counts them in Valgrind's cache simulator (callgrind, `--cache-sim=yes`), with this
machine's cache geometry read from sysfs, for the three bodies of experiments/scan_body_surcharge.py
at walker_run_v1 SAC's bench shapes (width 256, no φ, 4 × 128 rows):
  simulation             the 4-member family step on random actions;
  update                 `algo.update` on a fixed random batch;
  simulation -> update   both in one body, the update's batch read after the env step (the program's order).
Per loop step it gives the instructions (Ir), data references, and misses at L1 and at the last level
(LL), each body's counts taken as a scan of 2K loop steps less one of K, after one warm scan, so the
simulated caches start as the body leaves them and the per-call costs (Python, dispatch) cancel.
surcharge = (simulation -> update) - simulation - update, per event. Callgrind simulates one cache
hierarchy of two levels (L1, LL) and no prefetcher, so LL is set to one size at a time: `--levels
L2,1M,2M,L3` runs one child each, with this machine's L2, caches of 1 and 2 MiB (2 MiB: the L2 of the
Zen 4 that section 14 measured the surcharge on), and this machine's L3.

Beside the counts, natively and in one process: the same bodies timed in interleaved rounds (longer
scans, `--time_steps`), and the load-to-use latency of this machine's caches and memory by a pointer
chase over several sizes, so that the extra misses can be set against the measured surcharge in ms.
Every process runs XLA on one thread (`--xla_cpu_multi_thread_eigen=false`, PJRT_NPROC=1): Valgrind
runs one thread at a time, and section 14 measured the surcharge in that setting too. The compiled
bodies come from a persistent compilation cache that the native child fills, so the Valgrind children
do not compile.

Needs valgrind (with its headers, valgrind/callgrind.h) and a C compiler.

    python experiments/cache_sim_probe.py [--steps 2] [--time_steps 100] [--rounds 8] [--levels L2,1M,2M,L3]
        [--jobs 2] [--out STEM]
"""

from __future__ import annotations

import argparse
import ctypes
import glob
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile

BODIES = ("simulation", "update", "simulation -> update")
LATENCY_KIB = (16, 256, 1024, 2048, 4096, 8192, 65536)  # the pointer chase's sizes
EVENTS = ("Ir", "Dr", "Dw", "I1mr", "D1mr", "D1mw", "ILmr", "DLmr", "DLmw")
HELPER_C = r"""
#include <stdlib.h>
#include <time.h>
#include <valgrind/callgrind.h>
void probe_start(void) { CALLGRIND_START_INSTRUMENTATION; }
void probe_stop(void) { CALLGRIND_STOP_INSTRUMENTATION; }
void probe_dump(const char *name) { CALLGRIND_DUMP_STATS_AT(name); }
int probe_on_valgrind(void) { return RUNNING_ON_VALGRIND; }
/* ns per dependent load over `bytes`, one pointer per 64-byte line, in one random cycle (so that no
   prefetcher can guess the next line). */
double chase_ns(size_t bytes, size_t loads) {
    size_t n = bytes / 64, i, j, t;
    size_t *order = malloc(n * sizeof(size_t));
    char *mem = aligned_alloc(64, n * 64);
    for (i = 0; i < n; i++) order[i] = i;
    srand(1);
    for (i = n - 1; i > 0; i--) { j = (size_t)rand() % (i + 1); t = order[i]; order[i] = order[j]; order[j] = t; }
    for (i = 0; i < n; i++) *(void **)(mem + order[i] * 64) = mem + order[(i + 1) % n] * 64;
    void **p = (void **)(mem + order[0] * 64);
    for (i = 0; i < n; i++) p = (void **)*p;
    struct timespec a, b;
    clock_gettime(CLOCK_MONOTONIC, &a);
    for (i = 0; i < loads; i++) p = (void **)*p;
    clock_gettime(CLOCK_MONOTONIC, &b);
    void *volatile sink = p; (void)sink;
    free(order); free(mem);
    return ((b.tv_sec - a.tv_sec) * 1e9 + (b.tv_nsec - a.tv_nsec)) / loads;
}
"""


def build_helper(directory: str) -> str:
    """The client-request and pointer-chase helper, compiled into `directory`."""
    if not os.path.exists("/usr/include/valgrind/callgrind.h") or not shutil.which("valgrind"):
        sys.exit("cache_sim_probe needs valgrind and its headers (Debian: apt-get install valgrind)")
    source, library = os.path.join(directory, "probe.c"), os.path.join(directory, "libprobe.so")
    with open(source, "w") as f:
        f.write(HELPER_C)
    subprocess.run(["cc", "-O2", "-shared", "-fPIC", "-o", library, source], check=True)
    return library


def cache_levels() -> dict[str, dict]:
    """This CPU's caches from sysfs: level name -> size, ways, line (bytes)."""
    levels = {}
    for index in sorted(glob.glob("/sys/devices/system/cpu/cpu0/cache/index*")):
        read = lambda name: open(os.path.join(index, name)).read().strip()
        kind = {"Data": "D", "Instruction": "I", "Unified": ""}[read("type")]
        size = int(read("size").rstrip("K")) * 1024
        line, sets = int(read("coherency_line_size")), int(read("number_of_sets"))
        levels[f"L{read('level')}{kind}"] = {"size": size, "ways": size // (line * sets), "line": line}
    return levels


def _geometry(level: dict) -> str:
    return f"{level['size']},{level['ways']},{level['line']}"


def _child_env(cache_dir: str) -> dict:
    env = dict(os.environ, PJRT_NPROC="1", JAX_COMPILATION_CACHE_DIR=cache_dir,
               JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0", JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0")
    env["XLA_FLAGS"] = f"{env.get('XLA_FLAGS', '')} --xla_cpu_multi_thread_eigen=false".strip()
    return env


def child(steps: int, time_steps: int, rounds: int, library: str) -> dict:
    """The three bodies' timers (compiled, or loaded from the cache, and warmed); then, natively,
    their interleaved times at `time_steps` loop steps per call (after compiling the counted ones
    into the cache), or, under callgrind, per body: a warm call of K loop steps, then one of 2K and
    one of K, each dumped, so that their difference holds K loop steps and no per-call cost."""
    import jax._src.cache_key as cache_key

    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from scan_body_surcharge import _body_timer, _program

    from hipjax import bench

    # The cache key hashes the CPU topology's fingerprint, and Valgrind presents this CPU as an Intel
    # Haswell, so without this the Valgrind child would compile every body again, for that CPU, under
    # Valgrind (over 15 minutes), and count other code. With it, both children run the native machine code.
    cache_key._hash_accelerator_config = lambda hash_obj, accelerators: hash_obj.update(b"cpu")
    probe = ctypes.CDLL(library)

    def timers(k: int) -> dict:
        program = _program(k)
        return {"simulation": _body_timer(program, True), "update": _body_timer(program, False, True),
                "simulation -> update": _body_timer(program, True, True, dependent=True)}
    short, long = timers(steps), timers(2 * steps)
    if not probe.probe_on_valgrind():
        return {"seconds": bench.interleaved(timers(time_steps), rounds)}
    for name in BODIES:
        probe.probe_start()
        short[name]()
        # The first dump after instrumentation restarts can hold negative totals (seen with callgrind
        # 3.19), so the warm call's dump is never read.
        probe.probe_dump(f"warm {name}".encode())
        long[name]()
        probe.probe_dump(f"long {name}".encode())
        short[name]()
        probe.probe_dump(f"short {name}".encode())
        probe.probe_stop()
    return {}


def read_dumps(stem: str) -> dict[str, dict[str, dict[str, int]]]:
    """The long and short dumps' event totals, by call and body."""
    counts: dict[str, dict[str, dict[str, int]]] = {"long": {}, "short": {}}
    for path in glob.glob(stem + ".*"):
        text = open(path).read()
        trigger = re.search(r"^desc: Trigger: Client Request: (long|short) (.+)$", text, re.M)
        if not trigger:
            continue
        events = re.search(r"^events: (.+)$", text, re.M).group(1).split()
        totals = re.search(r"^(?:summary|totals): (.+)$", text, re.M).group(1).split()
        counts[trigger.group(1)][trigger.group(2)] = dict(zip(events, map(int, totals)))
    missing = [f"{call} {body}" for call in counts for body in BODIES if body not in counts[call]]
    if missing:
        sys.exit(f"callgrind wrote no dump for {missing} under {stem}.*")
    return counts


def per_step(counts: dict[str, dict[str, dict[str, int]]], steps: int) -> dict[str, dict[str, float]]:
    """Each event per loop step, (long - short) / K, and the surcharge row."""
    rows = {body: {e: (counts["long"][body].get(e, 0) - counts["short"][body].get(e, 0)) / steps for e in EVENTS}
            for body in BODIES}
    rows["surcharge"] = {e: rows["simulation -> update"][e] - rows["simulation"][e] - rows["update"][e]
                         for e in EVENTS}
    return rows


def report(record: dict) -> str:
    from hipjax.bench.timing import spread

    ms = {k: [v / record["time_steps"] * 1e3 for v in vs] for k, vs in record["native"]["seconds"].items()}
    surcharge = [c - a - b for a, b, c in zip(ms["simulation"], ms["update"], ms["simulation -> update"])]
    lines = [f"# cache_sim_probe at {record['commit']}", "", f"`{record['command']}`", "",
             f"Machine: {record['machine']['cpu']} ({record['machine']['cpu_family_model']}), caches "
             + ", ".join(f"{k} {v['size'] // 1024} KiB {v['ways']}-way" for k, v in record["caches"].items()),
             "", "Native, one XLA thread, ms per loop step (median of the rounds; min-max):", ""]
    for name, values in {**ms, "surcharge": surcharge}.items():
        lines.append(f"- {name}: {spread(values)}")
    lines += ["", "Load-to-use latency by a pointer chase over each size, ns: "
              + ", ".join(f"{k} {v:.1f}" for k, v in record["latency_ns"].items()), ""]
    for spec, rows in record["simulated"].items():
        level = record["ll"][spec]
        lines += [f"Simulated, LL = {spec} ({level['size'] // 1024} KiB, {level['ways']}-way); per loop step, "
                  "thousands:", "",
                  "| body | " + " | ".join(EVENTS) + " |", "|---|" + "---:|" * len(EVENTS)]
        lines += [f"| {body} | " + " | ".join(f"{row[e] / 1e3:.1f}" for e in EVENTS) + " |"
                  for body, row in rows.items()]
        lines.append("")
    return "\n".join(lines)


def ll_geometry(spec: str, caches: dict[str, dict]) -> dict:
    """A level of this machine by name (L2, L3), or a size such as 1M or 2048K: 16-way from 2 MiB up,
    8-way below, 64-byte lines (what the machines of experiments/results/ have had)."""
    if spec in caches:
        return caches[spec]
    match = re.fullmatch(r"(\d+)([KM])", spec)
    if not match:
        sys.exit(f"--levels: {spec!r} is neither one of this machine's caches {sorted(caches)} nor a size such as 2M")
    size = int(match.group(1)) * (1024 if match.group(2) == "K" else 2**20)
    return {"size": size, "ways": 16 if size >= 2**21 else 8, "line": 64}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=2, help="K: loop steps counted per body (as 2K - K)")
    parser.add_argument("--time_steps", type=int, default=100, help="loop steps per natively timed scan")
    parser.add_argument("--rounds", type=int, default=8, help="native interleaved rounds")
    parser.add_argument("--levels", default="L2,1M,2M,L3",
                        help="what to simulate as LL, one callgrind child each: this machine's L2 or L3, or a size")
    parser.add_argument("--jobs", type=int, default=2, help="callgrind children at once")
    parser.add_argument("--out", default=None, help="write STEM.md and STEM.json")
    parser.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        print(json.dumps(child(args.steps, args.time_steps, args.rounds, args.child)))
        return
    from hipjax.bench.timing import _commit, machine_info, write_record

    caches = cache_levels()
    levels = {spec: ll_geometry(spec, caches) for spec in args.levels.split(",")}
    work = tempfile.mkdtemp(prefix="cache_sim_probe-")
    library = build_helper(work)
    env = _child_env(os.path.join(work, "jax-cache"))
    child_args = [sys.executable, os.path.abspath(__file__), "--child", library, "--steps", str(args.steps),
                  "--time_steps", str(args.time_steps), "--rounds", str(args.rounds)]
    # Alone on the machine first: the native times, then the latencies; the callgrind children after.
    native = subprocess.run(child_args, env=env, capture_output=True, text=True, check=False)
    if native.returncode:
        sys.exit(f"the native child failed:\n{native.stderr[-3000:]}")
    chase = ctypes.CDLL(library).chase_ns
    chase.restype, chase.argtypes = ctypes.c_double, [ctypes.c_size_t, ctypes.c_size_t]
    record = {"command": "python " + " ".join(sys.argv), "commit": _commit(), "machine": machine_info(),
              "steps": args.steps, "time_steps": args.time_steps, "rounds": args.rounds, "caches": caches,
              "ll": levels,
              "native": json.loads(native.stdout.strip().splitlines()[-1]),
              "latency_ns": {f"{kib} KiB": chase(kib * 1024, 2_000_000) for kib in LATENCY_KIB}, "simulated": {}}
    pending = list(levels.items())
    running: dict[str, subprocess.Popen] = {}
    while pending or running:
        while pending and len(running) < args.jobs:
            spec, level = pending.pop(0)
            running[spec] = subprocess.Popen(
                ["valgrind", "--tool=callgrind", "--instr-atstart=no", "--cache-sim=yes",
                 f"--I1={_geometry(caches['L1I'])}", f"--D1={_geometry(caches['L1D'])}", f"--LL={_geometry(level)}",
                 f"--callgrind-out-file={os.path.join(work, 'callgrind-' + spec)}", *child_args],
                env=env, stdout=subprocess.DEVNULL, stderr=open(os.path.join(work, spec + ".log"), "w"))
        spec, proc = next(iter(running.items()))
        del running[spec]
        if proc.wait():
            log = open(os.path.join(work, spec + ".log")).read()
            sys.exit(f"the callgrind child (LL = {spec}) failed:\n{log[-3000:]}")
        record["simulated"][spec] = per_step(read_dumps(os.path.join(work, "callgrind-" + spec)), args.steps)
    record["simulated"] = {spec: record["simulated"][spec] for spec in levels}
    text = report(record)
    print(text)
    if args.out:
        write_record(args.out, text, record)
    shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
