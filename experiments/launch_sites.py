"""The best launch site for one UAV among many candidates, in ONE vmapped, jitted call.

    python experiments/launch_sites.py [--quick] [--out results/launch_sites]

As a user's own JAX code would do it: the demo scenario (configs/demo.toml: the built-in DEM,
its radars and no-fly zone), UAV 0 flying to mission point 1, and a grid of candidate launch
sites over the south of the map, each 0.15 km above the ground there. One function, jitted and
vmapped over the candidates, puts each site into a 1 x 1 copy of the scenario's
`fdsjax.PairsProblem` (the terrain height under the site is looked up inside it, by
`Terrain.height`), runs `fdsjax.solve_pairs` and returns the route's length, path cost and
feasibility (the pair checks of the search: threats, terrain clearance, turn, range). The best
site is the feasible one with the shortest flown route. Writes results.md, results.json and a
figure (candidates coloured by route length over the terrain, infeasible ones crossed, the
best route drawn).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as C  # noqa: E402

import fdsjax  # noqa: E402

TAKEOFF_AGL = 0.15  # km above the ground at the site
TARGET = 1  # the demo's mission point 1


def main(argv=None) -> dict:
    args, out, s = C.start(__doc__, "launch_sites", argv, config="demo")
    nx, ny = (4, 2) if args.quick else (16, 8)
    m, p = C.machine(), s.planner
    base = fdsjax.PairsProblem.from_scenario(s)
    solver = fdsjax.ADEA(population=p.population, groups=p.groups)
    run = C.route_solver(base, solver, p.generations)
    target = base.targets[TARGET]
    vmax = base.vmax[0]
    x0, x1, y0, y1 = s.terrain.extent
    gx = np.linspace(x0 + 1.5, x1 - 1.5, nx)
    gy = np.linspace(y0 + 1.0, y0 + 0.4 * (y1 - y0), ny)
    xy = jnp.asarray(np.stack(np.meshgrid(gx, gy), -1).reshape(-1, 2), jnp.float32)

    @jax.jit
    def best_site(xy, key):
        def one(site, k):
            start = jnp.concatenate([site, base.terrain.height(site)[None] + TAKEOFF_AGL])
            r = run(start, target, vmax, base.pa, k)
            return dict(start=start, **r)

        res = jax.vmap(one)(xy, jr.split(key, xy.shape[0]))
        score = jnp.where(res["feasible"], res["length"], jnp.inf)
        return res, jnp.argmin(score)

    key = jr.key(p.seed)
    t0 = time.perf_counter()
    compiled = best_site.lower(xy, key).compile()
    t_compile = time.perf_counter() - t0
    res, best = jax.block_until_ready(compiled(xy, key))
    t0 = time.perf_counter()
    res, best = jax.block_until_ready(compiled(xy, key))
    t_run = time.perf_counter() - t0
    res = {k: np.asarray(v) for k, v in res.items()}
    best = int(best)
    feas = res["feasible"]
    if not feas.any():
        raise SystemExit("no candidate site has a feasible route")
    order = np.argsort(np.where(feas, res["length"], np.inf))
    rows = [[int(i), f"({res['start'][i, 0]:.2f}, {res['start'][i, 1]:.2f}, {res['start'][i, 2]:.3f})",
             f"{res['length'][i]:.3f}", f"{res['cost'][i]:.4g}"] for i in order[:5]]
    data = dict(
        machine=m, quick=args.quick, scenario="configs/demo.toml", uav=0, target=TARGET,
        takeoff_agl_km=TAKEOFF_AGL, population=p.population, generations=p.generations,
        candidates=int(xy.shape[0]), feasible=int(feas.sum()), best=best,
        best_start=res["start"][best], best_length_km=float(res["length"][best]),
        starts=res["start"], lengths=res["length"], costs=res["cost"], feasibles=feas,
        compile_s=t_compile, run_s=t_run,
    )
    md = [
        "# Best launch site (`experiments/launch_sites.py`)", "",
        f"configs/demo.toml, UAV 0 to mission point {TARGET} at "
        f"{tuple(round(float(v), 3) for v in target)} km; {xy.shape[0]} candidate sites on a "
        f"{nx} x {ny} grid, {TAKEOFF_AGL} km above the ground; ADEA, population {p.population}, "
        f"{p.generations} generations per site; every site in one `jax.jit(jax.vmap(...))` call "
        f"of `fdsjax.solve_pairs`.", "",
        f"{int(feas.sum())} of {xy.shape[0]} sites have a feasible route. Best: site {best} at "
        f"({res['start'][best, 0]:.2f}, {res['start'][best, 1]:.2f}) km, route "
        f"{res['length'][best]:.3f} km.", "",
        "The five shortest feasible routes:", "",
        C.md_table(["site", "start (km)", "route length (km)", "path cost"], rows), "",
        f"Time: compile {t_compile:.1f} s, the one call over all {xy.shape[0]} sites "
        f"{t_run:.2f} s (warm) = {1e3 * t_run / xy.shape[0]:.1f} ms per site.", "",
    ]
    C.finish(out, md, data, lambda o: f"![launch sites]({_figure(o, s, res, best)})")
    return data


def _figure(out, s, res, best):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = s.terrain
    fig, ax = plt.subplots(figsize=(7, 7))
    ax.imshow(np.asarray(t.z), origin="lower", extent=t.extent, cmap="gist_earth", alpha=0.8)
    for r in s.radars:
        ax.add_patch(plt.Circle(r.center[:2], r.radius, color="tab:red", alpha=0.25))
    for z in s.nofly:
        ax.add_patch(plt.Circle(z.center[:2], z.radius, color="k", alpha=0.3))
    st, feas = res["start"], res["feasible"]
    sc = ax.scatter(st[feas, 0], st[feas, 1], c=res["length"][feas], cmap="viridis_r", s=40,
                    edgecolors="k", zorder=3)
    ax.scatter(st[~feas, 0], st[~feas, 1], marker="x", c="tab:red", s=30, zorder=3,
               label="no feasible route")
    tr = res["trajectory"][best]
    ax.plot(tr[:, 0], tr[:, 1], "w-", lw=2, zorder=4, label="best route")
    tgt = np.asarray(s.targets[TARGET].position)
    ax.plot(tgt[0], tgt[1], "r*", ms=16, zorder=5, label="mission point")
    ax.plot(st[best, 0], st[best, 1], "wo", ms=10, mec="k", zorder=5, label="best site")
    fig.colorbar(sc, ax=ax, shrink=0.7, label="route length (km)")
    ax.set_xlabel("x (km)")
    ax.set_ylabel("y (km)")
    ax.legend(loc="upper right", fontsize=8)
    ax.set_title("candidate launch sites, coloured by route length")
    return C.savefig(fig, out / "launch_sites.png")


if __name__ == "__main__":
    main()
