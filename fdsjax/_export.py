"""Plan outputs: the ``fdsjax.plan/1`` document, checked, then written as files.

The planner builds a *plan document*: plain JSON data (dicts, lists, str, int, float, bool,
``None``) in the ``fdsjax.plan/1`` schema of ``plan.json``. :func:`check_plan_document`
checks every key, type and shape of that schema and that no NaN or infinity is anywhere in
it; :func:`write_outputs` refuses a document that fails the check (so nothing NaN ever
reaches a file) and otherwise writes, into an existing folder (the caller wraps it in
``atomic_output_dir`` so the folder appears whole or not at all):

``plan.json``
    The document itself, ``allow_nan=False``; numbers are written with Python's shortest
    round-trip repr, so ``json.load`` gives back exactly the floats that were written.
    Lists of numbers sit on one line each (a trajectory is one point per line).
``trajectories.csv``
    One row per trajectory sample of every route, routes in ``plan.json`` order, header
    ``uav,target,t_h,x_<unit>,y_<unit>,z_<unit>`` (e.g. ``x_km``): the units are in the
    column names, so the file is plain CSV (no comment line) that ``csv``, ``numpy.loadtxt(...,
    skiprows=1)`` and pandas read as is. ``t_h`` is the time in hours since mission start,
    the wait before departure included (the route's ``time_h``); x, y, z are the scenario's
    local frame in the scenario's length unit. Numbers are shortest round-trip reprs.
``terrain.tif``
    ``scenario.terrain.to_geotiff``: the grid exactly as planned over, scenario units, local
    frame (``Terrain.from_raster`` reads back identical arrays; its tags keep the geo-reference).
``plan_3d.png``, ``plan_top.png``, ``convergence.png``
    The team's trajectories over the terrain, radars and no-fly zones (3D and top view), and
    the two convergence curves (pair planning, assignment), one panel each.
``uav<i>.waypoints``
    One QGC WPL 110 mission per UAV (see :func:`mission_rows`). QGC's text reader takes only
    12-field rows after the version line, so the files carry no comments; the frame column
    says which coordinates a row holds.

Mission files (QGC WPL 110, tab-separated ``seq current frame command p1 p2 p3 p4 x y z
autocontinue``):

* row 0 is home, the UAV's start (``current = 1``), command MAV_CMD_NAV_WAYPOINT (16);
* row 1 is MAV_CMD_DO_CHANGE_SPEED (178) in MAV_FRAME_MISSION (2): ``p1 = 1`` (ground speed),
  ``p2`` = the planned speed in m/s, ``p3 = -1`` (throttle unchanged): the deconfliction of
  the plan holds only when each UAV flies its planned speed, so the mission says it;
* then MAV_CMD_NAV_WAYPOINT rows along the route: the trajectory's samples after the first
  (which is the start), decimated to at most ``max_waypoints`` (50) evenly spaced sample
  indices, always including the last sample (the mission point). Every waypoint is exactly
  one trajectory sample.
* **Geo-referenced terrain** (a ``georef`` with a CRS): frame MAV_FRAME_GLOBAL (0), ``x`` =
  latitude, ``y`` = longitude (WGS 84 degrees, through ``georef.local_to_lonlat``, which
  composes any ``fit_box``), ``z`` = altitude in metres = scenario z × metres per unit. With
  ``unit = "km"`` and no ``height_range`` that is the altitude above mean sea level of the
  DEM's datum; with a ``height_range`` or ``fit_box`` the scenario is nominal (stretched),
  and so is this altitude: it is the nominal height in metres, not a real AMSL altitude.
* **No geo-reference** (flat terrain, a raster without CRS): frame MAV_FRAME_LOCAL_ENU (4),
  ``x`` = east and ``y`` = north in metres (the scenario's x and y × metres per unit, origin
  the scenario's origin), ``z`` = up in metres (scenario z × metres per unit). The x/y values
  stand in the latitude/longitude columns, as MAVLink's ``MISSION_ITEM.x/y`` do for local frames.

The wait before departure is not in the mission (MAVLink has no portable "depart at"
command); it is in ``plan.json`` and ``trajectories.csv``.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from ._errors import ProblemsError

__all__ = [
    "MAX_WAYPOINTS",
    "PLAN_CONSTRAINTS",
    "SCHEMA",
    "PlanError",
    "check_plan_document",
    "load_plan",
    "mission_rows",
    "plain",
    "write_outputs",
]

SCHEMA = "fdsjax.plan/1"

#: Constraint names a plan's ``violations`` may use (the verifier uses the same ones).
PLAN_CONSTRAINTS = (
    "terrain_clearance",
    "radar",
    "nofly",
    "turn",
    "max_range",
    "speed",
    "max_time",
    "payload",
    "order",
    "wait",
    "separation",
    "assignment",
    "ceiling",
)

#: Most NAV_WAYPOINT rows per mission file (after home).
MAX_WAYPOINTS = 50

_UNIT_M = {"km": 1000.0, "m": 1.0}

MAV_CMD_NAV_WAYPOINT = 16
MAV_CMD_DO_CHANGE_SPEED = 178
MAV_FRAME_GLOBAL = 0
MAV_FRAME_MISSION = 2
MAV_FRAME_LOCAL_ENU = 4

_MAX_LISTED = 50


class PlanError(ProblemsError):
    """A plan document (or plan.json) failed the schema check; `problems` lists each one."""

    what = "plan document"


# --------------------------------------------------------------------------- plain data


def plain(x: Any) -> Any:
    """A copy of `x` as plain JSON data: numpy/JAX arrays to lists, numpy scalars to Python.

    Tuples become lists. Anything else is returned as is (and flagged by
    :func:`check_plan_document` if it is not JSON data).
    """
    if isinstance(x, dict):
        return {k: plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [plain(v) for v in x]
    if isinstance(x, (bool, int, float, str)) or x is None:
        return x
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray) or hasattr(x, "__array__"):
        return plain(np.asarray(x).tolist())
    return x


# --------------------------------------------------------------------------- schema check


def _is_num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _kind(v) -> str:
    if v is None:
        return "null"
    if isinstance(v, bool):
        return "a boolean"
    if isinstance(v, str):
        return "a string"
    if isinstance(v, dict):
        return "an object"
    if isinstance(v, list):
        return f"a list of {len(v)}"
    if _is_num(v):
        return f"a number ({v!r})"
    return f"{type(v).__name__}"


class _Check:
    """Collects ``field: message`` problems; each helper returns the value or None."""

    def __init__(self):
        self.problems: list[str] = []

    def add(self, field: str, msg: str) -> None:
        self.problems.append(f"{field}: {msg}")

    def table(self, v, field: str, keys: tuple[str, ...]) -> dict | None:
        if not isinstance(v, dict):
            self.add(field, f"expected an object, got {_kind(v)}")
            return None
        missing = [k for k in keys if k not in v]
        for k in missing:
            self.add(f"{field}.{k}" if field else k, "missing (required)")
        return v

    def num(self, v, field: str, *, gt=None, ge=None, le=None, null=False):
        if v is None and null:
            return None
        if not _is_num(v):
            self.add(field, f"expected a number{' or null' if null else ''}, got {_kind(v)}")
            return None
        x = float(v)
        if not math.isfinite(x):
            return None  # the non-finite walk reports it once
        if gt is not None and not x > gt:
            self.add(field, f"must be > {gt:g}, got {x:g}")
        elif ge is not None and not x >= ge:
            self.add(field, f"must be >= {ge:g}, got {x:g}")
        elif le is not None and not x <= le:
            self.add(field, f"must be <= {le:g}, got {x:g}")
        return x

    def integer(self, v, field: str, lo: int | None = None, hi: int | None = None, null=False):
        if v is None and null:
            return None
        if not _is_int(v):
            self.add(field, f"expected an integer{' or null' if null else ''}, got {_kind(v)}")
            return None
        if (lo is not None and v < lo) or (hi is not None and v >= hi):
            rng = f"[{lo}, {hi})" if hi is not None else f">= {lo}"
            self.add(field, f"{v} is out of range {rng}")
            return None
        return v

    def string(self, v, field: str) -> str | None:
        if not isinstance(v, str) or not v:
            self.add(field, f"expected a non-empty string, got {_kind(v)}")
            return None
        return v

    def boolean(self, v, field: str) -> bool | None:
        if not isinstance(v, bool):
            self.add(field, f"expected true or false, got {_kind(v)}")
            return None
        return v

    def vector(self, v, n: int, field: str) -> np.ndarray | None:
        if not isinstance(v, list) or len(v) != n or not all(_is_num(x) for x in v):
            self.add(field, f"expected a list of {n} numbers, got {_kind(v)}")
            return None
        return np.asarray(v, dtype=np.float64)

    def numbers(self, v, field: str, n: int | None = None) -> np.ndarray | None:
        if not isinstance(v, list):
            self.add(field, f"expected a list of numbers, got {_kind(v)}")
            return None
        bad = [k for k, x in enumerate(v) if not _is_num(x)]
        if bad:
            self.add(f"{field}[{bad[0]}]", f"expected a number, got {_kind(v[bad[0]])}")
            return None
        if n is not None and len(v) != n:
            self.add(field, f"expected {n} numbers, got {len(v)}")
            return None
        return np.asarray(v, dtype=np.float64).reshape(len(v))

    def matrix(
        self,
        v,
        rows: int | None,
        cols: int,
        field: str,
        *,
        min_rows: int = 0,
        boolean: bool = False,
        null: bool = False,
    ) -> np.ndarray | None:
        what = "booleans" if boolean else "numbers or null" if null else "numbers"
        if boolean:
            ok_item = lambda x: isinstance(x, bool)
        else:
            ok_item = (lambda x: _is_num(x) or x is None) if null else _is_num
        if not isinstance(v, list):
            self.add(field, f"expected a list of rows of {cols} {what}, got {_kind(v)}")
            return None
        for r, row in enumerate(v):
            if not isinstance(row, list) or len(row) != cols or not all(ok_item(x) for x in row):
                self.add(f"{field}[{r}]", f"expected a row of {cols} {what}, got {_kind(row)}")
                return None
        if rows is not None and len(v) != rows:
            self.add(field, f"expected {rows} rows, got {len(v)}")
            return None
        if len(v) < min_rows:
            self.add(field, f"expected at least {min_rows} rows, got {len(v)}")
            return None
        if null:
            v = [[np.nan if x is None else x for x in row] for row in v]
        return np.asarray(v, dtype=bool if boolean else np.float64).reshape(len(v), cols)


def _walk_bad_values(x, field: str, out: list[str]) -> None:
    """Every NaN / infinity and every non-JSON value anywhere in the document."""
    if isinstance(x, dict):
        for k, v in x.items():
            if not isinstance(k, str):
                out.append(f"{field or '<top>'}: key {k!r} is not a string")
            _walk_bad_values(v, f"{field}.{k}" if field else str(k), out)
    elif isinstance(x, list):
        for k, v in enumerate(x):
            _walk_bad_values(v, f"{field}[{k}]", out)
    elif isinstance(x, float):
        if not math.isfinite(x):
            out.append(f"{field}: not finite ({x!r}); NaN and infinity are not allowed")
    elif not (isinstance(x, (str, int, bool)) or x is None):
        out.append(f"{field}: {type(x).__name__} is not JSON data")


_TOP_KEYS = (
    "schema",
    "units",
    "scenario",
    "planner",
    "assignment",
    "feasible",
    "violations",
    "objective",
    "routes",
    "pairs",
    "min_separation",
    "convergence",
    "timing",
    "versions",
)


def check_plan_document(doc: dict) -> list[str]:
    """Check a plan document against the ``fdsjax.plan/1`` schema.

    Every required key, its type and range, and the shapes that must agree: N UAVs and M
    mission points (from ``scenario``) give ``assignment[N]``, one route per UAV, ``pairs.*``
    N x M; a route's ``trajectory`` S x 3 with ``len(time_h) == S`` (non-decreasing) and
    ``control_points`` (K+3) x 3 (K = ``planner.key_points`` when given, else K >= 1);
    ``route.target == assignment[route.uav]``; violation names from `PLAN_CONSTRAINTS`;
    ``feasible`` is true exactly when ``violations`` is empty. ``pairs.length``, ``time_h``
    and ``fitness`` may hold null where a pair has no finite value. A UAV's ``wait`` window
    ``[min, max]`` (h) is optional in ``scenario.uavs`` (the verifier takes ``[0, 0]``
    without it, the scenario default). The whole document is walked
    for NaN, infinity and non-JSON values. Extra keys are allowed. Numpy and JAX values are
    accepted (they are converted with :func:`plain`).

    Args:
        doc: the plan document.

    Returns:
        The problems, each ``"field: message"`` (at most 50 listed, then a count); empty
        when the document is valid.
    """
    doc = plain(doc)
    c = _Check()
    bad: list[str] = []
    _walk_bad_values(doc, "", bad)
    top = c.table(doc, "", _TOP_KEYS)
    if top is not None:
        _check_top(c, top)
    problems = bad + c.problems
    if len(problems) > _MAX_LISTED:
        extra = len(problems) - _MAX_LISTED
        problems = problems[:_MAX_LISTED] + [f"...: and {extra} more problems"]
    return problems


def _check_top(c: _Check, d: dict) -> None:
    if "schema" in d and d["schema"] != SCHEMA:
        c.add("schema", f"expected {SCHEMA!r}, got {d['schema']!r}")
    if "units" in d:
        u = c.table(d["units"], "units", ("length", "time", "speed"))
        if u is not None:
            length = c.string(u.get("length"), "units.length") if "length" in u else None
            if "time" in u and u["time"] != "h":
                c.add("units.time", f"expected 'h', got {u['time']!r}")
            if length and "speed" in u and u["speed"] != f"{length}/h":
                c.add("units.speed", f"expected {length + '/h'!r}, got {u['speed']!r}")
    n = m = None
    if "scenario" in d:
        n, m = _check_scenario(c, d["scenario"])
    key_points = None
    if "planner" in d:
        p = c.table(d["planner"], "planner", ("seed", "min_clearance", "max_turn_deg"))
        if p is not None:
            if "seed" in p:
                c.integer(p["seed"], "planner.seed", 0)
            if "min_clearance" in p:
                c.num(p["min_clearance"], "planner.min_clearance", ge=0)
            if "max_turn_deg" in p:
                c.num(p["max_turn_deg"], "planner.max_turn_deg", gt=0, le=180)
            if "key_points" in p:
                key_points = c.integer(p["key_points"], "planner.key_points", 1)
    assignment = None
    if "assignment" in d:
        a = d["assignment"]
        if not isinstance(a, list):
            c.add("assignment", f"expected a list of target indices, got {_kind(a)}")
        elif n is not None and len(a) != n:
            c.add("assignment", f"expected one target index per UAV ({n}), got {len(a)}")
        else:
            ok = [c.integer(x, f"assignment[{i}]", 0, m) for i, x in enumerate(a)]
            if all(x is not None for x in ok):
                assignment = ok
    feasible = c.boolean(d["feasible"], "feasible") if "feasible" in d else None
    violations = None
    if "violations" in d:
        violations = _check_violations(c, d["violations"], n, m)
    if feasible is not None and violations is not None and feasible == bool(violations):
        if feasible:
            c.add("feasible", f"true, but violations lists {len(violations)}")
        else:
            c.add("feasible", "false, but violations is empty (each violation must be listed)")
    if "objective" in d:
        o = c.table(
            d["objective"], "objective", ("total", "distance", "time", "penalty", "exact_optimum")
        )
        if o is not None:
            for k in ("total", "distance", "time", "penalty"):
                if k in o:
                    c.num(o[k], f"objective.{k}")
            if "exact_optimum" in o:
                c.num(o["exact_optimum"], "objective.exact_optimum", null=True)
    if "routes" in d:
        _check_routes(c, d["routes"], n, m, key_points, assignment)
    if "pairs" in d:
        p = c.table(d["pairs"], "pairs", ("length", "time_h", "fitness", "feasible"))
        if p is not None:
            for k in ("length", "time_h", "fitness", "feasible"):
                if k in p:
                    c.matrix(
                        p[k],
                        n,
                        m if m is not None else _row_len(p[k]),
                        f"pairs.{k}",
                        boolean=k == "feasible",
                        null=k != "feasible",
                    )
    if "min_separation" in d:
        c.num(d["min_separation"], "min_separation", ge=0, null=True)
    if "convergence" in d:
        cv = c.table(d["convergence"], "convergence", ("pairs", "assignment"))
        if cv is not None:
            for k in ("pairs", "assignment"):
                if k in cv:
                    c.numbers(cv[k], f"convergence.{k}")
    if "timing" in d:
        t = c.table(d["timing"], "timing", ("compile_s", "run_s"))
        if t is not None:
            for k in ("compile_s", "run_s"):
                if k in t:
                    c.num(t[k], f"timing.{k}", ge=0)
    if "versions" in d:
        v = c.table(d["versions"], "versions", ("fdsjax", "jax"))
        if v is not None:
            for k in ("fdsjax", "jax"):
                if k in v:
                    c.string(v[k], f"versions.{k}")


def _row_len(v) -> int:
    if isinstance(v, list) and v and isinstance(v[0], list):
        return len(v[0])
    return 0


def _check_scenario(c: _Check, s) -> tuple[int | None, int | None]:
    s = c.table(
        s,
        "scenario",
        ("name", "terrain", "radars", "nofly", "uavs", "targets", "order", "min_separation"),
    )
    if s is None:
        return None, None
    if "name" in s and not isinstance(s["name"], str):
        c.add("scenario.name", f"expected a string, got {_kind(s['name'])}")
    if "terrain" in s:
        t = c.string(s["terrain"], "scenario.terrain")
        if t is not None:
            p = Path(t)
            if p.is_absolute() or ".." in p.parts or "\\" in t:
                c.add(
                    "scenario.terrain",
                    f"must be a file name relative to the plan folder, got {t!r}",
                )
    # Each threat field: a vector of that many numbers, or "+" for a positive number.
    threat_fields = {
        "radars": (("center", 3), ("radius", "+"), ("k", "+")),
        "nofly": (("center", 2), ("radius", "+"), ("height", "+")),
    }
    for k, fields in threat_fields.items():
        if k not in s:
            continue
        items = s[k]
        if not isinstance(items, list):
            c.add(f"scenario.{k}", f"expected a list, got {_kind(items)}")
            continue
        for r, it in enumerate(items):
            w = f"scenario.{k}[{r}]"
            it = c.table(it, w, tuple(f for f, _ in fields))
            if it is None:
                continue
            for f, spec in fields:
                if f in it:
                    if spec == "+":
                        c.num(it[f], f"{w}.{f}", gt=0)
                    else:
                        c.vector(it[f], spec, f"{w}.{f}")
    n = m = None
    if "uavs" in s:
        uavs = s["uavs"]
        if not isinstance(uavs, list) or not uavs:
            c.add("scenario.uavs", f"expected a non-empty list, got {_kind(uavs)}")
        else:
            n = len(uavs)
            for i, u in enumerate(uavs):
                w = f"scenario.uavs[{i}]"
                u = c.table(u, w, ("start", "max_range", "speed", "max_time", "payload"))
                if u is None:
                    continue
                if "start" in u:
                    c.vector(u["start"], 3, f"{w}.start")
                if "max_range" in u:
                    c.num(u["max_range"], f"{w}.max_range", gt=0)
                if "max_time" in u:
                    c.num(u["max_time"], f"{w}.max_time", gt=0)
                if "payload" in u:
                    c.num(u["payload"], f"{w}.payload", ge=0)
                for key, lo_ok in (("speed", "gt"), ("wait", "ge")):
                    if key not in u:
                        continue
                    v = c.vector(u[key], 2, f"{w}.{key}")
                    if v is not None and np.all(np.isfinite(v)):
                        if (lo_ok == "gt" and not v[0] > 0) or (lo_ok == "ge" and not v[0] >= 0):
                            c.add(
                                f"{w}.{key}",
                                f"minimum must be {'> 0' if lo_ok == 'gt' else '>= 0'}"
                                f", got {v[0]:g}",
                            )
                        elif v[0] > v[1]:
                            c.add(f"{w}.{key}", f"minimum {v[0]:g} is above maximum {v[1]:g}")
    if "targets" in s:
        tg = s["targets"]
        if not isinstance(tg, list) or not tg:
            c.add("scenario.targets", f"expected a non-empty list, got {_kind(tg)}")
        else:
            m = len(tg)
            for j, t in enumerate(tg):
                w = f"scenario.targets[{j}]"
                t = c.table(t, w, ("position", "payload"))
                if t is None:
                    continue
                if "position" in t:
                    c.vector(t["position"], 3, f"{w}.position")
                if "payload" in t:
                    c.num(t["payload"], f"{w}.payload", ge=0)
    if "order" in s:
        o = s["order"]
        if not isinstance(o, list):
            c.add("scenario.order", f"expected a list of [before, after] pairs, got {_kind(o)}")
        else:
            for k, pair in enumerate(o):
                w = f"scenario.order[{k}]"
                if not isinstance(pair, list) or len(pair) != 2 or not all(map(_is_int, pair)):
                    c.add(w, f"expected [before, after] mission-point indices, got {_kind(pair)}")
                    continue
                for x in pair:
                    if m is not None and not 0 <= x < m:
                        c.add(w, f"mission point {x} does not exist ({m} mission points)")
                if pair[0] == pair[1]:
                    c.add(w, f"mission point {pair[0]} cannot come before itself")
    if "min_separation" in s:
        c.num(s["min_separation"], "scenario.min_separation", ge=0)
    return n, m


def _check_violations(c: _Check, v, n, m) -> list | None:
    if not isinstance(v, list):
        c.add("violations", f"expected a list, got {_kind(v)}")
        return None
    for k, item in enumerate(v):
        w = f"violations[{k}]"
        item = c.table(item, w, ("constraint", "uav", "target", "value", "limit"))
        if item is None:
            continue
        if "constraint" in item:
            name = c.string(item["constraint"], f"{w}.constraint")
            if name is not None and name not in PLAN_CONSTRAINTS:
                c.add(
                    f"{w}.constraint",
                    f"unknown constraint {name!r} (one of {', '.join(PLAN_CONSTRAINTS)})",
                )
        if "uav" in item:
            c.integer(item["uav"], f"{w}.uav", 0, n, null=True)
        if "target" in item:
            c.integer(item["target"], f"{w}.target", 0, m, null=True)
        for f in ("value", "limit"):
            if f in item:
                c.num(item[f], f"{w}.{f}")
    return v


def _check_routes(c: _Check, routes, n, m, key_points, assignment) -> None:
    if not isinstance(routes, list):
        c.add("routes", f"expected a list, got {_kind(routes)}")
        return
    if n is not None and len(routes) != n:
        c.add("routes", f"expected one route per UAV ({n}), got {len(routes)}")
    seen: dict[int, int] = {}
    for k, r in enumerate(routes):
        w = f"routes[{k}]"
        r = c.table(
            r,
            w,
            (
                "uav",
                "target",
                "control_points",
                "trajectory",
                "time_h",
                "length",
                "speed",
                "wait_h",
                "min_terrain_clearance",
                "max_heading_change_deg",
            ),
        )
        if r is None:
            continue
        i = c.integer(r.get("uav"), f"{w}.uav", 0, n) if "uav" in r else None
        j = c.integer(r.get("target"), f"{w}.target", 0, m) if "target" in r else None
        if i is not None:
            if i in seen:
                c.add(f"{w}.uav", f"UAV {i} already has a route (routes[{seen[i]}])")
            seen[i] = k
            if j is not None and assignment is not None and assignment[i] != j:
                c.add(f"{w}.target", f"{j}, but assignment[{i}] = {assignment[i]}")
        if "control_points" in r:
            rows = None if key_points is None else key_points + 3
            c.matrix(r["control_points"], rows, 3, f"{w}.control_points", min_rows=4)
        traj = (
            c.matrix(r["trajectory"], None, 3, f"{w}.trajectory", min_rows=2)
            if "trajectory" in r
            else None
        )
        if "time_h" in r:
            t = c.numbers(r["time_h"], f"{w}.time_h", None if traj is None else len(traj))
            if t is not None and np.all(np.isfinite(t)) and np.any(np.diff(t) < 0):
                k0 = int(np.argmax(np.diff(t) < 0))
                c.add(
                    f"{w}.time_h",
                    f"must not decrease (time_h[{k0 + 1}] = {t[k0 + 1]:g} < "
                    f"time_h[{k0}] = {t[k0]:g})",
                )
        for f, kw in (
            ("length", {"ge": 0}),
            ("speed", {"gt": 0}),
            ("wait_h", {"ge": 0}),
            ("min_terrain_clearance", {}),
            ("max_heading_change_deg", {"ge": 0, "le": 180}),
        ):
            if f in r:
                c.num(r[f], f"{w}.{f}", **kw)


# --------------------------------------------------------------------------- reading


def load_plan(path: str | os.PathLike) -> dict:
    """Read and check ``plan.json`` (a file, or a folder holding one).

    Raises:
        PlanError: the file is missing, unreadable, not JSON (``NaN``/``Infinity`` literals
            included), or fails :func:`check_plan_document`; the message lists every problem.
    """
    p = Path(path)
    if p.is_dir():
        p = p / "plan.json"
    src = str(p)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise PlanError([f"plan.json: file not found: {src}"], source=src) from None
    except (OSError, UnicodeDecodeError) as e:
        raise PlanError([f"plan.json: cannot read: {e}"], source=src) from None

    def no_constant(name):
        raise ValueError(f"{name} is not allowed (no NaN or infinity in plan.json)")

    try:
        doc = json.loads(text, parse_constant=no_constant)
    except ValueError as e:
        raise PlanError([f"plan.json: not valid JSON: {e}"], source=src) from None
    problems = check_plan_document(doc)
    if problems:
        raise PlanError(problems, source=src)
    return doc


# --------------------------------------------------------------------------- writing


def _dumps(x, indent: int = 0) -> str:
    """JSON with nested containers indented and every list of scalars on one line."""
    pad = " " * (indent + 1)
    if isinstance(x, dict):
        if not x:
            return "{}"
        items = [f"{pad}{json.dumps(k)}: {_dumps(v, indent + 1)}" for k, v in x.items()]
        return "{\n" + ",\n".join(items) + "\n" + " " * indent + "}"
    if isinstance(x, list) and any(isinstance(v, (dict, list)) for v in x):
        items = [pad + _dumps(v, indent + 1) for v in x]
        return "[\n" + ",\n".join(items) + "\n" + " " * indent + "]"
    return json.dumps(x, allow_nan=False)


def _num(v: float) -> str:
    """Shortest round-trip text of a float (ints stay ints)."""
    if isinstance(v, int) and not isinstance(v, bool):
        return str(v)
    return repr(float(v))


def _output_names(doc: dict) -> list[str]:
    names = ["plan.json", "trajectories.csv", doc["scenario"]["terrain"]]
    names += [f"uav{r['uav']}.waypoints" for r in doc["routes"]]
    return names


_FIGURES = ("plan_3d.png", "plan_top.png", "convergence.png")


def write_outputs(
    doc: dict, scenario, out_dir: str | os.PathLike, *, figures: bool = True
) -> list[Path]:
    """Write a plan document and everything derived from it into an existing folder.

    Writes ``plan.json``, ``trajectories.csv``, the terrain GeoTIFF (named by
    ``doc["scenario"]["terrain"]``, normally ``terrain.tif``), one ``uav<i>.waypoints``
    mission per route and, with ``figures``, ``plan_3d.png``, ``plan_top.png`` and
    ``convergence.png`` (formats in the module docstring). Nothing is written unless the
    document passes :func:`check_plan_document`. Wrap the call in ``atomic_output_dir`` so an
    error half-way leaves no partial folder.

    Args:
        doc: the plan document (plain data; numpy/JAX values are converted).
        scenario: the `Scenario` the plan was made for (its terrain, unit, threats).
        out_dir: an existing folder; none of the files above may exist in it yet.
        figures: also draw the figures (matplotlib, the slow part).

    Returns:
        The paths written, in the order above.

    Raises:
        PlanError: the document fails the schema check or does not match `scenario`
            (every problem listed; nothing written).
        ValueError: `out_dir` is not an existing folder, or already holds an output file.
    """
    doc = plain(doc)
    problems = check_plan_document(doc)
    if not problems:
        problems = _scenario_mismatch(doc, scenario)
    if problems:
        raise PlanError(problems)
    out = Path(out_dir)
    if not out.is_dir():
        raise ValueError(f"out_dir: {out} is not an existing folder")
    names = _output_names(doc) + (list(_FIGURES) if figures else [])
    clash = [nm for nm in names if (out / nm).exists()]
    if clash:
        raise ValueError(f"out_dir: {out} already holds {', '.join(clash)} (refusing to overwrite)")

    unit = doc["units"]["length"]
    written = []
    p = out / "plan.json"
    p.write_text(_dumps(doc) + "\n", encoding="utf-8")
    written.append(p)

    p = out / "trajectories.csv"
    lines = [f"uav,target,t_h,x_{unit},y_{unit},z_{unit}"]
    for r in doc["routes"]:
        head = f"{r['uav']},{r['target']},"
        for t, (x, y, z) in zip(r["time_h"], r["trajectory"]):
            lines.append(head + ",".join(_num(v) for v in (t, x, y, z)))
    p.write_text("\n".join(lines) + "\n", encoding="utf-8")
    written.append(p)

    p = out / doc["scenario"]["terrain"]
    scenario.terrain.to_geotiff(p, unit=scenario.unit)
    written.append(p)

    for r in doc["routes"]:
        p = out / f"uav{r['uav']}.waypoints"
        start = doc["scenario"]["uavs"][r["uav"]]["start"]
        rows = mission_rows(r, start, scenario.terrain, unit)
        text = "QGC WPL 110\n" + "".join("\t".join(_num(v) for v in row) + "\n" for row in rows)
        p.write_text(text, encoding="utf-8")
        written.append(p)

    if figures:
        written += _figures(doc, scenario, out)
    return written


def _scenario_mismatch(doc: dict, scenario) -> list[str]:
    out = []
    s = doc["scenario"]
    if len(s["uavs"]) != scenario.n_uavs:
        out.append(f"scenario.uavs: {len(s['uavs'])} UAVs, the scenario has {scenario.n_uavs}")
    if len(s["targets"]) != scenario.n_targets:
        out.append(
            f"scenario.targets: {len(s['targets'])} mission points, the scenario has "
            f"{scenario.n_targets}"
        )
    if doc["units"]["length"] != scenario.unit:
        out.append(
            f"units.length: {doc['units']['length']!r}, the scenario's unit is {scenario.unit!r}"
        )
    if scenario.terrain is None:
        out.append("scenario: its terrain is not loaded (load_terrain=False)")
    return out


def _waypoint_indices(n_samples: int, max_waypoints: int) -> np.ndarray:
    """Sample indices 1..S-1 (the start is home), at most `max_waypoints`, last always in."""
    idx = np.arange(1, n_samples)
    if len(idx) <= max_waypoints:
        return idx
    return np.unique(np.round(np.linspace(1, n_samples - 1, max_waypoints)).astype(int))


def _lonlat(terrain, xy: np.ndarray) -> np.ndarray | None:
    """WGS 84 (lon, lat) of local points, or None when the terrain is not geo-referenced."""
    georef = getattr(terrain, "georef", None)
    if georef is None or not georef.crs_wkt:
        return None
    ll = np.asarray(georef.local_to_lonlat(xy), dtype=np.float64)
    if not np.all(np.isfinite(ll)):
        raise ValueError("terrain.georef: some route points have no finite longitude/latitude")
    return ll


def mission_rows(
    route: dict, start, terrain, unit: str, *, max_waypoints: int = MAX_WAYPOINTS
) -> list[list]:
    """The QGC WPL 110 rows of one route (format in the module docstring).

    Args:
        route: one ``routes[k]`` entry of a plan document.
        start: the UAV's start ``[x, y, z]`` (home).
        terrain: the scenario's `Terrain` (its ``georef`` decides global or local frame).
        unit: the scenario length unit, ``"km"`` or ``"m"``.
        max_waypoints: most NAV_WAYPOINT rows after home.

    Returns:
        Rows ``[seq, current, frame, command, p1, p2, p3, p4, x, y, z, autocontinue]``.
    """
    if unit not in _UNIT_M:
        raise ValueError(f"unit: must be one of {sorted(_UNIT_M)}, got {unit!r}")
    if isinstance(max_waypoints, bool) or not isinstance(max_waypoints, int) or max_waypoints < 1:
        raise ValueError(f"max_waypoints: must be an integer >= 1, got {max_waypoints!r}")
    k = _UNIT_M[unit]
    traj = np.asarray(route["trajectory"], dtype=np.float64)
    idx = _waypoint_indices(len(traj), max_waypoints)
    pts = np.concatenate([np.asarray(start, dtype=np.float64)[None], traj[idx]], axis=0)
    ll = _lonlat(terrain, pts[:, :2])
    if ll is None:
        frame = MAV_FRAME_LOCAL_ENU
        xyz = pts * k
    else:
        frame = MAV_FRAME_GLOBAL
        xyz = np.stack([ll[:, 1], ll[:, 0], pts[:, 2] * k], axis=-1)  # lat, lon, alt (m)
    speed_ms = float(route["speed"]) * k / 3600.0
    rows = [
        [0, 1, frame, MAV_CMD_NAV_WAYPOINT, 0, 0, 0, 0, *map(float, xyz[0]), 1],
        [1, 0, MAV_FRAME_MISSION, MAV_CMD_DO_CHANGE_SPEED, 1, speed_ms, -1, 0, 0, 0, 0, 1],
    ]
    for q, p in enumerate(xyz[1:]):
        rows.append([q + 2, 0, frame, MAV_CMD_NAV_WAYPOINT, 0, 0, 0, 0, *map(float, p), 1])
    return rows


def _figures(doc: dict, scenario, out: Path) -> list[Path]:
    from . import plot

    routes = [
        (r["uav"], r["target"], np.asarray(r["trajectory"], dtype=np.float64))
        for r in doc["routes"]
    ]
    paths = plot.save_scenario_figures(scenario, out, routes=routes, prefix="plan")
    plt = plot._plt()
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
    curves = (
        ("pairs", "pair planning (ADEA, all UAV–mission-point pairs)", "sum of best path costs"),
        ("assignment", "assignment (permutation DE, Eq. 11)", "best objective"),
    )
    for ax, (key, title, ylabel) in zip(axes, curves):
        h = np.asarray(doc["convergence"][key], dtype=np.float64)
        if h.size:
            plot.convergence({key: h}, ax=ax, title=title, ylabel=ylabel)
            # Penalties (1000 per violation) make early values decades above the final one.
            if np.all(h > 0) and h.max() > 100 * h.min():
                ax.set_yscale("log")
        else:
            ax.set_title(title)
            ax.text(0.5, 0.5, "no data", ha="center", va="center", transform=ax.transAxes)
    fig.tight_layout()
    p = out / "convergence.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    return paths + [p]
