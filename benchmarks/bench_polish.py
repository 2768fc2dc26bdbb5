"""Gradient polish on a whole plan: distance, objective and time with and without it.

    python benchmarks/bench_polish.py [CONFIG] [--repeats 5] [--seeds 0 1 2] [--json out.json]

Default: configs/experiment2.toml. For each seed, `plan()` runs twice on the same key: once
with ``polish=False`` and once with ``polish=True`` (the DE part is identical, so every
difference is the polish). Reports per seed: total flown distance of the chosen routes, the
Eq. (11) objective, feasibility, the pair routes the polish shortened (of N·M), the sum of all
pair lengths before/after; and the polish stage's own warm time (median over --repeats calls
of the compiled `fdsjax.polish`, ratio against the warm pair DE `solve_pairs` in the same
process), and the same for last round's default (optax L-BFGS with a zoom line search, 300
steps in 6 stages, 4 starts, pair after pair: ``PEER``; ``--peer-repeats`` runs, 0 to skip)
on the same DE routes.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import statistics
import time
from pathlib import Path

import jax
import jax.random as jr
import numpy as np

import fdsjax
from fdsjax import PairsProblem, plan, plan_document, polish, solve_pairs

ROOT = Path(__file__).resolve().parents[1]
#: Last round's default polish, the peer of the timing.
PEER = dict(method="lbfgs", steps=300, stages=6, starts=4)


def _median_time(fn, repeats):
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts), ts


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("config", nargs="?", default=str(ROOT / "configs" / "experiment2.toml"))
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--generations", type=int, default=None)
    ap.add_argument("--peer-repeats", type=int, default=1)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    scen = fdsjax.load_scenario(args.config)
    if args.generations:
        scen = scen.replace(planner=dataclasses.replace(scen.planner, generations=args.generations))
    print(f"fdsjax {fdsjax.__version__}, jax {jax.__version__}, {platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} CPUs; {args.config}: {scen.n_uavs} x {scen.n_targets} pairs, "
          f"generations {scen.planner.generations}, polish_steps {scen.planner.polish_steps}")
    rows = []
    for seed in args.seeds:
        s = scen.replace(planner=dataclasses.replace(scen.planner, seed=seed))
        docs = {}
        for pol in (False, True):
            timing: dict = {}
            p = plan(s, polish=pol, timing=timing)
            docs[pol] = plan_document(p, s, timing=timing)
        a, b = docs[False], docs[True]
        dist = [sum(r["length"] for r in d["routes"]) for d in (a, b)]
        row = {
            "seed": seed,
            "distance_before": dist[0], "distance_after": dist[1],
            "objective_before": a["objective"]["total"], "objective_after": b["objective"]["total"],
            "feasible_before": a["feasible"], "feasible_after": b["feasible"],
            "assignment_before": a["assignment"], "assignment_after": b["assignment"],
            "routes_shorter": sum(rb["length"] < ra["length"] for ra, rb in zip(a["routes"], b["routes"])),
            "pairs_replaced": b["polish"]["pairs_replaced"],
            "pair_length_sum_before": float(np.sum(b["polish"]["pair_length_before"])),
            "pair_length_sum_after": float(np.sum(b["polish"]["pair_length_after"])),
            "run_s_before": a["timing"]["run_s"], "run_s_after": b["timing"]["run_s"],
        }
        rows.append(row)
        print(json.dumps(row))
    # Warm time of the polish stage alone vs the pair DE, same process.
    prob = PairsProblem.from_scenario(scen)
    from fdsjax._de.select import solver_from_planner

    solver = solver_from_planner(scen.planner)
    g = scen.planner.generations
    de = lambda: solve_pairs(prob, solver, key=jr.key(0), generations=g).length
    pairs = solve_pairs(prob, solver, key=jr.key(0), generations=g)
    steps = scen.planner.polish_steps
    po = lambda: polish(prob, pairs, steps=steps)[0].length
    t0 = time.perf_counter()
    de()
    t_de_first = time.perf_counter() - t0
    t0 = time.perf_counter()
    new, info = polish(prob, pairs, steps=steps)
    jax.block_until_ready(new.length)
    t_po_first = time.perf_counter() - t0
    t_de, ts_de = _median_time(de, args.repeats)
    t_po, ts_po = _median_time(po, args.repeats)
    timing = {"solve_pairs_median_s": t_de, "polish_median_s": t_po, "ratio": t_po / t_de,
              "solve_pairs_runs": ts_de, "polish_runs": ts_po,
              "solve_pairs_first_call_s": t_de_first, "polish_first_call_s": t_po_first,
              "polish_pairs_replaced": int(np.asarray(info.accepted).sum()),
              "pair_length_sum_de": float(np.sum(np.asarray(pairs.length))),
              "pair_length_sum_polished": float(np.sum(np.asarray(new.length)))}
    if args.peer_repeats:
        t0 = time.perf_counter()
        old, oinfo = polish(prob, pairs, **PEER)
        jax.block_until_ready(old.length)
        t_peer_first = time.perf_counter() - t0
        peer = lambda: polish(prob, pairs, **PEER)[0].length
        t_peer, ts_peer = _median_time(peer, args.peer_repeats)
        timing |= {"peer": PEER, "peer_median_s": t_peer, "peer_runs": ts_peer,
                   "peer_first_call_s": t_peer_first, "speedup_vs_peer": t_peer / t_po,
                   "peer_pairs_replaced": int(np.asarray(oinfo.accepted).sum()),
                   "pair_length_sum_peer": float(np.sum(np.asarray(old.length)))}
    print(json.dumps(timing))
    if args.json:
        Path(args.json).write_text(json.dumps({"rows": rows, "timing": timing}, indent=1))


if __name__ == "__main__":
    main()
