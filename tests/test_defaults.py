"""Planner defaults derived from the scenario, and the warnings a valid scenario earns.

The expected values are worked out by hand from the rule in configs/README.md ("Derived
defaults") for geometries simple enough to do so.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest

from fdsjax import Scenario


def _d(unit="km", s=1.0, **planner):
    """One UAV 120 km east of its mission point, a radar 5 km off the line; s scales lengths."""
    return {
        "unit": unit,
        "terrain": {"source": "flat", "fit_box": [0, 200 * s, 0, 100 * s]},
        "uav": [{"start": [10 * s, 50 * s, 5 * s], "max_range": 1000 * s, "speed": [20 * s, 40 * s],
                 "max_time": 50, "payload": 1}],
        "target": [{"position": [130 * s, 50 * s, 5 * s]}],
        "radar": [{"center": [70 * s, 55 * s, 0], "radius": 10 * s}],
        "planner": {"key_points": 5, **planner},
    }


def test_the_rule_by_hand():
    s = Scenario.from_dict(_d())
    p = s.planner
    # spacing 120 / 6 = 20; dx = 20/3; dy = max(20/3, 1.25*10 - 5); dz = 20/6 (flat: no relief)
    np.testing.assert_allclose(p.pa, [20 / 3, 7.5, 20 / 6])
    np.testing.assert_allclose(p.aux_offset, [20 / 3, 0, 20 / 6])
    np.testing.assert_allclose(p.ceiling, 5 + 2 * 20 / 6)
    assert p.samples == 48  # flat terrain
    assert p.derived == ("pa", "aux_offset", "ceiling", "samples")
    assert s.warnings == ()


def test_the_rule_follows_the_unit():
    km = Scenario.from_dict(_d()).planner
    m = Scenario.from_dict(_d(unit="m", s=1000.0)).planner
    np.testing.assert_allclose(m.pa, np.array(km.pa) * 1000, rtol=1e-9)
    np.testing.assert_allclose(m.aux_offset, np.array(km.aux_offset) * 1000, rtol=1e-9)
    np.testing.assert_allclose(m.ceiling, km.ceiling * 1000, rtol=1e-9)


def test_given_values_are_kept_and_only_the_rest_derived():
    s = Scenario.from_dict(_d(pa=[3, 30, 2], samples=64))
    assert s.planner.pa == (3, 30, 2) and s.planner.samples == 64
    assert s.planner.derived == ("aux_offset", "ceiling")
    np.testing.assert_allclose(s.planner.aux_offset, [3, 0, 1.5])  # from the given Pa
    np.testing.assert_allclose(s.planner.ceiling, 5 + 2 * 2)


def test_the_airspace_caps_the_key_points():
    d = _d()
    d["airspace"] = {"ceiling": 9.0, "max_agl": 6.0}
    p = Scenario.from_dict(d).planner
    assert p.pa[2] == pytest.approx(3.0)  # half the AGL band
    assert p.ceiling == pytest.approx(6.0)  # terrain 0 + max_agl, below the airspace ceiling


def test_samples_stay_48_on_rough_terrain_too():
    # The search bounds the curve between samples soundly (configs/README.md, reading 21);
    # measured, more samples bought no feasible pair on the demo or Experiment 2.
    d = _d()
    d["terrain"] = {"source": "builtin", "fit_box": [0, 200, 0, 100], "height_range": [0, 1]}
    s = Scenario.from_dict(d)
    assert s.planner.samples == 48 and "samples" in s.planner.derived


def test_round_trip_derives_again():
    s = Scenario.from_dict(_d(pa=[3, 30, 2]))
    again = Scenario.from_dict(s.to_dict())
    assert again == s


def test_a_domain_narrower_than_a_threat_warns():
    s = Scenario.from_dict(_d(pa=[6, 2, 1]))
    (w,) = s.warnings
    assert w.startswith("radar[0] (radius 10 km) blocks 1 of 1 UAV-mission-point pairs")
    assert "pa[1] >= 7.5 would" in w
    # Over the radar's top (z 10) the domain can get past it: no warning.
    d = _d(pa=[6, 2, 20], ceiling=40)
    assert Scenario.from_dict(d).warnings == ()
    # A full-space domain is not bounded by Pa.
    assert Scenario.from_dict(_d(pa=[6, 2, 1], domain="full")).warnings == ()


def test_a_weak_radar_warns():
    d = copy.deepcopy(_d())
    d["radar"][0]["k"] = 0.5
    (w,) = Scenario.from_dict(d).warnings
    assert w.startswith("radar[0].k = 0.5 is 0.05 x its radius 10")


def _ridged_tif(path, amplitude_m: float, wavelength_m: float):
    """A GeoTIFF (metres, no CRS) of ridges z = 500 + A sin(2 pi x / wavelength) across x."""
    import rasterio
    from rasterio.transform import Affine

    n, cell = 240, 50.0  # 12 km square
    x = (np.arange(n) + 0.5) * cell
    z = 500.0 + amplitude_m * np.sin(2 * np.pi * x / wavelength_m)
    grid = np.repeat(z[None, :], n, axis=0).astype(np.float32)
    with rasterio.open(path, "w", driver="GTiff", width=n, height=n, count=1, dtype="float32",
                       transform=Affine(cell, 0.0, 0.0, 0.0, -cell, n * cell)) as f:
        f.write(grid, 1)
    return path


@pytest.mark.parametrize("band_km,warns", [(0.1, True), (0.25, False)])
def test_a_band_narrower_than_the_ground_s_ripples_warns(tmp_path, band_km, warns):
    """Ridges of amplitude A = 0.06 km every 0.5 km, far shorter than the spacing of a route's
    8 control points (10 km / 5): no such curve follows them, and the flat curve at mid-height
    leaves the ground within +-A of it, so the spread the warning reports lies in (1.5 A, 2 A]
    (2 A: the flat curve; a curve that cannot resolve the ripples does little better)."""
    tif = _ridged_tif(tmp_path / "ridges.tif", 60.0, 500.0)
    d = {
        "unit": "km",
        "terrain": {"source": str(tif)},
        "airspace": {"min_clearance": 0.02, "max_agl": 0.02 + band_km},
        "uav": [{"xy": [1, 6], "agl": 0.1, "max_range": 100, "speed": [20, 40], "max_time": 5,
                 "payload": 1}],
        "target": [{"xy": [11, 6], "agl": 0.1}],
        "planner": {"key_points": 5},
    }
    from fdsjax import PlannerSettings

    if "refine_factor" in getattr(PlannerSettings, "__dataclass_fields__", {}):
        d["planner"]["refine_factor"] = 1  # the route's 8 control points only
    s = Scenario.from_dict(d)
    msgs = [w for w in s.warnings if w.startswith("airspace: the band")]
    assert bool(msgs) == warns, s.warnings
    if warns:
        spread = float(msgs[0].split("the ground varies by ")[1].split(" ")[0])
        assert 1.5 * 0.06 < spread <= 2 * 0.06 + 1e-3, msgs[0]
