"""Search samples per path: cost against feasible pairs and route length (solve_pairs).

    python benchmarks/bench_samples.py [CONFIG ...] [--samples 48 96 128 256] [--repeats 3]
                                       [--generations G] [--growth on|off]

For each scenario (default: the demo and Experiment 2) and each sample count: compile time,
warm solve_pairs time (median of --repeats runs after one untimed run), pairs feasible by
the plan's exact route checks (`check_pairs`) and their mean length, with domain growth on
(the default). The search's terrain view is the sound per-segment bound, so more samples
only make it tighter.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import jax
import jax.random as jr
import numpy as np

import fdsjax
from fdsjax import ADEA, PairsProblem, solve_pairs
from fdsjax._pairs import check_pairs

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("configs", nargs="*", default=[str(ROOT / "configs" / "demo.toml"),
                                                   str(ROOT / "configs" / "experiment2.toml")])
    ap.add_argument("--samples", type=int, nargs="+", default=[48, 96, 128, 256])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--growth", choices=("on", "off"), default="on")
    ap.add_argument("--generations", type=int, default=None, help="default: the scenario's")
    args = ap.parse_args()
    print(f"jax {jax.__version__} ({jax.default_backend()}), growth {args.growth}")
    for cfg in args.configs:
        s = fdsjax.load_scenario(cfg)
        p = s.planner
        gens = args.generations or p.generations
        solver = ADEA(population=p.population, groups=p.groups)
        print(f"\n{s.name}: {s.n_uavs} x {s.n_targets} pairs, population {p.population}, "
              f"{gens} generations (derived samples: {p.samples})")
        print(f"{'samples':>8} {'compile s':>10} {'warm s':>8} {'feasible':>9} {'mean length':>12}")
        for n in args.samples:
            prob = PairsProblem.from_scenario(s, samples=n, domain_growth=args.growth == "on")
            t0 = time.perf_counter()
            run = solve_pairs.lower(prob, solver, key=jr.key(0), generations=gens).compile()
            tc = time.perf_counter() - t0
            ts = []
            for r in range(args.repeats + 1):
                t0 = time.perf_counter()
                sol = run(prob, solver, key=jr.key(0), generations=gens)
                jax.block_until_ready(sol.fitness)
                if r:
                    ts.append(time.perf_counter() - t0)
            sol = check_pairs(s, sol)
            ok = np.asarray(sol.feasible)
            mean = float(np.asarray(sol.length)[ok].mean()) if ok.any() else float("nan")
            print(f"{n:>8} {tc:10.1f} {statistics.median(ts):8.2f} {int(ok.sum()):>4}/{ok.size:<4} {mean:12.2f}")


if __name__ == "__main__":
    main()
