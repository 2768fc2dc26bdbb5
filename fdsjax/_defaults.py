"""Planner defaults that follow the scenario, and the warnings a scenario's geometry earns.

`derive_planner` fills ``planner.pa``, ``aux_offset``, ``ceiling`` (Alg. 3's key-point
cap) and ``samples`` when a file leaves them out, from the scenario itself: pair
distances, threat sizes and terrain relief (samples: a fixed 48), all in the scenario's own unit, so
the same rule serves a paper-style km box and a real DEM in metres. The rule, with the
paper's values it reproduces, is written once in ``configs/README.md`` ("Derived
defaults"). `domain_warnings` lists what is valid but will not plan well (a domain
narrower than a threat it must get past, a radar the search hardly sees); the CLI prints
them, the library returns them as ``Scenario.warnings`` (never ``warnings.warn``).

Host side only (numpy, float64).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from ._terrain import _unit_m, ground_scale

__all__ = ["DERIVABLE", "derive_planner", "derived_defaults", "domain_warnings"]

DERIVABLE = ("pa", "aux_offset", "ceiling", "samples")

_THREAT_CLEARANCE = 1.25  # Δy reaches 25 % past a threat's edge, so a path fits round it
_SEARCH_SAMPLES = 48
_WEAK_RADAR_K = 0.1  # k/R below this: threat < 1e-4 on the scan edge


def _pairs_xy(s):
    """U_i and T_j as [N, M] broadcast arrays (float64)."""
    S = s.starts()
    T = s.target_positions()
    return S[:, None, :], T[None, :, :]


def _segment_distance(c, a, b):
    """Horizontal distance from point c [2] to segments a→b ([..., 2]); also the parameter u."""
    ab = b - a
    den = np.sum(ab * ab, axis=-1)
    u = np.where(den > 0, np.sum((c - a) * ab, axis=-1) / np.where(den > 0, den, 1.0), 0.0)
    u = np.clip(u, 0.0, 1.0)
    q = a + u[..., None] * ab
    return np.linalg.norm(c - q, axis=-1), u


def _threat_discs(s):
    """(kind, index, centre xy, radius, top z) for every radar and no-fly zone."""
    out = [("radar", r, np.asarray(t.center[:2], float), t.radius, t.center[2] + t.radius)
           for r, t in enumerate(s.radars)]
    out += [("nofly", z, np.asarray(t.center, float), t.radius, t.height)
            for z, t in enumerate(s.nofly)]
    return out


def _terrain_box(s, grow: float):
    """Lowest and highest terrain node within the endpoints' bounding box grown by `grow`."""
    terrain = s.terrain
    pts = np.concatenate([s.starts(), s.target_positions()])
    x, y = terrain.xs(), terrain.ys()
    z = np.asarray(terrain.z, dtype=np.float64)
    cx = (x >= pts[:, 0].min() - grow) & (x <= pts[:, 0].max() + grow)
    cy = (y >= pts[:, 1].min() - grow) & (y <= pts[:, 1].max() + grow)
    sub = z[np.ix_(cy, cx)] if cx.any() and cy.any() else z
    return float(sub.min()), float(sub.max())


def derived_defaults(s, *, pa=None) -> dict:
    """The derived value of every derivable setting (whether the file gave it or not).

    Args:
        s: a `Scenario` with its terrain loaded.
        pa: the Pa the other settings are derived from (default: the derived Pa).

    Returns:
        ``{"pa": (Δx, Δy, Δz), "aux_offset": (along, 0, up), "ceiling": cap,
        "samples": n, "spacing": s, "relief": r}`` in the scenario's unit.
    """
    terrain = s.terrain
    K = s.planner.key_points
    U, T = _pairs_xy(s)
    L = np.hypot(T[..., 0] - U[..., 0], T[..., 1] - U[..., 1])
    xmin, xmax, ymin, ymax = terrain.extent
    diag = math.hypot(xmax - xmin, ymax - ymin)
    # Key-point spacing of the typical pair; a floor keeps a target at its start meaningful.
    spacing = max(float(np.median(L)), 0.01 * diag) / (K + 1)
    if pa is None:
        dx = spacing / 3.0
        dy = spacing / 3.0
        a, b = U[..., :2], T[..., :2]
        a, b = np.broadcast_to(a, L.shape + (2,)), np.broadcast_to(b, L.shape + (2,))
        for _, _, c, radius, _ in _threat_discs(s):
            d, _ = _segment_distance(c, a, b)
            need = np.where(d < radius, _THREAT_CLEARANCE * radius - d, 0.0)
            dy = max(dy, float(need.max()))
        dy = min(dy, 0.5 * diag)
        lo, hi = _terrain_box(s, dy)
        dz = max(spacing / 6.0, 0.5 * (hi - lo))
        band = s.airspace.max_agl - s.airspace.min_clearance
        if math.isfinite(band):
            dz = min(dz, 0.5 * band)  # the route lives in the AGL band anyway
        pa = (dx, dy, dz)
    dx, dy, dz = (float(v) for v in pa)
    lo, hi = _terrain_box(s, dy)
    z_end = float(max(s.starts()[:, 2].max(), s.target_positions()[:, 2].max()))
    air = s.airspace
    cap = max(z_end, hi + air.min_clearance) + 2.0 * dz
    cap = min(cap, air.ceiling, hi + air.max_agl)
    cap = max(cap, z_end)
    # The search judges every segment between samples by a sound bound (configs/README.md,
    # reading 21), so samples only tighten it: measured (benchmarks/bench_samples.py), the
    # demo keeps 9/9 feasible pairs and the same lengths at 48, 96, 128 and 256 samples and
    # Experiment 2 52/64 at 48 and 96, while the search costs ~1.1-2x more per doubling.
    samples = _SEARCH_SAMPLES
    return {
        "pa": (dx, dy, dz),
        "aux_offset": (dx, 0.0, min(dz, 0.5 * dx)),
        "ceiling": float(cap),
        "samples": samples,
        "spacing": spacing,
        "relief": hi - lo,
    }


def derive_planner(s):
    """``s.planner`` with every derivable setting the file left out (None) filled in."""
    p = s.planner
    missing = tuple(n for n in DERIVABLE if getattr(p, n) is None)
    if not missing:
        return p
    d = derived_defaults(s, pa=p.pa)
    return dataclasses.replace(p, **{n: d[n] for n in missing}, derived=missing)


_SCALE_TOL = 0.02  # the local frame may be this far off true scale before a warning


def _scale_warning(s) -> list[str]:
    """A geo-referenced terrain whose local frame is not true to scale, at its centre or at a
    corner: every distance, range, speed, radius and separation there is planned in the
    frame's units, not on the ground. A projected raster's frame is scaled to ground units at
    its centre (`fdsjax._terrain.TRUE_SCALE_TOL`: Web Mercator), and a geographic one's is
    true at its centre latitude, so what is left is the scale's change across a large raster
    (Web Mercator's 1/cos(lat) over a few degrees of latitude). Measured by great-circle
    distances over 1 % of the extent (`ground_scale`); skipped under ``terrain.fit_box``
    (nominal units on purpose)."""
    geo = getattr(s.terrain, "georef", None)
    if geo is None or not geo.crs_wkt or s.terrain_spec.fit_box is not None:
        return []
    xmin, xmax, ymin, ymax = s.terrain.extent
    step = 0.01 * max(xmax - xmin, ymax - ymin)
    where = {"centre": ((xmin + xmax) / 2, (ymin + ymax) / 2), "south-west corner": (xmin, ymin),
             "south-east corner": (xmax, ymin), "north-west corner": (xmin, ymax),
             "north-east corner": (xmax, ymax)}
    unit_m = _unit_m(s.unit)
    scales = {k: ground_scale(geo.local_to_lonlat, c, step, unit_m) for k, c in where.items()}
    scales = {k: v for k, v in scales.items() if v is not None}
    if not scales:
        return []
    worst = max(scales, key=lambda k: float(np.max(np.abs(scales[k] - 1))))
    sc = scales[worst]
    if np.all(np.abs(sc - 1) <= _SCALE_TOL):
        return []
    from rasterio.crs import CRS

    crs = CRS.from_wkt(geo.crs_wkt)
    name = crs.to_string() if crs.to_epsg() is None else f"EPSG:{crs.to_epsg()}"
    lat = float(geo.local_to_lonlat(np.asarray(where[worst]))[1])
    return [(f"terrain: the raster's CRS ({name}) is not true to scale here: 1 {s.unit} of the "
             f"local frame is {sc[0]:.3g} {s.unit} on the ground east-west and "
             f"{sc[1]:.3g} {s.unit} north-south at the terrain's {worst} "
             f"(lat {lat:.4g}), so distances, ranges, speeds, radii and "
             "separations there are planned in the frame's units, not on the ground"
             + ("" if worst == "centre" else " (the frame is scaled to ground units at the "
                "terrain's centre; the scale changes across it)")
             + "; reproject the raster to a local metric CRS (e.g. its UTM zone: "
             "gdalwarp -t_srs EPSG:326NN in.tif out.tif) or plan a smaller area")]


_BAND_SAMPLES = 256  # ground samples along each straight line the band warning scores


def _ground_heights(terrain, xy: np.ndarray) -> np.ndarray:
    """The bilinear terrain height at points ``xy`` [n, 2] (float64, host; clamped at the
    edges as `Terrain.height` is)."""
    from ._routecheck import _grid, _point_clearances

    p = np.concatenate([xy, np.zeros((len(xy), 1))], axis=1)
    return -_point_clearances(p, _grid(terrain))


def _lsa_lines(s):
    """``(starts, mission points, rows, cols)``: the straight lines of the distance-only
    (horizontal) optimal assignment, UAV ``rows[k]`` to mission point ``cols[k]``."""
    from ._assign import linear_sum_assignment

    U, T = s.starts(), s.target_positions()
    cost = np.hypot(U[:, None, 0] - T[None, :, 0], U[:, None, 1] - T[None, :, 1])
    rows, cols = linear_sum_assignment()(cost)
    return U, T, rows, cols


def band_spread(s, n_ctrl: int | None = None):
    """The straight line of the distance-only assignment whose ground a smooth route follows
    worst, when it cannot follow it inside the ``[airspace]`` height-above-ground band:
    ``(uav, mission point, spread)``, or None (every line fits, or no finite band).

    For each such line the best the route's curve (a clamped cubic B-spline of the most
    control points the planner flies: ``refine_factor * key_points + 3``) could do is the
    Chebyshev fit of the ground profile (an LP): where even that leaves the ground varying
    by more than the band around the curve (``spread``), no curve of that many control
    points follows that line inside the band. `_band_warning` says so; `fdsjax._follow`
    (terrain following) runs where it holds for the pair search's own ``key_points + 3``
    (``n_ctrl``; band mode).
    """
    air = s.airspace
    band = air.max_agl - air.min_clearance
    if not math.isfinite(band) or s.n_uavs == 0:
        return None
    from scipy.optimize import linprog  # only here: scipy.optimize's import costs 0.5-1 s

    from ._spline import bspline_matrix

    p = s.planner
    n_ctrl = n_ctrl or getattr(p, "refine_factor", 1) * p.key_points + 3
    U, T, rows, cols = _lsa_lines(s)
    u = np.linspace(0.0, 1.0, _BAND_SAMPLES)
    B = bspline_matrix(n_ctrl, _BAND_SAMPLES)
    # min e s.t. |g - B c| <= e/2 (variables c [n_ctrl], e): e is the ground's spread around
    # the best-fitting curve, which must fit in the band.
    n = n_ctrl + 1
    obj = np.zeros(n)
    obj[-1] = 1.0
    half = np.full((_BAND_SAMPLES, 1), -0.5)
    A = np.block([[-B, half], [B, half]])
    worst = None
    for i, j in zip(rows, cols):
        xy = U[i, :2] + u[:, None] * (T[j, :2] - U[i, :2])
        g = _ground_heights(s.terrain, xy)
        res = linprog(obj, A_ub=A, b_ub=np.concatenate([-g, g]),
                      bounds=[(None, None)] * n_ctrl + [(0, None)], method="highs")
        if res.status == 0 and res.x[-1] > band and (worst is None or res.x[-1] > worst[2]):
            worst = (int(i), int(j), float(res.x[-1]))
    return worst


def band_ends_fit(s, n_ctrl: int | None = None):
    """The first straight line of the distance-only assignment along which no curve of
    ``refine_factor * key_points + 3`` control points leaving the start's height and reaching
    the mission point's stays inside the ``[airspace]`` band at every sample between them
    (an LP feasibility problem): ``(uav, mission point)``, or None (every line fits, or no
    finite band). `band_spread`'s fit ignores the endpoints' own heights: a band wider than
    the ground's spread can still be out of the curve's reach from a low start (a 90 m band
    over 80 m ridges from 60 m above the ground). `fdsjax._follow.band_mode` uses both,
    with ``n_ctrl`` the pair search's ``key_points + 3``.
    """
    air = s.airspace
    if not math.isfinite(air.max_agl - air.min_clearance) or s.n_uavs == 0:
        return None
    from scipy.optimize import linprog  # only here: scipy.optimize's import costs 0.5-1 s

    from ._spline import bspline_matrix

    p = s.planner
    n_ctrl = n_ctrl or getattr(p, "refine_factor", 1) * p.key_points + 3
    U, T, rows, cols = _lsa_lines(s)
    u = np.linspace(0.0, 1.0, _BAND_SAMPLES)[1:-1]
    B = bspline_matrix(n_ctrl, _BAND_SAMPLES)[1:-1]
    A = np.vstack([-B, B])
    # The end segments are exempt down (up) to their endpoint's own height above ground
    # (configs/README.md, [airspace]): within a search segment of either end, so is the LP.
    end = 1.0 / max(int(getattr(p, "samples", 2)) - 1, 1)
    near_u, near_t = u <= end, u >= 1.0 - end
    for i, j in zip(rows, cols):
        xy = U[i, :2] + u[:, None] * (T[j, :2] - U[i, :2])
        g = _ground_heights(s.terrain, xy)
        ends = _ground_heights(s.terrain, np.stack([U[i, :2], T[j, :2]]))
        a_u, a_t = float(U[i, 2] - ends[0]), float(T[j, 2] - ends[1])
        low = np.full(len(u), float(air.min_clearance))
        top = np.full(len(u), float(air.max_agl))
        low[near_u], top[near_u] = min(low[0], a_u), max(top[0], a_u)
        low[near_t], top[near_t] = min(low[-1], a_t), max(top[-1], a_t)
        bounds = [(float(U[i, 2]),) * 2] + [(None, None)] * (n_ctrl - 2) + [(float(T[j, 2]),) * 2]
        res = linprog(np.zeros(n_ctrl), A_ub=A, b_ub=np.concatenate([-(g + low), g + top]),
                      bounds=bounds, method="highs")
        if res.status == 2:  # infeasible
            return int(i), int(j)
    return None


def _band_warning(s) -> list[str]:
    """A warning when a smooth route cannot stay in the ``[airspace]`` height-above-ground
    band along the straight lines of the distance-only assignment (`band_spread`)."""
    worst = band_spread(s)
    if worst is None:
        return []
    air = s.airspace
    band = air.max_agl - air.min_clearance
    n_ctrl = getattr(s.planner, "refine_factor", 1) * s.planner.key_points + 3
    i, j, spread = worst
    unit = s.unit
    return [(f"airspace: the band from min_clearance {air.min_clearance:g} to max_agl "
            f"{air.max_agl:g} {unit} above the ground is {band:.4g} {unit} wide, but along the "
            f"straight line from uav {i} to mission point {j} the ground varies by {spread:.4g} "
            f"{unit} around the best smooth curve of {n_ctrl} control points (the most a route "
            "flies): the plan follows the terrain there (band mode: each route's height "
            "profile fitted on a finer basis, fdsjax._follow); where even that cannot keep "
            "the band it is reported INFEASIBLE (terrain_clearance, max_agl)")]


def domain_warnings(s) -> list[str]:
    """What is valid but will not plan well; each line names the setting to change."""
    p = s.planner
    out = _scale_warning(s) + _band_warning(s)
    unit = s.unit
    for r, radar in enumerate(s.radars):
        if radar.k < _WEAK_RADAR_K * radar.radius:
            out.append(
                f"radar[{r}].k = {radar.k:g} is {radar.k / radar.radius:.2g} x its radius "
                f"{radar.radius:g}: k is a length ({unit}), the threat (k/d)^4 is 1 at distance k, "
                f"so inside this radar it is below {(radar.k / radar.radius) ** 4:.1g} at the edge and "
                "the search hardly sees it (k defaults to the radius)"
            )
    if math.isfinite(s.airspace.ceiling) and p.ceiling > s.airspace.ceiling:
        out.append(f"planner.ceiling = {p.ceiling:g} (Alg. 3's key-point cap) is above "
                   f"airspace.ceiling = {s.airspace.ceiling:g}: key points may be placed where "
                   "the route may not fly")
    if p.domain == "full":
        return out
    dx, dy, dz = p.pa
    U, T = _pairs_xy(s)
    shape = (s.n_uavs, s.n_targets)
    a = np.broadcast_to(U[..., :2], shape + (2,))
    b = np.broadcast_to(T[..., :2], shape + (2,))
    za = np.broadcast_to(U[..., 2], shape)
    zb = np.broadcast_to(T[..., 2], shape)
    for kind, k, c, radius, top in _threat_discs(s):
        d, u = _segment_distance(c, a, b)
        reach_up = np.minimum(za + u * (zb - za) + dz, p.ceiling)
        blocked = (d < radius) & (radius - d > dy) & (reach_up <= top)
        if not blocked.any():
            continue
        need = np.where(blocked, radius - d, -np.inf)
        i, j = np.unravel_index(int(np.argmax(need)), shape)
        pairs = int(blocked.sum())
        out.append(
            f"{kind}[{k}] (radius {radius:g} {unit}) blocks {pairs} of {s.n_uavs * s.n_targets} "
            f"UAV-mission-point pairs (worst: uav {i} -> mission point {j}, {d[i, j]:.4g} {unit} "
            f"from its straight line): the feasible domain reaches planner.pa[1] = {dy:g} across "
            f"and not over it, so the path cannot get past it inside its domain "
            f"(pa[1] >= {_THREAT_CLEARANCE * radius - d[i, j]:.4g} would; leave pa out to derive it)"
            + ("; planner.domain_growth may still find a path in a wider domain"
               if getattr(p, "domain_growth", False) else "")
        )
    return out
