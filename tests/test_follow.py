"""Terrain following in a narrow AGL band (`fdsjax._follow`), against independent references:
the fitted route's polyline densely sampled on a float64 numpy bilinear terrain of the raster's
own grid, its curve against scipy's B-spline, its turns by a numpy formula. Host only (no
JAX compile): a fraction of a CPU second per test."""

from __future__ import annotations

import jax
import numpy as np
import pytest
from scipy.interpolate import BSpline

from fdsjax import Scenario
from fdsjax._follow import _subdivide, band_mode, follow_route

CELL = 50.0  # m
N = 240  # 12 km square


def _tif(path, z):
    import rasterio
    from rasterio.transform import Affine

    with rasterio.open(path, "w", driver="GTiff", width=N, height=N, count=1, dtype="float32",
                       transform=Affine(CELL, 0.0, 0.0, 0.0, -CELL, N * CELL)) as f:
        f.write(z.astype(np.float32), 1)
    return path


def _ridges(x, y):
    """Ground in m: ridges across x (60 m, every 900 m) on a slope along y."""
    return 500.0 + 60.0 * np.sin(2 * np.pi * x / 900.0) + 0.02 * y


def _scenario(tmp_path, ground, *, band=(0.03, 0.12), max_turn=60.0):
    xc = (np.arange(N) + 0.5) * CELL
    yc = (N * CELL - (np.arange(N) + 0.5) * CELL)  # row 0 is the north edge
    z = ground(xc[None, :], yc[:, None])
    tif = _tif(tmp_path / "ground.tif", z)
    d = {
        "unit": "km",
        "terrain": {"source": str(tif)},
        "airspace": {"min_clearance": band[0], "max_agl": band[1]},
        "uav": [{"xy": [1.0, 3.0], "agl": 0.06, "max_range": 100, "speed": [20, 40],
                 "max_time": 5, "payload": 1}],
        "target": [{"xy": [11.0, 8.0], "agl": 0.06}],
        # refine_factor 1: band mode judged on the coarse route's 8 control points
        "planner": {"key_points": 5, "max_turn_deg": max_turn, "refine_factor": 1},
    }
    return Scenario.from_dict(d)


def _bilinear(scenario, xy):
    """Independent bilinear interpolation (float64) of the terrain grid at ``xy`` [n, 2] in
    the scenario's frame: pixel centres are nodes, clamped outside."""
    t = scenario.terrain
    z = np.asarray(t.z, np.float64)
    fx = np.clip((xy[:, 0] - float(t.x0)) / float(t.dx), 0, z.shape[1] - 1)
    fy = np.clip((xy[:, 1] - float(t.y0)) / float(t.dy), 0, z.shape[0] - 1)
    j = np.minimum(np.floor(fx).astype(int), z.shape[1] - 2)
    i = np.minimum(np.floor(fy).astype(int), z.shape[0] - 2)
    u, v = fx - j, fy - i
    return ((1 - u) * (1 - v) * z[i, j] + u * (1 - v) * z[i, j + 1]
            + (1 - u) * v * z[i + 1, j] + u * v * z[i + 1, j + 1])


def _dense(traj, per=40):
    a, b = traj[:-1], traj[1:]
    t = np.linspace(0, 1, per)[None, :, None]
    return (a[:, None] + t * (b - a)[:, None]).reshape(-1, 3)


def _turns_deg(ctrl):
    legs = np.diff(ctrl, axis=0)
    out = []
    for u, w in zip(legs[:-1], legs[1:]):
        c = np.clip(u @ w / (np.linalg.norm(u) * np.linalg.norm(w)), -1, 1)
        out.append(np.degrees(np.arccos(c)))
    return np.array(out)


def _curve(ctrl, u):
    c = len(ctrl)
    knots = np.concatenate([np.zeros(4), np.arange(1, c - 3) / (c - 3), np.ones(4)])
    return BSpline(knots, ctrl, 3)(u)


def _coarse(scenario):
    """A bent horizontal route at a constant height of 60 m above the start (K = 5)."""
    s = scenario
    u0, t0 = np.asarray(s.uavs[0].start), np.asarray(s.targets[0].position)
    mid = lambda f, dy: [u0[0] + f * (t0[0] - u0[0]), u0[1] + f * (t0[1] - u0[1]) + dy]
    xy = np.array([u0[:2], mid(0.1, 0.0), mid(0.25, 1.0), mid(0.45, 1.5), mid(0.6, 1.0),
                   mid(0.75, 0.5), mid(0.9, 0.0), t0[:2]])
    z = np.full(len(xy), u0[2])
    z[-1] = t0[2]
    return np.column_stack([xy, z])


def test_a_followed_route_keeps_the_band_between_samples_and_its_curve(tmp_path):
    s = _scenario(tmp_path, _ridges)
    assert band_mode(s)
    ctrl = _coarse(s)
    air = s.airspace
    # The coarse route at constant height leaves the band (reference: the dense polyline).
    u = np.linspace(0, 1, 2000)
    flat = _curve(ctrl, u)
    agl0 = flat[:, 2] - _bilinear(s, flat[:, :2])
    assert agl0.min() < air.min_clearance or agl0.max() > air.max_agl
    r = follow_route(ctrl, s, factor=30, n_samples=600)
    assert r["ok"], r["status"]
    traj, fine = r["trajectory"], r["control_points"]
    assert fine.shape == (5 * 30 + 3, 3) and traj.shape == (600, 3)
    np.testing.assert_array_equal(traj[0], ctrl[0])
    np.testing.assert_array_equal(traj[-1], ctrl[-1])
    # Between samples (dense on every straight segment): inside the band, end segments
    # exempt down/up to their endpoint's own height above ground.
    p = _dense(traj[1:-1])
    agl = p[:, 2] - _bilinear(s, p[:, :2])
    assert agl.min() >= air.min_clearance - 1e-9
    assert agl.max() <= air.max_agl + 1e-9
    # The horizontal curve is the coarse route's (scipy's B-spline of both polygons).
    np.testing.assert_allclose(_curve(fine, u)[:, :2], flat[:, :2], atol=1e-9)
    # The samples lie on the fitted curve, evenly spaced in horizontal arc length.
    dense = _curve(fine, np.linspace(0, 1, 40000))
    gap = np.min(np.linalg.norm(traj[:, None, :] - dense[None, ::8, :], axis=-1), axis=1)
    assert gap.max() < 5e-3
    step = np.hypot(*np.diff(traj[:, :2], axis=0).T)
    assert step.max() < 1.2 * step.mean()
    # The turn rule at every vertex of the fitted control polygon.
    assert _turns_deg(fine).max() <= s.planner.max_turn_deg


def test_a_followed_pair_s_report_describes_its_followed_route(tmp_path):
    """`follow_pairs` replaces a pair's route; its `report` (Plan.pairs.report) described
    the search's route that failed the band. After following: length, clearance and turn of
    the followed route (dense float64 numpy sampling of the raster's own grid, scipy-free
    turns by hand), inside the band, feasible; the search's scores +inf (never scored)."""
    import equinox as eqx
    import jax.numpy as jnp

    from fdsjax._follow import follow_pairs
    from fdsjax._path_cost import PathReport

    class Pairs(eqx.Module):  # the fields follow_pairs reads and writes
        control_points: object
        trajectory: object
        length: object
        time_h: object
        fitness: object
        report: object

    s = _scenario(tmp_path, _ridges)
    ctrl = _coarse(s)
    traj = _curve(ctrl, np.linspace(0, 1, 200))
    one = lambda v, d=jnp.float32: jnp.full((1, 1), v, d)
    stale = PathReport(length=one(1.0), fitness=one(2.0), range_cost=one(3.0), threat=one(0.0),
                       min_clearance=one(-0.5), clearance_bound=one(-0.5), radar_intrusion=one(False, bool),
                       nofly_intrusion=one(False, bool), max_turn_deg=one(99.0),
                       above_ceiling=one(False, bool), above_agl=one(True, bool),
                       feasible=one(False, bool))
    pairs = Pairs(jnp.asarray(ctrl[None, None], jnp.float32), jnp.asarray(traj[None, None], jnp.float32),
                  one(1.0), one(0.1), one(2.0), stale)
    out, info = follow_pairs(s, pairs, np.ones((1, 1), bool))
    assert info["followed"][0, 0]
    rep = jax.tree_util.tree_map(lambda a: np.asarray(a)[0, 0], out.report)
    tr = np.asarray(out.trajectory, np.float64)[0, 0]
    assert float(rep.length) == pytest.approx(np.linalg.norm(np.diff(tr, axis=0), axis=1).sum(), rel=1e-5)
    dense = _dense(tr, per=60)
    agl = dense[:, 2] - _bilinear(s, dense[:, :2])
    assert float(rep.min_clearance) <= agl.min() + 1e-6
    assert float(rep.min_clearance) >= agl.min() - 1e-3
    assert float(rep.clearance_bound) == float(rep.min_clearance)
    assert float(rep.max_turn_deg) == pytest.approx(
        _turns_deg(np.asarray(out.control_points, np.float64)[0, 0]).max(), abs=1e-3)
    assert not rep.above_agl and not rep.radar_intrusion and not rep.nofly_intrusion
    assert bool(rep.feasible)
    assert np.isinf([rep.fitness, rep.range_cost, rep.threat]).all()


def test_a_cliff_the_turn_rule_cannot_climb_is_no_fit(tmp_path):
    # A 400 m cliff at x = 6 km across the whole map: with a 3 degree turn limit the
    # route cannot climb it inside a 90 m band (the slope must change by ~ 1 within a
    # few hundred metres), so the LP has no solution.
    cliff = lambda x, y: 500.0 + 400.0 / (1.0 + np.exp(-(x - 6000.0) / 20.0)) + 0 * y
    s = _scenario(tmp_path, cliff, max_turn=3.0)
    r = follow_route(_coarse(s), s, factor=30, n_samples=600)
    assert not r["ok"] and r["status"]


def test_a_wide_band_is_not_band_mode(tmp_path):
    assert not band_mode(_scenario(tmp_path, _ridges, band=(0.03, 1.0)))


def test_band_mode_where_routes_leave_the_band_and_no_assignment_is_left(tmp_path):
    """Round 12 (var-ridge-valley): the straight lines fit the band (flat ground here: no
    spread, both ends inside it), so the scenario alone is not band mode; the checked pairs
    make it band mode only when the feasible ones admit no complete assignment and a failing
    route leaves the band (a middle sample 0.45 km above flat ground under a 0.3 km top, or
    0.02 km above it over a 0.05 km floor; the endpoints' segments are exempt as in the
    checks). Flat ground: every height above it is z - 0.5 by hand."""
    from types import SimpleNamespace

    s = _scenario(tmp_path, lambda x, y: 500.0 + 0.0 * x * y, band=(0.05, 0.3))
    assert not band_mode(s)
    x = np.linspace(1.0, 11.0, 5)
    y = np.linspace(3.0, 8.0, 5)

    def pairs(mid_agl, feasible):
        z = np.full(5, 0.5 + 0.06)
        z[2] = 0.5 + mid_agl
        traj = np.stack([x, y, z], axis=-1)[None, None]
        return SimpleNamespace(trajectory=traj, feasible=np.array([[feasible]]))

    todo = np.array([[True]])
    for mid, feasible, want in ((0.1, False, False), (0.45, False, True), (0.02, False, True),
                                (0.45, True, False)):
        assert band_mode(s, pairs(mid, feasible), todo) is want, (mid, feasible)
    assert not band_mode(s, pairs(0.45, False), np.array([[False]]))
    # A pair not searched (a candidate search) is open: the candidate repair's, not the band's.
    p = pairs(0.45, False)
    assert band_mode(s, SimpleNamespace(**vars(p), searched=np.array([[True]])), todo)
    two = SimpleNamespace(trajectory=np.concatenate([p.trajectory] * 2, axis=1),
                          feasible=np.array([[False, False]]), searched=np.array([[True, False]]))
    assert not band_mode(s, two, np.array([[True, False]]))


def test_subdivided_polyline_is_the_same_geometry():
    rng = np.random.default_rng(0)
    traj = np.cumsum(rng.normal(size=(12, 3)), axis=0)
    out = _subdivide(traj, 50)
    assert out.shape == (50, 3)
    # Every original sample, in order; every inserted point on its segment (brute force).
    idx = [int(np.argmin(np.linalg.norm(out - q, axis=1))) for q in traj]
    assert idx == sorted(idx) and len(set(idx)) == len(idx)
    np.testing.assert_array_equal(out[idx], traj)
    length = lambda p: np.linalg.norm(np.diff(p, axis=0), axis=1).sum()
    assert length(out) == pytest.approx(length(traj), rel=1e-12)


def test_the_polish_s_agl_bound_between_samples_is_sound():
    """`_polish._agl_segments` (the polish's AGL top between samples, range tables) is at
    least the true violation of every interior segment: brute force on a dense float64
    sampling of each segment over the numpy bilinear terrain."""
    import jax.numpy as jnp

    from fdsjax._bound import TerrainBound
    from fdsjax._polish import _agl_segments
    from fdsjax._terrain import Terrain

    rng = np.random.default_rng(1)
    z = rng.uniform(0.0, 0.3, (40, 50))
    t = Terrain.from_array(z, x0=0.0, y0=0.0, dx=0.1, dy=0.1)
    bound = TerrainBound.from_terrain(t)
    traj = np.column_stack([np.linspace(0.2, 4.7, 30) + rng.normal(0, 0.05, 30),
                            2.0 + np.sin(np.linspace(0, 6, 30)) * 1.5,
                            rng.uniform(0.1, 0.6, 30)])
    max_agl, D = 0.25, 1.0
    v = np.asarray(_agl_segments(jnp.asarray(traj, jnp.float32), bound,
                                 jnp.float32(max_agl), 0.0, D), np.float64)

    class _S:  # the reference interpolation's view of the grid
        terrain = t

    p = _dense(traj[1:-1], per=400)  # interior segments only, as the bound
    agl = p[:, 2] - _bilinear(_S, p[:, :2])
    true = np.maximum(agl.reshape(len(traj) - 3, -1).max(axis=1) - max_agl, 0.0)
    assert np.all(v >= true - 1e-5), (v - true).min()
    assert (true > 0).any()  # some segments do break the top: the bound is tested there


def test_a_band_scenario_plans_feasible_through_the_cli_and_verify_agrees(tmp_path, capsys):
    """End to end, tiny shapes (2 UAVs, 1 key point, 16 samples, one generation, no polish):
    over ridges a coarse route cannot follow in a 90 m band, the CLI plans FEASIBLE by terrain
    following, the document passes the contract and `fdsjax verify` (independent numpy)
    finds nothing."""
    import json

    from fdsjax._contract import check_plan_document
    from fdsjax.cli import main

    n, cell = 60, 100.0  # 6 km square, ridges of 40 m every 600 m across x
    xc = (np.arange(n) + 0.5) * cell
    z = np.repeat((400.0 + 40.0 * np.sin(2 * np.pi * xc / 600.0))[None, :], n, axis=0)
    import rasterio
    from rasterio.transform import Affine

    tif = tmp_path / "ridges.tif"
    with rasterio.open(tif, "w", driver="GTiff", width=n, height=n, count=1, dtype="float32",
                       transform=Affine(cell, 0.0, 0.0, 0.0, -cell, n * cell)) as f:
        f.write(z.astype(np.float32), 1)
    uav = lambda xy: (f'[[uav]]\nxy = {xy}\nagl = 0.06\nmax_range = 100\nspeed = [20, 40]\n'
                      'max_time = 5\npayload = 1\n')
    cfg = tmp_path / "band.toml"
    cfg.write_text('name = "band"\nunit = "km"\n[terrain]\nsource = "ridges.tif"\n'
                   '[airspace]\nmin_clearance = 0.03\nmax_agl = 0.12\n'
                   '[planner]\npopulation = 10\ngenerations = 1\nkey_points = 1\nsamples = 16\n'
                   'groups = 5\npolish = 0\ngradient_polish = false\n'
                   + uav([0.5, 2.0]) + uav([0.5, 4.0])
                   + '[[target]]\nxy = [5.5, 2.5]\nagl = 0.06\n[[target]]\nxy = [5.5, 4.5]\n'
                     'agl = 0.06\n')
    out = tmp_path / "out"
    rc = main(["run", str(cfg), "--out", str(out), "--no-figures", "--quiet"])
    cap = capsys.readouterr()
    assert rc == 0, (cap.out, cap.err)
    doc = json.loads((out / "plan.json").read_text())
    assert check_plan_document(doc) == [] and doc["feasible"]
    assert doc["refinement"]["terrain_following"]
    assert len(doc["routes"][0]["trajectory"]) > 16
    # A followed pair's search fitness scored the route before its heights were fitted: null.
    followed = doc["refinement"]["routes_refined"]
    assert any(followed)
    for r, f in zip(doc["routes"], followed):
        got = doc["pairs"]["fitness"][r["uav"]][r["target"]]
        assert (got is None) if f else (got is not None)
    assert main(["verify", str(out)]) == 0, capsys.readouterr()


def _radar_scenario(tmp_path, radars, nofly=()):
    """`_scenario`'s ridges (500 m + 60 m every 900 m, rising 0.02 m/m north) with threats
    given as (x, y, agl of the centre above the ground there, radius) and (x, y, r, top)."""
    s = _scenario(tmp_path, _ridges)
    d = s.to_dict()
    d["terrain"] = {"source": str(tmp_path / "ground.tif")}
    d["radar"] = [{"xy": [x, y], "agl": a, "radius": r} for x, y, a, r in radars]
    d["nofly"] = [{"xy": [x, y], "radius": r, "height": h} for x, y, r, h in nofly]
    return Scenario.from_dict(d)


def test_band_columns_cover_every_point_of_the_band_a_threat_reaches(tmp_path):
    """Round 13 (var-band100-steep seed 4, geo-band seed 10: INFEASIBLE on a radar): band
    mode's horizontal polish lays the terrain flat, so a radar dome kept as a ball can be
    flown over at the coarse route's height, and the followed route (in the band) then
    crosses it. `flat_problem` turns every threat into a column over its reach into the band.
    Reference: the band sampled every 1/4 cell (float64 bilinear terrain, 50 heights between
    min_clearance and max_agl) against the ball or the cylinder; each column's radius must hold
    every touching point (sound) and exceed the farthest by at most 2 cell diagonals."""
    from fdsjax._follow import band_columns, flat_problem
    from fdsjax._pairs import PairsProblem

    radars = [(4.0, 5.0, 0.0, 1.5),      # a dome on the ground: its whole radius in the band
              (8.0, 5.0, 0.9, 0.7),      # its bottom 0.2 km above the ground: out of reach
              (6.0, 9.0, 0.5, 0.6)]      # reaching down into the band over part of its disc
    nofly = [(3.0, 9.0, 0.8, 0.65), (9.0, 2.0, 0.8, 0.2)]  # a top above the ground, below it
    s = _radar_scenario(tmp_path, radars, nofly)
    lo_b, hi_b = s.airspace.min_clearance, s.airspace.max_agl
    cols = band_columns(s.terrain, s.threats(), lo_b, hi_b)
    assert np.asarray(cols.radar_radius).shape == (0,)
    got = np.asarray(cols.nofly_radius, np.float64)
    assert got.shape == (5,) and np.all(np.asarray(cols.nofly_height) > 100.0)
    diag = np.hypot(float(s.terrain.dx), float(s.terrain.dy))
    h = CELL / 1000 / 4
    hz = np.linspace(lo_b, hi_b, 50)
    want = []
    for c, r, top in [(n.center, n.radius, n.height) for n in s.nofly]:
        g = np.mgrid[-r:r:h, -r:r:h].reshape(2, -1).T
        g = g[np.hypot(g[:, 0], g[:, 1]) < r]
        ground = _bilinear(s, g + np.asarray(c))
        hit = ground + lo_b < top
        want.append(np.hypot(g[hit, 0], g[hit, 1]).max(initial=0.0))
    for rd in s.radars:
        c, r = np.asarray(rd.center), rd.radius
        g = np.mgrid[-r:r:h, -r:r:h].reshape(2, -1).T
        g = g[np.hypot(g[:, 0], g[:, 1]) < r]
        z = _bilinear(s, g + c[:2])[:, None] + hz[None]
        hit = np.any(np.sum(g * g, 1)[:, None] + (z - c[2]) ** 2 < r * r, axis=1)
        want.append(np.hypot(g[hit, 0], g[hit, 1]).max(initial=0.0))
    want = np.array(want)
    assert np.all(got >= want - 1e-9), (got, want)
    assert np.all(got <= np.where(want > 0, want + 2 * diag, 0.0) + 1e-9), (got, want)
    # The cases are what they say: the no-fly zone whose top cuts the ridges reaches into
    # the band, the low one does not; the dome its whole radius, the high ball nowhere, the
    # hanging ball part of its disc.
    assert want[0] > 0.5 and want[1] == 0.0 and want[2] > 1.45 and want[3] == 0.0
    assert 0.0 < want[4] < 0.55
    # flat_problem carries them: no ball left to fly over, the terrain far below.
    p = flat_problem(PairsProblem.from_scenario(s), columns=True)
    for t in (p.threats, p.search_threats):
        assert np.asarray(t.radar_radius).shape == (0,)
        np.testing.assert_allclose(np.asarray(t.nofly_radius), got, rtol=1e-6)
    assert float(np.max(p.terrain.z)) < float(np.min(s.terrain.z)) - 10.0


def test_the_followed_report_flags_each_limit_its_route_breaks(tmp_path):
    """`_followed_report` (the report of followed pairs) on six routes, each breaking one
    limit or none: a radar crossed, a no-fly zone crossed, above max_agl between the
    endpoints, under min_clearance between them, a control polygon turning 120 degrees.
    Reference: the polylines sampled densely on the float64 numpy bilinear terrain, the
    threats by distance, the turns by `_turns_deg`."""
    import jax.numpy as jnp

    from fdsjax._follow import _followed_report
    from fdsjax._path_cost import PathReport

    s = _radar_scenario(tmp_path, [(5.0, 6.5, 0.06, 0.8)], [(8.0, 6.0, 0.5, 2.0)])
    ground = lambda xy: _bilinear(s, xy)  # noqa: E731

    def route(a, b, agl_mid, n=120):
        xy = np.linspace(a, b, n)
        agl = np.full(n, 0.06)
        agl[n // 4:3 * n // 4] = agl_mid
        return np.column_stack([xy, ground(xy) + agl])

    trajs = [route((1.0, 3.0), (4.0, 3.5), 0.06),      # within every limit
             route((3.5, 6.5), (6.5, 6.5), 0.06),      # through the radar
             route((7.0, 6.0), (9.0, 6.0), 0.06),      # through the no-fly zone
             route((1.0, 8.0), (4.0, 8.0), 0.20),      # above max_agl 0.12
             route((1.0, 10.0), (4.0, 10.0), 0.01),    # under min_clearance 0.03
             route((9.0, 1.0), (11.0, 1.0), 0.06)]     # its polygon turns 120 degrees
    ctrl = [np.linspace(t[0], t[-1], 5) for t in trajs]
    ctrl[5] = np.array([trajs[5][0], [9.5, 1.0, 0.6], [10.0, 1.0, 0.6], [9.8, 1.3, 0.6],
                        trajs[5][-1]])
    traj = np.array(trajs)[None]
    cp = np.array(ctrl)[None]
    k = len(trajs)
    length = np.linalg.norm(np.diff(traj, axis=-2), axis=-1).sum(-1)
    f = lambda v, d=jnp.float32: jnp.full((1, k), v, d)  # noqa: E731
    stale = PathReport(length=f(1.0), fitness=f(2.0), range_cost=f(3.0), threat=f(0.0),
                       min_clearance=f(-0.5), clearance_bound=f(-0.5),
                       radar_intrusion=f(False, bool), nofly_intrusion=f(False, bool),
                       max_turn_deg=f(0.0), above_ceiling=f(False, bool),
                       above_agl=f(False, bool), feasible=f(True, bool))
    rep = _followed_report(s, stale, np.ones((1, k), bool), traj, cp, length,
                           jnp.asarray(traj, jnp.float32))
    rep = {n: np.asarray(getattr(rep, n))[0] for n in ("radar_intrusion", "nofly_intrusion",
                                                      "above_agl", "min_clearance",
                                                      "max_turn_deg", "feasible")}
    # The reference.
    dense = [_dense(t, per=30) for t in trajs]
    agl = [d[:, 2] - ground(d[:, :2]) for d in dense]
    mid = [a[len(a) // 4:3 * len(a) // 4] for a in agl]  # away from the exempt endpoints
    rc, rr = np.asarray(s.radars[0].center), s.radars[0].radius
    zc, zr, zh = np.asarray(s.nofly[0].center), s.nofly[0].radius, s.nofly[0].height
    radar = [np.linalg.norm(d - rc, axis=1).min() < rr for d in dense]
    nofly = [(np.linalg.norm(d[:, :2] - zc, axis=1)[d[:, 2] <= zh] < zr).any() for d in dense]
    high = [m.max() > 0.12 for m in mid]
    low = [m.min() < 0.03 for m in mid]
    turn = [_turns_deg(c).max() for c in ctrl]
    assert list(rep["radar_intrusion"]) == radar == [False, True, False, False, False, False]
    assert list(rep["nofly_intrusion"]) == nofly == [False, False, True, False, False, False]
    assert list(rep["above_agl"]) == high == [False, False, False, True, False, False]
    assert low == [False, False, False, False, True, False]
    np.testing.assert_allclose(rep["max_turn_deg"], turn, atol=1e-3)
    assert turn[5] > 100 and max(turn[:5]) < 1e-3
    for a, got in zip(agl, rep["min_clearance"]):
        assert a.min() - 1e-3 <= got <= a.min() + 1e-6
    assert list(rep["feasible"]) == [True] + [False] * 5
