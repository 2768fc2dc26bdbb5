"""fdsjax (DE + gradient polish) against OMPL on single-UAV routes between cylinders.

    pip install -e .[bench]        # the ompl wheel
    python benchmarks/bench_ompl.py [--seeds 5] [--time 1.0] [--key-points 5] [--refine 8] [--json out.json]

Scenarios: one UAV over flat ground, start (5, 30) to goal (95, 30) km at 1 km height, tall
no-fly cylinders (above the ceiling, so the height band never binds and every route's length
is at least the 2D shortest path around the discs: the floor, `tests/oracle.py`). fdsjax:
`solve_pairs` (ADEA, population 30, 100 generations, `--key-points` key points, default 5,
the planner's: configs/README.md, reading 26) then `polish` with the settings ``POLISH`` (the
DE's start and the 2**3 left/right starts around the three obstacles nearest the line, 90
BFGS steps in 3 penalty stages on 40 of the 200 report samples, then 20 steps on all 200 for
the best start), then `plan()`'s post-assignment refinement of the route on `--refine` times
the key points (`fdsjax._refine.refine_assigned`, default 8 as ``planner.refine_factor``; 1:
none), its float64 checks included. Search time = warm wall time of all three (the DE and
the polish one jitted call); the compile (first call) is reported apart. OMPL 2.0.1, in the same process: Informed RRT* in the plane, the same
discs as invalid states (a state is valid when it lies outside every disc), motion checks
every 0.05 % of the space extent, `--time` seconds of planning, then the path simplifier;
its time is the wall time of both. Lengths of both are checked against the floor; medians
over seeds, and every seed's gap.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from pathlib import Path

import jax
import jax.random as jr
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
from oracle import shortest_path_around_discs  # noqa: E402

from fdsjax import ADEA, PairsProblem, Scenario, polish, solve_pairs  # noqa: E402
from fdsjax._refine import refine_assigned  # noqa: E402

LAYOUTS = {
    "one": [(50, 30.5, 10)],
    "gate": [(40, 38, 7), (40, 20, 7), (70, 30, 9)],
    "three": [(30, 32, 8), (55, 24, 7), (75, 35, 6)],
}
START, GOAL, BOX = (5.0, 30.0), (95.0, 30.0), (0.0, 100.0, 0.0, 60.0)


#: The polish settings of this benchmark (`polish`'s own arguments, which a user passes the
#: same way): the left/right starts, because the floor needs the route on the right side of
#: every cylinder, and the coarse-to-fine descent, which keeps the search short.
POLISH = dict(steps=90, stages=3, starts=1, sides=3, coarse=40, refine=20, keep=1)
#: The DE's budget for one route (a population of 30 for 100 generations).
DE = dict(population=30, generations=100)


def scenario(discs, key_points: int = 5, refine: int = 8) -> Scenario:
    return Scenario.from_dict({
        "name": "cylinders", "unit": "km",
        "terrain": {"source": "flat", "height": 0.0, "fit_box": list(BOX)},
        "uav": [{"start": [*START, 1], "max_range": 500, "speed": [20, 30], "max_time": 10,
                 "payload": 1}],
        "target": [{"position": [*GOAL, 1]}],
        "nofly": [{"center": [x, y], "radius": r, "height": 100} for x, y, r in discs],
        "planner": {"population": DE["population"], "generations": DE["generations"],
                    "key_points": key_points, "groups": 5, "refine_factor": refine,
                    "pa": [10, 15, 2], "aux_offset": [1, 0, 0], "ceiling": 50},
    })


def fdsjax_runs(discs, seeds, key_points=5, refine=8):
    """[(length, warm search s)] per seed, and the compile (first call) time in s."""
    s = scenario(discs, key_points, refine)
    prob = PairsProblem.from_scenario(s)
    solver = ADEA(population=DE["population"], groups=5)
    search = jax.jit(lambda k: polish(prob, solve_pairs(prob, solver, key=k,
                                                        generations=DE["generations"]),
                                      **POLISH)[0])
    perm = np.zeros(1, np.int32)

    def run(k):
        pairs = jax.block_until_ready(search(k))
        if refine > 1:
            out, _, _ = refine_assigned(s, prob, pairs, perm, factor=refine)
            if out is not None:
                return float(out["length"][0])
        return float(pairs.length[0, 0])

    t0 = time.perf_counter()
    run(jr.key(10_000))  # compile (a key no seed uses)
    compile_s = time.perf_counter() - t0
    out = []
    for seed in seeds:
        t0 = time.perf_counter()
        L = run(jr.key(seed))
        out.append((L, time.perf_counter() - t0))
    return out, compile_s


def ompl_runs(discs, seeds, budget, *, start=START, goal=GOAL, box=BOX, planner="InformedRRTstar"):
    """[(length, s)] per seed: OMPL's `planner` (a class of ``ompl.geometric``) from `start` to
    `goal` in the 2-D `box` (xmin, xmax, ymin, ymax) around the `discs` (inf: no path found)."""
    from ompl import base as ob
    from ompl import geometric as og
    from ompl import util as ou

    ou.setLogLevel(ou.LOG_NONE)
    out = []
    for seed in seeds:
        ou.RNG.setSeed(seed + 1)
        space = ob.RealVectorStateSpace(2)
        b = ob.RealVectorBounds(2)
        b.setLow(0, box[0]); b.setHigh(0, box[1]); b.setLow(1, box[2]); b.setHigh(1, box[3])
        space.setBounds(b)
        ss = og.SimpleSetup(space)
        ss.setStateValidityChecker(lambda st: all(
            math.hypot(st[0] - x, st[1] - y) >= r for x, y, r in discs))
        ss.getSpaceInformation().setStateValidityCheckingResolution(0.0005)
        s0, g0 = space.allocState(), space.allocState()
        s0[0], s0[1] = start
        g0[0], g0[1] = goal
        ss.setStartAndGoalStates(s0, g0)
        si = ss.getSpaceInformation()
        ss.setPlanner(getattr(og, planner)(si))
        obj = ob.PathLengthOptimizationObjective(si)
        ss.getProblemDefinition().setOptimizationObjective(obj)
        t0 = time.perf_counter()
        solved = ss.solve(budget)
        ss.simplifySolution()
        dt = time.perf_counter() - t0
        if not solved or not ss.haveExactSolutionPath():  # an approximate path misses the goal
            out.append((math.inf, dt))
            continue
        path = ss.getSolutionPath()
        pts = np.array([[path.getState(k)[0], path.getState(k)[1]] for k in range(path.getStateCount())])
        out.append((float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum()), dt))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--time", type=float, default=1.0)
    ap.add_argument("--no-ompl", action="store_true")
    ap.add_argument("--key-points", type=int, default=5)
    ap.add_argument("--refine", type=int, default=8)
    ap.add_argument("--layouts", nargs="+", default=list(LAYOUTS))
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    seeds = list(range(args.seeds))
    rows = []
    print(f"fdsjax: DE {DE}, then polish {POLISH}, {args.key_points} key points, refined "
          f"x{args.refine}; "
          f"OMPL: Informed RRT* {args.time} s + simplify; {len(seeds)} seeds")
    print("layout  floor_km  fdsjax_median_km (gap %, worst gap %, median search s, compile s)  "
          "ompl_median_km (gap %, median s)  | fdsjax gap % per seed")
    for name in args.layouts:
        discs = LAYOUTS[name]
        floor = shortest_path_around_discs(START, GOAL, discs)
        f, compile_s = fdsjax_runs(discs, seeds, args.key_points, args.refine)
        o = [] if args.no_ompl else ompl_runs(discs, seeds, args.time)
        fl = [x for x, _ in f]
        gap = lambda x, f0=floor: 100 * (x / f0 - 1)
        row = {"layout": name, "key_points": args.key_points, "refine": args.refine,
               "de": DE, "polish": POLISH,
               "floor": floor, "fdsjax_lengths": fl, "fdsjax_times": [t for _, t in f],
               "fdsjax_gaps_pct": [gap(x) for x in fl],
               "fdsjax_median": statistics.median(fl),
               "fdsjax_worst_gap_pct": gap(max(fl)),
               "fdsjax_median_s": statistics.median(t for _, t in f),
               "fdsjax_compile_s": compile_s}
        if o:
            ol = [x for x, _ in o]
            row |= {"ompl_lengths": ol, "ompl_times": [t for _, t in o],
                    "ompl_median": statistics.median(ol),
                    "ompl_median_s": statistics.median(t for _, t in o)}
        rows.append(row)
        line = (f"{name:6s}  {floor:8.4f}  {row['fdsjax_median']:.4f} ({gap(row['fdsjax_median']):.4f} %, "
                f"{row['fdsjax_worst_gap_pct']:.4f} %, {row['fdsjax_median_s']:.2f} s, {compile_s:.1f} s)")
        if o:
            line += f"  {row['ompl_median']:.4f} ({gap(row['ompl_median']):.4f} %, {row['ompl_median_s']:.2f} s)"
        line += "  | " + " ".join(f"{g:.4f}" for g in row["fdsjax_gaps_pct"])
        print(line, flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
