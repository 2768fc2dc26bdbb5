"""Plan outputs and the independent verifier.

The plan documents here are built by hand (straight or polyline routes over a flat, a ridge
or the built-in terrain), so every expected number is known independently: analytic
distances and angles, scipy's RegularGridInterpolator for terrain heights, a dense
brute-force sampling for the exact minima, the equirectangular formula applied to the DEM's
own transform (read with rasterio) for longitudes and latitudes, pymavlink for the missions.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest
import rasterio
from scipy.interpolate import RegularGridInterpolator

from fdsjax import Scenario
from fdsjax._contract import SCHEMA, PlanError, check_plan_document, load_plan, plain
from fdsjax._export import MAX_WAYPOINTS, write_outputs
from fdsjax._outdir import atomic_output_dir
from fdsjax._terrain import Terrain
from fdsjax._verify import (
    TerrainGrid,
    _nofly_distance,
    compare_with_reported,
    min_clearance,
    min_separation,
    read_terrain,
    verify_plan,
)

R_KM = 6371.0088
K = 3  # key points: control polygons have K + 3 = 6 vertices


# --------------------------------------------------------------------------- builders


def _scenario_dict() -> dict:
    uav = {"max_range": 200, "speed": [20, 60], "max_time": 10, "payload": 2, "wait": [0, 1]}
    return {
        "name": "export-test",
        "unit": "km",
        "min_separation": 1.0,
        "terrain": {"source": "flat", "height": 0.0, "fit_box": [0, 100, 0, 100]},
        "uav": [dict(uav, start=[10, y, 5]) for y in (20, 50, 80)],
        "target": [{"position": [90, y, 5], "payload": 1} for y in (20, 50, 80)],
        "radar": [{"center": [50, 5, 0], "radius": 8, "k": 8}],
        "nofly": [{"center": [50, 65], "radius": 5, "height": 10}],
        "order": [[0, 1]],
        "planner": {
            "population": 10,
            "generations": 2,
            "groups": 5,
            "key_points": K,
            "max_turn_deg": 60.0,
        },
        "airspace": {"min_clearance": 1.0},
    }


@pytest.fixture(scope="module")
def flat():
    return Scenario.from_dict(_scenario_dict())


def _sample_polyline(ctrl, n: int) -> np.ndarray:
    """n points evenly spaced by arc length along the polygon (ends included)."""
    ctrl = np.asarray(ctrl, dtype=np.float64)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(ctrl, axis=0), axis=1))])
    q = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(q, s, ctrl[:, k]) for k in range(3)], axis=1)


def _turn_reference(ctrl) -> float:
    """Largest 180° - α by arccos of the normalised dot product (the verifier uses atan2)."""
    c = np.asarray(ctrl, dtype=np.float64)
    u, w = c[:-2] - c[1:-1], c[2:] - c[1:-1]
    cos = np.sum(u * w, axis=1) / (np.linalg.norm(u, axis=1) * np.linalg.norm(w, axis=1))
    return float(np.max(180.0 - np.degrees(np.arccos(np.clip(cos, -1, 1)))))


def _heights(terrain: Terrain):
    """A scipy interpolator of the terrain grid, clamped at the edges like Terrain.height."""
    xs, ys = terrain.xs(), terrain.ys()
    rgi = RegularGridInterpolator((ys, xs), np.asarray(terrain.z, dtype=np.float64))

    def h(p):
        p = np.asarray(p, dtype=np.float64)
        q = np.stack([np.clip(p[..., 1], ys[0], ys[-1]), np.clip(p[..., 0], xs[0], xs[-1])], -1)
        return rgi(q)

    return h


def _straight(scen, i, j, n=6):
    return np.linspace(scen.uavs[i].start, scen.targets[j].position, n)


def _route(scen, i, j, ctrl=None, *, speed=40.0, wait=0.5, samples=41, h=None, margin=0.0):
    """One route flown along the polygon `ctrl` at constant speed after `wait`.

    Its reported clearance is the lowest over the samples less `margin` (a planner may
    report conservatively; over real terrain the segments dip between samples).
    """
    ctrl = _straight(scen, i, j) if ctrl is None else np.asarray(ctrl, dtype=np.float64)
    traj = _sample_polyline(ctrl, samples)
    seg = np.linalg.norm(np.diff(traj, axis=0), axis=1)
    h = h or _heights(scen.terrain)
    return {
        "uav": i,
        "target": j,
        "control_points": ctrl.tolist(),
        "trajectory": traj.tolist(),
        "time_h": (wait + np.concatenate([[0.0], np.cumsum(seg)]) / speed).tolist(),
        "length": float(seg.sum()),
        "speed": speed,
        "wait_h": wait,
        "min_terrain_clearance": float(np.min(traj[:, 2] - h(traj))) - margin,
        "max_heading_change_deg": _turn_reference(ctrl),
    }


def _brute_separation(routes) -> float:
    """Smallest distance over a dense common time grid (with every sample time)."""
    best = math.inf
    for a in range(len(routes)):
        for b in range(a + 1, len(routes)):
            ta, tb = np.asarray(routes[a]["time_h"]), np.asarray(routes[b]["time_h"])
            lo, hi = max(ta[0], tb[0]), min(ta[-1], tb[-1])
            if lo > hi:
                continue
            t = np.concatenate([np.linspace(lo, hi, 20001), ta, tb])
            t = t[(t >= lo) & (t <= hi)]
            pa, pb = (
                np.stack([np.interp(t, tt, np.asarray(r["trajectory"])[:, k]) for k in range(3)], 1)
                for tt, r in ((ta, routes[a]), (tb, routes[b]))
            )
            best = min(best, float(np.min(np.linalg.norm(pa - pb, axis=1))))
    return best


def _doc(scen, routes, assignment=None) -> dict:
    n, m = scen.n_uavs, scen.n_targets
    lengths = np.array(
        [
            [np.linalg.norm(np.subtract(t.position, u.start)) for t in scen.targets]
            for u in scen.uavs
        ]
    )
    sep = _brute_separation(routes)
    return {
        "schema": SCHEMA,
        "units": {"length": scen.unit, "time": "h", "speed": f"{scen.unit}/h"},
        "scenario": {
            "name": scen.name,
            "terrain": "terrain.tif",
            "radars": [
                {"center": list(r.center), "radius": r.radius, "k": r.k} for r in scen.radars
            ],
            "nofly": [
                {"center": list(z.center), "radius": z.radius, "height": z.height}
                for z in scen.nofly
            ],
            "uavs": [
                {
                    "start": list(u.start),
                    "max_range": u.max_range,
                    "speed": list(u.speed),
                    "max_time": u.max_time,
                    "payload": u.payload,
                    "wait": list(u.wait),
                }
                for u in scen.uavs
            ],
            "targets": [{"position": list(t.position), "payload": t.payload} for t in scen.targets],
            "order": [list(o) for o in scen.order],
            "min_separation": scen.min_separation,
        },
        "planner": {
            "seed": 0,
            "min_clearance": scen.airspace.min_clearance,
            "max_turn_deg": scen.planner.max_turn_deg,
            "key_points": scen.planner.key_points,
            "population": 10,
        },
        "assignment": assignment if assignment is not None else [r["target"] for r in routes],
        "feasible": True,
        "violations": [],
        "objective": {
            "total": 300.0,
            "distance": 240.0,
            "time": 2.0,
            "penalty": 0.0,
            "exact_optimum": 300.0,
        },
        "routes": routes,
        "pairs": {
            "length": lengths.tolist(),
            "time_h": (lengths / 40).tolist(),
            "fitness": (lengths * 1.1).tolist(),
            "feasible": [[True] * m] * n,
        },
        "min_separation": None if math.isinf(sep) else sep,
        "convergence": {
            "pairs": [5000.0, 900.0, 300.0, 250.0],
            "assignment": [4000.0, 320.0, 300.0, 300.0],
        },
        "timing": {"compile_s": 1.5, "run_s": 0.25},
        "versions": {"fdsjax": "0.1.0", "jax": "0.10.2"},
    }


def _clean(scen) -> dict:
    routes = [
        _route(scen, 0, 0, speed=50.0),
        _route(scen, 1, 1, speed=40.0),
        _route(scen, 2, 2, speed=30.0, wait=1.0),
    ]
    return _doc(scen, routes)


def _write(doc, scen, folder: Path, *, figures=False) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    write_outputs(doc, scen, folder, figures=figures)
    return folder


# --------------------------------------------------------------------------- schema check


def test_clean_document_passes_the_schema(flat):
    assert check_plan_document(_clean(flat)) == []


def test_null_pair_values_are_accepted(flat):
    """A pair without a finite fitness is written as null (never NaN or infinity)."""
    doc = _clean(flat)
    doc["pairs"]["fitness"][0] = [None, 1.0, 2.0]
    assert check_plan_document(doc) == []
    doc["pairs"]["feasible"][1] = [None, True, True]
    assert check_plan_document(doc)[0].startswith("pairs.feasible[1]: expected a row of 3 booleans")


def test_numpy_values_are_accepted(flat):
    doc = _clean(flat)
    doc["routes"][0]["trajectory"] = np.asarray(doc["routes"][0]["trajectory"], np.float32)
    doc["routes"][0]["speed"] = np.float64(50.0)
    doc["assignment"] = np.array(doc["assignment"])
    doc["feasible"] = np.bool_(True)
    assert check_plan_document(doc) == []
    p = plain(doc)
    assert type(p["routes"][0]["trajectory"][0][0]) is float and type(p["feasible"]) is bool


def _set(path, value):
    def f(doc):
        *head, last = path
        node = doc
        for k in head:
            node = node[k]
        if value is _DELETE:
            del node[last]
        else:
            node[last] = value(node[last]) if callable(value) else value

    return f


_DELETE = object()


@pytest.mark.parametrize(
    "mutate, message",
    [
        (_set(["schema"], "fdsjax.plan/0"), "schema: expected 'fdsjax.plan/1'"),
        (_set(["timing"], _DELETE), "timing: missing (required)"),
        (_set(["units", "speed"], "km/s"), "units.speed: expected 'km/h'"),
        (_set(["routes", 1, "time_h"], lambda t: t[:-1]), "routes[1].time_h: expected 41 numbers"),
        (
            _set(["routes", 0, "control_points"], lambda c: c[:-1]),
            "routes[0].control_points: expected 6 rows",
        ),
        (
            _set(["routes", 2, "trajectory", 4], [1.0, 2.0]),
            "routes[2].trajectory[4]: expected a row of 3 numbers",
        ),
        (
            _set(["routes", 1, "trajectory", 3, 2], float("nan")),
            "routes[1].trajectory[3][2]: not finite (nan)",
        ),
        (
            _set(["convergence", "assignment", 2], float("inf")),
            "convergence.assignment[2]: not finite (inf)",
        ),
        (
            _set(["objective", "exact_optimum"], float("-inf")),
            "objective.exact_optimum: not finite",
        ),
        (_set(["pairs", "fitness"], lambda f: f[:2]), "pairs.fitness: expected 3 rows"),
        (
            _set(["pairs", "feasible", 0], [True, 1, True]),
            "pairs.feasible[0]: expected a row of 3 booleans",
        ),
        (_set(["assignment"], [0, 1]), "assignment: expected one target index per UAV (3)"),
        (_set(["assignment", 2], 3), "assignment[2]: 3 is out of range [0, 3)"),
        (_set(["routes", 2, "target"], 1), "routes[2].target: 1, but assignment[2] = 2"),
        (_set(["routes", 2, "uav"], 0), "routes[2].uav: UAV 0 already has a route"),
        (_set(["routes", 0, "time_h", 5], 0.0), "routes[0].time_h: must not decrease"),
        (_set(["routes", 0, "speed"], 0.0), "routes[0].speed: must be > 0"),
        (
            _set(["routes", 0, "max_heading_change_deg"], 181.0),
            "routes[0].max_heading_change_deg: must be <= 180",
        ),
        (_set(["feasible"], False), "feasible: false, but violations is empty"),
        (
            _set(
                ["violations"],
                [{"constraint": "radar", "uav": 0, "target": 0, "value": 1.0, "limit": 8.0}],
            ),
            "feasible: true, but violations lists 1",
        ),
        (
            _set(
                ["violations"],
                [{"constraint": "threat", "uav": 0, "target": None, "value": 1.0, "limit": 8.0}],
            ),
            "violations[0].constraint: unknown constraint 'threat'",
        ),
        (
            _set(["scenario", "uavs", 1, "speed"], [60, 20]),
            "scenario.uavs[1].speed: minimum 60 is above maximum 20",
        ),
        (
            _set(["scenario", "order", 0], [0, 7]),
            "scenario.order[0]: mission point 7 does not exist",
        ),
        (
            _set(["scenario", "terrain"], "../elsewhere.tif"),
            "scenario.terrain: must be a file name",
        ),
        (_set(["planner", "min_clearance"], _DELETE), "planner.min_clearance: missing (required)"),
        (_set(["versions", "jax"], 10), "versions.jax: expected a non-empty string"),
        (_set(["min_separation"], -1.0), "min_separation: must be >= 0"),
        (_set(["routes", 0, "wait_h"], object()), "routes[0].wait_h: object is not JSON data"),
    ],
)
def test_schema_problems_name_their_field(flat, mutate, message):
    doc = _clean(flat)
    mutate(doc)
    problems = check_plan_document(doc)
    assert any(p.startswith(message) for p in problems), problems


def test_many_problems_are_capped(flat):
    doc = _clean(flat)
    doc["routes"][0]["trajectory"] = [[float("nan")] * 3] * 41
    problems = check_plan_document(doc)
    assert len(problems) == 51 and problems[-1].startswith("...: and 73 more")


def test_a_nan_document_writes_nothing(flat, tmp_path):
    doc = _clean(flat)
    doc["routes"][2]["time_h"][7] = float("nan")
    folder = tmp_path / "empty"
    folder.mkdir()
    with pytest.raises(PlanError, match=r"routes\[2\]\.time_h\[7\]: not finite"):
        write_outputs(doc, flat, folder)
    assert list(folder.iterdir()) == []
    # Inside the atomic writer the folder never appears at all.
    with pytest.raises(PlanError), atomic_output_dir(tmp_path / "out") as tmp:
        write_outputs(doc, flat, tmp)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["empty"]


def test_write_refuses_to_overwrite_and_mismatched_scenarios(flat, tmp_path):
    doc = _clean(flat)
    (tmp_path / "plan.json").write_text("{}")
    with pytest.raises(ValueError, match="already holds plan.json"):
        write_outputs(doc, flat, tmp_path, figures=False)
    with pytest.raises(ValueError, match="not an existing folder"):
        write_outputs(doc, flat, tmp_path / "missing", figures=False)
    two = _scenario_dict()
    two["uav"], two["target"], two["order"] = two["uav"][:2], two["target"][:2], []
    with pytest.raises(PlanError, match="the scenario has 2"):
        write_outputs(doc, Scenario.from_dict(two), tmp_path / "x", figures=False)


# --------------------------------------------------------------------------- files


@pytest.fixture(scope="module")
def written(flat, tmp_path_factory):
    doc = _clean(flat)
    folder = tmp_path_factory.mktemp("plan")
    paths = write_outputs(doc, flat, folder, figures=True)
    return doc, folder, paths


def test_every_file_is_written(written):
    _, folder, paths = written
    names = sorted(p.name for p in paths)
    assert names == sorted(
        [
            "plan.json",
            "trajectories.csv",
            "terrain.tif",
            "uav0.waypoints",
            "uav1.waypoints",
            "uav2.waypoints",
            "plan_3d.png",
            "plan_top.png",
            "convergence.png",
        ]
    )
    assert sorted(p.name for p in folder.iterdir()) == names
    for name in ("plan_3d.png", "plan_top.png", "convergence.png"):
        data = (folder / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000


def test_plan_json_round_trips(written):
    doc, folder, _ = written
    text = (folder / "plan.json").read_text()
    assert "NaN" not in text and "Infinity" not in text
    back = json.loads(text)
    assert back == plain(doc)
    assert check_plan_document(back) == []
    assert load_plan(folder) == back


def test_trajectories_csv_parses_back(written):
    doc, folder, _ = written
    path = folder / "trajectories.csv"
    with path.open(newline="") as f:
        rows = list(csv.reader(f))
    assert rows[0] == ["uav", "target", "t_h", "x_km", "y_km", "z_km"]
    got = np.loadtxt(path, delimiter=",", skiprows=1)
    want = np.concatenate(
        [
            np.column_stack(
                [
                    np.full(len(r["time_h"]), r["uav"]),
                    np.full(len(r["time_h"]), r["target"]),
                    r["time_h"],
                    r["trajectory"],
                ]
            )
            for r in doc["routes"]
        ]
    )
    np.testing.assert_array_equal(got, want)  # shortest repr round-trips exactly


def test_terrain_tif_is_the_planned_grid(written, flat):
    _, folder, _ = written
    path = folder / "terrain.tif"
    back = Terrain.from_raster(path)
    np.testing.assert_array_equal(np.asarray(back.z), np.asarray(flat.terrain.z))
    assert back.extent == flat.terrain.extent
    with rasterio.open(path) as src:  # the raw file: north-up rows of the same heights
        np.testing.assert_array_equal(src.read(1)[::-1], np.asarray(flat.terrain.z))
    grid = read_terrain(path, unit="km")
    np.testing.assert_array_equal(grid.z, np.asarray(flat.terrain.z, dtype=np.float64))
    np.testing.assert_allclose(grid.xs, flat.terrain.xs(), rtol=0, atol=1e-12)
    np.testing.assert_allclose(grid.ys, flat.terrain.ys(), rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="is in 'km', the plan in 'm'"):
        read_terrain(path, unit="m")


def _load_wpl(path):
    from pymavlink import mavwp

    loader = mavwp.MAVWPLoader()
    count = loader.load(str(path))
    return count, [loader.wp(k) for k in range(loader.count())]


def test_missions_in_a_local_frame(written):
    """Flat terrain has no geo-reference: MAV_FRAME_LOCAL_ENU rows in metres."""
    doc, folder, _ = written
    for r in doc["routes"]:
        count, wps = _load_wpl(folder / f"uav{r['uav']}.waypoints")
        traj = np.asarray(r["trajectory"])
        assert count == 2 + (len(traj) - 1)  # home, speed, every sample after the first
        home, speed, *legs = wps
        assert (home.seq, home.current, home.frame, home.command) == (0, 1, 4, 16)
        np.testing.assert_allclose(
            [home.x, home.y, home.z], np.asarray(doc["scenario"]["uavs"][r["uav"]]["start"]) * 1000
        )
        assert (speed.command, speed.frame, speed.param1) == (178, 2, 1)
        assert speed.param2 == pytest.approx(r["speed"] * 1000 / 3600)
        assert [w.seq for w in wps] == list(range(count))
        assert all((w.frame, w.command, w.autocontinue) == (4, 16, 1) for w in legs)
        got = np.array([[w.x, w.y, w.z] for w in legs])
        np.testing.assert_allclose(got, traj[1:] * 1000, rtol=1e-15, atol=1e-9)


@pytest.fixture(scope="module")
def geo(tmp_path_factory):
    """Two UAVs over the built-in (geo-referenced, EPSG:4326) DEM, real km."""
    d = {
        "name": "geo",
        "unit": "km",
        "terrain": {"source": "builtin"},
        "uav": [
            {
                "start": [2.0, 3.0, 1.6],
                "max_range": 100,
                "speed": [40, 120],
                "max_time": 2,
                "payload": 1,
            },
            {
                "start": [3.0, 25.0, 1.7],
                "max_range": 100,
                "speed": [40, 120],
                "max_time": 2,
                "payload": 1,
            },
        ],
        "target": [{"position": [27.0, 6.0, 1.8]}, {"position": [26.0, 28.0, 1.5]}],
        "planner": {"key_points": K, "max_turn_deg": 60.0},
    }
    scen = Scenario.from_dict(d)
    routes = [
        _route(scen, 0, 0, speed=90.0, wait=0.0, samples=120, margin=0.05),
        _route(scen, 1, 1, speed=80.0, wait=0.0, samples=37, margin=0.05),
    ]
    doc = _doc(scen, routes)
    folder = _write(doc, scen, tmp_path_factory.mktemp("geo"))
    return scen, doc, folder


def test_missions_in_geographic_coordinates(geo):
    scen, doc, folder = geo
    # The independent reference: the DEM's own transform (rasterio) and the equirectangular
    # map about the centre latitude that the local frame promises.
    dem = Path(__file__).resolve().parents[1] / "fdsjax" / "data" / "jacksboro_fault_dem.tif"
    with rasterio.open(dem) as src:
        t, H = src.transform, src.height
        assert src.crs.to_epsg() == 4326
    lon_min = t.c + 0.5 * t.a
    lat_min, lat_max = t.f + (H - 0.5) * t.e, t.f + 0.5 * t.e
    lat0 = math.radians(0.5 * (lat_min + lat_max))
    ky = R_KM * math.pi / 180.0
    kx = ky * math.cos(lat0)

    for r in doc["routes"]:
        count, wps = _load_wpl(folder / f"uav{r['uav']}.waypoints")
        traj = np.asarray(r["trajectory"])
        home, speed, *legs = wps
        assert len(legs) == min(MAX_WAYPOINTS, len(traj) - 1) and count == len(legs) + 2
        assert all((w.frame, w.command) == (0, 16) for w in [home, *legs])
        assert speed.command == 178
        got = np.array([[w.x, w.y, w.z] for w in legs])
        # Each waypoint is one trajectory sample, in order, the last one included.
        lon = lon_min + traj[:, 0] / kx
        lat = lat_min + traj[:, 1] / ky
        ref = np.column_stack([lat, lon, traj[:, 2] * 1000.0])
        idx = [int(np.argmin(np.linalg.norm(ref[:, :2] - g[:2], axis=1))) for g in got]
        assert idx == sorted(set(idx)) and idx[-1] == len(traj) - 1 and idx[0] >= 1
        np.testing.assert_allclose(got, ref[idx], rtol=0, atol=1e-9)
        # ... and the same as the terrain's own geo-reference.
        ll = scen.terrain.georef.local_to_lonlat(traj[idx, :2])
        np.testing.assert_allclose(got[:, :2], ll[:, ::-1], rtol=0, atol=1e-12)
        s = np.asarray(doc["scenario"]["uavs"][r["uav"]]["start"])
        np.testing.assert_allclose(
            [home.x, home.y, home.z],
            [lat_min + s[1] / ky, lon_min + s[0] / kx, s[2] * 1000],
            rtol=0,
            atol=1e-9,
        )


def test_geo_plan_verifies_clean(geo):
    _, _, folder = geo
    assert verify_plan(folder) == []


# --------------------------------------------------------------------------- verifier


def test_clean_plan_has_no_violation(written):
    _, folder, _ = written
    assert verify_plan(folder) == []


def _ridge_scenario():
    """A ridge across y <= 30 (peak 6 at x = 50, flanks of slope 1/2), flat 0 elsewhere."""
    base = Scenario.from_dict(_scenario_dict())
    xs = np.arange(21) * 5.0
    ys = np.arange(21) * 5.0
    z = np.maximum(0.0, 6.0 - np.abs(xs[None, :] - 50.0) / 2.0) * (ys[:, None] <= 30.0)
    return base.replace(terrain=Terrain.from_array(z, dx=5.0, dy=5.0))


def _with_routes(scen, *changes, assignment=None):
    """The clean routes with some replaced: changes are (uav, route-kwargs)."""
    kw = {
        0: {"target": 0, "speed": 50.0},
        1: {"target": 1, "speed": 40.0},
        2: {"target": 2, "speed": 30.0, "wait": 1.0},
    }
    for i, c in changes:
        kw[i] = dict(kw[i], **c)
    routes = [_route(scen, i, kw[i].pop("target"), **kw[i]) for i in range(3)]
    return _doc(scen, routes, assignment)


def _dense_min(points, fn, n=4001):
    p = np.asarray(points)
    t = np.linspace(0, 1, n)[:, None, None]
    q = (p[:-1][None] + t * (p[1:] - p[:-1])[None]).reshape(-1, 3)
    return float(np.min(fn(q)))


def _case_ridge():
    scen = _ridge_scenario()
    # 6 samples: x = 10, 26, 42, 58, 74, 90; the samples clear the ridge by >= 3 but the
    # segment 42 -> 58 passes the peak (height 6) at z = 5.
    doc = _with_routes(scen, (0, {"samples": 6}))
    assert doc["routes"][0]["min_terrain_clearance"] == pytest.approx(3.0)
    return (
        scen,
        doc,
        {("terrain_clearance", 0, 0, -1.0, 1.0), ("reported_clearance", 0, 0, -1.0, 3.0)},
    )


def _case_radar():
    scen = Scenario.from_dict(_scenario_dict())
    ctrl = np.array(
        [
            [10, 20, 5],
            [10 + 40 / 3, 20 - 10 / 3, 5],
            [10 + 80 / 3, 20 - 20 / 3, 5],
            [50, 10, 5],
            [70, 15, 5],
            [90, 20, 5],
        ]
    )
    doc = _with_routes(scen, (0, {"ctrl": ctrl}))
    p = np.asarray(doc["routes"][0]["trajectory"])
    d = _dense_min(p, lambda q: np.linalg.norm(q - [50, 5, 0], axis=1))
    return scen, doc, {("radar", 0, 0, d, 8.0)}


def _case_nofly():
    scen = Scenario.from_dict(_scenario_dict())
    ctrl = np.array(
        [
            [10, 80, 5],
            [10 + 40 / 3, 80 - 12 / 3, 5],
            [10 + 80 / 3, 80 - 24 / 3, 5],
            [50, 68, 5],
            [70, 74, 5],
            [90, 80, 5],
        ]
    )
    doc = _with_routes(scen, (2, {"ctrl": ctrl}))
    p = np.asarray(doc["routes"][2]["trajectory"])
    d = _dense_min(p, lambda q: np.linalg.norm(q[:, :2] - [50, 65], axis=1))
    return scen, doc, {("nofly", 2, 2, d, 5.0)}


def _case_turn():
    scen = Scenario.from_dict(_scenario_dict())
    ctrl = np.array([[10, 80, 5], [30, 80, 5], [30, 95, 5], [60, 95, 5], [75, 80, 5], [90, 80, 5]])
    doc = _with_routes(scen, (2, {"ctrl": ctrl}))
    return scen, doc, {("turn", 2, 2, 90.0, 60.0)}


def _case_range():
    scen = Scenario.from_dict(_scenario_dict())
    doc = _with_routes(scen)
    doc["scenario"]["uavs"][0]["max_range"] = 70.0
    return scen, doc, {("max_range", 0, 0, 80.0, 70.0)}


def _case_slow():
    scen = Scenario.from_dict(_scenario_dict())
    doc = _with_routes(scen, (1, {"speed": 10.0}))
    return scen, doc, {("speed", 1, 1, 10.0, 20.0)}


def _case_order():
    scen = Scenario.from_dict(_scenario_dict())
    doc = _with_routes(scen, (0, {"speed": 20.0, "wait": 0.0}), (1, {"speed": 60.0, "wait": 0.0}))
    # Order [0, 1]: mission point 1 (UAV 1) is reached at 4/3 h, before point 0 at 4 h.
    return scen, doc, {("order", 1, 1, 80 / 60, 80 / 20)}


def _case_crossing():
    """UAV 0 -> mission point 1 and UAV 1 -> mission point 0 cross at (50, 35) at one moment."""
    scen = Scenario.from_dict(_scenario_dict())
    doc = _with_routes(
        scen,
        (0, {"target": 1, "speed": 40.0}),
        (1, {"target": 0, "speed": 40.0}),
        assignment=[1, 0, 2],
    )
    # Order [0, 1]: both arrive at the same time, which is allowed.
    return scen, doc, {("separation", 0, 1, 0.0, 1.0)}


def _case_wait_time_payload():
    scen = Scenario.from_dict(_scenario_dict())
    doc = _with_routes(scen, (2, {"wait": 2.0}))
    doc["scenario"]["uavs"][1]["max_time"] = 1.5  # 80 km at 40 km/h takes 2 h
    doc["scenario"]["targets"][0]["payload"] = 3.0  # UAV 0 carries 2
    return (
        scen,
        doc,
        {("wait", 2, 2, 2.0, 1.0), ("max_time", 1, 1, 2.0, 1.5), ("payload", 0, 0, 3.0, 2.0)},
    )


def _case_ceiling():
    scen = Scenario.from_dict(_scenario_dict())
    ctrl = np.array([[10, 80, 5], [10 + 40 / 3, 80, 5 + 2 / 3], [10 + 80 / 3, 80, 5 + 4 / 3],
                     [50, 80, 7], [70, 80, 6], [90, 80, 5]])  # fmt: skip
    doc = _with_routes(scen, (2, {"ctrl": ctrl}))
    doc["planner"]["ceiling"] = 6.5
    top = max(z for _, _, z in doc["routes"][2]["trajectory"])
    assert 6.9 < top <= 7.0
    return scen, doc, {("ceiling", 2, 2, top, 6.5)}


def _case_assignment():
    scen = Scenario.from_dict(_scenario_dict())
    doc = _with_routes(scen, (1, {"target": 0}), assignment=[0, 0, 2])
    return scen, doc, {("assignment", None, None, 2.0, 3.0)}


def _case_misreported():
    scen = Scenario.from_dict(_scenario_dict())
    doc = _with_routes(scen)
    r = doc["routes"][1]
    r["length"] *= 1.05
    r["max_heading_change_deg"] = 5.0
    r["time_h"] = [t + 0.1 for t in r["time_h"]]
    doc["routes"][2]["trajectory"][-1] = [90.0, 80.0, 5.5]
    # The parallel routes are 30 apart; with UAV 1 now 0.1 h late, UAV 0 is 5 km ahead of it
    # when UAV 1 takes off: sqrt(30^2 + 5^2) is the true smallest distance.
    doc["min_separation"] = 31.0
    return (
        scen,
        doc,
        {
            ("reported_length", 1, 1, 84.0, 80.0),
            ("reported_heading", 1, 1, 5.0, 0.0),
            ("reported_time", 1, 1, 0.1, 0.02025),
            ("endpoints", 2, 2, 0.5, 0.0),
            ("reported_separation", None, None, 31.0, math.sqrt(925.0)),
        },
    )


CASES = {
    "ridge": _case_ridge,
    "radar": _case_radar,
    "nofly": _case_nofly,
    "turn": _case_turn,
    "too_long": _case_range,
    "too_slow": _case_slow,
    "order": _case_order,
    "crossing": _case_crossing,
    "wait_time_payload": _case_wait_time_payload,
    "assignment": _case_assignment,
    "misreported": _case_misreported,
    "ceiling": _case_ceiling,
}


@pytest.mark.parametrize("name", list(CASES))
def test_verifier_finds_each_violation(name, tmp_path):
    scen, doc, expected = CASES[name]()
    folder = _write(doc, scen, tmp_path / name)
    found = verify_plan(folder)
    assert {(v["constraint"], v["uav"], v["target"]) for v in found} == {e[:3] for e in expected}, [
        v["detail"] for v in found
    ]
    for c, i, j, value, limit in expected:
        (v,) = [v for v in found if (v["constraint"], v["uav"], v["target"]) == (c, i, j)]
        # reported_time's limit is the allowed deviation: 1 % of the flight time (+ tol).
        assert v["value"] == pytest.approx(value, rel=1e-6, abs=1e-9), v["detail"]
        assert v["limit"] == pytest.approx(limit, rel=1e-3, abs=1e-9), v["detail"]
        assert isinstance(v["detail"], str) and v["detail"]
        assert v["kind"] == (
            "report" if c.startswith("reported_") or c == "endpoints" else "constraint"
        )
    # The plan reported nothing, so every found violation is unreported.
    assert compare_with_reported(found, doc["violations"]) == found


def test_crossing_names_the_other_uav(tmp_path):
    scen, doc, _ = _case_crossing()
    (v,) = verify_plan(_write(doc, scen, tmp_path))
    assert (v["other_uav"], v["other_target"]) == (1, 0) and v["time"] == pytest.approx(
        1.568, abs=1e-3
    )
    # They meet half-way, 42.72 km out at 40 km/h after a 0.5 h wait.
    assert v["other_uav"] == 1 and "t = 1.568 h" in v["detail"], v["detail"]


def test_compare_with_reported():
    found = [
        {"constraint": "radar", "uav": 0, "target": 0, "value": 5.0, "limit": 8.0},
        {"constraint": "radar", "uav": 1, "target": 1, "value": 6.0, "limit": 8.0},
        {"constraint": "separation", "uav": 0, "target": None, "value": 0.1, "limit": 1.0},
        {"constraint": "speed", "uav": 2, "target": 2, "value": 10.0, "limit": 20.0},
        {"constraint": "reported_length", "uav": 2, "target": 2, "value": 84.0, "limit": 80.0},
    ]
    reported = [
        {"constraint": "radar", "uav": 0, "target": 0, "value": 5.0, "limit": 8.0},
        {"constraint": "separation", "uav": 0, "target": 1, "value": 0.2, "limit": 1.0},
        {"constraint": "speed", "uav": 1, "target": 1, "value": 10.0, "limit": 20.0},
    ]
    assert compare_with_reported(found, reported) == [found[1], found[3], found[4]]
    assert compare_with_reported(found, []) == found
    team = [{"constraint": "radar", "uav": None, "target": None, "value": 0.0, "limit": 0.0}]
    assert compare_with_reported(found[:2], team) == []
    # A route the plan reports as a placeholder (a pair not searched: `assignment`) covers
    # what is found on it, separation with it too, but not the document's inconsistencies
    # (var-big30m-swarm64 seed 0: 38 separation conflicts with placeholder routes).
    held = [{"constraint": "assignment", "uav": 2, "target": 2, "value": 0.0, "limit": 1.0}]
    sep = {"constraint": "separation", "uav": 0, "target": 0, "value": 0.1, "limit": 1.0,
           "other_uav": 2, "other_target": 2}
    ends = {"constraint": "endpoints", "uav": 2, "target": 2, "value": 1.0, "limit": 0.0}
    rep = {**found[4], "kind": "report"}
    assert compare_with_reported([found[3], sep, ends, rep, found[0]], held) == [ends, rep,
                                                                                  found[0]]


def test_reported_violations_are_matched_end_to_end(tmp_path):
    scen, doc, _ = _case_slow()
    doc["feasible"] = False
    doc["violations"] = [
        {"constraint": "speed", "uav": 1, "target": 1, "value": 10.0, "limit": 20.0}
    ]
    found = verify_plan(_write(doc, scen, tmp_path))
    assert len(found) == 1 and compare_with_reported(found, doc["violations"]) == []


def test_verify_rejects_bad_folders(written, tmp_path):
    _, folder, _ = written
    with pytest.raises(PlanError, match="file not found"):
        verify_plan(tmp_path)
    text = (folder / "plan.json").read_text()
    bad = tmp_path / "nan"
    bad.mkdir()
    (bad / "plan.json").write_text(text.replace('"wait_h": 0.5', '"wait_h": NaN', 1))
    with pytest.raises(PlanError, match="NaN is not allowed"):
        verify_plan(bad)
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "plan.json").write_text(text)
    (broken / "terrain.tif").write_bytes(b"not a tiff")
    with pytest.raises(ValueError, match="terrain: cannot read"):
        verify_plan(broken)
    schema = tmp_path / "schema"
    schema.mkdir()
    (schema / "plan.json").write_text(text.replace('"schema": "fdsjax.plan/1"', '"schema": 1'))
    with pytest.raises(PlanError, match="schema: expected"):
        verify_plan(schema)


# --------------------------------------------------------------------------- exact minima


@pytest.mark.parametrize("seed", range(4))
def test_min_clearance_is_exact(seed):
    """Exact piecewise-quadratic minimum vs a dense sampling of the same bilinear surface."""
    rng = np.random.default_rng(seed)
    ny, nx, dx, dy, x0, y0 = 7, 9, 1.3, 0.7, -2.0, 1.0
    z = rng.normal(size=(ny, nx))
    grid = TerrainGrid(z, x0, y0, dx, dy)
    xs, ys = x0 + np.arange(nx) * dx, y0 + np.arange(ny) * dy
    rgi = RegularGridInterpolator((ys, xs), z)
    # Points reach past the grid on every side: the clamped edge must be handled too.
    pts = np.column_stack(
        [
            rng.uniform(xs[0] - 2, xs[-1] + 2, 7),
            rng.uniform(ys[0] - 1, ys[-1] + 1, 7),
            rng.uniform(-1, 2, 7),
        ]
    )

    def clearance(q):
        qq = np.column_stack([np.clip(q[:, 1], ys[0], ys[-1]), np.clip(q[:, 0], xs[0], xs[-1])])
        return q[:, 2] - rgi(qq)

    ref = _dense_min(pts, clearance, n=100001)
    value, where = min_clearance(pts, grid)
    assert value <= ref + 1e-12
    assert ref - value < 2e-3  # dense sampling misses the exact minimum by O(slope * step)
    assert clearance(where[None])[0] == pytest.approx(value, abs=1e-12)


def test_nofly_clips_to_the_part_below_the_top():
    # Descending through the top at x = 50: only x in [50, 60] is at or below height 10.
    p = np.array([[40.0, 65.0, 12.0], [60.0, 65.0, 8.0]])
    d, q = _nofly_distance(p, [45.0, 65.0], 10.0)
    assert d == pytest.approx(5.0) and q == pytest.approx([50.0, 65.0, 10.0])
    d, _ = _nofly_distance(p[::-1], [45.0, 65.0], 10.0)
    assert d == pytest.approx(5.0)
    d, q = _nofly_distance(np.array([[40.0, 65.0, 12.0], [60.0, 65.0, 11.0]]), [50.0, 65.0], 10.0)
    assert d == math.inf and q is None
    d, _ = _nofly_distance(np.array([[40.0, 60.0, 3.0], [60.0, 60.0, 3.0]]), [50.0, 65.0], 10.0)
    assert d == pytest.approx(5.0)


@pytest.mark.parametrize("seed", range(3))
def test_min_separation_is_exact(seed):
    rng = np.random.default_rng(seed)
    t1 = np.sort(rng.uniform(0, 2, 9))
    t2 = np.sort(rng.uniform(0.5, 3, 13))
    p1 = rng.uniform(0, 3, (9, 3))
    p2 = rng.uniform(0, 3, (13, 3))
    value, when = min_separation(t1, p1, t2, p2)
    t = np.linspace(max(t1[0], t2[0]), min(t1[-1], t2[-1]), 400001)

    def at(tt, pp, s):
        return np.stack([np.interp(s, tt, pp[:, k]) for k in range(3)], 1)

    dist = np.linalg.norm(at(t1, p1, t) - at(t2, p2, t), axis=1)
    assert value <= dist.min() + 1e-12 and dist.min() - value < 1e-3
    assert np.linalg.norm(at(t1, p1, [when]) - at(t2, p2, [when])) == pytest.approx(
        value, abs=1e-12
    )
    assert min_separation([0, 1], p1[:2], [2, 3], p2[:2]) is None  # never airborne together


def test_verify_document_checks_tol():
    from fdsjax._verify import verify_document

    with pytest.raises(ValueError, match="tol: must be a finite number"):
        verify_document({}, TerrainGrid(np.zeros((2, 2)), 0, 0, 1, 1), tol=float("nan"))


def test_save_tight_crops_as_matplotlib_tight(tmp_path):
    """`plot.save_tight` measures the crop once: the image is matplotlib's own
    ``bbox_inches="tight"`` crop (to a pixel of rounding), not the uncropped figure."""
    import matplotlib.image as mpimg

    from fdsjax import plot

    plt = plot._plt()
    sizes = {}
    for way in ("ours", "matplotlib", "uncropped"):
        fig = plt.figure(figsize=(6, 5))
        ax = fig.add_subplot(projection="3d")
        ax.plot([0, 1, 2], [0, 1, 0], [0, 2, 1])
        ax.set_title("crop")
        path = tmp_path / f"{way}.png"
        if way == "ours":
            plot.save_tight(fig, path)
        else:
            fig.savefig(path, dpi=110, bbox_inches="tight" if way == "matplotlib" else None)
        plt.close(fig)
        sizes[way] = np.array(mpimg.imread(path).shape[:2])
    assert np.all(np.abs(sizes["ours"] - sizes["matplotlib"]) <= 1), sizes
    assert np.all(sizes["uncropped"] - sizes["ours"] > 50), sizes


def test_infeasible_reasons_name_what_the_pairs_show():
    """`infeasible_reasons` on plan documents whose pairs make every assignment infeasible
    (a UAV out of range of all, a mission point no UAV carries the payload of, two UAVs
    sharing the only point they can reach) and one where an assignment of usable pairs
    exists; the missing count against a brute force over every permutation."""
    import itertools

    from fdsjax._export import infeasible_reasons

    def doc(length, feasible=None, rng=(10.0, 10.0, 10.0), payload=(1, 1, 1), cap=(1, 1, 1)):
        n = len(length)
        return {"feasible": False, "units": {"length": "km"},
                "scenario": {"uavs": [{"max_range": r, "speed": [50.0, 100.0], "max_time": 1.0,
                                       "payload": c} for r, c in zip(rng, cap)],
                             "targets": [{"payload": p} for p in payload[:n]]},
                "pairs": {"length": length, "searched": np.ones((n, n), bool).tolist(),
                          "feasible": (np.ones((n, n), bool) if feasible is None
                                       else np.asarray(feasible)).tolist()}}

    L = [[5.0, 6.0, 7.0], [5.0, 6.0, 7.0], [5.0, 6.0, 7.0]]
    assert infeasible_reasons(doc(L)) == []
    assert infeasible_reasons({**doc(L), "feasible": True}) == []
    out = infeasible_reasons(doc(L, rng=(4.9, 10.0, 10.0)))
    assert len(out) == 1 and out[0].startswith("UAV 0 has no usable mission point")
    assert "(5 km, to mission point 0)" in out[0] and "max_range 4.9 km" in out[0]
    out = infeasible_reasons(doc(L, payload=(1, 2, 1)))
    assert out == ["mission point 1: no UAV has a usable pair to it (feasible, searched, in "
                   "range and time, payload)"]
    feas = [[True, False, False], [True, False, False], [True, True, True]]
    out = infeasible_reasons(doc(L, feasible=feas))
    best = min(sum(not feas[i][p[i]] for i in range(3)) for p in itertools.permutations(range(3)))
    assert best == 1 and out == ["no assignment gives every UAV a usable pair (feasible, in "
                                 "range and time, payload): the best leaves 1 UAV(s) without one"]
    # 100 km/h for 1 h at most: a 150 km route is past max_time at top speed.
    out = infeasible_reasons(doc([[150.0, 160.0], [5.0, 6.0]], rng=(500.0, 10.0)))
    assert out and "max_time 1 h" in out[0]
