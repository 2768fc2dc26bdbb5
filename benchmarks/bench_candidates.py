"""planner.pair_candidates A/B: the same scenario planned with every setting in one process.

    python benchmarks/bench_candidates.py row32 --settings all,16,12,8 --repeats 3
    python benchmarks/bench_candidates.py scatter32 --settings all,12 --repeats 2

Scenarios: ``rowN`` (`bench.row_scenario`) and ``scatterN`` (`bench.scatter_scenario`). Each
setting is planned once cold (its compile time per stage), then ``--repeats`` warm plans
alternate the settings (forward, then backward), so load drifts hit all alike. Prints one
JSON line per plan (wall, stage split, Eq. (11) total, feasibility, lower bound, chosen
method, pairs searched, load) and a summary table of medians. The process's peak RSS covers
every setting: for one setting's memory, run it alone.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import resource
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench import row_scenario, scatter_scenario  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenario", help="rowN or scatterN")
    ap.add_argument("--settings", default="all,16,12,8", help="comma-separated: all, auto, K")
    ap.add_argument("--repeats", type=int, default=3, help="warm plans per setting")
    args = ap.parse_args(argv)

    import numpy as np

    from fdsjax import plan, plan_document
    from fdsjax._assign import evaluate_assignment

    import re

    name = args.scenario
    m = re.fullmatch(r"(row|scatter)([0-9]+)", name)
    if m is None or int(m.group(2)) < 2:
        ap.error(f"scenario: expected rowN or scatterN (N >= 2), got {name!r}")
    n = int(m.group(2))
    base = (row_scenario if m.group(1) == "row" else scatter_scenario)(n)
    settings = [v if v in ("all", "auto") else int(v) for v in args.settings.split(",")]
    scen = {k: dataclasses.replace(base, planner=dataclasses.replace(base.planner,
                                                                     pair_candidates=k))
            for k in settings}
    runs: dict = {str(k): [] for k in settings}

    def one(k, cold):
        t: dict = {}
        t0 = time.perf_counter()
        r = plan(scen[k], timing=t)
        wall = time.perf_counter() - t0
        d = plan_document(r, scen[k], timing=t)
        o = d["objective"]
        row = {"k": str(k), "cold": cold, "wall": wall, "compile": t["compile_s"],
               "run": t["run_s"], "stages": t["stages"], "total": o["total"],
               "feasible": d["feasible"], "n_viol": len(d["violations"]),
               "lb": o["lower_bound"], "chosen": o["chosen_method"],
               "n_searched": d["pairs"]["n_searched"], "assignment": d["assignment"],
               "load": os.getloadavg()[0]}
        if name.startswith("row"):
            row["straight"] = float(evaluate_assignment(r.problem,
                                                        np.arange(n, dtype=np.int32)).total)
        print(json.dumps(row), flush=True)
        runs[str(k)].append(row)

    for k in settings:
        one(k, True)
    for i in range(args.repeats):
        for k in settings if i % 2 == 0 else settings[::-1]:
            one(k, False)
    print(f"\n{name}: medians of {args.repeats} warm plans; peak RSS (all settings) "
          f"{resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB")
    print("| setting | pairs searched | cold compile | warm plan | of it pairs | Eq. (11) total "
          "| feasible | gap to LB |")
    print("|---|---|---|---|---|---|---|---|")
    for k, rs in runs.items():
        warm = [r for r in rs if not r["cold"]] or rs
        med = statistics.median
        print(f"| {k} | {rs[0]['n_searched']} | {rs[0]['compile']:.1f} s | "
              f"{med(r['wall'] for r in warm):.2f} s | "
              f"{med(r['stages']['pairs']['run_s'] for r in warm):.2f} s | {rs[0]['total']:.6g} | "
              f"{rs[0]['feasible']} | {rs[0]['total'] - rs[0]['lb']:.4g} |")


if __name__ == "__main__":
    main()
