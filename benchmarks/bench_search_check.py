"""How the search sees terrain between its samples: agreement with the exact check, and cost.

    python benchmarks/bench_search_check.py [--paths 2000] [--repeats 5]

Random flown paths (random genes in random pair domains) over two terrains: the built-in
DEM in real km (the demo's scenario) and a synthetic rough DEM whose cells are much finer
than the search samples. For each path the **exact** check is the lowest clearance of the
200-sample polyline the plan reports (`fdsjax._routecheck.route_clearances`, float64). Each
search-side option gives a verdict "clearance >= required" that is compared with it:

* ``samples S``: the bilinear clearance at the S search samples (the old search);
* ``bound S``: the conservative per-segment bound the search now penalises
  (`fdsjax._path_cost.segment_terms`: terrain max over each segment's box, grown by the
  curve-to-chord margin; the segments touching U and T on sub-chord boxes).

Reported per option: false accepts (says clear, the exact check rejects: the search would
not see the violation), false rejects (says violated, exact accepts: the search is pushed
away from a valid path), and the median time of one vmapped fitness-style evaluation of all
paths (medians over --repeats runs, same process).
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np

import fdsjax
from fdsjax._bound import TerrainBound
from fdsjax._domain import control_points, genes_to_key_points, make_domain
from fdsjax._path_cost import search_geometry, segment_terms
from fdsjax._routecheck import route_clearances
from fdsjax._spline import bspline_matrix
from fdsjax._terrain import Terrain
from fdsjax._threats import Threats

ROOT = Path(__file__).resolve().parents[1]
K = 4
REPORT = 200


def rough_terrain(seed=0):
    """60 x 60 km at 0.25 km cells, ridges of ~0.3 km relief every ~1 km (km units)."""
    rng = np.random.default_rng(seed)
    n = 241
    xs = np.linspace(0, 60, n)
    X, Y = np.meshgrid(xs, xs)
    z = 0.5 + 0.15 * np.sin(X * 2 * np.pi / 1.1) * np.cos(Y * 2 * np.pi / 0.9)
    z += 0.1 * rng.standard_normal((n, n))
    return Terrain.from_array(z.astype(np.float32), dx=0.25, dy=0.25)


def random_paths(terrain, n_paths, key, clearance):
    xmin, xmax, ymin, ymax = terrain.extent
    k1, k2, k3 = jr.split(key, 3)
    lo = jnp.asarray([xmin + 2, ymin + 2])
    hi = jnp.asarray([xmax - 2, ymax - 2])
    u = jr.uniform(k1, (n_paths, 2), minval=lo, maxval=hi)
    t = jr.uniform(k2, (n_paths, 2), minval=lo, maxval=hi)
    span = float(np.ptp(np.asarray(terrain.z)))
    # Endpoints above the ground, as validation requires of UAV starts and mission points.
    u3 = jnp.concatenate([u, terrain.height(u)[:, None] + 0.2 * span], 1)
    t3 = jnp.concatenate([t, terrain.height(t)[:, None] + 0.2 * span], 1)
    genes = jr.uniform(k3, (n_paths, 3 * K))

    def one(u, t, g):
        dom = make_domain(u, t, pa=jnp.asarray([2.0, 3.0, 0.6 * span]),
                          aux_offset=jnp.asarray([1.0, 0.0, 0.0]), ceiling=1e9,
                          min_clearance=clearance, n_key=K)
        return dom, control_points(dom, genes_to_key_points(dom, g, terrain))

    return jax.vmap(one)(u3, t3, genes)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--paths", type=int, default=2000)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    demo = fdsjax.load_scenario(ROOT / "configs" / "demo.toml")
    terrains = {"built-in DEM (demo, km)": (demo.terrain, 0.05),
                "synthetic rough DEM (0.25 km cells)": (rough_terrain(), 0.02)}
    none = Threats.create()
    print(f"{args.paths} random paths per terrain, K = {K} key points; exact = {REPORT}-sample "
          "polyline, float64; times: median of one vmapped evaluation of all paths")
    for name, (terrain, req) in terrains.items():
        doms, ctrl = random_paths(terrain, args.paths, jr.key(1), req)
        traj = np.einsum("sc,pcd->psd", bspline_matrix(K + 3, REPORT), np.asarray(ctrl, np.float64))
        exact = route_clearances(traj.astype(np.float32), terrain) >= req
        bound = TerrainBound.from_terrain(terrain)
        length = np.linalg.norm(np.diff(traj, axis=1), axis=-1).sum(1)
        cell = min(float(terrain.dx), float(terrain.dy))
        print(f"\n{name}: cell {cell:.3g} km, path length median {np.median(length):.1f} km; "
              f"exact check rejects {100 * (1 - exact.mean()):.1f} % of paths")
        print(f"{'option':>12} {'false accept':>13} {'false reject':>13} {'time ms':>9}")
        for s in (48, 96, 128, 256):
            basis = jnp.asarray(bspline_matrix(K + 3, s), jnp.float32)
            geom = search_geometry(terrain, K + 3, s, REPORT, bound=bound, band=False)

            def sampled(c, dom, basis=basis, terrain=terrain):
                x, y, z = c.T @ basis.T
                return jnp.min(z - terrain.height(jnp.stack([x, y], -1))) >= dom.min_clearance

            def bounded(c, dom, basis=basis, terrain=terrain, geom=geom):
                x, y, z = c.T @ basis.T
                err = geom.margin * jnp.max(jnp.abs(geom.curvature @ c), axis=0)
                d, *_ = segment_terms(x, y, z, err, dom, terrain, geom.bound, none, False)
                return jnp.all(d <= 0)

            for label, fn in ((f"samples {s}", sampled), (f"bound {s}", bounded)):
                f = jax.jit(jax.vmap(fn))
                ok = np.asarray(f(ctrl, doms))
                ts = []
                for _ in range(args.repeats):
                    t0 = time.perf_counter()
                    jax.block_until_ready(f(ctrl, doms))
                    ts.append(time.perf_counter() - t0)
                fa = np.mean(ok & ~exact) * 100
                fr = np.mean(~ok & exact) * 100
                print(f"{label:>12} {fa:12.2f}% {fr:12.2f}% {1e3 * statistics.median(ts):9.2f}")


if __name__ == "__main__":
    main()
