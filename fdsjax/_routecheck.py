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

__all__ = ["route_checks", "route_clearance", "route_turn_deg", "route_violations"]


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
        t = jnp.where(dd > 0, jnp.sum((c - a) * d) / jnp.where(dd > 0, dd, 1.0), 0.0)
        return jnp.clip(t, lo, hi)

    def radar_dist(c):
        t = jax.vmap(lambda aa, dd: seg_point_t(c, aa, dd, 0.0, 1.0))(a, d)
        q = a + t[:, None] * d
        return jnp.sqrt(jnp.min(jnp.sum((q - c) ** 2, axis=-1)))

    def nofly_dist(c2, h):
        # Sub-interval [t0, t1] of each segment with z <= h (z is linear along it).
        dz = d[:, 2]
        tz = (h - a[:, 2]) / jnp.where(dz == 0, 1.0, dz)
        t0 = jnp.where(dz < 0, jnp.maximum(tz, 0.0), 0.0)
        t1 = jnp.where(dz > 0, jnp.minimum(tz, 1.0), 1.0)
        never = (t0 > t1) | (a[:, 2] + 0.5 * (t0 + t1) * dz > h)
        t = jax.vmap(lambda aa, dd, lo, hi: seg_point_t(c2, aa[:2], dd[:2], lo, hi))(a, d, t0, t1)
        q = a[:, :2] + t[:, None] * d[:, :2]
        d2 = jnp.where(never, jnp.inf, jnp.sum((q - c2) ** 2, axis=-1))
        return jnp.sqrt(jnp.min(d2))

    rd = jax.vmap(radar_dist)(threats.radar_center)
    nd = jax.vmap(nofly_dist)(threats.nofly_center, threats.nofly_height)
    return rd, nd, jnp.max(traj[:, 2])


def _segment_clearance(p, q, z, x0, y0, dx, dy) -> float:
    """Lowest clearance over the segment p→q (grid index space, float64)."""
    ny, nx = z.shape
    # Fractional grid coordinates along the segment: f(t) = fa + t·df.
    fa = np.array([(p[0] - x0) / dx, (p[1] - y0) / dy])
    df = np.array([(q[0] - p[0]) / dx, (q[1] - p[1]) / dy])
    cuts = [0.0, 1.0]
    for k, n in ((0, nx), (1, ny)):
        if df[k] != 0.0:
            lo, hi = sorted((fa[k], fa[k] + df[k]))
            lines = np.arange(max(0, int(np.ceil(lo))), min(n - 1, int(np.floor(hi))) + 1)
            cuts.extend(((lines - fa[k]) / df[k]).tolist())
    ts = np.unique(np.clip(np.asarray(cuts), 0.0, 1.0))
    if len(ts) == 1:
        ts = np.array([0.0, 1.0])
    best = np.inf
    za, dz = p[2], q[2] - p[2]
    for ta, tb in zip(ts[:-1], ts[1:]):
        fm = fa + 0.5 * (ta + tb) * df
        inside = (fm >= 0.0) & (fm <= np.array([nx - 1, ny - 1]))
        j = int(min(max(np.floor(fm[0]), 0), nx - 2))
        i = int(min(max(np.floor(fm[1]), 0), ny - 2))
        # u(t) = pu + qu·t in the cell (constant where the edge clamp holds it).
        pu = fa[0] - j if inside[0] else float(np.clip(fm[0], 0, nx - 1)) - j
        qu = df[0] if inside[0] else 0.0
        pv = fa[1] - i if inside[1] else float(np.clip(fm[1], 0, ny - 1)) - i
        qv = df[1] if inside[1] else 0.0
        z00, z10, z01, z11 = z[i, j], z[i, j + 1], z[i + 1, j], z[i + 1, j + 1]
        au, av, c = z10 - z00, z01 - z00, z11 - z10 - z01 + z00
        c2 = -c * qu * qv
        c1 = dz - au * qu - av * qv - c * (pu * qv + pv * qu)
        c0 = za - z00 - au * pu - av * pv - c * pu * pv
        cand = [ta, tb]
        if c2 > 0:
            tv = -c1 / (2.0 * c2)
            if ta < tv < tb:
                cand.append(tv)
        for t in cand:
            best = min(best, c0 + c1 * t + c2 * t * t)
    return float(best)


def route_clearance(traj, terrain) -> float:
    """Exact lowest height above the terrain along a route flown as straight segments.

    Host-side, float64 (module docstring); tested against dense brute force and against
    the verifier's independent code.
    """
    z = np.asarray(terrain.z, np.float64)
    g = (float(terrain.x0), float(terrain.y0), float(terrain.dx), float(terrain.dy))
    p = np.asarray(traj, np.float64)
    return min(_segment_clearance(p[k], p[k + 1], z, *g) for k in range(len(p) - 1))


def route_turn_deg(control_points) -> float:
    """Largest heading change (degrees) between consecutive legs of a control polygon.

    ``atan2(|d1 × d2|, d1 · d2)`` for legs ``d1``, ``d2`` (float64); a zero-length leg is
    no turn.
    """
    c = np.asarray(control_points, np.float64)
    legs = np.diff(c, axis=0)
    d1, d2 = legs[:-1], legs[1:]
    turn = np.degrees(np.arctan2(np.linalg.norm(np.cross(d1, d2), axis=-1),
                                 np.sum(d1 * d2, axis=-1)))
    return float(turn.max()) if turn.size else 0.0


def route_violations(
    scenario, perm, *, clearance, turn, radar_distance, nofly_distance, max_z, scale
) -> list[dict]:
    """The route-level violations of an assignment (plan.json ``violations`` entries).

    Each route's measurements (arrays over UAVs, as `plan()` gathers them) against the
    scenario's limits, with the contract's tolerances: ``terrain_clearance``, ``radar``,
    ``nofly``, ``turn`` and ``ceiling`` (``planner.ceiling``, Algorithm 3's key-point cap).
    `scale` is the scene's `scene_scale` (float32 rounding slack of length limits).
    """
    p = scenario.planner
    out = []

    def slack(limit):
        return length_slack(limit, scale)

    for i in range(scenario.n_uavs):
        j = int(perm[i])
        c = float(clearance[i])
        if c < p.min_clearance - slack(p.min_clearance):
            out.append(dict(constraint="terrain_clearance", uav=i, target=j, value=c,
                            limit=float(p.min_clearance)))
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
        if max_z[i] > p.ceiling + slack(p.ceiling):
            out.append(dict(constraint="ceiling", uav=i, target=j, value=float(max_z[i]),
                            limit=float(p.ceiling)))
    return out


def plan_scale(terrain, trajectories, control_points) -> float:
    """`scene_scale` of a plan: terrain grid corners and heights, routes, control points."""
    xs, ys = terrain.xs(), terrain.ys()
    return scene_scale(np.asarray(terrain.z), [xs[0], ys[0], xs[-1], ys[-1]],
                       np.asarray(trajectories), np.asarray(control_points))
