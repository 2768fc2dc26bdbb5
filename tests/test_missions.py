"""Safe missions: the exported waypoint legs are what flies, and they keep the limits.

The trajectory bends round a no-fly zone and over a ridge. `choose_waypoints` must keep
every straight leg outside the zone and above the terrain band; a planted thinning that
cuts the corner must be found by `fdsjax verify` (as a violation the plan did not report).
The band itself (`segment_band`) is checked against dense sampling of scipy's bilinear
interpolator; the exported rows pack as MAVLink MISSION_ITEM_INT (pymavlink).
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.interpolate import RegularGridInterpolator
from test_export import _doc, _route, _write  # the plan-document builders

from fdsjax import Scenario
from fdsjax._contract import check_plan_document
from fdsjax._routecheck import segment_band
from fdsjax._verify import compare_with_reported, verify_plan
from fdsjax._waypoints import choose_waypoints, leg_report
from fdsjax.cli import main


def _scenario(**extra):
    d = {
        "name": "corner",
        "unit": "km",
        "terrain": {"source": "flat", "height": 0.0, "fit_box": [0, 100, 0, 100]},
        "uav": [{"start": [10, 10, 2], "max_range": 500, "speed": [20, 40], "max_time": 20,
                 "payload": 1}],
        "target": [{"position": [90, 90, 2]}],
        # Inside the corner of the L-shaped route (10,10) -> (80,20) -> (90,90).
        "nofly": [{"center": [72, 30], "radius": 8, "height": 10}],
        "planner": {"key_points": 1, "max_turn_deg": 180},
        **extra,
    }
    return Scenario.from_dict(d)


CTRL = [[10, 10, 2], [30, 13, 2], [80, 20, 2], [90, 90, 2]]


def _plan_doc(scen, samples=None, initial=50):
    route = _route(scen, 0, 0, CTRL, speed=30.0, wait=0.0, samples=200)
    traj = np.asarray(route["trajectory"])
    if samples is None:
        samples = choose_waypoints(traj, scen, scale=100.0, initial=initial)
    legs = leg_report(np.concatenate([traj[:1], traj[samples]]), scen)
    route["mission"] = {
        "samples": [int(k) for k in samples],
        "min_terrain_clearance": legs["min_terrain_clearance"],
        "max_agl": legs["max_agl"],
        "max_z": legs["max_z"],
        "radar_distance": [],
        "nofly_distance": [float(v) for v in legs["nofly_distance"]],
    }
    return _doc(scen, [route]), legs


@pytest.mark.parametrize("initial", [50, 4])
def test_chosen_waypoints_keep_the_legs_out_of_the_zone(tmp_path, initial):
    scen = _scenario()
    doc, legs = _plan_doc(scen, initial=initial)
    assert check_plan_document(doc) == []
    s = doc["routes"][0]["mission"]["samples"]
    assert s[-1] == len(doc["routes"][0]["trajectory"]) - 1 and s[0] == 1
    assert legs["nofly_distance"][0] >= 8.0
    # From 4 evenly spaced samples the corner is cut: waypoints were added where needed.
    assert len(s) >= (50 if initial == 50 else 6)
    folder = _write(doc, scen, tmp_path / "ok")
    assert verify_plan(folder) == []
    # The mission file flies exactly those samples (home, speed, then one row each).
    path = folder / "uav0.waypoints"
    rows = path.read_text().splitlines()
    assert len(rows) == 1 + 2 + len(s)
    # A mission file that does not fly the checked legs is found: a row dropped, a row moved.
    path.write_text("\n".join(rows[:5] + rows[6:]) + "\n")
    assert [v["constraint"] for v in verify_plan(folder)] == ["reported_mission"]
    moved = rows[5].split("\t")
    moved[10] = str(float(moved[10]) - 300.0)
    path.write_text("\n".join(rows[:5] + ["\t".join(moved)] + rows[6:]) + "\n")
    (v,) = verify_plan(folder)
    assert v["constraint"] == "reported_mission" and v["value"] == pytest.approx(300.0)


def test_legs_keep_half_the_tolerance_from_the_verifiers_limit():
    """Round 12 (var-absz seed 1): a leg the chooser accepted right at the contract's limit
    in float32 was 2e-8 km past it in the verifier's float64 (a SAFETY row). Round a zone of
    radius 8, a trajectory on the circle 1e-7 outside it, samples 0.0137 rad apart: a leg of
    two samples cuts 7.5e-4 in, inside the contract's slack (9.9e-4 at scale 100) but
    not within half its relative part; the chosen legs (float64 point-to-axis distance by
    hand) stay at least half the relative tolerance short of the verifier's limit."""
    from fdsjax._contract import REL_TOL, length_slack

    R, c = 8.0, np.array([50.0, 50.0])
    scen = _scenario(nofly=[{"center": c.tolist(), "radius": R, "height": 10}],
                     uav=[{"start": [50.0, 50.0 - R - 1e-6, 2], "max_range": 500,
                           "speed": [20, 40], "max_time": 20, "payload": 1}],
                     target=[{"position": [50.0, 50.0 + R + 1e-6, 2]}])
    dth = np.sqrt(2 * 7.5e-4 / R)  # a two-sample chord's sagitta R (1 - cos dth) = 7.5e-4
    th = np.linspace(-np.pi / 2, np.pi / 2, int(np.pi / dth) + 1)
    traj = np.stack([c[0] + (R + 1e-7) * np.cos(th), c[1] + (R + 1e-7) * np.sin(th),
                     np.full(th.shape, 2.0)], axis=-1)
    samples = choose_waypoints(traj, scen, scale=100.0)
    wp = np.concatenate([traj[:1], traj[samples]])[:, :2]
    a, b = wp[:-1], wp[1:]
    t = np.clip(np.einsum("ij,ij->i", c - a, b - a) / np.einsum("ij,ij->i", b - a, b - a), 0, 1)
    depth = R - np.linalg.norm(a + t[:, None] * (b - a) - c, axis=1)
    assert depth.max() > 1e-4  # the legs do cut in (not every sample is a waypoint)
    assert depth.max() <= length_slack(R, 100.0) - 0.5 * REL_TOL * R


def test_a_corner_cutting_thinning_is_found_by_verify(tmp_path, capsys):
    scen = _scenario()
    traj = np.asarray(_route(scen, 0, 0, CTRL, samples=200)["trajectory"])
    # Samples at arc length ~50 and ~110 of 141: the leg between them cuts the corner
    # (10,10) -> (80,20) -> (90,90) through the zone at (72, 30).
    planted = np.array([1, 70, 155, len(traj) - 1])
    doc, legs = _plan_doc(scen, samples=planted)
    assert legs["nofly_distance"][0] < 8.0  # the planted legs do cross the zone
    folder = _write(doc, scen, tmp_path / "cut")
    found = verify_plan(folder)
    legs_found = [v for v in found if v.get("part") == "mission legs"]
    assert [v["constraint"] for v in legs_found] == ["nofly"]
    assert [v["constraint"] for v in found if v.get("part") != "mission legs"] == []
    assert compare_with_reported(found, doc["violations"]) == legs_found
    assert main(["verify", str(folder)]) == 3
    assert "mission legs" in capsys.readouterr().out


@pytest.mark.parametrize("seed", range(4))
def test_segment_band_against_dense_sampling(seed):
    rng = np.random.default_rng(seed)
    z = rng.uniform(0, 2, (7, 9))
    from fdsjax._terrain import Terrain

    terrain = Terrain.from_array(z, x0=0.0, y0=0.0, dx=1.0, dy=1.0)
    pts = np.column_stack([rng.uniform(0, 8, 6), rng.uniform(0, 6, 6), rng.uniform(0, 4, 6)])
    pts[0, 2] = float(terrain.height(pts[0, :2]))  # a take-off from the ground
    band = segment_band(pts, terrain, 0.5, 1.5)
    rgi = RegularGridInterpolator((np.arange(7.0), np.arange(9.0)), np.asarray(terrain.z, np.float64))
    t = np.linspace(0, 1, 20001)[:, None]
    for k in range(5):
        q = pts[k] + t * (pts[k + 1] - pts[k])
        agl = q[:, 2] - rgi(np.column_stack([q[:, 1], q[:, 0]]))
        assert band["low"][k] <= agl.min() + 1e-9 and agl.min() - band["low"][k] < 1e-3
        assert band["high"][k] >= agl.max() - 1e-9 and band["high"][k] - agl.max() < 1e-3
    assert band["need"][0] == pytest.approx(0.0, abs=1e-5)  # exempt: the ground endpoint
    assert list(band["need"][1:-1]) == [0.5] * 3
    assert band["top"][0] == 1.5 and list(band["top"][1:-1]) == [1.5] * 3
    end = pts[-1, 2] - float(rgi([[pts[-1, 1], pts[-1, 0]]])[0])
    assert band["top"][-1] == pytest.approx(max(1.5, end))
    assert band["need"][-1] == pytest.approx(min(0.5, end))


def test_waypoints_pack_as_mission_item_int_across_the_antimeridian(tmp_path):
    """A raster numbered 179.5..180.5 E: every row packs, longitudes in [-180, 180)."""
    import rasterio
    from pymavlink.dialects.v20 import common as mav
    from rasterio.transform import Affine

    path = tmp_path / "dateline.tif"
    with rasterio.open(path, "w", driver="GTiff", width=41, height=41, count=1, dtype="float32",
                       transform=Affine(0.025, 0, 179.4875, 0, -0.025, 10.5125),
                       crs="EPSG:4326") as dst:
        dst.write(np.full((41, 41), 100.0, dtype=np.float32), 1)
    scen = Scenario.from_dict({
        "unit": "km", "terrain": {"source": str(path)},
        "uav": [{"lonlat": [179.6, 9.6], "agl": 0.2, "max_range": 500, "speed": [100, 200],
                 "max_time": 5, "payload": 1}],
        "target": [{"lonlat": [-179.6, 10.4], "agl": 0.2}],
        "planner": {"key_points": 1},
    })
    u, g = np.array(scen.uavs[0].start), np.array(scen.targets[0].position)
    ctrl = [u, u + (g - u) / 3, u + 2 * (g - u) / 3, g]
    doc = _doc(scen, [_route(scen, 0, 0, ctrl, speed=150.0, wait=0.0, samples=120)])
    out = _write(doc, scen, tmp_path / "out")
    rows = [r.split("\t") for r in (out / "uav0.waypoints").read_text().splitlines()[1:]]
    lons = []
    m = mav.MAVLink(None)
    for r in rows:
        seq, cur, frame, cmd, p1, p2, p3, p4, x, y, z, auto = r
        if int(cmd) != 16:
            continue
        lat, lon = float(x), float(y)
        assert -180.0 <= lon < 180.0 and -90 <= lat <= 90
        lons.append(lon)
        msg = mav.MAVLink_mission_item_int_message(
            1, 1, int(seq), int(frame), int(cmd), int(cur), int(auto), float(p1), float(p2),
            float(p3), float(p4), round(lat * 1e7), round(lon * 1e7), float(z), 0)
        msg.pack(m)  # raises struct.error on an int32 overflow
    assert min(lons) < -179 and max(lons) > 179  # it does cross the antimeridian
    assert len(lons) == 1 + 50  # home, then (no mission.samples here) 50 evenly spaced samples


@pytest.mark.slow
def test_a_users_geographic_scenario_plans_and_verifies(tmp_path, capsys):
    """configs/geo_example.toml: lon/lat + AGL over the built-in DEM, radars of 2.5-3 km, a
    no-fly zone, km/h speeds, no planner settings: a feasible plan that verify finds clean."""
    import json
    from pathlib import Path

    cfg = Path(__file__).resolve().parents[1] / "configs" / "geo_example.toml"
    out = tmp_path / "geo"
    rc = main(["run", str(cfg), "--out", str(out), "--no-figures", "--quiet"])
    cap = capsys.readouterr()
    assert rc == 0, cap.out + cap.err
    assert "planner.pa = " in cap.err  # the derived defaults are printed
    doc = json.loads((out / "plan.json").read_text())
    assert doc["feasible"] and doc["violations"] == []
    assert set(doc["planner"]["derived"]) == {"pa", "aux_offset", "ceiling", "samples"}
    assert doc["scenario"]["warnings"] == []
    assert doc["scenario"]["airspace"] == {"ceiling": None, "min_clearance": 0.1, "max_agl": 1.2}
    assert verify_plan(out) == []
    assert main(["verify", str(out)]) == 0
    for r in doc["routes"]:
        m = r["mission"]
        assert m["min_terrain_clearance"] >= -1e-6  # legs above ground (ends on the ground ok)
        assert m["max_agl"] <= 1.2 + 1e-3
        # Outside every threat, within the plan contract's tolerance (REL_TOL of the radius).
        assert all(d is None or d >= 2.0 * (1 - 2e-4) for d in m["nofly_distance"])
        assert all(d >= rad["radius"] * (1 - 2e-4)
                   for d, rad in zip(m["radar_distance"], doc["scenario"]["radars"]))
