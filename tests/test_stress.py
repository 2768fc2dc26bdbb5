"""The stress harness (benchmarks/bench_stress.py) itself: its generators and its result rows.

One tiny generated case per class (2 UAVs, 2 mission points, 1 radar, 1 no-fly zone; the
single route 1 UAV and 1 cylinder; 1 key point, 16 samples, one generation, as
tests/test_hard_scenarios.py) validates, plans through `fdsjax.cli.main` and `fdsjax verify`
in this process, and its row is what the files say.
"""

from __future__ import annotations

import copy
import json
import math
import re
import sys

import numpy as np
import pytest
from _load import ROOT

sys.path.insert(0, str(ROOT / "benchmarks"))
import bench_stress as bench  # a script: its dataclasses need a real module

TINY = {
    "geo": lambda: bench.gen_geo("builtin", 3, tiny=True),
    "geo-utm": lambda: bench.gen_geo("utm", 3, tiny=True),
    "swarm": lambda: bench.gen_swarm(2, 4, tiny=True),
    "tight": lambda: bench.gen_tight("corridor", 5, tiny=True),
    "single": lambda: bench.gen_single(6, tiny=True),
}


def test_generators_are_seeded_and_valid(tmp_path):
    import fdsjax

    for name, make in TINY.items():
        a, b = make(), make()
        assert bench.toml_text(a.scenario) == bench.toml_text(b.scenario), name
        d = tmp_path / name
        d.mkdir()
        for fname, writer in a.files.items():
            writer(d / fname)
        (d / "scenario.toml").write_text(bench.toml_text(a.scenario))
        s = fdsjax.load_scenario(d / "scenario.toml")
        assert s.n_uavs == s.n_targets == len(a.scenario["uav"]), name
    assert bench.toml_text(bench.gen_swarm(2, 4, tiny=True).scenario) != \
        bench.toml_text(bench.gen_swarm(2, 5, tiny=True).scenario)


def test_valleys_and_slopes():
    """Starts are picked among the lowest fifth of cells, mission points among the steepest."""
    ras = bench.Raster(bench.DEM)
    rng = np.random.default_rng(0)
    low = ras.pick(rng, 5, (0.7, 0.95), (0.1, 0.9), by="valley", spacing_km=1.0)
    steep = ras.pick(rng, 5, (0.05, 0.3), (0.1, 0.9), by="slope", spacing_km=1.0)
    band = ras.z[int(0.7 * 343):int(0.95 * 343), int(0.1 * 402):int(0.9 * 402)]
    assert all(ras.z[c] <= np.quantile(band, 0.2) for c in low)
    sband = ras.slope[int(0.05 * 343):int(0.3 * 343), int(0.1 * 402):int(0.9 * 402)]
    assert all(ras.slope[c] >= np.quantile(sband, 0.8) for c in steep)
    pts = [ras.km_xy(*c) for c in low]
    assert min(np.linalg.norm(p - q) for i, p in enumerate(pts) for q in pts[:i]) >= 1.0


def test_tight_edge_points_are_just_outside():
    c = bench.gen_tight("edge", 0)
    (r0, *_), (z0, *_) = c.scenario["radar"], c.scenario["nofly"]
    t0, t1 = (np.array(t["xy"]) for t in c.scenario["target"])
    assert math.isclose(np.linalg.norm(t0 - r0["xy"]), 1.02 * r0["radius"], rel_tol=1e-9)
    assert math.isclose(np.linalg.norm(t1 - z0["xy"]), 1.02 * z0["radius"], rel_tol=1e-9)
    counts = {(len(k.scenario["radar"]), len(k.scenario["nofly"]))
              for k in (bench.gen_tight(v, 1) for v in ("corridor", "edge", "blocked", "overlap"))}
    assert counts == {bench._TIGHT_COUNTS}  # one compiled shape for the whole class


@pytest.mark.parametrize("name", ["geo", "swarm", "tight", "single"])
def test_a_tiny_case_per_class_plans_and_verifies(name, tmp_path):
    case = TINY[name]()
    row = bench.run_case(case, tmp_path, {}, timeout=None, ompl_time=None, seed=0,
                         cli=bench.cli_inprocess)
    assert row["exit"] in (0, 3), row
    assert not row["traceback"] and not row["safety"] and row["nonfinite"] is False, row
    assert row["verify_agrees"], row
    doc = json.loads((tmp_path / case.name / "plan" / "plan.json").read_text())
    assert row["verdict"] == ("FEASIBLE" if doc["feasible"] else "INFEASIBLE")
    lengths = [r["length"] for r in doc["routes"]]
    assert row["length"] == pytest.approx(sum(lengths))
    straight = sum(np.linalg.norm(np.subtract(r["trajectory"][-1], r["trajectory"][0]))
                   for r in doc["routes"])
    assert row["ratio_straight"] == pytest.approx(sum(lengths) / straight)
    assert row["ratio_straight"] >= 1 - 1e-6
    if name == "single":
        # Any route is at least the 2-D floor around the cylinders (flat ground).
        assert row["ratio_floor"] >= 1 - 1e-6
    assert set(row["stages"]) >= {"pairs"}


def test_a_traceback_is_a_safety_finding(tmp_path, monkeypatch):
    """An exception out of the CLI is recorded as exit 1, a traceback and a SAFETY row."""
    from fdsjax import cli

    def boom(args):
        raise RuntimeError("boom")

    monkeypatch.setattr(cli, "main", boom)
    row = bench.run_case(TINY["single"](), tmp_path, {}, timeout=None, ompl_time=None, seed=0,
                         cli=bench.cli_inprocess)
    assert row["exit"] == 1 and row["traceback"] and row["safety"]
    assert "RuntimeError: boom" in row["error"][-1]


def test_a_lonlat_point_off_the_terrain_is_named_in_lonlat():
    """A point outside a geo-referenced terrain is reported with its lon/lat and the terrain's
    lon/lat span (a lonlat user never wrote the local x, y), and [lat, lon] earns a hint."""
    import fdsjax

    d = bench.gen_geo("builtin", 0, tiny=True).scenario
    d["target"][0]["lonlat"] = [-83.5, 36.6]             # east of the DEM
    d["target"][1]["lonlat"] = [36.6, -84.2]             # latitude and longitude swapped
    with pytest.raises(fdsjax.ScenarioError) as e:
        fdsjax.Scenario.from_dict(d)
    msg = str(e.value)
    line0 = next(s for s in msg.splitlines() if "target[0]" in s)
    line1 = next(s for s in msg.splitlines() if "target[1]" in s)
    # The builtin DEM's pixel-centre span (fdsjax/data: lon -84.41375 + 0.5 px .. -84.0779 - 0.5 px).
    assert "as lon/lat [-83.5, 36.6], where the terrain spans lon [-84.4133, -84.0783], " \
        "lat [36.4467, 36.7325]" in line0
    assert "swapped" not in line0
    assert "as lon/lat [36.6, -84.2]" in line1 and "longitude and latitude swapped?" in line1
    # crs_xy in UTM metres on the degrees raster: no lon/lat to give (latitude 4e6), so the
    # raster CRS's numbers, as written, beside its span.
    d["target"][1] = {"crs_xy": [230000.0, 4050000.0], "agl": 0.25}
    with pytest.raises(fdsjax.ScenarioError) as e:
        fdsjax.Scenario.from_dict(d)
    line1 = next(s for s in str(e.value).splitlines() if "target[1]" in s)
    assert "in EPSG:4326 (degrees) [230000, 4050000], where the terrain spans " \
        "[-84.413333, -84.078333] x [36.446667, 36.7325]" in line1 and "lon/lat" not in line1
    # A terrain without a CRS keeps the local message alone.
    flat = copy.deepcopy(bench.gen_single(0, tiny=True).scenario)
    flat["target"][0]["position"] = [150.0, 30.0, 1.0]
    with pytest.raises(fdsjax.ScenarioError) as e:
        fdsjax.Scenario.from_dict(flat)
    assert "is outside the terrain" in str(e.value) and "lon/lat" not in str(e.value)


def test_error_lines_pick_what_a_user_reads():
    """fdsjax's own error lines first; for an abort, XLA's fatal log lines, not the C++ stack."""
    abort = ("[1/3] pair planning\nE1214 14:33:30.8 rendezvous.cc:116] waiting\n"
             "F1214 14:34:10.8 rendezvous.cc:161] Termination timeout for `all reduce`\n"
             "*** Check failure stack trace: ***\n    @     0x7f  (unknown)\n")
    assert bench._error_lines(abort) == ["F1214 14:34:10.8 rendezvous.cc:161] Termination timeout "
                                         "for `all reduce`"]
    bad = "fdsjax: error: x.toml: 1 problem in scenario:\n  - uav[0].speed: bad\n"
    assert bench._error_lines(bad) == ["fdsjax: error: x.toml: 1 problem in scenario:",
                                       "  - uav[0].speed: bad"]


def _raster(path, crs, lon, lat, px, n=60):
    import rasterio
    from rasterio.transform import Affine
    from rasterio.warp import transform

    X, Y = transform("EPSG:4326", crs, [lon], [lat])
    z = (300 + 50 * np.sin(np.arange(n * n).reshape(n, n) / 40.0)).astype(np.float32)
    with rasterio.open(path, "w", driver="GTiff", width=n, height=n, count=1, dtype="float32",
                       crs=crs, transform=Affine(px, 0, X[0], 0, -px, Y[0])) as ds:
        ds.write(z, 1)


def test_a_raster_off_true_scale_earns_a_warning(tmp_path):
    """Web Mercator metres are 1/cos(lat) ground metres. The local frame is scaled to ground
    units at the raster's centre (tests/test_true_scale.py), so a 12 km raster at 60 N is
    true to scale throughout and earns no warning; a 300 km one (60 x 5 km pixels) is off by
    ~4 % at its corners (the scale changes as 1/cos(lat); checked against the spherical
    great-circle distance of two lon/lat points near the corner), and warns. UTM and a
    fit_box scenario (nominal units on purpose) do not."""
    import math
    import re

    import fdsjax

    def scen(src, extra=None, at=(1.0, 1.0)):
        return fdsjax.Scenario.from_dict({
            "name": "scale", "unit": "km", "terrain": {"source": str(src), **(extra or {})},
            "uav": [{"xy": list(at), "agl": 0.1, "max_range": 1000, "speed": [50, 100],
                     "max_time": 20, "payload": 1}],
            "target": [{"xy": [at[0] + 4.0, at[1] + 4.0], "agl": 0.1}]})

    _raster(tmp_path / "merc.tif", "EPSG:3857", 10.0, 60.2, 200.0)
    assert not [w for w in scen(tmp_path / "merc.tif").warnings if w.startswith("terrain:")]
    _raster(tmp_path / "big.tif", "EPSG:3857", 10.0, 61.5, 5000.0)
    s = scen(tmp_path / "big.tif", at=(10.0, 10.0))
    (w,) = [w for w in s.warnings if w.startswith("terrain:")]
    geo = s.terrain.georef
    xmin, xmax, ymin, ymax = s.terrain.extent
    corner = re.search(r"at the terrain's (\S+)-(\S+) corner", w)
    y = {"south": ymin, "north": ymax}[corner.group(1)]
    x = {"west": xmin + 3.0, "east": xmax}[corner.group(2)]
    (lo0, la0), (lo1, _) = geo.local_to_lonlat(np.array([[x - 3.0, y], [x, y]]))
    ground = 2 * 6371.0088 * math.asin(math.sqrt(
        math.cos(math.radians(la0)) ** 2 * math.sin(math.radians(lo1 - lo0) / 2) ** 2))
    said = float(re.search(r"1 km of the local frame is ([0-9.]+) km on the ground", w).group(1))
    assert "EPSG:3857" in w and said == pytest.approx(ground / 3.0, abs=0.005)
    assert abs(said - 1) > 0.02  # off by more than the tolerance at that corner
    _raster(tmp_path / "utm.tif", "EPSG:32632", 9.0, 60.2, 100.0)
    assert not [w for w in scen(tmp_path / "utm.tif").warnings if w.startswith("terrain:")]
    boxed = scen(tmp_path / "big.tif", {"fit_box": [0, 12, 0, 12]})
    assert not [w for w in boxed.warnings if w.startswith("terrain:")]


def test_a_timeout_is_a_row_not_a_crash():
    """A CLI call past --timeout comes back as text (subprocess gives bytes) and exit None."""
    import os

    rc, out, err, _ = bench.cli_subprocess(["--version"], dict(os.environ), 0.001)
    assert rc is None and isinstance(out, str) and "timed out after 0.001 s" in err


def test_heights_in_the_wrong_unit_and_terrain_guesses_are_warned(tmp_path):
    """Round 11's users' variations: a km scenario with its altitudes written in metres
    (z = 600 plans 600 km up) is valid but warned, naming each point and its height above
    the ground (600 - the DEM's height there, bilinear by hand from the raster's four
    nodes); the terrain's guesses (an undeclared -9999 nodata value, heights read as metres
    under a feet CRS) are the scenario's warnings; terrain.height_unit is checked."""
    import rasterio
    from rasterio.transform import Affine

    import fdsjax

    d = copy.deepcopy(bench.gen_tight("corridor", 0, tiny=True).scenario)
    del d["airspace"]  # a max_agl band refuses such a point outright (a clear error)
    assert not [w for w in fdsjax.Scenario.from_dict(d).warnings if "wide" in w]
    d["uav"][0] = {**d["uav"][0], "z": 600.0}
    del d["uav"][0]["agl"]
    (w,) = [w for w in fdsjax.Scenario.from_dict(d).warnings if "higher above the ground" in w]
    x, y = d["uav"][0]["xy"]
    with rasterio.open(bench.DEM) as ds:  # the DEM's own bilinear height, local km frame
        z = ds.read(1).astype(float)[::-1] / 1000
        s = fdsjax.Scenario.from_dict(d)
        dx, dy = float(s.terrain.dx), float(s.terrain.dy)
    j, i = x / dx, y / dy
    j0, i0 = int(j), int(i)
    fj, fi = j - j0, i - i0
    g = ((1 - fi) * ((1 - fj) * z[i0, j0] + fj * z[i0, j0 + 1])
         + fi * ((1 - fj) * z[i0 + 1, j0] + fj * z[i0 + 1, j0 + 1]))
    said = float(re.search(r"uav\[0\]\.start ([0-9.]+)", w).group(1))
    assert said == pytest.approx(600.0 - g, abs=0.05) and "metres written in a km scenario" in w
    assert "target[" not in w

    # A State Plane raster in US feet (EPSG:2264, North Carolina) holding -9999 for no data, declaring neither.
    n = 40
    zf = np.full((n, n), 1000.0, np.float32)
    zf[5:9, 5:9] = -9999.0
    with rasterio.open(tmp_path / "ft.tif", "w", driver="GTiff", width=n, height=n, count=1,
                       dtype="float32", crs="EPSG:2264",
                       transform=Affine(500.0, 0, 2_000_000.0, 0, -500.0, 700_000.0)) as ds:
        ds.write(zf, 1)
    km = n * 500 * 0.3048006 / 1000
    scen = {"name": "ft", "unit": "km", "terrain": {"source": str(tmp_path / "ft.tif")},
            "uav": [{"xy": [1.0, 1.0], "agl": 0.1, "max_range": 100, "speed": [50, 100],
                     "max_time": 2, "payload": 1}],
            "target": [{"xy": [km - 1, km - 1], "agl": 0.1}]}
    s = fdsjax.Scenario.from_dict(scen)
    notes = [w for w in s.warnings if w.startswith("terrain: ")]
    assert any("holds -9999 in 16 cell(s): taken as nodata" in w for w in notes)
    assert any("US survey foot" in w and "height_unit = 'ft'" in w for w in notes)
    assert float(s.terrain.z.min()) == pytest.approx(1.0)  # filled: 1000 "m", no -9.999 km pit
    s = fdsjax.Scenario.from_dict({**scen, "terrain": {**scen["terrain"], "height_unit": "us-ft"}})
    assert float(s.terrain.z.min()) == pytest.approx(1000 * 1200 / 3937 / 1000, rel=1e-6)
    assert not [w for w in s.warnings if "height unit" in w]
    for bad, msg in (({"height_unit": "feet!"}, "terrain.height_unit: must be one of 'm', "),
                     ({"source": "builtin", "height_unit": "ft"}, "terrain.height_unit: only for")):
        with pytest.raises(fdsjax.ScenarioError, match=msg):
            fdsjax.Scenario.from_dict({**scen, "terrain": {**scen["terrain"], **bad}})


def test_a_point_in_the_rasters_edge_pixel_is_on_the_terrain(tmp_path):
    """The grid's extent is its pixel centres; the raster covers half a pixel more. A mission
    point at the north edge pixel's centre given in lon/lat (7 decimals, as the harness and
    most tools write) used to land ~1e-8 km north of the extent and be refused as outside
    the terrain; one in the outer half pixel is moved onto the edge (warned), one beyond it
    is still refused. The UTM northings come from the raster's transform (rasterio)."""
    import rasterio
    from rasterio.warp import transform as warp

    import fdsjax

    case = bench.gen_geo("utm", 2, tiny=True)
    case.files["terrain.tif"](tmp_path / "terrain.tif")
    with rasterio.open(tmp_path / "terrain.tif") as ds:
        tf, crs, (rows, cols) = ds.transform, ds.crs, ds.shape
    north = tf.f + 0.5 * tf.e            # the north pixel centres' northing
    south = tf.f + (rows - 0.5) * tf.e   # the local frame's y = 0
    east = tf.c + (cols / 2) * tf.a
    d = copy.deepcopy(case.scenario)
    d["terrain"]["source"] = str(tmp_path / "terrain.tif")

    def at(northing):
        lon, lat = warp(crs, "EPSG:4326", [east], [northing])
        return [round(float(lon[0]), 7), round(float(lat[0]), 7)]

    ymax = (north - south) / 1000
    for off_px, moved in ((0.0, False), (0.4, True)):
        d["target"][0]["lonlat"] = at(north + off_px * abs(tf.e))
        s = fdsjax.Scenario.from_dict(d)
        assert s.targets[0].position[1] == pytest.approx(ymax, abs=1e-6)  # float32 dy
        notes = [w for w in s.warnings if w.startswith("target[0].position:")]
        assert len(notes) == int(moved)
        if moved:
            said = float(re.search(r"is ([0-9.e-]+) outside", notes[0]).group(1))
            assert said == pytest.approx(0.4 * abs(tf.e) / 1000, rel=0.01)
    d["target"][0]["lonlat"] = at(north + 0.6 * abs(tf.e))
    with pytest.raises(fdsjax.ScenarioError, match=r"target\[0\]\.position: .* is outside the terrain"):
        fdsjax.Scenario.from_dict(d)


def test_every_variant_is_a_valid_scenario(tmp_path):
    """The variant class (`--variants`): each generates a scenario that validates, with its
    3 UAVs, and the guesses it is there to provoke named among its warnings."""
    import fdsjax

    warned = {"var-south-int16": "holds -32768 in 40 cell(s)",
              "var-nodata-unflagged": "holds -9999 in", "var-nodata-f32min": "holds -3.4028235e+38",
              "var-nodata-region": "21600 nodata cell(s) (24 % of the raster) filled from the "
                                   "nearest valid cell, some 45 cells from one",
              "var-nodata-lake": "nodata cell(s) ("}
    for case in bench.cases(1, False, variants=True):
        if case.name in ("var-hires10m",) or case.name.startswith("var-big30m"):  # 36x, 196x
            continue
        d = tmp_path / case.name
        d.mkdir()
        for fname, writer in case.files.items():
            writer(d / fname)
        (d / "scenario.toml").write_text(bench.toml_text(case.scenario))
        s = fdsjax.load_scenario(d / "scenario.toml")
        assert s.n_uavs == (32 if case.name == "var-4326-swarm32" else 3), case.name
        notes = [w for w in s.warnings if w.startswith("terrain: ")]
        if case.name in warned:
            assert len(notes) == 1 and warned[case.name] in notes[0], (case.name, notes)
        else:
            assert not notes, (case.name, notes)
        # Round 13's: what each is there to bring (distances by numpy on the scenario's km).
        st = np.array([u.start for u in s.uavs])[:, :2]
        tg = np.array([q.position for q in s.targets])[:, :2]
        if case.name == "var-long-1km":
            assert np.linalg.norm(st[:, None] - tg[None], axis=-1).min() > 100.0
        if case.name == "var-nofly-many":
            assert len(s.nofly) >= 12 and sum(q.radius <= 0.5 for q in s.nofly) >= 10
        if case.name == "var-radar-overlap":
            c = np.array([r.center for r in s.radars])[:, :2]
            r = np.array([r.radius for r in s.radars])
            d = np.linalg.norm(c[:, None] - c[None], axis=-1)
            assert len(s.radars) >= 3 and np.sum(np.triu(d < r[:, None] + r[None], 1)) >= 2
        # Round 15's.
        dist = np.linalg.norm(st[:, None] - tg[None], axis=-1)
        xmin, xmax, _, ymax = s.terrain.extent
        if case.name == "var-short-long":
            assert dist[0].min() < 1.1 and dist.max() > 5.0
        if case.name == "var-edge-points":
            assert np.all(ymax - tg[:, 1] < 2.01 * float(s.terrain.dy))
            assert xmax - st[0, 0] < 3.01 * float(s.terrain.dx)
        if case.name == "var-threat-beside-ends":
            z0, r0 = s.nofly[0], s.radars[0]
            gap = np.hypot(*(st[0] - z0.center)) - z0.radius
            assert gap == pytest.approx(0.15, abs=0.02)
            gap = np.hypot(*(np.array(r0.center[:2]) - tg[1])) - r0.radius  # horizontal
            assert gap == pytest.approx(0.12, abs=0.02)
        if case.name == "var-radar-peak":  # on the highest node of the middle band
            z = np.asarray(s.terrain.z)
            R, C = z.shape
            band = z[R - 1 - int(0.65 * (R - 1)):R - int(0.4 * (R - 1)),
                     int(0.15 * (C - 1)):int(0.85 * (C - 1))]
            at = [z[int(round(r.center[1] / float(s.terrain.dy))),
                    int(round(r.center[0] / float(s.terrain.dx)))] for r in s.radars]
            assert max(at) >= band.max() - 1e-6
        if case.name == "var-utm-offzone":  # scaled to ground metres: about 1.2 % smaller
            assert 0.980 < (xmax - xmin) / 17.94 < 0.995
        if case.name == "var-range-tight":  # 1.03 x each UAV's own straight line (3-D)
            own = [np.linalg.norm(np.subtract(u.start, q.position)) for u, q in
                   zip(s.uavs, s.targets)]
            np.testing.assert_allclose([u.max_range for u in s.uavs], 1.03 * np.array(own),
                                       rtol=2e-3)
        if case.name == "var-metres":
            assert s.unit == "m" and xmax > 1e4 and s.min_separation == 300.0


def test_a_no_fly_zone_under_the_ground_is_warned():
    """nofly height is an absolute altitude (z from 0 to height): 0.2 km over the built-in
    DEM (lowest ground 0.236 km, rasterio's read) restricts nothing and is warned, with a
    lowest ground under it that the raster has; a top above the highest ground is not."""
    import rasterio

    import fdsjax

    d = copy.deepcopy(bench.gen_geo("builtin", 3, tiny=True).scenario)
    with rasterio.open(bench.DEM) as ds:
        zmin, zmax = float(ds.read(1).min()) / 1000, float(ds.read(1).max()) / 1000
    d["nofly"][0]["height"] = 0.2
    (w,) = [w for w in fdsjax.Scenario.from_dict(d).warnings if w.startswith("nofly[0].height")]
    low = float(re.search(r"lowest ([0-9.]+) km", w).group(1))
    assert zmin - 1e-3 <= low <= zmax and "restricts nothing" in w
    d["nofly"][0]["height"] = zmax + 0.01
    assert not [w for w in fdsjax.Scenario.from_dict(d).warnings if w.startswith("nofly[")]


def test_a_very_large_raster_is_warned(tmp_path, monkeypatch):
    """Round 13: a 10000 x 10000 raster loaded and planned without a word, slowly. Above
    `LARGE_RASTER_CELLS` a TerrainWarning names the cell count and what to do (here the limit
    lowered under a 60 x 40 raster's 2400 cells, and raised over it: no warning)."""
    import warnings

    import rasterio
    from rasterio.transform import Affine

    import fdsjax._terrain as T

    tif = tmp_path / "r.tif"
    with rasterio.open(tif, "w", driver="GTiff", width=60, height=40, count=1, dtype="float32",
                       crs="EPSG:32633", transform=Affine(30.0, 0, 5e5, 0, -30.0, 5e6)) as f:
        f.write(np.full((40, 60), 300.0, np.float32), 1)
    for limit, want in ((2399, True), (2400, False)):
        monkeypatch.setattr(T, "LARGE_RASTER_CELLS", limit)
        with warnings.catch_warnings(record=True) as got:
            warnings.simplefilter("always")
            T.Terrain.from_raster(tif)
        msgs = [str(w.message) for w in got if issubclass(w.category, T.TerrainWarning)]
        hit = [m for m in msgs if "2.4e+03 cells (60 x 40)" in m and "crop it" in m]
        assert bool(hit) is want, msgs


def test_the_auxiliary_point_is_turned_out_of_a_threat_next_to_the_start():
    """Round 13 (var-hires10m seed 7): a UAV 0.40 km outside a 2.04 km radar, its mission
    point beyond it; the paper's auxiliary point A (0.68 km ahead toward T) lay inside the
    radar, and every route, its control polygon holding A, stayed inside. A is turned off
    U -> T to the first clear heading; elsewhere it is the paper's, bit for bit. Reference:
    numpy float64 segment-to-centre distances of the leg U -> A."""
    import jax.numpy as jnp

    from fdsjax._domain import AUX_MARGIN, make_domain
    from fdsjax._threats import Threats

    U = np.array([8.65, 4.31, 0.996])
    T = np.array([5.23, 14.37, 1.279])
    off = np.array([0.6833, 0.0, 0.3417])
    kw = dict(pa=jnp.array([0.68, 2.5, 0.56]), aux_offset=jnp.asarray(off), ceiling=2.99,
              min_clearance=0.08, n_key=5)
    radar = Threats.create(radars=[((7.88, 6.61, 1.223), 2.04, 2.04)])
    e = np.r_[(T - U)[:2] / np.linalg.norm((T - U)[:2]), 0.0]
    paper = U + off[0] * e + off[2] * np.array([0, 0, 1.0])

    def leg_gap(a, c, r):  # the leg's closest approach to c, over r
        d = a - U
        u = np.clip((c - U) @ d / (d @ d), 0, 1)
        return np.linalg.norm(U + u * d - c) / r

    assert leg_gap(paper, np.array([7.88, 6.61, 1.223]), 2.04) < 1.0  # the case: A inside
    got = np.asarray(make_domain(jnp.asarray(U), jnp.asarray(T), threats=radar, **kw).aux,
                     np.float64)
    assert leg_gap(got, np.array([7.88, 6.61, 1.223]), 2.04) >= 1.0 + AUX_MARGIN - 1e-6
    np.testing.assert_allclose(np.linalg.norm(got[:2] - U[:2]), off[0], rtol=1e-5)
    assert got[2] == pytest.approx(paper[2], rel=1e-6)
    # Far from the radar (moved 10 km east): the paper's A, exactly as without threats.
    far = Threats.create(radars=[((17.88, 6.61, 1.223), 2.04, 2.04)])
    a1 = make_domain(jnp.asarray(U), jnp.asarray(T), threats=far, **kw).aux
    a0 = make_domain(jnp.asarray(U), jnp.asarray(T), threats=None, **kw).aux
    np.testing.assert_array_equal(np.asarray(a1), np.asarray(a0))
    np.testing.assert_allclose(np.asarray(a0, np.float64), paper, rtol=1e-6)
