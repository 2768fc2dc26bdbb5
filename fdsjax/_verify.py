"""An independent checker of a written plan: ``plan.json`` against ``terrain.tif``.

It uses numpy (float64) and rasterio only: it reads the GeoTIFF itself, interpolates it with
its own bilinear formula and re-measures every constraint from the plan's own ``scenario``
and ``planner`` sections, without any of the JAX planner code. It therefore also checks
plans made by other tools that follow the ``fdsjax.plan/1`` schema.

Geometry is taken as the plan states it: each route flies the straight segments between
consecutive ``trajectory`` samples, reaching sample k at ``time_h[k]`` and moving linearly
in time between samples. Every measurement below is **exact on that polyline** (no sampling):

``terrain_clearance``
    Lowest ``z - h(x, y)`` along every segment, ``h`` the bilinear interpolation of the grid
    (pixel centres are nodes, clamped outside, as ``Terrain.height``). Each segment is split
    where it crosses a grid line; on each piece the clearance is a quadratic in the segment
    parameter, so its minimum is at a piece end or at the quadratic's vertex, all evaluated.
    value = lowest clearance, limit = ``scenario.airspace.min_clearance`` (older plans:
    ``planner.min_clearance``); violated if value < limit. Endpoints are exempt: on the
    first and last segment the limit is the lower of min_clearance and that endpoint's own
    clearance (configs/README.md, ``[airspace]``).
``max_agl``
    Highest ``z - h(x, y)`` along every segment (the same exact method on the route and
    terrain mirrored in z) above ``scenario.airspace.max_agl`` (when set; on the end
    segments the higher of it and the endpoint's own height above ground).
``reported_clearance``
    The same lowest clearance against the route's ``min_terrain_clearance``: the plan
    promises its segments stay within the clearance it reports. violated if value < limit.
``radar``
    Smallest 3-D distance from the polyline to each radar centre (closest point of each
    segment; the radar volume is the full ball, as in ``_threats``). value = distance,
    limit = radius; violated if value < limit. One entry per (route, radar) (key ``radar``).
``nofly``
    Each segment is clipped to its part with ``z <= height``; smallest horizontal distance
    from that part to the zone's axis. The cylinder's bottom is not tested (as ``_threats``:
    for any flyable point over terrain at or above 0 this is the cylinder from z = 0).
    value = distance, limit = radius; violated if value < limit. One entry per (route, zone) (key ``nofly``).
``turn``
    Largest turn ``180° - α`` at the interior vertices of ``control_points`` (α the angle
    between the two legs, ``atan2(|u×w|, u·w)``; a zero-length leg is no turn). value =
    largest turn, limit = ``planner.max_turn_deg``; violated if value > limit.
``reported_heading``
    That largest turn against the route's ``max_heading_change_deg``: violated if they
    differ by more than 0.1° (value = reported, limit = measured).
``max_range``
    Polyline length ``L`` (sum of segment lengths) against the UAV's ``max_range``.
``reported_length``
    The route's ``length`` against ``L``: violated if they differ by more than 1 % of ``L``
    (value = reported, limit = L).
``speed``
    The route's ``speed`` outside the UAV's ``[vmin, vmax]`` (limit = the bound crossed).
``wait``
    ``wait_h`` outside the UAV's ``wait`` window (``[0, 0]`` when the plan gives none).
``max_time``
    Flight time ``L / speed`` against the UAV's ``max_time``.
``reported_time``
    ``time_h`` against the constant-speed timing it must follow: ``time_h[0] = wait_h`` and
    ``time_h[k] = wait_h + s_k / speed`` (``s_k`` the polyline length up to sample k).
    value = the largest difference, limit = 1 % of ``L / speed`` (plus the time tolerance).
``payload``
    The mission point's ``payload`` (value) above the UAV's ``payload`` (limit).
``order``
    For each ``[a, b]`` in ``order`` (a before b): the arrival time (last ``time_h``) of the
    route to ``b`` (value; ``uav``/``target`` = that route, ``before_uav``/``before_target`` =
    the route to ``a``) earlier than the arrival at ``a`` (limit). Equal times pass: Eq. (22)
    is strict, but equality within rounding cannot be told from it (the planner keeps a margin).
``separation``
    For each pair of UAVs i < j, over the time both are airborne (from the later first
    ``time_h`` to the earlier last one): positions are piecewise linear in time, so the
    difference is linear between the merged sample times and its smallest norm is exact.
    value = smallest distance, limit = scenario ``min_separation``; violated if value < limit.
    Reported as ``uav = i``, ``target`` = i's mission point, with ``other_uav = j``,
    ``other_target`` and ``time`` (h) of the closest approach.
``reported_separation``
    The plan's top-level ``min_separation`` larger than the smallest distance over all pairs
    by more than 1 % (value = reported, limit = measured).
``ceiling``
    Highest trajectory ``z`` above the lower of ``planner.ceiling`` (Alg. 3's key-point cap)
    and ``scenario.airspace.ceiling`` (each checked when the plan gives it).
``reported_mission``
    ``uav<i>.waypoints`` does not fly the checked legs: its NAV_WAYPOINT rows after home are
    not the samples ``mission.samples`` names (count, altitude; x and y in a local frame).
mission legs
    The straight legs a flight controller flies, home then the trajectory samples
    ``routes[k].mission.samples`` (what ``uav<i>.waypoints`` holds), get the same terrain,
    band, radar, no-fly and ceiling checks; their violations carry ``part = "mission legs"``.
    Their reported ``mission.min_terrain_clearance`` is checked like the route's.
``endpoints``
    The trajectory must start at the UAV's start and end at its mission point: value = the
    larger of the two gaps, limit = 0.
``assignment``
    Not a permutation (N != M, or a mission point taken twice): value = distinct mission
    points taken, limit = M; ``uav``/``target`` null.

Tolerances are the plan contract's (``fdsjax._contract``, the same numbers the planner judges
with; ``tol`` replaces its ``REL_TOL``; ``S`` = the largest absolute coordinate of the terrain
grid, its heights, the trajectories and control points, at least 1, so that float32 rounding in
the planner is not flagged): a length limit ``ℓ`` (clearance, distance, range, separation,
endpoint gap) is violated beyond ``tol·max(1, |ℓ|) + 16·ε₃₂·S`` (ε₃₂ = 2⁻²³); a time, speed,
wait or payload limit beyond ``tol·max(1, |ℓ|)``; an angle beyond ``ANGLE_TOL_DEG`` (1e-3°).
The ``reported_*`` comparisons use the stated 1 % / 0.1° margins plus these.

Every violation is a dict ``{"constraint", "uav", "target", "value", "limit"}`` (the
vocabulary of ``plan.json``'s ``violations``) plus ``"detail"``, a sentence for people,
``"kind"`` (``"constraint"``, or ``"report"`` for the `REPORT_CHECKS`), and for threats the
index (``"radar"`` / ``"nofly"``), for order and separation the other route. The
``reported_*`` and ``endpoints`` entries are inconsistencies of the plan with itself: no plan
can report them, so :func:`compare_with_reported` always returns them.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import warnings
from pathlib import Path

import numpy as np

from ._contract import (
    ANGLE_TOL_DEG,
    HEADING_REPORT_DEG,
    PLAN_CONSTRAINTS,
    REL_TOL,
    REPORT_REL,
    PlanError,
    length_slack,
    load_plan,
    rel_slack,
    scene_scale,
)

__all__ = [
    "CONSTRAINTS",
    "REPORT_CHECKS",
    "TerrainGrid",
    "compare_with_reported",
    "read_terrain",
    "verify_document",
    "verify_plan",
]

#: Checks of the plan against itself (its reports, its trajectory ends): no plan reports them.
REPORT_CHECKS = (
    "reported_mission",
    "reported_clearance",
    "reported_heading",
    "reported_length",
    "reported_time",
    "reported_separation",
    "endpoints",
)

#: Every constraint name the verifier can return.
CONSTRAINTS = PLAN_CONSTRAINTS + REPORT_CHECKS



# --------------------------------------------------------------------------- terrain


@dataclasses.dataclass(frozen=True)
class TerrainGrid:
    """A height grid: ``z[i, j]`` at ``(x0 + j*dx, y0 + i*dy)``, rows south to north (float64)."""

    z: np.ndarray
    x0: float
    y0: float
    dx: float
    dy: float

    @property
    def xs(self) -> np.ndarray:
        return self.x0 + np.arange(self.z.shape[1]) * self.dx

    @property
    def ys(self) -> np.ndarray:
        return self.y0 + np.arange(self.z.shape[0]) * self.dy

    def height(self, x, y) -> np.ndarray:
        """Bilinear height at points (x, y), clamped to the edge value outside the grid."""
        ny, nx = self.z.shape
        fx = np.clip((np.asarray(x, dtype=np.float64) - self.x0) / self.dx, 0.0, nx - 1)
        fy = np.clip((np.asarray(y, dtype=np.float64) - self.y0) / self.dy, 0.0, ny - 1)
        j = np.minimum(np.floor(fx).astype(np.int64), nx - 2)
        i = np.minimum(np.floor(fy).astype(np.int64), ny - 2)
        u, v = fx - j, fy - i
        z = self.z
        return (1 - v) * ((1 - u) * z[i, j] + u * z[i, j + 1]) + v * (
            (1 - u) * z[i + 1, j] + u * z[i + 1, j + 1]
        )


def read_terrain(path: str | os.PathLike, *, unit: str | None = None) -> TerrainGrid:
    """Read a plan's terrain GeoTIFF with rasterio into a `TerrainGrid`.

    The raster's transform is in the plan's local frame and units (as ``Terrain.to_geotiff``
    writes it); pixel centres are the nodes. When the file carries fdsjax's
    ``FDSJAX_GRID`` tag and it agrees with the transform, its exact float32 node spacing is
    used.

    Args:
        path: the GeoTIFF.
        unit: the plan's length unit; if the file records another (``FDSJAX_UNIT``), it is an
            error.

    Raises:
        ValueError: unreadable file, rotated transform, nodata cells, or a unit mismatch.
    """
    import rasterio
    from rasterio.errors import NotGeoreferencedWarning, RasterioError

    name = os.fspath(path)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", NotGeoreferencedWarning)
            with rasterio.open(name) as src:
                band = src.read(1).astype(np.float64)
                valid = src.read_masks(1) != 0
                t = src.transform
                tags = src.tags()
    except (RasterioError, OSError) as e:
        raise ValueError(f"terrain: cannot read {name!r}: {e}") from None
    if t.b != 0 or t.d != 0 or t.a == 0 or t.e == 0:
        raise ValueError(f"terrain: {name!r} has a rotated, sheared or degenerate transform")
    bad = ~valid | ~np.isfinite(band)
    if bad.any():
        raise ValueError(f"terrain: {name!r} has {int(bad.sum())} nodata or non-finite cells")
    if band.shape[0] < 2 or band.shape[1] < 2:
        raise ValueError(f"terrain: {name!r} must be at least 2x2, got {band.shape}")
    file_unit = tags.get("FDSJAX_UNIT", "")
    if unit is not None and file_unit and file_unit != unit:
        raise ValueError(f"terrain: {name!r} is in {file_unit!r}, the plan in {unit!r}")
    H, W = band.shape
    if t.e < 0:
        band, y0, dy = band[::-1], t.f + (H - 0.5) * t.e, -t.e
    else:
        y0, dy = t.f + 0.5 * t.e, t.e
    if t.a < 0:
        band, x0, dx = band[:, ::-1], t.c + (W - 0.5) * t.a, -t.a
    else:
        x0, dx = t.c + 0.5 * t.a, t.a
    try:
        g = json.loads(tags["FDSJAX_GRID"])
        exact = tuple(float(g[k]) for k in ("x0", "y0", "dx", "dy"))
        if np.allclose(exact, (x0, y0, dx, dy), rtol=1e-6, atol=1e-6 * max(dx, dy)):
            x0, y0, dx, dy = exact
    except (KeyError, ValueError, TypeError):
        pass
    return TerrainGrid(np.ascontiguousarray(band), float(x0), float(y0), float(dx), float(dy))


# --------------------------------------------------------------------------- geometry


def _line_params(a: np.ndarray, d: np.ndarray, lines: np.ndarray, axis: int):
    """(segment index, t in (0, 1)) of every crossing of segments a + t d with the lines."""
    lo = np.minimum(a[:, axis], a[:, axis] + d[:, axis])
    hi = np.maximum(a[:, axis], a[:, axis] + d[:, axis])
    i0 = np.searchsorted(lines, lo, side="right")
    i1 = np.searchsorted(lines, hi, side="left")
    cnt = np.maximum(i1 - i0, 0)
    seg = np.repeat(np.arange(len(a)), cnt)
    if seg.size == 0:
        return seg, np.zeros(0)
    offs = np.arange(seg.size) - np.repeat(np.cumsum(cnt) - cnt, cnt)
    vals = lines[np.repeat(i0, cnt) + offs]
    t = (vals - a[seg, axis]) / d[seg, axis]  # cnt > 0 only where d != 0
    keep = (t > 0) & (t < 1)
    return seg[keep], t[keep]


def min_clearance(points: np.ndarray, grid: TerrainGrid) -> tuple[float, np.ndarray]:
    """Exact lowest ``z - h(x, y)`` along the polyline `points` [S, 3]; returns (value, where)."""
    p = np.asarray(points, dtype=np.float64)
    a, d = p[:-1], p[1:] - p[:-1]
    n = len(a)
    segs = [np.arange(n), np.arange(n)]
    ts = [np.zeros(n), np.ones(n)]
    # The clamp makes the boundary lines breakpoints too; they are in xs / ys.
    for axis, lines in ((0, grid.xs), (1, grid.ys)):
        s, t = _line_params(a, d, lines, axis)
        segs.append(s)
        ts.append(t)
    seg = np.concatenate(segs)
    t = np.concatenate(ts)
    order = np.lexsort((t, seg))
    seg, t = seg[order], t[order]
    same = (seg[1:] == seg[:-1]) & (t[1:] > t[:-1])
    s, ta, tb = seg[:-1][same], t[:-1][same], t[1:][same]

    def clear(s, t):
        q = a[s] + t[:, None] * d[s]
        return q[:, 2] - grid.height(q[:, 0], q[:, 1]), q

    c0, q0 = clear(s, ta)
    cm, _ = clear(s, 0.5 * (ta + tb))
    c1, _ = clear(s, tb)
    # On one grid cell the clearance is c(u) = A u^2 + B u + C in u = (t - ta)/(tb - ta).
    A = 2.0 * (c0 + c1 - 2.0 * cm)
    B = c1 - c0 - A
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.where(A > 0, -B / (2.0 * A), -1.0)
    inside = (u > 0) & (u < 1)
    cands_c = [c0, c1]
    cands_q = [q0, a[s] + tb[:, None] * d[s]]
    if inside.any():
        cv, qv = clear(s[inside], ta[inside] + u[inside] * (tb[inside] - ta[inside]))
        cands_c.append(cv)
        cands_q.append(qv)
    c = np.concatenate(cands_c)
    q = np.concatenate(cands_q)
    k = int(np.argmin(c))
    return float(c[k]), q[k]


def _closest(a: np.ndarray, b: np.ndarray, c: np.ndarray):
    """Per segment a-b: distance from point c and the parameter of the closest point."""
    d = b - a
    dd = np.sum(d * d, axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(dd > 0, np.sum((c - a) * d, axis=-1) / dd, 0.0)
    t = np.clip(t, 0.0, 1.0)
    dist = np.sqrt(np.sum((c - (a + t[:, None] * d)) ** 2, axis=-1))
    return dist, t


def _radar_distance(p: np.ndarray, center) -> tuple[float, np.ndarray]:
    """Smallest 3-D distance from the polyline to a point; (value, closest point)."""
    a, b = p[:-1], p[1:]
    dist, t = _closest(a, b, np.asarray(center, dtype=np.float64))
    k = int(np.argmin(dist))
    return float(dist[k]), a[k] + t[k] * (b[k] - a[k])


def _nofly_distance(p: np.ndarray, center, height: float):
    """Smallest horizontal distance to the axis over the polyline's part with z <= height."""
    a, b = p[:-1], p[1:]
    za, dz = a[:, 2], b[:, 2] - a[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        th = np.where(dz != 0, (height - za) / dz, 0.0)
    lo = np.where(dz < 0, th, 0.0)
    hi = np.where(dz > 0, th, 1.0)
    ok = np.where(dz == 0, za <= height, (hi >= 0) & (lo <= 1))
    if not ok.any():
        return math.inf, None
    lo, hi = np.clip(lo[ok], 0, 1), np.clip(hi[ok], 0, 1)
    d = (b - a)[ok]
    a2 = a[ok] + lo[:, None] * d
    b2 = a[ok] + hi[:, None] * d
    dist, t = _closest(a2[:, :2], b2[:, :2], np.asarray(center, dtype=np.float64))
    k = int(np.argmin(dist))
    return float(dist[k]), a2[k] + t[k] * (b2[k] - a2[k])


def max_turn_deg(control_points: np.ndarray) -> float:
    """Largest 180° − α at the interior vertices of a polygon (0 for a zero-length leg)."""
    c = np.asarray(control_points, dtype=np.float64)
    u = c[:-2] - c[1:-1]
    w = c[2:] - c[1:-1]
    cross = np.linalg.norm(np.cross(u, w), axis=-1)
    dot = np.sum(u * w, axis=-1)
    alpha = np.degrees(np.arctan2(cross, dot))
    short = (np.linalg.norm(u, axis=-1) == 0) | (np.linalg.norm(w, axis=-1) == 0)
    turn = np.where(short, 0.0, 180.0 - alpha)
    return float(turn.max()) if turn.size else 0.0


def min_separation(t1, p1, t2, p2) -> tuple[float, float] | None:
    """Exact smallest distance of two routes flown linearly in time; (value, when) or None.

    Only the time both are airborne counts (between each route's first and last time);
    None when those intervals do not overlap.
    """
    t1, t2 = np.asarray(t1, np.float64), np.asarray(t2, np.float64)
    p1, p2 = np.asarray(p1, np.float64), np.asarray(p2, np.float64)
    lo, hi = max(t1[0], t2[0]), min(t1[-1], t2[-1])
    if lo > hi:
        return None
    ts = np.concatenate([t1, t2, [lo, hi]])
    ts = np.unique(ts[(ts >= lo) & (ts <= hi)])

    def at(t, tt, pp):
        return np.stack([np.interp(t, tt, pp[:, k]) for k in range(3)], axis=-1)

    r = at(ts, t1, p1) - at(ts, t2, p2)
    if len(ts) == 1:
        return float(np.linalg.norm(r[0])), float(ts[0])
    d = r[1:] - r[:-1]
    dd = np.sum(d * d, axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(dd > 0, -np.sum(r[:-1] * d, axis=-1) / dd, 0.0)
    s = np.clip(s, 0.0, 1.0)
    dist = np.linalg.norm(r[:-1] + s[:, None] * d, axis=-1)
    k = int(np.argmin(dist))
    return float(dist[k]), float(ts[k] + s[k] * (ts[k + 1] - ts[k]))


# --------------------------------------------------------------------------- checks


def _viol(out, constraint, uav, target, value, limit, detail, **extra):
    v = {
        "constraint": constraint,
        "uav": uav,
        "target": target,
        "value": float(value),
        "limit": float(limit),
        "kind": "report" if constraint in REPORT_CHECKS else "constraint",
        "detail": detail,
    }
    v.update(extra)
    out.append(v)


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _fmt(x: float) -> str:
    return f"{x:.6g}"


def _where(q) -> str:
    return "(" + ", ".join(_fmt(float(v)) for v in q) + ")"


def verify_document(doc: dict, grid: TerrainGrid, *, tol: float = REL_TOL) -> list[dict]:
    """Re-measure every constraint of a (schema-valid) plan document on `grid`.

    See the module docstring for each measurement and tolerance.

    Args:
        doc: a plan document that passes ``check_plan_document``.
        grid: its terrain.
        tol: relative tolerance (> 0 and finite).

    Returns:
        The violations found, each a dict (module docstring).
    """
    if (
        isinstance(tol, bool)
        or not isinstance(tol, (int, float))
        or not (math.isfinite(tol) and tol >= 0)
    ):
        raise ValueError(f"tol: must be a finite number >= 0, got {tol!r}")
    s = doc["scenario"]
    unit = doc["units"]["length"]
    uavs, targets = s["uavs"], s["targets"]
    planner = doc["planner"]
    n, m = len(uavs), len(targets)
    routes = doc["routes"]
    out: list[dict] = []

    scale = scene_scale(
        grid.z,
        [grid.x0, grid.y0, grid.xs[-1], grid.ys[-1]],
        *(r["trajectory"] for r in routes),
        *(r["control_points"] for r in routes),
    )

    def len_slack(limit):
        return length_slack(limit, scale, tol)

    def rel_slack_(limit):
        return rel_slack(limit, tol)

    # -- assignment (Eq. 12)
    assign = doc["assignment"]
    distinct = len(set(assign))
    if n != m or distinct != m:
        _viol(
            out,
            "assignment",
            None,
            None,
            distinct,
            m,
            f"assignment {assign} is not a permutation of the {m} mission points "
            f"({n} UAVs, {distinct} distinct mission points)",
        )

    air = s.get("airspace") or {}
    min_c = float(air["min_clearance"]) if _is_number(air.get("min_clearance")) \
        else float(planner["min_clearance"])
    max_agl = float(air["max_agl"]) if _is_number(air.get("max_agl")) else math.inf
    turn_lim = float(planner["max_turn_deg"])
    ceilings = [float(v) for v in (planner.get("ceiling"), air.get("ceiling")) if _is_number(v)]
    ceiling = min(ceilings) if ceilings else None

    def geometry(p, who, i, j, what):
        """Terrain band (endpoints exempt), radars, no-fly zones and ceiling of a polyline."""
        where = {"part": what} if what else {}
        # An endpoint's height above ground is its clearance; the end segments need only
        # the lower of min_clearance and it, and may reach the higher of max_agl and it.
        e0, e1 = min_clearance(p[[0, 0]], grid)[0], min_clearance(p[[-1, -1]], grid)[0]
        if len(p) == 2:
            parts = [(p, min(min_c, e0, e1), max(max_agl, e0, e1), True)]
        else:
            parts = [(p[:2], min(min_c, e0), max(max_agl, e0), True),
                     (p[-2:], min(min_c, e1), max(max_agl, e1), True)]
            if len(p) > 3:
                parts.append((p[1:-1], min_c, max_agl, False))
        for part, need, top, end in parts:
            c, q = min_clearance(part, grid)
            if c < need - len_slack(need):
                _viol(out, "terrain_clearance", i, j, c, need,
                      f"{who}: terrain clearance {_fmt(c)} {unit} at {_where(q)} is below "
                      f"min_clearance {_fmt(need)}"
                      + (" (an end segment: the lower of min_clearance and its endpoint's "
                         "own clearance)" if end else ""), **where)
            if math.isfinite(top):
                h, qh = min_clearance(part * [1.0, 1.0, -1.0], mirrored)
                h = -h
                if h > top + len_slack(top):
                    _viol(out, "max_agl", i, j, h, top,
                          f"{who}: {_fmt(h)} {unit} above the terrain at "
                          f"{_where(qh * [1.0, 1.0, -1.0])}, above max_agl {_fmt(top)}", **where)

        for k, rad in enumerate(s["radars"]):
            dist, q = _radar_distance(p, rad["center"])
            if dist < rad["radius"] - len_slack(rad["radius"]):
                _viol(
                    out,
                    "radar",
                    i,
                    j,
                    dist,
                    rad["radius"],
                    f"{who}: inside radar {k}: {_fmt(dist)} {unit} from its centre at "
                    f"{_where(q)} (radius {_fmt(rad['radius'])})",
                    radar=k,
                    **where,
                )
        for k, z in enumerate(s["nofly"]):
            dist, q = _nofly_distance(p, z["center"], float(z["height"]))
            if dist < z["radius"] - len_slack(z["radius"]):
                _viol(
                    out,
                    "nofly",
                    i,
                    j,
                    dist,
                    z["radius"],
                    f"{who}: inside no-fly zone {k}: {_fmt(dist)} {unit} from its axis at "
                    f"{_where(q)} (radius {_fmt(z['radius'])}, height {_fmt(z['height'])})",
                    nofly=k,
                    **where,
                )
        if ceiling is not None and p[:, 2].max() > ceiling + len_slack(ceiling):
            k = int(np.argmax(p[:, 2]))
            _viol(
                out,
                "ceiling",
                i,
                j,
                p[k, 2],
                ceiling,
                f"{who}: climbs to z = {_fmt(p[k, 2])} {unit} at {_where(p[k])}, "
                f"above the ceiling {_fmt(ceiling)}",
                **where,
            )

    mirrored = TerrainGrid(-grid.z, grid.x0, grid.y0, grid.dx, grid.dy)
    arrival: dict[int, tuple[int, float]] = {}
    for r in routes:
        i, j = r["uav"], r["target"]
        u, tg = uavs[i], targets[j]
        who = f"UAV {i} -> mission point {j}"
        p = np.asarray(r["trajectory"], dtype=np.float64)
        th = np.asarray(r["time_h"], dtype=np.float64)
        seg = np.linalg.norm(np.diff(p, axis=0), axis=-1)
        L = float(seg.sum())
        arrival.setdefault(j, (i, float(th[-1])))

        gap = max(
            float(np.linalg.norm(p[0] - np.asarray(u["start"], float))),
            float(np.linalg.norm(p[-1] - np.asarray(tg["position"], float))),
        )
        if gap > len_slack(0.0):
            _viol(
                out,
                "endpoints",
                i,
                j,
                gap,
                0.0,
                f"{who}: trajectory ends are {_fmt(gap)} {unit} from the UAV start / mission point",
            )

        geometry(p, who, i, j, "")
        c, q = min_clearance(p, grid)
        rep_c = float(r["min_terrain_clearance"])
        if c < rep_c - len_slack(rep_c):
            _viol(
                out,
                "reported_clearance",
                i,
                j,
                c,
                rep_c,
                f"{who}: between samples the clearance drops to {_fmt(c)} {unit} at "
                f"{_where(q)}, below the reported min_terrain_clearance {_fmt(rep_c)}",
            )

        ms = r.get("mission")
        if ms is not None and "samples" in ms:
            # The straight legs between the mission's waypoints are what flies.
            legs = np.concatenate([p[:1], p[np.asarray(ms["samples"], dtype=np.int64)]])
            geometry(legs, f"{who} (mission legs)", i, j, "mission legs")
            rep_m = float(ms["min_terrain_clearance"])
            cm, qm = min_clearance(legs, grid)
            if cm < rep_m - len_slack(rep_m):
                _viol(out, "reported_clearance", i, j, cm, rep_m,
                      f"{who}: the mission legs drop to {_fmt(cm)} {unit} above the terrain at "
                      f"{_where(qm)}, below their reported min_terrain_clearance {_fmt(rep_m)}")

        turn = max_turn_deg(r["control_points"])
        if turn > turn_lim + ANGLE_TOL_DEG:
            _viol(
                out,
                "turn",
                i,
                j,
                turn,
                turn_lim,
                f"{who}: a {_fmt(turn)}° turn at a control point exceeds max_turn_deg "
                f"{_fmt(turn_lim)}",
            )
        rep_turn = float(r["max_heading_change_deg"])
        if abs(rep_turn - turn) > HEADING_REPORT_DEG + ANGLE_TOL_DEG:
            _viol(
                out,
                "reported_heading",
                i,
                j,
                rep_turn,
                turn,
                f"{who}: reported max_heading_change_deg {_fmt(rep_turn)}, measured {_fmt(turn)}",
            )

        D = float(u["max_range"])
        if L > D + len_slack(D):
            _viol(
                out,
                "max_range",
                i,
                j,
                L,
                D,
                f"{who}: route length {_fmt(L)} {unit} exceeds max_range {_fmt(D)}",
            )
        rep_L = float(r["length"])
        if abs(rep_L - L) > REPORT_REL * L + len_slack(L):
            _viol(
                out,
                "reported_length",
                i,
                j,
                rep_L,
                L,
                f"{who}: reported length {_fmt(rep_L)} {unit}, the trajectory is {_fmt(L)}",
            )

        v = float(r["speed"])
        vmin, vmax = (float(x) for x in u["speed"])
        if v < vmin - rel_slack_(vmin):
            _viol(
                out,
                "speed",
                i,
                j,
                v,
                vmin,
                f"{who}: speed {_fmt(v)} {unit}/h is below the UAV's minimum {_fmt(vmin)}",
            )
        elif v > vmax + rel_slack_(vmax):
            _viol(
                out,
                "speed",
                i,
                j,
                v,
                vmax,
                f"{who}: speed {_fmt(v)} {unit}/h is above the UAV's maximum {_fmt(vmax)}",
            )

        w = float(r["wait_h"])
        wlo, whi = (float(x) for x in u.get("wait", (0.0, 0.0)))
        if w < wlo - rel_slack_(wlo):
            _viol(
                out,
                "wait",
                i,
                j,
                w,
                wlo,
                f"{who}: wait {_fmt(w)} h is shorter than the UAV's minimum {_fmt(wlo)}",
            )
        elif w > whi + rel_slack_(whi):
            _viol(
                out,
                "wait",
                i,
                j,
                w,
                whi,
                f"{who}: wait {_fmt(w)} h is longer than the UAV's maximum {_fmt(whi)}",
            )

        flight = L / v
        T = float(u["max_time"])
        if flight > T + rel_slack_(T):
            _viol(
                out,
                "max_time",
                i,
                j,
                flight,
                T,
                f"{who}: flight time {_fmt(flight)} h (length / speed) exceeds max_time {_fmt(T)}",
            )
        expected = w + np.concatenate([[0.0], np.cumsum(seg)]) / v
        dev = float(np.max(np.abs(th - expected)))
        allowed = REPORT_REL * flight + rel_slack_(max(w + flight, 1.0))
        if dev > allowed:
            k = int(np.argmax(np.abs(th - expected)))
            _viol(
                out,
                "reported_time",
                i,
                j,
                dev,
                allowed,
                f"{who}: time_h[{k}] = {_fmt(th[k])} h, but wait {_fmt(w)} + distance / speed "
                f"gives {_fmt(expected[k])}",
            )

        need, cap = float(tg["payload"]), float(u["payload"])
        if need > cap + rel_slack_(cap):
            _viol(
                out,
                "payload",
                i,
                j,
                need,
                cap,
                f"{who}: mission point needs payload {_fmt(need)}, the UAV carries {_fmt(cap)}",
            )

    # -- order (Eq. 21-22)
    for a, b in s["order"]:
        if a in arrival and b in arrival:
            (ia, ta), (ib, tb) = arrival[a], arrival[b]
            if tb < ta - rel_slack_(ta):
                _viol(
                    out,
                    "order",
                    ib,
                    b,
                    tb,
                    ta,
                    f"mission point {b} (UAV {ib}) is reached at {_fmt(tb)} h, before mission "
                    f"point {a} (UAV {ia}) at {_fmt(ta)} h, but order requires {a} before {b}",
                    before_uav=ia,
                    before_target=a,
                )

    # -- separation (deconfliction)
    sep_lim = float(s["min_separation"])
    overall = None
    by_uav = sorted(routes, key=lambda r: r["uav"])
    for x in range(len(by_uav)):
        for y in range(x + 1, len(by_uav)):
            r1, r2 = by_uav[x], by_uav[y]
            res = min_separation(r1["time_h"], r1["trajectory"], r2["time_h"], r2["trajectory"])
            if res is None:
                continue
            dist, when = res
            overall = dist if overall is None else min(overall, dist)
            if dist < sep_lim - len_slack(sep_lim):
                _viol(
                    out,
                    "separation",
                    r1["uav"],
                    r1["target"],
                    dist,
                    sep_lim,
                    f"UAVs {r1['uav']} and {r2['uav']} come within {_fmt(dist)} {unit} of each "
                    f"other at t = {_fmt(when)} h (min_separation {_fmt(sep_lim)})",
                    other_uav=r2["uav"],
                    other_target=r2["target"],
                    time=when,
                )
    rep_sep = doc["min_separation"]
    if overall is not None and rep_sep is not None:
        rep_sep = float(rep_sep)
        if rep_sep > overall * (1 + REPORT_REL) + len_slack(overall):
            _viol(
                out,
                "reported_separation",
                None,
                None,
                rep_sep,
                overall,
                f"reported min_separation {_fmt(rep_sep)} {unit}, the smallest distance "
                f"between airborne UAVs is {_fmt(overall)}",
            )
    return out


def off_grid_notes(doc: dict, grid: TerrainGrid) -> list[str]:
    """Notes (not violations) on routes that leave the terrain grid: each route whose
    trajectory samples lie outside the box of the grid's nodes by more than 1e-6 of its
    larger side. The box is convex, so the straight segments between the samples, and the
    mission legs (between a subset of them), are never farther out. Outside the grid the
    height is the edge's (clamped, as the plan judged it): ground the file does not have,
    so the clearance there is only as good as that guess."""
    lo = np.array([grid.x0, grid.y0])
    hi = np.array([grid.xs[-1], grid.ys[-1]])
    unit = doc["units"]["length"]
    out = []
    for r in doc["routes"]:
        p = np.asarray(r["trajectory"], dtype=np.float64)[:, :2]
        past = np.maximum(np.maximum(lo - p, p - hi), 0.0)
        far = float(np.max(np.hypot(past[:, 0], past[:, 1]), initial=0.0))
        if far > 1e-6 * float(np.max(hi - lo)):
            out.append(f"UAV {r['uav']} -> mission point {r['target']}: the route leaves the "
                       f"terrain grid by {_fmt(far)} {unit} (grid x [{_fmt(lo[0])}, "
                       f"{_fmt(hi[0])}], y [{_fmt(lo[1])}, {_fmt(hi[1])}]); its clearance there "
                       "is checked against the edge's heights, not ground the file has")
    return out


def verify_plan(out_dir: str | os.PathLike, *, tol: float = REL_TOL,
                notes: list | None = None) -> list[dict]:
    """Re-check a written plan folder: ``plan.json`` against its terrain GeoTIFF.

    Args:
        out_dir: the folder with ``plan.json`` and the terrain file it names.
        tol: relative tolerance (module docstring).
        notes: a list to which what is not a violation but worth a look is appended
            (`off_grid_notes`).

    Returns:
        The violations found (module docstring); empty when the plan satisfies everything.

    Raises:
        PlanError: ``plan.json`` is missing, not JSON, or fails the schema check.
        ValueError: the terrain file cannot be read.
    """
    folder = Path(out_dir)
    if not folder.is_dir():
        raise PlanError([f"{folder}: not a folder"], source=str(folder))
    doc = load_plan(folder / "plan.json")
    grid = read_terrain(folder / doc["scenario"]["terrain"], unit=doc["units"]["length"])
    if notes is not None:
        notes.extend(off_grid_notes(doc, grid))
    return verify_document(doc, grid, tol=tol) + _mission_files(folder, doc)


_UNIT_M = {"km": 1000.0, "m": 1.0}


def _mission_files(folder: Path, doc: dict) -> list[dict]:
    """Each ``uav<i>.waypoints`` flies the legs that were checked: ``reported_mission``.

    The NAV_WAYPOINT rows after home must be the trajectory samples ``mission.samples``
    names, one row each, at their altitude (metres); in a local frame their x and y too
    (a global frame's latitude and longitude are not re-derived here).
    """
    out: list[dict] = []
    k = _UNIT_M.get(doc["units"]["length"], 1.0)
    for r in doc["routes"]:
        i, j = r["uav"], r["target"]
        path = folder / f"uav{i}.waypoints"
        ms = r.get("mission")
        if not path.exists() or ms is None or "samples" not in ms:
            continue
        rows = [line.split("\t") for line in path.read_text(encoding="utf-8").splitlines()[1:]]
        try:
            nav = [(int(q[2]), float(q[8]), float(q[9]), float(q[10]))
                   for q in rows if len(q) == 12 and int(q[3]) == 16][1:]  # after home
        except ValueError:
            nav = None
        want = np.asarray(r["trajectory"], dtype=np.float64)[np.asarray(ms["samples"])] * k
        if nav is None or len(nav) != len(want):
            _viol(out, "reported_mission", i, j, -1 if nav is None else len(nav), len(want),
                  f"UAV {i} -> mission point {j}: {path.name} has "
                  f"{'unreadable' if nav is None else len(nav)} waypoint rows after home, the "
                  f"plan's mission has {len(want)}")
            continue
        got = np.array([[x, y, z] for _, x, y, z in nav])
        local = np.array([f == 4 for f, *_ in nav])
        err = np.abs(got[:, 2] - want[:, 2])
        err = np.where(local, np.maximum(err, np.abs(got[:, :2] - want[:, :2]).max(axis=1)), err)
        worst = int(np.argmax(err))
        if err[worst] > 1e-6 * max(1.0, float(np.abs(want).max())):
            _viol(out, "reported_mission", i, j, float(err[worst]), 0.0,
                  f"UAV {i} -> mission point {j}: {path.name} waypoint {worst + 1} is "
                  f"{_fmt(err[worst])} m from the trajectory sample the plan's mission names")
    return out


def compare_with_reported(found: list[dict], reported: list[dict]) -> list[dict]:
    """The found violations the plan did not report.

    A found violation is reported when some entry of `reported` has the same
    ``constraint`` and agrees on ``uav`` and ``target``, where ``None`` on either side
    matches anything (a plan may report a team-level breach). A route the plan itself
    reports as no plan (an ``assignment`` entry naming its UAV: a pair not searched, whose
    route is a straight placeholder) covers every constraint found on it, separation with it
    included (the plan leaves such a UAV out of its separation checks); never a ``report``
    kind or ``endpoints`` entry (inconsistencies of the document itself).

    Args:
        found: violations from :func:`verify_plan`.
        reported: the plan's ``violations``.

    Returns:
        The unreported ones, in `found`'s order.
    """

    def agree(a, b):
        return a is None or b is None or a == b

    placeholder = {r["uav"] for r in reported
                   if r.get("constraint") == "assignment" and r.get("uav") is not None}

    def covered(f):
        return (f.get("kind", "constraint") == "constraint" and f["constraint"] != "endpoints"
                and (f["uav"] in placeholder or f.get("other_uav") in placeholder))

    return [
        f
        for f in found
        if not covered(f) and not any(
            r.get("constraint") == f["constraint"]
            and agree(r.get("uav"), f["uav"])
            and agree(r.get("target"), f["target"])
            for r in reported
        )
    ]
