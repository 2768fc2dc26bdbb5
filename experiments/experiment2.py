"""Experiment 2 (Section 5.2, Tables 4 and 5): 8 UAVs, 8 mission points, our numbers beside the paper's.

    python experiments/experiment2.py [--seed S] [--out results/experiment2]

Plans configs/experiment2.toml with `fdsjax.plan`, writes the full plan folder (plan.json,
trajectories, figures, missions) and `table5.md`, and prints Table 5 beside ours.

Comparability: the paper's SolC is "the fitness value of each UAV to perform the
mission" and SolF their sum; our closest quantity is each assigned pair's path cost (the
Algorithm 1 range cost plus threat, terrain and turn penalties), shown as "path cost".
We also give the flown length, which is what Eq. (11)'s distance term uses here. The
readings behind the scenario (terrain, units, k, no-fly radii, ...) are in
configs/README.md; none were tuned towards the paper's numbers.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import jax.random as jr
import numpy as np

import fdsjax

ROOT = Path(__file__).resolve().parents[1]

# Table 5 of the paper (1-based UAV -> mission point; SolC per UAV; SolF; planning time).
PAPER_SOLT = [1, 3, 4, 2, 5, 7, 8, 6]
PAPER_SOLC = [190.53, 382.03, 601.65, 382.03, 443.65, 392.71, 155.30, 139.66]
PAPER_SOLF = 1958.91
PAPER_TIME_S = 13.04


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=str(ROOT / "results" / "experiment2"))
    ap.add_argument("--force", action="store_true")
    args = ap.parse_args()

    s = fdsjax.load_scenario(ROOT / "configs" / "experiment2.toml")
    timing: dict = {}
    t0 = time.perf_counter()
    p = fdsjax.plan(s, key=jr.key(args.seed), progress=print, timing=timing)
    doc = fdsjax.plan_document(p, s, timing=timing)
    wall = time.perf_counter() - t0
    perm = np.asarray(p.perm)
    fit = np.asarray(p.pairs.fitness)[np.arange(8), perm]
    rows = ["| UAV | paper SolT | ours | paper SolC | our path cost | our flown length (km) |",
            "| --- | --- | --- | --- | --- | --- |"]
    for i in range(8):
        rows.append(f"| {i + 1} | {PAPER_SOLT[i]} | {perm[i] + 1} | {PAPER_SOLC[i]:.2f} | "
                    f"{fit[i]:.2f} | {float(p.length[i]):.2f} |")
    rows.append(f"| sum | | | {PAPER_SOLF:.2f} (SolF) | {fit.sum():.2f} | {float(np.sum(p.length)):.2f} |")
    o = doc["objective"]
    text = "\n".join(rows) + (
        f"\n\nOur Eq. (11) objective {o['total']:.2f} (distance {o['distance']:.2f} km, "
        f"time {o['time']:.3f} h, penalty {o['penalty']:.0f}); exact optimum "
        f"{o['exact_optimum']:.2f}; feasible: {doc['feasible']}, "
        f"{len(doc['violations'])} violations.\n"
        f"Planning time: paper {PAPER_TIME_S} s (MATLAB R2016a); ours {wall:.1f} s wall = "
        f"compile {timing['compile_s']:.1f} s + run {timing['run_s']:.1f} s "
        f"(seed {args.seed}, this machine).\n"
    )
    print(text)
    with fdsjax.atomic_output_dir(args.out, force=args.force) as tmp:
        fdsjax.write_outputs(doc, s, tmp)
        (tmp / "table5.md").write_text(text)
    print(f"wrote {args.out}/")


if __name__ == "__main__":
    main()
