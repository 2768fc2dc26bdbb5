"""benchmarks/bench.py --quick runs end to end and writes its table and JSON."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest
from _load import load_script

ROOT = Path(__file__).resolve().parents[1]


def _bench():
    return load_script("fdsjax_bench", "benchmarks/bench.py")


@pytest.mark.slow
def test_quick_bench_writes_table_and_json(tmp_path):
    # The peers (scipy, evosax: the bench extra) only where evosax is installed; the cases
    # themselves always.
    peers = importlib.util.find_spec("evosax") is not None
    bench = _bench()
    res = bench.main(["--quick", "--in-process", "--repeats", "2", "--scipy-pairs", "1",
                      "--cases", "pairs_exp1_re52", "plan_row8", "--out", str(tmp_path)]
                     + ([] if peers else ["--no-peers"]))
    doc = json.loads((tmp_path / "results.json").read_text())
    assert doc["machine"]["cores"] >= 1 and doc["ceilings"]["flops_per_s"] > 0
    pairs = doc["cases"]["pairs_exp1_re52"]
    assert pairs["pairs"] == 4 and pairs["run_s"]["n"] == 2 and pairs["compile_s"]["n"] == 2
    assert pairs["run_s"]["min"] <= pairs["run_s"]["median"] <= pairs["run_s"]["max"]
    assert pairs["evals"] == 4 * 10 * 5  # pairs x population x (generations + 1)
    assert pairs["over_floor"] > 0
    if peers:
        assert pairs["scipy"]["evals"] > 0 and pairs["evals_per_s_over_scipy"] > 0
        assert pairs["evosax"]["seconds_per_generation"] > 0
    else:
        assert "scipy" not in pairs and "evosax" not in pairs
    row = doc["cases"]["plan_row8"]
    assert row["uavs"] == 8 and row["total"] >= row["lower_bound"] - 1e-6
    # N <= 8 with polish: the exact enumeration alone beside the seed (plan(all_methods=False)).
    assert set(row["methods"]) == {"exact", "seed"} and row["chosen"] == "exact"
    st = row["warm_stage_run_s"]
    assert {"pairs", "check_pairs", "assignment", "checks"} <= set(st)
    assert all(v["n"] == 2 and v["min"] >= 0 for v in st.values())
    md = (tmp_path / "results.md").read_text()
    assert "| pairs_exp1_re52 |" in md and "| plan_row8 |" in md and "cores" in md
    assert "Warm `plan()` by stage" in md and "| plan_row8 | 8 | 64 | 28 |" in md
    assert res["cases"].keys() == doc["cases"].keys()
