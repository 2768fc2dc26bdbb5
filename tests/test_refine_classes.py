"""The refinement of few routes also starts from the shortest 2-D routes of the best homotopy
classes (`fdsjax._tangent.route_starts`, `_plan._refine_starts`).

Reference: the exact 2-D shortest path around the disc (tests/oracle.py). A route polished
on the longer side of a disc stays there under the refinement's descent (it keeps its side);
with the class starts the refined route is on the shorter side, within 0.1 % of the floor.
"""

from __future__ import annotations

import types

import equinox as eqx
import jax.numpy as jnp
import jax.random as jr
import numpy as np

from fdsjax import ADEA, PairsProblem, Scenario, polish, solve_pairs
from fdsjax import _plan
from fdsjax._refine import refine_assigned
from oracle import shortest_path_around_discs

DISC = (50.0, 30.5, 8.0)  # just above the line: the upper side is 0.43 % longer
START, GOAL = (5.0, 30.0), (95.0, 30.0)


def _scenario():
    return Scenario.from_dict({
        "name": "one-disc", "unit": "km",
        "terrain": {"source": "flat", "height": 0.0, "fit_box": [0, 100, 0, 60]},
        "airspace": {"ceiling": 3.0},
        "uav": [{"start": [*START, 1.0], "max_range": 500, "speed": [20, 30], "max_time": 10,
                 "payload": 1}],
        "target": [{"position": [*GOAL, 1.0]}],
        "nofly": [{"center": list(DISC[:2]), "radius": DISC[2], "height": 100.0}],
        "planner": {"population": 10, "generations": 10, "key_points": 5, "groups": 5,
                    "pa": [8, 12, 1], "aux_offset": [4, 0, 1], "refine_factor": 8},
    })


def _y_at_disc(traj):
    traj = np.asarray(traj, float)
    return float(np.interp(DISC[0], traj[:, 0], traj[:, 1]))


def test_refinement_reaches_the_shorter_side():
    s = _scenario()
    prob = PairsProblem.from_scenario(s)
    sol = solve_pairs(prob, ADEA(population=10, groups=5), key=jr.key(0), generations=10)
    # A route over the top of the disc (its middle key points 1.4 radii above the centre),
    # polished from there alone: it stays on the longer side.
    x = np.linspace(20.0, 80.0, 5)
    y = DISC[1] + np.array([0.5, 1.4, 1.4, 1.4, 0.5]) * DISC[2]
    kp = np.asarray(sol.key_points).copy()
    kp[0, 0, :, 0], kp[0, 0, :, 1] = x, y
    top = eqx.tree_at(lambda p: p.key_points, sol, jnp.asarray(kp, sol.key_points.dtype))
    top, info = polish(prob, top, steps=60, starts=1)
    assert bool(info.checks_ok[0, 0]) and _y_at_disc(top.trajectory[0, 0]) > DISC[1] + DISC[2]
    floor = shortest_path_around_discs(START, GOAL, [DISC])
    starts = _plan._refine_starts(prob, top, np.array([0]), 8)
    assert starts is not None and starts.shape == (1, _plan.REFINE_CLASSES, 40, 2)
    out, _, _ = refine_assigned(s, prob, top, np.array([0]), factor=8, starts_xy=starts)
    assert out is not None and bool(out["accepted"][0])
    after = float(out["length"][0])
    assert _y_at_disc(out["trajectory"][0]) < DISC[1] - DISC[2]  # now below the disc
    assert floor * (1 - 1e-5) <= after <= floor * 1.001, after / floor


def test_refine_starts_only_for_few_pairs():
    many = types.SimpleNamespace(searched=None, length=np.zeros((3, 3)))
    assert _plan._refine_starts(None, many, np.arange(3), 8) is None
