"""A large raster is read only over the window the scenario needs (`_scenario._scenario_window`).

References: the raster itself read whole with rasterio (a window node's height is the band's
value at the pixel rasterio's own transform puts under it), the feasible domain of `_domain`
sampled at its box corners for every growth rung (every control point of every route the
search can fly must lie in the window), the range ellipse sampled on its boundary, and the
same scenario planned on the whole raster.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import rasterio
from rasterio.transform import Affine

from fdsjax import Scenario, ScenarioError
from fdsjax import _scenario
from fdsjax._terrain import Terrain


def _write(path, z, crs, tf):
    with rasterio.open(path, "w", driver="GTiff", width=z.shape[1], height=z.shape[0], count=1,
                       dtype="float32", crs=crs, transform=tf) as ds:
        ds.write(z.astype("float32"), 1)
    return str(path)


def _relief(ny, nx, step_m):
    y, x = np.mgrid[0:ny, 0:nx] * step_m
    return 400 + 150 * np.sin(x / 2100.0) * np.cos(y / 1700.0) + 30 * np.sin(x / 400 + y / 650)


@pytest.mark.parametrize("crs,tf", [
    ("EPSG:32633", Affine(30.0, 0, 400_000.0, 0, -30.0, 5_300_000.0)),     # north-up UTM
    ("EPSG:4326", Affine(1 / 1200, 0, 11.0, 0, 1 / 1200, -46.0)),          # south-up degrees
    ("EPSG:32633", Affine(-30.0, 0, 404_500.0, 0, -30.0, 5_300_000.0)),    # columns east-west
    ("EPSG:3857", Affine(30.0, 0, 1.0e6, 0, -30.0, 8.0e6)),                # off true scale
], ids=["utm", "4326-south-up", "flipped-x", "merc"])
def test_a_window_holds_the_whole_rasters_heights(tmp_path, crs, tf):
    z = np.random.default_rng(0).normal(500.0, 50.0, size=(90, 110))
    path = _write(tmp_path / "r.tif", z, crs, tf)
    full = Terrain.from_raster(path)
    xmin, xmax, ymin, ymax = full.extent
    box = (xmin + 0.3 * (xmax - xmin), xmin + 0.55 * (xmax - xmin),
           ymin + 0.2 * (ymax - ymin), ymin + 0.4 * (ymax - ymin))
    win = Terrain.from_raster(path, window=box)
    assert win.georef == full.georef  # the same local frame
    ex = win.extent
    assert ex[0] <= box[0] and ex[1] >= box[1] and ex[2] <= box[2] and ex[3] >= box[3]
    assert win.shape[0] * win.shape[1] < 0.15 * z.size
    # Every window node against the band at the pixel rasterio's transform puts there.
    X, Y = np.meshgrid(win.xs(), win.ys())
    XY = win.georef.local_to_crs_xy(np.stack([X, Y], -1))
    with rasterio.open(path) as src:
        band = src.read(1).astype(np.float64)
        r, c = rasterio.transform.rowcol(src.transform, XY[..., 0].ravel(), XY[..., 1].ravel(),
                                         op=np.floor)
    np.testing.assert_allclose(np.asarray(win.z).ravel(), band[np.asarray(r, int), np.asarray(c, int)] / 1000,
                               rtol=1e-6)


def _scenario_dict(path, *, ranges=(60.0, 60.0), planner=None):
    # 600 x 450 pixels of 30 m (18 x 13.5 km); the mission (3 km across) in the middle.
    uav = lambda xy, rng: {"crs_xy": xy, "agl": 0.1, "max_range": rng, "speed": [80, 150],  # noqa: E731
                           "max_time": 3, "payload": 1}
    return {
        "unit": "km", "min_separation": 0.2,
        "terrain": {"source": path},
        "airspace": {"min_clearance": 0.05},
        "uav": [uav([407_900.0, 5_291_400.0], ranges[0]), uav([408_500.0, 5_291_100.0], ranges[1])],
        "target": [{"crs_xy": [410_200.0, 5_293_600.0], "agl": 0.2},
                   {"crs_xy": [410_700.0, 5_293_000.0], "agl": 0.2}],
        "radar": [{"crs_xy": [409_500.0, 5_292_600.0], "agl": 0.0, "radius": 0.35}],
        "nofly": [{"crs_xy": [409_000.0, 5_293_200.0], "radius": 0.2, "height": 3.0}],
        **({"planner": planner} if planner else {}),
    }


@pytest.fixture
def windowed(monkeypatch):
    """Windows on for the tests' small rasters (the rule's threshold is for large ones)."""
    monkeypatch.setattr(_scenario, "WINDOW_MIN_CELLS", 0)
    monkeypatch.setattr(_scenario, "WINDOW_MAX_FRACTION", 1.0)


@pytest.fixture(scope="module")
def utm(tmp_path_factory):
    return _write(tmp_path_factory.mktemp("win") / "utm.tif", _relief(450, 600, 30.0),
                  "EPSG:32633", Affine(30.0, 0, 400_000.0, 0, -30.0, 5_300_000.0))


@pytest.mark.parametrize("ranges", [(60.0, 60.0), (4.4, 60.0)], ids=["wide", "tight-range"])
def test_the_window_holds_every_route_the_search_can_fly(utm, windowed, monkeypatch, ranges):
    import jax
    import jax.numpy as jnp

    from fdsjax._domain import control_points, genes_to_key_points, make_domain
    from fdsjax._pairs import GROWTH_LADDER

    # The rule's own reach, without the pads on top of it.
    monkeypatch.setattr(_scenario, "WINDOW_PAD", 0.0)
    monkeypatch.setattr(_scenario, "WINDOW_THREAT_PAD", 0.0)
    s = Scenario.from_dict(_scenario_dict(utm, ranges=ranges))
    full = Terrain.from_raster(utm)
    assert s.terrain.shape[0] * s.terrain.shape[1] < 0.5 * full.shape[0] * full.shape[1]
    assert any("read only the window" in w for w in s.warnings)
    xmin, xmax, ymin, ymax = s.terrain.extent
    p, K = s.planner, s.planner.key_points
    # Every corner of every key point's box (genes 0 or 1 per axis), for every growth rung.
    corners = np.array(list(itertools.product([0.0, 1.0], repeat=3)))
    genes = jnp.asarray(np.tile(corners, (1, K)).reshape(8, K * 3), jnp.float32)
    threats, f32 = s.threats(), jnp.float32

    @jax.jit
    def polygons(U, T, pa):
        dom = make_domain(U, T, pa=pa, aux_offset=jnp.asarray(p.aux_offset, f32),
                          ceiling=p.ceiling, min_clearance=0.05, n_key=K, threats=threats)
        return jax.vmap(lambda g: control_points(dom, genes_to_key_points(dom, g, s.terrain)))(genes)

    for u in s.uavs:
        for g in s.targets:
            U, T = np.asarray(u.start), np.asarray(g.position)
            for rung in [(1.0, 1.0, 1.0), *GROWTH_LADDER]:
                pts = np.asarray(polygons(jnp.asarray(U, f32), jnp.asarray(T, f32),
                                          jnp.asarray(np.multiply(p.pa, rung), f32)))
                pts = pts.reshape(-1, 3)[:, :2].astype(np.float64)
                # A route of horizontal length <= the range stays in the range's ellipse:
                # only those points need the real ground (the rule cuts the rest).
                d = np.hypot(*(pts - U[:2]).T) + np.hypot(*(pts - T[:2]).T)
                need = pts[d <= u.max_range]
                tol = 1e-5
                inside = ((need[:, 0] >= xmin - tol) & (need[:, 0] <= xmax + tol)
                          & (need[:, 1] >= ymin - tol) & (need[:, 1] <= ymax + tol))
                fx0, fx1, fy0, fy1 = full.extent
                off_raster = ((need[:, 0] < fx0) | (need[:, 0] > fx1)
                              | (need[:, 1] < fy0) | (need[:, 1] > fy1))
                assert np.all(inside | off_raster), (rung, need[~inside])
    if ranges[0] < 10:
        # The tight range cuts UAV 0's domain: its ellipse's boundary, sampled, bounds the box.
        U, T = np.asarray(s.uavs[0].start[:2]), np.asarray(s.targets[0].position[:2])
        a, c = 0.5 * ranges[0], 0.5 * np.hypot(*(T - U))
        th = np.linspace(0, 2 * np.pi, 4001)
        e = np.stack([a * np.cos(th), math.sqrt(a * a - c * c) * np.sin(th)], -1)
        ang = math.atan2(*(T - U)[::-1])
        rot = np.array([[math.cos(ang), -math.sin(ang)], [math.sin(ang), math.cos(ang)]])
        e = 0.5 * (U + T) + e @ rot.T
        reach = _scenario._pair_reach(U[None], T[None], p.pa, p.aux_offset, K, True,
                                      [ranges[0]])[0, 0]
        np.testing.assert_allclose(reach, [e[:, 0].min(), e[:, 0].max(), e[:, 1].min(),
                                           e[:, 1].max()], atol=1e-4)


def test_a_point_off_a_large_raster_is_refused_before_its_pixels_are_read(utm, windowed,
                                                                          monkeypatch):
    from fdsjax import _terrain

    def no_read(*a, **k):
        raise AssertionError("pixels read")

    monkeypatch.setattr(_terrain, "_read_band", no_read)
    d = _scenario_dict(utm)
    d["target"][1] = {"lonlat": [16.0, 47.5], "agl": 0.2}
    with pytest.raises(ScenarioError) as e:
        Scenario.from_dict(d)
    msg = str(e.value)
    assert "target[1].position" in msg and "is outside the terrain" in msg
    assert "as lon/lat [16, 47.5], where the terrain spans lon" in msg


TINY = {"population": 10, "generations": 3, "key_points": 2, "samples": 16, "groups": 5,
        "gradient_polish": False}


def test_a_windowed_plan_is_the_whole_rasters_plan(utm, tmp_path, monkeypatch):
    from fdsjax import plan, plan_document, write_outputs
    from fdsjax._verify import verify_plan

    d = _scenario_dict(utm, planner=TINY)
    whole = Scenario.from_dict(d)
    monkeypatch.setattr(_scenario, "WINDOW_MIN_CELLS", 0)
    monkeypatch.setattr(_scenario, "WINDOW_MAX_FRACTION", 1.0)
    win = Scenario.from_dict(d)
    assert win.terrain.shape[0] * win.terrain.shape[1] < 0.5 * whole.terrain.shape[0] * whole.terrain.shape[1]
    # The same points and derived settings on both.
    np.testing.assert_allclose(win.starts(), whole.starts(), atol=1e-6)
    np.testing.assert_allclose(win.target_positions(), whole.target_positions(), atol=1e-6)
    np.testing.assert_allclose(win.planner.pa, whole.planner.pa, rtol=1e-6)
    np.testing.assert_allclose(win.planner.ceiling, whole.planner.ceiling, rtol=1e-6)
    pa, pb = plan(win), plan(whole)
    a, b = plan_document(pa, win), plan_document(pb, whole)
    assert a["assignment"] == b["assignment"] and a["feasible"] == b["feasible"]
    # The window's nodes are the raster's; its heights differ in float32 rounding only (its
    # first node is not at 0), so the search's fitness does too.
    np.testing.assert_allclose(a["objective"]["total"], b["objective"]["total"], rtol=1e-4)
    for ra, rb in zip(a["routes"], b["routes"]):
        np.testing.assert_allclose(ra["trajectory"], rb["trajectory"], atol=2e-3)
    # terrain.tif is the window, and the verifier reading it agrees with the plan.
    out = tmp_path / "plan"
    out.mkdir()
    write_outputs(a, win, out, figures=False)
    with rasterio.open(out / "terrain.tif") as src:
        assert (src.height, src.width) == win.terrain.shape
    assert len(verify_plan(out)) == len(a["violations"])


@pytest.mark.parametrize("crs,tf", [
    ("EPSG:32633", Affine(30.0, 0, 400_000.0, 0, -30.0, 5_300_000.0)),
    ("EPSG:4326", Affine(1 / 1200, 0, 11.0, 0, 1 / 1200, -46.0)),
], ids=["utm", "4326-south-up"])
@pytest.mark.parametrize("f", [2, 3])
def test_resample_takes_the_highest_pixel_within_reach_of_each_block_centre(tmp_path, crs, tf, f):
    z = np.random.default_rng(1).normal(500.0, 50.0, size=(31, 44))
    z[4, 7] = -9999.0  # one nodata pixel: its block's highest valid one stands
    path = tmp_path / "r.tif"
    with rasterio.open(path, "w", driver="GTiff", width=44, height=31, count=1, dtype="float32",
                       crs=crs, transform=tf, nodata=-9999.0) as ds:
        ds.write(z.astype("float32"), 1)
    whole = Terrain.from_raster(path, resample=f)
    assert whole.shape == (-(-31 // f), -(-44 // f))
    xmin, xmax, ymin, ymax = whole.extent
    win = Terrain.from_raster(path, resample=f, window=(
        xmin + 0.3 * (xmax - xmin), xmin + 0.6 * (xmax - xmin), ymin + 0.1 * (ymax - ymin),
        ymin + 0.5 * (ymax - ymin)))
    assert win.shape[0] < whole.shape[0] and win.shape[1] < whole.shape[1]
    with rasterio.open(path) as src:
        band = np.ma.masked_equal(src.read(1).astype(np.float64), -9999.0)
        T = src.transform
    for t in (whole, win):
        X, Y = np.meshgrid(t.xs(), t.ys())
        XY = t.georef.local_to_crs_xy(np.stack([X, Y], -1))
        # The node's fractional pixel (row, col): a block's centre is f/2 pixels in.
        cols, rows = (XY[..., 0].ravel() - T.c) / T.a, (XY[..., 1].ravel() - T.f) / T.e
        r0 = np.rint(np.asarray(rows) - f / 2).astype(int)
        c0 = np.rint(np.asarray(cols) - f / 2).astype(int)
        np.testing.assert_allclose(rows - r0, f / 2, atol=1e-4)  # float32 x0, dx
        np.testing.assert_allclose(cols - c0, f / 2, atol=1e-4)
        # Its height: the highest valid pixel whose centre (i + 1/2) lies within f + 1/2 of
        # the node along each axis, the pixels bilinear interpolation reads in its 4 cells.
        ii, jj = np.arange(band.shape[0]) + 0.5, np.arange(band.shape[1]) + 0.5
        near = f + 0.5 + 1e-3  # float32 node positions
        ref = np.array([band[np.abs(ii - r) <= near][:, np.abs(jj - c) <= near].max()
                        for r, c in zip(rows, cols)])
        # A window's outer ring of nodes reaches pixels it did not read: only its inner nodes
        # equal the whole raster's (its ring is still never under the pixels it read).
        inner = np.zeros(t.shape, bool)
        inner[1:-1, 1:-1] = True
        inner = inner.ravel() if t is win else np.ones(inner.size, bool)
        np.testing.assert_allclose(np.asarray(t.z).ravel()[inner], ref[inner] / 1000, rtol=1e-6)


@pytest.mark.parametrize("f", [2, 3, 4])
def test_resampled_ground_is_nowhere_under_the_rasters_own(tmp_path, f):
    # Spikes on a rough field: the coarse grid's bilinear ground, sampled densely between
    # its nodes, against the whole raster's own bilinear ground (resample = 1) at the same
    # points. With each block's own maximum only, the spikes at block edges stand above it.
    rng = np.random.default_rng(f)
    z = rng.normal(300.0, 30.0, size=(37, 41))
    z[rng.integers(0, 37, 25), rng.integers(0, 41, 25)] += 400.0
    path = tmp_path / "r.tif"
    with rasterio.open(path, "w", driver="GTiff", width=41, height=37, count=1, dtype="float32",
                       crs="EPSG:32633", transform=Affine(10.0, 0, 400_000.0, 0, -10.0,
                                                          5_300_000.0)) as ds:
        ds.write(z.astype("float32"), 1)
    fine, coarse = Terrain.from_raster(path), Terrain.from_raster(path, resample=f)
    xmin, xmax, ymin, ymax = fine.extent
    X, Y = np.meshgrid(np.linspace(xmin, xmax, 4 * 41 + 1), np.linspace(ymin, ymax, 4 * 37 + 1))
    xy = np.stack([X, Y], -1)
    gap = np.asarray(coarse.height(xy)) - np.asarray(fine.height(xy))
    assert gap.min() >= -1e-6, gap.min()
    assert gap.max() > 0.1  # the coarse ground is a bound, not the same grid


def test_terrain_resample_in_a_scenario(utm):
    d = _scenario_dict(utm)
    d["terrain"]["resample"] = 4
    s = Scenario.from_dict(d)
    full = Terrain.from_raster(utm)
    assert s.terrain.shape == (-(-full.shape[0] // 4), -(-full.shape[1] // 4))
    assert s.to_dict()["terrain"]["resample"] == 4
    assert "resample" not in Scenario.from_dict(_scenario_dict(utm)).to_dict()["terrain"]
    for source, value, words in [("builtin", 2, "only for a raster file"), (utm, 0, "must be >= 1"),
                                 (utm, 1.5, "expected an integer")]:
        d["terrain"] = {"source": source, "resample": value}
        with pytest.raises(ScenarioError, match="terrain.resample") as e:
            Scenario.from_dict(d)
        assert words in str(e.value)


def test_the_builtin_dem_and_small_rasters_are_read_whole(utm):
    """Below `WINDOW_MIN_CELLS` (and for the built-in DEM) nothing changes: the whole raster."""
    s = Scenario.from_dict(_scenario_dict(utm))
    assert s.terrain.shape == (450, 600) and not any("window" in w for w in s.warnings)
    d = _scenario_dict(utm)
    d["terrain"] = {"source": "builtin"}
    for p in d["uav"] + d["target"] + d["radar"] + d["nofly"]:
        p["lonlat"] = [-84.25, 36.58]
        p.pop("crs_xy")
    d["target"][0]["lonlat"], d["target"][1]["lonlat"] = [-84.2, 36.62], [-84.18, 36.6]
    d["uav"][1]["lonlat"] = [-84.26, 36.56]
    d["radar"][0]["lonlat"], d["nofly"][0]["lonlat"] = [-84.3, 36.5], [-84.12, 36.7]
    s = Scenario.from_dict(d)
    assert s.terrain.shape == (344, 403) and not any("window" in w for w in s.warnings)


def test_a_route_off_the_terrain_grid_is_measured_and_flagged():
    """Routes that leave the grid (a window's or the raster's edge, where the height is the
    edge's, clamped) are measured by `route_off_grid` against a brute-force reference (the
    distance to the nodes' box as the smallest distance to a dense sampling of it), and
    warned by the planner's wording and noted by `verify`'s own code, naming the edges."""
    from fdsjax._routecheck import off_grid_warnings, route_off_grid
    from fdsjax._verify import TerrainGrid, off_grid_notes

    z = np.arange(20.0).reshape(4, 5)
    t = Terrain.from_array(z, x0=1.0, y0=2.0, dx=0.5, dy=0.25)  # box x [1, 3], y [2, 2.75]
    rng = np.random.default_rng(3)
    routes = np.stack([
        np.c_[np.linspace(1.2, 2.9, 7), np.linspace(2.1, 2.7, 7), np.ones(7)],  # on the grid
        np.c_[np.linspace(1.5, 3.4, 7), np.full(7, 2.5), np.ones(7)],           # east 0.4
        np.c_[rng.uniform(0.5, 3.5, 7), rng.uniform(1.5, 3.2, 7), np.ones(7)],  # anywhere
        np.c_[np.full(7, 3.0 + 1e-7), np.linspace(2.0, 2.75, 7), np.ones(7)],   # rounding
    ])
    gx, gy = np.meshgrid(np.linspace(1, 3, 601), np.linspace(2, 2.75, 226))
    box = np.c_[gx.ravel(), gy.ravel()]
    ref = [max(float(np.min(np.hypot(*(box - q).T))) for q in r[:, :2]) for r in routes]
    ref[3] = 0.0  # within 1e-6 of the box's side: a point moved onto the edge
    got = route_off_grid(routes, t)
    np.testing.assert_allclose(got, ref, atol=3e-3)
    assert got[0] == 0.0 and got[3] == 0.0 and got[1] == pytest.approx(0.4, abs=1e-9)
    warned = off_grid_warnings(routes, t, "km", perm=[2, 0, 1, 3])
    assert len(warned) == 2 and "UAV 1 -> mission point 0" in warned[0]
    assert "by 0.4 km past its east edge" in warned[0]
    grid = TerrainGrid(z, 1.0, 2.0, 0.5, 0.25)
    doc = {"units": {"length": "km"},
           "routes": [{"uav": i, "target": j, "trajectory": r.tolist()}
                      for i, (j, r) in enumerate(zip([2, 0, 1, 3], routes))]}
    notes = off_grid_notes(doc, grid)
    assert [n.split(":")[0] for n in notes] == ["UAV 1 -> mission point 0",
                                                "UAV 2 -> mission point 1"]
    assert "by 0.4 km" in notes[0]


@pytest.mark.parametrize("margin", [32, 2])
def test_nodata_cut_by_the_windows_edge_fills_as_the_whole_raster(tmp_path, monkeypatch, margin):
    """Nodata voids the window's edges cut, some of their cells nearest to valid pixels
    outside the window: filled as the whole raster's read fills them
    (the reference: the whole raster read by rasterio, its nodata filled by brute force from
    the nearest valid pixel in map distance); with a margin of 2 pixels the read grows."""
    from fdsjax import _terrain

    monkeypatch.setattr(_terrain, "FILL_MARGIN", margin, raising=False)
    rng = np.random.default_rng(5)
    z = rng.normal(500.0, 50.0, size=(60, 80))
    z[20:41, 30:38] = -9999.0  # crossed by the window's west edge (column ~33)
    z[5:12, 50:70] = -9999.0   # cut by the window's north edge (row ~8)
    tf = Affine(30.0, 0, 400_000.0, 0, -30.0, 5_300_000.0)
    path = tmp_path / "v.tif"
    with rasterio.open(path, "w", driver="GTiff", width=80, height=60, count=1,
                       dtype="float32", crs="EPSG:32633", transform=tf, nodata=-9999.0) as ds:
        ds.write(z.astype("float32"), 1)
    # The window: file columns ~33-62, rows ~8-45 (north-up rows; local y from the south).
    box = (34 * 0.03, 61 * 0.03, (59 - 44) * 0.03, (59 - 9) * 0.03)
    win = Terrain.from_raster(str(path), window=box)
    valid = np.argwhere(z != -9999.0)
    ref = z.copy()
    for r, c in np.argwhere(z == -9999.0):
        k = np.argmin(np.hypot(*(valid - (r, c)).T))
        ref[r, c] = z[tuple(valid[k])]
    X, Y = np.meshgrid(win.xs(), win.ys())
    XY = win.georef.local_to_crs_xy(np.stack([X, Y], -1))
    r, c = rasterio.transform.rowcol(tf, XY[..., 0].ravel(), XY[..., 1].ravel(), op=np.floor)
    r, c = np.asarray(r, int), np.asarray(c, int)
    assert (z[r, c] == -9999.0).sum() > 50  # the window holds both voids' cells
    got = np.asarray(win.z).ravel() * 1000
    # Equal distances may pick another cell of the same distance: compare where the nearest
    # valid pixel is unique.
    d = np.hypot(*(valid[None] - np.c_[r, c][:, None]).transpose(2, 0, 1))
    dmin = d.min(axis=1)
    unique = (np.sum(d <= dmin[:, None] + 1e-9, axis=1) == 1) | (z[r, c] != -9999.0)
    assert unique.mean() > 0.5
    np.testing.assert_allclose(got[unique], ref[r, c][unique].astype(np.float32), rtol=1e-6)
