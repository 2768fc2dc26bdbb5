"""Experiment 3 (Section 5.3, Table 6 -> Table 7, Figure 13): the feasible-domain size Pa.

    python experiments/experiment3.py [--quick] [--seeds 10] [--out results/experiment3]

Pa I-IV of Table 6 on Experiment 2's scenario (configs/experiment3.toml), population 50,
500 generations, 10 repetitions; all four Pa and all repetitions run in ONE compiled call,
vmapped over Pa and seeds (and over the routes). A plan's cost is the sum of its 8 assigned
route costs (Table 7's scale: 4073-4625). Reading (configs/README.md, "Experiment readings"):
the assignment is the paper's own (Table 5's SolT), so that Pa changes the routes alone and
not which UAV strikes which point; the same routes as Experiment 4. "Poor key points" (claim
4) are counted as routes that are not feasible as flown, beside the cost statistics.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import jax.numpy as jnp
import jax.random as jr
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as C  # noqa: E402

import fdsjax  # noqa: E402

PAS = {"I": (10, 10, 5), "II": (10, 15, 5), "III": (15, 15, 5), "IV": (15, 20, 5)}
# Table 7: time (s), optimal, average, maximum cost.
PAPER = {"I": (15, 4073.39, 4146.71, 4214.45), "II": (16, 4054.66, 4152.13, 4179.47),
         "III": (15, 4218.28, 4381.72, 4419.61), "IV": (15, 4238.02, 4292.91, 4625.65)}


def main(argv=None) -> None:
    args, out, s = C.start(__doc__, "experiment3", argv, seeds=10, quick_seeds=2)
    p, m = s.planner, C.machine()
    uav, tgt = C.table5_routes(s)
    solver = fdsjax.make_solver(p.algorithm, population=p.population, groups=p.groups, F=p.F, CR=p.CR)
    base = fdsjax.PairsProblem.from_scenario(s)
    call = C.routes_call(base, solver, p.generations, uav, tgt)
    pas = jnp.asarray(list(PAS.values()), jnp.float32)
    seeds = [2000 + k for k in range(args.seeds)]
    keys = jr.wrap_key_data(jnp.stack([jr.key_data(jr.key(k)) for k in seeds]))
    compiled, t_c = C.compile_aot(call, pas, keys)
    r, t = C.timed(compiled, pas, keys)
    r = {a: np.asarray(v) for a, v in r.items()}  # [P, S, R, ...]
    total = r["cost"].sum(axis=2)  # [P, S]
    infeas = 1.0 - r["feasible"].mean(axis=(1, 2))
    n_runs = len(PAS) * len(seeds)
    header = ["Pa", "Δx, Δy, Δz", "population", "generations", "repetitions", "time (s)",
              "optimal cost", "average cost", "maximum cost", "std", "routes not feasible as flown"]
    rows = []
    for i, (name, pa) in enumerate(PAS.items()):
        rows.append([name, str(list(pa)), p.population, p.generations, len(seeds), t / n_runs,
                     float(total[i].min()), float(total[i].mean()), float(total[i].max()),
                     float(total[i].std(ddof=1)) if len(seeds) > 1 else 0.0, f"{100 * infeas[i]:.0f}%"])
    prow = [[n, str(list(PAS[n])), 50, 500, 10, *v] for n, v in PAPER.items()]
    means = total.mean(axis=1)
    claim4 = bool(infeas[-1] > infeas[0] and means[-1] > means[0])
    cv = float(np.max(total.std(axis=1) / total.mean(axis=1)))
    figs = figures(out, total, r["history"], infeas)
    md = ["# Experiment 3: influence of the feasible-domain size Pa (Table 7)", "",
          __doc__.split("\n\n", 2)[2].strip(), "",
          f"Settings: {p.algorithm}, {p.samples} search samples, seeds {seeds[0]}..{seeds[-1]} "
          f"(jr.key(seed), route r uses fold_in(key, r)); configs/experiment3.toml.", "",
          "## Ours", "", C.md_table(header, rows), "",
          f"Time: one compiled call ran all {n_runs} plans ({n_runs * 8} routes) in {t:.1f} s "
          f"(compile {t_c:.1f} s); the time column is that call's time per plan.", "",
          "## Paper, Table 7", "", C.md_table(header[:9], prow), "",
          "## Differences, in words", "",
          "- Paper: the total cost rises from Pa I/II (~4150) to Pa III/IV (~4300-4380) and its "
          "maximum to 4625 at Pa IV. Ours: average " + ", ".join(
              f"{n} {v:.1f}" for n, v in zip(PAS, means)) + "; routes not feasible as flown "
          + ", ".join(f"{n} {100 * v:.0f}%" for n, v in zip(PAS, infeas)) + ".",
          f"- Claim 4 (a larger Pa raises the chance of poor key points: more infeasible routes and "
          f"a higher mean total at Pa IV than at Pa I): {'confirmed' if claim4 else 'not confirmed'}.",
          f"- Claim 3 (stable across repetitions): the largest coefficient of variation of the plan "
          f"total over seeds is {100 * cv:.2f}% (paper: max/average - 1 up to 7.7%).",
          "", C.machine_line(m), "",
          "Figures: " + ", ".join(f"![{n}]({n})" for n in figs)]
    data = dict(machine=m, settings=dataclasses.asdict(p), pa=PAS, seeds=seeds,
                routes=dict(uav=uav, target=tgt), paper=PAPER, compile_s=t_c, call_s=t,
                route_cost=r["cost"], route_feasible=r["feasible"], route_length=r["length"],
                plan_total=total, claims=dict(claim4=claim4, max_cv=cv))
    C.write_results(out, "\n".join(md) + "\n", data)
    print("\n".join(md))


def figures(out: Path, total, history, infeas):
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    fig, axs = plt.subplots(1, 3, figsize=(16, 4.5))
    x = np.arange(len(PAS))
    for f, lab in ((np.min, "optimal"), (np.mean, "average"), (np.max, "maximum")):
        axs[0].plot(x, f(total, axis=1), "o-", label=f"{lab} (ours)")
    for k, lab in ((1, "optimal"), (2, "average"), (3, "maximum")):
        axs[0].plot(x, [PAPER[n][k] for n in PAS], "s--", alpha=0.6, label=f"{lab} (paper)")
    axs[0].set_xticks(x, [f"Pa {n}" for n in PAS])
    axs[0].set_ylabel("plan total (8 routes)")
    axs[0].set_title("Figure 13a: total cost by Pa")
    axs[0].legend(fontsize=7)
    axs[1].boxplot(list(total))
    axs[1].set_xticks(x + 1, [f"Pa {n}" for n in PAS])
    axs[1].set_title("plan totals over repetitions")
    axs[2].bar(x, 100 * infeas)
    axs[2].set_xticks(x, [f"Pa {n}" for n in PAS])
    axs[2].set_ylabel("% routes not feasible as flown")
    axs[2].set_title("poor key points")
    names = [C.savefig(fig, out / "fig13_pa.png")]
    fig, ax = plt.subplots(figsize=(8, 5))
    h = history.sum(axis=2).mean(axis=1)  # [P, G]
    for n, row in zip(PAS, h):
        ax.plot(np.arange(1, len(row) + 1), row, label=f"Pa {n}")
    ax.set_xlabel("generation")
    ax.set_ylabel("best plan total, mean over seeds")
    ax.set_title("Convergence by Pa (Figure 14b)")
    ax.legend()
    names.append(C.savefig(fig, out / "convergence.png"))
    return names


if __name__ == "__main__":
    main()
