"""The `fdsjax` command: scenario, run, verify; exit codes; nothing half-written."""

import json
from pathlib import Path

import pytest

from fdsjax._contract import check_plan_document
from fdsjax._verify import compare_with_reported, verify_plan
from fdsjax.cli import main

ROOT = Path(__file__).resolve().parents[1]

TINY = """
name = "tiny"
unit = "km"
min_separation = 1.0
order = [[1, 0]]

[terrain]
source = "flat"
height = 0.0
fit_box = [0, 100, 0, 100]

[planner]
population = 10
generations = 8
key_points = 3
samples = 16
groups = 5
pa = [5, 10, 3]
aux_offset = [3, 0, 1]

# UAV 0 takes off from the ground: clearance 0 at the start must not count as a violation.
[[uav]]
start = [10, 10, 0]
max_range = {range0}
speed = [20, 30]
max_time = 10
payload = 1
wait = [0, 2]

[[uav]]
start = [40, 10, 5]
max_range = 500
speed = [20, 40]
max_time = 10
payload = 1
wait = [0, 2]

[[target]]
position = [20, 90, 6]
[[target]]
position = [60, 90, 6]

[[radar]]
center = [80, 50, 0]
radius = 8
k = 8

[[nofly]]
center = [0, 50]
radius = 5
height = 30
"""


def _write(tmp_path, name="tiny.toml", range0=500):
    p = tmp_path / name
    p.write_text(TINY.format(range0=range0))
    return p


def _outputs(out):
    return sorted(p.name for p in Path(out).iterdir())


def test_run_writes_a_checked_plan(tmp_path, capsys):
    cfg = _write(tmp_path)
    out = tmp_path / "out"
    rc = main(["run", str(cfg), "--out", str(out), "--quiet"])
    text = capsys.readouterr().out
    doc = json.loads((out / "plan.json").read_text())
    # This small scenario has a feasible plan (range, speed, order, separation all slack), and
    # the planner must find it: a feasible plan exits 0 with no violations.
    assert doc["feasible"] is True and doc["violations"] == [], doc["violations"]
    assert rc == 0, text
    assert "FEASIBLE" in text and "INFEASIBLE" not in text
    assert check_plan_document(doc) == []
    assert _outputs(out) == sorted(["plan.json", "trajectories.csv", "terrain.tif", "plan_3d.png",
                                    "plan_top.png", "convergence.png", "uav0.waypoints", "uav1.waypoints"])
    assert sorted(doc["assignment"]) == [0, 1]
    assert not [v for v in doc["violations"] if v["constraint"] == "terrain_clearance"]
    assert min(r["min_terrain_clearance"] for r in doc["routes"]) >= 0.0
    assert doc["objective"]["exact_optimum"] is not None
    assert doc["objective"]["total"] >= doc["objective"]["exact_optimum"] - 1e-3
    # the independent verifier finds nothing the plan did not report
    found = verify_plan(out)
    assert found == []
    assert main(["verify", str(out)]) == 0

    # `run` never overwrites: a second run into the same folder is refused before any work
    # and leaves the plan as it was; with --force it replaces the folder whole.
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    capsys.readouterr()
    assert main(["run", str(cfg), "--out", str(out), "--quiet", "--no-figures"]) == 2
    err = capsys.readouterr().err
    assert "not empty" in err and "--force" in err
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    (out / "stale.txt").write_text("from an older run")
    rc = main(["run", str(cfg), "--out", str(out), "--quiet", "--no-figures", "--force",
               "--seed", "7", "--no-polish"])
    assert rc in (0, 3)
    assert _outputs(out) == sorted(["plan.json", "trajectories.csv", "terrain.tif",
                                    "uav0.waypoints", "uav1.waypoints"])
    again = json.loads((out / "plan.json").read_text())
    assert again["planner"]["seed"] == 7
    assert again["polish"] is None and doc["polish"]["pairs_replaced"] >= 0  # --no-polish
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".out")]


def test_infeasible_plan_exits_3_and_lists_the_violation(tmp_path, capsys):
    cfg = _write(tmp_path, range0=20)  # UAV 0 cannot reach any mission point
    out = tmp_path / "out"
    rc = main(["run", str(cfg), "--out", str(out), "--quiet"])
    text = capsys.readouterr().out
    assert rc == 3
    assert "INFEASIBLE" in text and "VIOLATION max_range: uav 0" in text
    doc = json.loads((out / "plan.json").read_text())
    assert doc["feasible"] is False
    assert any(v["constraint"] == "max_range" and v["uav"] == 0 and v["limit"] == 20 for v in doc["violations"])
    assert compare_with_reported(verify_plan(out), doc["violations"]) == []
    assert main(["verify", str(out)]) == 3


BAD_FILES = {
    "missing": (None, "file not found"),
    "malformed": ("name = 'x'\n[[uav]\n", "malformed TOML"),
    "invalid": (TINY.format(range0=-3), "uav[0].max_range: must be > 0, got -3"),
    "raster": (TINY.format(range0=500).replace('source = "flat"', 'source = "junk.tif"'),
               "terrain.source"),
}


@pytest.mark.parametrize("case", sorted(BAD_FILES))
@pytest.mark.parametrize("command", ["run", "scenario"])
def test_bad_input_exits_2_and_writes_nothing(tmp_path, capsys, case, command):
    text, message = BAD_FILES[case]
    cfg = tmp_path / "bad.toml"
    if text is not None:
        cfg.write_text(text)
    (tmp_path / "junk.tif").write_bytes(b"not a raster at all")
    out = tmp_path / "out"
    assert main([command, str(cfg), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert message in err
    assert "Traceback" not in err
    assert not out.exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".out")]


def test_existing_output_is_not_overwritten_without_force(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    assert main(["scenario", "--out", str(out)]) == 2
    assert "--force" in capsys.readouterr().err
    assert (out / "keep.txt").read_text() == "mine"
    assert main(["scenario", "--out", str(out), "--force"]) == 0
    assert _outputs(out) == ["scenario_3d.png", "scenario_top.png"]


def test_scenario_command_on_a_shipped_config(tmp_path, capsys):
    out = tmp_path / "s"
    assert main(["scenario", str(ROOT / "configs" / "experiment2.toml"), "--out", str(out)]) == 0
    assert "8 UAVs, 8 mission points" in capsys.readouterr().out
    assert _outputs(out) == ["scenario_3d.png", "scenario_top.png"]


def test_verify_on_a_folder_without_plan(tmp_path, capsys):
    assert main(["verify", str(tmp_path)]) == 2
    assert "plan.json" in capsys.readouterr().err


def test_out_folder_is_created_with_its_parents(tmp_path):
    """`fdsjax ... --out out/demo` on a fresh clone: `out/` does not exist yet."""
    cfg = _write(tmp_path)
    out = tmp_path / "new" / "deeper" / "demo"
    assert main(["scenario", str(cfg), "--out", str(out)]) == 0
    assert "scenario_top.png" in _outputs(out)


def test_a_failed_write_leaves_no_created_parents(tmp_path):
    from fdsjax._outdir import atomic_output_dir

    out = tmp_path / "new" / "deeper" / "demo"
    with pytest.raises(RuntimeError), atomic_output_dir(out) as tmp:
        (tmp / "half.txt").write_text("x")
        raise RuntimeError("interrupted")
    assert list(tmp_path.iterdir()) == []


def test_out_under_a_file_is_refused(tmp_path, capsys):
    cfg = _write(tmp_path)
    (tmp_path / "afile").write_text("x")
    assert main(["scenario", str(cfg), "--out", str(tmp_path / "afile" / "sub" / "demo")]) == 2
    assert "is not a folder" in capsys.readouterr().err


def test_atomic_output_dir_restores_the_old_folder_when_the_final_rename_fails(tmp_path, monkeypatch):
    import os

    from fdsjax import _outdir

    out = tmp_path / "out"
    out.mkdir()
    (out / "old.txt").write_text("previous result")
    real = os.rename
    calls = []

    def flaky(src, dst):
        calls.append((Path(src).name, Path(dst).name))
        if len(calls) == 2:  # the old folder is moved aside, then the new one fails to move in
            raise OSError("disk full")
        real(src, dst)

    monkeypatch.setattr(_outdir.os, "rename", flaky)
    with pytest.raises(OSError, match="disk full"), _outdir.atomic_output_dir(out, force=True) as tmp:
        (tmp / "new.txt").write_text("new result")
    assert len(calls) == 3 and calls[0][0] == "out" and calls[2][1] == "out"  # moved back
    assert _outputs(out) == ["old.txt"] and (out / "old.txt").read_text() == "previous result"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_exact_line_says_when_the_retimed_plan_is_below_the_enumeration():
    # round 13 (helper r): a plan re-timed after its checks came out at 201.49 where the
    # enumeration's best, scored with the search's speeds and waits, was 1142.66; the summary
    # printed "gap -941".
    from fdsjax.cli import _exact_line

    assert _exact_line(81.6249, 81.6249) == "exact optimum 81.6249 (the plan's gap to it 0)"
    assert "gap to it 0.5" in _exact_line(82.1249, 81.6249)
    line = _exact_line(201.49, 1142.66)
    assert "gap" not in line and "re-timed" in line and "941 below it" in line
