"""Feasible domain space (Section 4.1, Algorithm 3, Figures 4–5).

For one UAV–mission-point pair (U, T) the *vertical section* is the vertical strip
through U and T. Key point i (i = 1..K) has its own feasible box, centred on the section
point ``c_i = U + i/(K+1) · (T − U)`` and spanned in the section frame by
``Pa = [Δx, Δy, Δz]``: ±Δx along the track (horizontal unit vector U→T), ±Δy across it
(horizontal, perpendicular) and ±Δz vertically. This is the reading of Figure 5's
``V = [x_i + Δx, y_i + Δy, z_i + Δz]`` written in configs/README.md.

Genes are the unit cube: each key point has three genes g ∈ [0, 1]³ and
``k_i = c_i + R · ((2g − 1) ⊙ Pa)`` with R = [e_along, e_cross, e_up]. The DE solvers
reflect genes into [0, 1] after mutation, so every individual stays inside its domain
(reparametrisation, not clipping of points). Then, in this order:

* key points are sorted by their along-track coordinate, so that overlapping boxes
  (Δx > half the box spacing) never make the route double back;
* z is capped at the altitude ceiling (Alg. 3, line 8: ``if C(3) > 50, C(3) = 50``) and
  at ``ground + max_agl`` (the scenario's height band; inf by default);
* z is lifted to at least ``ground + min_clearance`` (the terrain-following correction:
  a key point is never placed under the mountain it is meant to hug).

Full-space mode (FS-ADEA, Experiment 4) uses the same genes with every key point's box
replaced by the whole scenario box (terrain extent × [ground, ceiling]).

The auxiliary point (Alg. 3, line 1, printed garbled as
``(U(1) + 10, U(1) + 5, U(1) + 5)``) is read as ``A = U + a_along·e_along +
a_cross·e_cross + a_up·e_up`` with ``aux_offset = [a_along, a_cross, a_up]``
(default [10, 0, 5]): a departure point ahead of the UAV and above it.

**Approach point** (not in the paper; with ``threats``): a mission point just outside a
threat (within `APPROACH_NEAR` of its radius, at the mission point's altitude), whose
straight approach from the last key point's box centre crosses that threat, cannot be
reached from the start's side: the boxes advance along U→T, and the route must come round.
Its last key point's box is centred on the threat-free side instead (`_approach_center`):
``T + l·(cos θ·t + sin θ·n)``, n the outward normal of the threat's edge at T, t the tangent
pointing back toward U, θ = `APPROACH_TILT_DEG`, l the threat's radius (at most the key-point
spacing). Every other pair's domain is Alg. 3's.

`sample_genes` is Algorithm 3's rejection sampler in fixed shape: for each key point in
turn it draws a fixed number of candidates, keeps the first that lies outside every
threat and makes an angle of 120°–180° with the two points before it, or else the least
violating candidate.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, PRNGKeyArray

from ._de.base import random_words, words_to_uniform
from ._xla import clip, where

__all__ = ["PairDomain", "make_domain", "genes_to_key_points", "control_points", "sample_genes",
           "turn_cosines"]


#: A mission point closer than this (relative to the radius) outside a threat's edge, whose
#: straight approach crosses the threat, gets an approach point (module docstring).
APPROACH_NEAR = 0.25
#: Tilt of the approach point off the threat's tangent at the mission point, outward.
APPROACH_TILT_DEG = 15.0
#: Distance of the approach point from the mission point, in radii of the threat (at most
#: the key-point spacing).
APPROACH_LENGTH = 1.0


class PairDomain(eqx.Module):
    """The feasible domain of one UAV–mission-point pair (all array leaves).

    start, target, aux: U, T and the auxiliary point A, [3].
    centers: [K, 3] the centre of each key point's box.
    frame: [3, 3] columns are the box axes (along, cross, up for the FDS domain).
    half: [3] half-widths of the box along the frame axes.
    along: [3] the horizontal unit vector U→T (for ordering the key points).
    ceiling, min_clearance, max_agl: scalars (the key-point cap, and the height band above
    the terrain the route keeps: ``max_agl`` is inf when the scenario has no upper band).
    """

    start: Float[Array, "3"]
    target: Float[Array, "3"]
    aux: Float[Array, "3"]
    centers: Float[Array, "K 3"]
    frame: Float[Array, "3 3"]
    half: Float[Array, "3"]
    along: Float[Array, "3"]
    ceiling: Float[Array, ""]
    min_clearance: Float[Array, ""]
    max_agl: Float[Array, ""]


def _section_frame(start, target):
    d = target - start
    h = jnp.array([d[0], d[1], 0.0], dtype=d.dtype)
    hn = jnp.sqrt(h[0] ** 2 + h[1] ** 2)
    # A UAV straight above/below its mission point has no horizontal direction: use +x.
    safe = hn > 1e-9
    e_along = where(safe, h / where(safe, hn, 1.0), jnp.array([1.0, 0.0, 0.0], d.dtype))
    e_up = jnp.array([0.0, 0.0, 1.0], dtype=d.dtype)
    e_cross = jnp.cross(e_up, e_along)
    return e_along, e_cross, e_up


#: Where the paper's auxiliary point (or the leg U -> A) lies inside a threat, these horizontal
#: turns of its heading off U -> T (degrees) are tried in turn, the first clear one kept.
AUX_TURNS_DEG = (30.0, -30.0, 60.0, -60.0, 90.0, -90.0, 135.0, -135.0)
#: A leg U -> A is clear of a threat where it stays this fraction of the radius outside.
AUX_MARGIN = 0.05


def _aux_point(start, e_along, e_cross, e_up, aux_offset, ceiling, threats):
    """The auxiliary point A (module docstring), turned off U -> T where the leg U -> A
    enters a threat (`AUX_TURNS_DEG`; kept as it is where none is clear). Every route's
    control polygon holds A fixed, so a departure into a radar next to the start cannot be
    steered out: round 13's var-hires10m seed 7, a UAV 0.40 km outside a 2.04 km radar with
    its mission points beyond it, had A at 0.85 of the radius and all 3 of its routes
    0.85-0.90 of the radius from the centre."""

    def at(a, c):
        p = start + aux_offset[0] * a + aux_offset[1] * c + aux_offset[2] * e_up
        return p.at[2].set(jnp.minimum(p[2], ceiling))

    aux = at(e_along, e_cross)
    if threats is None or (threats.radar_radius.shape[0] + threats.nofly_radius.shape[0]) == 0:
        return aux
    dt = start.dtype
    th = np.deg2rad(np.asarray(AUX_TURNS_DEG))
    cands = jnp.stack([aux] + [at(np.cos(a) * e_along + np.sin(a) * e_cross,
                                  np.cos(a) * e_cross - np.sin(a) * e_along) for a in th])

    def blocked(p):
        d = p - start
        dd = jnp.maximum(jnp.sum(d * d), 1e-30)
        rc = threats.radar_center.astype(dt)
        u = clip((rc - start) @ d / dd, 0.0, 1.0)
        q = start + u[:, None] * d[None] - rc
        radar = jnp.sum(q * q, axis=1) < (threats.radar_radius.astype(dt) * (1 + AUX_MARGIN)) ** 2
        d2 = d[:2]
        nc = threats.nofly_center.astype(dt)
        v = clip((nc - start[:2]) @ d2 / jnp.maximum(jnp.sum(d2 * d2), 1e-30), 0.0, 1.0)
        w = start[:2] + v[:, None] * d2[None] - nc
        low = jnp.minimum(start[2], p[2]) < threats.nofly_height.astype(dt)
        nofly = low & (jnp.sum(w * w, axis=1)
                       < (threats.nofly_radius.astype(dt) * (1 + AUX_MARGIN)) ** 2)
        return jnp.any(radar) | jnp.any(nofly)

    bad = jax.vmap(blocked)(cands)
    k = jnp.argmax(~bad)
    return where(bad[0] & ~bad[k], cands[k], aux)


def _approach_center(start, target, center, threats, spacing):
    """The last key point's box centre: `center`, or the approach point on the threat-free
    side of the threat nearest outside T whose edge T is within `APPROACH_NEAR` of and which
    the straight approach ``center → T`` crosses (module docstring). Horizontal discs at T's
    altitude: a radar ball's section there, a no-fly zone's disc while T is below its top."""
    cs = jnp.concatenate([threats.radar_center[:, :2], threats.nofly_center], axis=0)
    if cs.shape[0] == 0:
        return center
    dt = start.dtype
    dz = target[2] - threats.radar_center[:, 2]
    r_radar = jnp.sqrt(jnp.maximum(threats.radar_radius ** 2 - dz * dz, 0.0))
    r_nofly = where(target[2] <= threats.nofly_height, threats.nofly_radius, 0.0)
    rs = jnp.concatenate([r_radar, r_nofly]).astype(dt)
    rel = target[:2] - cs
    dist = jnp.sqrt(jnp.sum(rel * rel, axis=1))
    gap = dist - rs
    near = (rs > 0) & (gap >= 0) & (gap <= APPROACH_NEAR * rs)
    a, d = center[:2], target[:2] - center[:2]
    u = clip(jnp.sum((cs - a) * d, axis=1) / jnp.maximum(jnp.sum(d * d), 1e-30), 0.0, 1.0)
    q = a + u[:, None] * d - cs
    crosses = jnp.sum(q * q, axis=1) < rs * rs
    score = where(near & crosses, gap / where(rs > 0, rs, 1.0), jnp.inf)
    k = jnp.argmin(score)
    n = rel[k] / jnp.maximum(dist[k], 1e-30)
    perp = jnp.stack([-n[1], n[0]])
    t = where(jnp.sum(perp * (start[:2] - target[:2])) >= 0, perp, -perp)
    th = np.deg2rad(APPROACH_TILT_DEG)
    v = np.cos(th) * t + np.sin(th) * n
    p = target[:2] + jnp.minimum(APPROACH_LENGTH * rs[k], spacing) * v
    return where(jnp.isfinite(score[k]), center.at[:2].set(p.astype(dt)), center)


def make_domain(
    start: Float[Array, "3"],
    target: Float[Array, "3"],
    *,
    pa: Float[Array, "3"],
    aux_offset: Float[Array, "3"],
    ceiling,
    min_clearance,
    n_key: int,
    full_box: Float[Array, "2 3"] | None = None,
    max_agl=jnp.inf,
    threats=None,
) -> PairDomain:
    """Build the feasible domain of one pair (Alg. 3).

    Args:
        start, target: U and T, [3].
        pa: Pa = [Δx, Δy, Δz], half-widths of each key point's box in the section frame.
        aux_offset: [along, cross, up] offset of the auxiliary point from U.
        ceiling: altitude cap of key points (Alg. 3, line 8).
        min_clearance: key points are lifted to at least this height above the ground.
        max_agl: key points are capped at this height above the ground (before the lift).
        n_key: K, the number of key points (static).
        full_box: when given ([[xmin, ymin, zmin], [xmax, ymax, zmax]]), full-space mode:
            every key point ranges over this whole box (FS-ADEA).
        threats: when given (a `Threats`), a mission point just behind a threat gets its
            last key point's box on the threat-free side (the approach point, module
            docstring); None: Alg. 3's boxes.
    """
    start = jnp.asarray(start)
    target = jnp.asarray(target, dtype=start.dtype)
    e_along, e_cross, e_up = _section_frame(start, target)
    aux_offset = jnp.asarray(aux_offset, dtype=start.dtype)
    aux = _aux_point(start, e_along, e_cross, e_up, aux_offset, ceiling, threats)
    frac = jnp.arange(1, n_key + 1, dtype=start.dtype) / (n_key + 1)
    if full_box is None:
        centers = start[None, :] + frac[:, None] * (target - start)[None, :]
        if threats is not None:
            spacing = jnp.sqrt(jnp.sum((target - start)[:2] ** 2)) / (n_key + 1)
            centers = centers.at[-1].set(
                _approach_center(start, target, centers[-1], threats, spacing))
        frame = jnp.stack([e_along, e_cross, e_up], axis=1)
        half = jnp.asarray(pa, dtype=start.dtype)
    else:
        full_box = jnp.asarray(full_box, dtype=start.dtype)
        centers = jnp.broadcast_to(0.5 * (full_box[0] + full_box[1]), (n_key, 3))
        frame = jnp.eye(3, dtype=start.dtype)
        half = 0.5 * (full_box[1] - full_box[0])
    return PairDomain(
        start=start,
        target=target,
        aux=aux,
        centers=centers,
        frame=frame,
        half=half,
        along=e_along,
        ceiling=jnp.asarray(ceiling, start.dtype),
        min_clearance=jnp.asarray(min_clearance, start.dtype),
        max_agl=jnp.asarray(max_agl, start.dtype),
    )


def _place(dom: PairDomain, g: Float[Array, "K 3"], terrain) -> Float[Array, "K 3"]:
    """Unit-cube genes → points, ceiling cap and terrain lift (no ordering)."""
    local = (2.0 * g - 1.0) * dom.half
    pts = dom.centers + local @ dom.frame.T
    ground = terrain.height(pts[:, :2])
    z = jnp.minimum(jnp.minimum(pts[:, 2], dom.ceiling), ground + dom.max_agl)
    z = jnp.maximum(z, ground + dom.min_clearance)
    return pts.at[:, 2].set(z)


def genes_to_key_points(dom: PairDomain, genes: Float[Array, " G"], terrain) -> Float[Array, "K 3"]:
    """Map one individual's genes (3K values in [0, 1]) to its K key points, ordered along track."""
    k = dom.centers.shape[0]
    pts = _place(dom, genes.reshape(k, 3), terrain)
    s = (pts - dom.start) @ dom.along
    return _sort_rows(s, pts)


def _sort_rows(s: Float[Array, " K"], pts: Float[Array, "K 3"]) -> Float[Array, "K 3"]:
    """``pts[jnp.argsort(s, stable=True)]``, the same values, without a sort.

    K is a handful: the stable rank of each row is a K x K comparison count, and row r of the
    result is the one row whose rank is r (a one-hot select; its sum adds exact zeros). On
    CPU an XLA sort of many short rows costs several times more. ``s`` must not be NaN.
    """
    k = s.shape[0]
    i = jnp.arange(k)
    before = (s[None, :] < s[:, None]) | ((s[None, :] == s[:, None]) & (i[None, :] < i[:, None]))
    rank = jnp.sum(before, axis=1)
    onehot = rank[None, :] == i[:, None]  # [r, j]: row j goes to place r
    return jnp.sum(where(onehot[:, :, None], pts[None, :, :], 0.0), axis=1)


def control_points(dom: PairDomain, key_points: Float[Array, "K 3"]) -> Float[Array, "C 3"]:
    """The B-spline control points L = (U, A, k_1..k_K, T) of Section 4.3."""
    return jnp.concatenate([dom.start[None], dom.aux[None], key_points, dom.target[None]], axis=0)


def turn_cosines(polyline: Float[Array, "C 3"]) -> Float[Array, " C-2"]:
    """cos of the angle α at each interior vertex between its two neighbours (α = 180° straight).

    The paper's limit 120° ≤ α ≤ 180° is ``cos α <= -0.5``. Zero-length legs give
    cos α = -1 (no turn), so the value is always finite.
    """
    a = polyline[:-2] - polyline[1:-1]
    b = polyline[2:] - polyline[1:-1]
    na2 = jnp.sum(a * a, axis=-1)
    nb2 = jnp.sum(b * b, axis=-1)
    ok = (na2 > 1e-18) & (nb2 > 1e-18)
    denom = jnp.sqrt(where(ok, na2 * nb2, 1.0))
    c = where(ok, jnp.sum(a * b, axis=-1) / denom, -1.0)
    return clip(c, -1.0, 1.0)


def sample_genes(
    key: PRNGKeyArray,
    dom: PairDomain,
    terrain,
    threats,
    *,
    n_candidates: int,
    max_turn_deg,
) -> Float[Array, " G"]:
    """Algorithm 3 in fixed shape: one individual whose key points avoid threats and sharp turns.

    Key points are drawn in order k_1..k_K. For each, ``n_candidates`` candidates are drawn
    uniformly in its box; a candidate passes when it is outside every radar and no-fly zone
    and the angle (k_{i-2}, k_{i-1}, candidate) is within [180° − max_turn, 180°] (k_0 = A,
    k_{-1} = U). The first passing candidate is kept (``argmax`` of the mask); when none
    passes, the one with the smallest violation.
    """
    k = dom.centers.shape[0]
    cos_lim = jnp.cos(jnp.pi - jnp.deg2rad(max_turn_deg))
    # Every candidate of every key point from one flat draw: each random-number call site is
    # a threefry program of its own, and under the pair and population vmaps one inside the
    # scan below compiled for seconds (solve_pairs on Experiment 2: 18.1 -> 13.3 s CPU).
    cands = words_to_uniform(random_words(key, (k, n_candidates, 3)), dom.start.dtype)

    def body(carry, inp):
        prev2, prev = carry
        g, center = inp
        one = eqx.tree_at(lambda d: d.centers, dom, center[None, :])
        pts = jax.vmap(lambda gi: _place(one, gi[None, :], terrain)[0])(g)
        inside = jax.vmap(lambda p: jnp.sum(threats.inside_radar(p)) + jnp.sum(threats.inside_nofly(p)))(pts)
        poly = jax.vmap(lambda p: jnp.stack([prev2, prev, p]))(pts)
        c = jax.vmap(lambda q: turn_cosines(q)[0])(poly)
        angle_violation = jnp.maximum(c - cos_lim, 0.0)
        ok = (inside == 0) & (angle_violation <= 0.0)
        score = inside.astype(g.dtype) + angle_violation
        pick = where(jnp.any(ok), jnp.argmax(ok), jnp.argmin(score))
        return (prev, pts[pick]), g[pick]

    _, genes = jax.lax.scan(body, (dom.start, dom.aux), (cands, dom.centers))
    return genes.reshape(-1)
