"""Terrain: raster reading, local frames, bilinear lookup, nodata, GeoTIFF round trip.

Every check is against an independent reference: the analytic surface or transform the test
wrote itself, scipy's RegularGridInterpolator, a float64 haversine / meridian-arc formula, or
brute-force enumeration.
"""

from __future__ import annotations

import json
import math
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import rasterio
import rasterio.shutil
from matplotlib import cbook
from rasterio.transform import Affine
from scipy.integrate import quad
from scipy.interpolate import RegularGridInterpolator
from scipy.optimize import brentq

from fdsjax._terrain import GeoRef, Terrain, TerrainError, TerrainWarning

R_KM = 6371.0088  # the sphere the local frame promises (IUGG mean radius)

_height = jax.jit(lambda terrain, xy: terrain.height(xy))
_grad_xy = jax.jit(jax.vmap(jax.grad(lambda xy, terrain: terrain.height(xy)), in_axes=(0, None)))


def _write(path, z_north_up, transform, crs, *, driver="GTiff", nodata=None, dtype="float32"):
    """Write band 1 with rasterio; z is given north-up (row 0 = first raster row)."""
    profile = {
        "driver": driver,
        "width": z_north_up.shape[1],
        "height": z_north_up.shape[0],
        "count": 1,
        "dtype": dtype,
        "transform": transform,
        "crs": crs,
    }
    if nodata is not None:
        profile["nodata"] = nodata
    with rasterio.open(path, "w", **profile) as dst:
        dst.write(np.asarray(z_north_up, dtype=dtype), 1)
    return path


def from_origin(west, north, xres, yres):
    """North-up transform (rasterio's own helper multiplies Affines, which now warns)."""
    return Affine(xres, 0.0, west, 0.0, -yres, north)


def _haversine_km(lon1, lat1, lon2, lat2):
    p1, p2 = np.radians(lat1), np.radians(lat2)
    dp, dl = p2 - p1, np.radians(lon2 - lon1)
    h = np.sin(dp / 2) ** 2 + np.cos(p1) * np.cos(p2) * np.sin(dl / 2) ** 2
    return 2 * R_KM * np.arcsin(np.sqrt(h))


# A projected (UTM 16N, metres) grid: pixel size 30 m east-west, 20 m north-south.
UTM = "EPSG:32616"
NY, NX = 17, 23
RES_X, RES_Y = 30.0, 20.0
X_EDGE, Y_EDGE_TOP = 612_345.0, 3_987_650.0
X_C = X_EDGE + (np.arange(NX) + 0.5) * RES_X  # west -> east pixel centres
Y_C_DOWN = Y_EDGE_TOP - (np.arange(NY) + 0.5) * RES_Y  # raster row order: north -> south
X_MIN, Y_MIN = X_C[0], Y_C_DOWN[-1]


def _plane_m(X, Y):
    # A plane in absolute UTM metres (written relative to the corner so float32 keeps it).
    return 400.0 + 0.08 * (X - X_EDGE) - 0.05 * (Y - Y_EDGE_TOP) + 0.0


@pytest.fixture(scope="module")
def plane_tif(tmp_path_factory):
    XX, YY = np.meshgrid(X_C, Y_C_DOWN)
    path = tmp_path_factory.mktemp("plane") / "plane.tif"
    return _write(path, _plane_m(XX, YY), from_origin(X_EDGE, Y_EDGE_TOP, RES_X, RES_Y), UTM)


@pytest.fixture(scope="module")
def rough():
    """Random heights on the UTM grid (a bilinear, non-planar surface), north-up, metres."""
    rng = np.random.default_rng(7)
    return rng.uniform(200.0, 900.0, size=(NY, NX)).astype(np.float32)


@pytest.fixture(scope="module")
def rough_terrain(rough, tmp_path_factory):
    path = tmp_path_factory.mktemp("rough") / "rough.tif"
    _write(path, rough, from_origin(X_EDGE, Y_EDGE_TOP, RES_X, RES_Y), UTM)
    return Terrain.from_raster(path, unit="km")


def _rough_reference(rough):
    """scipy linear interpolator over the rough raster in local km, rows south -> north."""
    ys = (Y_C_DOWN[::-1] - Y_MIN) / 1000.0
    xs = (X_C - X_MIN) / 1000.0
    return RegularGridInterpolator((ys, xs), rough[::-1].astype(np.float64) / 1000.0)


# ------------------------------------------------------------------ projected rasters


def test_plane_projected_geotiff_km(plane_tif):
    t = Terrain.from_raster(plane_tif, unit="km")
    assert t.shape == (NY, NX)
    np.testing.assert_allclose([float(t.dx), float(t.dy)], [RES_X / 1000, RES_Y / 1000], rtol=1e-6)
    assert t.extent[0] == 0.0 and t.extent[2] == 0.0
    rng = np.random.default_rng(0)
    xy = rng.uniform([0, 0], [(NX - 1) * RES_X / 1000, (NY - 1) * RES_Y / 1000], size=(200, 2))
    X, Y = X_MIN + 1000 * xy[:, 0], Y_MIN + 1000 * xy[:, 1]
    got = np.asarray(_height(t, jnp.asarray(xy, jnp.float32)))
    # Bilinear interpolation reproduces a plane exactly; only float32 rounding remains.
    np.testing.assert_allclose(got, _plane_m(X, Y) / 1000, rtol=2e-6, atol=2e-6)
    # The georef maps local km back to the UTM coordinates the test wrote.
    assert not t.georef.geographic
    np.testing.assert_allclose(t.georef.local_to_crs_xy(xy), np.stack([X, Y], -1), atol=1e-6)
    assert rasterio.crs.CRS.from_wkt(t.georef.crs_wkt).to_epsg() == 32616


def test_feet_crs_uses_linear_unit(tmp_path):
    # EPSG:2272 (Pennsylvania South, US survey feet): pixel 100 ft = 30.480061 m.
    z = np.full((3, 4), 250.0)
    path = _write(
        tmp_path / "ft.tif", z, from_origin(2_000_000.0, 300_000.0, 100.0, 100.0), "EPSG:2272"
    )
    with pytest.warns(TerrainWarning, match="US survey foot.*no height unit.*height_unit = 'ft'"):
        t = Terrain.from_raster(path, unit="m")
    np.testing.assert_allclose(float(t.dx), 100 * 1200 / 3937, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(t.z), 250.0)  # heights are metres unless told
    # Told: feet (international) and US survey feet, against the unit's definition.
    for unit, metres in (("ft", 0.3048), ("us-ft", 1200 / 3937)):
        t = Terrain.from_raster(path, unit="m", height_unit=unit)
        np.testing.assert_allclose(np.asarray(t.z), 250.0 * metres, rtol=1e-6)
    with pytest.raises(TerrainError, match="height_unit must be one of"):
        Terrain.from_raster(path, height_unit="furlong")
    np.testing.assert_allclose(
        t.georef.local_to_crs_xy([[100 * 1200 / 3937, 0.0]]),
        [[2_000_000.0 + 150.0, 300_000.0 - 250.0]],
        rtol=1e-12,
    )


def test_bilinear_matches_scipy(rough, rough_terrain):
    ref = _rough_reference(rough)
    rng = np.random.default_rng(1)
    hi = [(NX - 1) * RES_X / 1000, (NY - 1) * RES_Y / 1000]
    xy = rng.uniform([0, 0], hi, size=(500, 2))
    got = np.asarray(_height(rough_terrain, jnp.asarray(xy, jnp.float32)))
    np.testing.assert_allclose(got, ref(xy[:, ::-1]), rtol=1e-5, atol=1e-6)
    # Exactly on the nodes the grid values come back (z row 0 is the southernmost row).
    jj, ii = np.meshgrid(np.arange(NX), np.arange(NY))
    nodes = np.stack([jj * RES_X / 1000, ii * RES_Y / 1000], -1)
    np.testing.assert_allclose(
        np.asarray(_height(rough_terrain, jnp.asarray(nodes, jnp.float32))),
        rough[::-1] / 1000,
        rtol=1e-5,
    )


def test_clamped_outside_grid(rough, rough_terrain):
    ref = _rough_reference(rough)
    hi = np.array([(NX - 1) * RES_X / 1000, (NY - 1) * RES_Y / 1000])
    rng = np.random.default_rng(2)
    xy = rng.uniform(-0.5 * hi, 1.5 * hi, size=(400, 2))
    clamped = np.clip(xy, 0.0, hi)
    got = np.asarray(_height(rough_terrain, jnp.asarray(xy, jnp.float32)))
    np.testing.assert_allclose(got, ref(clamped[:, ::-1]), rtol=1e-5, atol=1e-6)
    far = np.asarray(_height(rough_terrain, jnp.asarray([[-1e6, -1e6], [1e6, 1e6]], jnp.float32)))
    np.testing.assert_allclose(far, [rough[-1, 0] / 1000, rough[0, -1] / 1000], rtol=1e-6)


@pytest.mark.parametrize(
    ("driver", "name"),
    [("USGSDEM", "plane.dem"), ("AAIGrid", "plane.asc")],
)
def test_non_geotiff_drivers(tmp_path, driver, name):
    # USGSDEM's writer (CreateCopy only, PRODUCT=DEFAULT) resamples onto nodes at whole
    # multiples of the spacing and stores integer heights, so the test grid is aligned and
    # the plane has integer heights at the nodes; then the copy is lossless.
    res, ny, nx = 30.0, 12, 15
    xc = 499_980.0 + res * np.arange(nx)
    yc_down = 3_999_990.0 - res * np.arange(ny)
    XX, YY = np.meshgrid(xc, yc_down)
    plane = 100.0 + (XX - xc[0]) / res + 2.0 * (YY - yc_down[-1]) / res
    src = _write(
        tmp_path / "src.tif",
        plane,
        from_origin(xc[0] - res / 2, yc_down[0] + res / 2, res, res),
        UTM,
    )
    dst = tmp_path / name
    opts = {"PRODUCT": "DEFAULT", "ZRESOLUTION": "1"} if driver == "USGSDEM" else {}
    rasterio.shutil.copy(src, dst, driver=driver, **opts)
    with rasterio.open(dst) as check:
        assert check.driver == driver
    t = Terrain.from_raster(dst, unit="m")
    assert t.shape == (ny, nx)
    np.testing.assert_allclose([float(t.dx), float(t.dy)], [res, res])
    np.testing.assert_allclose(np.asarray(t.z), plane[::-1], atol=1e-4)
    rng = np.random.default_rng(3)
    xy = rng.uniform([0, 0], [(nx - 1) * res, (ny - 1) * res], size=(100, 2))
    X, Y = xc[0] + xy[:, 0], yc_down[-1] + xy[:, 1]
    ref = 100.0 + (X - xc[0]) / res + 2.0 * (Y - yc_down[-1]) / res
    np.testing.assert_allclose(np.asarray(_height(t, jnp.asarray(xy, jnp.float32))), ref, rtol=1e-6)
    if driver == "USGSDEM":
        np.testing.assert_allclose(
            t.georef.local_to_crs_xy([[0.0, 0.0]]), [[xc[0], yc_down[-1]]], atol=1e-6
        )


def test_utm_local_to_lonlat_against_meridian_arc(plane_tif, tmp_path):
    # On UTM 16N's central meridian (E = 500 000 m, lon = -87 deg) the northing is 0.9996
    # times the WGS 84 meridian arc from the equator: an independent float64 reference.
    path = _write(
        tmp_path / "cm.tif",
        np.zeros((2, 2)),
        from_origin(500_000.0 - 15.0, 4_000_015.0 + 30.0, 30.0, 30.0),
        UTM,
    )
    t = Terrain.from_raster(path, unit="km")
    np.testing.assert_allclose(t.georef.local_to_crs_xy([[0.0, 0.0]]), [[500_000.0, 4_000_000.0]])
    a, f = 6378137.0, 1 / 298.257223563
    e2 = f * (2 - f)

    def arc(phi):
        return quad(lambda p: a * (1 - e2) / (1 - e2 * math.sin(p) ** 2) ** 1.5, 0.0, phi)[0]

    lat_ref = math.degrees(brentq(lambda p: 0.9996 * arc(p) - 4_000_000.0, 0.5, 0.8, xtol=1e-14))
    lonlat = t.georef.local_to_lonlat(np.array([[0.0, 0.0]]))
    np.testing.assert_allclose(lonlat, [[-87.0, lat_ref]], atol=1e-8)
    np.testing.assert_allclose(t.georef.lonlat_to_local(lonlat), [[0.0, 0.0]], atol=1e-9)


# ----------------------------------------------------------------- geographic raster

GEO_RES = 0.01
GEO_LON_C = -1.0 + GEO_RES * np.arange(11)
GEO_LAT_C_DOWN = 45.1 - GEO_RES * np.arange(9)


@pytest.fixture(scope="module")
def geo_terrain(tmp_path_factory):
    rng = np.random.default_rng(4)
    z = rng.uniform(0.0, 500.0, size=(9, 11))
    path = tmp_path_factory.mktemp("geo") / "geo.tif"
    _write(
        path,
        z,
        from_origin(GEO_LON_C[0] - GEO_RES / 2, GEO_LAT_C_DOWN[0] + GEO_RES / 2, GEO_RES, GEO_RES),
        "EPSG:4326",
    )
    return Terrain.from_raster(path, unit="km")


def test_geographic_spacing_matches_haversine(geo_terrain):
    t = geo_terrain
    lat0 = 0.5 * (GEO_LAT_C_DOWN[0] + GEO_LAT_C_DOWN[-1])
    assert t.georef.geographic
    # 0.01 deg of latitude ~ 1.11195 km; 0.01 deg of longitude at lat0 from the haversine.
    np.testing.assert_allclose(float(t.dy), 1.11195, rtol=1e-4)
    np.testing.assert_allclose(float(t.dy), _haversine_km(0, lat0, 0, lat0 + GEO_RES), rtol=5e-3)
    np.testing.assert_allclose(float(t.dx), _haversine_km(0, lat0, GEO_RES, lat0), rtol=5e-3)
    # Distances between random node pairs agree with great-circle distances to 0.5 %.
    rng = np.random.default_rng(5)
    i = rng.integers(0, 9, size=(50, 2))
    j = rng.integers(0, 11, size=(50, 2))
    keep = (i[:, 0] != i[:, 1]) | (j[:, 0] != j[:, 1])
    i, j = i[keep], j[keep]
    xs, ys = t.xs(), t.ys()
    local = np.hypot(xs[j[:, 0]] - xs[j[:, 1]], ys[i[:, 0]] - ys[i[:, 1]])
    lat_up = GEO_LAT_C_DOWN[::-1]  # local row i (south -> north)
    great = _haversine_km(GEO_LON_C[j[:, 0]], lat_up[i[:, 0]], GEO_LON_C[j[:, 1]], lat_up[i[:, 1]])
    np.testing.assert_allclose(local, great, rtol=5e-3)


def test_geographic_local_to_lonlat_inverts(geo_terrain):
    t = geo_terrain
    jj, ii = np.meshgrid(np.arange(11), np.arange(9))
    local = np.stack([t.xs()[jj], t.ys()[ii]], -1)
    lonlat = t.georef.local_to_lonlat(local)
    want = np.stack([GEO_LON_C[jj], GEO_LAT_C_DOWN[::-1][ii]], -1)
    np.testing.assert_allclose(lonlat, want, atol=1e-6)  # float32 node spacing
    np.testing.assert_allclose(t.georef.lonlat_to_local(want), local, atol=1e-9)
    exact = t.georef.local_to_lonlat(t.georef.lonlat_to_local(want))
    np.testing.assert_allclose(exact, want, atol=1e-12)


def test_no_crs_is_metres(tmp_path):
    # A raster with a transform but no CRS: transform units are metres.
    path = _write(
        tmp_path / "nocrs.tif",
        np.arange(12.0).reshape(3, 4) * 100,
        from_origin(0.0, 300.0, 100.0, 100.0),
        None,
    )
    t = Terrain.from_raster(path, unit="km")
    np.testing.assert_allclose([float(t.dx), float(t.dy)], [0.1, 0.1])
    np.testing.assert_allclose(np.asarray(t.z), (np.arange(12.0).reshape(3, 4) * 0.1)[::-1])
    assert t.georef.crs_wkt == ""
    with pytest.raises(TerrainError, match="no CRS"):
        t.georef.local_to_lonlat([[0.0, 0.0]])


# -------------------------------------------------------------------------- nodata


def _nodata_raster(tmp_path, nodata_value=-9999.0):
    rng = np.random.default_rng(6)
    z = rng.uniform(100.0, 200.0, size=(8, 9))
    bad = np.zeros(z.shape, bool)
    bad[3, 0] = True  # west edge: the nearest valid cell is its east neighbour (10 m < 30 m)
    bad[5:7, 4:7] = True  # a block: several cells at the minimal distance
    z_file = np.where(bad, nodata_value, z)
    z_file[1, 1] = np.nan  # NaN without being the nodata value is invalid too
    bad[1, 1] = True
    path = _write(
        tmp_path / "nd.tif",
        z_file,
        from_origin(X_EDGE, Y_EDGE_TOP, 10.0, 30.0),
        UTM,
        nodata=nodata_value,
    )
    return path, z, bad


def test_nodata_fill_nearest(tmp_path):
    path, z, bad = _nodata_raster(tmp_path)
    t = Terrain.from_raster(path, unit="m", nodata="fill")
    got = np.asarray(t.z)[::-1]  # back to raster rows
    assert np.all(np.isfinite(got))
    np.testing.assert_allclose(got[~bad], z[~bad], rtol=1e-6)
    np.testing.assert_allclose(got[3, 0], z[3, 1], rtol=1e-6)
    # Brute force: every filled value belongs to SOME valid cell at the minimal map distance.
    vi, vj = np.nonzero(~bad)
    for r, c in zip(*np.nonzero(bad)):
        d = np.hypot((vi - r) * 30.0, (vj - c) * 10.0)
        nearest = z[vi[d == d.min()], vj[d == d.min()]]
        assert np.any(np.isclose(got[r, c], nearest, rtol=1e-6)), (r, c)


def test_nodata_error_and_all_nodata(tmp_path):
    path, _, bad = _nodata_raster(tmp_path)
    with pytest.raises(TerrainError, match=rf"nd\.tif.*{int(bad.sum())} nodata"):
        Terrain.from_raster(path, nodata="error")
    empty = _write(
        tmp_path / "empty.tif",
        np.full((4, 4), -1.0),
        from_origin(0.0, 40.0, 10.0, 10.0),
        UTM,
        nodata=-1.0,
    )
    for mode in ("fill", "error"):
        with pytest.raises(TerrainError, match="all nodata"):
            Terrain.from_raster(empty, nodata=mode)


def test_a_large_filled_nodata_region_is_warned(tmp_path):
    """A declared-nodata region across the raster (a DEM with a void between start and goal)
    is filled from its rim, silently until round 12: its heights are guesses, so it earns a
    TerrainWarning giving its cell count, share and the farthest filled cell's distance from
    a valid one (brute force over every valid cell, in cells of the smaller pixel side); a
    void of a few cells (SRTM's) is filled quietly."""
    import warnings

    from fdsjax._terrain import FILL_WARN_CELLS

    z = np.random.default_rng(3).uniform(100.0, 300.0, size=(40, 50))
    for rows, cols, warned in (((slice(5, 8), slice(5, 8)), None, False),
                               ((slice(10, 31), slice(4, 44)), None, True)):
        bad = np.zeros(z.shape, bool)
        bad[rows] = True
        path = _write(tmp_path / f"hole{int(warned)}.tif", np.where(bad, -9999.0, z),
                      from_origin(X_EDGE, Y_EDGE_TOP, 20.0, 10.0), UTM, nodata=-9999.0)
        vi, vj = np.nonzero(~bad)
        far = max(np.min(np.hypot((vi - r) * 10.0, (vj - c) * 20.0))
                  for r, c in zip(*np.nonzero(bad))) / 10.0
        assert (far > FILL_WARN_CELLS) == warned
        with warnings.catch_warnings(record=True) as got:
            warnings.simplefilter("always")
            t = Terrain.from_raster(path, unit="m")
        notes = [str(w.message) for w in got if issubclass(w.category, TerrainWarning)]
        assert np.isfinite(np.asarray(t.z)).all()
        if not warned:
            assert not notes, notes
            continue
        (note,) = notes
        n = int(bad.sum())
        assert (f"{n} nodata cell(s) ({100 * n / bad.size:.3g} % of the raster) filled from "
                f"the nearest valid cell, some {far:.0f} cells from one") in note, note


@pytest.mark.parametrize("sentinel", [-9999.0, -32768.0, float(np.finfo(np.float32).min)])
def test_undeclared_nodata_values_are_nodata(tmp_path, sentinel):
    """A raster that declares no nodata value but holds a usual one (GDAL's -9999, SRTM's
    -32768, float32's lowest): those cells are nodata, filled like declared ones (the same
    grid as the declared file's), with a warning naming the value and the count. Read as
    heights they were pits up to 3e35 km deep (the plan crashed on a non-finite length)."""
    path, z, bad = _nodata_raster(tmp_path, nodata_value=sentinel)
    declared = np.asarray(Terrain.from_raster(path, unit="m").z)
    with rasterio.open(path) as src:
        raw = src.read(1)
    plain = _write(tmp_path / "plain.tif", raw, from_origin(X_EDGE, Y_EDGE_TOP, 10.0, 30.0), UTM)
    with pytest.warns(TerrainWarning, match=r"declares no nodata value but holds "
                      + re.escape(f"{sentinel:.8g} in {int(bad.sum()) - 1} cell(s)")):
        got = Terrain.from_raster(plain, unit="m")
    np.testing.assert_array_equal(np.asarray(got.z), declared)
    g = np.asarray(got.z)[::-1]
    np.testing.assert_allclose(g[~bad], z[~bad], rtol=1e-6)
    assert g.min() >= z[~bad].min() - 1e-3  # every filled cell took a valid cell's height
    with pytest.warns(TerrainWarning), pytest.raises(TerrainError, match="nodata"):
        Terrain.from_raster(plain, nodata="error")


def test_heights_no_terrain_has_are_refused(tmp_path):
    """Heights beyond 1000 km (an undeclared nodata value not in the list, or a wrong unit)
    are refused with the largest one named; 9 km (Everest) is fine."""
    z = np.full((4, 4), 8848.0)
    ok = _write(tmp_path / "ok.tif", z, from_origin(0.0, 40.0, 10.0, 10.0), UTM)
    assert float(Terrain.from_raster(ok, unit="m").z.max()) == pytest.approx(8848.0)
    z[1, 2] = -5e7
    bad = _write(tmp_path / "bad.tif", z, from_origin(0.0, 40.0, 10.0, 10.0), UTM)
    with pytest.raises(TerrainError, match=r"bad\.tif.*heights up to 5e\+07 m"):
        Terrain.from_raster(bad)


# -------------------------------------------------------------- jit / vmap / grad


def test_gradients_finite_and_correct(rough, rough_terrain):
    t = rough_terrain
    dx, dy = float(t.dx), float(t.dy)
    nodes = np.array([[0.0, 0.0], [3 * dx, 5 * dy], [(NX - 1) * dx, (NY - 1) * dy]])
    between = np.array([[2.3 * dx, 4.6 * dy], [10.5 * dx, 0.25 * dy]])
    outside = np.array([[-1.0, 0.1], [100.0, 100.0], [0.5 * dx, -3.0]])
    pts = jnp.asarray(np.concatenate([nodes, between, outside]), jnp.float32)
    g = np.asarray(_grad_xy(pts, t))
    assert np.all(np.isfinite(g))
    # Inside a cell: the analytic derivative of the scipy surface (central differences, f64).
    ref = _rough_reference(rough)
    h = 1e-7
    for p, gp in zip(between, g[3:5]):
        fd = [
            (ref([[p[1], p[0] + h]]) - ref([[p[1], p[0] - h]]))[0] / (2 * h),
            (ref([[p[1] + h, p[0]]]) - ref([[p[1] - h, p[0]]]))[0] / (2 * h),
        ]
        np.testing.assert_allclose(gp, fd, rtol=2e-3, atol=1e-4)
    # Far outside in both directions nothing changes with position.
    np.testing.assert_array_equal(g[6], [0.0, 0.0])
    # d height / d z are the bilinear weights: non-negative, sum 1, on the 4 corners.
    gz = jax.grad(lambda tt: tt.height(jnp.asarray([2.3 * dx, 4.6 * dy])))(t).z
    gz = np.asarray(gz)
    np.testing.assert_allclose(gz.sum(), 1.0, rtol=1e-6)
    tx, ty = 0.3, 0.6
    np.testing.assert_allclose(
        gz[4:6, 2:4], [[(1 - tx) * (1 - ty), tx * (1 - ty)], [(1 - tx) * ty, tx * ty]], atol=1e-5
    )
    assert np.count_nonzero(gz) == 4


def test_jit_vmap_batch_shapes(rough_terrain):
    t = rough_terrain
    rng = np.random.default_rng(8)
    xy = jnp.asarray(rng.uniform(0, 0.4, size=(3, 5, 2)), jnp.float32)
    batched = np.asarray(_height(t, xy))
    assert batched.shape == (3, 5)
    mapped = np.asarray(jax.vmap(jax.vmap(t.height))(xy))
    eager = np.asarray([[float(t.height(xy[a, b])) for b in range(5)] for a in range(3)])
    np.testing.assert_allclose(batched, eager, rtol=1e-6)
    np.testing.assert_allclose(mapped, eager, rtol=1e-6)
    # vmap over terrains (e.g. scenarios sharing a grid shape) works too.
    stack = jax.tree.map(lambda a: jnp.stack([a, a + 1.0]) if a.ndim == 2 else jnp.stack([a, a]), t)
    two = jax.vmap(lambda tt: tt.height(xy[0, 0]))(stack)
    np.testing.assert_allclose(np.asarray(two), [eager[0, 0], eager[0, 0] + 1.0], rtol=1e-5)


# --------------------------------------------------------------- fit_box / range


def test_fit_box_and_height_range(plane_tif):
    box, zr = (10.0, 110.0, -5.0, 75.0), (0.0, 2.0)
    t = Terrain.from_raster(plane_tif, unit="km", fit_box=box, height_range=zr)
    np.testing.assert_allclose(t.extent, box, rtol=1e-6, atol=1e-5)
    np.testing.assert_allclose([float(t.z.min()), float(t.z.max())], zr, atol=1e-6)
    # The georef still maps the box corners to the outermost pixel centres of the raster.
    corners = np.array([[box[0], box[2]], [box[1], box[3]]])
    np.testing.assert_allclose(
        t.georef.local_to_crs_xy(corners), [[X_MIN, Y_MIN], [X_C[-1], Y_C_DOWN[0]]], atol=1e-6
    )
    # Heights are the affine image of the plane: check a point.
    plane = _plane_m(np.array([X_MIN, X_C[-1]]), np.array([Y_MIN, Y_C_DOWN[0]]))
    XX, YY = np.meshgrid(X_C, Y_C_DOWN)
    full = _plane_m(XX, YY)
    want = zr[0] + (plane - full.min()) * (zr[1] - zr[0]) / (full.max() - full.min())
    got = np.asarray(_height(t, jnp.asarray(corners, jnp.float32)))
    np.testing.assert_allclose(got, want, atol=1e-5)


# ------------------------------------------------------------------- round trip


def test_to_geotiff_round_trip_exact(geo_terrain, tmp_path):
    t0 = Terrain.from_raster(  # non-trivial x0, y0, dx, dy and a composed georef
        _write(
            tmp_path / "g.tif",
            np.asarray(geo_terrain.z)[::-1] * 1000,
            from_origin(
                GEO_LON_C[0] - GEO_RES / 2, GEO_LAT_C_DOWN[0] + GEO_RES / 2, GEO_RES, GEO_RES
            ),
            "EPSG:4326",
        ),
        unit="km",
        fit_box=(-3.7, 8.1, 1.3, 9.9),
    )
    out = tmp_path / "terrain.tif"
    t0.to_geotiff(out, unit="km")
    t1 = Terrain.from_raster(out)
    np.testing.assert_array_equal(np.asarray(t1.z), np.asarray(t0.z))
    for name in ("x0", "y0", "dx", "dy"):
        assert np.asarray(getattr(t1, name)) == np.asarray(getattr(t0, name)), name
    assert t1.georef == t0.georef
    # What other tools see: a north-up float32 grid in local units, no CRS, tags as JSON.
    with rasterio.open(out) as src:
        assert src.crs is None and src.dtypes == ("float32",)
        np.testing.assert_array_equal(src.read(1)[0], np.asarray(t0.z)[-1])
        tr = src.transform
        assert tr.e < 0 and tr.b == 0 and tr.d == 0
        np.testing.assert_allclose(
            [tr.c + tr.a / 2, tr.f + (src.height - 0.5) * tr.e], [-3.7, 1.3], atol=1e-5
        )
        assert json.loads(src.tags()["FDSJAX_GEOREF"])["geographic"] is True
    # Asking for metres converts the recorded km.
    tm = Terrain.from_raster(out, unit="m")
    np.testing.assert_allclose(np.asarray(tm.z), np.asarray(t0.z) * 1000, rtol=1e-6)
    np.testing.assert_allclose(tm.extent, np.asarray(t0.extent) * 1000, rtol=1e-6)
    probe = np.array([[0.0, 5.0], [4.0, 2.0]])
    np.testing.assert_allclose(
        tm.georef.local_to_lonlat(probe * 1000), t0.georef.local_to_lonlat(probe), atol=1e-9
    )


def test_round_trip_from_array_without_georef(tmp_path):
    z = np.random.default_rng(9).normal(size=(5, 6))
    t0 = Terrain.from_array(z, x0=-2.5, y0=1e3 / 3, dx=0.1, dy=1 / 7)
    t0.to_geotiff(tmp_path / "a.tif")
    t1 = Terrain.from_raster(tmp_path / "a.tif", unit="m")  # no unit recorded: unchanged
    np.testing.assert_array_equal(np.asarray(t1.z), np.asarray(z, np.float32))
    assert [float(getattr(t1, k)) for k in ["x0", "y0", "dx", "dy"]] == [
        float(np.float32(v)) for v in (-2.5, 1e3 / 3, 0.1, 1 / 7)
    ]
    assert t1.georef is None


# ---------------------------------------------------------------------- builtin


def test_builtin_dem():
    t = Terrain.builtin()
    assert t.shape == (344, 403)
    assert np.all(np.isfinite(np.asarray(t.z)))
    xmin, xmax, ymin, ymax = t.extent
    assert xmin == 0.0 and ymin == 0.0
    lat0 = 0.5 * (36.446666 + 36.7325)
    np.testing.assert_allclose(xmax, _haversine_km(-84.41333, lat0, -84.07833, lat0), rtol=5e-3)
    np.testing.assert_allclose(ymax, _haversine_km(0, 36.446666, 0, 36.7325), rtol=5e-3)
    assert 29.5 < xmax < 30.5 and 31.3 < ymax < 32.3
    np.testing.assert_allclose([float(t.z.min()), float(t.z.max())], [0.236, 1.076], rtol=1e-6)
    # Against matplotlib's npz (row 0 = north edge there, south here).
    with np.load(cbook.get_sample_data("jacksboro_fault_dem.npz", asfileobj=False)) as dem:
        elev = np.asarray(dem["elevation"], np.float32)
        west, north = float(dem["xmin"]), float(dem["ymin"])
    tm = Terrain.builtin(unit="m")
    np.testing.assert_array_equal(np.asarray(tm.z), elev[::-1])
    # The north-west node is the centre of the npz's first pixel.
    nw = tm.georef.local_to_lonlat(np.array([[0.0, tm.extent[3]]]))
    np.testing.assert_allclose(nw, [[west + 0.5 / 1200, north - 0.5 / 1200]], atol=1e-7)


# ----------------------------------------------------------------- bad input


def test_bad_files(tmp_path):
    with pytest.raises(TerrainError, match="missing.tif"):
        Terrain.from_raster(tmp_path / "missing.tif")
    junk = tmp_path / "junk.tif"
    junk.write_text("not a raster")
    with pytest.raises(TerrainError, match="junk.tif"):
        Terrain.from_raster(junk)
    rotated = _write(
        tmp_path / "rot.tif",
        np.zeros((3, 3)),
        Affine(10.0, 2.0, 500_000.0, 1.0, -10.0, 4_000_000.0),
        UTM,
    )
    with pytest.raises(TerrainError, match="rotated"):
        Terrain.from_raster(rotated)
    assert issubclass(TerrainError, ValueError)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"unit": "mile"}, "unit"),
        ({"nodata": "zero"}, "nodata"),
        ({"fit_box": (0, 1, 2)}, "fit_box"),
        ({"fit_box": (1, 0, 0, 1)}, "fit_box"),
        ({"height_range": (1.0, float("nan"))}, r"height_range\[1\]"),
    ],
)
def test_bad_raster_arguments(plane_tif, kwargs, match):
    with pytest.raises(TerrainError, match=match):
        Terrain.from_raster(plane_tif, **kwargs)


@pytest.mark.parametrize(
    ("z", "kwargs", "match"),
    [
        (np.zeros(4), {}, "2-D"),
        (np.zeros((1, 4)), {}, "2x2"),
        (np.array([[0.0, np.nan], [0.0, 0.0]]), {}, "non-finite"),
        (np.array([[0.0, 1e39], [0.0, 0.0]]), {}, "non-finite"),
        (np.zeros((2, 2)), {"dx": 0.0}, "dx"),
        (np.zeros((2, 2)), {"dy": -1.0}, "dy"),
        (np.zeros((2, 2)), {"x0": float("inf")}, "x0"),
    ],
)
def test_from_array_validation(z, kwargs, match):
    with pytest.raises(TerrainError, match=match):
        Terrain.from_array(z, **kwargs)


def test_flat_and_georef_static():
    t = Terrain.flat(3.5, box=(0.0, 10.0, -5.0, 5.0), n=4)
    np.testing.assert_allclose(t.extent, (0.0, 10.0, -5.0, 5.0), rtol=1e-6)
    np.testing.assert_array_equal(
        np.asarray(_height(t, jnp.asarray([[1.0, 2.0], [-9.0, 9.0]]))), [3.5, 3.5]
    )
    with pytest.raises(TerrainError, match="n must"):
        Terrain.flat(n=1)
    g = GeoRef("", (1.0, 0.0, 5.0, 0.0, 1.0, 6.0), False)
    assert hash(g) == hash(GeoRef("", (1, 0, 5, 0, 1, 6), False))
    tg = Terrain.from_array(np.eye(3), georef=g)
    assert jax.tree.leaves(tg)[0].shape == (3, 3) and len(jax.tree.leaves(tg)) == 5
    np.testing.assert_allclose(float(_height(tg, jnp.asarray([1.0, 1.0]))), 1.0)
    with pytest.raises(TerrainError, match="singular"):
        GeoRef("", (1.0, 1.0, 0.0, 1.0, 1.0, 0.0), False)
