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
    # Wall and CPU seconds per call for every contestant; cores = CPU-s / wall.
    assert pairs["run_cpu_s"]["n"] == 2 and pairs["cores"] > 0
    assert pairs["evals_per_cpu_s"]["median"] > 0
    if peers:  # each peer its own case (its own process outside --in-process), in doc["peers"]
        sp, ev = doc["peers"]["scipy_exp1_re52"], doc["peers"]["evosax_exp1_re52"]
        assert sp["evals"] > 0 and sp["evals_per_cpu_s"] > 0 and sp["cores"] > 0
        assert ev["seconds_per_generation"] > 0 and ev["run_cpu_s"]["n"] == 2
        # The ratios, recomputed from the contestants' own figures.
        med, cpu = pairs["run_s"]["median"], pairs["run_cpu_s"]["median"]
        assert pairs["evals_per_s_over_scipy"] == pytest.approx(
            pairs["evals"] / med / sp["evals_per_s"])
        assert pairs["evals_per_cpu_s_over_scipy"] == pytest.approx(
            pairs["evals"] / cpu / sp["evals_per_cpu_s"])
        assert pairs["time_per_gen_over_evosax"] == pytest.approx(
            med / pairs["generations"] / ev["seconds_per_generation"])
        assert pairs["cpu_per_gen_over_evosax"] == pytest.approx(
            cpu / ev["run_cpu_s"]["median"])  # the same evaluations and generations
    else:
        assert not doc.get("peers") and "evals_per_s_over_scipy" not in pairs
    row = doc["cases"]["plan_row8"]
    assert row["uavs"] == 8 and row["total"] >= row["lower_bound"] - 1e-6
    # N <= 8 with polish: the exact enumeration alone beside the seed (plan(all_methods=False)).
    assert set(row["methods"]) == {"exact", "seed"} and row["chosen"] == "exact"
    st = row["warm_stage_run_s"]
    assert {"pairs", "check_pairs", "assignment", "checks"} <= set(st)
    assert all(v["n"] == 2 and v["min"] >= 0 for v in st.values())
    md = (tmp_path / "results.md").read_text()
    assert "| pairs_exp1_re52 |" in md and "| plan_row8 |" in md and "cores" in md
    if peers:
        assert "| scipy_exp1_re52 (peer) |" in md and "| evosax_exp1_re52 (peer) |" in md
    assert "Warm `plan()` by stage" in md and "| plan_row8 | 8 | 64 | 28 |" in md
    assert res["cases"].keys() == doc["cases"].keys()
