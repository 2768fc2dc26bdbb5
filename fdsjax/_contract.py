"""The plan contract: the ``fdsjax.plan/1`` document of ``plan.json``, one place for all of it.

Both sides of a plan import this module and nothing of each other: the writer
(``_plan.plan_document``, ``_export.write_outputs``) and the independent checker
(``_verify``). It holds

* the schema name `SCHEMA` and the constraint vocabulary `PLAN_CONSTRAINTS` of a plan's
  ``violations``;
* every tolerance by which a measured value may pass its limit and still count as within it
  (`REL_TOL`, `F32_ULPS`, `ANGLE_TOL_DEG`, with `rel_slack`, `length_slack` and `scene_scale`),
  and the margins of the plan's reports about itself (`REPORT_REL`, `HEADING_REPORT_DEG`).
  The planner's own checks (the search's path feasibility, the pipeline's route checks in
  ``_routecheck``, ``plan_violations``) and the verifier judge with these same numbers, so a
  plan the planner calls feasible is one the verifier accepts;
* :func:`plain`, :func:`check_plan_document` (every key, type, range and the cross-field
  shapes) and :func:`load_plan`.

Tolerances. A length limit ``l`` (terrain clearance, radar and no-fly distance, ceiling,
range, separation, endpoint gap) is violated beyond ``length_slack(l, S)`` =
``REL_TOL * max(1, |l|) + F32_ULPS * eps32 * S``, ``S`` = `scene_scale` of the terrain grid,
its heights and the routes (the planner computes in float32, so a few float32 ulps of the
scene's coordinates are not a violation); a time, speed, wait or payload limit beyond
``rel_slack(l)`` = ``REL_TOL * max(1, |l|)``; a turn limit beyond `ANGLE_TOL_DEG`.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from ._errors import ProblemsError, number_problem

__all__ = [
    "ANGLE_TOL_DEG",
    "F32_ULPS",
    "HEADING_REPORT_DEG",
    "PLAN_CONSTRAINTS",
    "REL_TOL",
    "REPORT_REL",
    "SCHEMA",
    "PlanError",
    "check_plan_document",
    "length_slack",
    "load_plan",
    "plain",
    "rel_slack",
    "scene_scale",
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
    "max_agl",
)

# --------------------------------------------------------------------------- tolerances

#: Relative tolerance of every limit check (the verifier's default ``tol``).
REL_TOL = 1e-4
#: Float32 ulps of the scene's coordinate scale added to a length limit's slack.
F32_ULPS = 16
#: A turn may exceed ``max_turn_deg`` by this much (degrees).
ANGLE_TOL_DEG = 1e-3
#: A plan's reported length, time and separation may differ from the measured by this fraction.
REPORT_REL = 1e-2
#: A plan's reported ``max_heading_change_deg`` may differ from the measured by this (degrees).
HEADING_REPORT_DEG = 0.1

_EPS32 = float(np.finfo(np.float32).eps)


def scene_scale(*arrays) -> float:
    """The largest absolute value over `arrays` (terrain grid, heights, routes), at least 1."""
    flat = [np.abs(np.asarray(a, dtype=np.float64)).ravel() for a in arrays]
    flat = [a for a in flat if a.size]
    return max(1.0, float(max((a.max() for a in flat), default=1.0)))


def rel_slack(limit: float, tol: float = REL_TOL) -> float:
    """How far a time, speed, wait or payload value may pass `limit`: ``tol * max(1, |limit|)``."""
    return tol * max(1.0, abs(float(limit)))


def length_slack(limit: float, scale: float, tol: float = REL_TOL) -> float:
    """How far a length value may pass `limit`: `rel_slack` plus `F32_ULPS` ulps of `scale`."""
    return rel_slack(limit, tol) + F32_ULPS * _EPS32 * scale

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
        bad = number_problem(v, gt=gt, ge=ge, le=le)
        if bad is None:
            return float(v)
        kind, msg = bad
        if kind == "type":
            self.add(field, f"expected a number{' or null' if null else ''}, got {_kind(v)}")
        elif kind == "range":
            self.add(field, msg)
        # "finite": the non-finite walk reports it once
        return None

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
    ``control_points`` (K+3) x 3 (K = ``planner.key_points`` when given, else K >= 1), or
    (factor·K + 3) x 3 with a ``refinement`` table (``refinement.factor``, `fdsjax._refine`);
    ``route.target == assignment[route.uav]``; violation names from `PLAN_CONSTRAINTS`;
    ``feasible`` is true exactly when ``violations`` is empty. ``pairs.length``, ``time_h``
    and ``fitness`` may hold null where a pair has no finite value. The optional
    ``pairs.searched`` (N x M booleans, ``planner.pair_candidates``) marks the pairs searched;
    a pair not searched must not be feasible. A UAV's ``wait`` window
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
    refine = None
    ref = d.get("refinement")
    if ref is not None:
        if not isinstance(ref, dict) or "factor" not in ref:
            c.add("refinement", f"expected null or a table with a factor, got {_kind(ref)}")
        else:
            refine = c.integer(ref["factor"], "refinement.factor", 1)
    if "routes" in d:
        _check_routes(c, d["routes"], n, m, key_points, assignment, refine)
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
            if "searched" in p:  # optional (planner.pair_candidates): pairs searched
                ok = c.matrix(p["searched"], n, m if m is not None else _row_len(p["searched"]),
                              "pairs.searched", boolean=True, null=False)
                feas = p.get("feasible")
                if ok is not None and isinstance(feas, list) and isinstance(p["searched"], list):
                    bad = [(i, j) for i, (fr, sr) in enumerate(zip(feas, p["searched"]))
                           if isinstance(fr, list) and isinstance(sr, list)
                           for j, (f, q) in enumerate(zip(fr, sr)) if f is True and q is False]
                    if bad:
                        c.add("pairs.feasible", f"pair {list(bad[0])} is feasible but was not "
                              f"searched ({len(bad)} such)")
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


def _check_routes(c: _Check, routes, n, m, key_points, assignment, refine=None) -> None:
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
            cp = c.matrix(r["control_points"], None, 3, f"{w}.control_points", min_rows=4)
            # K + 3 rows, or factor * K + 3 where the routes were refined (fdsjax._refine).
            rows = None if key_points is None else key_points * (refine or 1) + 3
            if cp is not None and rows is not None and len(cp) != rows:
                c.add(f"{w}.control_points", f"expected {rows} rows, got {len(cp)}")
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
        if "mission" in r:
            _check_mission(c, r["mission"], f"{w}.mission", None if traj is None else len(traj))


def _check_mission(c: _Check, ms, w: str, n_samples: int | None) -> None:
    """``routes[k].mission``: the waypoint samples flown and the legs' worst values."""
    ms = c.table(ms, w, ("samples", "min_terrain_clearance", "max_agl", "max_z"))
    if ms is None:
        return
    if "samples" in ms:
        s = ms["samples"]
        if not isinstance(s, list) or not s or not all(_is_int(v) for v in s):
            c.add(f"{w}.samples", f"expected a non-empty list of sample indices, got {_kind(s)}")
        elif any(b <= a for a, b in zip(s, s[1:])) or s[0] < 1:
            c.add(f"{w}.samples", "must be increasing trajectory indices >= 1 (0 is home)")
        elif n_samples is not None and s[-1] != n_samples - 1:
            c.add(f"{w}.samples", f"must end at the last trajectory sample {n_samples - 1}, "
                  f"got {s[-1]}")
    for f in ("min_terrain_clearance", "max_agl", "max_z"):
        if f in ms:
            c.num(ms[f], f"{w}.{f}")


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
