"""Mission waypoints whose straight legs keep the trajectory's limits.

A flight controller flies straight legs between a mission's waypoints, not the planned
polyline. `choose_waypoints` picks trajectory samples so that every leg meets every limit
the route is judged by (terrain clearance and the AGL band with the endpoints exempt,
radars, no-fly zones, the ceiling), within half the plan contract's tolerance (`LEG_TOL`,
so the verifier's measure agrees whatever the float rounding): it starts from at
most `MAX_WAYPOINTS` evenly spaced samples and splits any failing leg at its middle sample
until it passes or is one trajectory segment (then the leg is the trajectory and shares its
verdict). The first and last legs are always the trajectory's own first and last segments,
so the endpoints' exemption covers exactly what it covers on the trajectory.

`leg_report` gives the legs' worst values, reported in ``plan.json`` (``routes[k].mission``).
Host side: numpy float64 for the terrain band, the JAX route checks for the threats.
"""

from __future__ import annotations

import math

import jax
import numpy as np

from ._contract import REL_TOL, length_slack
from ._routecheck import route_checks, segment_band

__all__ = ["LEG_TOL", "MAX_WAYPOINTS", "choose_waypoints", "leg_report"]

#: Evenly spaced waypoints a mission starts from (more are added where a leg needs them).
MAX_WAYPOINTS = 50
#: The relative tolerance a chosen leg may use: half the contract's `REL_TOL`. The search
#: for waypoints stops at the first legs that pass, so a leg that cuts a corner can land
#: right at the limit, where this float32 measure and the verifier's float64 one may fall
#: on either side (round 12, the stress harness's var-absz seed 1: a leg 2.0703e-4 km
#: inside a no-fly zone of radius 1.72664 against a slack of 2.069e-4, passed here and
#: failed `fdsjax verify`). Half the tolerance leaves the other half between them.
LEG_TOL = 0.5 * REL_TOL

_legs_checks = jax.jit(jax.vmap(route_checks, in_axes=(0, None)))


def _leg_measures(points, scenario, threats) -> dict:
    """Per-leg measurements of the polyline `points` [W, 3] (W - 1 legs)."""
    air = scenario.airspace
    band = segment_band(points, scenario.terrain, air.min_clearance, air.max_agl)
    legs = np.stack([points[:-1], points[1:]], axis=1)
    n = len(legs)
    size = 1 << max(0, math.ceil(math.log2(n)))  # few compiled shapes
    padded = np.concatenate([legs, np.repeat(legs[:1], size - n, axis=0)])
    rd, nd, zmax = (np.asarray(v, np.float64)[:n] for v in _legs_checks(padded, threats))
    return {**band, "radar": rd, "nofly": nd, "zmax": zmax}


def _legs_ok(m: dict, scenario, scale: float) -> np.ndarray:
    """Which legs meet every limit within `LEG_TOL` (half the contract's `REL_TOL`; the
    float32 rounding slack as in `route_violations`)."""

    def slack(limit):
        return length_slack(limit, scale, LEG_TOL)

    air = scenario.airspace
    ok = m["low"] >= m["need"] - np.vectorize(slack)(m["need"])
    top = m["top"]
    ok &= ~np.isfinite(top) | (m["high"] <= top + np.vectorize(slack)(np.where(np.isfinite(top), top, 0)))
    for r, radar in enumerate(scenario.radars):
        ok &= m["radar"][:, r] >= radar.radius - slack(radar.radius)
    for z, zone in enumerate(scenario.nofly):
        ok &= m["nofly"][:, z] >= zone.radius - slack(zone.radius)
    ceiling = min(scenario.planner.ceiling, air.ceiling)
    ok &= m["zmax"] <= ceiling + slack(ceiling)
    return ok


def choose_waypoints(traj, scenario, *, scale: float, initial: int = MAX_WAYPOINTS,
                     threats=None) -> np.ndarray:
    """Trajectory sample indices to fly to after home (``traj[0]``), the last one included.

    Args:
        traj: [S, 3] the route's trajectory (samples of the flown curve).
        scenario: its `Scenario` (terrain, threats, airspace, planner ceiling).
        scale: the plan's `plan_scale` (float32 rounding slack of length limits).
        initial: evenly spaced samples to start from.
        threats: ``scenario.threats()`` (passed in to build it once per plan).

    Returns:
        Increasing indices in 1..S-1 ending at S-1.
    """
    p = np.asarray(traj, np.float64)
    s = len(p)
    threats = scenario.threats() if threats is None else threats
    idx = np.unique(np.concatenate([
        [0, min(1, s - 1), max(s - 2, 0), s - 1],
        np.round(np.linspace(0, s - 1, min(initial, s))).astype(int),
    ]))
    while True:
        ok = _legs_ok(_leg_measures(p[idx], scenario, threats), scenario, scale)
        split = ~ok & (np.diff(idx) > 1)
        if not split.any():
            return idx[1:]
        mids = (idx[:-1][split] + idx[1:][split]) // 2
        idx = np.unique(np.concatenate([idx, mids]))


def leg_report(points, scenario, threats=None) -> dict:
    """Worst values over the legs of a mission polyline [W, 3] (home first).

    Returns:
        ``min_terrain_clearance`` (lowest clearance over every leg, endpoints included),
        ``max_agl`` (highest height above ground), ``max_z``, ``radar_distance`` [R] and
        ``nofly_distance`` [Z] (closest approach of any leg; inf when never that low).
    """
    p = np.asarray(points, np.float64)
    threats = scenario.threats() if threats is None else threats
    m = _leg_measures(p, scenario, threats)
    return {
        "min_terrain_clearance": float(m["low"].min()),
        "max_agl": float(m["high"].max()),
        "max_z": float(m["zmax"].max()),
        "radar_distance": m["radar"].min(axis=0) if len(scenario.radars) else np.zeros(0),
        "nofly_distance": m["nofly"].min(axis=0) if len(scenario.nofly) else np.zeros(0),
    }
