"""The experiment scripts run end to end in their --quick mode (tiny sizes) and write their
results: results.md with our table and the paper's, results.json without NaN/inf, PNG figures.

Slow (each script compiles its solvers: ~1-5 min together on a 2-core machine), so marked
slow; CI still runs it, which keeps the scripts working.
"""

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = {
    "experiment1": ("Table 3", "Re = 2"),
    "experiment2": ("Table 5", "SolF"),
    "experiment3": ("Table 7", "| IV |"),
    "experiment4": ("Wilcoxon", "MOGA"),
    "sweep": ("vmapped", "Python loop"),
}


def _finite(x):
    if isinstance(x, dict):
        return all(_finite(v) for v in x.values())
    if isinstance(x, list):
        return all(_finite(v) for v in x)
    return not isinstance(x, float) or math.isfinite(x)


@pytest.mark.slow
@pytest.mark.parametrize("name", list(SCRIPTS))
def test_quick_mode_writes_results(name, tmp_path):
    out = tmp_path / name
    env = dict(os.environ, PYTHONPATH=str(ROOT), MPLBACKEND="Agg")
    r = subprocess.run([sys.executable, str(ROOT / "experiments" / f"{name}.py"), "--quick",
                        "--out", str(out)], capture_output=True, text=True, env=env, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    md = (out / "results.md").read_text()
    for needle in SCRIPTS[name]:
        assert needle in md, (name, needle)
    assert "shared" in md  # times carry the machine note
    data = json.loads((out / "results.json").read_text())
    assert _finite(data) and data["machine"]["cores"] >= 1
    pngs = sorted(out.glob("*.png"))
    assert pngs and all(p.stat().st_size > 1000 for p in pngs)
    for p in pngs:  # every figure is linked from results.md
        assert p.name in md, p.name
