"""Conservative terrain extremes over boxes: what the search uses between its samples.

The search samples each trajectory at a few dozen points, often several terrain cells
apart; a peak between two samples would be invisible to a point-wise terrain check (the
exact route check, `fdsjax._routecheck.route_clearance`, would then reject the route).
So the search bounds the terrain over the whole box a trajectory piece can occupy:

* the bilinear terrain's extremes over an axis-aligned box are extremes of grid **nodes**
  (on one cell the bilinear interpolant is maximal and minimal at corners; outside the grid
  it is clamped to edge values, which are node values too): the nodes whose cells meet the
  box, index range ``[floor(f_lo), ceil(f_hi)]`` per axis;
* a 2-D **range table** (sparse table, square levels) answers the max and min over any
  such node rectangle with one lookup each: level ``l`` holds the extremes of the
  ``2^l x 2^l`` node block starting at each node (clipped at the grid's edge); a rectangle
  of up to ``n`` nodes per axis lies in the block of level ``ceil(log2 n)`` starting at its
  first node (the block may overhang the rectangle by up to 2x: still a bound, looser; the
  4-lookup cover of level ``floor(log2 n)`` is tighter but cost the search ~2x more);
* the table has ``L`` levels, ``2^(L-1)`` at most the grid's larger side and ``L·ny·nx``
  at most `MAX_TABLE_ELEMENTS`; a grid too large for every level there (a fine DEM: 10 m
  over 18 km is 1800 x 1800 nodes) has its table over ``p x p`` node blocks (max- and
  min-pooled, ``p`` the smallest power of 2 with which every level fits): a rectangle reads
  the block of the pooled cells holding its first and last nodes, a little looser on small
  boxes, where over the nodes the boxes wider than the top level all got the whole grid's
  extremes (still sound, but a route anywhere was judged against the highest peak).

Built in numpy from a concrete grid, in JAX from a traced one (so it also works under a
caller's ``jit``; the same values: min/max are exact); `fdsjax.PairsProblem` builds it
once per scenario.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._xla import clip, host_put, where

__all__ = ["MAX_TABLE_ELEMENTS", "TerrainBound", "polyline_clearance"]

#: Largest number of entries of each of the two range tables (levels x ny x nx).
MAX_TABLE_ELEMENTS = 1 << 23


def _pooled(z, pool: int, xp, fill, op):
    """op (max or min) over each ``pool x pool`` block of nodes (clipped at the edge)."""
    ny, nx = z.shape
    my, mx = -(-ny // pool), -(-nx // pool)
    z = xp.pad(z, ((0, my * pool - ny), (0, mx * pool - nx)), constant_values=fill)
    return op(z.reshape(my, pool, mx, pool), axis=(1, 3))


def _range_tables(z, levels: int, pool: int = 1):
    """(hi, lo, zmax, zmin) of the heights `z` [ny, nx]: `levels` square levels of extremes,
    over blocks of ``pool x pool`` nodes (1: the nodes themselves)."""
    # A concrete grid (the usual case: a scenario's terrain) in numpy, all at once; op by op
    # in JAX that was ~60 small programs lowered and compiled anew in every process (about
    # 1 s). min/max are exact, so both paths give the same values. A traced grid (the table
    # built under a caller's jit) in JAX.
    xp = jnp if isinstance(z, jax.core.Tracer) else np
    z = xp.asarray(z)

    def shift(a, s, axis, fill, op):
        # op(a[i], a[i + s]) along axis, a[i + s] := fill past the edge (block clipped).
        n = a.shape[axis]
        if s >= n:
            return a
        pad = [(0, 0)] * a.ndim
        pad[axis] = (0, s)
        b = xp.pad(a, pad, constant_values=fill)
        idx = [slice(None)] * a.ndim
        idx[axis] = slice(s, s + n)
        return op(a, b[tuple(idx)])

    if pool == 1:
        hi, lo = [z], [z]
    else:
        hi, lo = [_pooled(z, pool, xp, -np.inf, xp.max)], [_pooled(z, pool, xp, np.inf, xp.min)]
    for lvl in range(1, levels):
        s = 1 << (lvl - 1)
        h, m = hi[-1], lo[-1]
        for axis in (0, 1):
            h = shift(h, s, axis, -np.inf, xp.maximum)
            m = shift(m, s, axis, np.inf, xp.minimum)
        hi.append(h)
        lo.append(m)
    out = xp.stack(hi), xp.stack(lo), xp.max(z), xp.min(z)
    return tuple(host_put(a) for a in out)


class TerrainBound(eqx.Module):
    """Upper and lower bounds of a `Terrain`'s bilinear height over axis-aligned boxes.

    hi, lo: [L, my, mx] range tables (``hi[l, i, j]`` = max of the nodes
    ``[p·i, p·(i + 2^l)) x [p·j, p·(j + 2^l))``, clipped at the grid's edge, ``p = pool``;
    ``lo`` the min);
    zmax, zmin: the whole grid's extremes; x0, y0, dx, dy: the grid (as `Terrain`).
    """

    hi: Float[Array, "L my mx"]
    lo: Float[Array, "L my mx"]
    zmax: Float[Array, ""]
    zmin: Float[Array, ""]
    x0: Float[Array, ""]
    y0: Float[Array, ""]
    dx: Float[Array, ""]
    dy: Float[Array, ""]
    #: the tables' cells are blocks of ``pool x pool`` nodes (a power of 2; 1: nodes).
    pool: int = eqx.field(static=True, default=1)
    #: the terrain's node counts (ny, nx).
    nodes: tuple[int, int] = eqx.field(static=True, default=(0, 0))

    @classmethod
    def from_terrain(cls, terrain, *, max_elements: int = MAX_TABLE_ELEMENTS) -> TerrainBound:
        """Build the range tables of a `Terrain` (``L·my·mx <= max_elements``, at least 1
        level): over the nodes with every level where that fits, else over ``pool x pool``
        node blocks, the smallest power-of-2 pool with which every level fits (a 10 m DEM of
        1800 x 1800 nodes: pool 2, 10 levels; over the nodes it had 2 levels, and every box
        wider than 2 nodes read the whole grid's extremes)."""
        z = jnp.asarray(terrain.z)
        ny, nx = z.shape
        pool = 1
        while True:
            my, mx = -(-ny // pool), -(-nx // pool)
            levels = int(math.floor(math.log2(max(my, mx)))) + 1
            if levels * my * mx <= max_elements or my * mx == 1:
                break
            pool *= 2
        levels = max(1, min(levels, max_elements // (my * mx)))
        hi, lo, zmax, zmin = _range_tables(z, levels, pool)
        return cls(
            hi=hi, lo=lo, zmax=zmax, zmin=zmin,
            x0=jnp.asarray(terrain.x0), y0=jnp.asarray(terrain.y0),
            dx=jnp.asarray(terrain.dx), dy=jnp.asarray(terrain.dy),
            pool=pool, nodes=(int(ny), int(nx)),
        )

    @property
    def levels(self) -> int:
        return self.hi.shape[0]

    def _level(self, j0, j1, i0, i1):
        # The smallest level whose block from (i0, j0) covers the node rectangle, and
        # whether even the top level is too small.
        n = jnp.maximum(j1 - j0, i1 - i0)  # nodes - 1 on the longer axis
        lvl = where(n > 0, 32 - jax.lax.clz(jnp.maximum(n, 1).astype(jnp.int32)), 0)
        return jnp.minimum(lvl, self.levels - 1), lvl > self.levels - 1

    def _nodes(self, xlo, xhi, ylo, yhi):
        ny, nx = self.nodes if self.pool > 1 else self.hi.shape[1:]
        # One reciprocal per call (a division per box costs several multiplications on CPU).
        rx, ry = 1.0 / self.dx, 1.0 / self.dy
        fx0 = clip((xlo - self.x0) * rx, 0.0, nx - 1)
        fx1 = clip((xhi - self.x0) * rx, 0.0, nx - 1)
        fy0 = clip((ylo - self.y0) * ry, 0.0, ny - 1)
        fy1 = clip((yhi - self.y0) * ry, 0.0, ny - 1)
        return (jnp.floor(fx0).astype(jnp.int32), jnp.ceil(fx1).astype(jnp.int32),
                jnp.floor(fy0).astype(jnp.int32), jnp.ceil(fy1).astype(jnp.int32))

    def _index(self, xlo, xhi, ylo, yhi):
        # The flat index of entry [lvl, i0, j0] of the raveled tables (a 1-D gather is
        # several times cheaper on CPU than a 3-D one; the same entry).
        j0, j1, i0, i1 = self._nodes(xlo, xhi, ylo, yhi)
        if self.pool > 1:  # the pooled cells holding the first and last nodes
            k = self.pool.bit_length() - 1
            j0, j1, i0, i1 = (jnp.right_shift(v, k) for v in (j0, j1, i0, i1))
        lvl, big = self._level(j0, j1, i0, i1)
        _, ny, nx = self.hi.shape
        return (lvl * ny + i0) * nx + j0, big

    def max_over(self, xlo, xhi, ylo, yhi):
        """Upper bound of the terrain height over the boxes ``[xlo, xhi] x [ylo, yhi]`` (any batch).

        Sound: every bilinear height at a point of a box is at most this. One table lookup
        per box: the block of level ``ceil(log2(nodes))`` starting at the box's first node.
        """
        k, big = self._index(xlo, xhi, ylo, yhi)
        return where(big, self.zmax, self.hi.reshape(-1)[k])

    def min_over(self, xlo, xhi, ylo, yhi):
        """Lower bound of the terrain height over the boxes (as `max_over`)."""
        k, big = self._index(xlo, xhi, ylo, yhi)
        return where(big, self.zmin, self.lo.reshape(-1)[k])

    def max_min_over(self, xlo, xhi, ylo, yhi):
        """``(max_over(...), min_over(...))`` from one index computation."""
        k, big = self._index(xlo, xhi, ylo, yhi)
        return (where(big, self.zmax, self.hi.reshape(-1)[k]),
                where(big, self.zmin, self.lo.reshape(-1)[k]))


def polyline_clearance(traj, terrain, bound: TerrainBound, *, max_cross: int = 8):
    """Lowest height above the bilinear terrain along the straight segments of ``traj`` [S, 3].

    Exact (up to float32) for every segment crossing at most `max_cross` grid lines per axis
    (static): each segment is cut where it crosses a grid line; on each piece the clearance
    is a quadratic in the segment parameter, fitted through the piece's ends and middle and
    minimised at an end or its vertex (the same construction as the host route check). A
    longer segment gets the sound lower bound ``min z - max_over(its box)``. Returns the
    lowest clearance per segment, [S-1].
    """
    a, b = traj[:-1], traj[1:]
    ny, nx = terrain.z.shape
    org = jnp.stack([terrain.x0, terrain.y0])
    cell = jnp.stack([terrain.dx, terrain.dy])
    fa = (a[:, :2] - org) / cell
    fb = (b[:, :2] - org) / cell
    df = fb - fa
    k = jnp.arange(max_cross + 1, dtype=fa.dtype)
    cuts, over = [], jnp.zeros(a.shape[0], bool)
    for axis, n in ((0, nx), (1, ny)):
        lo = jnp.minimum(fa[:, axis], fb[:, axis])
        hi = jnp.maximum(fa[:, axis], fb[:, axis])
        first = jnp.floor(clip(lo, 0.0, n - 1.0))
        lines = first[:, None] + k[None, :]
        ok = (lines > lo[:, None]) & (lines < hi[:, None]) & (lines <= n - 1)
        d = df[:, axis][:, None]
        t = (lines - fa[:, axis][:, None]) / where(ok, d, 1.0)
        cuts.append(where(ok, t, 1.0))
        first_in = jnp.maximum(jnp.floor(lo) + 1.0, 0.0)
        last_in = jnp.minimum(jnp.ceil(hi) - 1.0, n - 1.0)
        over = over | (last_in - first_in + 1.0 > max_cross)
    ones = jnp.ones((a.shape[0], 1), fa.dtype)
    ts = jnp.sort(jnp.concatenate([0.0 * ones] + cuts + [ones], axis=1), axis=1)
    ta, tb = ts[:, :-1], ts[:, 1:]
    tm = 0.5 * (ta + tb)

    def clear(t):
        p = a[:, None, :] + t[..., None] * (b - a)[:, None, :]
        return p[..., 2] - terrain.height(p)

    c0, cm, c1 = clear(ta), clear(tm), clear(tb)
    qa = 2.0 * (c0 + c1 - 2.0 * cm)
    qb = c1 - c0 - qa
    u = where(qa > 0, -qb / where(qa > 0, 2.0 * qa, 1.0), 0.0)
    inside = (u > 0) & (u < 1)
    cv = where(inside, c0 + qb * u + qa * u * u, jnp.inf)
    exact = jnp.min(jnp.minimum(jnp.minimum(c0, c1), cv), axis=1)
    box = bound.max_over(jnp.minimum(a[:, 0], b[:, 0]), jnp.maximum(a[:, 0], b[:, 0]),
                         jnp.minimum(a[:, 1], b[:, 1]), jnp.maximum(a[:, 1], b[:, 1]))
    safe = jnp.minimum(a[:, 2], b[:, 2]) - box
    return where(over, safe, exact)
