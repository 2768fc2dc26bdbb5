"""The path cost of one UAV–mission-point pair (Algorithm 1 plus threats, terrain, turns).

What is optimised is what flies: threats and terrain are evaluated on the flown
trajectory ``B @ control_points`` (cubic B-spline, Section 4.3), not on the key points.

    fitness = range_cost                                   (Alg. 1, as printed)
            + w_threat  · ∫ threat ds                      (Eq. 8–10 along the trajectory)
            + w_terrain · ∫ max(0, min_clearance − clearance) ds
            + w_turn    · Σ max(0, cos α_i − cos(180° − max_turn))  (120°–180° rule, Fig. 5)
            + w_terrain · ∫ max(0, z − ceiling) ds

Algorithm 1 (0.15·dist1 + 0.15·dist2 + 0.2·dist3 + 0.5·dist4): dist1 = |U − A|,
dist2 = Σ |k_{i+1} − k_i|, dist3 = |U − T|, dist4 = Σ_i (|k_i − U| + |k_i − T|).
Line 11 of the printed algorithm reads ``Auxi(i,3) − Target(3)`` in the second root;
we read it as ``Crtp(i,3)`` like the other two coordinates (configs/README.md).

Every term is a.e. differentiable in the key points (max(0, ·), sqrt away from zero),
so `jax.grad` of `path_fitness` is finite.
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from ._bound import TerrainBound, polyline_clearance
from ._contract import ANGLE_TOL_DEG, REL_TOL
from ._domain import PairDomain, control_points, genes_to_key_points, turn_cosines
from ._spline import _basis, _clamped_knots
from ._xla import clip, host_put, where

__all__ = ["PathWeights", "PathReport", "SearchGeometry", "search_geometry", "segment_terms",
           "range_cost", "path_terms", "path_fitness", "path_fitness_batch", "path_fitness_lanes",
           "path_objectives", "path_report"]


class PathWeights(eqx.Module):
    """Weights of the path-cost terms (array leaves, so they can be vmapped over)."""

    threat: Float[Array, ""]
    terrain: Float[Array, ""]
    turn: Float[Array, ""]
    max_turn_deg: Float[Array, ""]


class PathReport(eqx.Module):
    """What a user wants to know about one flown path, besides its fitness.

    length: flown length of the trajectory polyline (length unit); fitness: the path cost;
    range_cost: Algorithm 1's value; threat: ∫ threat ds; min_clearance: smallest height
    above the terrain along the trajectory's straight segments (`polyline_clearance`:
    exact up to float32, a sound bound on segments crossing many cells); clearance_bound: the
    clearance along its segments (the terrain's max over each segment's box; endpoint
    segments excluded; what the search sees); radar_intrusion / nofly_intrusion: a segment
    enters a radar ball / a no-fly cylinder (exact segment distances); max_turn_deg: largest turn (180° − α) at the control
    polygon's vertices; above_ceiling: the trajectory exceeds the ceiling; above_agl: a
    segment may be higher than ``max_agl`` above the terrain (a bound); feasible: none of
    these, clearance >= min_clearance (`fdsjax._pairs.check_pairs` gives the host verdict
    of the plan's own route checks, which `plan()` uses).
    """

    length: Float[Array, ""]
    fitness: Float[Array, ""]
    range_cost: Float[Array, ""]
    threat: Float[Array, ""]
    min_clearance: Float[Array, ""]
    clearance_bound: Float[Array, ""]
    radar_intrusion: Bool[Array, ""]
    nofly_intrusion: Bool[Array, ""]
    max_turn_deg: Float[Array, ""]
    above_ceiling: Bool[Array, ""]
    above_agl: Bool[Array, ""]
    feasible: Bool[Array, ""]


def _norm(v):
    # sqrt(0) has an infinite derivative; the tiny floor keeps gradients finite.
    return jnp.sqrt(jnp.sum(v * v, axis=-1) + 1e-12)


def range_cost(start, aux, key_points, target) -> Float[Array, ""]:
    """Algorithm 1: 0.15·dist1 + 0.15·dist2 + 0.2·dist3 + 0.5·dist4."""
    dist1 = _norm(start - aux)
    dist2 = jnp.sum(_norm(key_points[1:] - key_points[:-1]))
    dist3 = _norm(start - target)
    dist4 = jnp.sum(_norm(key_points - start) + _norm(key_points - target))
    return 0.15 * dist1 + 0.15 * dist2 + 0.2 * dist3 + 0.5 * dist4


#: Segments at each end of a trajectory (climb-out, approach) held to the endpoint's
#: requirement ``min(min_clearance, endpoint clearance)`` instead of ``min_clearance``.
_END_SEGMENTS = 2
#: Sub-chords of the segment touching U or T, each bounded by the terrain's max over its own
#: box (near a low endpoint a climbing segment's whole box is far below its true clearance);
#: the one at the endpoint itself is judged at the samples only.
_END_PIECES = 4


class SearchGeometry(eqx.Module):
    """What the path cost needs to bound a trajectory *between* its samples.

    bound: the terrain's range tables (`TerrainBound`); curvature: [n_knots, C] the B-spline's
    second derivative at its knots (C'' is piecewise linear between knots, so its largest
    magnitude per axis is at a knot); margin: ``(h² + h_r²) / 8`` with ``h``, ``h_r`` the
    parameter steps of the samples and of the reported polyline (0 for a polyline judged as
    flown).
    """

    bound: TerrainBound
    curvature: Float[Array, "nk C"]
    margin: Float[Array, ""]
    band: bool = eqx.field(static=True, default=True)


def search_geometry(terrain, n_control: int, samples: int, report_samples: int | None,
                    *, bound: TerrainBound | None = None, band: bool = True) -> SearchGeometry:
    """The `SearchGeometry` of a curve with `n_control` control points sampled `samples` times.

    ``report_samples=None`` means the samples themselves are the flown polyline (margin 0).
    """
    knots = np.unique(_clamped_knots(n_control))
    curv = _basis(_clamped_knots(n_control), knots, 3, 2)
    if report_samples is None:
        margin = 0.0
    else:
        margin = (1.0 / (samples - 1) ** 2 + 1.0 / (report_samples - 1) ** 2) / 8.0
    dtype = jnp.asarray(terrain.z).dtype
    return SearchGeometry(
        bound=TerrainBound.from_terrain(terrain) if bound is None else bound,
        curvature=host_put(curv, dtype),
        margin=host_put(margin, dtype),
        band=band,
    )


def segment_terms(x, y, z, err, dom: PairDomain, terrain, bound: TerrainBound, threats,
                  band: bool = True):
    """Conservative per-segment violations of the curve through the samples (x, y, z) [S].

    The curve between samples k and k+1 lies in the segment's box grown by ``err = (ex, ey,
    ez)`` (its distance from the chord; 0 for a polyline). For each segment, each value is 0
    when every point of the box satisfies the constraint, and otherwise how far the worst
    point may be past it (length units): ``deficit`` (clearance below the required
    ``min_clearance``, from the terrain's max over the box), ``over`` (above ``ceiling``),
    ``agl`` (above ``max_agl`` over the terrain's min; only when `band`, static),
    ``intrusion`` (inside a radar ball or
    a no-fly cylinder, by segment-to-centre distance). The `_END_SEGMENTS` segments at each
    end (climb-out from U, approach to T) are held to ``min(min_clearance, endpoint
    clearance)`` (an endpoint on the ground must not make ``min_clearance`` impossible), at
    their interior samples and by their boxes; the segment touching U or T by the boxes of
    its `_END_PIECES` sub-chords but the one at the endpoint (near the ground the box bound
    of a climbing segment is far below its true clearance: Experiment 1's take-off, bound
    −1.5, exact +0.4). Where the endpoint is at least ``min_clearance`` up, that is what the
    exact route check asks of every segment but the endpoint's first report segment; the
    search judged the end segments at their samples alone before, and a mission point on a
    slope was approached below ``min_clearance`` between them (geo-metres, 79.6 m of 80).

    Segment distances: the closest point of chord ``a + t·d`` to a centre ``c`` is at
    ``t = clip((c − a)·d / |d|², 0, 1)``, with ``1/|d|²`` computed once per segment and
    shared by every radar; a no-fly zone clips the horizontal ``t`` to the part ``[t0, t1]``
    of the chord below its top (the same point as the closest point of that sub-chord).

    Returns (deficit, over, agl, radar, nofly) violations, each [S-1], and the lowest
    clearance bound over the segments that do not touch an endpoint.
    """
    box, ends, over, agl, radar, nofly, clear_lb = _segment_parts(
        x, y, z, err, dom, terrain, bound, threats, band, None)
    return _deficit(box, ends), over, agl, radar, nofly, clear_lb


def _deficit(box, ends):
    """The per-segment clearance deficit [S-1] from `_segment_parts`' two parts."""
    e, n = ends[0].shape[0], box.shape[0]
    return box.at[:e].add(ends[0]).at[n - e:].add(ends[1])


def _segment_parts(x, y, z, err, dom: PairDomain, terrain, bound: TerrainBound, threats,
                   band: bool, end_clearance):
    """`segment_terms`' values with the clearance deficit in two parts: ``box`` [S-1] (the
    box bound's deficit, 0 on the `_END_SEGMENTS` end segments) and ``ends`` (the end
    segments' deficits, ``([e], [e])`` for the first and the last ``e``). The search adds the
    parts to its penalty sum separately (a scatter of the ends into ``box`` costs a pass over
    every segment). ``end_clearance``: the clearances ``(c_U, c_T)`` at the first and last
    sample when the caller has them (`path_terms`: the pair's own endpoints, the same values,
    computed once per pair instead of once per individual); None computes them here.

    The samples may carry trailing batch axes, ``x, y, z`` [S, *B] and ``err`` 3 arrays [*B]
    (`path_fitness_batch`: [S, population], the population innermost so every per-segment
    loop vectorises over it); every value then has the same trailing axes.
    """
    ex, ey, ez = err[0], err[1], err[2]
    tail = x.shape[1:]

    def col(v):  # a [k] constant against [k, *B] values
        return jnp.reshape(v, v.shape + (1,) * len(tail))

    xa, ya, za = x[:-1], y[:-1], z[:-1]
    xb, yb, zb = x[1:], y[1:], z[1:]
    dx, dy, dz = xb - xa, yb - ya, zb - za
    xlo, xhi = jnp.minimum(xa, xb) - ex, jnp.maximum(xa, xb) + ex
    ylo, yhi = jnp.minimum(ya, yb) - ey, jnp.maximum(ya, yb) + ey
    zlo, zhi = jnp.minimum(za, zb) - ez, jnp.maximum(za, zb) + ez
    n = x.shape[0] - 1
    e = min(_END_SEGMENTS, n // 2)
    # The sub-chords of the segments touching U and T (`_END_PIECES` each, but the one at the
    # endpoint), bounded in the same lookup as the segments.
    m = _END_PIECES - 1 if e else 0
    if m:
        f = np.arange(_END_PIECES + 1, dtype=np.float64) / _END_PIECES
        f0 = col(jnp.asarray(np.concatenate([f[1:-1], f[:-2]]), x.dtype))
        f1 = col(jnp.asarray(np.concatenate([f[2:], f[1:-1]]), x.dtype))

        def piece(v, lo):
            a = jnp.concatenate([jnp.broadcast_to(v[0], (m,) + tail),
                                 jnp.broadcast_to(v[n - 1], (m,) + tail)])
            b = jnp.concatenate([jnp.broadcast_to(v[1], (m,) + tail),
                                 jnp.broadcast_to(v[n], (m,) + tail)])
            p, q = a + f0 * (b - a), a + f1 * (b - a)
            return jnp.minimum(p, q) if lo else jnp.maximum(p, q)

        xlo = jnp.concatenate([xlo, piece(x, True) - ex])
        xhi = jnp.concatenate([xhi, piece(x, False) + ex])
        ylo = jnp.concatenate([ylo, piece(y, True) - ey])
        yhi = jnp.concatenate([yhi, piece(y, False) + ey])
    if band:
        hmax, hmin = bound.max_min_over(xlo, xhi, ylo, yhi)
        hmin = hmin[:n]
    else:
        hmax = bound.max_over(xlo, xhi, ylo, yhi)
    hmax, hmax_p = hmax[:n], hmax[n:]
    clear_lb = zlo - hmax
    ends = col((jnp.arange(n) < e) | (jnp.arange(n) >= n - e))
    # Climb-out and approach: the clearance of the interior samples 1..e and S-1-e..S-2
    # (static slices: one height lookup per sample).
    ix = jnp.concatenate([x[1:e + 1], x[n - e:n]])
    iy = jnp.concatenate([y[1:e + 1], y[n - e:n]])
    c_in = jnp.concatenate([z[1:e + 1], z[n - e:n]]) - terrain.height(jnp.stack([ix, iy], -1))
    if end_clearance is None:
        c_u = z[0] - terrain.height(jnp.stack([x[0], y[0]], -1))
        c_t = z[n] - terrain.height(jnp.stack([x[n], y[n]], -1))
    else:
        c_u, c_t = end_clearance
    req_u = jnp.minimum(dom.min_clearance, c_u)
    req_t = jnp.minimum(dom.min_clearance, c_t)
    box = jnp.maximum(dom.min_clearance - clear_lb, 0.0)
    box = where(ends, 0.0, box)
    # The end segments' own bound, against the end's requirement: the segment touching U or
    # T by the mean deficit of its sub-chords (the one at the endpoint left to the samples:
    # a ground take-off's first piece cannot be bounded above the ground), the others by
    # their whole box. So the search sees the approach to a mission point on a slope between
    # its samples, as the exact check does (geo-metres: report segments 196-197 of 199 at
    # 77-79 m against 80 m).
    end_def = (jnp.maximum(req_u - c_in[:e], 0.0), jnp.maximum(req_t - c_in[e:], 0.0))
    if m:
        zp = piece(z, True) - ez
        req = jnp.concatenate([jnp.broadcast_to(req_u, (m,) + tail),
                               jnp.broadcast_to(req_t, (m,) + tail)])
        dp = jnp.maximum(req - (zp - hmax_p), 0.0)
        first = jnp.sum(dp[:m], axis=0, keepdims=True) / _END_PIECES
        last = jnp.sum(dp[m:], axis=0, keepdims=True) / _END_PIECES
        whole_u = jnp.maximum(req_u - clear_lb[1:e], 0.0)
        whole_t = jnp.maximum(req_t - clear_lb[n - e:n - 1], 0.0)
        end_def = (end_def[0] + jnp.concatenate([first, whole_u]),
                   end_def[1] + jnp.concatenate([whole_t, last]))
    over = jnp.maximum(zhi - dom.ceiling, 0.0)
    if band:
        agl = jnp.maximum(zhi - hmin - dom.max_agl, 0.0)
    else:
        agl = jnp.zeros_like(zhi)
    e3 = jnp.sqrt(ex * ex + ey * ey + ez * ez)
    e2 = jnp.sqrt(ex * ex + ey * ey)
    dd2 = dx * dx + dy * dy
    inv3 = 1.0 / jnp.maximum(dd2 + dz * dz, 1e-30)
    inv2 = 1.0 / jnp.maximum(dd2, 1e-30)
    radar = jnp.zeros_like(xa)
    for r in range(threats.n_radars):
        wx = threats.radar_center[r, 0] - xa
        wy = threats.radar_center[r, 1] - ya
        wz = threats.radar_center[r, 2] - za
        t = clip((wx * dx + wy * dy + wz * dz) * inv3, 0.0, 1.0)
        qx, qy, qz = t * dx - wx, t * dy - wy, t * dz - wz
        d = jnp.sqrt(qx * qx + qy * qy + qz * qz)
        radar = radar + jnp.maximum(threats.radar_radius[r] - (d - e3), 0.0)
    nofly = jnp.zeros_like(xa)
    inv_dz = 1.0 / where(dz == 0, 1.0, dz)
    zmin = jnp.minimum(za, zb)
    for k in range(threats.n_nofly):
        # The part of the chord with z - ez <= top (z is linear along it): [t0, t1]. It is
        # not empty exactly when the chord's lower end is below the top (then t0 <= t1: for
        # dz < 0, t0 = clip(tz) <= 1 = t1; for dz > 0, za <= top gives t1 = clip(tz) >= 0).
        top = threats.nofly_height[k] + ez
        tz = clip((top - za) * inv_dz, 0.0, 1.0)
        t0 = where(dz < 0, tz, 0.0)
        t1 = where(dz > 0, tz, 1.0)
        below = zmin <= top
        wx = threats.nofly_center[k, 0] - xa
        wy = threats.nofly_center[k, 1] - ya
        t = clip((wx * dx + wy * dy) * inv2, t0, t1)
        qx, qy = t * dx - wx, t * dy - wy
        d = jnp.sqrt(qx * qx + qy * qy)
        nofly = nofly + where(below, jnp.maximum(threats.nofly_radius[k] - (d - e2), 0.0), 0.0)
    clear_lb = where(ends, jnp.inf, clear_lb)
    return box, end_def, over, agl, radar, nofly, jnp.min(clear_lb, axis=0)


def path_terms(dom: PairDomain, key_points, basis, terrain, threats, weights: PathWeights,
               geom: SearchGeometry | None = None):
    """All terms of one path; returns (fitness, trajectory [S, 3], dict of terms).

    The trajectory is computed as ``[3, S]`` rows x, y, z (``ctrl.T @ B.T``): with the
    long sample axis contiguous, XLA vectorises the per-sample threat, terrain and length
    terms; the ``[S, 3]`` layout made the same arithmetic ~2x slower on CPU.

    `geom` (default: built here, with the reported polyline of 200 samples) bounds the
    curve between samples (`segment_terms`); its violations enter the fitness as
    ``w_terrain · Σ_segments length · (deficit + over + agl + radar + nofly)``.
    """
    ctrl = control_points(dom, key_points)
    if geom is None:
        geom = search_geometry(terrain, ctrl.shape[0], basis.shape[0], 200)
    x, y, z = ctrl.T @ basis.astype(ctrl.dtype).T
    seg = jnp.sqrt((x[1:] - x[:-1]) ** 2 + (y[1:] - y[:-1]) ** 2 + (z[1:] - z[:-1]) ** 2 + 1e-12)
    # Trapezoidal weights: each sample carries half of each adjacent segment.
    ds = jnp.concatenate([seg[:1] * 0.5, 0.5 * (seg[1:] + seg[:-1]), seg[-1:] * 0.5])
    traj = jnp.stack([x, y, z], axis=-1)
    threat_s = threats.costs(traj)
    clearance = z - terrain.height(jnp.stack([x, y], axis=-1))
    # Distance of the curve from its chords: h²/8 · max |C''| per axis (+ the same for the
    # reported polyline's chords of the curve).
    c2 = geom.curvature.astype(ctrl.dtype) @ ctrl
    err = geom.margin * jnp.max(jnp.abs(c2), axis=0)
    # The endpoints' clearances: the curve starts at U and ends at T exactly (clamped
    # B-spline, first and last basis rows one-hot), and under the population's vmap the
    # pair's own U and T are computed once per pair.
    c_end = (dom.start[2] - terrain.height(dom.start), dom.target[2] - terrain.height(dom.target))
    box, (end_u, end_t), over, agl, radar, nofly, clear_lb = _segment_parts(
        x, y, z, err, dom, terrain, geom.bound, threats, geom.band, c_end)
    e = end_u.shape[0]
    n = box.shape[0]
    cosines = turn_cosines(ctrl)
    cos_lim = jnp.cos(jnp.pi - jnp.deg2rad(weights.max_turn_deg))
    turn_excess = jnp.maximum(cosines - cos_lim, 0.0)
    rc = range_cost(dom.start, dom.aux, key_points, dom.target)
    threat = jnp.sum(threat_s * ds)
    fitness = (
        rc
        + weights.threat * threat
        + weights.terrain * (jnp.sum((box + over + agl + radar + nofly) * seg)
                             + jnp.sum(end_u * seg[:e]) + jnp.sum(end_t * seg[n - e:]))
        + weights.turn * jnp.sum(turn_excess)
    )
    terms = dict(
        ctrl=ctrl,
        length=jnp.sum(seg),
        range_cost=rc,
        threat=threat,
        clearance=clearance,
        clearance_bound=clear_lb,
        cosines=cosines,
        turn_excess=turn_excess,
        deficit=_deficit(box, (end_u, end_t)),
        over=over,
        agl=agl,
        radar=radar,
        nofly=nofly,
    )
    return fitness, traj, terms


def path_fitness(genes, dom: PairDomain, basis, terrain, threats, weights: PathWeights,
                 geom: SearchGeometry | None = None):
    """Fitness of one individual (genes in [0, 1]^{3K}) of one pair; NaN is mapped to +inf."""
    kp = genes_to_key_points(dom, genes, terrain)
    f, _, _ = path_terms(dom, kp, basis, terrain, threats, weights, geom)
    return where(jnp.isnan(f), jnp.inf, f)


class _Limits(NamedTuple):
    """The height limits `_segment_parts` reads of a `PairDomain` (scalars, or one per lane)."""

    min_clearance: Array
    ceiling: Array
    max_agl: Array


def _fitness_ctrl(ctrl, c_end, lim, basis, terrain, threats, weights: PathWeights,
                  geom: SearchGeometry | None, tie=None):
    """The fitness of control polygons ``ctrl`` [C, 3, B] (rows U, A, k_1..k_K, T; the batch
    last), every intermediate ``[samples, B]`` / ``[segments, B]`` / ``[C, B]``: the body of
    `path_fitness_batch` (B = one pair's population) and `path_fitness_lanes` (B = pairs x
    population). ``c_end``: the endpoints' clearances ``(c_U, c_T)``, scalars or [B]; ``lim``:
    `_Limits`, scalars or [B]; ``tie``: a value of the pair added as ``0 · tie`` to the basis
    matrix (see `path_fitness_batch`), or None. NaN → +inf. Returns [B]."""
    nc, _, nb = ctrl.shape
    dt = ctrl.dtype
    cx, cy, cz = ctrl[:, 0], ctrl[:, 1], ctrl[:, 2]  # [C, B]
    if geom is None:
        geom = search_geometry(terrain, nc, basis.shape[0], 200)
    # The samples and the curvature at the knots of all three coordinates from ONE product
    # [S + nk, C] @ [C, 3·B].
    s_n = basis.shape[0]
    mat = jnp.concatenate([basis.astype(dt), geom.curvature.astype(dt)])
    if tie is not None:
        mat = mat + 0.0 * tie
    out = (mat @ ctrl.reshape(nc, 3 * nb)).reshape(mat.shape[0], 3, nb)
    x, y, z = out[:s_n, 0], out[:s_n, 1], out[:s_n, 2]  # [S, B]
    err = tuple(geom.margin * jnp.max(jnp.abs(out[s_n:, i]), axis=0) for i in range(3))
    seg = jnp.sqrt((x[1:] - x[:-1]) ** 2 + (y[1:] - y[:-1]) ** 2 + (z[1:] - z[:-1]) ** 2 + 1e-12)
    ds = jnp.concatenate([seg[:1] * 0.5, 0.5 * (seg[1:] + seg[:-1]), seg[-1:] * 0.5])
    threat_ds = threats.costs_xyz(x, y, z) * ds
    box, (end_u, end_t), over, agl, radar, nofly, _ = _segment_parts(
        x, y, z, err, lim, terrain, geom.bound, threats, geom.band, c_end)
    e, n = end_u.shape[0], box.shape[0]
    # Turn cosines at the control polygon's interior vertices (`turn_cosines`).
    ax, ay, az = cx[:-2] - cx[1:-1], cy[:-2] - cy[1:-1], cz[:-2] - cz[1:-1]
    bx, by, bz = cx[2:] - cx[1:-1], cy[2:] - cy[1:-1], cz[2:] - cz[1:-1]
    na2 = ax * ax + ay * ay + az * az
    nb2 = bx * bx + by * by + bz * bz
    ok = (na2 > 1e-18) & (nb2 > 1e-18)
    denom = jnp.sqrt(where(ok, na2 * nb2, 1.0))
    cosines = clip(where(ok, (ax * bx + ay * by + az * bz) / denom, -1.0), -1.0, 1.0)
    cos_lim = jnp.cos(jnp.pi - jnp.deg2rad(weights.max_turn_deg))
    turn = jnp.maximum(cosines - cos_lim, 0.0)

    # Algorithm 1 (`range_cost`) on the key points (rows 2..C-2; U row 0, A row 1, T row C-1).
    def norm(vx, vy, vz):
        return jnp.sqrt(vx * vx + vy * vy + vz * vz + 1e-12)

    kx, ky, kz = cx[2:-1], cy[2:-1], cz[2:-1]
    sx, sy, sz = cx[:1], cy[:1], cz[:1]
    tx, ty, tz = cx[-1:], cy[-1:], cz[-1:]
    # Every term as rows of one [R, B] array and the fitness as ONE product with the rows'
    # weights: a sum over the leading axis fused into its consumer is a strided scalar loop
    # per lane on CPU (it recomputed the end pieces and the interior samples' heights, and was
    # the search's costliest pass), the product reads each row once, vectorised over the lanes.
    rows = [
        (0.15, norm(sx - cx[1:2], sy - cy[1:2], sz - cz[1:2])),
        (0.15, norm(kx[1:] - kx[:-1], ky[1:] - ky[:-1], kz[1:] - kz[:-1])),
        (0.2, norm(sx - tx, sy - ty, sz - tz)),
        (0.5, norm(kx - sx, ky - sy, kz - sz)),
        (0.5, norm(kx - tx, ky - ty, kz - tz)),
        (weights.threat, threat_ds),
        (weights.terrain, (box + over + agl + radar + nofly) * seg),
        (weights.terrain, end_u * seg[:e]),
        (weights.terrain, end_t * seg[n - e:]),
        (weights.turn, turn),
    ]
    w = jnp.concatenate([jnp.broadcast_to(jnp.asarray(c, dt), (r.shape[0],)) for c, r in rows])
    f = w @ jnp.concatenate([r for _, r in rows])
    return where(jnp.isnan(f), jnp.inf, f)


def _end_clearance(dom: PairDomain, terrain):
    return (dom.start[..., 2] - terrain.height(dom.start),
            dom.target[..., 2] - terrain.height(dom.target))


def path_fitness_batch(genes, dom: PairDomain, basis, terrain, threats, weights: PathWeights,
                       geom: SearchGeometry | None = None):
    """`path_fitness` of every row of ``genes`` [NP, 3K] (one pair's population): the same
    terms, computed with the population as the last (contiguous) axis of every intermediate
    (``[samples, NP]``, ``[segments, NP]``, ``[K, NP]``) instead of a vmap of `path_fitness`,
    whose ``[NP, samples]`` layout left a scalar remainder on every loop over the 47
    segments of 48 samples (8-wide vectors) and ran the end pieces, turns and range cost as
    scalar code. The key points are `genes_to_key_points`' (vmapped, the same values); the
    rest agrees with `path_fitness` up to float32 rounding (the order of the B-spline
    product's and the sums' additions; float64: within 1e-14). NaN → +inf. Returns [NP].

    The search vmaps it over pairs through `path_fitness_lanes` (`fdsjax._pairs`), which
    lays pairs x population on one axis."""
    # The key points as `path_fitness` places them (a vmap: [NP, K, 3], the same values).
    kp = jax.vmap(genes_to_key_points, in_axes=(None, 0, None))(dom, genes, terrain)
    npop = genes.shape[0]
    one = lambda v: jnp.broadcast_to(v[None, :, None], (1, 3, npop))
    ctrl = jnp.concatenate([one(dom.start), one(dom.aux), jnp.transpose(kp, (1, 2, 0)),
                            one(dom.target)])  # [C, 3, NP]
    # The basis matrix is made to carry the caller's batch axes (+ 0 · a value of the pair):
    # a dot of an unbatched matrix with a vmapped operand puts the vmapped axis after the
    # rows, and XLA then read every [pairs, S, NP] value through a transpose.
    lim = _Limits(dom.min_clearance, dom.ceiling, dom.max_agl)
    return _fitness_ctrl(ctrl, _end_clearance(dom, terrain), lim, basis, terrain, threats,
                         weights, geom, tie=dom.start[0])


def path_fitness_lanes(genes, dom: PairDomain, basis, terrain, threats, weights: PathWeights,
                       geom: SearchGeometry | None = None, limits=None):
    """`path_fitness_batch` of many pairs at once: ``genes`` [P, NP, 3K], ``dom`` with a
    leading pair axis [P]; returns [P, NP]. Every intermediate has pairs x population as ONE
    last axis of P·NP lanes (``[samples, P·NP]``), so each elementwise loop runs over
    P·NP contiguous values instead of NP (Experiment 2: 3200 instead of 50, which left a
    scalar remainder of every 16- or 8-wide vector loop per pair and row). The per-pair
    values enter as rows of the control polygon (U, A, T: the product's operand, in memory)
    and as [P·NP] endpoint clearances; ``limits``: ``(min_clearance, ceiling, max_agl)``
    scalars shared by every pair (`fdsjax._pairs`: the problem's own), or None to take
    ``dom``'s per pair. The same values as `path_fitness_batch` of each pair up to float32
    rounding (the same operations per lane). NaN → +inf."""
    npair, npop = genes.shape[:2]
    kp = jax.vmap(jax.vmap(genes_to_key_points, in_axes=(None, 0, None)),
                  in_axes=(0, 0, None))(dom, genes, terrain)  # [P, NP, K, 3]
    one = lambda v: jnp.broadcast_to(v[:, None, None, :], (npair, npop, 1, 3))
    ctrl = jnp.concatenate([one(dom.start), one(dom.aux), kp, one(dom.target)], axis=2)
    ctrl = jnp.transpose(ctrl, (2, 3, 0, 1)).reshape(ctrl.shape[2], 3, npair * npop)
    lanes = lambda v: jnp.repeat(v, npop, axis=0, total_repeat_length=npair * npop)
    c_end = tuple(lanes(c) for c in _end_clearance(dom, terrain))
    if limits is None:
        lim = _Limits(*(lanes(v) for v in (dom.min_clearance, dom.ceiling, dom.max_agl)))
    else:
        lim = _Limits(*limits)
    f = _fitness_ctrl(ctrl, c_end, lim, basis, terrain, threats, weights, geom)
    return f.reshape(npair, npop)


def path_objectives(genes, dom: PairDomain, basis, terrain, threats, weights: PathWeights,
                    geom: SearchGeometry | None = None):
    """The path fitness and MOGA's two objectives in one evaluation: ``(fitness, [range cost,
    penalties])`` where penalties = threat + terrain/ceiling/band/intrusion + turn terms (their
    sum is the fitness). NaN → +inf in both."""
    kp = genes_to_key_points(dom, genes, terrain)
    f, _, t = path_terms(dom, kp, basis, terrain, threats, weights, geom)
    f = where(jnp.isnan(f), jnp.inf, f)
    o = jnp.stack([t["range_cost"], f - t["range_cost"]])
    return f, where(jnp.isnan(o), jnp.inf, o)


def path_report(genes, dom: PairDomain, basis, terrain, threats, weights: PathWeights,
                geom: SearchGeometry | None = None):
    """Evaluate one individual on the (dense) basis; returns (PathReport, key points, trajectory).

    The reported trajectory is judged as the polyline through its samples (as the route
    checks fly it): `geom` defaults to margin 0 (no curve between samples). Its flags are
    the conservative segment bounds of `segment_terms` (a pair flagged feasible here is
    feasible for the exact route checks; `fdsjax._pairs.check_pairs` gives the exact verdict).
    """
    kp = genes_to_key_points(dom, genes, terrain)
    if geom is None:
        geom = search_geometry(terrain, dom.centers.shape[0] + 3, basis.shape[0], None)
    f, traj, t = path_terms(dom, kp, basis, terrain, threats, weights, geom)
    radar_in, nofly_in = jnp.any(t["radar"] > 0), jnp.any(t["nofly"] > 0)
    # 180° − α with α = arccos(cos α); the largest turn is at the largest cosine.
    max_turn = 180.0 - jnp.rad2deg(jnp.arccos(jnp.max(t["cosines"])))
    min_clear = jnp.min(polyline_clearance(traj, terrain, geom.bound))
    above = jnp.any(t["over"] > 0)
    feasible = (
        ~radar_in
        & ~nofly_in
        # The plan contract's tolerances (_contract), as the route checks and the verifier.
        & (min_clear >= dom.min_clearance - REL_TOL * jnp.maximum(1.0, jnp.abs(dom.min_clearance)))
        & ~jnp.any(t["agl"] > 0)
        & (max_turn <= weights.max_turn_deg + ANGLE_TOL_DEG)
        & ~above
        # A non-finite route is never feasible: comparisons with NaN are False, and under
        # the search's fast min/max (fdsjax._xla.SEARCH_OPTIONS) a min/max reduction can drop
        # a NaN operand, so the flags above alone could pass it.
        & jnp.isfinite(f)
        & jnp.all(jnp.isfinite(traj))
        & jnp.all(jnp.isfinite(kp))
    )
    rep = PathReport(
        length=t["length"],
        fitness=where(jnp.isnan(f), jnp.inf, f),
        range_cost=t["range_cost"],
        threat=t["threat"],
        min_clearance=min_clear,
        clearance_bound=t["clearance_bound"],
        radar_intrusion=radar_in,
        nofly_intrusion=nofly_in,
        max_turn_deg=max_turn,
        above_ceiling=above,
        above_agl=jnp.any(t["agl"] > 0),
        feasible=feasible,
    )
    return rep, kp, traj
