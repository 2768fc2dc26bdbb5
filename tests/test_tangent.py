"""`fdsjax._tangent`: the shortest 2-D path of each homotopy class around discs.

Reference: a brute-force visibility graph (scipy's Dijkstra) over the vertices of polygons
circumscribed about the discs (180 vertices each: the polygon's perimeter is within 1.6e-4
of the circle's, so the polygon path is at most 1.6e-4 longer than the disc path and never
shorter); a homotopy class is forced by thin walls on the rays the classes are told by.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from fdsjax._tangent import classes, flight_discs, along_polyline

N_POLY = 180


def _seg_dist(p, q, c):
    """[E, D] distance from every centre c [D, 2] to every segment p[E] -> q[E]."""
    d = q - p
    dd = np.maximum(np.sum(d * d, axis=1), 1e-300)
    t = np.clip(np.einsum("ek,edk->ed", d, c[None] - p[:, None]) / dd[:, None], 0, 1)
    x = p[:, None] + t[..., None] * d[:, None]
    return np.linalg.norm(x - c[None], axis=2)


def _crosses(p, q, a, b):
    """[E, W] whether segments p->q cross walls a->b (proper intersection)."""
    def orient(u, v, w):
        return np.sign((v[..., 0] - u[..., 0]) * (w[..., 1] - u[..., 1])
                       - (v[..., 1] - u[..., 1]) * (w[..., 0] - u[..., 0]))
    P, Q, A, B = p[:, None], q[:, None], a[None], b[None]
    return (orient(P, Q, A) * orient(P, Q, B) < 0) & (orient(A, B, P) * orient(A, B, Q) < 0)


def brute(start, goal, discs, walls=()):
    discs = np.asarray(discs, float).reshape(-1, 3)
    ang = 2 * np.pi * np.arange(N_POLY) / N_POLY
    ring = np.stack([np.cos(ang), np.sin(ang)], 1) / math.cos(math.pi / N_POLY)
    pts = [np.asarray(start, float)[None], np.asarray(goal, float)[None]]
    for cx, cy, r in discs:
        v = np.array([cx, cy]) + (r * (1 + 1e-9)) * ring
        inside = np.zeros(len(v), bool)
        for cx2, cy2, r2 in discs:
            inside |= np.linalg.norm(v - (cx2, cy2), axis=1) < r2
        pts.append(v[~inside])
    pts = np.concatenate(pts)
    n = len(pts)
    i, j = np.triu_indices(n, 1)
    ok = np.all(_seg_dist(pts[i], pts[j], discs[:, :2]) >= discs[:, 2] * (1 - 1e-9), axis=1)
    if len(walls):
        wa, wb = np.asarray([w[0] for w in walls]), np.asarray([w[1] for w in walls])
        ok &= ~np.any(_crosses(pts[i], pts[j], wa, wb), axis=1)
    i, j = i[ok], j[ok]
    w = np.linalg.norm(pts[i] - pts[j], axis=1)
    g = csr_matrix((np.concatenate([w, w]), (np.concatenate([i, j]), np.concatenate([j, i]))), (n, n))
    return float(dijkstra(g, indices=0)[1])


def _length(poly):
    return float(np.linalg.norm(np.diff(poly, axis=0), axis=1).sum())


def _clear(poly, discs, tol=2.2e-3):  # chords of 7.5° arcs sag 2.1e-3 r
    d = _seg_dist(poly[:-1], poly[1:], np.asarray(discs)[:, :2])
    return bool(np.all(d >= np.asarray(discs)[:, 2] * (1 - tol)))


@pytest.mark.parametrize("seed", range(6))
def test_shortest_class_is_the_shortest_path(seed):
    """Random discs, overlapping ones too: the first class is the brute-force shortest path,
    and every class's polyline keeps out of every disc."""
    rng = np.random.default_rng(seed)
    s, g = np.array([0.0, rng.uniform(-5, 5)]), np.array([100.0, rng.uniform(-5, 5)])
    discs = []
    while len(discs) < 6:
        c = np.array([rng.uniform(15, 85), rng.uniform(-15, 15)])
        r = rng.uniform(3, 10)
        if np.linalg.norm(c - s) > r + 1 and np.linalg.norm(c - g) > r + 1:
            discs.append((*c, r))
    got = classes(s, g, discs, k=4)
    ref = brute(s, g, discs)
    assert ref / (1 + 2e-4) <= got[0][0] <= ref * (1 + 1e-9), (got[0][0], ref)
    assert [x[0] for x in got] == sorted(x[0] for x in got)
    assert len({x[2] for x in got}) == len(got)  # distinct signatures
    for length, poly, _ in got:
        assert _clear(poly, discs)
        assert np.allclose(poly[0], s) and np.allclose(poly[-1], g)
        assert length * (1 - 2e-3) <= _length(poly) <= length * (1 + 1e-9)  # arcs as chords


def test_each_class_is_its_shortest_path():
    """Three discs: every returned class has the brute-force length of the paths that pass
    each disc on the class's side (walls on the other side's ray forbid the others)."""
    s, g = np.array([0.0, 0.0]), np.array([100.0, 4.0])
    discs = [(30.0, 2.0, 8.0), (55.0, -3.0, 6.0), (75.0, 6.0, 5.0)]
    got = classes(s, g, discs, k=8)
    assert len(got) == 8
    u = (g - s) / np.linalg.norm(g - s)
    nrm = np.array([-u[1], u[0]])
    for length, poly, sig in got:
        # Bit b of the signature: disc b passed on the ray's (+nrm) side. Walls: the other way.
        walls = []
        for b, (cx, cy, r) in enumerate(discs):
            c = np.array([cx, cy])
            side = -1.0 if (sig >> b) & 1 else 1.0
            walls.append((c, c + side * 500.0 * nrm))
        ref = brute(s, g, discs, walls)
        assert ref / (1 + 2e-4) <= length <= ref * (1 + 1e-9), (sig, length, ref)


def test_flight_discs_and_spacing():
    from fdsjax import Threats

    th = Threats.create(radars=[((0.0, 0.0, 1.0), 5.0, 1.0)],
                        nofly=[((10.0, 0.0), 2.0, 3.0), ((20.0, 0.0), 2.0, 0.5)])
    d = flight_discs(th, 2.0)  # the radar's section at height 2; the no-fly zone above it
    np.testing.assert_allclose(d, [[0, 0, math.sqrt(24.0)], [10, 0, 2]], rtol=1e-6)
    assert len(flight_discs(th, 6.5)) == 0
    pts = along_polyline(np.array([[0.0, 0.0], [3.0, 0.0], [3.0, 3.0]]), 5)
    np.testing.assert_allclose(pts, [[1, 0], [2, 0], [3, 0], [3, 1], [3, 2]], atol=1e-12)
