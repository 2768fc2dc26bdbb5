"""The pipeline's exact route checks: what `plan()` measures on each assigned route.

A route is flown as the straight segments between its trajectory samples (the geometry
``plan.json`` states). Everything here is exact on that polyline, no sampling:

* `route_checks` (JAX, jit-able, vmapped over routes in `plan()`): the closest approach of
  the segments to each radar centre (3-D) and to each no-fly axis (horizontal, over the parts
  of the segments at or below the zone's top), and the highest point;
* `route_clearance` (host, float64): the lowest height above the bilinear terrain. On one grid
  cell the terrain is ``z00 + a·u + b·v + c·u·v`` with ``u, v`` linear along a segment, so the
  clearance is a quadratic in the segment parameter whose coefficients are written out from the
  cell's four corners; each segment is cut where it crosses a grid line and each piece's
  minimum is at an end or at the quadratic's vertex;
* `route_off_grid` (host, float64): how far a route leaves the terrain grid (beyond it the
  terrain is the edge's heights, clamped: ground the raster, or the window read of it,
  does not have), for the warning `off_grid_warnings` words;
* `route_turn_deg` (host, float64): the largest heading change between consecutive legs of the
  control polygon;
* `route_violations`: those measurements against the limits, with the plan contract's
  tolerances (``_contract``), as plan.json ``violations`` entries.

The independent re-check of a written plan is ``_verify`` (its own code for every one of these).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ._contract import ANGLE_TOL_DEG, length_slack, scene_scale
from ._xla import clip, where

__all__ = [
    "plan_scale",
    "route_checks",
    "route_clearance",
    "route_band",
    "route_bands",
    "route_clearances",
    "route_off_grid",
    "off_grid_warnings",
    "route_turn_deg",
    "route_turns_deg",
    "segment_band",
    "segment_bands",
    "route_violations",
]


def route_checks(traj, threats):
    """Threat checks of one route [S, 3] flown as straight segments between its samples.

    Returns:
        radar: [R] exact closest distance of the route's segments to each radar centre;
        nofly: [Z] exact closest horizontal distance to each no-fly axis over the parts of
            the segments at or below the zone's height (inf if the route is never that low);
        zmax: the highest point.
    """
    a, b = traj[:-1], traj[1:]
    d = b - a

    def seg_point_t(c, a, d, lo, hi):
        # Parameter in [lo, hi] of the point of a + t·d closest to c (d may be zero).
        dd = jnp.sum(d * d)
        t = where(dd > 0, jnp.sum((c - a) * d) / where(dd > 0, dd, 1.0), 0.0)
        return clip(t, lo, hi)

    def radar_dist(c):
        t = jax.vmap(lambda aa, dd: seg_point_t(c, aa, dd, 0.0, 1.0))(a, d)
        q = a + t[:, None] * d
        return jnp.sqrt(jnp.min(jnp.sum((q - c) ** 2, axis=-1)))

    def nofly_dist(c2, h):
        # Sub-interval [t0, t1] of each segment with z <= h (z is linear along it).
        dz = d[:, 2]
        tz = (h - a[:, 2]) / where(dz == 0, 1.0, dz)
        t0 = where(dz < 0, jnp.maximum(tz, 0.0), 0.0)
        t1 = where(dz > 0, jnp.minimum(tz, 1.0), 1.0)
        never = (t0 > t1) | (a[:, 2] + 0.5 * (t0 + t1) * dz > h)
        t = jax.vmap(lambda aa, dd, lo, hi: seg_point_t(c2, aa[:2], dd[:2], lo, hi))(a, d, t0, t1)
        q = a[:, :2] + t[:, None] * d[:, :2]
        d2 = where(never, jnp.inf, jnp.sum((q - c2) ** 2, axis=-1))
        return jnp.sqrt(jnp.min(d2))

    rd = jax.vmap(radar_dist)(threats.radar_center)
    nd = jax.vmap(nofly_dist)(threats.nofly_center, threats.nofly_height)
    return rd, nd, jnp.max(traj[:, 2])


def _segment_minima(a, b, z, x0, y0, dx, dy) -> np.ndarray:
    """Lowest clearance over each segment a[k]→b[k] ([n, 3] each, float64); returns [n]."""
    ny, nx = z.shape
    n = len(a)
    size = np.array([nx - 1.0, ny - 1.0])
    # Fractional grid coordinates along each segment: f(t) = fa + t·df.
    fa = (a[:, :2] - [x0, y0]) / [dx, dy]
    df = (b[:, :2] - a[:, :2]) / [dx, dy]
    # Every grid line a segment crosses (the edge lines 0 and n-1 too: the clamp starts
    # there) as a segment parameter, in a [n, width] table padded with NaN.
    cols = [np.zeros((n, 1)), np.ones((n, 1))]
    for k in (0, 1):
        lo = np.clip(np.ceil(np.minimum(fa[:, k], fa[:, k] + df[:, k])), 0, size[k])
        hi = np.clip(np.floor(np.maximum(fa[:, k], fa[:, k] + df[:, k])), 0, size[k])
        cnt = np.where((df[:, k] != 0) & (hi >= lo), hi - lo + 1, 0).astype(np.int64)
        width = int(cnt.max(initial=0))
        if width:
            lines = lo[:, None] + np.arange(width)[None]
            with np.errstate(divide="ignore", invalid="ignore"):
                t = (lines - fa[:, k : k + 1]) / df[:, k : k + 1]
            cols.append(np.where(np.arange(width)[None] < cnt[:, None], np.clip(t, 0, 1), np.nan))
    ts = np.sort(np.concatenate(cols, axis=1), axis=1)  # NaN sorts last
    ta, tb = ts[:, :-1], ts[:, 1:]
    ok = np.isfinite(tb) & (tb >= ta)
    ta, tb = np.where(ok, ta, 0.0), np.where(ok, tb, 0.0)
    fm = fa[:, None] + 0.5 * (ta + tb)[..., None] * df[:, None]  # [n, P, 2] piece midpoints
    inside = (fm >= 0) & (fm <= size)
    cell = np.clip(np.floor(fm), 0, size - 1).astype(np.int64)
    j, i = cell[..., 0], cell[..., 1]
    # u(t) = pu + qu·t in the piece's cell (constant where the edge clamp holds it); same for v.
    fa_b = np.broadcast_to(fa[:, None], fm.shape)
    df_b = np.broadcast_to(df[:, None], fm.shape)
    pq = np.where(inside, fa_b, np.clip(fm, 0, size)) - cell
    qq = np.where(inside, df_b, 0.0)
    pu, pv, qu, qv = pq[..., 0], pq[..., 1], qq[..., 0], qq[..., 1]
    z00, z10, z01, z11 = z[i, j], z[i, j + 1], z[i + 1, j], z[i + 1, j + 1]
    au, av, c = z10 - z00, z01 - z00, z11 - z10 - z01 + z00
    za, dz = a[:, 2:3], (b - a)[:, 2:3]
    c2 = -c * qu * qv
    c1 = dz - au * qu - av * qv - c * (pu * qv + pv * qu)
    c0 = za - z00 - au * pu - av * pv - c * pu * pv

    def clear(t):
        return c0 + c1 * t + c2 * t * t

    with np.errstate(divide="ignore", invalid="ignore"):
        tv = np.where(c2 > 0, -c1 / (2.0 * c2), ta)
    tv = np.where((tv > ta) & (tv < tb), tv, ta)
    m = np.minimum(np.minimum(clear(ta), clear(tb)), clear(tv))
    return np.min(np.where(ok, m, np.inf), axis=1)


#: Segments `_segment_minima` takes at once (its tables are ``[segments, grid lines]``).
_CHUNK = 1 << 15


def _minima(a, b, z, x0, y0, dx, dy) -> np.ndarray:
    """`_segment_minima` in chunks of segments (each segment's value does not depend on the
    others, so the result is the same; only the peak memory is bounded)."""
    if len(a) <= _CHUNK:
        return _segment_minima(a, b, z, x0, y0, dx, dy)
    return np.concatenate([_segment_minima(a[k:k + _CHUNK], b[k:k + _CHUNK], z, x0, y0, dx, dy)
                           for k in range(0, len(a), _CHUNK)])


def route_clearances(trajs, terrain) -> np.ndarray:
    """`route_clearance` of a batch of routes ``[..., S, 3]``; returns ``[...]``."""
    p = np.asarray(trajs, np.float64)
    batch, s = p.shape[:-2], p.shape[-2]
    p = p.reshape(-1, s, 3)
    m = _minima(p[:, :-1].reshape(-1, 3), p[:, 1:].reshape(-1, 3), *_grid(terrain))
    return m.reshape(len(p), s - 1).min(axis=1).reshape(batch)


def _grid(terrain):
    return (np.asarray(terrain.z, np.float64),
            float(terrain.x0), float(terrain.y0), float(terrain.dx), float(terrain.dy))


def segment_band(traj, terrain, min_clearance: float, max_agl: float) -> dict:
    """The height-above-ground band of one route, per segment, endpoints exempt.

    Exact on the polyline (float64): each segment's lowest clearance and highest height
    above the bilinear terrain (the latter as the lowest clearance of the route mirrored in
    z, on the mirrored terrain). The first and last segments only need the clearance of
    their own endpoint when that is lower than ``min_clearance`` (a take-off from the
    ground), and may reach that endpoint's height above ground when it is higher than
    ``max_agl`` (configs/README.md, "[airspace]").

    Returns:
        ``low``, ``need``: [S-1] each segment's lowest clearance and its required clearance;
        ``high``, ``top``: [S-1] each segment's highest height above ground and its limit.
    """
    return {k: v[0] for k, v in segment_bands(np.asarray(traj)[None], terrain, min_clearance,
                                              max_agl).items()}


def _segments(trajs, terrain):
    """Routes ``[..., S, 3]`` as float64 ``p`` [R, S, 3], their batch shape, the terrain
    grid and every segment's ends ``a``, ``b`` [R (S-1), 3]."""
    p = np.asarray(trajs, np.float64)
    batch, s = p.shape[:-2], p.shape[-2]
    p = p.reshape(-1, s, 3)
    return p, batch, _grid(terrain), p[:, :-1].reshape(-1, 3), p[:, 1:].reshape(-1, 3)


def _point_clearances(p, grid) -> np.ndarray:
    """Height above the terrain of every point of ``p`` [..., 3] (`_minima` of the
    zero-length segment at the point), float64 ``[...]``."""
    pts = p.reshape(-1, 3)
    return _minima(pts, pts, *grid).reshape(p.shape[:-1])


def _limits(p, grid, min_clearance: float, max_agl: float, end_clear=None):
    """Each segment's required clearance and height-above-ground limit, ``(need, top)``
    [R, S-1], of routes ``p`` [R, S, 3]: the end segments exempt down (up) to their own
    endpoint's clearance (`segment_band`). ``end_clear`` [R, 2]: those clearances, when the
    caller has them (`_point_clearances` of the endpoints)."""
    r, s = p.shape[:2]
    if end_clear is None:
        end_clear = _point_clearances(p[:, [0, -1]], grid)
    need = np.full((r, s - 1), float(min_clearance))
    top = np.full((r, s - 1), float(max_agl))
    need[:, 0] = np.minimum(need[:, 0], end_clear[:, 0])
    need[:, -1] = np.minimum(need[:, -1], end_clear[:, 1])
    top[:, 0] = np.maximum(top[:, 0], end_clear[:, 0])
    top[:, -1] = np.maximum(top[:, -1], end_clear[:, 1])
    return need, top


def segment_bands(trajs, terrain, min_clearance: float, max_agl: float) -> dict:
    """`segment_band` of a batch of routes ``[..., S, 3]``, vectorised over all their
    segments at once; each value ``[..., S-1]``."""
    p, batch, grid, a, b = _segments(trajs, terrain)
    r, s = p.shape[:2]
    z, rest = grid[0], grid[1:]
    low = _minima(a, b, *grid).reshape(r, s - 1)
    flip = np.array([1.0, 1.0, -1.0])
    high = -_minima(a * flip, b * flip, -z, *rest).reshape(r, s - 1)
    need, top = _limits(p, grid, min_clearance, max_agl)
    out = {"low": low, "need": need, "high": high, "top": top}
    return {k: v.reshape(batch + (s - 1,)) for k, v in out.items()}


def route_band(traj, terrain, min_clearance: float, max_agl: float) -> dict:
    """`segment_band` reduced to each limit's worst segment (what `route_violations` judges).

    Returns:
        ``clearance``, ``clearance_limit``: the clearance and required clearance of the
        segment that falls furthest below its requirement; ``agl``, ``agl_limit``: the
        height above ground and limit of the segment that rises furthest above its limit
        (with ``max_agl = inf``, the highest segment and inf).
    """
    return {k: float(v[0]) for k, v in route_bands(np.asarray(traj)[None], terrain,
                                                   min_clearance, max_agl).items()}


#: Grid nodes per side of the window `_segment_bounds` bounds a segment's terrain by.
_WINDOW = 5


def _segment_bounds(a, b, z, x0, y0, dx, dy):
    """Cheap bounds of each segment's terrain: ``(hmin, hmax)`` [n], the lowest and highest
    grid node of the node rectangle its horizontal extent spans (the bilinear terrain over
    the segment lies between them); ``-inf, +inf`` where the rectangle is wider than
    `_WINDOW` nodes."""
    ny, nx = z.shape
    size = np.array([nx - 1.0, ny - 1.0])
    fa = (a[:, :2] - [x0, y0]) / [dx, dy]
    fb = fa + (b[:, :2] - a[:, :2]) / [dx, dy]
    lo = np.clip(np.floor(np.minimum(fa, fb)), 0, size).astype(np.int64)
    hi = np.clip(np.ceil(np.maximum(fa, fb)), 0, size).astype(np.int64)
    w = _WINDOW
    ok = np.all(hi - lo < w, axis=1)
    d = np.arange(w)
    jj = np.minimum(lo[:, 0, None] + d, nx - 1)  # [n, w] columns
    ii = np.minimum(lo[:, 1, None] + d, ny - 1)  # [n, w] rows
    inside = ((d[None, :, None] <= (hi - lo)[:, None, 1, None])
              & (d[None, None, :] <= (hi - lo)[:, None, 0, None]))  # [n, row, col]
    zz = z[ii[:, :, None], jj[:, None, :]]
    hmin = np.where(ok, np.min(np.where(inside, zz, np.inf), axis=(1, 2)), -np.inf)
    hmax = np.where(ok, np.max(np.where(inside, zz, -np.inf), axis=(1, 2)), np.inf)
    return hmin, hmax


def route_bands(trajs, terrain, min_clearance: float, max_agl: float) -> dict:
    """`route_band` of a batch of routes ``[..., S, 3]``; each value ``[...]``.

    The same numbers as `route_band` of each route alone, bit for bit, with most segments
    never computed exactly: every segment's clearance is first bounded cheaply (above by
    its endpoints' clearances, below by its lowest endpoint over the highest grid node
    under it, `_segment_bounds`; likewise its height above ground), and only the segments
    whose bound can reach the route's worst are computed exactly (`_segment_minima`). The
    worst segment (the first of equal ones) is always among them, so its value is exact.
    """
    p, batch, grid, a, b = _segments(trajs, terrain)
    r, s = p.shape[:2]
    z, rest = grid[0], grid[1:]
    # Every sample's clearance [r, s] (its endpoints' also set the end segments' limits).
    c = _point_clearances(p, grid)
    need, top = _limits(p, grid, min_clearance, max_agl, end_clear=c[:, [0, -1]])
    # Bounds of each segment's lowest clearance `low` and highest height above ground
    # `high`, widened by far more than the exact computation's rounding.
    hmin, hmax = (x.reshape(r, s - 1) for x in _segment_bounds(a, b, *grid))
    za, zb = p[:, :-1, 2], p[:, 1:, 2]
    tol = 1e-9 * (1.0 + float(np.max(np.abs(z), initial=0.0)) + float(np.max(np.abs(p[..., 2]))))
    low_up = np.minimum(c[:, :-1], c[:, 1:]) + tol
    low_lo = np.minimum(za, zb) - hmax - tol
    high_lo = np.maximum(c[:, :-1], c[:, 1:]) - tol
    high_up = np.maximum(za, zb) - hmin + tol
    agl_key = np.isfinite(max_agl)
    # Candidates: segments whose largest possible deficit reaches the largest sure one.
    # (Written as "not below", so a NaN anywhere in a route makes all its segments
    # candidates: it then gets exactly the unpruned computation.)
    cand_l = ~((need - low_lo) < np.max(need - low_up, axis=1, keepdims=True))
    off = top if agl_key else 0.0
    cand_h = ~((high_up - off) < np.max(high_lo - off, axis=1, keepdims=True))
    low = np.full((r, s - 1), np.inf)
    high = np.full((r, s - 1), -np.inf)
    fl, fh = cand_l.reshape(-1), cand_h.reshape(-1)
    flip = np.array([1.0, 1.0, -1.0])
    low.reshape(-1)[fl] = _minima(a[fl], b[fl], *grid)
    high.reshape(-1)[fh] = -_minima(a[fh] * flip, b[fh] * flip, -z, *rest)

    def at(x, k):
        return np.take_along_axis(x, k[..., None], axis=-1)[..., 0]

    k = np.argmax(np.where(cand_l, need - low, -np.inf), axis=-1)
    h = np.argmax(np.where(cand_h, high - top if agl_key else high, -np.inf), axis=-1)
    out = {"clearance": at(low, k), "clearance_limit": at(need, k),
           "agl": at(high, h), "agl_limit": at(top, h)}
    return {key: v.reshape(batch) for key, v in out.items()}


def route_clearance(traj, terrain) -> float:
    """Exact lowest height above the terrain along a route flown as straight segments.

    Host-side, float64, vectorised over segments (module docstring); tested against dense
    brute force and against the verifier's independent code.
    """
    return float(route_clearances(np.asarray(traj)[None], terrain)[0])


def route_off_grid(trajs, terrain) -> np.ndarray:
    """How far each route ``[..., S, 3]`` leaves the terrain grid: the largest horizontal
    distance of its samples outside the box of the grid's nodes, ``[...]`` (float64; 0 where
    it stays on the grid, and within ``1e-6`` of the box's larger side, the rounding of a
    point moved onto the edge). The box is convex, so a straight segment between two
    samples is never farther out than its ends: the samples bound the flown polyline.

    Outside the grid `Terrain.height` holds the edge's heights (clamped), so the clearance
    checks there judge ground the raster does not have; past the edge of a window read from
    a large raster (`Terrain.from_raster(window=)`) the raster had ground there that was not
    read."""
    p = np.asarray(trajs, np.float64)
    x0, y0, dx, dy = (float(v) for v in (terrain.x0, terrain.y0, terrain.dx, terrain.dy))
    ny, nx = np.asarray(terrain.z).shape
    lo, hi = np.array([x0, y0]), np.array([x0 + (nx - 1) * dx, y0 + (ny - 1) * dy])
    out = np.maximum(np.maximum(lo - p[..., :2], p[..., :2] - hi), 0.0)
    d = np.sqrt(np.sum(out * out, axis=-1)).max(axis=-1, initial=0.0)
    return np.where(d > 1e-6 * float(np.max(hi - lo)), d, 0.0)


def off_grid_warnings(trajs, terrain, unit: str, perm=None) -> list[str]:
    """One warning per route of ``trajs`` [N, S, 3] that leaves the terrain grid
    (`route_off_grid`): UAV, mission point (``perm``), how far and past which edge, and
    what the plan took for the ground there."""
    p = np.asarray(trajs, np.float64)
    far = route_off_grid(p, terrain)
    xmin, xmax, ymin, ymax = terrain.extent
    out = []
    for i in np.flatnonzero(far):
        q = p[i, :, :2]
        edges = [name for name, past in (("west", q[:, 0] < xmin), ("east", q[:, 0] > xmax),
                                         ("south", q[:, 1] < ymin), ("north", q[:, 1] > ymax))
                 if past.any()]
        j = "" if perm is None else f" -> mission point {int(np.asarray(perm)[i])}"
        out.append(f"route of UAV {int(i)}{j} leaves the terrain grid by {far[i]:.3g} {unit} "
                   f"past its {'/'.join(edges)} edge (x [{xmin:.6g}, {xmax:.6g}], y "
                   f"[{ymin:.6g}, {ymax:.6g}]): there the plan took the ground as the edge's "
                   "heights (ground it did not read: beyond the raster, or beyond the window "
                   "read of it); check the clearance there on a larger DEM")
    return out


def route_turn_deg(control_points) -> float:
    """Largest heading change (degrees) between consecutive legs of a control polygon.

    ``atan2(|d1 × d2|, d1 · d2)`` for legs ``d1``, ``d2`` (float64); a zero-length leg is
    no turn.
    """
    return float(route_turns_deg(np.asarray(control_points)[None])[0])


def route_turns_deg(control_points) -> np.ndarray:
    """`route_turn_deg` of a batch of control polygons ``[..., C, 3]``; returns ``[...]``."""
    c = np.asarray(control_points, np.float64)
    legs = np.diff(c, axis=-2)
    d1, d2 = legs[..., :-1, :], legs[..., 1:, :]
    turn = np.degrees(np.arctan2(np.linalg.norm(np.cross(d1, d2), axis=-1),
                                 np.sum(d1 * d2, axis=-1)))
    return turn.max(axis=-1) if turn.shape[-1] else np.zeros(turn.shape[:-1])


def route_violations(
    scenario, perm, *, clearance, turn, radar_distance, nofly_distance, max_z, scale,
    clearance_limit=None, agl=None, agl_limit=None,
) -> list[dict]:
    """The route-level violations of an assignment (plan.json ``violations`` entries).

    Each route's measurements (arrays over UAVs, as `plan()` gathers them) against the
    scenario's limits, with the contract's tolerances: ``terrain_clearance``, ``radar``,
    ``nofly``, ``turn`` and ``ceiling`` (``airspace.ceiling``, and ``planner.ceiling``,
    Algorithm 3's key-point cap, where it is lower).
    `scale` is the scene's `scene_scale` (float32 rounding slack of length limits).
    With `route_band`'s per-route ``clearance_limit`` (endpoints exempt) the clearance is
    judged against it instead of ``airspace.min_clearance``; with ``agl``/``agl_limit``
    the band's top is judged too (``max_agl``).
    """
    p = scenario.planner
    air = scenario.airspace
    # The airspace ceiling, and Alg. 3's key-point cap, which the flown B-spline keeps
    # (its convex hull) unless the key points were placed by hand.
    ceiling = min(p.ceiling, air.ceiling)
    out = []

    def slack(limit):
        return length_slack(limit, scale)

    for i in range(scenario.n_uavs):
        j = int(perm[i])
        c = float(clearance[i])
        need = air.min_clearance if clearance_limit is None else float(clearance_limit[i])
        if c < need - slack(need):
            out.append(dict(constraint="terrain_clearance", uav=i, target=j, value=c,
                            limit=need))
        if agl is not None and np.isfinite(agl_limit[i]):
            h, top = float(agl[i]), float(agl_limit[i])
            if h > top + slack(top):
                out.append(dict(constraint="max_agl", uav=i, target=j, value=h, limit=top))
        for r, radar in enumerate(scenario.radars):
            if radar_distance[i, r] < radar.radius - slack(radar.radius):
                out.append(dict(constraint="radar", uav=i, target=j,
                                value=float(radar_distance[i, r]), limit=float(radar.radius),
                                radar=r))
        for z, zone in enumerate(scenario.nofly):
            if nofly_distance[i, z] < zone.radius - slack(zone.radius):
                out.append(dict(constraint="nofly", uav=i, target=j,
                                value=float(nofly_distance[i, z]), limit=float(zone.radius),
                                nofly=z))
        if turn[i] > p.max_turn_deg + ANGLE_TOL_DEG:
            out.append(dict(constraint="turn", uav=i, target=j, value=float(turn[i]),
                            limit=float(p.max_turn_deg)))
        if max_z[i] > ceiling + slack(ceiling):
            out.append(dict(constraint="ceiling", uav=i, target=j, value=float(max_z[i]),
                            limit=float(ceiling)))
    return out


def plan_scale(terrain, trajectories, control_points) -> float:
    """`scene_scale` of a plan: terrain grid corners and heights, routes, control points."""
    xs, ys = terrain.xs(), terrain.ys()
    return scene_scale(np.asarray(terrain.z), [xs[0], ys[0], xs[-1], ys[-1]],
                       np.asarray(trajectories), np.asarray(control_points))
