"""Plan outputs: the ``fdsjax.plan/1`` document, checked, then written as files.

The planner builds a *plan document*: plain JSON data (dicts, lists, str, int, float, bool,
``None``) in the ``fdsjax.plan/1`` schema of ``plan.json`` (the plan contract, ``_contract``:
schema, constraint names, tolerances, :func:`~fdsjax._contract.check_plan_document`);
:func:`write_outputs` refuses a document that fails the check (so nothing NaN ever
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
* then MAV_CMD_NAV_WAYPOINT rows along the route: the trajectory samples the plan chose for
  its mission (``routes[k].mission.samples``, ``fdsjax._waypoints``: at most 50 evenly
  spaced ones, plus more wherever a straight leg between two would break a limit the route
  is judged by), always ending at the last sample (the mission point). Without
  ``mission.samples`` (a plan from another tool), ``max_waypoints`` evenly spaced samples.
  Every waypoint is exactly one trajectory sample.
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
import os
from pathlib import Path

import numpy as np

from ._contract import PlanError, check_plan_document, plain

__all__ = [
    "MAX_WAYPOINTS",
    "infeasible_reasons",
    "mission_rows",
    "write_outputs",
]

#: Most NAV_WAYPOINT rows per mission file (after home).
MAX_WAYPOINTS = 50

_UNIT_M = {"km": 1000.0, "m": 1.0}

MAV_CMD_NAV_WAYPOINT = 16
MAV_CMD_DO_CHANGE_SPEED = 178
MAV_FRAME_GLOBAL = 0
MAV_FRAME_MISSION = 2
MAV_FRAME_LOCAL_ENU = 4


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
        from . import plot

        written += plot.save_plan_figures(doc, scenario, out)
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
    mission = route.get("mission")
    if mission is not None and "samples" in mission:
        idx = np.asarray(mission["samples"], dtype=np.int64)  # legs that keep the limits
    else:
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


def infeasible_reasons(doc: dict) -> list[str]:
    """Why no assignment can be feasible, where the plan document shows it (host, from
    ``pairs`` and ``scenario`` alone): a UAV with no usable pair, a mission point no UAV
    can take, or no assignment of usable pairs at all (scipy's ``linear_sum_assignment`` on
    0/1 costs). A pair is usable when it was searched and found feasible, its route's
    length is within the UAV's ``max_range`` and its time at top speed within ``max_time``
    (the contract's `rel_slack`), and the UAV carries the point's payload. Empty when an
    assignment of usable pairs exists (the violations left are then the search's, or
    separation's and order's, which pairs alone do not say) or the plan is feasible."""
    if doc.get("feasible", True):
        return []
    from ._assign import linear_sum_assignment  # scipy's, without importing scipy.optimize
    from ._contract import rel_slack

    s, pairs = doc["scenario"], doc["pairs"]
    uavs, targets = s["uavs"], s["targets"]
    length = np.asarray(pairs["length"], np.float64)
    n, m = length.shape
    feasible = np.asarray(pairs["feasible"], bool)
    searched = np.asarray(pairs.get("searched", np.ones((n, m), bool)), bool)
    rng = np.array([u["max_range"] for u in uavs], np.float64)[:, None]
    hours = length / np.array([u["speed"][1] for u in uavs], np.float64)[:, None]
    tmax = np.array([u["max_time"] for u in uavs], np.float64)[:, None]
    cap = np.array([u["payload"] for u in uavs], np.float64)[:, None]
    load = np.array([t["payload"] for t in targets], np.float64)[None, :]
    in_range = length <= rng + np.vectorize(rel_slack)(rng)
    in_time = hours <= tmax + np.vectorize(rel_slack)(tmax)
    carries = load <= cap
    usable = feasible & searched & in_range & in_time & carries
    unit = doc["units"]["length"]
    out = []
    for i in np.flatnonzero(~usable.any(axis=1)):
        why = []
        if not (feasible[i] & searched[i]).any():
            why.append("no pair of it was found feasible" if searched[i].any() else
                       "no pair of it was searched")
        else:
            ok = feasible[i] & searched[i]
            k = int(np.argmin(np.where(ok, length[i], np.inf)))
            if not (ok & in_range[i]).any():
                why.append(f"its shortest feasible route ({length[i, k]:.4g} {unit}, to mission "
                           f"point {k}) is longer than its max_range {rng[i, 0]:.4g} {unit}")
            elif not (ok & in_range[i] & in_time[i]).any():
                why.append(f"each feasible route in range takes longer than its max_time "
                           f"{tmax[i, 0]:.4g} h at its top speed")
            else:
                why.append("it carries no payload of a mission point it can reach")
        out.append(f"UAV {int(i)} has no usable mission point: {'; '.join(why)}")
    for j in np.flatnonzero(~usable.any(axis=0)):
        if usable.any(axis=1).all():  # else said above, per UAV
            out.append(f"mission point {int(j)}: no UAV has a usable pair to it (feasible, "
                       "searched, in range and time, payload)")
    if not out and n == m:
        r, c = linear_sum_assignment()(np.where(usable, 0.0, 1.0))
        missing = int(np.sum(~usable[r, c]))
        if missing:
            out.append(f"no assignment gives every UAV a usable pair (feasible, in range and "
                       f"time, payload): the best leaves {missing} UAV(s) without one")
    return out

