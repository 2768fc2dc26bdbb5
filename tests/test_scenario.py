"""Scenario files: the shipped configs load, and every bad file names its own problem."""

import copy
import filecmp
import tomllib
from pathlib import Path

import numpy as np
import pytest

from fdsjax import Scenario, ScenarioError, load_scenario

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs"


def _base() -> dict:
    return {
        "name": "t",
        "unit": "km",
        "terrain": {"source": "flat", "height": 0.0, "fit_box": [0, 100, 0, 100]},
        "uav": [
            {"start": [10, 10, 5], "max_range": 500, "speed": [20, 30], "max_time": 10,
             "payload": 1, "wait": [0, 1]},
            {"start": [20, 10, 5], "max_range": 500, "speed": [20, 30], "max_time": 10,
             "payload": 1},
        ],
        "target": [{"position": [80, 90, 5]}, {"position": [90, 80, 5], "payload": 1}],
        "radar": [{"center": [50, 50, 0], "radius": 10, "k": 10}],
        "nofly": [{"center": [30, 70], "radius": 5, "height": 20}],
        "order": [[0, 1]],
        "planner": {"population": 20, "generations": 10, "groups": 5},
    }


def test_base_is_valid():
    s = Scenario.from_dict(_base())
    assert s.n_uavs == 2 and s.n_targets == 2
    assert s.order == ((0, 1),)
    np.testing.assert_allclose(s.starts(), [[10, 10, 5], [20, 10, 5]])


@pytest.mark.parametrize("name", ["demo", "experiment1", "experiment2"])
def test_shipped_configs_load(name):
    s = load_scenario(CONFIGS / f"{name}.toml")
    assert s.n_uavs == s.n_targets
    assert s.terrain is not None


def test_experiment2_matches_table4():
    s = load_scenario(CONFIGS / "experiment2.toml")
    assert s.n_uavs == 8
    assert s.uavs[1].start == (25, 55, 12) and s.uavs[1].speed == (30, 60)
    assert [u.max_range for u in s.uavs] == [1300, 1400, 1500, 1500, 1450, 1500, 1400, 1500]
    assert [u.max_time for u in s.uavs] == [20, 10, 20, 15, 20, 20, 15, 10]
    assert [u.payload for u in s.uavs] == [2, 1.5, 1, 2, 1.5, 1, 1.5, 1]
    assert [u.wait for u in s.uavs] == [(1, 5), (2, 7), (4, 10), (1, 6), (2, 4), (3, 10), (5, 12), (6, 9)]
    assert s.targets[4].position == (145, 200, 23)
    assert [(r.center, r.radius) for r in s.radars][2] == ((70, 110, 5), 30)
    assert [z.height for z in s.nofly] == [80, 30, 50, 50]
    # Table 4's OrdT (3 2) (5 2) (8 1) (7 4), 1-based.
    assert s.order == ((2, 1), (4, 1), (7, 0), (6, 3))


def test_experiment1_start_is_on_the_ground():
    # Reading: Table 2's U = (0, 0, 0) takes off from the terrain surface at (0, 0).
    import jax.numpy as jnp

    s = load_scenario(CONFIGS / "experiment1.toml")
    g = float(s.terrain.height(jnp.zeros((2,))))
    assert 0.0 <= s.uavs[0].start[2] - g < 0.05


def test_builtin_default_is_demo():
    assert filecmp.cmp(CONFIGS / "demo.toml", ROOT / "fdsjax" / "data" / "demo.toml", shallow=False)


def _set(d, path, value):
    keys = path.split(".")
    cur = d
    for k in keys[:-1]:
        cur = cur[int(k)] if k.isdigit() else cur.setdefault(k, {})
    last = keys[-1]
    if value is _DEL:
        del cur[last]
    else:
        cur[int(last) if last.isdigit() else last] = value


_DEL = object()

BAD = [
    ("uav.1.speed", [60, 30], "uav[1].speed: minimum 60 is above maximum 30"),
    ("uav.0.start", [1, 2], "uav[0].start: expected 3 numbers, got 2"),
    ("uav.0.start", "here", "uav[0].start: expected a list of 3 numbers"),
    ("uav.0.max_range", -5, "uav[0].max_range: must be > 0, got -5"),
    ("uav.0.max_range", float("nan"), "uav[0].max_range: must be finite"),
    ("uav.0.max_time", "10", "uav[0].max_time: expected a number, got a string"),
    ("uav.0.max_time", _DEL, "uav[0].max_time: missing (required)"),
    ("uav.0.payload", True, "uav[0].payload: expected a number, got a boolean"),
    ("uav.0.speeed", [1, 2], "uav[0].speeed: unknown key (did you mean 'speed'?)"),
    ("uav.0.wait", [3, 1], "uav[0].wait: minimum 3 is above maximum 1"),
    ("target.0.position", [80, 90, float("inf")], "target[0].position[2]: must be finite"),
    ("radar.0.radius", 0, "radar[0].radius: must be > 0, got 0"),
    ("radar.0.k", 10001, "radar[0].k: must be at most 1000 x radius = 10000"),
    ("radar.0.k", 0, "radar[0].k: must be > 0"),
    ("radar.0.center", _DEL, "radar[0].center: missing (required): give center = [x, y, z] or xy"),
    ("nofly.0.center", [1, 2, 3], "nofly[0].center: expected 2 numbers, got 3"),
    ("order", [[0, 5]], "order[0]: mission point 5 does not exist"),
    ("order", [[0, 1], [1, 0]], "order: the order constraints form a cycle"),
    ("order", [[1, 1]], "order[0]: mission point 1 cannot come before itself"),
    ("unit", "miles", "unit: must be one of 'km', 'm'"),
    ("colour", "red", "colour: unknown key"),
    ("planner.population", 2, "planner.population: must be >= 6"),
    ("planner.population", 12.5, "planner.population: expected an integer"),
    ("planner.groups", 3, "planner.groups: population 20 cannot be split into 3 equal groups"),
    ("planner.CR", 1.5, "planner.CR: must be in [0, 1]"),
    ("planner.domain", "everywhere", "planner.domain: must be one of 'fds', 'full'"),
    ("planner.weights.lambda", -1, "planner.weights.lambda: must be >= 0"),
    ("planner.weights.lamda", 1, "planner.weights.lamda: unknown key (did you mean 'lambda'?)"),
    ("planner.pa", [10, 10], "planner.pa: expected 3 numbers, got 2"),
    ("terrain.source", "no/such/file.tif", "terrain.source: raster file not found"),
    ("terrain.nodata", "ignore", "terrain.nodata: must be one of 'fill', 'error'"),
    ("terrain.fit_box", [10, 0, 0, 10], "terrain.fit_box: expected [xmin, xmax, ymin, ymax]"),
    # geometry, checked against the loaded terrain
    ("uav.0.start", [10, 10, -1], "uav[0].start: z = -1 is under the terrain"),
    ("target.1.position", [30, 70, 5], "target[1].position: inside nofly[0]"),
    ("target.1.position", [52, 50, 3], "target[1].position: inside radar[0] (distance 3.606"),
    ("uav.0.start", [50, 59.9, 0], "uav[0].start: inside radar[0] (distance 9.9 "),
    ("target.1.position", [300, 70, 5], "target[1].position: (300, 70) is outside the terrain"),
    ("planner.ceiling", 4, "uav[0].start: z = 5 is above planner.ceiling = 4"),
    ("airspace.ceiling", 4, "uav[0].start: z = 5 is above airspace.ceiling = 4"),
    ("airspace.max_agl", 4, "uav[0].start: 5 above the ground (z = 5, ground 0) is above airspace.max_agl"),
    ("airspace", {"min_clearance": 1, "max_agl": 0.5}, "airspace.max_agl: must be above airspace.min_clearance"),
    ("airspace.min_clearance", -1, "airspace.min_clearance: must be >= 0"),
    ("airspace.floor", 1, "airspace.floor: unknown key"),
    ("planner.min_clearance", 1, "planner.min_clearance: moved: it is a property of the airspace"),
    # geographic and above-ground points
    ("uav.0.agl", 1, "uav[0].start: give either start or xy, lonlat or crs_xy with z or agl, not both"),
    ("target.0", {"xy": [80, 90]}, "target[0].z: missing (required): give the altitude as z"),
    ("target.0", {"xy": [80, 90], "z": 5, "agl": 5}, "target[0].agl: give z (absolute) or agl"),
    ("target.0", {"xy": [80, 90], "lonlat": [0, 0], "z": 5}, "target[0].lonlat: give one of xy, lonlat, crs_xy"),
    ("target.0", {"xy": [80, 90], "agl": -1}, "target[0].agl: must be >= 0"),
    ("target.0", {"lonlat": [10, 95], "agl": 1}, "target[0].lonlat: latitude must be in [-90, 90]"),
    ("target.0", {"lonlat": [10, 45], "agl": 1}, "target[0].lonlat: the terrain (flat) has no geo-reference"),
]


@pytest.mark.parametrize("path,value,message", BAD, ids=[b[2].split(":")[0] + "-" + str(i) for i, b in enumerate(BAD)])
def test_bad_scenarios_name_the_field(path, value, message):
    d = _base()
    _set(d, path, value)
    with pytest.raises(ScenarioError) as e:
        Scenario.from_dict(d, base_dir=ROOT)
    assert any(p.startswith(message) for p in e.value.problems), e.value.problems
    assert message in str(e.value)


def test_point_on_a_radar_edge_is_valid():
    d = _base()
    d["target"][1]["position"] = [60, 50, 0]  # exactly on the dome (3-D distance = radius)
    d["uav"][0]["start"] = [50, 50, 10.001]
    Scenario.from_dict(d)


def test_radar_k_limit_is_the_threat_model_s():
    from fdsjax._scenario import _RADAR_MAX_K_RATIO
    from fdsjax._threats import RADAR_MAX_K_RATIO

    assert _RADAR_MAX_K_RATIO == RADAR_MAX_K_RATIO


def test_radar_k_defaults_to_the_radius():
    d = _base()
    del d["radar"][0]["k"]
    s = Scenario.from_dict(d)
    assert s.radars[0].k == s.radars[0].radius == 10


def test_unequal_team_is_refused():
    d = _base()
    d["target"].append({"position": [70, 70, 5]})
    with pytest.raises(ScenarioError, match=r"3 mission points for 2 UAVs.*Eq. 12"):
        Scenario.from_dict(d)


def test_every_problem_is_reported_at_once():
    d = _base()
    d["uav"][0]["speed"] = [60, 30]
    d["uav"][1]["max_range"] = "far"
    d["radar"][0]["radius"] = -1
    d["planner"]["typo"] = 1
    with pytest.raises(ScenarioError) as e:
        Scenario.from_dict(d)
    assert len(e.value.problems) == 4, e.value.problems


def test_file_errors(tmp_path):
    with pytest.raises(ScenarioError, match="file not found"):
        load_scenario(tmp_path / "nope.toml")
    p = tmp_path / "bad.toml"
    p.write_text("name = 'x'\n[[uav]\nstart = 1\n")
    with pytest.raises(ScenarioError, match="malformed TOML"):
        load_scenario(p)
    p.write_bytes(b"name = '\xff\xfe'\n")
    with pytest.raises(ScenarioError, match="not UTF-8"):
        load_scenario(p)


def test_relative_raster_path_and_unreadable_raster(tmp_path):
    d = _base()
    (tmp_path / "junk.tif").write_bytes(b"this is not a raster")
    d["terrain"] = {"source": "junk.tif"}
    with pytest.raises(ScenarioError, match="terrain.source"):
        Scenario.from_dict(copy.deepcopy(d), base_dir=tmp_path)


def test_toml_round_trip_of_shipped_config():
    raw = tomllib.loads((CONFIGS / "experiment2.toml").read_text())
    s = Scenario.from_dict(raw, load_terrain=False)
    again = Scenario.from_dict(s.to_dict(), load_terrain=False)
    assert again == s
