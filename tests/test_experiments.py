"""The experiment scripts run end to end in their --quick mode (tiny sizes) and write their
results: results.md with our table and the paper's, results.json without NaN/inf, PNG figures
linked from results.md.

All five run in this one process (their ``main(argv)``, one test each), so jax is imported once; compile
time dominates, so --quick shrinks the planner to population 10, 5 generations, 2 key points,
8 samples (experiments/_common.py QUICK) and Experiment 4 runs two of its five solvers.
"""

import importlib
import json
import math
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = {
    "experiment1": ("Table 3", "Re = 2"),
    "experiment2": ("Table 5", "SolF"),
    "experiment3": ("Table 7", "| IV |"),
    "experiment4": ("Wilcoxon", "MOGA"),
    "sweep": ("vmapped", "Python loop", "generation by generation"),
}


def _check_numbers(name, data):
    """What a script wrote agrees with its own raw numbers."""
    import numpy as np

    if name == "sweep":  # same keys: the loop repeats the vmapped runs (5 generations: exactly)
        cost, loop = np.asarray(data["cost"]), np.asarray(data["loop_cost"])
        assert cost.shape == (4, 2, 1, 2) and np.allclose(cost, loop, rtol=1e-4)
        h = np.asarray(data["history"])
        assert np.all(np.diff(h, axis=-1) <= 0)  # best-so-far never rises
    if name == "experiment1":
        for way in data["ways"].values():
            (row,) = way["rows"]
            c = np.asarray(way["raw"]["2"]["cost"])
            assert c.shape == (2, 2)
            assert np.isclose(row[3], c.mean()) and np.isclose(row[4], c.min())
            assert np.isclose(row[5], c.max())


def _finite(x):
    if isinstance(x, dict):
        return all(_finite(v) for v in x.values())
    if isinstance(x, list):
        return all(_finite(v) for v in x)
    return not isinstance(x, float) or math.isfinite(x)


@pytest.fixture(scope="module")
def scripts_on_path():
    sys.path.insert(0, str(ROOT / "experiments"))
    yield
    sys.path.remove(str(ROOT / "experiments"))
    for name in SCRIPTS:
        sys.modules.pop(name, None)


@pytest.mark.slow
@pytest.mark.parametrize("name", list(SCRIPTS))
def test_quick_mode_writes_results(name, tmp_path, capsys, scripts_on_path):
    needles = SCRIPTS[name]
    out = tmp_path / name
    module = importlib.import_module(name)
    module.main(["--quick", "--out", str(out)])
    capsys.readouterr()
    md = (out / "results.md").read_text()
    for needle in needles:
        assert needle in md, (name, needle)
    assert "load average" in md and "commit" in md  # times carry the machine note
    data = json.loads((out / "results.json").read_text())
    assert _finite(data) and data["machine"]["cores"] >= 1 and data["machine"]["commit"]
    _check_numbers(name, data)
    pngs = sorted(out.glob("*.png"))
    assert pngs and all(p.stat().st_size > 1000 for p in pngs), name
    for p in pngs:  # every figure is linked from results.md
        assert p.name in md, (name, p.name)
