"""Experiment 4 (Section 5.4, Table 8 -> Figure 16): FDS-ADEA against its peers.

    python experiments/experiment4.py [--quick] [--seeds 30] [--out results/experiment4]

The five solvers of fdsjax's family on Experiment 2's scenario (configs/experiment4.toml,
the same scenario with Table 8's settings pinned), the same objective (the pair path cost)
and budget: population 50, 500 generations, i.e. 50 x 501 fitness evaluations per route
(the initial population, drawn for every solver by the same Algorithm 3 sampler, plus one
evaluation per individual per generation), 30 seeds each:

- FDS-ADEA: ADEA (Alg. 4, Table 1) in the feasible domain space;
- FS-ADEA: the same ADEA over the full scenario box (`domain = "full"`);
- MSFDE: SaDE-style multi-strategy DE, F ~ N(0.8, 0.3), CR ~ N(CRm, 0.1), CRm from 0.25;
- MOGA: real-coded Fonseca-Fleming GA, crossover 0.7, mutation 0.3;
- DE/rand/1/bin: classic DE, F = 0.4, CR = 0.5 (Table 8's FDS-ADEA row, P_c / S_c).

Reading (configs/README.md, "Experiment readings"): Figure 16 gives the "average cost of
UAVs performing each mission point"; the routes are those of the paper's own assignment
(Table 5's SolT: UAV i strikes mission point SolT_i), so every solver plans the same 8
routes and the comparison is of route planning alone. A run's total is the sum of its 8
route costs. All 30 seeds x 8 routes of one solver run in one compiled, vmapped call; its
time is reported per seed (call time / seeds), compile apart.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import jax.numpy as jnp
import jax.random as jr
import numpy as np
from scipy import stats

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as C  # noqa: E402

import fdsjax  # noqa: E402

# Figure 16 (right table): mission 1..8 average costs, then time (s).
PAPER = {
    "FDS-ADEA": ([284.35, 564.65, 720.40, 589.34, 490.95, 542.18, 464.22, 363.29], 15.02),
    "MSFDE": ([294.57, 568.31, 717.86, 598.44, 494.17, 570.10, 458.58, 403.10], 65.80),
    "MOGA": ([318.12, 571.4, 729.29, 601.50, 503.11, 555.89, 482.27, 376.42], 187.78),
    "FS-ADEA": ([315.66, 650.21, 953.43, 766.61, 562.86, 679.52, 483.57, 397.81], 343.93),
}
ALGOS = ("FDS-ADEA", "FS-ADEA", "MSFDE", "MOGA", "DE/rand/1")
# --quick (the smoke test) runs two: ADEA's code path and the multi-objective one.
QUICK_ALGOS = ("FDS-ADEA", "MOGA")


def solver_for(name, p):
    if name in ("FDS-ADEA", "FS-ADEA"):
        return fdsjax.make_solver("adea", population=p.population, groups=p.groups), (
            "full" if name == "FS-ADEA" else "fds")
    table8 = {"MSFDE": ("msfde", 0.8, 0.25), "MOGA": ("moga", 0.3, 0.7),
              "DE/rand/1": ("de", p.F, p.CR)}[name]
    return fdsjax.make_solver(table8[0], population=p.population, F=table8[1], CR=table8[2]), "fds"


def effect(a, b):
    """Vargha-Delaney A12: P(a < b) + P(a = b) / 2 (chance FDS-ADEA's total is lower)."""
    a, b = np.asarray(a)[:, None], np.asarray(b)[None, :]
    return float(np.mean(a < b) + 0.5 * np.mean(a == b))


def main(argv=None) -> None:
    args, out, s = C.start(__doc__, "experiment4", argv, seeds=30, quick_seeds=3)
    algos = QUICK_ALGOS if args.quick else ALGOS
    p, m = s.planner, C.machine()
    uav, tgt = C.table5_routes(s)
    seeds = list(range(args.seeds))
    keys = jnp.stack([jr.key_data(jr.key(1000 + k)) for k in seeds])
    res = {}
    for name in algos:
        solver, domain = solver_for(name, p)
        base = fdsjax.PairsProblem.from_scenario(s, domain=domain)
        call = C.routes_call(base, solver, p.generations, uav, tgt)
        pas = jnp.asarray([p.pa], jnp.float32)
        k = jr.wrap_key_data(keys)
        compiled, t_c = C.compile_aot(call, pas, k)
        r, t = C.timed(compiled, pas, k)
        r = {a: np.asarray(v)[0] for a, v in r.items()}  # [S, R, ...]
        res[name] = dict(cost=r["cost"], feasible=r["feasible"], length=r["length"],
                         history=r["history"].sum(axis=1).mean(axis=0),
                         trajectory=r["trajectory"][0], compile_s=t_c, call_s=t,
                         per_seed_s=t / len(seeds), evaluations_per_route=p.population * (p.generations + 1))
        print(f"{name}: total {r['cost'].sum(1).mean():.2f} +- {r['cost'].sum(1).std():.2f}, "
              f"{t:.1f} s for {len(seeds)} seeds (compile {t_c:.1f} s)")
    order = np.argsort(tgt)  # route index of mission point 0..7
    header = ["mission point"] + [f"{a} ours" for a in algos] + [f"{a} paper" for a in PAPER]
    rows = []
    for j in range(8):
        rows.append([f"T{j + 1}"] + [float(res[a]["cost"][:, order[j]].mean()) for a in algos]
                    + [PAPER[a][0][j] for a in PAPER])
    rows.append(["total (mean of run totals)"] + [float(res[a]["cost"].sum(1).mean()) for a in algos]
                + [float(np.sum(PAPER[a][0])) for a in PAPER])
    rows.append(["total, std over seeds"] + [float(res[a]["cost"].sum(1).std(ddof=1)) if len(seeds) > 1 else 0.0 for a in algos]
                + ["-"] * len(PAPER))
    rows.append(["routes feasible as flown"] + [f"{100 * res[a]['feasible'].mean():.0f}%" for a in algos]
                + ["-"] * len(PAPER))
    rows.append(["time per seed (s)"] + [res[a]["per_seed_s"] for a in algos] + [PAPER[a][1] for a in PAPER])
    rows.append(["compile (s)"] + [res[a]["compile_s"] for a in algos] + ["-"] * len(PAPER))
    fds = res["FDS-ADEA"]["cost"].sum(1)
    trows, tests = [], {}
    for a in algos[1:]:
        other = res[a]["cost"].sum(1)
        z, pv = stats.ranksums(fds, other)
        a12 = effect(fds, other)
        tests[a] = dict(z=float(z), p=float(pv), r=float(z / np.sqrt(len(fds) + len(other))), A12=a12)
        trows.append([f"FDS-ADEA vs {a}", float(fds.mean()), float(other.mean()), f"{z:.2f}",
                      f"{pv:.2e}", f"{tests[a]['r']:.2f}", f"{a12:.2f}"])
    ttable = C.md_table(["comparison", "FDS-ADEA mean total", "peer mean total", "rank-sum z",
                         "p-value", "effect r = z/sqrt(n)", "A12 = P(FDS-ADEA lower)"], trows)
    figs = figures(s, out, res, uav, tgt)
    best = min(algos, key=lambda a: res[a]["cost"].sum(1).mean())
    mean = {a: float(res[a]["cost"].sum(1).mean()) for a in algos}
    fs = "FS-ADEA" in res
    t_ratio = res["FDS-ADEA"]["per_seed_s"] / res["FS-ADEA"]["per_seed_s"] if fs else float("nan")
    claim1 = (bool(fs and fds.mean() < mean["FS-ADEA"] and tests["FS-ADEA"]["p"] < 0.05),
              bool(fs and t_ratio < 0.9))
    beats = {a: bool(fds.mean() < mean[a] and tests[a]["p"] < 0.05)
             for a in ("MSFDE", "MOGA") if a in res}
    claim2 = len(beats) == 2 and all(beats.values())
    feas = {a: 100 * float(res[a]["feasible"].mean()) for a in algos}
    fs_line = (f"- Claim 1 (the feasible domain beats the full space), in cost (lower mean total, "
               f"p < 0.05): {'confirmed' if claim1[0] else 'not confirmed'} ({fds.mean():.2f} vs "
               f"{mean['FS-ADEA']:.2f}; routes feasible as flown "
               f"{feas['FDS-ADEA']:.0f}% vs {feas['FS-ADEA']:.0f}%); in time (at least 10% faster): "
               f"{'confirmed' if claim1[1] else 'not confirmed'} ({res['FDS-ADEA']['per_seed_s']:.2f} s vs "
               f"{res['FS-ADEA']['per_seed_s']:.2f} s per seed, ratio {t_ratio:.2f}: both do the same "
               "number of evaluations, so time can differ only through the cost of one evaluation)."
               ) if fs else "- Claim 1: FS-ADEA not run (--quick)."
    c2_line = (f"- Claim 2 (ADEA beats MSFDE and MOGA at equal budget: lower mean total, p < 0.05): "
               f"{'confirmed' if claim2 else 'not confirmed'}: "
               + ", ".join(f"vs {a} {'yes' if v else 'no'} (p = {tests[a]['p']:.2g})"
                           for a, v in beats.items()) + ".")
    md = ["# Experiment 4: FDS-ADEA against FS-ADEA, MSFDE, MOGA and DE/rand/1 (Figure 16)", "",
          __doc__.split("\n\n", 2)[2].strip(), "",
          f"Settings: population {p.population}, {p.generations} generations, {len(seeds)} seeds "
          f"({seeds[0]}..{seeds[-1]} as jr.key(1000 + seed)), Pa = {list(p.pa)}, "
          f"{p.population * (p.generations + 1)} fitness evaluations per route for every solver.", "",
          "## Average cost per mission point and in total, ours beside the paper's", "",
          C.md_table(header, rows), "",
          "## Wilcoxon rank-sum test of the run totals (scipy.stats.ranksums)", "", ttable, "",
          "## Differences, in words", "",
          f"- Lowest mean total here: {best}. The paper's order is FDS-ADEA < MSFDE < MOGA < FS-ADEA.",
          fs_line,
          c2_line,
          "- Where a route cannot be feasible inside its domain (radar or no-fly zone across the "
          "straight line with Pa too small to go round), every DE ends at the same penalised "
          "optimum, which is why the DE variants agree to within a few units per route.",
          "- The paper's times (15 to 344 s) differ by more than 20x between solvers at an equal "
          "budget; here every solver does the same number of evaluations and the slowest takes "
          f"{max(r['per_seed_s'] for r in res.values()) / min(r['per_seed_s'] for r in res.values()):.1f}x "
          "the time of the fastest (MOGA's Pareto ranking and niche counts are O(NP^2) per "
          "generation).",
          "", C.machine_line(m), "",
          "Figures: " + ", ".join(f"![{n}]({n})" for n in figs)]
    data = dict(machine=m, settings=dataclasses.asdict(p), seeds=[1000 + k for k in seeds],
                routes=dict(uav=uav, target=tgt), paper=PAPER, tests=tests,
                claims=dict(claim1_cost=claim1[0], claim1_time=claim1[1], claim2=claim2,
                            beats=beats, time_ratio_fds_over_fs=t_ratio),
                results={a: {k: v for k, v in r.items() if k != "trajectory"} for a, r in res.items()})
    C.write_results(out, "\n".join(md) + "\n", data)
    print("\n".join(md))


def figures(s, out: Path, res, uav, tgt):
    import matplotlib.pyplot as plt

    import fdsjax.plot

    out.mkdir(parents=True, exist_ok=True)
    names = []
    ax = fdsjax.plot.convergence({a: r["history"] for a, r in res.items()},
                                 title="Convergence: sum of the 8 route costs, mean over seeds",
                                 ylabel="best total path cost")
    names.append(C.savefig(ax.figure, out / "convergence.png"))
    fig, ax = plt.subplots(figsize=(10, 5))
    order = np.argsort(tgt)
    w = 0.8 / len(res)
    for n, (a, r) in enumerate(res.items()):
        ax.bar(np.arange(8) + n * w, r["cost"][:, order].mean(0), w, label=a)
    ax.set_xticks(np.arange(8) + 0.4 - w / 2, [f"T{j + 1}" for j in range(8)])
    ax.set_ylabel("average route cost")
    ax.set_title("Figure 16: average cost per mission point")
    ax.legend(fontsize=8)
    names.append(C.savefig(fig, out / "fig16_cost_per_mission.png"))
    fig, ax = plt.subplots(figsize=(8, 5))
    ax.boxplot([r["cost"].sum(1) for r in res.values()])
    ax.set_xticks(range(1, len(res) + 1), list(res))
    ax.set_ylabel("run total (8 routes)")
    ax.set_title("Run totals over seeds")
    names.append(C.savefig(fig, out / "totals_boxplot.png"))
    for a in [a for a in ("FDS-ADEA", "FS-ADEA") if a in res]:
        routes = [(int(i), int(j), t) for i, j, t in zip(uav, tgt, res[a]["trajectory"])]
        ax = fdsjax.plot.scenario_3d(s, routes, title=f"{a}: seed 0 routes")
        names.append(C.savefig(ax.figure, out / f"routes_{a.lower()}.png"))
    return names


if __name__ == "__main__":
    main()
