"""A projected raster off true scale (Web Mercator) is planned in ground units at its centre:
the local frame, the lon/lat it maps back to, terrain.tif and the scenario's lon/lat points,
against pyproj-free float64 formulas (the spherical Mercator of EPSG:3857 in closed form,
great-circle distances on the sphere)."""

import math

import numpy as np
import pytest

A = 6378137.0  # EPSG:3857's sphere radius (the WGS 84 semi-major axis)
R = 6371008.8  # the sphere fdsjax measures ground distances on (IUGG mean radius)


def merc(lon, lat):
    return A * np.radians(lon), A * np.log(np.tan(np.pi / 4 + np.radians(lat) / 2))


def merc_inv(X, Y):
    return np.degrees(X / A), np.degrees(2 * np.arctan(np.exp(Y / A)) - np.pi / 2)


def haversine(ll0, ll1):
    (lo0, la0), (lo1, la1) = np.radians(ll0).T, np.radians(ll1).T
    h = np.sin((la1 - la0) / 2) ** 2 + np.cos(la0) * np.cos(la1) * np.sin((lo1 - lo0) / 2) ** 2
    return 2 * R * np.arcsin(np.sqrt(h))


def write(path, crs, x0, y0, px, n=60, m=None):
    """A north-up raster whose top-left corner is (x0, y0) in the CRS, n x m pixels of px."""
    import rasterio
    from rasterio.transform import Affine

    m = m or n
    z = (300 + 50 * np.sin(np.arange(n * m).reshape(n, m) / 40.0)).astype(np.float32)
    with rasterio.open(path, "w", driver="GTiff", width=m, height=n, count=1, dtype="float32",
                       crs=crs, transform=Affine(px, 0, x0, 0, -px, y0)) as ds:
        ds.write(z, 1)


@pytest.mark.parametrize("lat", [60.2, -35.0])
def test_web_mercator_is_planned_in_ground_units(tmp_path, lat):
    from fdsjax import Terrain

    X0, Y0 = merc(10.0, lat)
    px, n = 200.0, 60
    write(tmp_path / "m.tif", "EPSG:3857", X0, Y0, px, n)
    t = Terrain.from_raster(tmp_path / "m.tif", unit="km")
    # The raster's centre (pixel centres) and its point scale there, in closed form:
    # ground metres per EPSG:3857 metre = R cos(lat) / A, the same east-west and north-south.
    Xsw, Ysw = X0 + px / 2, Y0 - (n - 0.5) * px
    Yc = Ysw + (n - 1) / 2 * px
    k = R * math.cos(math.radians(merc_inv(0.0, Yc)[1])) / A
    assert float(t.dx) == pytest.approx(px * k / 1000, rel=1e-6)
    assert float(t.dy) == pytest.approx(px * k / 1000, rel=1e-6)
    # Local points -> lon/lat: the closed-form inverse of X = Xsw + x/k, Y = Ysw + y/k.
    rng = np.random.default_rng(0)
    xy = rng.uniform(0, (n - 1) * px * k / 1000, size=(50, 2))
    want = np.stack(merc_inv(Xsw + xy[:, 0] * 1000 / k, Ysw + xy[:, 1] * 1000 / k), -1)
    got = t.georef.local_to_lonlat(xy)
    np.testing.assert_allclose(got, want, atol=1e-7, rtol=0)  # ~1 cm
    np.testing.assert_allclose(t.georef.lonlat_to_local(want), xy, atol=1e-5, rtol=0)
    # Local km are ground km near the centre (within 2 km: the scale changes by < 0.1 %).
    c = np.array([(n - 1) * px * k / 2000] * 2)
    a = c + rng.uniform(-2, 2, size=(30, 2))
    b = c + rng.uniform(-2, 2, size=(30, 2))
    ground = haversine(t.georef.local_to_lonlat(a), t.georef.local_to_lonlat(b)) / 1000
    np.testing.assert_allclose(np.linalg.norm(a - b, axis=1), ground, rtol=1e-3)
    # terrain.tif reads back the same grid and geo-reference (so plan.json's lon/lat and the
    # WPL missions of a plan folder map back the same).
    t.to_geotiff(tmp_path / "terrain.tif", unit="km")
    back = Terrain.from_raster(tmp_path / "terrain.tif")
    assert back.georef == t.georef
    assert all(float(getattr(back, f)) == float(getattr(t, f)) for f in ("x0", "y0", "dx", "dy"))


def test_a_scenario_in_web_mercator_measures_on_the_ground(tmp_path):
    """Lon/lat points 3 km apart on the ground are 3 km apart in the plan's frame, and map
    back to their own lon/lat; no scale warning (true at the centre, 12 km across)."""
    import fdsjax

    X0, Y0 = merc(10.0, 60.2)
    write(tmp_path / "m.tif", "EPSG:3857", X0, Y0, 200.0)
    lon0, lat0 = merc_inv(X0 + 6000.0, Y0 - 6000.0)
    dlat = math.degrees(3000.0 / R)
    pts = [[lon0, lat0 - dlat / 2], [lon0, lat0 + dlat / 2]]
    s = fdsjax.Scenario.from_dict({
        "name": "merc", "unit": "km", "terrain": {"source": str(tmp_path / "m.tif")},
        "uav": [{"lonlat": pts[0], "agl": 0.1, "max_range": 100, "speed": [50, 100],
                 "max_time": 2, "payload": 1}],
        "target": [{"lonlat": pts[1], "agl": 0.1}]})
    u, g = s.starts()[0], s.target_positions()[0]
    assert np.linalg.norm(g[:2] - u[:2]) == pytest.approx(3.0, rel=1e-4)
    np.testing.assert_allclose(s.terrain.georef.local_to_lonlat(np.stack([u[:2], g[:2]])), pts,
                               atol=1e-8)
    assert not [w for w in s.warnings if w.startswith("terrain:")]


def test_utm_keeps_its_metres(tmp_path):
    """A true-scale CRS (UTM, 0.9996 at its central meridian) is read in its own metres."""
    from fdsjax import Terrain

    write(tmp_path / "u.tif", "EPSG:32632", 500000.0, 6700000.0, 100.0)
    t = Terrain.from_raster(tmp_path / "u.tif", unit="km")
    assert float(t.dx) == np.float32(0.1) and float(t.dy) == np.float32(0.1)
    assert t.georef.local_to_crs[0] == pytest.approx(1000.0, rel=0, abs=1e-9)
