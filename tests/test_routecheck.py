"""The pipeline's exact route checks (`fdsjax._routecheck`) against independent references.

Clearance: scipy's bilinear `RegularGridInterpolator` sampled densely along the polyline, and
the verifier's own code (`_verify.min_clearance`, written separately). Turn: the interior
angle of the control polygon from float64 arccos.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.interpolate import RegularGridInterpolator

from fdsjax._routecheck import route_clearance, route_clearances, route_turn_deg
from fdsjax._verify import TerrainGrid, max_turn_deg, min_clearance


class _Grid:
    def __init__(self, z, x0, y0, dx, dy):
        self.z, self.x0, self.y0, self.dx, self.dy = z, x0, y0, dx, dy


@pytest.mark.parametrize("seed", range(8))
def test_route_clearance_is_exact(seed):
    rng = np.random.default_rng(seed)
    ny, nx = rng.integers(2, 9, 2)
    x0, y0, dx, dy = rng.uniform(-3, 3), rng.uniform(-3, 3), rng.uniform(0.3, 2), rng.uniform(0.3, 2)
    z = rng.uniform(0, 3, (ny, nx))
    xs, ys = x0 + np.arange(nx) * dx, y0 + np.arange(ny) * dy
    rgi = RegularGridInterpolator((ys, xs), z)
    # A polyline that also leaves the grid (the terrain is clamped at its edges there).
    pts = np.column_stack([
        rng.uniform(xs[0] - 2, xs[-1] + 2, 6),
        rng.uniform(ys[0] - 2, ys[-1] + 2, 6),
        rng.uniform(-1, 4, 6),
    ])
    t = np.linspace(0, 1, 50001)[:, None, None]
    q = (pts[:-1][None] + t * (pts[1:] - pts[:-1])[None]).reshape(-1, 3)
    qq = np.column_stack([np.clip(q[:, 1], ys[0], ys[-1]), np.clip(q[:, 0], xs[0], xs[-1])])
    dense = float(np.min(q[:, 2] - rgi(qq)))
    value = route_clearance(pts, _Grid(z, x0, y0, dx, dy))
    assert value <= dense + 1e-12
    assert dense - value < 5e-3  # dense sampling misses the exact minimum by O(slope * step)
    ref, _ = min_clearance(pts, TerrainGrid(z, x0, y0, dx, dy))
    assert value == pytest.approx(ref, abs=1e-10)
    # The batched form: each route of a batch on its own.
    batch = np.stack([pts, pts[::-1] + [0, 0, 0.5], pts * [1, 1, 0.5]]).reshape(3, 1, 6, 3)
    got = route_clearances(batch, _Grid(z, x0, y0, dx, dy))
    assert got.shape == (3, 1)
    for k in range(3):
        assert got[k, 0] == pytest.approx(min_clearance(batch[k, 0], TerrainGrid(z, x0, y0, dx, dy))[0], abs=1e-10)


def test_route_clearance_of_a_segment_along_a_grid_line_and_a_point_segment():
    z = np.array([[0.0, 2.0], [4.0, 6.0]])
    g = _Grid(z, 0.0, 0.0, 1.0, 1.0)
    # Along y = 0 from x = 0 to 1: terrain 0 -> 2, route at z = 3: lowest clearance 1 at x = 1.
    assert route_clearance([[0, 0, 3.0], [1, 0, 3.0]], g) == pytest.approx(1.0)
    # A zero-length segment: the clearance at that point (centre: height 3).
    assert route_clearance([[0.5, 0.5, 5.0], [0.5, 0.5, 5.0]], g) == pytest.approx(2.0)


@pytest.mark.parametrize("seed", range(3))
def test_route_turn_deg(seed):
    rng = np.random.default_rng(seed)
    c = rng.normal(size=(7, 3))
    u, w = c[:-2] - c[1:-1], c[2:] - c[1:-1]
    cos = np.sum(u * w, 1) / np.linalg.norm(u, axis=1) / np.linalg.norm(w, axis=1)
    ref = float(np.max(180.0 - np.degrees(np.arccos(np.clip(cos, -1, 1)))))
    assert route_turn_deg(c) == pytest.approx(ref, abs=1e-9)
    assert route_turn_deg(c) == pytest.approx(max_turn_deg(c), abs=1e-9)
    assert route_turn_deg([[0, 0, 0], [1, 0, 0], [1, 0, 0], [2, 0, 0]]) == 0.0


def _band_alone(p, g, min_clearance, max_agl):
    """One route's band the way it was computed before batching: each route alone, segments
    of that route only, one `_segment_minima` call per quantity (no chunks)."""
    from fdsjax._routecheck import _segment_minima

    grid = (g.z, g.x0, g.y0, g.dx, g.dy)
    low = _segment_minima(p[:-1], p[1:], *grid)
    flip = np.array([1.0, 1.0, -1.0])
    high = -_segment_minima(p[:-1] * flip, p[1:] * flip, -g.z, g.x0, g.y0, g.dx, g.dy)
    ends = p[[0, -1]]
    e = _segment_minima(ends, ends, *grid)
    need, top = np.full(len(low), min_clearance), np.full(len(low), max_agl)
    need[0] = min(need[0], e[0])
    need[-1] = min(need[-1], e[1])
    top[0], top[-1] = max(top[0], e[0]), max(top[-1], e[1])
    k = int(np.argmax(need - low))
    h = int(np.argmax(high - top)) if np.isfinite(max_agl) else int(np.argmax(high))
    return (low[k], need[k], high[h], top[h])


@pytest.mark.parametrize("max_agl", [1.5, np.inf])
def test_batched_bands_and_turns_equal_each_route_alone(monkeypatch, max_agl):
    import fdsjax._routecheck as rc

    rng = np.random.default_rng(7)
    z = rng.uniform(0, 3, (7, 9))
    g = _Grid(z, -1.0, 0.5, 0.7, 0.9)
    routes = np.column_stack([rng.uniform(-2, 7, 3 * 4 * 9), rng.uniform(-1, 7, 3 * 4 * 9),
                              rng.uniform(0.5, 4, 3 * 4 * 9)]).reshape(3, 4, 9, 3)
    routes[0, 0, 1] = routes[0, 0, 0]  # a zero-length first segment
    monkeypatch.setattr(rc, "_CHUNK", 5)  # chunk boundaries inside routes
    got = rc.route_bands(routes, g, 0.5, max_agl)
    turns = rc.route_turns_deg(routes)
    assert got["clearance"].shape == (3, 4) and turns.shape == (3, 4)
    for i in range(3):
        for j in range(4):
            ref = _band_alone(routes[i, j], g, 0.5, max_agl)
            assert (got["clearance"][i, j], got["clearance_limit"][i, j], got["agl"][i, j],
                    got["agl_limit"][i, j]) == ref  # bit for bit
            legs = np.diff(routes[i, j], axis=0)
            ref_turn = np.degrees(np.arctan2(np.linalg.norm(np.cross(legs[:-1], legs[1:]), axis=-1),
                                             np.sum(legs[:-1] * legs[1:], axis=-1))).max()
            assert turns[i, j] == ref_turn
            assert rc.route_turn_deg(routes[i, j]) == ref_turn
            single = rc.route_band(routes[i, j], g, 0.5, max_agl)
            assert tuple(single.values()) == ref
    # The clearance itself agrees with the verifier's own code.
    clear = rc.route_clearances(routes, g)
    for i, j in [(0, 0), (2, 3)]:
        assert clear[i, j] == pytest.approx(min_clearance(routes[i, j], TerrainGrid(z, -1.0, 0.5, 0.7, 0.9))[0], abs=1e-10)
    assert rc.route_turns_deg(routes[..., :2, :]).tolist() == np.zeros((3, 4)).tolist()


@pytest.mark.parametrize("max_agl", [0.9, np.inf])
def test_route_bands_prune_segments_and_stay_exact(monkeypatch, max_agl):
    """Smooth, densely sampled routes (as planned ones are): most segments are bounded away
    from the worst and never computed exactly, and the values still equal each route alone."""
    import fdsjax._routecheck as rc

    rng = np.random.default_rng(3)
    z = np.cumsum(np.cumsum(rng.normal(0, 0.05, (30, 40)), 0), 1)
    z -= z.min()
    g = _Grid(z, 0.0, 0.0, 1.0, 1.0)
    t = np.linspace(0, 1, 120)[:, None]
    routes = []
    for k in range(6):
        a, b = rng.uniform([1, 1], [38, 28]), rng.uniform([1, 1], [38, 28])
        xy = a + t * (b - a) + np.sin(3 * np.pi * t) * rng.normal(0, 1, 2)
        h = np.clip(z.max() * 0.6 + 0.5 * np.sin(5 * t[:, 0] + k), 0, None)
        routes.append(np.column_stack([xy, h]))
    routes = np.stack(routes)
    seen = {}
    real = rc._minima

    def counting(a, b, *grid):
        seen[len(seen)] = len(a)
        return real(a, b, *grid)

    monkeypatch.setattr(rc, "_minima", counting)
    got = rc.route_bands(routes, g, 0.5, max_agl)
    # The 6 x 120 sample points (their clearances bound the segments and give the end
    # segments' limits), then the candidate segments of the clearance and of the height above
    # ground: far fewer than the 6 x 119 segments each.
    assert seen[0] == 6 * 120 and seen[1] + seen[2] < 6 * 119
    for k in range(6):
        ref = _band_alone(routes[k], g, 0.5, max_agl)
        assert (got["clearance"][k], got["clearance_limit"][k], got["agl"][k],
                got["agl_limit"][k]) == ref


def test_route_bands_with_a_nan_height_match_the_unpruned_computation():
    import fdsjax._routecheck as rc

    z = np.random.default_rng(0).uniform(0, 3, (7, 9))
    g = _Grid(z, 0.0, 0.0, 1.0, 1.0)
    r = np.column_stack([np.linspace(1, 6, 40), np.linspace(1, 5, 40), np.full(40, 4.0)])
    r[10, 2] = np.nan
    got = rc.route_bands(np.stack([r, np.nan_to_num(r, nan=4.0)]), g, 0.5, 1.5)
    for k, route in enumerate([r, np.nan_to_num(r, nan=4.0)]):
        np.testing.assert_array_equal(
            [got["clearance"][k], got["clearance_limit"][k], got["agl"][k], got["agl_limit"][k]],
            _band_alone(route, g, 0.5, 1.5))
    assert np.isnan(got["clearance"][0]) and np.isfinite(got["clearance"][1])


def test_check_pairs_calls_a_route_with_nan_infeasible():
    """Straight routes high above a flat terrain pass; the same routes with one NaN height
    (which every limit comparison would let through) do not."""
    import tomllib

    import jax.numpy as jnp
    from test_cli import TINY

    from fdsjax import Scenario
    from fdsjax._pairs import PairsSolution, check_pairs

    s = Scenario.from_dict(tomllib.loads(TINY.format(range0=500)))
    u, t = s.starts(), s.target_positions()
    f = np.linspace(0, 1, 20)[:, None]
    traj = np.stack([[u[i] + f * (t[j] - u[i]) for j in range(2)] for i in range(2)])
    traj[..., 1:-1, 2] = 8.0  # above the terrain and below every ceiling
    ctrl = traj[:, :, ::4]
    nan = traj.copy()
    nan[1, 0, 5, 2] = np.nan
    z = np.zeros((2, 2))
    out = []
    for tr in (traj, nan):
        sol = PairsSolution(genes=z, key_points=z, control_points=jnp.asarray(ctrl),
                            trajectory=jnp.asarray(tr), length=z, time_h=z, fitness=z,
                            feasible=np.zeros((2, 2), bool), report=None, history=z, rung=z)
        out.append(np.asarray(check_pairs(s, sol).feasible))
    assert out[0][1, 0]  # the finite route passes every check, so the NaN is what fails
    assert not out[1][1, 0]
    np.testing.assert_array_equal(np.delete(out[0].ravel(), 2), np.delete(out[1].ravel(), 2))


def test_segment_bounds_are_the_extrema_of_the_nodes_under_each_segment():
    """`_segment_bounds` (rectangle minima/maxima of the gathered window nodes) against a
    loop over every segment's node rectangle, on random segments (some outside the grid,
    some of zero length, some too wide for the window)."""
    from fdsjax._routecheck import _WINDOW, _segment_bounds

    rng = np.random.default_rng(3)
    z = rng.normal(size=(23, 31))
    x0, y0, dx, dy = 3.0, -2.0, 0.5, 0.7
    n = 3000
    a = np.c_[rng.uniform(-2, 20, n), rng.uniform(-5, 16, n), rng.normal(size=n)]
    b = a + np.c_[rng.normal(0, 1.2, (n, 2)), rng.normal(size=n)]
    b[::9] = a[::9]
    hmin, hmax = _segment_bounds(a, b, z, x0, y0, dx, dy)
    ny, nx = z.shape
    fa = (a[:, :2] - [x0, y0]) / [dx, dy]
    fb = (b[:, :2] - [x0, y0]) / [dx, dy]
    size = np.array([nx - 1.0, ny - 1.0])
    want_min, want_max = np.full(n, -np.inf), np.full(n, np.inf)
    for k in range(n):
        lo = np.clip(np.floor(np.minimum(fa[k], fb[k])), 0, size).astype(int)
        hi = np.clip(np.ceil(np.maximum(fa[k], fb[k])), 0, size).astype(int)
        if np.all(hi - lo < _WINDOW):
            block = z[lo[1]:hi[1] + 1, lo[0]:hi[0] + 1]
            want_min[k], want_max[k] = block.min(), block.max()
    assert 0.3 < np.mean(np.isfinite(want_min)) < 1
    np.testing.assert_array_equal(hmin, want_min)
    np.testing.assert_array_equal(hmax, want_max)
