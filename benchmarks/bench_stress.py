"""Stress harness: seeded users' scenarios of four classes, each planned by the real CLI.

    python benchmarks/bench_stress.py [--quick] [--seed 0] [--out out/stress] [--cases NAME ...]
                                      [--variants]

The classes (each case a TOML file written under ``--out``, then ``fdsjax run`` and
``fdsjax verify`` in a fresh process each, sharing one compilation cache in ``--out``):

- ``geo``: positions as ``lonlat`` with ``agl`` heights and an ``[airspace]`` band, starts
  picked in valleys (low cells) and mission points on slopes (steep cells); over the built-in
  DEM (EPSG:4326), in km and in metres, and over a synthetic GeoTIFF in UTM zone 33N
  (EPSG:32633, written here with rasterio);
- ``swarm``: 16, 32 and 64 UAVs, random starts in the south of the built-in DEM and mission
  points in its north, 3 radars and 2 no-fly zones;
- ``tight``: a wall of no-fly zones with a narrow gap, mission points just outside a radar and
  a no-fly zone, a no-fly zone on the straight line, overlapping radars and no-fly zones
  (every tight case has the same counts, so they share one compiled program);
- ``single``: 1 UAV, 1 mission point among tall no-fly cylinders over flat ground; the flown
  length beside the 2-D floor (`tests/oracle.py`) and OMPL's best of RRT*, Informed RRT* and
  BIT* (`benchmarks/bench_ompl.py`'s setup, ``--ompl-time`` s each).
- ``variant`` (opt-in, ``--variants``; `VARIANTS`): gen_geo's recipe on the same synthetic
  heights in the forms users bring: EPSG:4326 at 47 N and 68.5 N, Web Mercator at 60 N, a
  south-up int16 raster at 45 S with undeclared -32768 voids, 0..360 longitudes, points as
  ``crs_xy`` or absolute ``z``, nodata holes (declared, undeclared -9999 or float32's
  lowest), heights in feet, a US-feet State Plane CRS, a radar on a mission point's
  approach, very different speeds and ranges, a UAV that can just reach its nearest
  mission point, a mission point on the raster's edge pixel, a 10 m DEM (1800 x 1800); since
  round 12 a radar dome over a start, a no-fly zone over a mission point's approach, mission
  points on ridges and in a valley in a 50-300 m band, EPSG:4326 across a UTM zone boundary,
  a nodata region between starts and mission points, a 30-130 m band over steep relief, slow
  and fast UAVs with an order of all mission points; since round 13 the heights at 1 km
  pixels (300 km square, routes of 140-230 km, threats 8x larger), 16 more small no-fly
  zones (0.25-0.5 km) among the threats, two more radars overlapping the first; since round
  14 the heights at 30 m mirrored out to a 126 km square (4200 x 4200, 1.76e7 cells: an SRTM
  1-arcsec tile's size, read by a window); since round 15 swarms of 32 and 64 over that
  tile and of 32 over EPSG:4326 (``-swarmN``), a radar on the highest peak between starts
  and mission points, starts in valleys under the most relief within 1 km, a declared-nodata
  lake across a route, every mission point on the raster's north edge (and a start on its
  east edge), a 0.5-1 km hop beside 8-15 km routes, the recipe in metres, the UTM zone 11.5
  degrees west of the data (about 1.2 % off true scale), a no-fly zone 0.15 km beside a
  start and a radar 0.12 km beside a mission point, every UAV's range 1.03 x the straight
  line to its own mission point.

Planner settings are left to the scenario's defaults (what a user gets), except ``--quick``,
which plans a handful of small cases with population 20 for 50 generations.

Per case: exit code, verdict and violations, ``verify``'s agreement, wall time, compile/run
(plan.json's ``timing``), flown length over the straight line (sum over routes, and the worst
route), over OMPL and the floor where run, and a NaN/inf scan of plan.json and
trajectories.csv. A SAFETY finding is a plan reported feasible that ``verify`` rejects, a
non-finite number in an output, or a traceback (exit code other than 0, 2, 3). The table goes
to ``benchmarks/stress_results.md`` and ``.json`` (``--quick`` to ``--out`` only), the length
ratios to ``stress_lengths.png``; the scenarios of failing cases are copied to ``--keep``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import re
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DEM = ROOT / "fdsjax" / "data" / "jacksboro_fault_dem.tif"
OMPL_PLANNERS = ("RRTstar", "InformedRRTstar", "BITstar")


# ---------------------------------------------------------------------------------------------
# TOML
# ---------------------------------------------------------------------------------------------

def toml_text(d: dict, prefix: str = "") -> str:
    """TOML for a scenario dict: scalars, arrays, tables and arrays of tables (nested)."""

    def val(v):
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(val(x) for x in v) + "]"
        if isinstance(v, float):
            return repr(round(v, 7))
        return repr(v)

    lines, tables = [], []
    for k, v in d.items():
        if isinstance(v, dict):
            tables.append((k, v, False))
        elif isinstance(v, list) and v and isinstance(v[0], dict):
            tables.extend((k, x, True) for x in v)
        else:
            lines.append(f"{k} = {val(v)}")
    for k, t, many in tables:
        name = prefix + k
        lines.append(f"\n[[{name}]]" if many else f"\n[{name}]")
        lines.append(toml_text(t, name + "."))
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------
# Terrain helpers (host side, for choosing points: valleys and slopes)
# ---------------------------------------------------------------------------------------------

class Raster:
    """A DEM read with rasterio: heights (m) and slopes per cell, lon/lat of cells."""

    def __init__(self, path: Path):
        import rasterio
        from rasterio.warp import transform as warp

        with rasterio.open(path) as ds:
            self.z = ds.read(1).astype(np.float64)
            self.tf, self.crs = ds.transform, ds.crs
        self._warp = warp
        rows = self.z.shape[0]
        if self.crs.is_geographic:
            lat = self.tf.f + self.tf.e * rows / 2
            dx = abs(self.tf.a) * 111_320.0 * math.cos(math.radians(lat))
            dy = abs(self.tf.e) * 110_574.0
        else:
            dx, dy = abs(self.tf.a), abs(self.tf.e)
        gy, gx = np.gradient(self.z, dy, dx)
        self.slope = np.hypot(gx, gy)

    def lonlat(self, r: int, c: int) -> list[float]:
        x, y = self.tf @ (c + 0.5, r + 0.5)
        if self.crs.is_geographic:
            return [float(x), float(y)]
        lon, lat = self._warp(self.crs, "EPSG:4326", [x], [y])
        return [float(lon[0]), float(lat[0])]

    def km_xy(self, r: int, c: int) -> np.ndarray:
        """Approximate local km of a cell (for spacing points apart only)."""
        rows = self.z.shape[0]
        if self.crs.is_geographic:
            lat = self.tf.f + self.tf.e * rows / 2
            return np.array([c * abs(self.tf.a) * 111.32 * math.cos(math.radians(lat)),
                             (rows - r) * abs(self.tf.e) * 110.574])
        return np.array([c * abs(self.tf.a), (rows - r) * abs(self.tf.e)]) / 1000.0

    def pick(self, rng, n, rows: tuple[float, float], cols: tuple[float, float], *, by: str,
             spacing_km: float, avoid=()) -> list[tuple[int, int]]:
        """n cells in the band of rows/cols (fractions, row 0 = north) among the lowest
        (``by="valley"``), highest (``"ridge"``) or steepest (``"slope"``) fifth, at least
        spacing_km apart."""
        R, C = self.z.shape
        r0, r1 = int(rows[0] * (R - 1)), int(rows[1] * (R - 1))
        c0, c1 = int(cols[0] * (C - 1)), int(cols[1] * (C - 1))
        score = {"valley": self.z, "ridge": -self.z, "slope": -self.slope}[by][r0:r1, c0:c1]
        cut = np.quantile(score, 0.2)
        cand = np.argwhere(score <= cut) + [r0, c0]
        rng.shuffle(cand)
        chosen: list[tuple[int, int]] = []
        taken = [self.km_xy(*a) for a in avoid]
        for r, c in cand:
            p = self.km_xy(r, c)
            if all(np.linalg.norm(p - q) >= spacing_km for q in taken):
                chosen.append((int(r), int(c)))
                taken.append(p)
                if len(chosen) == n:
                    return chosen
        # Not enough far-apart cells: relax the spacing (never fewer points than asked).
        return chosen + self.pick(rng, n - len(chosen), rows, cols, by=by,
                                  spacing_km=spacing_km / 2, avoid=avoid + tuple(chosen)) \
            if spacing_km > 1e-3 else chosen


def _haversine_km(a, b) -> float:
    """Great-circle distance (km, mean Earth radius) between two [lon, lat] in degrees."""
    (lo1, la1), (lo2, la2) = np.radians(a), np.radians(b)
    h = (np.sin((la2 - la1) / 2) ** 2
         + np.cos(la1) * np.cos(la2) * np.sin((lo2 - lo1) / 2) ** 2)
    return float(2 * 6371.0088 * np.arcsin(np.sqrt(h)))


def write_synthetic_geotiff(path: Path, seed: int, pixel: float = 60.0) -> None:
    """A 300 x 300 DEM at `pixel` m in UTM 33N (EPSG:32633), ridges and valleys, 300-2100 m."""
    import rasterio
    from rasterio.transform import Affine

    rng = np.random.default_rng(seed)
    n = 300
    y, x = np.mgrid[0:n, 0:n] / n
    z = 900 + 500 * np.sin(2 * np.pi * (1.5 * x + 0.4 * y)) * np.cos(2 * np.pi * 0.8 * y)
    for _ in range(8):
        cx, cy, s, h = rng.uniform(0, 1), rng.uniform(0, 1), rng.uniform(0.04, 0.12), rng.uniform(200, 700)
        z += h * np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * s * s))
    z = 300 + (z - z.min()) / (z.max() - z.min()) * 1800
    with rasterio.open(path, "w", driver="GTiff", width=n, height=n, count=1, dtype="float32",
                       crs="EPSG:32633", transform=Affine(pixel, 0, 480_000.0, 0, -pixel, 5_230_000.0)) as ds:
        ds.write(z.astype(np.float32), 1)


# ---------------------------------------------------------------------------------------------
# Case generators
# ---------------------------------------------------------------------------------------------

@dataclass
class Case:
    name: str
    cls: str
    scenario: dict
    files: dict = field(default_factory=dict)    # name -> writer(path)
    single: dict | None = None                   # start, goal, discs, box (single routes)


def _uav(p: dict, *, rng_range=150.0, speed=(80.0, 150.0), max_time=1.5) -> dict:
    return {**p, "max_range": rng_range, "speed": list(speed), "max_time": max_time, "payload": 1}


def _planner(quick: bool, tiny: bool) -> dict:
    if tiny:  # the test suite's shared small shapes (tests/test_hard_scenarios.py)
        return {"population": 10, "generations": 1, "key_points": 1, "samples": 16,
                "groups": 5, "polish": 0, "gradient_polish": False}
    return {"population": 20, "generations": 50} if quick else {}


def gen_geo(variant: str, seed: int, *, quick=False, tiny=False) -> Case:
    """lon/lat + agl over the built-in DEM (km or m) or a synthetic UTM GeoTIFF; ``band``:
    the built-in DEM's case (the same draws as ``builtin`` at the same seed) in a drone's
    band, 30-120 m above the ground, every point at 60 m (terrain following, `fdsjax._follow`)."""
    rng = np.random.default_rng(seed)
    files = {}
    big = variant == "large"  # 120 km square at 400 m: long routes over rough ground
    if variant in ("utm", "large"):
        pixel = 400.0 if big else 60.0
        tif = Path(f"/tmp/fdsjax-stress-{os.getpid()}-{seed}.tif")
        write_synthetic_geotiff(tif, seed, pixel)
        ras = Raster(tif)
        tif.unlink()
        files["terrain.tif"] = lambda p, s=seed, px=pixel: write_synthetic_geotiff(p, s, px)
        source = "terrain.tif"
    else:
        ras, source = Raster(DEM), "builtin"
    n_u, n_t = (2, 2) if tiny else (3, 3)
    n_r, n_z = (1, 1) if tiny else (2, 2)
    starts = ras.pick(rng, n_u, (0.75, 0.95), (0.1, 0.9), by="valley", spacing_km=1.0)
    targets = ras.pick(rng, n_t, (0.08, 0.35), (0.1, 0.9), by="slope", spacing_km=1.0)
    threats = ras.pick(rng, n_r + n_z, (0.4, 0.65), (0.15, 0.85), by="slope",
                       spacing_km=20.0 if big else 3.0)
    f = 1000.0 if variant == "metres" else 1.0
    reach, hours, rad = (400.0, 4.0, (4.0, 8.0)) if big else (120.0, 1.5, (1.5, 3.0))
    # A threat drawn over a start or mission point (validation refuses the scenario: no
    # route could be feasible) is drawn again from its own stream (seed 7's geo-utm had a
    # no-fly zone of up to 0.7 x 3 km over a mission point); the other draws stay put.
    # (The radii are drawn here, in the order the scenario used to draw them.)
    radii = [float(rng.uniform(*rad)) for _ in range(n_r)]
    radii += [float(rng.uniform(0.6 * rad[0], 0.7 * rad[1])) for _ in range(n_z)]
    pts = [ras.km_xy(*c) for c in starts + targets]
    redraw = np.random.default_rng([seed, 17])
    for k, cell in enumerate(threats):
        while any(np.linalg.norm(ras.km_xy(*cell) - q) < radii[k] + 0.1 for q in pts):
            cell = ras.pick(redraw, 1, (0.4, 0.65), (0.15, 0.85), by="slope",
                            spacing_km=20.0 if big else 3.0,
                            avoid=tuple(threats[:k] + threats[k + 1:]))[0]
        threats[k] = cell
    band = variant == "band"
    air = ({"min_clearance": 0.03, "max_agl": 0.12} if band
           else {"min_clearance": 0.08 * f, "max_agl": 1.2 * f})
    agl_u, agl_t = (0.06, 0.06) if band else (0.12 * f, 0.25 * f)
    scen = {
        "name": f"geo-{variant}", "unit": "m" if variant == "metres" else "km",
        "min_separation": 0.3 * f,
        "terrain": {"source": source},
        "airspace": air,
        "uav": [_uav({"lonlat": ras.lonlat(*c), "agl": agl_u}, rng_range=reach * f,
                     speed=(80 * f, 150 * f), max_time=hours) for c in starts],
        "target": [{"lonlat": ras.lonlat(*c), "agl": agl_t} for c in targets],
        "radar": [{"lonlat": ras.lonlat(*c), "agl": 0.0, "radius": r * f}
                  for c, r in zip(threats[:n_r], radii[:n_r])],
        "nofly": [{"lonlat": ras.lonlat(*c), "radius": r * f,
                   "height": float(ras.z[c] / 1000 + 2.0) * f}
                  for c, r in zip(threats[n_r:], radii[n_r:])],
    }
    if (p := _planner(quick, tiny)):
        scen["planner"] = p
    return Case(f"geo-{variant}", "geo", scen, files)


def gen_swarm(n: int, seed: int, *, quick=False, tiny=False, band=False) -> Case:
    """n UAVs from the south of the built-in DEM to n mission points in its north; ``band``:
    the same draws in a drone's band, 30-120 m above the ground, every point at 60 m."""
    rng = np.random.default_rng(seed)
    ras = Raster(DEM)
    starts = ras.pick(rng, n, (0.8, 0.97), (0.03, 0.97), by="valley", spacing_km=0.8)
    targets = ras.pick(rng, n, (0.03, 0.45), (0.03, 0.97), by="slope", spacing_km=0.8)
    n_r, n_z = (1, 1) if tiny else (3, 2)
    threats = ras.pick(rng, n_r + n_z, (0.5, 0.72), (0.1, 0.9), by="slope", spacing_km=4.0)
    radii = [float(rng.uniform(1.5, 2.5)) for _ in threats[:n_r]]
    radii += [float(rng.uniform(1.0, 1.8)) for _ in threats[n_r:]]
    # A mission point inside a threat is refused by validation (no route could be feasible):
    # such a point is drawn again (its own stream, so the other cases and points stay put).
    inside = lambda cell: any(np.linalg.norm(ras.km_xy(*cell) - ras.km_xy(*t)) < r + 0.1
                              for t, r in zip(threats, radii))
    redraw = np.random.default_rng([seed, n, 1])
    for k, cell in enumerate(targets):
        while inside(cell):
            cell = ras.pick(redraw, 1, (0.03, 0.45), (0.03, 0.97), by="slope", spacing_km=0.8,
                            avoid=tuple(targets[:k] + targets[k + 1:]))[0]
        targets[k] = cell
    scen = {
        "name": f"swarm{n}" + ("-band" if band else ""), "unit": "km", "min_separation": 0.2,
        "terrain": {"source": "builtin"},
        "airspace": ({"min_clearance": 0.03, "max_agl": 0.12} if band
                     else {"min_clearance": 0.1, "max_agl": 1.5}),
        "uav": [_uav({"lonlat": ras.lonlat(*c), "agl": 0.06 if band else 0.15}) for c in starts],
        "target": [{"lonlat": ras.lonlat(*c), "agl": 0.06 if band else 0.3} for c in targets],
        "radar": [{"lonlat": ras.lonlat(*c), "agl": 0.0, "radius": r}
                  for c, r in zip(threats[:n_r], radii[:n_r])],
        "nofly": [{"lonlat": ras.lonlat(*c), "radius": r, "height": float(ras.z[c] / 1000 + 2.0)}
                  for c, r in zip(threats[n_r:], radii[n_r:])],
    }
    if (p := _planner(quick, tiny)):
        scen["planner"] = p
    return Case(scen["name"], "swarm", scen)


#: Tight cases: every one has 2 UAVs, 2 mission points, 3 radars and 4 no-fly zones (unused
#: ones parked in a far corner), over the built-in DEM in local km (about 29.6 x 31.8 km).
_TIGHT_COUNTS = (3, 4)
_PARK = [(1.0, 30.5), (3.5, 30.5), (1.0, 28.0), (3.5, 28.0), (6.0, 30.5), (6.0, 28.0), (8.5, 30.5)]


def gen_tight(variant: str, seed: int, *, quick=False, tiny=False) -> Case:
    rng = np.random.default_rng(seed)
    j = lambda s=0.3: float(rng.uniform(-s, s))
    tall = 3.0  # km, above any ground of the built-in DEM (its highest ~1.1 km)
    radars, nofly = [], []
    uavs = [[4.0 + j(), 6.0 + j()], [4.0 + j(), 9.0 + j()]]
    targets = [[25.0 + j(), 20.0 + j()], [25.0 + j(), 23.0 + j()]]
    if variant == "corridor":
        # A north-south wall of no-fly zones at x = 15 with one gap of 0.6 km at y ~ 14.5.
        gap_y, gap, r = 14.5 + j(1.0), 0.6, 1.6
        nofly = [(15.0, gap_y - gap / 2 - r, r), (15.0, gap_y + gap / 2 + r, r),
                 (15.0, gap_y - gap / 2 - 3 * r, r), (15.0, gap_y + gap / 2 + 3 * r, r)]
        radars = [(15.0, gap_y - gap / 2 - 5 * r - 1.0, 2.0), (15.0, gap_y + gap / 2 + 5 * r + 1.0, 2.0)]
    elif variant == "edge":
        # Each mission point 2 % outside a threat: a radar (at its altitude) and a no-fly zone.
        rr, rz = 2.0, 1.5
        radars = [(targets[0][0] - 1.02 * rr, targets[0][1], rr)]
        nofly = [(targets[1][0] - 1.02 * rz, targets[1][1], rz)]
    elif variant == "blocked":
        # A no-fly zone on each straight line, halfway.
        for u, t in zip(uavs, targets):
            nofly.append(((u[0] + t[0]) / 2, (u[1] + t[1]) / 2, 1.5 + j(0.2)))
        radars = [(15.0, 4.0, 1.5)]
    elif variant == "overlap":
        # Overlapping radars and no-fly zones across both lines.
        cx, cy = 14.5 + j(), 14.5 + j()
        radars = [(cx - 1.5, cy, 2.2), (cx + 1.2, cy + 1.0, 2.0), (cx, cy - 1.8, 1.8)]
        nofly = [(cx, cy, 1.4), (cx + 2.0, cy - 1.5, 1.2), (cx - 1.8, cy + 1.8, 1.3)]
    else:
        raise ValueError(variant)
    n_r, n_z = (1, 1) if tiny else _TIGHT_COUNTS
    radars, nofly = radars[:n_r], nofly[:n_z]
    park = iter(_PARK)
    while len(radars) < n_r:
        radars.append((*next(park), 0.5))
    while len(nofly) < n_z:
        nofly.append((*next(park), 0.5))
    agl_t = 0.25
    scen = {
        "name": f"tight-{variant}", "unit": "km", "min_separation": 0.2,
        "terrain": {"source": "builtin"},
        "airspace": {"min_clearance": 0.05, "max_agl": 1.5},
        "uav": [_uav({"xy": u, "agl": 0.15}) for u in uavs],
        "target": [{"xy": t, "agl": agl_t} for t in targets],
        # Radars centred at their mission point's flight level (agl), so "2 % outside" holds in 3-D.
        "radar": [{"xy": [x, y], "agl": agl_t, "radius": r} for x, y, r in radars],
        "nofly": [{"xy": [x, y], "radius": r, "height": tall} for x, y, r in nofly],
    }
    if (p := _planner(quick, tiny)):
        scen["planner"] = p
    return Case(f"tight-{variant}", "tight", scen)


#: Single routes: flat ground, the box of bench_ompl.py, 5 tall disjoint no-fly cylinders.
_SINGLE_BOX = (0.0, 100.0, 0.0, 60.0)


def gen_single(seed: int, *, quick=False, tiny=False) -> Case:
    rng = np.random.default_rng(seed)
    start = (5.0, float(rng.uniform(15, 45)))
    goal = (95.0, float(rng.uniform(15, 45)))
    n = 1 if tiny else 5
    discs = []
    s, g = np.array(start), np.array(goal)
    while len(discs) < n:
        t = rng.uniform(0.15, 0.85)
        c = s + t * (g - s) + rng.normal(0, 6, 2)
        r = float(rng.uniform(4, 9))
        if (np.linalg.norm(c - s) > r + 3 and np.linalg.norm(c - g) > r + 3
                and all(np.linalg.norm(c - d[:2]) > r + d[2] + 1.0 for d in discs)
                and r < c[1] < 60 - r):
            discs.append((float(c[0]), float(c[1]), r))
    scen = {
        "name": f"single{seed}", "unit": "km",
        "terrain": {"source": "flat", "height": 0.0, "fit_box": list(_SINGLE_BOX)},
        "airspace": {"ceiling": 3.0},
        "uav": [_uav({"start": [*start, 1.0]}, rng_range=500, speed=(20, 30), max_time=10)],
        "target": [{"position": [*goal, 1.0]}],
        "nofly": [{"center": [x, y], "radius": r, "height": 100.0} for x, y, r in discs],
    }
    if (p := _planner(quick, tiny)):
        scen["planner"] = p
    return Case(f"single{seed}", "single", scen,
                single={"start": start, "goal": goal, "discs": discs, "box": _SINGLE_BOX})


#: The ``variant`` class (``--variants``): what users bring that the other classes lack, each
#: gen_geo's recipe (3 UAVs from valleys, 3 mission points on slopes, 2 radars, 2 no-fly
#: zones, lon/lat with agl) on the UTM DEM, or on the same heights in another form.
VARIANTS = ("4326", "4326-68n", "merc60", "south-int16", "lon360", "crsxy", "absz", "nodata",
            "nodata-unflagged", "nodata-f32min", "feet", "stateplane-ft", "radar-approach",
            "speeds", "range", "edgepoint", "hires10m",
            # round 12: what users bring that these lack
            "radar-start", "nofly-approach", "ridge-valley", "4326-utmcross", "nodata-region",
            "band100-steep", "speeds-order",
            # round 13
            "long-1km", "nofly-many", "radar-overlap",
            # round 14
            "big30m",
            # round 15: swarms over a large or degrees raster, terrain and threats at the ends
            "big30m-swarm32", "big30m-swarm64", "4326-swarm32", "radar-peak",
            "valley-under-ridge", "nodata-lake", "edge-points", "short-long", "metres",
            "utm-offzone", "threat-beside-ends", "range-tight")


def _write_dem(path: Path, z: np.ndarray, crs: str, tf, *, nodata=None, units=None,
               dtype="float32", tiled=False) -> None:
    import rasterio

    kw = {} if nodata is None else {"nodata": nodata}
    if tiled:  # a large DEM as GIS tools write it: 512-pixel tiles, deflate
        kw.update(tiled=True, blockxsize=512, blockysize=512, compress="deflate")
    with rasterio.open(path, "w", driver="GTiff", width=z.shape[1], height=z.shape[0], count=1,
                       dtype=dtype, crs=crs, transform=tf, **kw) as ds:
        ds.write(z.astype(dtype), 1)
        if units:
            ds.units = (units,)


def gen_variant(variant: str, seed: int, *, quick=False, tiny=False) -> Case:
    """One of `VARIANTS`: the synthetic DEM of `write_synthetic_geotiff` (same heights, 60 m
    pixels) in EPSG:4326 at 47 N or 68.5 N, Web Mercator at 60 N, a south-up int16 raster at
    45 S with SRTM's -32768 voids undeclared, a 0..360-longitude raster; points as crs_xy or
    absolute z; nodata holes (declared, undeclared -9999, undeclared float32 lowest); heights
    in feet (declared) or a US-feet State Plane CRS; a radar on a mission point's approach;
    very different speeds and ranges; a UAV that can just reach its nearest mission point; a
    mission point at the raster's north edge pixel; the heights at 10 m (1800 x 1800 nodes);
    round 12's to 15's in the module docstring."""
    import rasterio  # noqa: F401  (rasterio is needed; fail here, not in a writer)
    from rasterio.transform import Affine
    from rasterio.warp import transform as warp

    if variant not in VARIANTS:
        raise ValueError(variant)
    n_uav = int(variant.rsplit("-swarm", 1)[1]) if "-swarm" in variant else 3
    base = variant.rsplit("-swarm", 1)[0]  # big30m-swarm32: big30m's raster
    probe = Path(f"/tmp/fdsjax-stress-{os.getpid()}-{seed}-v.tif")
    write_synthetic_geotiff(probe, seed)
    with __import__("rasterio").open(probe) as ds:
        z = ds.read(1).astype(np.float64)
    probe.unlink()
    utm = ("EPSG:32633", Affine(60.0, 0, 480_000.0, 0, -60.0, 5_230_000.0))

    def geographic(lat0, lon0=14.5, south_up=False):
        dlat = 60 / 110574.0
        dlon = 60 / (111320 * math.cos(math.radians(lat0)))
        return ("EPSG:4326", Affine(dlon, 0, lon0, 0, dlat, lat0) if south_up
                else Affine(dlon, 0, lon0, 0, -dlat, lat0))

    zf, crs, tf, kw = z, *utm, {}
    if base in ("4326", "4326-68n", "lon360", "4326-utmcross"):
        crs, tf = geographic({"4326": 47.3, "4326-68n": 68.5, "lon360": 21.0,
                              "4326-utmcross": 47.3}[base],
                             {"lon360": 200.0, "4326-utmcross": 17.88}.get(base, 14.5))
    elif variant == "merc60":
        X, Y = warp("EPSG:4326", "EPSG:3857", [10.0], [60.2])
        crs, tf = "EPSG:3857", Affine(120.0, 0, X[0], 0, -120.0, Y[0])
    elif variant == "south-int16":
        crs, tf = geographic(-45.3, 170.0, south_up=True)
        zf, kw = np.round(z[::-1]), {"dtype": "int16"}
    elif variant == "stateplane-ft":
        X, Y = warp("EPSG:4326", "EPSG:2264", [-80.0], [35.8])
        px = 60 / 0.3048006
        crs, tf = "EPSG:2264", Affine(px, 0, X[0], 0, -px, Y[0])
        zf, kw = z / 0.3048, {"units": "US survey foot"}
    elif variant == "feet":
        zf, kw = z / 0.3048, {"units": "ft"}
    elif variant == "hires10m":  # the same heights at 10 m: 1800 x 1800 nodes
        from scipy.ndimage import zoom

        zf, tf = zoom(z, 6, order=1), Affine(10.0, 0, 480_000.0, 0, -10.0, 5_230_000.0)
    elif variant == "utm-offzone":
        # The heights at 47.2 N 14.5 E in UTM zone 31N (central meridian 3 E, 11.5 degrees
        # west): a projected CRS about 1 % off true scale there (a raster exported in the
        # wrong zone, or a national grid stretched across a country).
        X, Y = warp("EPSG:4326", "EPSG:32631", [14.5], [47.2])
        crs, tf = "EPSG:32631", Affine(60.0, 0, X[0], 0, -60.0, Y[0])
    elif base == "big30m":  # the same heights at 30 m (600 x 600), padded below
        from scipy.ndimage import zoom

        zf, tf = zoom(z, 2, order=1), Affine(30.0, 0, 480_000.0, 0, -30.0, 5_230_000.0)
    elif variant == "long-1km":  # the same heights at 1 km: 300 km square, routes of 140-230 km
        tf = Affine(1000.0, 0, 300_000.0, 0, -1000.0, 5_400_000.0)
    probe = Path(f"/tmp/fdsjax-stress-{os.getpid()}-{seed}-v.tif")
    _write_dem(probe, zf, crs, tf, **kw)
    ras = Raster(probe)
    probe.unlink()
    rng = np.random.default_rng(seed)
    starts = ras.pick(rng, n_uav, (0.75, 0.95), (0.1, 0.9), by="valley", spacing_km=1.0)
    targets = ras.pick(rng, n_uav, (0.08, 0.35), (0.1, 0.9), by="slope", spacing_km=1.0)
    extra15 = np.random.default_rng([seed, 15])  # round 15's draws (the others stay put)
    if variant == "valley-under-ridge":
        # Starts at the valley cells (lowest fifth) with the most relief within 1 km: a
        # take-off under a ridge, the climb out steep.
        R, C = ras.z.shape
        px = max(1, int(round(1.0 / (ras.km_xy(0, 1) - ras.km_xy(0, 0))[0])))
        from scipy.ndimage import maximum_filter

        relief = maximum_filter(ras.z, size=2 * px + 1) - ras.z
        r0, r1, c0, c1 = int(0.75 * (R - 1)), int(0.95 * (R - 1)), int(0.1 * (C - 1)), int(0.9 * (C - 1))
        sub, rel = ras.z[r0:r1, c0:c1], relief[r0:r1, c0:c1]
        cand = np.argwhere(sub <= np.quantile(sub, 0.2))
        cand = cand[np.argsort(-rel[cand[:, 0], cand[:, 1]], kind="stable")] + [r0, c0]
        starts = []
        for r, c in cand:
            if all(np.linalg.norm(ras.km_xy(r, c) - ras.km_xy(*q)) >= 1.0 for q in starts):
                starts.append((int(r), int(c)))
            if len(starts) == n_uav:
                break
    elif variant == "edge-points":
        # Every mission point within 2 pixels of the north edge, one start within 2 pixels of
        # the east edge: routes run along the raster's edges.
        R, C = ras.z.shape
        targets = ras.pick(rng, n_uav, (0.0, 2.0 / (R - 1)), (0.1, 0.9), by="slope",
                           spacing_km=1.0)
        starts[0] = (starts[0][0], C - 1 - int(extra15.integers(0, 3)))
    elif variant == "short-long":
        # One mission point 0.5-1.0 km from UAV 0's start (a short hop), the others the
        # recipe's 8-15 km away.
        R, C = ras.z.shape
        for _ in range(200):
            a = extra15.uniform(0, 2 * np.pi)
            dkm = extra15.uniform(0.5, 1.0)
            step = ras.km_xy(0, 1) - ras.km_xy(0, 0)
            cell = (int(round(starts[0][0] - dkm * np.sin(a) / step[0])),
                    int(round(starts[0][1] + dkm * np.cos(a) / step[0])))
            if (0 <= cell[0] < R and 0 <= cell[1] < C
                    and all(np.linalg.norm(ras.km_xy(*cell) - ras.km_xy(*q)) > 0.4
                            for q in starts[1:])):
                targets[0] = cell
                break
    if variant == "ridge-valley":  # two mission points on ridge tops, one in a valley bottom
        targets = (ras.pick(rng, 2, (0.08, 0.35), (0.1, 0.9), by="ridge", spacing_km=1.0)
                   + ras.pick(rng, 1, (0.08, 0.35), (0.1, 0.9), by="valley", spacing_km=1.0))
    threats = ras.pick(rng, 4, (0.4, 0.65), (0.15, 0.85), by="slope", spacing_km=3.0)
    top = float(ras.z.max()) * (0.3048 if kw.get("units") else 1.0) / 1000  # km
    radii = [float(rng.uniform(1.5, 3.0)) for _ in range(2)] + [float(rng.uniform(0.9, 2.1))
                                                               for _ in range(2)]
    if variant == "long-1km":  # threats to the raster's scale (1 km pixels)
        radii = [8.0 * r for r in radii]
    if variant == "radar-peak":  # radar 0 on the highest cell between starts and mission points
        R, C = ras.z.shape
        r0, r1, c0, c1 = int(0.4 * (R - 1)), int(0.65 * (R - 1)), int(0.15 * (C - 1)), int(0.85 * (C - 1))
        i, j = np.unravel_index(np.argmax(ras.z[r0:r1, c0:c1]), (r1 - r0, c1 - c0))
        threats[0] = (int(i + r0), int(j + c0))
    # No point inside a threat (refused, not planned). km_xy is the CRS's own units / 1000,
    # twice the ground's in Web Mercator at 60 N (seed 3's merc60 kept a radar over a
    # start): the ground distance (haversine of the cells' lon/lat) too, the smaller counts.
    ground = lambda a, b: _haversine_km(ras.lonlat(*a), ras.lonlat(*b))
    clear = [all(min(np.linalg.norm(ras.km_xy(*c) - ras.km_xy(*q)), ground(c, q)) > r + 0.3
                 for q in starts + targets) for c, r in zip(threats, radii)]
    scen = {
        "name": f"var-{variant}", "unit": "km", "min_separation": 0.3,
        "terrain": {"source": "terrain.tif"},
        "airspace": {"min_clearance": 0.08, "max_agl": 1.2},
        "uav": [_uav({"lonlat": ras.lonlat(*c), "agl": 0.12}, rng_range=120.0, speed=(80, 150),
                     max_time=1.5) for c in starts],
        "target": [{"lonlat": ras.lonlat(*c), "agl": 0.25} for c in targets],
        "radar": [{"lonlat": ras.lonlat(*c), "agl": 0.0, "radius": r}
                  for c, r, ok in zip(threats[:2], radii[:2], clear[:2]) if ok],
        "nofly": [{"lonlat": ras.lonlat(*c), "radius": r, "height": top + 0.5}
                  for c, r, ok in zip(threats[2:], radii[2:], clear[2:]) if ok],
    }
    cell_xy = lambda c: np.array(tf @ (c[1] + 0.5, c[0] + 0.5))  # UTM metres

    def approach(dist_m, radius_km):
        """A threat's centre on a mission point's straight approach from the starts' mean,
        dist_m before it: the first mission point (0, 1, 2) where no other point is within
        radius + 0.3 km of it (seed 3's point 2 was inside point 0's approach radar)."""
        S = np.mean([cell_xy(c) for c in starts], axis=0)
        for k in range(len(targets)):
            T = cell_xy(targets[k])
            c = T + (S - T) / np.linalg.norm(S - T) * dist_m
            others = [cell_xy(q) for q in starts + targets[:k] + targets[k + 1:]]
            if all(np.linalg.norm(q - c) > 1000.0 * (radius_km + 0.3) for q in others):
                return c
        return (cell_xy(targets[0]) + (S - cell_xy(targets[0]))
                / np.linalg.norm(S - cell_xy(targets[0])) * dist_m)

    if variant == "south-int16":
        zf = zf.copy()
        zf[100:104, 50:60] = -32768  # SRTM's voids, undeclared
    elif variant in ("nodata", "nodata-unflagged", "nodata-f32min"):
        zf = z.copy()
        hole = np.random.default_rng([seed, 100])
        for _ in range(30):
            r, c = hole.integers(0, 300, 2)
            zf[max(r - 4, 0):r + 4, max(c - 4, 0):c + 4] = np.nan
        r, c = targets[0]
        zf[r - 3:r + 3, c - 3:c + 3] = np.nan  # a hole under mission point 0
        fill = {"nodata": -9999.0, "nodata-unflagged": -9999.0,
                "nodata-f32min": float(np.finfo(np.float32).min)}[variant]
        zf = np.where(np.isnan(zf), fill, zf)
        kw = {"nodata": -9999.0} if variant == "nodata" else {}
    elif variant == "crsxy":
        for tbl in ("uav", "target", "radar", "nofly"):
            for d in scen[tbl]:
                X, Y = warp("EPSG:4326", crs, *([v] for v in d.pop("lonlat")))
                d["crs_xy"] = [float(X[0]), float(Y[0])]
    elif variant == "absz":
        for tbl, cells, h in (("uav", starts, 0.12), ("target", targets, 0.25)):
            for d, c in zip(scen[tbl], cells):
                d.pop("agl")
                d["z"] = float(ras.z[c] / 1000 + h)
    elif variant == "radar-approach":
        # A radar at the mission point's flight level on its approach from the starts, 0.4 km
        # outside its radius of 1.5 km.
        X, Y = approach(1900.0, 1.5)
        lon, lat = warp(crs, "EPSG:4326", [float(X)], [float(Y)])
        scen["radar"] = [{"lonlat": [float(lon[0]), float(lat[0])], "agl": 0.25, "radius": 1.5},
                         *scen["radar"][1:]]
    elif variant == "speeds":
        scen["uav"][0].update(speed=[20.0, 40.0], max_range=60.0, max_time=3.0)
        scen["uav"][1].update(speed=[200.0, 400.0], max_range=300.0, max_time=0.5)
        scen["uav"][2].update(speed=[60.0, 90.0], max_range=40.0, max_time=1.0)
    elif variant == "range":
        P = np.array([ras.km_xy(*c) for c in targets])
        near = float(np.min(np.linalg.norm(P - ras.km_xy(*starts[0]), axis=1)))
        scen["uav"][0].update(max_range=1.08 * near)
    elif variant == "range-tight":
        # Every UAV's range 1.03 x the straight line (ground distance, heights included) to
        # its own mission point (UAV i to point i): one assignment, each route within 3 % of
        # straight over the relief, or none (then INFEASIBLE on max_range, named).
        for d, a, b in zip(scen["uav"], starts, targets):
            dz = (ras.z[b] - ras.z[a]) / 1000 + 0.25 - 0.12
            d.update(max_range=1.03 * math.hypot(ground(a, b), dz))
    elif variant == "edgepoint":
        scen["target"][0]["lonlat"] = ras.lonlat(0, targets[0][1])
    elif variant == "radar-start":
        # A radar dome right over UAV 0's start: its centre 0.9 km above the start, radius
        # 0.7 (its bottom 0.2 km above the UAV): the climb out must go round it.
        scen["radar"] = [{"lonlat": ras.lonlat(*starts[0]), "agl": 0.12 + 0.9, "radius": 0.7},
                         *scen["radar"][1:]]
    elif variant == "nofly-approach":
        # A tall no-fly zone over mission point 0's straight approach from every start: its
        # centre 1.6 km before the point toward the starts' mean, radius 1.3 (0.3 km clear).
        X, Y = approach(1600.0, 1.3)
        lon, lat = warp(crs, "EPSG:4326", [float(X)], [float(Y)])
        scen["nofly"] = [{"lonlat": [float(lon[0]), float(lat[0])], "radius": 1.3,
                          "height": top + 0.5}, *scen["nofly"][1:]]
    elif variant == "ridge-valley":  # a tight band: 50-300 m above the ground
        scen["airspace"] = {"min_clearance": 0.05, "max_agl": 0.3}
        for d in scen["uav"] + scen["target"]:
            d["agl"] = 0.1
    elif variant == "nodata-region":
        # A declared-nodata region 5.4 km deep across the middle of the raster, between the
        # starts (south) and the mission points (north).
        zf = z.copy()
        zf[115:205, 30:270] = -9999.0
        kw = {"nodata": -9999.0}
    elif variant == "band100-steep":  # a drone's 100 m band over 1.8 km of relief
        scen["airspace"] = {"min_clearance": 0.03, "max_agl": 0.13}
        for d in scen["uav"] + scen["target"]:
            d["agl"] = 0.07
    elif variant == "long-1km":  # 140-230 km from the starts to the mission points (seeds 0-3)
        for d in scen["uav"]:
            d.update(max_range=700.0, max_time=5.0)
    elif variant in ("nofly-many", "radar-overlap"):
        pts = [ras.km_xy(*q) for q in starts + targets]
        extra = np.random.default_rng([seed, 13])
        if variant == "nofly-many":  # 16 small no-fly zones (0.25-0.5 km) between
            cells = ras.pick(extra, 16, (0.38, 0.68), (0.05, 0.95), by="slope", spacing_km=1.2)
            for c in cells:
                r = float(extra.uniform(0.25, 0.5))
                if all(np.linalg.norm(ras.km_xy(*c) - q) > r + 0.3 for q in pts):
                    scen["nofly"].append({"lonlat": ras.lonlat(*c), "radius": r,
                                          "height": top + 0.5})
        else:  # two more radars overlapping the first (centres 0.5-0.8 of its radius off)
            c0, r0 = threats[0], radii[0]
            P0 = ras.km_xy(*c0)
            for _ in range(2):
                for _try in range(50):
                    a, f = extra.uniform(0, 2 * np.pi), extra.uniform(0.5, 0.8)
                    P = P0 + f * r0 * np.array([np.cos(a), np.sin(a)])
                    cell = (int(round(ras.z.shape[0] - P[1] * 1000 / abs(tf.e))),
                            int(round(P[0] * 1000 / abs(tf.a))))
                    r = float(extra.uniform(1.0, 2.0))
                    inside = (0 <= cell[0] < ras.z.shape[0] and 0 <= cell[1] < ras.z.shape[1])
                    if inside and all(np.linalg.norm(ras.km_xy(*cell) - q) > r + 0.3
                                      for q in pts):
                        scen["radar"].append({"lonlat": ras.lonlat(*cell), "agl": 0.0,
                                              "radius": r})
                        break
    elif variant == "speeds-order":  # very slow and fast UAVs, and an order of all points
        scen["uav"][0].update(speed=[20.0, 40.0], max_range=60.0, max_time=3.0)
        scen["uav"][1].update(speed=[200.0, 400.0], max_range=300.0, max_time=0.5)
        scen["uav"][2].update(speed=[60.0, 90.0], max_range=40.0, max_time=1.0)
        scen["order"] = [[0, 1], [1, 2]]
    elif variant == "threat-beside-ends":
        # A tall no-fly zone whose edge passes 0.15 km beside UAV 0's start, a radar at the
        # flight level whose edge passes 0.12 km beside mission point 1 (off the approach:
        # perpendicular to it), both across the endpoints' neighbourhood.
        S = np.mean([cell_xy(c) for c in starts], axis=0)

        def beside(c, gap_m, r_km, along):
            """The centre gap_m outside a disc of r_km round point c: across its approach
            from the starts' mean (along) or east/west of it, the first side clear of every
            other point by 0.3 km."""
            P = cell_xy(c)
            u = (S - P) / np.linalg.norm(S - P)
            n = np.array([-u[1], u[0]]) if along else np.array([1.0, 0.0])
            others = [cell_xy(q) for q in starts + targets if q != c]
            for side in (n, -n):
                X, Y = P + side * (gap_m + 1000.0 * r_km)
                if all(np.linalg.norm(q - (X, Y)) > 1000.0 * (r_km + 0.3) for q in others):
                    break
            lon, lat = warp(crs, "EPSG:4326", [float(X)], [float(Y)])
            return [float(lon[0]), float(lat[0])]

        scen["nofly"] = [{"lonlat": beside(starts[0], 150.0, 1.0, False), "radius": 1.0,
                          "height": top + 0.5}, *scen["nofly"][1:]]
        scen["radar"] = [{"lonlat": beside(targets[1], 120.0, 1.2, True), "agl": 0.25,
                          "radius": 1.2}, *scen["radar"][1:]]
    elif variant == "nodata-lake":
        # A declared-nodata disc (a lake masked out) of 1.2 km radius across UAV 0's
        # straight line to mission point 0, halfway: filled from its shores, all round.
        zf = z.copy()
        mid = (np.array(starts[0]) + np.array(targets[0])) / 2
        rr, cc = np.mgrid[0:z.shape[0], 0:z.shape[1]]
        zf[np.hypot(rr - mid[0], cc - mid[1]) * 0.06 <= 1.2] = -9999.0
        kw = {"nodata": -9999.0}
    elif variant == "metres":  # the recipe in metres: every length and height x 1000
        scen["unit"] = "m"
        scen["min_separation"] = 300.0
        scen["airspace"] = {"min_clearance": 80.0, "max_agl": 1200.0}
        for d in scen["uav"]:
            d.update(agl=120.0, max_range=120_000.0, speed=[80_000.0, 150_000.0])
        for d in scen["target"]:
            d["agl"] = 250.0
        for d in scen["radar"] + scen["nofly"]:
            d["radius"] = 1000.0 * d["radius"]
        for d in scen["nofly"]:
            d["height"] = 1000.0 * d["height"]
    if (p := _planner(quick, tiny)):
        scen["planner"] = p
    if base == "big30m":
        # The points over a 30 m DEM of 4200 x 4200 (1.76e7 cells, 126 km square, an SRTM
        # 1-arcsec tile's size): the heights mirrored 54 km out on every side (read by a
        # window, `_scenario_window`).
        pad = 1800
        zf = np.pad(zf, pad, mode="reflect")
        tf = Affine(tf.a, 0, tf.c - pad * tf.a, 0, tf.e, tf.f - pad * tf.e)
        kw = {**kw, "tiled": True}
    write = lambda path, zf=zf, crs=crs, tf=tf, kw=kw: _write_dem(path, zf, crs, tf, **kw)
    return Case(f"var-{variant}", "variant", scen, {"terrain.tif": write})


def cases(seed: int, quick: bool, variants: bool = False) -> list[Case]:
    if variants:
        return [gen_variant(v, seed, quick=quick) for v in VARIANTS]
    if quick:
        return [gen_geo("builtin", seed, quick=True), gen_swarm(16, seed, quick=True),
                gen_tight("corridor", seed, quick=True), gen_single(seed, quick=True)]
    out = [gen_geo(v, seed + i, quick=False) for i, v in enumerate(("builtin", "metres", "utm", "large"))]
    out += [gen_tight(v, seed + i) for i, v in enumerate(("corridor", "edge", "blocked", "overlap"))]
    out += [gen_single(seed + i) for i in range(3)]
    out += [gen_swarm(n, seed + n) for n in (16, 32, 64)]
    # A drone's band (30-120 m above the ground): terrain following (fdsjax._follow).
    out += [gen_geo("band", seed), gen_swarm(16, seed + 16, band=True)]
    return out


# ---------------------------------------------------------------------------------------------
# Running a case through the CLI
# ---------------------------------------------------------------------------------------------

_NONFINITE = re.compile(r"\b(NaN|-?Infinity|nan|-?inf)\b")


def _error_lines(stderr: str) -> list[str]:
    """What a user reads of a failure: fdsjax's error lines, else XLA's fatal (``F...``) log
    lines (an abort prints a C++ stack after them), else the traceback's or stream's tail."""
    lines = stderr.strip().splitlines()
    for pick in (lambda ln: ln.startswith(("fdsjax: error:", "  - ")),
                 lambda ln: re.match(r"F\d{4} ", ln) is not None):
        got = [ln for ln in lines if pick(ln)]
        if got:
            return got[-5:]
    return lines[-5:] or ["(no message)"]


def cli_subprocess(args, env, timeout):
    """``fdsjax ARGS`` in a fresh process: (exit code or None on timeout, stdout, stderr, s)."""
    t0 = time.perf_counter()
    try:
        p = subprocess.run([sys.executable, "-m", "fdsjax.cli", *args], capture_output=True,
                           text=True, env=env, timeout=timeout, cwd=ROOT, check=False)
        return p.returncode, p.stdout, p.stderr, time.perf_counter() - t0
    except subprocess.TimeoutExpired as e:  # its output comes as bytes, whatever text= says
        text = [x.decode(errors="replace") if isinstance(x, bytes) else (x or "")
                for x in (e.stdout, e.stderr)]
        return None, text[0], text[1] + f"\nfdsjax-stress: timed out after {timeout} s\n", \
            time.perf_counter() - t0


def cli_inprocess(args, env=None, timeout=None):
    """``fdsjax.cli.main(ARGS)`` in this process, as `cli_subprocess` reports it (an exception
    out of main is exit code 1 with its traceback on stderr, as a user would see it)."""
    import contextlib
    import io
    import traceback

    from fdsjax.cli import main as cli_main

    out, err = io.StringIO(), io.StringIO()
    t0 = time.perf_counter()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            rc = cli_main(list(args))
        except SystemExit as e:
            rc = e.code if isinstance(e.code, int) else 1
        except Exception:  # noqa: BLE001  (what a user would see: the traceback)
            traceback.print_exc()
            rc = 1
    return rc, out.getvalue(), err.getvalue(), time.perf_counter() - t0


def ompl_best(single: dict, budget: float, seed: int) -> dict:
    """OMPL's shortest path of each planner (bench_ompl.py's setup) and the best."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from bench_ompl import ompl_runs

    kw = {"start": single["start"], "goal": single["goal"], "box": single["box"]}
    lengths = {p: ompl_runs(single["discs"], [seed], budget, planner=p, **kw)[0][0]
               for p in OMPL_PLANNERS}
    return {"per_planner": lengths, "best": min(lengths.values())}


def run_case(case: Case, out: Path, env: dict, *, timeout: float, ompl_time: float | None,
             seed: int, cli=cli_subprocess) -> dict:
    """Write the case under out/NAME, plan it and verify it with `cli`; one result row."""
    d = out / case.name
    if d.exists():
        shutil.rmtree(d)
    d.mkdir(parents=True)
    for name, writer in case.files.items():
        writer(d / name)
    cfg = d / "scenario.toml"
    cfg.write_text(toml_text(case.scenario) + "\n")
    plan_dir = d / "plan"
    rc, so, se, wall = cli(["run", str(cfg), "--out", str(plan_dir), "--no-figures"], env, timeout)
    (d / "run.log").write_text(f"exit {rc}\n--- stdout\n{so}\n--- stderr\n{se}\n")
    row = {"case": case.name, "class": case.cls, "n_uav": len(case.scenario["uav"]),
           "n_target": len(case.scenario["target"]), "n_radar": len(case.scenario.get("radar", [])),
           "n_nofly": len(case.scenario.get("nofly", [])), "exit": rc, "wall_s": wall,
           "warnings": [ln.split("warning: ", 1)[1] for ln in se.splitlines() if "warning: " in ln],
           "traceback": rc is not None and (rc not in (0, 2, 3) or "Traceback" in se),
           "timed_out": rc is None}
    if rc == 2 or row["traceback"] or rc is None:
        row["error"] = _error_lines(se)
    pj = plan_dir / "plan.json"
    if rc in (0, 3) and pj.exists():
        text = pj.read_text()
        csv = (plan_dir / "trajectories.csv").read_text()
        row["nonfinite"] = bool(_NONFINITE.search(text) or _NONFINITE.search(csv))
        doc = json.loads(text)
        row["verdict"] = "FEASIBLE" if doc["feasible"] else "INFEASIBLE"
        row["violations"] = sorted({v["constraint"] for v in doc["violations"]})
        row["n_violations"] = len(doc["violations"])
        t = doc["timing"]
        row["compile_s"], row["run_s"] = t["compile_s"], t["run_s"]
        row["stages"] = {k: [v["compile_s"], v["run_s"]] for k, v in t.get("stages", {}).items()}
        lengths, straight = [], []
        for r in doc["routes"]:
            tr = np.asarray(r["trajectory"], float)
            lengths.append(float(r["length"]))
            straight.append(float(np.linalg.norm(tr[-1] - tr[0])))
        L, S = np.array(lengths), np.array(straight)
        row["length"] = float(L.sum())
        row["ratio_straight"] = float(L.sum() / S.sum()) if S.sum() > 0 else None
        row["worst_ratio_straight"] = float(np.max(L / np.maximum(S, 1e-9))) if len(L) else None
        row["objective"] = doc["objective"]["total"]
        row["gap_to_lower_bound"] = doc["objective"].get("gap_to_lower_bound")
        vrc, vso, vse, _ = cli(["verify", str(plan_dir)], env, timeout)
        m = re.search(r"(\d+) violation\(s\), (\d+) not reported", vso)
        row["verify_exit"] = vrc
        row["verify_found"] = int(m.group(1)) if m else None
        row["verify_unreported"] = int(m.group(2)) if m else None
        row["verify_agrees"] = bool(m) and vrc in (0, 3) and int(m.group(2)) == 0 and (
            (vrc == 0) == doc["feasible"])
        if not m:
            row["verify_error"] = (vse.strip().splitlines() or ["(no message)"])[-3:]
        row["safety"] = bool(row["nonfinite"] or row["traceback"]
                             or (doc["feasible"] and (row["verify_found"] or 0) > 0)
                             or (row["verify_unreported"] or 0) > 0)
        if case.single is not None:
            sys.path.insert(0, str(ROOT / "tests"))
            from oracle import shortest_path_around_discs

            sg = case.single
            row["floor"] = shortest_path_around_discs(sg["start"], sg["goal"], sg["discs"])
            row["ratio_floor"] = row["length"] / row["floor"]
            if ompl_time:
                try:
                    o = ompl_best(sg, ompl_time, seed)
                    row["ompl"] = o["per_planner"]
                    row["ompl_best"] = o["best"]
                    row["ratio_ompl"] = row["length"] / o["best"]
                except ImportError as e:
                    row["ompl_error"] = f"ompl not installed ({e}): pip install -e .[bench]"
    else:
        row["safety"] = bool(row["traceback"])
    return row


# ---------------------------------------------------------------------------------------------
# Report
# ---------------------------------------------------------------------------------------------

def _f(x, fmt="{:.3f}"):
    return "" if x is None else fmt.format(x)


def table(rows: list[dict]) -> str:
    head = ("| case | UAVs × points, radars, no-fly | exit | verdict (violations) | verify agrees | "
            "wall s | compile s | run s | length / straight (worst route) | / OMPL best | / floor | "
            "non-finite | SAFETY |")
    lines = [head, "|" + " --- |" * head.count("|")[:-1] if False else "|" + " --- |" * (head.count("|") - 1)]
    for r in rows:
        verdict = r.get("verdict", "")
        if r.get("violations"):
            verdict += f" ({r['n_violations']}: {', '.join(r['violations'])})"
        if r.get("error"):
            verdict += " " + r["error"][-1][:120]
        lines.append(
            f"| {r['case']} | {r['n_uav']} × {r['n_target']}, {r['n_radar']}, {r['n_nofly']} "
            f"| {'timeout' if r.get('timed_out') else r['exit']} "
            f"| {verdict} | {'' if 'verify_agrees' not in r else ('yes' if r['verify_agrees'] else 'NO')} "
            f"| {r['wall_s']:.1f} | {_f(r.get('compile_s'), '{:.1f}')} | {_f(r.get('run_s'), '{:.2f}')} "
            f"| {_f(r.get('ratio_straight'), '{:.4f}')} ({_f(r.get('worst_ratio_straight'), '{:.3f}')}) "
            f"| {_f(r.get('ratio_ompl'), '{:.4f}')} | {_f(r.get('ratio_floor'), '{:.4f}')} "
            f"| {'YES' if r.get('nonfinite') else 'no' if 'nonfinite' in r else ''} "
            f"| {'**YES**' if r['safety'] else 'no'} |")
    return "\n".join(lines)


def figure(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rs = [r for r in rows if r.get("ratio_straight")]
    if not rs:
        return
    fig, ax = plt.subplots(figsize=(max(6, 0.6 * len(rs) + 2), 4))
    x = np.arange(len(rs))
    col = ["tab:green" if r.get("verdict") == "FEASIBLE" else "tab:red" for r in rs]
    ax.bar(x - 0.2, [r["ratio_straight"] for r in rs], 0.4, color=col, label="length / straight line")
    ax.bar(x + 0.2, [r.get("ratio_ompl") or 0 for r in rs], 0.4, color="tab:blue", label="length / OMPL best")
    ax.axhline(1.0, color="k", lw=0.8)
    ax.set_xticks(x, [r["case"] for r in rs], rotation=45, ha="right")
    ax.set_ylim(0.9, max(1.3, max(r["ratio_straight"] for r in rs) * 1.05))
    ax.set_ylabel("flown length ratio")
    ax.set_title("fdsjax stress cases (green: feasible, red: infeasible)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a handful of small cases, small budgets")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="out/stress", help="work folder (scenarios, plans, cache)")
    ap.add_argument("--cases", nargs="+", default=None, help="only these case names")
    ap.add_argument("--variants", action="store_true",
                    help="the variant class instead (var-NAME: other CRSs, nodata, feet, crs_xy, "
                    "absolute z, speeds, ranges, an edge point; see VARIANTS)")
    ap.add_argument("--ompl-time", type=float, default=None,
                    help="OMPL planning budget per planner, s (default 1.0; --quick 0.5; 0: no OMPL)")
    ap.add_argument("--timeout", type=float, default=1800, help="per CLI call, s")
    ap.add_argument("--keep", default=None, help="copy failing cases' scenarios here")
    ap.add_argument("--results", default=None, help="results stem (default benchmarks/stress_results;"
                    " --quick: OUT/stress_results)")
    args = ap.parse_args(argv)
    out = Path(args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    ompl_time = args.ompl_time if args.ompl_time is not None else (0.5 if args.quick else 1.0)
    env = {**os.environ, "FDSJAX_CACHE_DIR": str(out / "cache"),
           "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep)}
    todo = [c for c in cases(args.seed, args.quick, args.variants)
            if not args.cases or c.name in args.cases]
    rows = []
    t_all = time.perf_counter()
    stem = Path(args.results) if args.results else (
        out / "stress_results" if args.quick else ROOT / "benchmarks" / "stress_results")
    for c in todo:
        print(f"== {c.name} ({c.cls}: {len(c.scenario['uav'])} UAVs, {len(c.scenario['target'])} points)",
              flush=True)
        row = run_case(c, out, env, timeout=args.timeout, ompl_time=ompl_time, seed=args.seed)
        rows.append(row)
        print("   " + json.dumps({k: row.get(k) for k in (
            "exit", "verdict", "violations", "verify_agrees", "wall_s", "compile_s", "run_s",
            "ratio_straight", "ratio_ompl", "ratio_floor", "nonfinite", "safety", "error")}), flush=True)
        if args.keep and (row["safety"] or row["exit"] not in (0,) or not row.get("verify_agrees", True)):
            k = Path(args.keep) / f"{c.name}-seed{args.seed}"
            k.mkdir(parents=True, exist_ok=True)
            for p in (out / c.name).iterdir():
                if p.is_file():
                    shutil.copy(p, k / p.name)
        # The rows so far, after every case (a long run stopped early keeps them).
        stem.with_suffix(".partial.json").write_text(json.dumps(rows, indent=1) + "\n")
    total = time.perf_counter() - t_all
    stem.with_suffix(".partial.json").unlink(missing_ok=True)
    meta = {"seed": args.seed, "quick": args.quick, "ompl_time_s": ompl_time,
            "total_s": total, "machine": f"{platform.node()} {platform.machine()}, "
            f"{os.cpu_count()} CPUs, load {os.getloadavg()[0]:.1f} at the end",
            "python": sys.version.split()[0]}
    stem.with_suffix(".json").write_text(json.dumps({"meta": meta, "cases": rows}, indent=1) + "\n")
    md = (f"# fdsjax stress run\n\n`python benchmarks/bench_stress.py{' --quick' if args.quick else ''}"
          f" --seed {args.seed}`: {len(rows)} cases in {total / 60:.1f} min; {meta['machine']}.\n"
          "Ratios are flown length over the straight line (sum over the plan's routes; the worst "
          "route in brackets), over OMPL's best of RRT*, Informed RRT* and BIT* "
          f"({ompl_time} s each) and over the 2-D floor.\n\n" + table(rows) + "\n")
    stem.with_suffix(".md").write_text(md)
    figure(rows, stem.parent / (stem.name.replace("results", "lengths") + ".png"))
    print(table(rows))
    bad = [r["case"] for r in rows if r["safety"]]
    print(f"{len(rows)} cases, {total:.0f} s; SAFETY findings: {bad or 'none'}")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
