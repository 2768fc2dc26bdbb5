"""Terrain following in a narrow height-above-ground band (``[airspace] max_agl``).

A drone's airspace is a band such as 30-120 m above the ground. The pair search flies a
clamped cubic B-spline of ``K + 3`` control points (K = 5 key points): its height cannot
follow 25 km of ridges and valleys inside a 90 m band, so every pair fails the band
(``terrain_clearance`` below, ``max_agl`` above) however good its horizontal route is. A height
profile needs roughly one control point per terrain feature.

`follow_route` keeps a route's horizontal curve and fits its height profile anew:

1. the route's control points are written exactly on a finer basis of
   ``C_f = factor · K + 3`` control points (`fdsjax._refine.insertion_matrix`: knot insertion,
   the same curve), so the horizontal curve is unchanged;
2. the curve is sampled at ``S_f`` points evenly spaced in horizontal arc length (the flown
   polyline follows the curve where it bends, not where the parameter is dense);
3. each straight segment's horizontal footprint is fixed, so its terrain's highest and
   lowest points are known exactly (`fdsjax._routecheck._minima` of the segment at z = 0:
   the bilinear terrain's exact extremes along it); z is linear along a segment, so both its
   ends inside ``[highest + min_clearance, lowest + max_agl]`` (with a margin) keep the whole
   segment inside the band: sound between samples;
4. the samples' heights are linear in the control points' z: one LP (scipy's HiGHS) finds
   the z of the ``C_f`` control points minimising the control polygon's total climb and
   descent, inside the band at every sample, under the ceiling, the endpoints fixed, and
   with the turn rule kept at every vertex of the polygon: the heading change between two
   legs is at most the horizontal heading change plus the change of climb angle (a
   spherical triangle inequality), and the climb angle changes by at most the change of
   slope (``atan`` is 1-Lipschitz), so ``|s_j - s_{j-1}| <= max_turn - Δφ_j`` (slopes
   ``s_j = Δz_j / h_j``, linear in z) keeps every vertex within ``max_turn_deg``.

The result is then judged by the plan's own exact checks (`fdsjax._pairs.check_pairs`); a
route whose LP has no solution (a ridge the band cannot clear on this horizontal curve, a
slope the turn rule forbids) keeps its unfollowed route and the checks report what it
violates.

`follow_pairs` does it for the pairs of a plan that fail their checks, in band mode only
(`band_mode`: along some straight line of the distance-only assignment the band is narrower
than the ground's spread around the best smooth curve, the rule of
`fdsjax._defaults._band_warning`, or no smooth curve from the start's height to the mission
point's stays inside it, or the routes leave the band and the feasible pairs admit no
complete assignment, `band_blocks`), so a pair is not thrown away by the assignment because
the coarse z cannot follow the ground. Every pair then has the same finer shapes (the others
exactly their own polyline, resampled by inserting points on its segments, and their own
curve's knot-inserted control points), so `plan()` carries on with one array per field.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["FOLLOW_CONTROL_SPACING", "FOLLOW_SAMPLE_SPACING", "band_blocks", "band_columns",
           "band_mode", "flat_problem", "follow_pairs", "follow_route", "follow_shapes"]

#: Horizontal spacing of the followed route's samples, in terrain grid cells (the smaller
#: of dx, dy): the band is kept between samples at the cost of the ground's rise over one
#: segment. Measured on swarm16-band's 256 DE pairs: 0.5, 0.75 and 1 cell (a control point
#: every 3, 3, 2 samples) all made 251 pairs feasible, 12.3, 7.9 and 8.4 CPU-s, summed
#: length 6467.4, 6458.1 and 6458.7 km (fewer samples: a polyline closer to its chords).
FOLLOW_SAMPLE_SPACING = 0.75
#: Horizontal spacing of the finer basis' control points, in samples.
FOLLOW_CONTROL_SPACING = 3
#: Most samples a followed route gets (shapes stay bounded on very long routes).
MAX_SAMPLES = 4000
#: The band's margin on each side, as a fraction of its width (float32 storage of the
#: trajectory, the end segments).
MARGIN = 0.02
#: The turn rule's margin (degrees) in the LP; the exact check judges the result.
TURN_MARGIN_DEG = 0.25


def band_mode(scenario, pairs=None, todo=None) -> bool:
    """Whether the scenario's AGL band is too narrow for the coarse route's height, along
    some straight line of the distance-only assignment: the rule of
    `fdsjax._defaults._band_warning` (`band_spread`: the ground spreads wider than the band
    around the best curve of the pair search's ``K + 3`` control points), or no such curve
    from the start's height to the mission point's stays inside the band
    (`band_ends_fit`); or, given the checked ``pairs`` and ``todo`` ([N, M] bool, the
    searched pairs that fail), where the straight lines fit but the routes do not: the
    feasible pairs admit no complete assignment and some failing pair's route leaves the
    band (`band_blocks`). `plan()` asks only where some pair fails its checks."""
    from ._defaults import band_ends_fit, band_spread

    if not math.isfinite(scenario.airspace.max_agl):
        return False
    c = scenario.planner.key_points + 3
    if band_spread(scenario, c) is not None or band_ends_fit(scenario, c) is not None:
        return True
    return pairs is not None and band_blocks(scenario, pairs, todo)


def band_blocks(scenario, pairs, todo) -> bool:
    """Whether the band keeps the plan from any feasible assignment: the feasible pairs
    (`fdsjax._pairs.check_pairs`' verdict) hold no complete matching
    (`fdsjax._candidates.deficient`; a pair not searched counted as open) and some pair
    of ``todo`` ([N, M] bool) is below
    ``min_clearance`` or above ``max_agl`` somewhere along its route (`route_bands`, the
    endpoints exempt as in the checks). A route around threats can leave straight lines'
    ground far behind: round 12's var-ridge-valley (a 50-300 m band, mission points on ridge
    tops and in a valley bottom of a 1.8 km relief) had every straight line inside the band's
    reach and 7 of 9 pairs out of the band, no UAV 0 pair feasible."""
    from ._candidates import deficient
    from ._routecheck import route_bands

    todo = np.asarray(todo, bool)
    ok = np.asarray(pairs.feasible, bool)
    if getattr(pairs, "searched", None) is not None:
        # Pairs not searched (not candidates) count as open: the candidate repair searches
        # those where they are missing (a swarm's outlying cluster is no band problem).
        ok = ok | ~np.asarray(pairs.searched, bool)
    if not todo.any() or deficient(ok) is None:
        return False
    air = scenario.airspace
    b = route_bands(np.asarray(pairs.trajectory)[todo], scenario.terrain, air.min_clearance,
                    air.max_agl)
    return bool(np.any((b["clearance"] < b["clearance_limit"]) | (b["agl"] > b["agl_limit"])))


def flat_problem(problem, columns: bool = False):
    """The pair problem with its terrain laid flat far below every route (the horizontal
    polish of band mode: `fdsjax.polish` on it shortens the horizontal route around the
    threats, the terrain judging nothing; the heights come from `follow_route` after).

    ``columns``: the threats become what they are to a route inside the band
    (`band_columns`): every radar and no-fly zone a no-fly column over its reach into the
    band, as tall as the sky. On the flat problem the route's coarse height is free, so a
    radar dome kept as a ball can be flown over (or a no-fly zone's top) where the followed
    route, 30-130 m above the ground, then passes through it (round 13: var-band100-steep
    seed 4's horizontally polished routes 0.54 of a radar's radius from its centre, over the
    dome). Other shapes than the problem's: `plan()` asks for it only where the first
    horizontal polish leaves no complete assignment.
    """
    z = problem.terrain.z
    low = jnp.min(z) - 100.0 * (1.0 + jnp.max(z) - jnp.min(z))
    if not columns:
        return eqx.tree_at(lambda q: q.terrain.z, problem, jnp.full_like(z, low))
    cols = band_columns(problem.terrain, problem.threats, float(problem.min_clearance),
                        float(problem.max_agl))
    return eqx.tree_at(lambda q: (q.terrain.z, q.threats, q.search_threats), problem,
                       (jnp.full_like(z, low), cols, cols))


#: Height of `band_columns`' columns above the highest terrain, in units of its relief + 1.
COLUMN_TOP = 100.0


def band_columns(terrain, threats, min_clearance: float, max_agl: float):
    """``threats`` as seen from inside the height-above-ground band: no radars, and every
    radar and no-fly zone a no-fly column (``Z + R`` of them, radars last) whose radius is the
    threat's reach into the band, as tall as the sky (host numpy, float64).

    A threat's reach is the largest horizontal distance from its axis of a grid node whose
    band can touch it: the band over a node spans ``[lo + min_clearance, hi + max_agl]``, lo
    and hi the lowest and highest terrain over the node's neighbouring cells (the bilinear
    terrain between nodes stays within them); a radar ball of radius R centred at height c
    touches it where ``d² + dist(c, band)² < R²``, a no-fly zone of top h where
    ``lo + min_clearance < h`` inside its radius. One cell's diagonal is added (a node's
    neighbourhood), the whole radius kept at most. A threat out of the band's reach gets
    radius 0 (no column). An infinite ``max_agl`` (no band) keeps each threat's radius."""
    from ._threats import Threats

    z = np.asarray(terrain.z)
    x0, y0 = float(terrain.x0), float(terrain.y0)
    sx, sy = float(terrain.dx), float(terrain.dy)
    ny, nx = z.shape
    diag = math.hypot(sx, sy)
    z_max, z_min = float(z.max()), float(z.min())
    top_h = z_max + COLUMN_TOP * (1.0 + z_max - z_min)

    def reach(cx, cy, r, touches):
        """The farthest touching node's distance + diag (at most r), on the grid's window
        around the disc (a raster of 1e8 cells is never copied)."""
        w = r + 2.0 * diag
        j = np.arange(max(int(math.floor(min((cx - w - x0) / sx, (cx + w - x0) / sx))), 0),
                      min(int(math.ceil(max((cx - w - x0) / sx, (cx + w - x0) / sx))) + 1, nx))
        i = np.arange(max(int(math.floor(min((cy - w - y0) / sy, (cy + w - y0) / sy))), 0),
                      min(int(math.ceil(max((cy - w - y0) / sy, (cy + w - y0) / sy))) + 1, ny))
        if not (len(i) and len(j)):
            return 0.0
        # Lowest and highest ground over each node's neighbouring cells.
        ii = np.clip(np.concatenate([[i[0] - 1], i, [i[-1] + 1]]), 0, ny - 1)
        jj = np.clip(np.concatenate([[j[0] - 1], j, [j[-1] + 1]]), 0, nx - 1)
        sub = np.asarray(z[np.ix_(ii, jj)], np.float64)
        win = np.stack([sub[a:a + len(i), b:b + len(j)] for a in range(3) for b in range(3)])
        lo, hi = win.min(0), win.max(0)
        band_lo = lo + min_clearance
        band_hi = hi + max_agl if math.isfinite(max_agl) else np.full_like(hi, np.inf)
        d2 = (x0 + j[None, :] * sx - cx) ** 2 + (y0 + i[:, None] * sy - cy) ** 2
        hit = (d2 < (r + diag) ** 2) & touches(d2, band_lo, band_hi)
        if not hit.any():
            return 0.0
        return float(min(r, math.sqrt(float(d2[hit].max())) + diag))

    rc = np.asarray(threats.radar_center, np.float64).reshape(-1, 3)
    rr = np.asarray(threats.radar_radius, np.float64).reshape(-1)
    nc = np.asarray(threats.nofly_center, np.float64).reshape(-1, 2)
    nr = np.asarray(threats.nofly_radius, np.float64).reshape(-1)
    nh = np.asarray(threats.nofly_height, np.float64).reshape(-1)
    radii = []
    for (cx, cy), r, h in zip(nc, nr, nh):
        radii.append(reach(cx, cy, r, lambda d2, lo, hi, h=h: lo < h))
    for (cx, cy, cz), r in zip(rc, rr):
        def ball(d2, lo, hi, cz=cz, r=r):
            dz = np.maximum(np.maximum(lo - cz, cz - hi), 0.0)
            return d2 + dz * dz < r * r
        radii.append(reach(cx, cy, r, ball))
    dt = jnp.asarray(threats.nofly_radius).dtype
    centers = np.concatenate([nc, rc[:, :2]], axis=0)
    return Threats(radar_center=jnp.zeros((0, 3), dt), radar_radius=jnp.zeros((0,), dt),
                   radar_k=jnp.zeros((0,), dt),
                   nofly_center=jnp.asarray(centers, dt), nofly_radius=jnp.asarray(radii, dt),
                   nofly_height=jnp.full((len(radii),), top_h, dt))


def _grid(terrain):
    from ._routecheck import _grid as g

    return g(terrain)


def _terrain_range(xy, grid):
    """Exact highest and lowest bilinear terrain height along each horizontal segment of the
    polyline ``xy`` [S, 2]: ``(hmax, hmin)`` [S-1] (the lowest clearance of the segment at
    z = 0 is ``-hmax``; of the same on the terrain mirrored, ``hmin``)."""
    from ._routecheck import _minima

    z, *rest = grid
    p = np.concatenate([xy, np.zeros((len(xy), 1))], axis=1)
    a, b = p[:-1], p[1:]
    hmax = -_minima(a, b, z, *rest)
    hmin = _minima(a, b, -z, *rest)
    return hmax, hmin


def _design(n_control: int, u):
    """Sparse ``[len(u), n_control]`` clamped cubic B-spline basis at parameters ``u`` (the
    knots of `fdsjax._spline.bspline_matrix`; scipy's design matrix), a row at ``u = 0``
    or ``1`` exactly the end control point."""
    from scipy import sparse
    from scipy.interpolate import BSpline

    from ._spline import _clamped_knots

    u = np.clip(np.asarray(u, np.float64), 0.0, 1.0)
    B = sparse.csr_matrix(BSpline.design_matrix(u, _clamped_knots(n_control), 3))
    ends = np.nonzero((u == 0.0) | (u == 1.0))[0]
    want = np.where(u[ends] == 0.0, 0, n_control - 1)
    exact = lambda r, w: np.array_equal(B[[r]].toarray()[0], np.eye(n_control)[w])
    if not all(exact(r, w) for r, w in zip(ends, want)):
        B = B.tolil()  # (scipy's rows there are already exact: kept as a guarantee)
        for r, w in zip(ends, want):
            B[r, :] = 0.0
            B[r, w] = 1.0
        B = sparse.csr_matrix(B)
    return B


def _arc_params(ctrl_xy, n_samples: int, dense: int | None = None):
    """Parameters ``u`` [n_samples] of the clamped cubic B-spline of ``ctrl_xy`` [C, 2] at
    evenly spaced horizontal arc length (interpolated on a dense parameter grid)."""
    c = len(ctrl_xy)
    dense = dense or 16 * n_samples
    u = np.linspace(0.0, 1.0, dense)
    xy = _design(c, u) @ ctrl_xy
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
    if s[-1] <= 0:
        return np.linspace(0.0, 1.0, n_samples)
    target = np.linspace(0.0, s[-1], n_samples)
    out = np.interp(target, s, u)
    out[0], out[-1] = 0.0, 1.0
    return out


def follow_shapes(scenario, lengths_xy, n_key: int) -> tuple[int, int]:
    """``(factor, n_samples)`` for routes of horizontal lengths ``lengths_xy``: samples every
    `FOLLOW_SAMPLE_SPACING` grid cells along the longest, a control point every
    `FOLLOW_CONTROL_SPACING` samples (``factor · n_key + 3`` control points)."""
    t = scenario.terrain
    ds = FOLLOW_SAMPLE_SPACING * min(abs(float(t.dx)), abs(float(t.dy)))
    longest = float(np.max(lengths_xy, initial=0.0))
    n_samples = int(min(MAX_SAMPLES, max(64, math.ceil(longest / ds) + 1)))
    factor = max(1, math.ceil((n_samples / FOLLOW_CONTROL_SPACING) / n_key))
    return factor, n_samples


def follow_route(ctrl, scenario, factor: int, n_samples: int, grid=None) -> dict:
    """Fit the height profile of one route (control points ``ctrl`` [K+3, 3]) inside the
    band on ``factor · K + 3`` control points, its horizontal curve kept (module docstring).

    Returns ``{"ok": bool (the LP solved), "control_points": [C_f, 3],
    "trajectory": [n_samples, 3], "status": str}`` (float64).
    """
    from scipy import sparse
    from scipy.optimize import Bounds, LinearConstraint, milp

    from ._refine import insertion_matrix

    ctrl = np.asarray(ctrl, np.float64)
    c0 = len(ctrl)
    cf = (c0 - 3) * factor + 3
    P = insertion_matrix(c0, cf) @ ctrl
    P[0], P[-1] = ctrl[0], ctrl[-1]
    grid = _grid(scenario.terrain) if grid is None else grid
    air = scenario.airspace
    p = scenario.planner
    u = _arc_params(ctrl[:, :2], n_samples)  # the same curve as P's, on C0 points: cheap
    B = _design(cf, u)                                      # [S, C_f], sparse
    xy = B @ P[:, :2]
    hmax, hmin = _terrain_range(xy, grid)
    band = air.max_agl - air.min_clearance
    m = MARGIN * band
    lo_seg, hi_seg = hmax + air.min_clearance + m, hmin + air.max_agl - m
    S = n_samples
    lo = np.full(S, -np.inf)
    hi = np.full(S, np.inf)
    lo[:-1] = np.maximum(lo[:-1], lo_seg)
    lo[1:] = np.maximum(lo[1:], lo_seg)
    hi[:-1] = np.minimum(hi[:-1], hi_seg)
    hi[1:] = np.minimum(hi[1:], hi_seg)
    ceiling = min(p.ceiling, air.ceiling)
    if math.isfinite(ceiling):
        hi = np.minimum(hi, ceiling - m)
    inner = np.arange(1, S - 1)  # the endpoints are fixed (their own exemption covers them)
    # Variables: z [C_f], t [C_f - 1] with t_j >= |z_{j+1} - z_j|; minimise sum t. Rows are
    # two-sided (scipy's milp with no integer variable: HiGHS' LP).
    nz, nt = cf, cf - 1
    D = sparse.diags([-np.ones(nt), np.ones(nt)], [0, 1], shape=(nt, nz), format="csr")
    I_t = sparse.identity(nt, format="csr")
    Bi = B[inner]
    rows = [sparse.hstack([D, -I_t]), sparse.hstack([D, I_t]),
            sparse.hstack([Bi, sparse.csr_matrix((len(inner), nt))])]
    lbs = [np.full(nt, -np.inf), np.zeros(nt), lo[inner]]
    ubs = [np.zeros(nt), np.full(nt, np.inf), hi[inner]]
    # The turn rule: |s_j - s_{j-1}| <= max_turn - horizontal heading change at vertex j.
    leg = np.diff(P[:, :2], axis=0)
    h = np.hypot(leg[:, 0], leg[:, 1])
    good = h > 1e-9 * (1.0 + float(np.max(h, initial=0.0)))
    if cf > 2:
        a, b = leg[:-1], leg[1:]
        dphi = np.arctan2(np.abs(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]),
                          np.sum(a * b, axis=1))
        budget = np.maximum(np.radians(p.max_turn_deg - TURN_MARGIN_DEG) - dphi, 0.0)
        ok_v = good[:-1] & good[1:]
        inv = np.where(good, 1.0 / np.where(good, h, 1.0), 0.0)
        # slope of leg j: (z_{j+1} - z_j) / h_j; vertex v between legs v and v+1.
        S_mat = sparse.diags(inv) @ D  # [nt, nz]
        dS = (S_mat[1:] - S_mat[:-1])[np.nonzero(ok_v)[0]]
        rows.append(sparse.hstack([dS, sparse.csr_matrix((dS.shape[0], nt))]))
        lbs.append(-budget[ok_v])
        ubs.append(budget[ok_v])
    # The endpoints fixed.
    rows.append(sparse.csr_matrix(([1.0, 1.0], ([0, 1], [0, cf - 1])), shape=(2, nz + nt)))
    ends = np.array([ctrl[0, 2], ctrl[-1, 2]])
    lbs.append(ends)
    ubs.append(ends)
    A = sparse.vstack(rows, format="csr")
    obj = np.concatenate([np.zeros(nz), np.ones(nt)])
    res = milp(obj, constraints=LinearConstraint(A, np.concatenate(lbs), np.concatenate(ubs)),
               bounds=Bounds(np.concatenate([np.full(nz, -np.inf), np.zeros(nt)]), np.inf))
    if res.status != 0 or res.x is None:
        worst = int(np.argmax(lo[inner] - hi[inner]))
        gap = float(lo[inner][worst] - hi[inner][worst])
        why = (f"the band closes at sample {worst + 1} ({gap:.4g} too narrow)" if gap > 0
               else "no height profile keeps the band under the turn rule")
        return {"ok": False, "control_points": P, "trajectory": B @ P, "status": why}
    Pz = P.copy()
    Pz[:, 2] = res.x[:nz]
    Pz[0, 2], Pz[-1, 2] = ctrl[0, 2], ctrl[-1, 2]
    return {"ok": True, "control_points": Pz, "trajectory": B @ Pz, "status": "ok"}


def _subdivide(traj, n_samples: int) -> np.ndarray:
    """The polyline ``traj`` [S, 3] as ``n_samples`` points on it: its own samples, and
    points inserted along its segments at evenly spaced arc length (the same geometry)."""
    traj = np.asarray(traj, np.float64)
    s = len(traj)
    if n_samples <= s:
        return traj
    seg = np.linalg.norm(np.diff(traj, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    extra = np.linspace(0.0, arc[-1], n_samples - s + 2)[1:-1]
    at = np.sort(np.concatenate([arc, extra]), kind="stable")
    # Position along the polyline at arc length `at` (segment-wise linear).
    k = np.clip(np.searchsorted(arc, at, side="right") - 1, 0, s - 2)
    with np.errstate(divide="ignore", invalid="ignore"):
        f = np.where(seg[k] > 0, (at - arc[k]) / np.where(seg[k] > 0, seg[k], 1.0), 0.0)
    out = traj[k] + np.clip(f, 0.0, 1.0)[:, None] * (traj[k + 1] - traj[k])
    # The polyline's own samples exactly (the inserted ones lie on its segments).
    own = np.searchsorted(at, arc, side="left")
    own = np.minimum(own, n_samples - 1)
    out[own] = traj
    out[0], out[-1] = traj[0], traj[-1]
    return out


def follow_pairs(scenario, pairs, which, *, shapes=None, always: bool = False
                 ) -> tuple[object, dict | None]:
    """`follow_route` on the pairs ``which`` ([N, M] bool: the pairs that fail their checks,
    searched); returns ``(pairs, info)``. Where no LP solves, ``(pairs, None)``: the pairs
    unchanged. Else every pair has ``factor · K + 3`` control points and ``n_samples``
    samples: a followed pair its fitted route (length its polyline's, time at top speed),
    every other its own polyline resampled (`_subdivide`) and its own curve's knot-inserted
    control points (the verdict is `check_pairs`' again); a followed pair's ``fitness`` is
    +inf (the search scored the route before its heights were fitted). ``info``: ``factor``,
    ``n_samples``, ``followed`` [N, M] (the LP solved), ``status`` {(i, j): str}.
    ``shapes``: ``(factor, n_samples)`` to use (pairs searched later, e.g. the candidate
    repair's, onto the shapes of the first); ``always``: those shapes even where nothing
    was followed.
    """
    from ._refine import insertion_matrix

    ctrl = np.asarray(pairs.control_points, np.float64)
    traj = np.asarray(pairs.trajectory, np.float64)
    # A non-finite route is never followed (it stays infeasible, as `check_pairs` has it).
    which = np.asarray(which, bool) & np.isfinite(ctrl).all(axis=(-2, -1))
    if not which.any() and not always:
        return pairs, None
    n, m, c0, _ = ctrl.shape
    n_key = c0 - 3
    lxy = np.sum(np.hypot(*np.moveaxis(np.diff(traj[..., :2], axis=-2), -1, 0)), axis=-1)
    if shapes is None:
        factor, n_samples = follow_shapes(scenario, lxy[which], n_key)
        n_samples = max(n_samples, traj.shape[-2])  # never fewer than the pairs' own samples
    else:
        factor, n_samples = shapes
    grid = _grid(scenario.terrain)
    got = {}
    status = {}
    for i, j in zip(*np.nonzero(which)):
        r = follow_route(ctrl[i, j], scenario, factor, n_samples, grid)
        status[(int(i), int(j))] = r["status"]
        if r["ok"]:
            got[(int(i), int(j))] = r
    if not got and not always:
        return pairs, {"factor": factor, "n_samples": n_samples,
                       "followed": np.zeros((n, m), bool), "status": status}
    cf = n_key * factor + 3
    Q = insertion_matrix(c0, cf)
    new_ctrl = np.einsum("fc,nmcd->nmfd", Q, ctrl)
    new_ctrl[:, :, 0], new_ctrl[:, :, -1] = ctrl[:, :, 0], ctrl[:, :, -1]
    new_traj = np.empty((n, m, n_samples, 3))
    length = np.array(pairs.length, np.float64)
    time_h = np.array(pairs.time_h, np.float64)
    vmax = np.array([u.speed[1] for u in scenario.uavs], np.float64)
    followed = np.zeros((n, m), bool)
    for i in range(n):
        for j in range(m):
            r = got.get((i, j))
            if r is None:
                new_traj[i, j] = _subdivide(traj[i, j], n_samples)
            else:
                new_traj[i, j] = r["trajectory"]
                new_ctrl[i, j] = r["control_points"]
                followed[i, j] = True
                length[i, j] = float(np.sum(np.linalg.norm(np.diff(r["trajectory"], axis=0),
                                                           axis=1)))
                time_h[i, j] = length[i, j] / vmax[i]
    # The search's fitness scored the route before its heights were fitted, not the followed
    # one: +inf there ("no search value"; plan.json's pairs.fitness writes null).
    fitness = np.where(followed, np.inf, np.asarray(pairs.fitness))
    dt = np.asarray(pairs.trajectory).dtype
    put = lambda x, d=dt: jax.device_put(np.asarray(x).astype(d))
    out = eqx.tree_at(lambda s: (s.control_points, s.trajectory, s.length, s.time_h, s.fitness),
                      pairs,
                      (put(new_ctrl), put(new_traj), put(length, np.asarray(pairs.length).dtype),
                       put(time_h, np.asarray(pairs.time_h).dtype),
                       put(fitness, np.asarray(pairs.fitness).dtype)))
    if followed.any() and getattr(pairs, "report", None) is not None:
        out = eqx.tree_at(lambda s: s.report, out,
                          _followed_report(scenario, pairs.report, followed, new_traj,
                                           new_ctrl, length, out.trajectory))
    return out, {"factor": factor, "n_samples": n_samples, "followed": followed,
                 "status": status}


def _followed_report(scenario, report, followed, traj, ctrl, length, traj32):
    """`PairsSolution.report` with the followed pairs' values measured on their followed
    routes (before, they described the search's route, the one that failed its checks):
    length (the polyline's), min_clearance and clearance_bound (both the exact clearance,
    `route_clearances`), max_turn_deg (the control polygon's), radar and no-fly intrusion
    and above_ceiling (`route_checks`' exact distances), above_agl (`route_bands`, the
    endpoints exempt), feasible (none of these, clearance at least its limit, the turn
    within its limit); each judged by `route_violations`' rule (the contract's
    `length_slack` at the pairs' `plan_scale`, `ANGLE_TOL_DEG`), as `check_pairs` then
    judges the pairs; fitness, range_cost and threat +inf: the search never scored that route
    (plan.json writes no report; its `pairs.fitness` is null there). ``traj32``: every
    pair's new trajectory as stored (the threat distances run on it, as `check_pairs`')."""
    from ._cache import stage_call
    from ._contract import ANGLE_TOL_DEG, length_slack
    from ._pairs import _pair_route_checks
    from ._routecheck import plan_scale, route_bands, route_clearances, route_turns_deg

    air = scenario.airspace
    f = followed
    tr, cp = traj[f], ctrl[f]
    bands = route_bands(tr, scenario.terrain, air.min_clearance, air.max_agl)
    clear = route_clearances(tr, scenario.terrain)
    turn = route_turns_deg(cp)
    # All pairs, as `check_pairs` then calls it on them (the same compiled program).
    rd, nd, zmax = (np.asarray(a, np.float64)[f] for a in
                    stage_call(_pair_route_checks, traj32, scenario.threats()))
    # `route_violations`' rule: a length limit passed beyond its `length_slack` at the
    # scale of every pair's route (as `check_pairs` measures it), a turn beyond ANGLE_TOL_DEG.
    scale = plan_scale(scenario.terrain, traj32, ctrl)
    slack = np.vectorize(lambda x: length_slack(float(x), scale), otypes=[np.float64])
    r_lim = np.array([r.radius for r in scenario.radars], np.float64)
    z_lim = np.array([z.radius for z in scenario.nofly], np.float64)
    radar = (rd < r_lim - slack(r_lim)).any(axis=-1)
    nofly = (nd < z_lim - slack(z_lim)).any(axis=-1)
    ceiling = min(scenario.planner.ceiling, air.ceiling)
    high = zmax > ceiling + slack(ceiling)
    top, need = np.asarray(bands["agl_limit"]), np.asarray(bands["clearance_limit"])
    agl = np.isfinite(top) & (np.asarray(bands["agl"]) > top + slack(top))
    low = np.asarray(bands["clearance"]) < need - slack(need)
    ok = ~(radar | nofly | high | agl | low
           | (turn > scenario.planner.max_turn_deg + ANGLE_TOL_DEG))
    vals = {"length": length[f], "fitness": np.inf, "range_cost": np.inf, "threat": np.inf,
            "min_clearance": clear, "clearance_bound": clear, "max_turn_deg": turn,
            "radar_intrusion": radar, "nofly_intrusion": nofly, "above_ceiling": high,
            "above_agl": agl, "feasible": ok}
    new = {}
    for name, v in vals.items():
        a = np.array(getattr(report, name))
        a[f] = v
        new[name] = jax.device_put(a)
    return eqx.tree_at(lambda r: tuple(getattr(r, k) for k in vals), report,
                       tuple(new[k] for k in vals))

