"""experiments/sensitivity.py and experiments/launch_sites.py in their --quick mode.

Compile-bound (a DE and a float64 polish; a vmapped DE over the candidate sites), so both are
slow-marked and run in this one process.
"""

import importlib
import json
import math
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


def _load(name, monkeypatch):
    monkeypatch.syspath_prepend(str(ROOT / "experiments"))
    return importlib.import_module(name)


def _files(out, png):
    md = (out / "results.md").read_text()
    assert f"]({png})" in md and (out / png).stat().st_size > 1000
    # No NaN or inf in the JSON (parse_constant sees only those).
    return json.loads((out / "results.json").read_text(), parse_constant=pytest.fail)


@pytest.mark.slow
def test_sensitivity_gradient_matches_finite_differences(tmp_path, monkeypatch):
    mod = _load("sensitivity", monkeypatch)
    data = mod.main(["--quick", "--out", str(tmp_path)])
    _files(tmp_path, "sensitivity.png")
    # jax.grad against central differences of the same function (float64): the derivative.
    for k, e in data["rel_err_same_key_points"].items():
        assert e < 1e-5, k
    # The route hugs the radar: growing it, or moving it towards the route's side (-y), makes
    # the polished route longer; the gradient agrees with the re-polished differences there.
    g, fd = data["gradient"], data["fd_repolished"]
    assert all(data["repolish_accepted"])
    assert abs(data["radar_gap_km"]) < 1e-2
    assert g["R"] > 0 and fd["R"] > 0 and abs(g["R"] - fd["R"]) < 0.5 * fd["R"]
    assert g["y"] < 0 and fd["y"] < 0 and abs(g["y"] - fd["y"]) < 0.5 * abs(fd["y"])
    # The polished length grows with the radius in the scan, as the sign says.
    lens = np.asarray(data["radius_scan"]["length"])
    assert np.all(np.diff(lens) > 0)
    assert data["polished_length_km"] < data["de_length_km"]


@pytest.mark.slow
def test_launch_sites_picks_the_shortest_feasible_route(tmp_path, monkeypatch):
    mod = _load("launch_sites", monkeypatch)
    data = mod.main(["--quick", "--out", str(tmp_path)])
    _files(tmp_path, "launch_sites.png")
    feas = np.asarray(data["feasibles"])
    lens = np.asarray(data["lengths"], float)
    assert feas.any() and data["candidates"] == feas.size
    b = data["best"]
    assert feas[b] and lens[b] == pytest.approx(lens[feas].min())
    # Each site's start is its grid point, 0.15 km above the DEM there (numpy bilinear).
    import fdsjax

    s = fdsjax.load_scenario(ROOT / "configs" / "demo.toml")
    t = s.terrain
    xs, ys, z = t.xs(), t.ys(), np.asarray(t.z, float)
    for x, y, h in np.asarray(data["starts"], float):
        i, j = np.searchsorted(xs, x) - 1, np.searchsorted(ys, y) - 1
        fx, fy = (x - xs[i]) / (xs[i + 1] - xs[i]), (y - ys[j]) / (ys[j + 1] - ys[j])
        ground = ((1 - fx) * (1 - fy) * z[j, i] + fx * (1 - fy) * z[j, i + 1]
                  + (1 - fx) * fy * z[j + 1, i] + fx * fy * z[j + 1, i + 1])
        assert h == pytest.approx(ground + mod.TAKEOFF_AGL, abs=1e-4)
    assert math.isfinite(data["best_length_km"]) and data["best_length_km"] == lens[b]
