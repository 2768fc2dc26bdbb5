"""Sweep Pa x (F, CR) x seeds in ONE compiled, vmapped call; the same grid as a Python loop.

    python experiments/sweep.py [--quick] [--algorithm de|adea] [--out results/sweep]

The design's "sweep Pa and F/CR via vmap" as a researcher would use it, on Experiment 1's
single pair (configs/experiment1.toml): Pa = Table 6's I-IV, F x CR on a grid, several seeds.
Default solver: classic DE/rand/1/bin, whose F and CR are Table 2's P_c and S_c (0.4, 0.5,
on the grid). With ``--algorithm adea`` the grid's F and CR are given to all three of ADEA's
strategies. Writes a heatmap of the mean path cost and of the share of feasible routes per
Pa, and the time of the vmapped call against the same grid run point by point in a loop of
one compiled single-run function (compile excluded from both, reported apart).
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import sys
import time
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as C  # noqa: E402

import fdsjax  # noqa: E402
from fdsjax._xla import filter_jit  # noqa: E402

PAS = {"I": (10, 10, 5), "II": (10, 15, 5), "III": (15, 15, 5), "IV": (15, 20, 5)}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--algorithm", choices=("de", "adea"), default="de")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    out = Path(args.out or C.ROOT / "results" / ("sweep-quick" if args.quick else "sweep"))
    s = fdsjax.load_scenario(C.ROOT / "configs" / "experiment1.toml")
    Fs, CRs, n_seeds = [0.2, 0.4, 0.6, 0.8], [0.1, 0.3, 0.5, 0.9], 4
    if args.quick:
        s = C.quick_scenario(s)
        Fs, CRs, n_seeds = [0.4, 0.8], [0.5], 2
    p, m = s.planner, C.machine()
    gens = p.generations
    base = fdsjax.PairsProblem.from_scenario(s)

    def one(pa, F, CR, key):
        if args.algorithm == "de":
            solver = fdsjax.DE("rand1", population=p.population, F=F, CR=CR)
        else:
            solver = fdsjax.ADEA(population=p.population, groups=p.groups,
                                 F=jnp.full(3, F), CR=jnp.full(3, CR))
        prob = eqx.tree_at(lambda q: q.pa, base, pa)
        sol = fdsjax.solve_pairs(prob, solver, key=key, generations=gens)
        return sol.fitness[0, 0], sol.feasible[0, 0], sol.history[0, 0], sol.genes[0, 0]

    pas = jnp.asarray(list(PAS.values()), jnp.float32)
    F, CR = jnp.asarray(Fs, jnp.float32), jnp.asarray(CRs, jnp.float32)
    seeds = list(range(n_seeds))
    keys = jr.wrap_key_data(jnp.stack([jr.key_data(jr.key(3000 + k)) for k in seeds]))
    grid = one
    for axis in range(4)[::-1]:  # vmap over seeds, then CR, F, Pa (outermost)
        grid = jax.vmap(grid, tuple(0 if a == axis else None for a in range(4)))
    # fdsjax's own stages compile with XLA's YNNPACK fusions off (fdsjax._xla); a caller's
    # jit does not inherit that, so both ways here compile with the same `filter_jit`.
    grid = filter_jit(grid)
    compiled, t_cv = C.compile_aot(grid, pas, F, CR, keys)
    (cost, feas, hist, genes), t_first = C.timed(compiled, pas, F, CR, keys)
    _, t_v = C.timed(compiled, pas, F, CR, keys)  # warm: the first call also moves the inputs
    cost, feas, hist, genes = (np.asarray(x) for x in (cost, feas, hist, genes))  # [P, F, CR, S, ...]

    single = filter_jit(one)
    c1, t_cl = C.compile_aot(single, pas[0], F[0], CR[0], keys[0])
    loop_cost = np.zeros_like(cost)
    loop_hist = np.zeros_like(hist)
    loop_genes = np.zeros_like(genes)
    t0 = time.perf_counter()
    for i, j, k, l in itertools.product(*(range(n) for n in cost.shape)):
        f, _, h, x = c1(pas[i], F[j], CR[k], keys[l])
        loop_cost[i, j, k, l] = float(f)  # float() waits for the result, as a user's loop would
        loop_hist[i, j, k, l] = np.asarray(h)
        loop_genes[i, j, k, l] = np.asarray(x)
    t_l = time.perf_counter() - t0
    agree = float(np.max(np.abs(loop_cost - cost) / np.maximum(np.abs(cost), 1.0)))
    why = divergence(hist, loop_hist, cost, loop_cost, feas, genes, loop_genes)
    n = cost.size
    figs = figures(out, cost, feas, Fs, CRs, args.algorithm)
    mean = cost.mean(axis=-1)
    bi = np.unravel_index(np.argmin(mean), mean.shape)
    md = ["# Sweep: Pa x (F, CR) x seeds in one compiled call", "",
          __doc__.split("\n\n", 2)[2].strip(), "",
          f"Grid: Pa {list(PAS)} x F {Fs} x CR {CRs} x {n_seeds} seeds = {n} runs of "
          f"{'DE/rand/1/bin' if args.algorithm == 'de' else 'ADEA (one F, CR for all strategies)'}, "
          f"population {p.population}, {gens} generations.", "",
          C.md_table(["way", "compile (s)", "run (s)", "per run (ms)"],
                     [["one vmapped call (second call; first: %.2f s)" % t_first, t_cv, t_v,
                       1000 * t_v / n],
                      ["Python loop over one compiled run", t_cl, t_l, 1000 * t_l / n]]), "",
          f"Speed-up of the vmapped call: {t_l / t_v:.1f}x (same machine, same process, loop "
          f"right after). The loop reproduces the vmapped costs to a relative {agree:.1e}.", "",
          why, "",
          f"Lowest mean cost: Pa {list(PAS)[bi[0]]}, F = {Fs[bi[1]]}, CR = {CRs[bi[2]]}: "
          f"{mean[bi]:.2f}; at Table 2's F = 0.4, CR = 0.5 (where on the grid): "
          + (", ".join(f"Pa {nm} {mean[i, Fs.index(0.4), CRs.index(0.5)]:.2f}" for i, nm in enumerate(PAS))
             if 0.4 in Fs and 0.5 in CRs else "not on this grid") + ".", "",
          C.machine_line(m), "", "Figures: " + ", ".join(f"![{x}]({x})" for x in figs)]
    data = dict(machine=m, settings=dataclasses.asdict(p), algorithm=args.algorithm, pa=PAS,
                F=Fs, CR=CRs, seeds=[3000 + k for k in seeds], cost=cost, feasible=feas,
                loop_cost=loop_cost, history=hist, loop_history_vs_vmapped=parting(hist, loop_hist),
                genes=genes, loop_genes=loop_genes, time=dict(vmapped_compile_s=t_cv, vmapped_run_s=t_v,
                                               loop_compile_s=t_cl, loop_run_s=t_l))
    C.write_results(out, "\n".join(md) + "\n", data)
    print("\n".join(md))


def parting(hist, loop_hist, tol: float = 1e-5) -> dict:
    """The loop's histories against the vmapped ones, per run (grid order), kept in
    results.json in place of a second full set of histories: the first generation (1-based)
    where the best costs differ by more than ``tol`` relatively (0: never), and the largest
    relative difference over all generations."""
    rel = np.abs(hist - loop_hist) / np.maximum(np.abs(loop_hist), 1.0)
    parted = rel > tol
    first = np.where(parted.any(axis=-1), parted.argmax(axis=-1) + 1, 0)
    return dict(tol=tol, first_generation_parted=first, max_rel_diff=rel.max(axis=-1))


def divergence(hist, loop_hist, cost, loop_cost, feas, genes, loop_genes, tol: float = 1e-5) -> str:
    """Where and why the two ways differ: generation by generation (the search's best cost
    after each generation), then in the reported cost (the best individual's cost on the
    200-sample report, a different function from the 48-sample search cost). The same keys
    give the same random draws, so the runs differ only through float rounding of two
    differently fused programs."""
    rel = np.abs(hist - loop_hist) / np.maximum(np.abs(loop_hist), 1.0)  # [..., G]
    runs = rel.reshape(-1, rel.shape[-1])
    final = (np.abs(cost - loop_cost) / np.maximum(np.abs(loop_cost), 1.0)).ravel()
    feas = np.asarray(feas).ravel()
    dx = np.abs(genes - loop_genes).reshape(final.size, -1).max(axis=1)  # genes in [0, 1]
    n, g = runs.shape
    parted = (runs > tol).any(axis=1)
    first = np.where(parted, (runs > tol).argmax(axis=1), -1)
    txt = (f"Why the costs differ, generation by generation (the search's best cost after each "
           f"generation, relative difference between the two ways): {int((~parted).sum())} of "
           f"{n} runs agree to {tol:g} in every one of the {g} generations")
    if parted.any():
        fp = first[parted]
        txt += (f"; {int(parted.sum())} part at generation {int(fp.min()) + 1} to "
                f"{int(fp.max()) + 1}, by at most {runs[parted].max():.1e} "
                f"({runs[parted, -1].max():.1e} at the last generation)")
    off = final > tol
    txt += (f". The reported costs agree to {tol:g} in {int((~off).sum())} of {n} runs "
            f"(at most {final[~off].max() if (~off).any() else float('nan'):.1e} there; their "
            f"best genes, in [0, 1], differ by at most "
            f"{dx[~off].max() if (~off).any() else float('nan'):.1e})")
    if off.any():
        txt += (f"; the other {int(off.sum())} differ by up to {final[off].max():.1e}, "
                f"{int((~feas[off]).sum())} of them infeasible routes, while their search "
                f"costs end within {runs[off, -1].max():.1e} and their best genes differ by "
                f"{dx[off].min():.1e} to {dx[off].max():.1e}: on a penalised plateau the two "
                "ways keep different best individuals of the same search cost (to rounding), "
                "and the 200-sample report tells them apart. The random draws are the same "
                "(same keys), so this is float rounding (the two programs fuse and order their "
                "sums differently) flipping a selection between near-equal individuals, not a "
                "different search")
    return txt + "."


def figures(out: Path, cost, feas, Fs, CRs, algorithm):
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    P = cost.shape[0]
    fig, axs = plt.subplots(2, P, figsize=(4 * P, 7), squeeze=False)
    mean, ok = cost.mean(-1), feas.mean(-1)
    for i, nm in enumerate(PAS):
        for row, (val, lab, cmap) in enumerate(((mean, "mean cost", "viridis_r"),
                                                (ok, "feasible share", "RdYlGn"))):
            ax = axs[row, i]
            im = ax.imshow(val[i], origin="lower", cmap=cmap, aspect="auto")
            ax.set_xticks(range(len(CRs)), [str(c) for c in CRs])
            ax.set_yticks(range(len(Fs)), [str(f) for f in Fs])
            ax.set_xlabel("CR")
            ax.set_ylabel("F")
            ax.set_title(f"Pa {nm}: {lab}")
            for (a, b), v in np.ndenumerate(val[i]):
                ax.text(b, a, f"{v:.0f}" if row == 0 else f"{v:.2f}", ha="center", va="center",
                        fontsize=7, color="w" if row == 0 else "k")
            fig.colorbar(im, ax=ax, fraction=0.046)
    fig.suptitle(f"Sweep ({algorithm}): Experiment 1's pair")
    return [C.savefig(fig, out / "heatmap.png")]


if __name__ == "__main__":
    main()
