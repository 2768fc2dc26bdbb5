"""Scenario points in lon/lat, in the raster's CRS or above ground; longitudes normalised.

The reference is the raster itself, read with rasterio: a grid node's lon/lat (or CRS
coordinates) from the file's own transform, its height from the band. fdsjax's local frame
puts the south-west pixel centre at (0, 0) with rows south to north, so node (row r, col c)
of an ny-row raster sits at (c·dx, (ny − 1 − r)·dy).
"""

from __future__ import annotations

from importlib import resources

import numpy as np
import pytest
import rasterio
from rasterio.transform import Affine

from fdsjax import Scenario, ScenarioError
from fdsjax._terrain import Terrain, normalise_lon


def _builtin_path():
    return str(resources.files("fdsjax") / "data" / "jacksboro_fault_dem.tif")


def _node(path, r, c):
    """(lon or X, lat or Y), height in metres and raster rows of node (r, c), read by rasterio."""
    with rasterio.open(path) as src:
        X, Y = src.xy(r, c)  # pixel centre
        h = float(src.read(1)[r, c])
        return (X, Y), h, src.height


def _scenario(terrain, uav, target, **extra):
    d = {
        "unit": "km",
        "terrain": terrain,
        "uav": [{"max_range": 500, "speed": [40, 120], "max_time": 5, "payload": 1, **uav}],
        "target": [target],
        **extra,
    }
    return Scenario.from_dict(d)


@pytest.mark.parametrize("lon_turn", [0.0, 360.0, -360.0])
def test_lonlat_and_agl_place_points_on_the_builtin_dem(lon_turn):
    path = _builtin_path()
    (lon_u, lat_u), h_u, ny = _node(path, 300, 40)
    (lon_t, lat_t), h_t, _ = _node(path, 20, 310)
    s = _scenario(
        {"source": "builtin"},
        {"lonlat": [lon_u + lon_turn, lat_u], "agl": 0.15},
        {"lonlat": [lon_t, lat_t], "z": 1.3},
        radar=[{"lonlat": [lon_t, lat_u], "agl": 0.0, "radius": 2.0}],
        nofly=[{"lonlat": [lon_u, lat_t], "radius": 1.0, "height": 2.0}],
    )
    t = s.terrain
    xs, ys = t.xs(), t.ys()
    np.testing.assert_allclose(s.uavs[0].start[:2], [xs[40], ys[ny - 1 - 300]], atol=1e-6)
    np.testing.assert_allclose(s.uavs[0].start[2], h_u / 1000.0 + 0.15, atol=1e-5)
    np.testing.assert_allclose(s.targets[0].position, [xs[310], ys[ny - 1 - 20], 1.3], atol=1e-6)
    np.testing.assert_allclose(s.radars[0].center[:2], [xs[310], ys[ny - 1 - 300]], atol=1e-6)
    (_, _), h_r, _ = _node(path, 300, 310)
    np.testing.assert_allclose(s.radars[0].center[2], h_r / 1000.0, atol=1e-5)
    np.testing.assert_allclose(s.nofly[0].center, [xs[40], ys[ny - 1 - 20]], atol=1e-6)
    assert s.radars[0].k == 2.0


def test_crs_xy_on_a_projected_raster(tmp_path):
    """UTM raster: crs_xy is in the CRS's metres, the scenario in km."""
    rng = np.random.default_rng(3)
    z = rng.uniform(100, 300, size=(30, 40)).astype(np.float32)
    path = tmp_path / "utm.tif"
    with rasterio.open(path, "w", driver="GTiff", width=40, height=30, count=1, dtype="float32",
                       transform=Affine(50.0, 0, 500_000.0, 0, -50.0, 4_000_000.0),
                       crs="EPSG:32616") as dst:
        dst.write(z, 1)
    (X, Y), h, ny = _node(path, 25, 5)
    (X2, Y2), _, _ = _node(path, 3, 35)
    s = _scenario({"source": str(path)}, {"crs_xy": [X, Y], "agl": 0.05},
                  {"crs_xy": [X2, Y2], "agl": 0.1})
    np.testing.assert_allclose(s.uavs[0].start, [5 * 0.05, (ny - 1 - 25) * 0.05, h / 1000 + 0.05],
                               atol=1e-6)
    np.testing.assert_allclose(s.targets[0].position[:2], [35 * 0.05, (ny - 1 - 3) * 0.05], atol=1e-6)
    # The same raster's points by lon/lat (through PROJ) land on the same local point.
    ll = s.terrain.georef.local_to_lonlat(np.array(s.uavs[0].start[:2]))
    s2 = _scenario({"source": str(path)}, {"lonlat": list(ll), "agl": 0.05},
                   {"crs_xy": [X2, Y2], "agl": 0.1})
    np.testing.assert_allclose(s2.uavs[0].start, s.uavs[0].start, atol=1e-6)


def test_raster_numbered_past_180_degrees(tmp_path):
    """A geographic raster 179.5..180.5 E: lon −179.8 is inside it, and comes back as −179.8."""
    z = np.full((11, 11), 50.0, dtype=np.float32)
    path = tmp_path / "dateline.tif"
    with rasterio.open(path, "w", driver="GTiff", width=11, height=11, count=1, dtype="float32",
                       transform=Affine(0.1, 0, 179.45, 0, -0.1, 10.55), crs="EPSG:4326") as dst:
        dst.write(z, 1)
    s = _scenario({"source": str(path)}, {"lonlat": [-179.8, 10.0], "agl": 0.1},
                  {"lonlat": [179.7, 10.2], "agl": 0.1})
    t = Terrain.from_raster(path, unit="km")
    xmin, xmax, _, _ = t.extent
    x = s.uavs[0].start[0]
    assert xmin <= x <= xmax
    # 180.2 E is 7/10 of the way from 179.5 to 180.5.
    np.testing.assert_allclose((x - xmin) / (xmax - xmin), 0.7, atol=1e-9)
    ll = t.georef.local_to_lonlat(np.array([s.uavs[0].start[:2], s.targets[0].position[:2]]))
    np.testing.assert_allclose(ll, [[-179.8, 10.0], [179.7, 10.2]], atol=1e-9)


def test_normalise_lon():
    np.testing.assert_allclose(normalise_lon([0, 180, -180, 359.5, -190, 540]),
                               [0, -180, -180, -0.5, 170, -180])


def test_agl_needs_the_terrain_and_a_georef():
    d = {"unit": "km", "terrain": {"source": "flat", "fit_box": [0, 10, 0, 10]},
         "uav": [{"xy": [1, 1], "agl": 0.1, "max_range": 50, "speed": [1, 2], "max_time": 5,
                  "payload": 1}],
         "target": [{"xy": [9, 9], "agl": 0.1}]}
    s = Scenario.from_dict(d)
    assert s.uavs[0].start == (1.0, 1.0, 0.1)
    with pytest.raises(ScenarioError, match=r"uav\[0\]\.agl: needs the terrain"):
        Scenario.from_dict(d, load_terrain=False)


def _utm_raster(tmp_path, *, nodata_cols=0):
    """60 x 80 pixels of 50 m in UTM 33N; with ``nodata_cols``, its western columns nodata."""
    z = np.random.default_rng(5).uniform(200, 400, size=(60, 80)).astype(np.float32)
    if nodata_cols:
        z[:, :nodata_cols] = -32768
    path = tmp_path / "utm33.tif"
    with rasterio.open(path, "w", driver="GTiff", width=80, height=60, count=1, dtype="float32",
                       transform=Affine(50.0, 0, 400_000.0, 0, -50.0, 5_300_000.0),
                       crs="EPSG:32633", nodata=-32768 if nodata_cols else None) as dst:
        dst.write(z, 1)
    return path


@pytest.mark.parametrize("frame", ["EPSG:3857", "EPSG:32632", "EPSG:4326"])
def test_crs_xy_in_the_frames_crs(tmp_path, frame):
    """[frame] crs: crs_xy points in another CRS land where the raster's own numbers put them."""
    from rasterio.warp import transform

    path = _utm_raster(tmp_path)
    (X, Y), h, ny = _node(path, 40, 10)
    (X2, Y2), _, _ = _node(path, 5, 70)
    (a,), (b,) = transform("EPSG:32633", frame, [X], [Y])
    (a2,), (b2,) = transform("EPSG:32633", frame, [X2], [Y2])
    s = _scenario({"source": str(path)}, {"crs_xy": [a, b], "agl": 0.05},
                  {"crs_xy": [a2, b2], "agl": 0.1}, frame={"crs": frame})
    np.testing.assert_allclose(s.uavs[0].start, [10 * 0.05, (ny - 1 - 40) * 0.05, h / 1000 + 0.05],
                               atol=1e-6)
    np.testing.assert_allclose(s.targets[0].position[:2], [70 * 0.05, (ny - 1 - 5) * 0.05], atol=1e-6)


def test_a_crs_xy_point_off_the_raster_says_which_crs_it_was_read_in(tmp_path):
    path = _utm_raster(tmp_path)
    (X2, Y2), _, _ = _node(path, 5, 70)
    # Web Mercator numbers of the same place, read as UTM: far off the raster.
    with pytest.raises(ScenarioError) as e:
        _scenario({"source": str(path)}, {"crs_xy": [1.52e6, 6.07e6], "agl": 0.05},
                  {"crs_xy": [X2, Y2], "agl": 0.1})
    msg = str(e.value)
    assert "uav[0].start" in msg and "is outside the terrain" in msg
    assert "crs_xy points are read in the raster's CRS (EPSG:32633)" in msg
    for bad, words in [("EPSG:999999", "EPSG code is unknown"), (3857, "expected")]:
        with pytest.raises(ScenarioError, match="frame.crs") as e:
            _scenario({"source": str(path)}, {"crs_xy": [X2, Y2], "agl": 0.05},
                      {"crs_xy": [X2, Y2], "agl": 0.1}, frame={"crs": bad})
        assert words in str(e.value)


def test_agl_over_a_filled_nodata_cell_is_noted(tmp_path):
    """A point given by agl over nodata (sea stored as nodata, a void) has a guessed ground:
    the scenario's warnings say so; a point over valid cells earns no note."""
    path = _utm_raster(tmp_path, nodata_cols=20)
    (Xs, Ys), _, ny = _node(path, 30, 8)     # in the nodata columns
    (Xl, Yl), h, _ = _node(path, 30, 50)     # on valid ground
    with rasterio.open(path) as src:          # the filled ground: the nearest valid cell's
        coast = float(src.read(1)[30, 20]) / 1000
    s = _scenario({"source": str(path)}, {"crs_xy": [Xs, Ys], "agl": 0.1},
                  {"crs_xy": [Xl, Yl], "agl": 0.1})
    np.testing.assert_allclose(s.uavs[0].start[2], coast + 0.1, atol=1e-5)
    notes = [w for w in s.warnings if "over nodata" in w]
    assert len(notes) == 1 and notes[0].startswith("uav[0].start: agl = 0.1 over nodata")
    # The same place given by absolute z: no guess to note.
    s = _scenario({"source": str(path)}, {"crs_xy": [Xs, Ys], "z": 0.6},
                  {"crs_xy": [Xl, Yl], "agl": 0.1})
    assert not [w for w in s.warnings if "over nodata" in w]


def test_crs_xy_in_a_utm_frame_over_the_builtin_degrees_dem():
    """A geographic raster (the built-in DEM, EPSG:4326) with points in UTM 16N metres."""
    from rasterio.warp import transform

    path = _builtin_path()
    (lon, lat), h, ny = _node(path, 300, 40)
    (X,), (Y,) = transform("EPSG:4326", "EPSG:32616", [lon], [lat])
    (lon2, lat2), _, _ = _node(path, 20, 310)
    (X2,), (Y2,) = transform("EPSG:4326", "EPSG:32616", [lon2], [lat2])
    s = _scenario({"source": "builtin"}, {"crs_xy": [X, Y], "agl": 0.15},
                  {"crs_xy": [X2, Y2], "z": 1.3}, frame={"crs": "EPSG:32616"})
    t = s.terrain
    np.testing.assert_allclose(s.uavs[0].start[:2], [t.xs()[40], t.ys()[ny - 1 - 300]], atol=1e-6)
    np.testing.assert_allclose(s.targets[0].position[:2], [t.xs()[310], t.ys()[ny - 1 - 20]],
                               atol=1e-6)
