"""Experiment 2 (Section 5.2, Tables 4 and 5): 8 UAVs, 8 mission points, our numbers beside the paper's.

    python experiments/experiment2.py [--quick] [--seed S] [--out results/experiment2]

Plans configs/experiment2.toml with `fdsjax.plan` and writes `results.md` (Table 5 beside
ours), `results.json` (the whole plan document: every route, pair matrix and convergence
curve) and the figures in the manner of Figure 12: (a) the routes over the terrain in 3D,
(b) the top view with the threats, (c) each UAV's route cost beside the paper's SolC,
(d) the convergence curves. `--plan-dir DIR` also writes the full plan folder (plan.json,
trajectories.csv, terrain.tif, QGC missions).

Comparability: the paper's SolC is "the fitness value of each UAV to perform the
mission" and SolF their sum; our closest quantity is each assigned pair's path cost (the
Algorithm 1 range cost plus threat, terrain and turn penalties), shown as "path cost".
We also give the flown length, which is what Eq. (11)'s distance term uses here. The
readings behind the scenario (terrain, units, k, no-fly radii, ...) are in
configs/README.md; none were tuned towards the paper's numbers.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as C  # noqa: E402

import fdsjax  # noqa: E402

ROOT = C.ROOT

# Table 5 of the paper (1-based UAV -> mission point; SolC per UAV; SolF; planning time).
PAPER_SOLT = [1, 3, 4, 2, 5, 7, 8, 6]
PAPER_SOLC = [190.53, 382.03, 601.65, 382.03, 443.65, 392.71, 155.30, 139.66]
PAPER_SOLF = 1958.91
PAPER_TIME_S = 13.04


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None)
    ap.add_argument("--plan-dir", default=None, help="also write the full plan folder here")
    ap.add_argument("--force", action="store_true", help="replace an existing --plan-dir")
    args = ap.parse_args(argv)
    out = Path(args.out or ROOT / "results" / ("experiment2-quick" if args.quick else "experiment2"))

    s = fdsjax.load_scenario(ROOT / "configs" / "experiment2.toml")
    if args.quick:
        s = C.quick_scenario(s)
    m = C.machine()
    timing: dict = {}
    t0 = time.perf_counter()
    # --quick skips the exact enumeration of the 8! assignments (one compile less).
    p = fdsjax.plan(s, key=fdsjax_key(args.seed), progress=print, timing=timing,
                    exact=not args.quick)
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
    nfeas = int(np.asarray(p.pairs.feasible).sum())
    text = "\n".join(rows) + (
        f"\n\nOur Eq. (11) objective {o['total']:.2f} (distance {o['distance']:.2f} km, "
        f"time {o['time']:.3f} h, penalty {o['penalty']:.0f}); exact optimum "
        f"{o['exact_optimum'] if o['exact_optimum'] is None else round(o['exact_optimum'], 2)}; "
        f"feasible: {doc['feasible']}, "
        f"{len(doc['violations'])} violations; {nfeas} of 64 pair paths feasible as flown.\n\n"
        f"Planning time: paper {PAPER_TIME_S} s (MATLAB R2016a); ours {wall:.1f} s wall = "
        f"compile {timing['compile_s']:.1f} s + run {timing['run_s']:.1f} s (seed {args.seed}).\n"
    )
    same = int(np.sum(perm + 1 == np.asarray(PAPER_SOLT)))
    md = ["# Experiment 2: 8 UAVs, 8 mission points (Table 5, Figure 12)", "",
          __doc__.split("\n\n", 2)[2].strip(), "", "## Ours beside the paper's Table 5", "", text,
          "## Differences, in words", "",
          f"- {same} of 8 UAVs strike the same mission point as in the paper's SolT. Our "
          "assignment minimises Eq. (11) under every constraint of Eq. (12)-(24) with our readings "
          "(configs/README.md); the paper's SolC is not reproducible from its text (UAV 2 and 4 "
          "have the same SolC 382.03 for different routes).",
          "- Our path costs use the same formula for every route; the paper's SolF (1958.91) is "
          "about half of its own Figure 16 totals (~4019) for the same routes, so its SolC and "
          "Figure 16 cannot both be path costs of one kind.", "",
          C.machine_line(m), ""]
    out.mkdir(parents=True, exist_ok=True)
    figs = figures(doc, s, out, fit)
    md.append("Figures: " + ", ".join(f"![{n}]({n})" for n in figs))
    C.write_results(out, "\n".join(md) + "\n", dict(machine=m, seed=args.seed, plan=doc,
                                                     wall_s=wall, paper=dict(SolT=PAPER_SOLT, SolC=PAPER_SOLC, SolF=PAPER_SOLF, time_s=PAPER_TIME_S)))
    if args.plan_dir:
        with fdsjax.atomic_output_dir(args.plan_dir, force=args.force) as tmp:
            fdsjax.write_outputs(doc, s, tmp)
    print("\n".join(md))
    print(f"wrote {out}/")


def fdsjax_key(seed):
    import jax.random as jr

    return jr.key(seed)


def figures(doc, s, out: Path, fit) -> list[str]:
    import matplotlib.pyplot as plt

    import fdsjax.plot

    names = [q.name for q in fdsjax.plot.save_plan_figures(doc, s, out)]
    fig, ax = plt.subplots(figsize=(8, 4.5))
    x = np.arange(8)
    ax.bar(x - 0.2, fit, 0.4, label="ours: path cost of the assigned route")
    ax.bar(x + 0.2, PAPER_SOLC, 0.4, label="paper: SolC")
    ax.set_xticks(x, [f"U{i + 1}" for i in x])
    ax.set_ylabel("cost")
    ax.set_title("Figure 12c: each UAV's route cost")
    ax.legend(fontsize=8)
    names.append(C.savefig(fig, out / "fig12c_route_costs.png"))
    return names


if __name__ == "__main__":
    main()
