"""Where the test suite's seconds go: its traces, lowerings and backend compiles, by test.

    HIPJAX_TESTS_COMPILE_CENSUS=/tmp/census .venv/bin/python -m pytest
    .venv/bin/python experiments/compile_census.py /tmp/census [--top 25]

tests/conftest.py writes one JSON line per event when HIPJAX_TESTS_COMPILE_CENSUS names a
directory. A backend compile is a persistent-cache hit (seconds to read it back) or a miss (a real
XLA compile). A function compiled as a miss by several tests is a program they might share; the
same name with different shapes is a different program, so the list is a lead, not a proof.
Use a fresh DIR per run: each worker appends to a file named by its process id.
Subprocesses that tests start (the devices test, the CLI tests) are not counted. Traces can nest
(a jit traced inside another), so trace seconds may double-count; compiles do not nest.
"""

import argparse
import collections
import glob
import json
import os

SMALL_S = 0.2


def load(directory: str) -> list[dict]:
    rows = []
    for path in sorted(glob.glob(os.path.join(directory, "*.jsonl"))):
        with open(path) as f:
            rows += [json.loads(line) for line in f]
    return rows


def _label(r: dict) -> str:
    """trace, lower, hit or miss."""
    return r["kind"] if r["kind"] != "compile" else ("hit" if r["hit"] else "miss")


def report(rows: list[dict], top: int) -> str:
    out = []
    kinds = collections.defaultdict(lambda: [0, 0.0])
    for r in rows:
        key = {"hit": "compile, hit", "miss": "compile, miss"}.get(_label(r), r["kind"])
        kinds[key][0] += 1
        kinds[key][1] += r["s"]
    out.append("| event | count | seconds |\n|---|---|---|")
    out += [f"| {k} | {n} | {s:.1f} |" for k, (n, s) in sorted(kinds.items())]
    # Eager ops (each jnp call outside a jit is its own lowering and compile) and small functions.
    small = [r for r in rows if r["kind"] in ("lower", "compile") and not r.get("hit") and r["s"] < SMALL_S]
    out.append(f"\nlowerings and missed compiles under {SMALL_S} s each (eager ops, small functions): "
               f"{len(small)}, {sum(r['s'] for r in small):.1f} s")

    by_file = collections.defaultdict(collections.Counter)
    by_test = collections.defaultdict(collections.Counter)
    for r in rows:
        by_test[r["test"]][_label(r)] += r["s"]
        by_file[r["test"].split("::")[0]][_label(r)] += r["s"]
    out.append("\nby file (seconds): trace, lower, miss, hit\n")
    for name, c in sorted(by_file.items(), key=lambda kv: -sum(kv[1].values())):
        out.append(f"  {c['trace']:7.1f} {c['lower']:6.1f} {c['miss']:7.1f} {c['hit']:5.1f}  {name}")
    out.append(f"\nthe {top} tests with the most seconds of misses: trace, lower, miss, hit\n")
    for name, c in sorted(by_test.items(), key=lambda kv: -kv[1]["miss"])[:top]:
        out.append(f"  {c['trace']:7.1f} {c['lower']:6.1f} {c['miss']:7.1f} {c['hit']:5.1f}  {name}")

    eager = collections.Counter()
    for r in small:
        eager[r["test"]] += r["s"]
    out.append(f"\nthe {top} tests with the most seconds of lowerings and compiles under {SMALL_S} s: a jit around "
               "their eager code pays one compile instead\n")
    out += [f"  {s:7.1f}  {name}" for name, s in eager.most_common(top)]

    misses = collections.defaultdict(list)
    for r in rows:
        if r["kind"] == "compile" and not r["hit"]:
            misses[r["fun"]].append(r)
    out.append(f"\nthe {top} functions with the most seconds of misses: count, seconds, tests\n")
    for fun, rs in sorted(misses.items(), key=lambda kv: -sum(r["s"] for r in kv[1]))[:top]:
        tests = sorted({r["test"].split("::")[0].replace("tests/", "") for r in rs})
        out.append(f"  {len(rs):4d} {sum(r['s'] for r in rs):7.1f}  {fun}  ({', '.join(tests)})")
    return "\n".join(out)


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("directory")
    parser.add_argument("--top", type=int, default=25)
    args = parser.parse_args()
    print(report(load(args.directory), args.top))


if __name__ == "__main__":
    main()
