"""Shortest 2-D routes around discs, one per homotopy class: the refinement's start routes.

A descent keeps the side of each obstacle it starts on (`fdsjax._polish`), and the polish
picks a side on K key points, where two classes may lie within 0.1 % of each other and the
wrong one wins (bench_stress single11). This module finds the classes on the host, in
float64 numpy, among the obstacles at flight height (`flight_discs`: the no-fly cylinders
whose top is above the route, the horizontal sections of the radar domes there), and
`fdsjax._plan` starts the route refinement from the best ones too (`route_starts`, where
few pairs were searched); the refinement's checks judge what it makes of them.

**Tangent graph.** Nodes: the start, the goal and the tangent points on the circles (the
two tangents from the start and from the goal to each circle, the four bitangents of each
pair of circles), less those inside another disc; edges: the tangent segments that enter
no disc, and the arcs between consecutive tangent points of a circle that enter no other
disc (discs may overlap). The shortest path among discs is made of such pieces, and so is
the shortest path of every homotopy class (a taut string wraps the discs it touches), so a
search of the graph is exact up to float64 rounding.

**Classes.** Every signed disc gets a ray from its centre to infinity, perpendicular to the
line start -> goal, all rays on the same side. A path's signature is the parity of its
crossings of each ray (bit b: disc b passed on the ray's side): paths of distinct
signatures are of distinct homotopy. Dijkstra on the product of the graph and the
signatures reaches the goal first in the shortest class, then in the next ones: `classes`
returns the shortest path of each of the `k` shortest classes. Only the `signed` discs
nearest the line carry a signature bit (2**signed states per node); the others remain
obstacles. About 10 ms for 5 discs, 0.3 s for 40.

`start_key_points` turns the best classes of each route into key points spread evenly
along the path (pushed radially out of any disc), at the route's own heights.
"""

from __future__ import annotations

import heapq
import math

import numpy as np

__all__ = ["classes", "flight_discs", "route_starts", "shortest_length", "start_key_points"]

_EPS = 1e-9


def _seg_disc_dist(p, q, c):
    """Distance from the centres c [D, 2] to the segment p -> q."""
    d = q - p
    dd = float(d @ d)
    t = np.zeros(len(c)) if dd == 0 else np.clip((c - p) @ d / dd, 0.0, 1.0)
    return np.linalg.norm(p + t[:, None] * d - c, axis=1)


def _arc_points(c, r, a1, w, step=math.pi / 24):
    """Points of the arc of circle (c, r) from angle a1, ccw by w >= 0 (both ends kept)."""
    n = max(int(math.ceil(w / step)), 1)
    a = a1 + w * np.arange(n + 1) / n
    return c + r * np.stack([np.cos(a), np.sin(a)], axis=1)


def _ray_hits_segment(o, n, p, q):
    """Whether the ray o + t n (t > 0) crosses the segment p -> q."""
    d = q - p
    den = n[0] * (-d[1]) + n[1] * d[0]  # det([n, -d])
    if abs(den) < 1e-15:
        return False
    w = p - o
    t = (w[0] * (-d[1]) + w[1] * d[0]) / den
    s = (n[0] * w[1] - n[1] * w[0]) / den
    return t > 0 and 0 <= s < 1


def _ray_arc_parity(o, n, c, r, a1, w):
    """Parity of the crossings of the ray o + t n (t > 0) with the ccw arc (c, r, a1, w)."""
    oc = o - c
    b = float(n @ oc)
    disc = b * b - (float(oc @ oc) - r * r)
    if disc <= 0:
        return 0
    hits = 0
    for t in (-b - math.sqrt(disc), -b + math.sqrt(disc)):
        if t > 0:
            x = o + t * n - c
            th = math.atan2(x[1], x[0])
            if (th - a1) % (2 * math.pi) < w:
                hits += 1
    return hits & 1


def classes(start, goal, discs, k: int = 4, signed: int = 6):
    """The shortest path of each of the `k` shortest homotopy classes (module docstring).

    Args:
        start, goal: [2] points.
        discs: ``[D, 3]`` rows (cx, cy, r); they may overlap. Discs holding the start or the
            goal are left out (no path could avoid them).
        k: classes to return.
        signed: discs (nearest the line start -> goal, by distance / radius) that carry a
            signature bit.

    Returns:
        ``[(length, polyline [P, 2], signature), ...]``, shortest first (fewer where fewer
        classes are reachable). The polylines follow the arcs in steps of at most 7.5°.
    """
    s, g = np.asarray(start, float)[:2], np.asarray(goal, float)[:2]
    D = np.asarray(discs, float).reshape(-1, 3)
    if len(D):
        keep = ((np.linalg.norm(D[:, :2] - s, axis=1) > D[:, 2])
                & (np.linalg.norm(D[:, :2] - g, axis=1) > D[:, 2]) & (D[:, 2] > 0))
        D = D[keep]
    C, R = D[:, :2], D[:, 2]
    nd = len(D)

    # Signed discs and their rays (perpendicular to start -> goal, one side).
    L = g - s
    LL = float(np.linalg.norm(L))
    u = L / LL if LL > 0 else np.array([1.0, 0.0])
    nrm = np.array([-u[1], u[0]])
    if nd:
        rel = C - s
        along = np.clip(rel @ u, 0.0, LL)
        off = np.linalg.norm(rel - along[:, None] * u, axis=1)
        sig = list(np.argsort(np.maximum(off - R, 0.0) / R, kind="stable")[:signed])
    else:
        sig = []
    bit = {int(d): 1 << b for b, d in enumerate(sig)}

    nodes, circle = [s, g], [-1, -1]
    edges: dict[int, list] = {0: [], 1: []}

    def inside(p, own=-1):
        if not nd:
            return False
        dist = np.linalg.norm(C - p, axis=1)
        bad = dist < R * (1 - _EPS)
        if own >= 0:
            bad[own] = False
        return bool(bad.any())

    def node(p, kk):
        if inside(p, kk):
            return None
        nodes.append(p)
        circle.append(kk)
        edges[len(nodes) - 1] = []
        return len(nodes) - 1

    def mask_of_segment(p, q):
        m = 0
        for d, b in bit.items():
            if _ray_hits_segment(C[d], nrm, p, q):
                m ^= b
        return m

    def link(a, b):
        if a is None or b is None:
            return
        p, q = nodes[a], nodes[b]
        if nd and np.any(_seg_disc_dist(p, q, C) < R * (1 - _EPS)):
            return
        w = float(np.linalg.norm(q - p))
        m = mask_of_segment(p, q)
        edges[a].append((b, w, m, None))
        edges[b].append((a, w, m, None))

    link(0, 1)
    for kk in range(nd):
        c, r = C[kk], R[kk]
        for pi in (0, 1):
            v = nodes[pi] - c
            base, phi = math.atan2(v[1], v[0]), math.acos(min(r / np.linalg.norm(v), 1.0))
            for sg in (1, -1):
                a = base + sg * phi
                link(pi, node(c + r * np.array([math.cos(a), math.sin(a)]), kk))
    for i in range(nd):
        for j in range(i + 1, nd):
            c1, r1, c2, r2 = C[i], R[i], C[j], R[j]
            v = c2 - c1
            d = float(np.linalg.norm(v))
            base = math.atan2(v[1], v[0])
            for sg in (1, -1):
                if d > abs(r1 - r2):  # outer bitangents
                    a = base + sg * math.acos((r1 - r2) / d)
                    e = np.array([math.cos(a), math.sin(a)])
                    link(node(c1 + r1 * e, i), node(c2 + r2 * e, j))
                if d > r1 + r2:  # inner bitangents
                    a = base + sg * math.acos((r1 + r2) / d)
                    e = np.array([math.cos(a), math.sin(a)])
                    link(node(c1 + r1 * e, i), node(c2 - r2 * e, j))
    # Arcs between consecutive tangent points of each circle, where they enter no other disc.
    for kk in range(nd):
        c, r = C[kk], R[kk]
        ids = [n for n in range(len(nodes)) if circle[n] == kk]
        if len(ids) < 2:
            continue
        ang = sorted((math.atan2(*(nodes[n] - c)[::-1]) % (2 * math.pi), n) for n in ids)
        for (a1, n1), (a2, n2) in zip(ang, ang[1:] + [(ang[0][0] + 2 * math.pi, ang[0][1])]):
            w = a2 - a1
            if w <= 0:
                continue
            pts = _arc_points(c, r, a1, w)
            if nd > 1:
                others = np.delete(np.arange(nd), kk)
                dd = np.linalg.norm(pts[:, None, :] - C[others][None], axis=2)
                if np.any(dd < R[others][None] * (1 - _EPS)):
                    continue
            m = 0
            for d, b in bit.items():
                if _ray_arc_parity(C[d], nrm, c, r, a1, w):
                    m ^= b
            edges[n1].append((n2, r * w, m, (kk, a1, w, False)))
            edges[n2].append((n1, r * w, m, (kk, a1, w, True)))

    # Dijkstra over (node, signature).
    dist = {(0, 0): 0.0}
    prev: dict = {}
    heap = [(0.0, 0, 0)]
    found = []
    while heap and len(found) < k:
        d0, a, m = heapq.heappop(heap)
        if d0 > dist.get((a, m), math.inf):
            continue
        if a == 1:
            found.append((d0, m))
            continue
        for b, w, em, arc in edges[a]:
            st = (b, m ^ em)
            nd0 = d0 + w
            if nd0 < dist.get(st, math.inf) - 1e-12:
                dist[st] = nd0
                prev[st] = ((a, m), arc)
                heapq.heappush(heap, (nd0, b, m ^ em))
    out = []
    for length, m in found:
        st, pieces = (1, m), []
        while st in prev:
            (pst, arc) = prev[st]
            if arc is None:
                pieces.append(nodes[st[0]][None])
            else:
                kk, a1, w, rev = arc  # the walk pst -> st: ccw from a1, or back (rev)
                pts = _arc_points(C[kk], R[kk], a1, w)
                pieces.append((pts[::-1] if rev else pts)[1:])
            st = pst
        poly = [s[None]] + pieces[::-1]
        out.append((length, _dedupe(np.concatenate(poly, axis=0)), m))
    return out


def _dedupe(poly):
    keep = np.concatenate([[True], np.linalg.norm(np.diff(poly, axis=0), axis=1) > 1e-12])
    return poly[keep]


def shortest_length(start, goal, discs) -> float:
    """Length of the shortest 2-D path around the discs (inf where none)."""
    got = classes(start, goal, discs, k=1, signed=0)
    return got[0][0] if got else math.inf


def flight_discs(threats, z: float) -> np.ndarray:
    """``[D, 3]`` (cx, cy, r): the obstacles a route at height `z` meets: the no-fly zones
    whose top is above `z`, and each radar dome's horizontal section at `z` (host numpy)."""
    rc = np.asarray(threats.radar_center, float).reshape(-1, 3)
    rr = np.asarray(threats.radar_radius, float).reshape(-1)
    zc = np.asarray(threats.nofly_center, float).reshape(-1, 2)
    zr = np.asarray(threats.nofly_radius, float).reshape(-1)
    zh = np.asarray(threats.nofly_height, float).reshape(-1)
    h2 = rr**2 - (z - rc[:, 2]) ** 2
    radars = np.concatenate([rc[:, :2], np.sqrt(np.maximum(h2, 0.0))[:, None]], axis=1)[h2 > 0]
    nofly = np.concatenate([zc, zr[:, None]], axis=1)[zh > z]
    return np.concatenate([radars, nofly], axis=0)


def along_polyline(poly, n: int) -> np.ndarray:
    """`n` points spread evenly (by arc length) strictly inside the polyline [P, 2]."""
    seg = np.linalg.norm(np.diff(poly, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    at = np.arange(1, n + 1) / (n + 1) * cum[-1]
    return np.stack([np.interp(at, cum, poly[:, 0]), np.interp(at, cum, poly[:, 1])], axis=1)


def start_key_points(threats, control_points, n_classes: int, *, signed: int = 6,
                     inflate: float = 0.02) -> np.ndarray:
    """Horizontal key points of the `n_classes` shortest homotopy classes of each route.

    Args:
        threats: the problem's `Threats`.
        control_points: ``[P, C, 3]`` each route's control points (U, A, k_1..k_K, T), host
            array; the path runs from A to T among the discs at the key points' median
            height (`flight_discs`), and its K = C - 3 key points are spread evenly along it.
        n_classes: starts per route. A route with fewer reachable classes repeats its last.
        signed: `classes`' signed discs.
        inflate: each key point inside a disc grown by this fraction is pushed out radially
            to its edge (the polygon of the key points then keeps the path's sides).

    Returns:
        ``[P, n_classes, K, 2]`` float64.
    """
    cp = np.asarray(control_points, float)
    P, K = cp.shape[0], cp.shape[1] - 3
    out = np.empty((P, n_classes, K, 2))
    for p in range(P):
        a, t = cp[p, 1, :2], cp[p, -1, :2]
        discs = flight_discs(threats, float(np.median(cp[p, 2:-1, 2])))
        got = classes(a, t, discs, k=n_classes, signed=signed)
        if not got:
            got = [(0.0, np.stack([a, t]), 0)]
        for q in range(n_classes):
            kp = along_polyline(got[min(q, len(got) - 1)][1], K)
            for cx, cy, r in discs:
                v = kp - (cx, cy)
                dist = np.linalg.norm(v, axis=1)
                bad = (dist < r * (1 + inflate)) & (dist > 0)
                kp[bad] = np.array([cx, cy]) + v[bad] / dist[bad, None] * r * (1 + inflate)
            out[p, q] = kp
    return out


def route_starts(threats, control_points, factor: int, n_classes: int) -> np.ndarray:
    """`start_key_points` on the finer basis of `fdsjax._refine` (``factor`` times the key
    points): the routes' control points ``[N, C, 3]`` knot-inserted, the paths from their
    second control point (on U -> A) to T; ``[N, n_classes, factor * (C - 3), 2]`` float32."""
    from ._refine import fine_count, insertion_matrix

    cp = np.asarray(control_points, float)
    c = cp.shape[1]
    fine = np.einsum("fc,ncd->nfd", insertion_matrix(c, fine_count(c, factor)), cp)
    fine[:, 0], fine[:, -1] = cp[:, 0], cp[:, -1]
    return start_key_points(threats, fine, n_classes).astype(np.float32)
