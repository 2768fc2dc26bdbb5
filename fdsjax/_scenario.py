"""Scenario: UAVs, mission points, threats, terrain source and planner settings.

A scenario is read from a TOML file (`load_scenario`) or built from a dict
(`Scenario.from_dict`). Validation collects *every* problem at once and raises one
`ScenarioError` whose message lists them, each naming its field, e.g.
``uav[3].speed: minimum 60 is above maximum 30``. Everything here runs on the host
(numpy); `Scenario.threats()` and `Scenario.terrain` give the JAX-side pytrees.

The schema (every key, its unit and default) is documented in ``configs/README.md``.
Indices in files are 0-based (UAV i, mission point j), as in ``plan.json``.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from ._errors import ProblemsError, number_problem

__all__ = [
    "UAV",
    "Target",
    "Radar",
    "NoFly",
    "TerrainSpec",
    "Airspace",
    "Weights",
    "PlannerSettings",
    "Scenario",
    "ScenarioError",
    "load_scenario",
]


class ScenarioError(ProblemsError):
    """A scenario failed validation; `problems` lists each problem as ``field: message``."""

    what = "scenario"


# --------------------------------------------------------------------------- records


@dataclasses.dataclass(frozen=True)
class UAV:
    """One UAV (Table 4 columns).

    start: departure point [x, y, z] (length unit); max_range: D_i (Eq. 13–14, length unit);
    speed: (V_min, V_max) (Eq. 15–16, length unit per hour); max_time: T_time (Eq. 17–18, h);
    payload: U_missile, the payload it can carry (Eq. 19–20); wait: (min, max) wait before
    departure T_wait (Eq. 23–24, h).
    """

    start: tuple[float, float, float]
    max_range: float
    speed: tuple[float, float]
    max_time: float
    payload: float
    wait: tuple[float, float] = (0.0, 0.0)


@dataclasses.dataclass(frozen=True)
class Target:
    """One mission point: position [x, y, z] and the payload its strike needs."""

    position: tuple[float, float, float]
    payload: float = 1.0


@dataclasses.dataclass(frozen=True)
class Radar:
    """Radar threat (Eq. 8–9): centre [x, y, z], scan radius R_r, threat degree k.

    k is a length in the scenario unit: the threat at distance d < R_r is (k/d)^4, so it is
    1 at d = k. The default k = R_r makes it 1 on the scan edge, growing inward.
    """

    center: tuple[float, float, float]
    radius: float
    k: float


@dataclasses.dataclass(frozen=True)
class NoFly:
    """No-fly zone (Eq. 10): vertical cylinder with axis at [x, y], radius R_z, height."""

    center: tuple[float, float]
    radius: float
    height: float


@dataclasses.dataclass(frozen=True)
class TerrainSpec:
    """Where the terrain comes from.

    source: ``"builtin"`` (the shipped USGS DEM), ``"flat"`` or a raster path (relative
    paths are resolved against the scenario file's folder). fit_box: optional
    (xmin, xmax, ymin, ymax) the raster is stretched onto; height_range: optional (lo, hi)
    the heights are rescaled to; height: the flat terrain's height; nodata: ``"fill"``
    or ``"error"``; height_unit: the raster's height unit (``None``: the band's declared
    unit, else metres); resample: cells of so many x so many raster pixels, each node the highest pixel within
    reach of its cells, never under the raster's ground (``None``: the raster's own, as 1).
    """

    source: str = "builtin"
    fit_box: tuple[float, float, float, float] | None = None
    height_range: tuple[float, float] | None = None
    height: float = 0.0
    nodata: str = "fill"
    height_unit: str | None = None
    resample: int | None = None


@dataclasses.dataclass(frozen=True)
class Airspace:
    """Where the route may fly, a property of the scenario (``[airspace]``).

    ceiling: highest absolute altitude z anywhere on the route (``math.inf``: none).
    min_clearance: lowest height above the ground between the endpoints (the endpoints
    themselves are exempt, so a take-off from the ground is allowed). max_agl: highest
    height above the ground anywhere on the route (``math.inf``: none). Lengths in the
    scenario unit. ``planner.ceiling`` is a different thing: Alg. 3's cap on key points.
    """

    ceiling: float = math.inf
    min_clearance: float = 0.0
    max_agl: float = math.inf


@dataclasses.dataclass(frozen=True)
class Weights:
    """Cost weights.

    mu, lam, tau: Eq. (11) scale factors of distance, time and penalties. threat,
    terrain, turn: path-cost weights of the threat cost (Eq. 8–10 summed along the flown
    trajectory), the terrain-clearance penalty and the turn-angle penalty. violation: the
    penalty of one violated constraint (1000 in Eq. 14, 16, 18, 20, 22, 24).
    """

    mu: float = 1.0
    lam: float = 1.0
    tau: float = 1.0
    threat: float = 1.0
    terrain: float = 100.0
    turn: float = 100.0
    violation: float = 1000.0


@dataclasses.dataclass(frozen=True)
class PlannerSettings:
    """Search settings (Tables 2, 6 and 8), see configs/README.md for each.

    ``pa``, ``ceiling``, ``aux_offset`` and ``samples`` left as None are derived from the
    scenario when it is loaded with its terrain (``fdsjax._defaults``); ``derived`` names
    the ones that were.
    """

    population: int = 50
    generations: int = 500
    key_points: int = 5
    pa: tuple[float, float, float] | None = None
    ceiling: float | None = None
    aux_offset: tuple[float, float, float] | None = None
    samples: int | None = None
    candidates: int = 16
    pair_candidates: int | str = "auto"
    groups: int = 5
    domain: str = "fds"
    algorithm: str = "adea"
    domain_growth: bool = True
    max_turn_deg: float = 60.0
    threat_margin: float = 0.02
    polish: int = 8
    gradient_polish: bool = True
    polish_steps: int = 90
    refine_factor: int = 8
    F: float = 0.4
    CR: float = 0.5
    seed: int = 0
    weights: Weights = dataclasses.field(default_factory=Weights)
    derived: tuple[str, ...] = ()


@dataclasses.dataclass(frozen=True)
class Scenario:
    """A validated scenario. Build with `load_scenario` or `Scenario.from_dict`."""

    name: str
    unit: str
    uavs: tuple[UAV, ...]
    targets: tuple[Target, ...]
    radars: tuple[Radar, ...] = ()
    nofly: tuple[NoFly, ...] = ()
    order: tuple[tuple[int, int], ...] = ()
    min_separation: float = 0.0
    terrain_spec: TerrainSpec = dataclasses.field(default_factory=TerrainSpec)
    airspace: Airspace = dataclasses.field(default_factory=Airspace)
    planner: PlannerSettings = dataclasses.field(default_factory=PlannerSettings)
    terrain: Any = dataclasses.field(default=None, compare=False, repr=False)
    source: str | None = None
    warnings: tuple[str, ...] = dataclasses.field(default=(), compare=False)

    # ----------------------------------------------------------------- derived arrays
    @property
    def n_uavs(self) -> int:
        return len(self.uavs)

    @property
    def n_targets(self) -> int:
        return len(self.targets)

    def starts(self) -> np.ndarray:
        return np.array([u.start for u in self.uavs], dtype=np.float64).reshape(-1, 3)

    def target_positions(self) -> np.ndarray:
        return np.array([t.position for t in self.targets], dtype=np.float64).reshape(-1, 3)

    def unit_weights(self) -> Weights:
        """``planner.weights`` converted to this scenario's length unit.

        The weights are given per km (the paper's unit, in which the defaults were chosen).
        The terms they weigh have different dimensions: the range cost, the threat integral
        and Eq. (11)'s distance are lengths; the terrain penalty (segment length x depth) is
        a length squared; the turn penalty, Eq. (11)'s time and the violation count have no
        length. So in a scenario in metres ``terrain`` is multiplied by 0.001 and ``turn``,
        ``lam`` and ``violation`` by 1000: every term of the path fitness and of Eq. (11) is
        then 1000 times its value for the same scenario in km, so the search and the
        assignment rank every candidate the same way in either unit. In km they are returned
        as given.
        """
        per_km = _UNITS[self.unit] / _UNITS["km"]
        w = self.planner.weights
        if per_km == 1.0:
            return w
        return dataclasses.replace(w, terrain=w.terrain * per_km, turn=w.turn / per_km,
                                   lam=w.lam / per_km, violation=w.violation / per_km)

    def threats(self, *, margin: float = 0.0):
        """The JAX-side `Threats` pytree of this scenario's radars and no-fly zones.

        margin: grow every radius (and no-fly height) by this fraction, for the search's
        safety margin (``planner.threat_margin``); k is unchanged.
        """
        from ._threats import Threats

        g = 1.0 + margin
        return Threats.create(
            radars=[(r.center, r.radius * g, r.k) for r in self.radars],
            nofly=[(z.center, z.radius * g, z.height * g) for z in self.nofly],
        )

    def replace(self, **changes) -> "Scenario":
        """A copy with some fields changed (planner settings via ``planner=``)."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        """Plain-data form (JSON-ready), the inverse of `from_dict` up to defaults."""
        d = dataclasses.asdict(self)
        d.pop("terrain", None)
        d.pop("source", None)
        d.pop("warnings", None)
        for name in d["planner"].pop("derived"):
            d["planner"][name] = None  # derived again from the scenario on loading
        d["airspace"] = {k: (None if v == math.inf else v) for k, v in d["airspace"].items()}
        d["uav"] = d.pop("uavs")
        d["target"] = d.pop("targets")
        d["radar"] = d.pop("radars")
        d["terrain"] = d.pop("terrain_spec")
        w = d["planner"]["weights"]
        w["lambda"] = w.pop("lam")
        return _lists(d)

    @classmethod
    def from_dict(
        cls,
        data: dict,
        *,
        base_dir: str | Path | None = None,
        source: str | None = None,
        load_terrain: bool = True,
    ) -> "Scenario":
        """Validate a parsed scenario (the TOML layout) and build it.

        Raises:
            ScenarioError: listing every problem found, each naming its field.
        """
        return _build(data, base_dir=base_dir, source=source, load_terrain=load_terrain)


def _lists(x):
    if isinstance(x, dict):
        return {k: _lists(v) for k, v in x.items() if v is not None}
    if isinstance(x, (list, tuple)):
        return [_lists(v) for v in x]
    return x


def load_scenario(path: str | Path, *, load_terrain: bool = True) -> Scenario:
    """Read and validate a TOML scenario file.

    Raises:
        ScenarioError: the file is missing, unreadable, not TOML, or invalid; the message
            lists every problem.
    """
    path = Path(path)
    src = str(path)
    try:
        text = path.read_bytes()
    except FileNotFoundError:
        raise ScenarioError([f"file not found: {src}"], source=src) from None
    except OSError as e:
        raise ScenarioError([f"cannot read file: {e.strerror or e}"], source=src) from None
    try:
        data = tomllib.loads(text.decode("utf-8"))
    except UnicodeDecodeError as e:
        raise ScenarioError([f"not UTF-8 text: {e.reason} at byte {e.start}"], source=src) from None
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError([f"malformed TOML: {e}"], source=src) from None
    return _build(data, base_dir=path.parent, source=src, load_terrain=load_terrain)


# --------------------------------------------------------------------------- validation


class _Errors:
    def __init__(self):
        self.items: list[str] = []

    def add(self, field: str, msg: str) -> None:
        self.items.append(f"{field}: {msg}")


_MISSING = object()


def _take(table: dict, allowed: dict[str, Any], where: str, err: _Errors) -> dict:
    """Split a table into known keys (with defaults) and flag unknown keys."""
    out = {}
    for k in table:
        if k not in allowed:
            close = _closest(k, allowed)
            hint = f" (did you mean '{close}'?)" if close else ""
            err.add(f"{where}{k}" if where else k, f"unknown key{hint}")
    for k, default in allowed.items():
        out[k] = table.get(k, default)
    return out


def _closest(word: str, options) -> str | None:
    import difflib

    m = difflib.get_close_matches(word, list(options), n=1, cutoff=0.6)
    return m[0] if m else None


def _number(v, field: str, err: _Errors, *, positive=False, nonneg=False, required=True):
    if v is _MISSING or v is None:
        if required:
            err.add(field, "missing (required)")
        return None
    bad = number_problem(v, gt=0 if positive else None, ge=0 if nonneg else None)
    if bad is not None:
        kind, msg = bad
        err.add(field, f"{msg}, got {_describe(v)}" if kind == "type" else msg)
        return None
    return float(v)


def _integer(v, field: str, err: _Errors, *, minimum: int | None = None):
    if v is _MISSING or v is None:
        err.add(field, "missing (required)")
        return None
    if isinstance(v, bool) or not isinstance(v, int):
        if isinstance(v, float) and v.is_integer():
            v = int(v)
        else:
            err.add(field, f"expected an integer, got {_describe(v)}")
            return None
    if minimum is not None and v < minimum:
        err.add(field, f"must be >= {minimum}, got {v}")
        return None
    return int(v)


def _vector(v, n: int, field: str, err: _Errors, *, positive=False, nonneg=False):
    if v is _MISSING or v is None:
        err.add(field, "missing (required)")
        return None
    if not isinstance(v, (list, tuple)):
        err.add(field, f"expected a list of {n} numbers, got {_describe(v)}")
        return None
    if len(v) != n:
        err.add(field, f"expected {n} numbers, got {len(v)}")
        return None
    out = []
    ok = True
    for i, x in enumerate(v):
        y = _number(x, f"{field}[{i}]", err, positive=positive, nonneg=nonneg)
        ok &= y is not None
        out.append(y)
    return tuple(out) if ok else None


def _range(v, field: str, err: _Errors, *, nonneg=True, positive=False, strict=False):
    r = _vector(v, 2, field, err, nonneg=nonneg, positive=positive)
    if r is None:
        return None
    lo, hi = r
    if lo > hi or (strict and lo == hi):
        err.add(field, f"minimum {_fmt(lo)} is above maximum {_fmt(hi)}")
        return None
    return r


def _string(v, field: str, err: _Errors, choices=None):
    if not isinstance(v, str):
        err.add(field, f"expected a string, got {_describe(v)}")
        return None
    if choices is not None and v not in choices:
        err.add(field, f"must be one of {', '.join(repr(c) for c in choices)}, got {v!r}")
        return None
    return v


def _describe(v) -> str:
    if isinstance(v, bool):
        return f"a boolean ({str(v).lower()})"
    if isinstance(v, str):
        return f"a string ({v!r})"
    if isinstance(v, dict):
        return "a table"
    if isinstance(v, list):
        return f"a list of {len(v)}"
    return f"{type(v).__name__} ({v!r})"


def _fmt(x: float) -> str:
    return f"{x:g}"


def _table_list(data: dict, key: str, err: _Errors) -> list[dict]:
    v = data.get(key, [])
    if not isinstance(v, list) or not all(isinstance(t, dict) for t in v):
        err.add(key, f"expected an array of tables ([[{key}]]), got {_describe(v)}")
        return []
    return v


_UNITS = {"km": 1000.0, "m": 1.0}


def _build(data: dict, *, base_dir, source, load_terrain: bool) -> Scenario:
    err = _Errors()
    if not isinstance(data, dict):
        raise ScenarioError(["top level: expected a table"], source=source)
    top = _take(
        data,
        {
            "name": "scenario",
            "unit": "km",
            "min_separation": 0.0,
            "order": [],
            "terrain": {},
            "uav": [],
            "target": [],
            "radar": [],
            "nofly": [],
            "airspace": {},
            "planner": {},
            "frame": {},
        },
        "",
        err,
    )
    name = _string(top["name"], "name", err) or "scenario"
    unit = _string(top["unit"], "unit", err, choices=tuple(_UNITS)) or "km"
    min_sep = _number(top["min_separation"], "min_separation", err, nonneg=True)

    # -- UAVs
    uavs = []
    for i, t in enumerate(_table_list(data, "uav", err)):
        w = f"uav[{i}]."
        f = _take(
            t,
            {
                "start": None,
                **_POINT_KEYS,
                "max_range": _MISSING,
                "speed": _MISSING,
                "max_time": _MISSING,
                "payload": _MISSING,
                "wait": [0.0, 0.0],
            },
            w,
            err,
        )
        start = _point(f, "start", w, err)
        rng = _number(f["max_range"], w + "max_range", err, positive=True)
        speed = _range(f["speed"], w + "speed", err, positive=True)
        tmax = _number(f["max_time"], w + "max_time", err, positive=True)
        pay = _number(f["payload"], w + "payload", err, nonneg=True)
        wait = _range(f["wait"], w + "wait", err)
        if None not in (start, rng, speed, tmax, pay, wait):
            uavs.append(UAV(start, rng, speed, tmax, pay, wait))
        else:
            uavs.append(None)
    n_uav_tables = len(uavs)
    if n_uav_tables == 0 and "uav" not in [e.split(":")[0] for e in err.items]:
        err.add("uav", "at least one [[uav]] is required")

    # -- mission points
    targets = []
    for j, t in enumerate(_table_list(data, "target", err)):
        w = f"target[{j}]."
        f = _take(t, {"position": None, **_POINT_KEYS, "payload": 1.0}, w, err)
        pos = _point(f, "position", w, err)
        pay = _number(f["payload"], w + "payload", err, nonneg=True)
        targets.append(Target(pos, pay) if None not in (pos, pay) else None)
    if len(targets) == 0 and "target" not in [e.split(":")[0] for e in err.items]:
        err.add("target", "at least one [[target]] is required")
    if n_uav_tables and targets and n_uav_tables != len(targets):
        err.add(
            "target",
            f"{len(targets)} mission points for {n_uav_tables} UAVs: each UAV takes exactly "
            "one mission point and each mission point one UAV (Eq. 12, N = M)",
        )

    # -- threats
    radars = []
    for r, t in enumerate(_table_list(data, "radar", err)):
        w = f"radar[{r}]."
        f = _take(t, {"center": None, **_POINT_KEYS, "radius": _MISSING, "k": None}, w, err)
        c = _point(f, "center", w, err)
        rad = _number(f["radius"], w + "radius", err, positive=True)
        k = rad if f["k"] is None else _number(f["k"], w + "k", err, positive=True)
        if rad is not None and k is not None and k > _RADAR_MAX_K_RATIO * rad:
            err.add(w + "k", f"must be at most {_RADAR_MAX_K_RATIO:g} x radius = "
                    f"{_fmt(_RADAR_MAX_K_RATIO * rad)} (a length: the threat is (k/d)^4, 1 at "
                    f"distance k), got {_fmt(k)}")
            k = None
        if None not in (c, rad, k):
            radars.append(Radar(c, rad, k))
    nofly = []
    for z, t in enumerate(_table_list(data, "nofly", err)):
        w = f"nofly[{z}]."
        f = _take(t, {"center": None, **_HORIZONTAL_KEYS, "radius": _MISSING, "height": _MISSING},
                  w, err)
        c = _point(f, "center", w, err, vertical=False)
        rad = _number(f["radius"], w + "radius", err, positive=True)
        h = _number(f["height"], w + "height", err, positive=True)
        if None not in (c, rad, h):
            nofly.append(NoFly(c, rad, h))

    # -- order constraints
    order = []
    ov = top["order"]
    if not isinstance(ov, list):
        err.add("order", f"expected a list of [before, after] pairs, got {_describe(ov)}")
        ov = []
    m = len(targets)
    for o, pair in enumerate(ov):
        w = f"order[{o}]"
        if (
            not isinstance(pair, list)
            or len(pair) != 2
            or not all(isinstance(x, int) and not isinstance(x, bool) for x in pair)
        ):
            err.add(w, f"expected [before, after] as two mission-point indices, got {pair!r}")
            continue
        a, b = pair
        bad = [x for x in pair if not 0 <= x < m]
        if bad:
            err.add(w, f"mission point {bad[0]} does not exist (0-based, {m} mission points)")
            continue
        if a == b:
            err.add(w, f"mission point {a} cannot come before itself")
            continue
        order.append((a, b))
    if order and _has_cycle(order, m):
        err.add("order", "the order constraints form a cycle: no plan can satisfy them")

    # -- terrain
    tt = top["terrain"]
    if not isinstance(tt, dict):
        err.add("terrain", f"expected a table, got {_describe(tt)}")
        tt = {}
    f = _take(
        tt,
        {"source": "builtin", "fit_box": None, "height_range": None, "height": 0.0, "nodata": "fill",
         "height_unit": None, "resample": None},
        "terrain.",
        err,
    )
    tsrc = _string(f["source"], "terrain.source", err)
    fit_box = None
    if f["fit_box"] is not None:
        fit_box = _vector(f["fit_box"], 4, "terrain.fit_box", err)
        if fit_box is not None and not (fit_box[0] < fit_box[1] and fit_box[2] < fit_box[3]):
            err.add("terrain.fit_box", "expected [xmin, xmax, ymin, ymax] with xmin < xmax, ymin < ymax")
            fit_box = None
    hr = None
    if f["height_range"] is not None:
        hr = _range(f["height_range"], "terrain.height_range", err, nonneg=False)
    th = _number(f["height"], "terrain.height", err)
    nodata = _string(f["nodata"], "terrain.nodata", err, choices=("fill", "error"))
    from ._terrain import HEIGHT_UNITS

    h_unit = None if f["height_unit"] is None else _string(
        f["height_unit"], "terrain.height_unit", err, choices=HEIGHT_UNITS)
    resample = None if f["resample"] is None else _integer(
        f["resample"], "terrain.resample", err, minimum=1)
    if resample is not None and tsrc in ("builtin", "flat"):
        err.add("terrain.resample", f"only for a raster file (source = {tsrc!r})")
    if h_unit is not None and tsrc in ("builtin", "flat"):
        err.add("terrain.height_unit", f"only for a raster file (source = {tsrc!r} has heights "
                "in metres, or the scenario's unit for 'flat')")
    if tsrc is not None and tsrc not in ("builtin", "flat"):
        p = Path(tsrc)
        if not p.is_absolute() and base_dir is not None:
            p = Path(base_dir) / p
        if not p.exists():
            err.add("terrain.source", f"raster file not found: {p}")
        tsrc = str(p)
    tspec = TerrainSpec(tsrc or "builtin", fit_box, hr, th if th is not None else 0.0,
                        nodata or "fill", h_unit, resample)

    # -- the CRS of crs_xy points
    frame = _frame_crs(top["frame"], err)

    # -- airspace and planner
    airspace = _airspace(top["airspace"], err)
    planner = _planner(top["planner"], err)
    pc = planner.pair_candidates
    if not isinstance(pc, str) and targets and pc > len(targets):
        err.add("planner.pair_candidates", f"must be <= the {len(targets)} mission points "
                f"(K = M searches every pair; 'all' says so), got {pc}")

    if err.items:
        raise ScenarioError(err.items, source=source)

    terrain, terrain_notes = None, []
    if load_terrain:
        import warnings

        from ._terrain import TerrainWarning

        window = _scenario_window(tspec, unit, uavs, targets, radars, nofly, planner,
                                  airspace, source, frame)
        if window is not None:
            terrain_notes.append(window[1])
        try:
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always", TerrainWarning)
                terrain = make_terrain(tspec, unit, window=None if window is None else window[0])
        except ValueError as e:
            raise ScenarioError([f"terrain.source: {e}"], source=source) from None
        for w in caught:  # the terrain's guesses become the scenario's warnings
            if issubclass(w.category, TerrainWarning):
                terrain_notes.append(f"terrain: {w.message}")
            else:
                warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    # Points given in lon/lat, raster CRS or above ground become local [x, y, z] here.
    spec_uavs, spec_targets, spec_radars = uavs, targets, radars
    uavs = [dataclasses.replace(u, start=_place(u.start, f"uav[{i}].", terrain, err, frame))
            for i, u in enumerate(uavs)]
    targets = [dataclasses.replace(g, position=_place(g.position, f"target[{j}].", terrain, err, frame))
               for j, g in enumerate(targets)]
    radars = [dataclasses.replace(r, center=_place(r.center, f"radar[{k}].", terrain, err, frame))
              for k, r in enumerate(radars)]
    nofly = [dataclasses.replace(z, center=_place(z.center, f"nofly[{k}].", terrain, err, frame))
             for k, z in enumerate(nofly)]
    if err.items:
        raise ScenarioError(err.items, source=source)
    if terrain is not None:
        terrain_notes += _agl_over_nodata(tspec, unit, [
            (f"uav[{i}].start", u0.start, u.start) for i, (u0, u) in enumerate(zip(spec_uavs, uavs))
        ] + [(f"target[{j}].position", g0.position, g.position)
             for j, (g0, g) in enumerate(zip(spec_targets, targets))
        ] + [(f"radar[{k}].center", r0.center, r.center)
             for k, (r0, r) in enumerate(zip(spec_radars, radars))])
        uavs = [dataclasses.replace(u, start=_onto_grid(u.start, f"uav[{i}].start", terrain, tspec,
                                                        terrain_notes))
                for i, u in enumerate(uavs)]
        targets = [dataclasses.replace(g, position=_onto_grid(
            g.position, f"target[{j}].position", terrain, tspec, terrain_notes))
            for j, g in enumerate(targets)]

    scen = Scenario(
        name=name,
        unit=unit,
        uavs=tuple(uavs),
        targets=tuple(targets),
        radars=tuple(radars),
        nofly=tuple(nofly),
        order=tuple(order),
        min_separation=min_sep,
        terrain_spec=tspec,
        airspace=airspace,
        planner=planner,
        source=source,
    )
    if terrain is not None:
        from ._defaults import derive_planner, domain_warnings

        scen = dataclasses.replace(scen, terrain=terrain)
        scen = dataclasses.replace(scen, planner=derive_planner(scen))
        geo = _geometry_problems(scen)
        if geo:
            off = _off_terrain(_endpoints(scen.uavs, scen.targets), terrain)
            raise ScenarioError(geo + _crs_xy_hint(off, spec_uavs, spec_targets, terrain, frame),
                                source=source)
        scen = dataclasses.replace(
            scen, warnings=tuple(terrain_notes + _height_warnings(scen) + domain_warnings(scen)))
    return scen


# --------------------------------------------------------------------------- points

_RADAR_MAX_K_RATIO = 1e3  # = _threats.RADAR_MAX_K_RATIO (asserted in the tests)
_HORIZONTAL_KEYS = {"xy": None, "lonlat": None, "crs_xy": None}
_POINT_KEYS = {**_HORIZONTAL_KEYS, "z": None, "agl": None}


@dataclasses.dataclass(frozen=True)
class _PointSpec:
    """A point as written in the file, before the terrain places it.

    horizontal: ("xy" | "lonlat" | "crs_xy", (a, b)); vertical: ("z" | "agl", h) or None
    (for the no-fly zones' 2-D centres).
    """

    horizontal: tuple[str, tuple[float, float]]
    vertical: tuple[str, float] | None


def _point(f: dict, legacy: str, w: str, err: _Errors, *, vertical: bool = True):
    """Read a point given as ``legacy = [x, y(, z)]`` or as one horizontal and one vertical key.

    Returns a tuple (local coordinates, final), a `_PointSpec` (placed later by `_place`),
    or None after recording the problem.
    """
    dims = 3 if vertical else 2
    horiz = [k for k in _HORIZONTAL_KEYS if f.get(k) is not None]
    vert = [k for k in ("z", "agl") if f.get(k) is not None] if vertical else []
    alts = "xy, lonlat or crs_xy" + (" with z or agl" if vertical else "")
    if f[legacy] is not None:
        if horiz or vert:
            err.add(w + legacy, f"give either {legacy} or {alts}, not both "
                    f"(also given: {', '.join(horiz + vert)})")
            return None
        return _vector(f[legacy], dims, w + legacy, err)
    if not horiz:
        err.add(w + legacy, f"missing (required): give {legacy} = [{'x, y, z' if vertical else 'x, y'}] "
                f"or {alts}")
        return None
    if len(horiz) > 1:
        err.add(w + horiz[1], f"give one of xy, lonlat, crs_xy, not {' and '.join(horiz)}")
        return None
    hk = horiz[0]
    hv = _vector(f[hk], 2, w + hk, err)
    if hv is None:
        return None
    if hk == "lonlat":
        lon, lat = hv
        if not -90.0 <= lat <= 90.0:
            err.add(w + "lonlat", f"latitude must be in [-90, 90], got {_fmt(lat)}")
            return None
        from ._terrain import normalise_lon

        hv = (float(normalise_lon(lon)), lat)
    vspec = None
    if vertical:
        if not vert:
            err.add(w + "z", f"missing (required): give the altitude as z (absolute) or agl "
                    f"(above ground) with {hk}")
            return None
        if len(vert) > 1:
            err.add(w + "agl", "give z (absolute) or agl (above ground), not both")
            return None
        vk = vert[0]
        vv = _number(f[vk], w + vk, err, nonneg=vk == "agl")
        if vv is None:
            return None
        vspec = (vk, vv)
    if hk == "xy" and vspec is not None and vspec[0] == "z":
        return (*hv, vspec[1])
    if hk == "xy" and not vertical:
        return hv
    return _PointSpec((hk, hv), vspec)


def _horizontal(pt, w: str, geo, err: _Errors, frame=None):
    """``(x, y)`` in the local frame of a point read by `_point`, by the terrain's `GeoRef`
    ``geo`` (None: a terrain without one), or None after recording the problem. ``frame``:
    the CRS (``[frame] crs``, a rasterio ``CRS``) ``crs_xy`` points are in; None: the raster's."""
    if not isinstance(pt, _PointSpec):
        return (float(pt[0]), float(pt[1]))
    hk, hv = pt.horizontal
    xy = np.asarray(hv, dtype=np.float64)
    if hk in ("lonlat", "crs_xy"):
        if geo is None or ((hk == "lonlat" or frame is not None) and not geo.crs_wkt):
            err.add(w + hk, f"the terrain ({'flat' if geo is None else 'a raster without CRS'}) "
                    "has no geo-reference: give the point as xy (local frame) instead")
            return None
        try:
            if hk == "crs_xy" and frame is not None:
                xy = _from_frame(xy, frame, geo)
            else:
                xy = geo.lonlat_to_local(xy) if hk == "lonlat" else geo.crs_xy_to_local(xy)
        except Exception as e:  # rasterio/PROJ refusing a transform
            err.add(w + hk, f"cannot map {list(hv)} to the local frame: {e}")
            return None
        if not np.all(np.isfinite(xy)):
            err.add(w + hk, f"{list(hv)} has no place in the terrain's CRS")
            return None
    return tuple(float(v) for v in xy)


def _agl_over_nodata(tspec, unit, points) -> list[str]:
    """Notes for points given by ``agl`` whose bilinear ground comes from a nodata cell of the
    raster (filled from the nearest valid cell, or undeclared -9999-like values): their
    altitude is a guess too (over sea stored as nodata, the coast's height). ``points``:
    ``(field, the point as written, placed (x, y, z))``; each reads the raster's 2 x 2 pixels
    under it (a windowed read)."""
    if tspec.source in ("builtin", "flat") or tspec.nodata != "fill":
        return []
    from ._terrain import TerrainError, _pixel_window, _read_band

    out = []
    for field, spec, (x, y, z) in points:
        if not (isinstance(spec, _PointSpec) and spec.vertical and spec.vertical[0] == "agl"):
            continue
        try:
            raw = _read_band(tspec.source, window=lambda m, x=x, y=y: _pixel_window(
                m, (x, x, y, y), unit, tspec.source, pad=0))
        except TerrainError:
            return out
        if raw["window"] is None and raw["band"].size > 4:
            continue  # a file read whole (fdsjax's own): no window to look at
        if raw["invalid"].any():
            out.append(f"{field}: agl = {_fmt(spec.vertical[1])} over nodata of the raster "
                       f"(filled from the nearest valid cell): its ground there, {z - spec.vertical[1]:.4g} "
                       f"{unit}, is a guess, and so is its z = {_fmt(z)}; over sea or a void give z "
                       "(absolute altitude) instead, or fill the raster's nodata first "
                       "(gdal_fillnodata.py; sea: its height)")
    return out


def _crs_xy_hint(off, uavs, targets, terrain, frame) -> list[str]:
    """Where a start or mission point given as ``crs_xy`` is off the terrain (``off``: the
    fields `_off_terrain` names): which CRS its numbers were read in, and how to give
    another (one line, or none)."""
    given = {f"uav[{i}].start" for i, u in enumerate(uavs)
             if isinstance(u.start, _PointSpec) and u.start.horizontal[0] == "crs_xy"}
    given |= {f"target[{j}].position" for j, g in enumerate(targets)
              if isinstance(g.position, _PointSpec) and g.position.horizontal[0] == "crs_xy"}
    if not any(f in given for f in off) or terrain.georef is None or not terrain.georef.crs_wkt:
        return []
    if frame is not None:
        name = frame.to_string()
        return [f"frame.crs: crs_xy points are read in {name}; is that their CRS?"]
    from rasterio.crs import CRS

    crs = CRS.from_wkt(terrain.georef.crs_wkt)
    name = crs.to_string() if crs.to_epsg() else "the raster's CRS"
    return [f"frame.crs: crs_xy points are read in the raster's CRS ({name}); points in another "
            "CRS need [frame] crs = \"EPSG:...\" (or give them as lonlat)"]


def _from_frame(XY, frame, geo) -> np.ndarray:
    """``crs_xy`` in the CRS ``frame`` to the local frame of `GeoRef` ``geo``."""
    from rasterio.crs import CRS
    from rasterio.warp import transform

    crs = CRS.from_wkt(geo.crs_wkt)
    if geo.geographic:  # through lon/lat: the raster may number longitudes 0..360
        lon, lat = transform(frame, "EPSG:4326", [XY[0]], [XY[1]])
        return geo.lonlat_to_local(np.array([lon[0], lat[0]]))
    X, Y = transform(frame, crs, [XY[0]], [XY[1]])
    return geo.crs_xy_to_local(np.array([X[0], Y[0]]))


def _frame_crs(ft, err: _Errors):
    """``[frame] crs``: the CRS every ``crs_xy`` point is given in (a rasterio ``CRS``), or
    None (the raster's own CRS)."""
    if not isinstance(ft, dict):
        err.add("frame", f"expected a table, got {_describe(ft)}")
        return None
    f = _take(ft, {"crs": None}, "frame.", err)
    if f["crs"] is None:
        return None
    name = _string(f["crs"], "frame.crs", err)
    if name is None:
        return None
    from rasterio.crs import CRS
    from rasterio.errors import CRSError

    try:
        return CRS.from_user_input(name)
    except CRSError as e:
        err.add("frame.crs", f"not a CRS PROJ knows (an 'EPSG:32633' code, WKT or a PROJ "
                f"string): {name!r} ({e})")
        return None


def _place(pt, w: str, terrain, err: _Errors, frame=None):
    """Local coordinates of a point read by `_point` (needs the terrain for geo or agl)."""
    if not isinstance(pt, _PointSpec):
        return pt
    hk, hv = pt.horizontal
    if terrain is None:
        err.add(w + (hk if hk != "xy" else pt.vertical[0]),
                "needs the terrain to place the point (load_terrain=False)")
        return None
    xy = _horizontal(pt, w, terrain.georef, err, frame)
    if xy is None:
        return None
    x, y = xy
    if pt.vertical is None:
        return (x, y)
    vk, vv = pt.vertical
    if vk == "z":
        return (x, y, vv)
    import equinox as eqx

    from ._xla import host_put

    # Jitted, one program for every point (op by op, Terrain.height is ~20 eager programs,
    # each compiled in every cold process).
    ground = float(eqx.filter_jit(type(terrain).height)(
        terrain, host_put(np.array([x, y], dtype=np.float32))))
    return (x, y, ground + vv)


def _onto_grid(p, field: str, terrain, spec, notes: list[str]):
    """A start or mission point on the raster but outside its pixel centres (the grid's
    extent) by at most half a pixel, in the raster's outer half pixels (an edge pixel's centre
    given in lon/lat rounds to either side), moved onto the extent's edge, with a note when it
    moved by more than 1e-6 of the grid's size; anything farther out is left for
    `_geometry_problems` to refuse. The terrain there is the edge's (heights are clamped), so
    an ``agl`` height holds. A ``"flat"`` terrain has no pixels: only the 1e-6 applies."""
    xmin, xmax, ymin, ymax = terrain.extent
    tiny = 1e-6 * max(xmax - xmin, ymax - ymin)
    hx, hy = (tiny, tiny) if spec.source == "flat" else (
        0.5 * float(terrain.dx) + tiny, 0.5 * float(terrain.dy) + tiny)
    x, y = p[0], p[1]
    if not (xmin - hx <= x <= xmax + hx and ymin - hy <= y <= ymax + hy):
        return p
    cx, cy = min(max(x, xmin), xmax), min(max(y, ymin), ymax)
    moved = math.hypot(cx - x, cy - y)
    if moved == 0.0:
        return p
    if moved > tiny:
        notes.append(f"{field}: ({_fmt(x)}, {_fmt(y)}) is {moved:.3g} outside the terrain's "
                     f"pixel centres x [{_fmt(xmin)}, {_fmt(xmax)}], y [{_fmt(ymin)}, "
                     f"{_fmt(ymax)}], inside its edge pixel: moved onto the edge "
                     f"({_fmt(cx)}, {_fmt(cy)})")
    return (cx, cy, *p[2:])


def _has_cycle(order, m) -> bool:
    succ = {i: [] for i in range(m)}
    for a, b in order:
        succ[a].append(b)
    state = [0] * m  # 0 new, 1 on stack, 2 done

    def visit(v) -> bool:
        state[v] = 1
        for w in succ[v]:
            if state[w] == 1 or (state[w] == 0 and visit(w)):
                return True
        state[v] = 2
        return False

    return any(state[v] == 0 and visit(v) for v in range(m))


_PLANNER_DEFAULTS = dataclasses.asdict(PlannerSettings())
#: ``planner.algorithm`` choices: the pair solver (fdsjax._de.select.make_solver).
ALGORITHMS = ("adea", "de", "msfde", "moga")
_WEIGHT_KEYS = {"mu": "mu", "lambda": "lam", "tau": "tau", "threat": "threat", "terrain": "terrain",
                "turn": "turn", "violation": "violation"}


def _planner(pt, err: _Errors) -> PlannerSettings:
    if not isinstance(pt, dict):
        err.add("planner", f"expected a table, got {_describe(pt)}")
        pt = {}
    allowed = {k: v for k, v in _PLANNER_DEFAULTS.items() if k not in ("weights", "derived")}
    allowed["weights"] = {}
    if "min_clearance" in pt:
        err.add("planner.min_clearance", "moved: it is a property of the airspace now, "
                "write it as [airspace] min_clearance")
        pt = {k: v for k, v in pt.items() if k != "min_clearance"}
    f = _take(pt, allowed, "planner.", err)
    d = PlannerSettings()
    kw = {}
    kw["population"] = _integer(f["population"], "planner.population", err, minimum=6)
    kw["generations"] = _integer(f["generations"], "planner.generations", err, minimum=1)
    kw["key_points"] = _integer(f["key_points"], "planner.key_points", err, minimum=1)
    kw["samples"] = _optional(f["samples"], lambda v: _integer(v, "planner.samples", err, minimum=8))
    kw["candidates"] = _integer(f["candidates"], "planner.candidates", err, minimum=1)
    kw["pair_candidates"] = _pair_candidates(f["pair_candidates"], err)
    kw["groups"] = _integer(f["groups"], "planner.groups", err, minimum=1)
    kw["seed"] = _integer(f["seed"], "planner.seed", err, minimum=0)
    kw["polish"] = _integer(f["polish"], "planner.polish", err, minimum=0)
    kw["polish_steps"] = _integer(f["polish_steps"], "planner.polish_steps", err, minimum=1)
    kw["refine_factor"] = _integer(f["refine_factor"], "planner.refine_factor", err, minimum=1)
    kw["gradient_polish"] = f["gradient_polish"]
    if not isinstance(kw["gradient_polish"], bool):
        err.add("planner.gradient_polish",
                f"expected true or false, got {_describe(kw['gradient_polish'])}")
        kw["gradient_polish"] = None
    kw["pa"] = _optional(f["pa"], lambda v: _vector(v, 3, "planner.pa", err, nonneg=True))
    kw["aux_offset"] = _optional(f["aux_offset"], lambda v: _vector(v, 3, "planner.aux_offset", err))
    kw["ceiling"] = _optional(f["ceiling"], lambda v: _number(v, "planner.ceiling", err))
    kw["max_turn_deg"] = _number(f["max_turn_deg"], "planner.max_turn_deg", err, positive=True)
    kw["threat_margin"] = _number(f["threat_margin"], "planner.threat_margin", err, nonneg=True)
    if kw["max_turn_deg"] is not None and kw["max_turn_deg"] > 180:
        err.add("planner.max_turn_deg", f"must be <= 180 degrees, got {_fmt(kw['max_turn_deg'])}")
    kw["F"] = _number(f["F"], "planner.F", err, positive=True)
    kw["CR"] = _number(f["CR"], "planner.CR", err, nonneg=True)
    if kw["CR"] is not None and kw["CR"] > 1:
        err.add("planner.CR", f"must be in [0, 1], got {_fmt(kw['CR'])}")
    kw["domain"] = _string(f["domain"], "planner.domain", err, choices=("fds", "full"))
    kw["algorithm"] = _string(f["algorithm"], "planner.algorithm", err, choices=ALGORITHMS)
    kw["domain_growth"] = f["domain_growth"]
    if not isinstance(kw["domain_growth"], bool):
        err.add("planner.domain_growth", f"expected true or false, got {_describe(kw['domain_growth'])}")
        kw["domain_growth"] = None
    if kw["population"] and kw["groups"] and kw["population"] % kw["groups"]:
        err.add(
            "planner.groups",
            f"population {kw['population']} cannot be split into {kw['groups']} equal groups "
            "(Alg. 4 divides the population into groups of the same size)",
        )
    wt = f["weights"]
    if not isinstance(wt, dict):
        err.add("planner.weights", f"expected a table, got {_describe(wt)}")
        wt = {}
    wdef = dataclasses.asdict(Weights())
    wf = _take(wt, {k: wdef[v] for k, v in _WEIGHT_KEYS.items()}, "planner.weights.", err)
    wkw = {}
    for k, attr in _WEIGHT_KEYS.items():
        wkw[attr] = _number(wf[k], f"planner.weights.{k}", err, nonneg=True)
    if any(v is None for v in kw.values()) or any(v is None for v in wkw.values()):
        return d  # a problem was recorded; the scenario is refused
    kw = {k: (None if v is _UNSET else v) for k, v in kw.items()}
    return PlannerSettings(weights=Weights(**wkw), **kw)


def _pair_candidates(v, err: _Errors):
    """``planner.pair_candidates``: "auto", "all" or an integer K >= 1 (K <= M is checked
    with the mission points)."""
    if isinstance(v, str):
        if v in ("auto", "all"):
            return v
        err.add("planner.pair_candidates", f"expected 'auto', 'all' or an integer >= 1 (mission "
                f"points searched per UAV), got {v!r}")
        return None
    if (v is _MISSING or v is None or isinstance(v, bool) or not isinstance(v, (int, float))
            or (isinstance(v, float) and not v.is_integer())):
        err.add("planner.pair_candidates", f"expected 'auto', 'all' or an integer >= 1 (mission "
                f"points searched per UAV), got {_describe(v)}")
        return None
    return _integer(v, "planner.pair_candidates", err, minimum=1)


def _optional(v, read):
    """None when the key was not given (derive it later), else the value `read` returns."""
    return _UNSET if v is None else read(v)


class _Unset:
    pass


_UNSET = _Unset()


def _airspace(at, err: _Errors) -> Airspace:
    if not isinstance(at, dict):
        err.add("airspace", f"expected a table, got {_describe(at)}")
        at = {}
    f = _take(at, {"ceiling": None, "min_clearance": 0.0, "max_agl": None}, "airspace.", err)
    ceiling = math.inf if f["ceiling"] is None else _number(f["ceiling"], "airspace.ceiling", err)
    clear = _number(f["min_clearance"], "airspace.min_clearance", err, nonneg=True)
    agl = math.inf if f["max_agl"] is None else _number(f["max_agl"], "airspace.max_agl", err,
                                                          positive=True)
    if None in (ceiling, clear, agl):
        return Airspace()
    if clear >= agl:
        err.add("airspace.max_agl", f"must be above airspace.min_clearance = {_fmt(clear)}, "
                f"got {_fmt(agl)} (the band [min_clearance, max_agl] above ground is empty)")
        return Airspace()
    return Airspace(ceiling=ceiling, min_clearance=clear, max_agl=agl)


def make_terrain(spec: TerrainSpec, unit: str, *, window=None):
    """Load the terrain a `TerrainSpec` names, in the scenario's length unit (a raster file:
    only ``window``, ``(xmin, xmax, ymin, ymax)`` local, where given; `_scenario_window`)."""
    from ._terrain import Terrain

    if spec.source == "flat":
        box = spec.fit_box or (0.0, 100.0, 0.0, 100.0)
        return Terrain.flat(spec.height, box=box)
    if spec.source == "builtin":
        return Terrain.builtin(unit=unit, fit_box=spec.fit_box, height_range=spec.height_range)
    return Terrain.from_raster(
        spec.source, unit=unit, fit_box=spec.fit_box, height_range=spec.height_range,
        nodata=spec.nodata, height_unit=spec.height_unit, window=window,
        resample=spec.resample or 1,
    )


#: A raster file of more cells than this is read only over the window the scenario needs
#: (`_scenario_window`); smaller ones (the built-in DEM's 1.4e5, a 1800 x 1800 10 m DEM's
#: 3.2e6) are read whole, as before.
WINDOW_MIN_CELLS = 4_000_000
#: A window of more than this fraction of the raster's cells reads the whole raster instead.
WINDOW_MAX_FRACTION = 0.5
#: Each threat's disc is taken this much wider (x its radius) into the window: a route
#: round it passes outside its edge.
WINDOW_THREAT_PAD = 0.25
#: The window's box is grown by this fraction of its larger side on every side.
WINDOW_PAD = 0.05


def _pair_reach(U, T, pa, aux, n_key: int, growth: bool, ranges) -> np.ndarray:
    """Per pair ``[N, M, 4]`` (xmin, xmax, ymin, ymax): a box holding every route the search
    can fly between U_i and T_j, cut to the ellipse of the UAV's range where that is smaller.

    The route is a B-spline inside the convex hull of its control points U, A, the K key
    points and T (`_domain`). Key point i lies in a box centred on the segment U-T with
    half-widths a Pa_x along it and c Pa_y across it ((a, c) = (1, 1), or a rung of
    `_pairs.GROWTH_LADDER` where the domain grows): along x such a box reaches
    ``h_x = a Pa_x |cos t| + c Pa_y |sin t|`` from its centre, along y ``h_y = a Pa_x |sin t|
    + c Pa_y |cos t|`` (t the heading U -> T). The last box's centre may move off the segment
    by at most a key-point spacing |T - U|/(K+1) round T (the approach point), and A lies at
    |aux_offset| from U (turned off the track or not). So the hull lies in the union of
    bbox(U, T) grown by (h_x, h_y), T's box grown by the spacing more, and U's by |aux_xy|.
    A route of horizontal length at most the UAV's range R lies in the ellipse with foci U, T
    and major axis R: where R > |T - U| the box is cut to that ellipse's bounding box."""
    from ._pairs import GROWTH_LADDER

    rungs = [(1.0, 1.0)] + ([(a, c) for a, c, _ in GROWTH_LADDER] if growth else [])
    u, t = U[:, None, :2], T[None, :, :2]
    d = t - u
    L = np.hypot(d[..., 0], d[..., 1])
    with np.errstate(invalid="ignore", divide="ignore"):
        cs = np.abs(np.where(L > 0, d[..., 0] / L, 1.0))
        sn = np.abs(np.where(L > 0, d[..., 1] / L, 1.0))
    hx = np.max([a * pa[0] * cs + c * pa[1] * sn for a, c in rungs], axis=0)
    hy = np.max([a * pa[0] * sn + c * pa[1] * cs for a, c in rungs], axis=0)
    h = np.stack([hx, hy], axis=-1)
    sp = (L / (n_key + 1))[..., None]
    ra = math.hypot(aux[0], aux[1])
    lo = np.minimum.reduce([np.minimum(u, t) - h, t - h - sp, u - ra + 0 * t])
    hi = np.maximum.reduce([np.maximum(u, t) + h, t + h + sp, u + ra + 0 * t])
    R = np.asarray(ranges, np.float64)[:, None] * np.ones_like(L)
    a = 0.5 * R
    b = np.sqrt(np.maximum(a * a - 0.25 * L * L, 0.0))
    e = np.stack([np.hypot(a * cs, b * sn), np.hypot(a * sn, b * cs)], axis=-1)
    m = 0.5 * (u + t)
    cut = (R > L)[..., None]
    lo = np.where(cut, np.maximum(lo, m - e), lo)
    hi = np.where(cut, np.minimum(hi, m + e), hi)
    return np.stack([lo[..., 0], hi[..., 0], lo[..., 1], hi[..., 1]], axis=-1)


def _scenario_window(tspec, unit, uavs, targets, radars, nofly, planner, airspace, source,
                     frame=None):
    """The part of a large raster file the scenario needs: ``((xmin, xmax, ymin, ymax),
    note)`` in the local frame, or None to read it whole.

    The rule: the box of every start, mission point and threat disc (each disc
    `WINDOW_THREAT_PAD` wider), and of every UAV-mission-point pair's search domain with its
    growth (`_pair_reach`: the convex hull of the route's control points, cut to the range
    ellipse), and of the endpoints grown by Pa_y (what the derived defaults read of the
    terrain), grown by `WINDOW_PAD` of its larger side. Pa and the auxiliary point are the
    file's or derived as `_defaults.derived_defaults` derives them on the whole raster's
    extent (so they bound the ones derived on the window). Only for a raster file of more
    than `WINDOW_MIN_CELLS` cells, without ``fit_box``/``height_range``, in the FDS domain
    (full space spans the terrain); a window over `WINDOW_MAX_FRACTION` of the raster reads
    it whole. A start or mission point off the raster is refused here, before any pixel is
    read (the message `_geometry_problems` gives)."""
    if (tspec.source in ("builtin", "flat") or tspec.fit_box is not None
            or tspec.height_range is not None or planner.domain != "fds"):
        return None
    from ._terrain import Terrain, TerrainError, raster_frame

    try:
        fr = raster_frame(tspec.source, unit=unit)
    except TerrainError:
        return None  # the full read says what is wrong
    if fr is None or fr["shape"][0] * fr["shape"][1] <= WINDOW_MIN_CELLS:
        return None
    geo, (xmin, xmax, ymin, ymax) = fr["georef"], fr["extent"]
    scratch = _Errors()
    place = lambda pts, w: [_horizontal(p, w.format(k), geo, scratch, frame)  # noqa: E731
                            for k, p in enumerate(pts)]
    S = place([u.start for u in uavs], "uav[{}].")
    T = place([g.position for g in targets], "target[{}].")
    C = place([r.center for r in radars] + [z.center for z in nofly], "threat[{}].")
    if scratch.items:
        return None  # placed again on the whole raster, with their errors
    proxy = Terrain.from_array(np.zeros((2, 2)), x0=xmin, y0=ymin, dx=xmax - xmin,
                               dy=ymax - ymin, georef=geo)
    hx, hy = 0.5 * fr["dx"] * (1 + 1e-6), 0.5 * fr["dy"] * (1 + 1e-6)
    off = _off_terrain([(f"uav[{i}].start", p) for i, p in enumerate(S)]
                       + [(f"target[{j}].position", p) for j, p in enumerate(T)], proxy, hx, hy)
    if off:
        raise ScenarioError(list(off.values()) + _crs_xy_hint(off, uavs, targets, proxy, frame),
                            source=source)
    from ._defaults import derived_defaults

    rough = Scenario(
        name="window", unit=unit,
        uavs=tuple(dataclasses.replace(u, start=(*p, 0.0)) for u, p in zip(uavs, S)),
        targets=tuple(dataclasses.replace(g, position=(*p, 0.0)) for g, p in zip(targets, T)),
        radars=tuple(dataclasses.replace(r, center=(*p, 0.0)) for r, p in zip(radars, C)),
        nofly=tuple(dataclasses.replace(z, center=p) for z, p in zip(nofly, C[len(radars):])),
        airspace=airspace, planner=planner, terrain=proxy)
    d = derived_defaults(rough, pa=planner.pa)
    aux = planner.aux_offset if planner.aux_offset is not None else d["aux_offset"]
    U, Tg = np.asarray(S, np.float64), np.asarray(T, np.float64)
    reach = _pair_reach(U, Tg, d["pa"], aux, planner.key_points, planner.domain_growth,
                        [u.max_range for u in uavs]).reshape(-1, 4)
    radii = [r.radius for r in radars] + [z.radius for z in nofly]
    discs = np.array([[c[0] - q, c[0] + q, c[1] - q, c[1] + q] for c, r0 in zip(C, radii)
                      for q in [(1.0 + WINDOW_THREAT_PAD) * r0]]).reshape(-1, 4)
    # The derived settings read the terrain over the endpoints' box grown by Pa_y
    # (`_defaults._terrain_box`): the window holds it, so they are the whole raster's.
    P = np.concatenate([U, Tg])
    dy = float(d["pa"][1])
    ends = np.array([[P[:, 0].min() - dy, P[:, 0].max() + dy, P[:, 1].min() - dy,
                      P[:, 1].max() + dy]])
    allb = np.concatenate([reach, discs, ends])
    box = [allb[:, 0].min(), allb[:, 1].max(), allb[:, 2].min(), allb[:, 3].max()]
    pad = WINDOW_PAD * max(box[1] - box[0], box[3] - box[2])
    box = (max(box[0] - pad, xmin), min(box[1] + pad, xmax),
           max(box[2] - pad, ymin), min(box[3] + pad, ymax))
    ny, nx = fr["shape"]
    cells = ((box[1] - box[0]) / fr["dx"] + 3) * ((box[3] - box[2]) / fr["dy"] + 3)
    if not (box[0] < box[1] and box[2] < box[3]) or cells > WINDOW_MAX_FRACTION * nx * ny:
        return None
    note = (f"terrain: read only the window x [{_fmt(box[0])}, {_fmt(box[1])}], y "
            f"[{_fmt(box[2])}, {_fmt(box[3])}] {unit} of the {nx} x {ny} raster (about "
            f"{100 * cells / (nx * ny):.2g} % of its cells): every start, mission point and "
            "threat, and every pair's search domain with its growth, cut to the UAV's range "
            "(routes are planned on it, and terrain.tif is it)")
    return box, note


def _off_terrain(pts, terrain, hx: float = 0.0, hy: float = 0.0) -> dict[str, str]:
    """The message of each point of ``pts`` (``(field, (x, y, ...))``) outside the terrain's
    grid by more than ``hx``, ``hy`` (the one wording of "outside the terrain": the window's
    early refusal, `_scenario_window`, and `_geometry_problems` give it), by field."""
    xmin, xmax, ymin, ymax = terrain.extent
    return {field: f"{field}: ({_fmt(p[0])}, {_fmt(p[1])}) is outside the terrain "
                   f"x [{_fmt(xmin)}, {_fmt(xmax)}], y [{_fmt(ymin)}, {_fmt(ymax)}]"
                   + _lonlat_hint(terrain, p[0], p[1])
            for field, p in pts
            if not (xmin - hx <= p[0] <= xmax + hx and ymin - hy <= p[1] <= ymax + hy)}


def _endpoints(uavs, targets) -> list[tuple[str, Any]]:
    """``(field, point)`` of every start and mission point, as the messages name them."""
    return ([(f"uav[{i}].start", u.start) for i, u in enumerate(uavs)]
            + [(f"target[{j}].position", t.position) for j, t in enumerate(targets)])


def _lonlat_hint(terrain, x: float, y: float) -> str:
    """For a point outside a geo-referenced terrain: its lon/lat and the terrain's, and a hint
    when the point given as [lat, lon] would have been inside (``""`` without a CRS)."""
    geo = terrain.georef
    if geo is None or not geo.crs_wkt:
        return ""
    xmin, xmax, ymin, ymax = terrain.extent
    try:
        corners = geo.local_to_lonlat(np.array([[xmin, ymin], [xmin, ymax], [xmax, ymin],
                                                [xmax, ymax]]))
        lon, lat = (float(v) for v in geo.local_to_lonlat(np.array([x, y])))
        if not (np.all(np.isfinite(corners)) and math.isfinite(lon) and -90 <= lat <= 90):
            # No lon/lat there (a crs_xy point in another CRS's numbers, say metres on a
            # degrees raster): the raster CRS's own coordinates instead.
            from rasterio.crs import CRS

            crs = CRS.from_wkt(geo.crs_wkt)
            X, Y = (float(v) for v in geo.local_to_crs_xy(np.array([x, y])))
            cx = geo.local_to_crs_xy(np.array([[xmin, ymin], [xmax, ymax]]))
            name = crs.to_string() if crs.to_epsg() else "the raster's CRS"
            units = "degrees" if crs.is_geographic else (crs.linear_units or "its unit")
            return (f"; in {name} ({units}) [{X:.8g}, {Y:.8g}], where the terrain spans "
                    f"[{cx[:, 0].min():.8g}, {cx[:, 0].max():.8g}] x [{cx[:, 1].min():.8g}, "
                    f"{cx[:, 1].max():.8g}]")
        hint = (f"; as lon/lat [{lon:.6g}, {lat:.6g}], where the terrain spans lon "
                f"[{corners[:, 0].min():.6g}, {corners[:, 0].max():.6g}], lat "
                f"[{corners[:, 1].min():.6g}, {corners[:, 1].max():.6g}]")
        if -90.0 <= lon <= 90.0:
            sx, sy = (float(v) for v in geo.lonlat_to_local(np.array([lat, lon])))
            if xmin <= sx <= xmax and ymin <= sy <= ymax:
                hint += " (longitude and latitude swapped? lonlat is [lon, lat])"
        return hint
    except Exception:  # PROJ refusing a far point: the local coordinates still say it
        return ""


def _height_warnings(s: Scenario) -> list[str]:
    """Heights most likely misread: a no-fly zone whose top is under the ground everywhere
    under it (its height written above the ground), and points higher above the ground than
    the terrain is wide (metres in a km scenario: z = 600 for 600 m plans 600 km up)."""
    import equinox as eqx

    from ._xla import host_put

    xmin, xmax, ymin, ymax = s.terrain.extent
    wide = max(xmax - xmin, ymax - ymin)
    pts = _endpoints(s.uavs, s.targets)
    xy = host_put(np.array([p[:2] for _, p in pts], dtype=np.float32))
    ground = np.asarray(eqx.filter_jit(type(s.terrain).height)(s.terrain, xy), dtype=np.float64)
    out = []
    # A no-fly zone is z in [0, height]: a height read as above the ground can leave it
    # under the ground wherever it is, restricting nothing.
    xs, ys, z = s.terrain.xs(), s.terrain.ys(), np.asarray(s.terrain.z, np.float64)
    for k, zone in enumerate(s.nofly):
        cx, cy = zone.center
        jj = (xs >= cx - zone.radius) & (xs <= cx + zone.radius)
        ii = (ys >= cy - zone.radius) & (ys <= cy + zone.radius)
        sub = z[np.ix_(ii, jj)]
        inside = np.hypot(xs[jj][None, :] - cx, ys[ii][:, None] - cy) <= zone.radius
        if not inside.any():
            continue
        low = float(sub[inside].min())
        if zone.height < low:
            out.append(f"nofly[{k}].height = {_fmt(zone.height)} is below the ground "
                       f"everywhere under it (lowest {low:.4g} {s.unit}): it restricts nothing; "
                       "height is an absolute altitude (the zone is z from 0 to height), not "
                       "a height above the ground")
    high = [(f, p[2] - g) for (f, p), g in zip(pts, ground) if p[2] - g > wide]
    if not high:
        return out
    names = ", ".join(f"{f} {h:.4g}" for f, h in high[:4]) + (" ..." if len(high) > 4 else "")
    return out + [f"{len(high)} point(s) higher above the ground than the terrain is wide "
                  f"({_fmt(wide)} {s.unit}): {names} {s.unit} up; heights (z, agl) are in the "
                  f"scenario's unit ({s.unit}): metres written in a km scenario?"]


def _geometry_problems(s: Scenario) -> list[str]:
    """Points under the terrain, outside it, inside no-fly zones or radars, above a ceiling or the AGL band.

    The endpoints are exempt from ``airspace.min_clearance`` (a take-off from the ground is
    fine); above ``max_agl`` no route could start or end there, so that is refused.
    """
    import equinox as eqx

    from ._xla import host_put

    out = []
    ceiling = s.planner.ceiling
    pts = _endpoints(s.uavs, s.targets)
    off = _off_terrain(pts, s.terrain)
    xy = host_put(np.array([p[:2] for _, p in pts], dtype=np.float32))
    # Jitted: one program, not a dozen op-by-op dispatches compiled anew in every process.
    ground = np.asarray(eqx.filter_jit(type(s.terrain).height)(s.terrain, xy), dtype=np.float64)
    tol = 1e-6 * max(1.0, float(np.abs(ground).max()))
    for (field, p), g in zip(pts, ground):
        x, y, z = p
        if field in off:
            out.append(off[field])
        elif z < g - tol:
            out.append(f"{field}: z = {_fmt(z)} is under the terrain (ground height {g:.4g} there)")
        if z > ceiling:
            out.append(f"{field}: z = {_fmt(z)} is above planner.ceiling = {_fmt(ceiling)}")
        if z > s.airspace.ceiling:
            out.append(f"{field}: z = {_fmt(z)} is above airspace.ceiling = "
                       f"{_fmt(s.airspace.ceiling)}")
        if z - g > s.airspace.max_agl + tol:
            out.append(f"{field}: {z - g:.4g} above the ground (z = {_fmt(z)}, ground {g:.4g}) is "
                       f"above airspace.max_agl = {_fmt(s.airspace.max_agl)}: no route can leave "
                       "or reach it inside the band")
        for k, zone in enumerate(s.nofly):
            d = math.hypot(x - zone.center[0], y - zone.center[1])
            if d < zone.radius and z <= zone.height:
                out.append(
                    f"{field}: inside nofly[{k}] (horizontal distance {d:.4g} < radius "
                    f"{_fmt(zone.radius)}, z {_fmt(z)} <= height {_fmt(zone.height)})"
                )
        for k, radar in enumerate(s.radars):
            # The plan contract's radar limit is the 3-D distance to the centre (every route
            # check, Eq. 8's dome): a route cannot start or end inside it and be feasible.
            d = math.dist((x, y, z), radar.center)
            if d < radar.radius * (1.0 - 1e-6):
                out.append(
                    f"{field}: inside radar[{k}] (distance {d:.4g} to its centre < radius "
                    f"{_fmt(radar.radius)}): every route from or to it violates the radar "
                    "limit; move the point out or make the radar smaller"
                )
    return out
