"""Experiment 1 (Section 5.1, Table 2 -> Table 3, Figures 10-11): one UAV, one mission point.

    python experiments/experiment1.py [--quick] [--growth-all] [--out results/experiment1]

Reading of Re (configs/README.md, "Experiment readings"): Re = 12, 26, 39, 52 is the number
of correspondences planned in ONE run: Re copies of the U1 -> T1 pair, batched in one
`solve_pairs` call, each copy with its own key (pair p uses fold_in(key, p)). The paper's
"12 correspondences x 20 sets" and its time, linear in Re, support this reading. Each Re is
repeated 20 times with distinct run keys; every copy of every repetition is one solution.

Columns (Table 3): average time of one run (the batch of Re copies; compile excluded, shown
apart), average / optimal (lowest) / maximum path cost over the 20 x Re solutions, and the
"optimal solution" rate. The paper defines it as "the percentage of the number of times of
falling into the local optimal and the number of times currently superior to the average
cost in the total number of experiments"; we read both counts as one event, a solution whose
cost is no worse than the average cost of its Re (reaching the best basin implies that), and
also give the share within 1 % of the best cost. Feasibility is reported two ways: as flown
(the B-spline, our pair check) and with Algorithm 3's test on the key points only (outside
every radar and no-fly zone, above the terrain, under the ceiling, turns within the limit).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import equinox as eqx
import jax.numpy as jnp
import jax.random as jr
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as C  # noqa: E402

import fdsjax  # noqa: E402
import fdsjax.plot  # noqa: E402

# Table 3 of the paper.
PAPER = {12: (16.29, 603.49, 600.92, 635.49, 91), 26: (28.37, 606.63, 603.12, 637.01, 85),
         39: (40.95, 607.98, 602.93, 640.18, 82), 52: (55.22, 611.32, 606.10, 846.06, 76)}


def tile(problem, re: int):
    """Re copies of the scenario's single UAV (its start and speed) against its one target.

    With domain growth, every copy gets what the pair gets when planned alone: each copy
    that is infeasible after the first search is re-searched in every rung of the ladder
    (``growth_batch = Re``: Re x 3 rung searches, in 3 growth stages of Re slots)."""
    tiled = eqx.tree_at(lambda p: (p.starts, p.vmax), problem,
                        (jnp.repeat(problem.starts, re, axis=0), jnp.repeat(problem.vmax, re)))
    return dataclasses.replace(tiled, growth_batch=re)


def keypoint_test(problem, sol):
    """Algorithm 3's test on the key points only: [N, M] bool."""
    kp = sol.key_points  # [N, M, K, 3]
    flat = kp.reshape(-1, 3)
    radar, nofly = problem.threats.inside_any(flat)
    ground = problem.terrain.height(flat[:, :2])
    ok = ~radar & ~nofly & (flat[:, 2] >= ground) & (flat[:, 2] <= problem.ceiling + 1e-4)
    ok = ok.reshape(kp.shape[:-1]).all(axis=-1)
    return ok & (sol.report.max_turn_deg <= problem.weights.max_turn_deg + 1e-3)


def run_way(s, res, reps, gens, solver, label):
    base = fdsjax.PairsProblem.from_scenario(s)
    rows, raw = [], {}
    for re in res:
        prob = tile(base, re)
        keys = [jr.key(1000 * re + r) for r in range(reps)]
        compiled, t_compile = C.compile_aot(fdsjax.solve_pairs, prob, solver, key=keys[0],
                                            generations=gens)
        costs, lengths, flown, kpt, times, hist, rungs = [], [], [], [], [], [], []
        for k in keys:
            sol, dt = C.timed(compiled, prob, solver, key=k, generations=gens)
            times.append(dt)
            costs.append(np.asarray(sol.fitness)[:, 0])
            lengths.append(np.asarray(sol.length)[:, 0])
            flown.append(np.asarray(sol.feasible)[:, 0])
            kpt.append(np.asarray(keypoint_test(prob, sol))[:, 0])
            hist.append(np.asarray(sol.history)[:, 0].mean(axis=0))
            rungs.append(np.asarray(sol.rung)[:, 0])
        last = sol
        c = np.concatenate(costs)
        avg = float(c.mean())
        rows.append([f"Re = {re}", reps, float(np.mean(times)), avg, float(c.min()), float(c.max()),
                     f"{100 * np.mean(c <= avg):.0f}%", f"{100 * np.mean(c <= 1.01 * c.min()):.0f}%",
                     f"{100 * np.mean(np.concatenate(flown)):.0f}%",
                     f"{100 * np.mean(np.concatenate(kpt)):.0f}%", f"{t_compile:.1f}"])
        raw[str(re)] = dict(seeds=[1000 * re + r for r in range(reps)], cost=np.stack(costs),
                            length=np.stack(lengths), feasible_flown=np.stack(flown),
                            feasible_keypoints=np.stack(kpt), rung=np.stack(rungs),
                            run_s=times, compile_s=t_compile,
                            mean_history=np.stack(hist).mean(axis=0),
                            # the last run's routes, for the figures (smallest Re only)
                            **(dict(example_key_points=np.asarray(last.key_points)[:, 0],
                                    example_trajectory=np.asarray(last.trajectory)[:, 0])
                               if re == min(res) else {}))
    return label, rows, raw


def growth_note(raw: dict, paper_way: dict) -> str:
    """With domain growth, every copy infeasible after the first search is re-searched in
    every rung (`tile`); what that gave, and its time against the paper's reading's."""
    parts = []
    for re, r in raw.items():
        flown = 100 * float(np.mean(r["feasible_flown"]))
        rung = np.asarray(r["rung"])
        t, t0 = float(np.mean(r["run_s"])), float(np.mean(paper_way[re]["run_s"]))
        parts.append(f"Re = {re}: {flown:.0f}% feasible as flown, {100 * np.mean(rung > 0):.0f}% "
                     f"from a wider rung, {t:.2f} s per run ({t / t0:.1f}x the paper's reading)")
    return ("- With domain growth, every copy that is infeasible after the first search is "
            "re-searched in each of the 3 wider rungs (growth_batch = Re, as for the pair "
            "planned alone), and keeps the shortest feasible route among them: "
            + "; ".join(parts) + ". This way runs up to 4 DEs per copy instead of 1 (the time "
            "ratio above is measured, and also holds the growth stages' own work and any change "
            "of load between the two ways), so by default it runs at the smallest Re only; "
            "`--growth-all` runs every Re.")


def figures(s, out: Path, raw: dict) -> list[str]:
    import matplotlib.pyplot as plt

    names = []
    first = next(iter(raw.values()))
    re0 = min(first, key=int)
    ex = first[re0]
    routes = [(0, 0, t) for t in ex["example_trajectory"]]
    ax = fdsjax.plot.scenario_3d(s, routes, title=f"Experiment 1: Re = {re0} routes of one run "
                                                  "(Figure 10)")
    kp = ex["example_key_points"].reshape(-1, 3)
    ax.scatter(*kp.T, color="red", s=8, zorder=20)
    names.append(C.savefig(ax.figure, out / "fig10_routes_3d.png"))
    ax = fdsjax.plot.scenario_top(s, routes, title=f"Experiment 1: Re = {re0}, top view")
    ax.scatter(*kp[:, :2].T, color="red", s=8, zorder=20)
    names.append(C.savefig(ax.figure, out / "fig10_routes_top.png"))
    fig, axs = plt.subplots(1, len(raw), figsize=(6 * len(raw), 4.5), squeeze=False)
    for ax, (label, r) in zip(axs[0], raw.items()):
        data = [np.asarray(r[k]["cost"]).ravel() for k in r]
        ax.boxplot(data)
        ax.set_xticks(range(1, len(data) + 1), [f"Re={k}" for k in r])
        ax.set_ylabel("path cost")
        ax.set_title(f"Figure 11: cost of every solution ({label})")
        ax.grid(alpha=0.3)
    names.append(C.savefig(fig, out / "fig11_stability.png"))
    return names


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="tiny sizes (the test's smoke run)")
    ap.add_argument("--growth-all", action="store_true",
                    help="run the domain-growth way at every Re (default: Re = 12 only)")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    out = Path(args.out or C.ROOT / "results" / ("experiment1-quick" if args.quick else "experiment1"))
    s = fdsjax.load_scenario(C.ROOT / "configs" / "experiment1.toml")
    m = C.machine()
    if args.quick:
        s = C.quick_scenario(s)
        res, reps = (2,), 2
    else:
        res, reps = tuple(PAPER), 20
    p = s.planner
    solver = fdsjax.make_solver(p.algorithm, population=p.population, groups=p.groups, F=p.F, CR=p.CR)
    # The growth way (ours, not the paper's) costs up to 4 DEs per copy: by default it runs at
    # the smallest Re only, so the script fits its 10 minutes; --growth-all runs every Re.
    grow_res = res if (args.growth_all or args.quick) else res[:1]
    ways = [("paper's reading", s)]
    if hasattr(p, "domain_growth"):
        grow = dataclasses.replace(s, planner=dataclasses.replace(p, domain_growth=not p.domain_growth))
        ways.append((f"domain_growth = {str(not p.domain_growth).lower()}", grow))
        ways[0] = (f"domain_growth = {str(p.domain_growth).lower()} (paper's reading)", s)
    header = ["Re", "repetitions", "average time (s)", "average cost", "optimal cost",
              "maximum cost", "optimal solution (<= average)", "within 1% of best",
              "feasible as flown", "feasible by Alg. 3 key-point test", "compile (s)"]
    md = ["# Experiment 1: stability of FDS-ADEA on one UAV-mission-point pair (Table 3)", "",
          __doc__.split("\n\n", 2)[2].strip(), "",
          f"Settings: {p.algorithm}, population {p.population}, {p.generations} generations, "
          f"Pa = {list(p.pa)}, {p.samples} search samples, configs/experiment1.toml.", ""]
    raw = {}
    data = dict(machine=m, settings=dataclasses.asdict(p), ways={})
    for label, sc in ways:
        label, rows, r = run_way(sc, grow_res if sc.planner.domain_growth else res, reps,
                                 p.generations, solver, label)
        raw[label] = r
        data["ways"][label] = dict(rows=rows, raw=r)
        md += [f"## Ours, {label}", "", C.md_table(header, rows), ""]
    prow = [[f"Re = {k}", 20, v[0], v[1], v[2], v[3], f"{v[4]}%"] for k, v in PAPER.items()]
    md += ["## Paper, Table 3", "", C.md_table(header[:7], prow), ""]
    first = next(iter(raw.values()))
    rmeans = {k: float(np.mean(v["cost"])) for k, v in first.items()}
    spread = max(rmeans.values()) - min(rmeans.values())
    tpc = {k: float(np.mean(v["run_s"])) / int(k) for k, v in first.items()}
    md += ["## Differences, in words", "",
           f"- Costs are our path cost (Algorithm 1's range cost + threat, terrain and turn "
           f"penalties) on the paper's nominal km; the paper's are ~600. Across Re our average "
           f"cost varies by {spread:.2f} (paper: 7.83); per-copy time is "
           + ", ".join(f"{1000 * v:.1f} ms (Re = {k})" for k, v in tpc.items())
           + "; the run time grows with Re as in the paper ("
           + ", ".join(f"{float(np.mean(v['run_s'])):.2f} s" for v in first.values())
           + " here against " + ", ".join(f"{PAPER[int(k)][0]} s" for k in first if int(k) in PAPER)
           + " there).",
           "- The paper's optimal-solution rate falls from 91% to 76% with Re; ours is computed "
           "per solution, so it has no reason to depend on Re (the copies are independent).",
           "- Feasibility as flown and by the key-point test differ when the spline between "
           "feasible key points cuts a threat or the terrain: with the paper's Pa = [10, 10, 5] "
           "every box lies along the straight U1 -> T1 line; the key points can sit outside every "
           "threat while the spline between them still cuts one (issue 5's domain growth widens "
           "the boxes where that happens)."]
    grown = [label for label, sc in ways if sc.planner.domain_growth]
    if grown:
        md += [growth_note(raw[grown[0]], first)]
    C.finish(out, md + [""], data,
             lambda o: "Figures: " + ", ".join(f"![{n}]({n})" for n in figures(s, o, raw)))
    print(f"wrote {out}/")


if __name__ == "__main__":
    main()
