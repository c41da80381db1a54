"""The table of summary.txt, from the four census records beside it."""
import collections
import json

names = ["A1", "B1", "A2", "B2"]
base = "experiments/results/bench/amd_epyc_zen5/census_ab"
print("# --quick under experiments/bench_census.py, alternating A (c7f0bf8) and B (c4681d5), one after the other,")
print("# 00:44-01:01 UTC 2026-12-25, AMD EPYC family 26 model 2 (Zen 5), 2 cores, nothing else running.")
print("# Driver: ab.sh (each run: /usr/bin/time ... python -u experiments/bench_census.py --out DIR; A from a")
print("# worktree of c7f0bf8 on PYTHONPATH). B: the seeds row's init from the 1-seed program's, the FLOPs'")
print("# compiles at LLVM level 0, and Brax without its prefill (min_replay_size 0; reverted after these runs).")
print("# This table: python experiments/results/bench/amd_epyc_zen5/census_ab/summary.py (the records here).")
print()
rows = collections.OrderedDict()
for n in names:
    c = json.load(open(f"{base}/{n}/census-walker_run_v1.json"))
    b = json.load(open(f"{base}/{n}/bench/walker_run_v1-sac.json"))
    r = b["rows"]
    wall = [line for line in open(f"{base}/{n}/stdout.txt") if " wall " in line]
    bounds, t = [], 0.0
    for k, v in c["phase_wall_s"].items():
        bounds.append((t, t + v, k))
        t += v

    def phase(e, bounds=bounds):
        return next((k for a, z, k in bounds if a <= e["start_s"] < z), "after")

    compiles = [e for e in c["events"] if e["kind"] == "compile"]

    def of(ph, f, compiles=compiles, phase=phase):
        return [e["s"] for e in compiles if phase(e) == ph and e["fun"] == f]

    rows[n] = {
        "commit": b["machine"]["commit"],
        "the command's wall, with imports, s": wall[0].split()[2] if wall else "",
        "bench phases, s": round(c["wall_s"], 1),
        "chunk compile, s": round(r["compile"]["chunk_s"], 1),
        "Brax's compiles (jit(_fun)), s": round(sum(e["s"] for e in compiles if e["fun"] == "jit(_fun)"), 1),
        "seeds 2 init compile (jit(_init)), s": round(sum(of("seeds_compile", "jit(_init)")), 1),
        "seeds 2 stack compile, s": round(sum(of("seeds_compile", "jit(_stack_runs)")), 1),
        "the FLOPs' two one-update compiles, s": round(sum(of("compile_update", "jit(<lambda>)")[-2:]), 2),
        "peer phase wall, s": round(r["peer"]["wall_s"], 1),
        "efficiency (median of 2)": round(r["efficiency"]["value"], 3),
        "program / Brax pairs": [round(x, 3) for x in r["peer_ratio"]["program_pairs"]],
        "peer schedule / Brax pairs": [round(x, 3) for x in r["peer_ratio"]["peer_schedule_pairs"]],
        "Brax epochs, s": [round(x, 2) for x in r["peer"]["seconds"]],
        "program calls, s": [round(x, 2) for x in r["program"]["seconds"]],
        "peer-schedule calls, s": [round(x, 2) for x in r["program_peer_schedule"]["seconds"]],
    }
keys = list(next(iter(rows.values())))
print("| | " + " | ".join(names) + " |")
print("|---|" + "---|" * len(names))
for k in keys:
    print(f"| {k} | " + " | ".join(str(rows[n][k]) for n in names) + " |")
