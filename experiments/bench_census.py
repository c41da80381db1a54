"""Where the bench's time outside its timed calls goes: every jaxpr trace, lowering and XLA compile of
one bench run, by function, beside the run's phases.

The bench's rounds are its timed calls; the rest (its compiles, inits and warm-up calls) was ~56% of
`--quick` and ~32% of the full bench in section 27's records. This runs the bench (default `--quick`)
with JAX's monitoring listeners on and writes each event with its function name, start and seconds,
then sums them by function and by kind.

    python experiments/bench_census.py [--full] [--env walker_run_v1]

Writes DIR/census-<env>.json and the bench's own record under DIR/bench
(default DIR: experiments/results/bench/amd_epyc/census).
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import sys
import time

from jax import monitoring
from jax._src import dispatch

import hipjax
from hipjax.bench import suite, timing

KINDS = {dispatch.JAXPR_TRACE_EVENT: "trace", dispatch.JAXPR_TO_MLIR_MODULE_EVENT: "lower",
         dispatch.BACKEND_COMPILE_EVENT: "compile"}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--env", default="walker_run_v1")
    ap.add_argument("--full", action="store_true", help="the full bench, not --quick")
    ap.add_argument("--out", default=os.path.join("experiments", "results", "bench", "amd_epyc", "census"))
    args = ap.parse_args(argv)
    events: list[dict] = []
    t_start = time.time()

    def on_span(event, start, end, **kwargs):
        kind = KINDS.get(event)
        if kind is not None:
            events.append({"kind": kind, "fun": str(kwargs.get("fun_name", "")),
                           "start_s": round(start - t_start, 3), "s": round(end - start, 4)})

    monitoring.register_event_time_span_listener(on_span)
    cfg = hipjax.replace(hipjax.Config(), **{"env.name": args.env, "algo": "sac", "sac.encoder": "none"})
    command = " ".join([os.path.basename(sys.executable), *sys.argv])
    try:
        record = suite.run(cfg, quick=not args.full, out_dir=os.path.join(args.out, "bench"), command=command)
    finally:
        monitoring.unregister_event_time_span_listener(on_span)

    by_fun: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    totals: collections.Counter = collections.Counter()
    for e in events:
        by_fun[e["fun"]][e["kind"] + "_s"] += e["s"]
        by_fun[e["fun"]][e["kind"] + "_n"] += 1
        totals[e["kind"]] += e["s"]
    ranked = sorted(({"fun": f, **{k: round(v, 2) for k, v in c.items()}} for f, c in by_fun.items()),
                    key=lambda r: -(r.get("trace_s", 0) + r.get("lower_s", 0) + r.get("compile_s", 0)))
    census = {"command": command, "machine": timing.machine_info(), "quick": not args.full,
              "wall_s": record["wall_s"], "phase_wall_s": record["phase_wall_s"],
              "totals_s": {k: round(v, 2) for k, v in totals.items()}, "by_function": ranked, "events": events}
    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, f"census-{args.env}.json")
    with open(path, "w") as f:
        json.dump(census, f, indent=1)
    print(f"wrote {path}: totals {census['totals_s']} of {record['wall_s']:.0f} s")
    for r in ranked[:15]:
        print(json.dumps(r))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
