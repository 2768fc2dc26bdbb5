"""Route-length oracle: the shortest 2D path between two points around circular obstacles.

Exact (up to float64 rounding) for discs that do not overlap one another: a visibility graph
whose nodes are the start, the goal and the tangent points on the circles (point-circle
tangents and the four bitangents of each pair of circles), whose edges are the tangent
segments that do not enter any disc and the arcs between consecutive tangent points of a
circle, solved with Dijkstra. The shortest path among disjoint convex obstacles is made of
exactly such pieces, so this is the floor of any route's horizontal length; a 3D route over
flat ground whose height band does not bind is at least this long.
"""

from __future__ import annotations

import heapq
import math

import numpy as np


def _u(a):
    return np.array([math.cos(a), math.sin(a)])


def _seg_clear(p, q, discs, eps=1e-9):
    d = q - p
    dd = float(d @ d)
    for c, r in discs:
        t = 0.0 if dd == 0 else min(max(float((c - p) @ d) / dd, 0.0), 1.0)
        if np.linalg.norm(p + t * d - c) < r - eps * max(1.0, r):
            return False
    return True


def shortest_path_around_discs(start, goal, discs) -> float:
    """Length of the shortest path from `start` to `goal` ([2] each) avoiding the open discs.

    Args:
        discs: ``[(cx, cy, r), ...]``, pairwise disjoint, not containing start or goal.
    """
    s, g = np.asarray(start, float)[:2], np.asarray(goal, float)[:2]
    D = [(np.asarray(d[:2], float), float(d[2])) for d in discs]
    for i, (c, r) in enumerate(D):
        if np.linalg.norm(s - c) <= r or np.linalg.norm(g - c) <= r:
            raise ValueError(f"disc {i} contains the start or the goal")
        for j in range(i):
            if np.linalg.norm(c - D[j][0]) <= r + D[j][1]:
                raise ValueError(f"discs {j} and {i} overlap")
    nodes = [s, g]
    circle = [-1, -1]
    edges: dict[int, list[tuple[int, float]]] = {0: [], 1: []}

    def node(p, k):
        nodes.append(p)
        circle.append(k)
        edges[len(nodes) - 1] = []
        return len(nodes) - 1

    def link(a, b):
        if _seg_clear(nodes[a], nodes[b], D):
            w = float(np.linalg.norm(nodes[a] - nodes[b]))
            edges[a].append((b, w))
            edges[b].append((a, w))

    link(0, 1)
    for k, (c, r) in enumerate(D):
        for pi in (0, 1):
            v = nodes[pi] - c
            base, phi = math.atan2(v[1], v[0]), math.acos(r / np.linalg.norm(v))
            for sgn in (1, -1):
                link(pi, node(c + r * _u(base + sgn * phi), k))
    for i, (c1, r1) in enumerate(D):
        for j in range(i + 1, len(D)):
            c2, r2 = D[j]
            v = c2 - c1
            d, base = float(np.linalg.norm(v)), math.atan2(v[1], v[0])
            for sgn in (1, -1):
                phi = math.acos((r1 - r2) / d)  # outer
                link(node(c1 + r1 * _u(base + sgn * phi), i), node(c2 + r2 * _u(base + sgn * phi), j))
                phi = math.acos((r1 + r2) / d)  # inner
                link(node(c1 + r1 * _u(base + sgn * phi), i),
                     node(c2 + r2 * _u(base + sgn * phi + math.pi), j))
    for k, (c, r) in enumerate(D):
        ids = [n for n in range(len(nodes)) if circle[n] == k]
        ang = sorted((math.atan2(*(nodes[n] - c)[::-1]) % (2 * math.pi), n) for n in ids)
        for (a1, n1), (a2, n2) in zip(ang, ang[1:] + [(ang[0][0] + 2 * math.pi, ang[0][1])]):
            w = r * (a2 - a1)
            edges[n1].append((n2, w))
            edges[n2].append((n1, w))
    dist = {0: 0.0}
    heap = [(0.0, 0)]
    while heap:
        d0, a = heapq.heappop(heap)
        if a == 1:
            return d0
        if d0 > dist.get(a, math.inf):
            continue
        for b, w in edges[a]:
            if d0 + w < dist.get(b, math.inf):
                dist[b] = d0 + w
                heapq.heappush(heap, (d0 + w, b))
    return math.inf
