"""Every scenario that validates either plans or says why: never a traceback.

`fdsjax run` over a table of valid-but-hard scenarios. Each must exit 0 (a feasible plan) or
3 (a plan, with its violations listed and the document passing the schema), or 2 with a
message naming the problem. An exception out of `main` (exit 1 for a user) fails the test.

All cases share one shape (2 UAVs, 1 key point, 16 samples, 1 radar, 1 no-fly zone, one
generation), so with the session's persistent compilation cache (tests/conftest.py) the table
costs one compile. After it, each case's cost is its run (level-0 programs): 12 polish steps
and refine factor 2 (not 90 and 8) take the table from 78 to 62 CPU-s (-n 0, loaded); every
stage still runs (a refinement that raises on a short route fails "target at the start").
"""

from __future__ import annotations

import copy
import json

import pytest

from fdsjax._contract import check_plan_document
from fdsjax.cli import main

BASE = {
    "name": "hard",
    "unit": "km",
    "terrain": {"source": "flat", "fit_box": [0, 50, 0, 50]},
    "planner": {"population": 10, "generations": 1, "key_points": 1, "samples": 16,
                "groups": 5, "polish": 0, "polish_steps": 12, "refine_factor": 2},
    "uav": [
        {"start": [5, 5, 1], "max_range": 500, "speed": [20, 30], "max_time": 10, "payload": 1},
        {"start": [10, 5, 1], "max_range": 500, "speed": [20, 30], "max_time": 10, "payload": 1},
    ],
    "target": [{"position": [45, 45, 1]}, {"position": [40, 45, 1]}],
    "radar": [{"center": [48, 2, 0], "radius": 1}],
    "nofly": [{"center": [2, 48], "radius": 1, "height": 5}],
}


def _set(d, path, value):
    keys = path.split(".")
    for k in keys[:-1]:
        d = d[int(k)] if k.isdigit() else d.setdefault(k, {})
    d[int(keys[-1]) if keys[-1].isdigit() else keys[-1]] = value


CASES = {
    # (changes, exits allowed)
    "one key point, one generation": ({}, {0, 3}),
    "target at the start": ({"target.0.position": [5, 5, 1]}, {0, 3}),
    "target straight above the start": ({"target.0.position": [5, 5, 4]}, {0, 3}),
    "both UAVs at one point": ({"uav.1.start": [5, 5, 1]}, {0, 3}),
    "zero Pa": ({"planner.pa": [0, 0, 0], "planner.aux_offset": [0, 0, 0]}, {0, 3}),
    # every start and mission point inside the dome: refused (no route could be feasible)
    "radar covering every mission point": ({"radar.0": {"center": [25, 25, 0], "radius": 80}}, {2}),
    "radar far stronger than its radius": ({"radar.0.k": 1000}, {0, 3}),
    "radar k beyond 1000 R": ({"radar.0.k": 1001}, {2}),
    "weak radar (k << R)": ({"radar.0": {"center": [25, 25, 0], "radius": 10, "k": 0.01}}, {0, 3}),
    "mission point inside a no-fly zone": ({"nofly.0": {"center": [45, 45], "radius": 2, "height": 5}}, {2}),
    "no-fly zone over the whole map": ({"nofly.0": {"center": [25, 25], "radius": 100, "height": 0.5}}, {0, 3}),
    "separation larger than the map": ({"min_separation": 500}, {0, 3}),
    "range far too short": ({"uav.0.max_range": 1, "uav.1.max_range": 1}, {3}),
    "no time to get there": ({"uav.0.max_time": 0.01}, {3}),
    "no payload": ({"uav.0.payload": 0}, {3}),
    "take-off from the ground, clearance band": (
        {"uav.0.start": [5, 5, 0], "airspace": {"min_clearance": 0.5, "max_agl": 2}}, {0, 3}),
    "endpoint above the AGL band": ({"airspace": {"max_agl": 0.5}}, {2}),
    "airspace ceiling under the key-point cap": (
        {"airspace": {"ceiling": 1.5}, "planner.ceiling": 20}, {0, 3}),
    "key-point cap at the endpoints' height": ({"planner.ceiling": 1}, {0, 3}),
    "mission point off the map": ({"target.1.position": [60, 45, 1]}, {2}),
}


def _toml(d, prefix=""):
    """A minimal TOML writer for the scenario dicts above (tables, arrays of tables)."""

    def val(v):
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, list):
            return "[" + ", ".join(val(x) for x in v) + "]"
        return repr(v)

    lines, tables = [], []
    for k, v in d.items():
        if isinstance(v, dict):
            tables.append((k, v))
        elif isinstance(v, list) and v and isinstance(v[0], dict):
            tables.extend((k, x, True) for x in v)
        else:
            lines.append(f"{k} = {val(v)}")
    for t in tables:
        name = prefix + t[0]
        lines.append(f"\n[[{name}]]" if len(t) == 3 else f"\n[{name}]")
        lines.append(_toml(t[1], name + "."))
    return "\n".join(lines)


@pytest.mark.parametrize("case", list(CASES))
def test_valid_but_hard_scenarios_plan_or_say_why(case, tmp_path, capsys):
    changes, allowed = CASES[case]
    d = copy.deepcopy(BASE)
    for path, value in changes.items():
        _set(d, path, value)
    cfg = tmp_path / "hard.toml"
    cfg.write_text(_toml(d))
    out = tmp_path / "out"
    rc = main(["run", str(cfg), "--out", str(out), "--no-figures", "--quiet"])
    cap = capsys.readouterr()
    assert rc in allowed, (rc, cap.out, cap.err)
    if rc == 2:
        assert "fdsjax: error:" in cap.err and not out.exists()
        # The message names a field (``uav[0].start: ...``), not just "invalid".
        assert any(":" in line.split("error:", 1)[-1] for line in cap.err.splitlines()), cap.err
        return
    doc = json.loads((out / "plan.json").read_text())
    assert check_plan_document(doc) == []
    assert doc["feasible"] == (rc == 0)
    assert doc["feasible"] == (not doc["violations"])
    assert ("INFEASIBLE" in cap.out) == (rc == 3)
    # What the CLI warned about is in the plan too.
    warned = [line.split("warning: ", 1)[1] for line in cap.err.splitlines() if "warning: " in line]
    assert doc["scenario"]["warnings"] == warned


def test_the_writer_round_trips():
    import tomllib

    assert tomllib.loads(_toml(BASE)) == BASE
