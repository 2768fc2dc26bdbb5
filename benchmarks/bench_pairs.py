"""Timing of solve_pairs: compile time and warm run time (median of repeated runs).

    python benchmarks/bench_pairs.py [CONFIG] [--repeats 5] [--generations G] [--samples S]

Default: configs/experiment2.toml (8 x 8 = 64 pairs, population 50, 500 generations).
Prints the machine, the compile time, every warm run and their median and spread.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time
from pathlib import Path

import jax
import jax.random as jr

import fdsjax
from fdsjax import ADEA, PairsProblem, solve_pairs

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("config", nargs="?", default=str(ROOT / "configs" / "experiment2.toml"))
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--generations", type=int, default=None)
    ap.add_argument("--samples", type=int, default=None, help="search samples per path")
    args = ap.parse_args()

    s = fdsjax.load_scenario(args.config)
    p = s.planner
    gens = args.generations or p.generations
    prob = PairsProblem.from_scenario(s, samples=args.samples)
    solver = ADEA(population=p.population, groups=p.groups)
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, jax {jax.__version__} "
          f"({jax.default_backend()}), fdsjax {fdsjax.__version__}")
    print(f"scenario {s.name}: {s.n_uavs} x {s.n_targets} pairs, population {p.population}, "
          f"{gens} generations, {prob.basis.shape[0]} search samples per path")
    t0 = time.perf_counter()
    compiled = solve_pairs.lower(prob, solver, key=jr.key(0), generations=gens).compile()
    print(f"compile: {time.perf_counter() - t0:.2f} s")
    runs = []
    for r in range(args.repeats + 1):
        t0 = time.perf_counter()
        sol = compiled(prob, solver, key=jr.key(r), generations=gens)
        jax.block_until_ready(sol.fitness)
        dt = time.perf_counter() - t0
        if r:  # the first call also transfers the inputs; not counted
            runs.append(dt)
    med = statistics.median(runs)
    print("warm runs: " + ", ".join(f"{x:.3f}" for x in runs) + " s")
    print(f"warm median: {med:.3f} s (min {min(runs):.3f}, max {max(runs):.3f}); "
          f"{s.n_uavs * s.n_targets * p.population * gens / med / 1e6:.2f} M path evaluations/s")


if __name__ == "__main__":
    main()
