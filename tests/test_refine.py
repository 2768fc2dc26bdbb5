"""Post-assignment refinement (fdsjax._refine): the flown routes on a finer basis.

References: scipy's B-spline evaluation (knot insertion is the same curve), the exact 2-D
shortest path around the discs (tests/oracle.py: no route may be shorter, the refined one
gets close), the verifier's own float64 distance and turn code.
"""

from __future__ import annotations


import jax.random as jr
import numpy as np
import pytest
from scipy.interpolate import BSpline

from fdsjax import ADEA, PairsProblem, Scenario, polish, solve_pairs
from fdsjax._refine import fine_count, insertion_matrix, refine_assigned, window_turn_deg
from fdsjax._verify import _nofly_distance, max_turn_deg
from oracle import shortest_path_around_discs

DISCS = [(35.0, 31.0, 7.0), (65.0, 27.0, 6.0)]
START, GOAL = (5.0, 30.0), (95.0, 30.0)


def _knots(c):
    return np.concatenate([np.zeros(4), np.arange(1, c - 3) / (c - 3), np.ones(4)])


@pytest.mark.parametrize("c, factor", [(8, 2), (8, 8), (6, 3)])
def test_knot_insertion_is_the_same_curve(c, factor):
    rng = np.random.default_rng(c * factor)
    p = rng.normal(size=(c, 3))
    cf = fine_count(c, factor)
    q = insertion_matrix(c, cf) @ p
    t = np.linspace(0, 1, 333)
    np.testing.assert_allclose(BSpline(_knots(cf), q, 3)(t), BSpline(_knots(c), p, 3)(t),
                               atol=1e-10)
    np.testing.assert_allclose(q[[0, -1]], p[[0, -1]], atol=1e-12)
    with pytest.raises(ValueError):
        insertion_matrix(8, 12)  # 9 fine spans do not contain 5 coarse ones


def _scenario(radii_scale=1.0):
    return Scenario.from_dict({
        "name": "two-discs", "unit": "km",
        "terrain": {"source": "flat", "height": 0.0, "fit_box": [0, 100, 0, 60]},
        "airspace": {"ceiling": 3.0},
        "uav": [{"start": [*START, 1.0], "max_range": 500, "speed": [20, 30], "max_time": 10,
                 "payload": 1}],
        "target": [{"position": [*GOAL, 1.0]}],
        "nofly": [{"center": [x, y], "radius": r * radii_scale, "height": 100.0}
                  for x, y, r in DISCS],
        "planner": {"population": 10, "generations": 30, "key_points": 5, "groups": 5,
                    "pa": [8, 12, 1], "aux_offset": [4, 0, 1], "refine_factor": 8},
    })


@pytest.fixture(scope="module")
def solved():
    s = _scenario()
    prob = PairsProblem.from_scenario(s)
    sol = solve_pairs(prob, ADEA(population=10, groups=5), key=jr.key(1), generations=30)
    sol, _ = polish(prob, sol, steps=60, sides=2)
    out, _, _ = refine_assigned(s, prob, sol, np.array([0]), factor=8)
    return s, prob, sol, out


def test_refinement_shortens_toward_the_floor_and_keeps_every_check(solved):
    s, _, sol, out = solved
    assert out is not None and bool(out["accepted"][0])
    floor = shortest_path_around_discs(START, GOAL, DISCS)
    before, after = float(sol.length[0, 0]), float(out["length"][0])
    traj, ctrl = np.asarray(out["trajectory"][0], np.float64), out["control_points"][0]
    flown = float(np.linalg.norm(np.diff(traj, axis=0), axis=1).sum())
    assert flown == pytest.approx(after, rel=1e-5)
    assert floor * (1 - 1e-5) <= after < before  # never longer, never through a disc
    # The refined route closes most of the polished route's gap to the geometric limit.
    assert after / floor - 1 < 0.5 * (before / floor - 1)
    for x, y, r in DISCS:
        assert _nofly_distance(traj, (x, y), 100.0)[0] >= r * (1 - 1e-4)
    assert ctrl.shape == (fine_count(8, 8), 3)
    assert max_turn_deg(ctrl) <= s.planner.max_turn_deg + 1e-3
    assert window_turn_deg(ctrl, 8) <= s.planner.max_turn_deg + 1e-3
    assert traj[:, 2].max() <= 3.0 + 1e-4 and traj[:, 2].min() >= 0.0


def test_window_turn_against_brute_force():
    rng = np.random.default_rng(3)
    c = np.cumsum(rng.normal(size=(12, 3)), axis=0)
    turns = [max_turn_deg(c[k:k + 3]) for k in range(len(c) - 2)]
    for w in (1, 3, 5):
        want = max(sum(turns[k:k + w]) for k in range(len(turns) - w + 1))
        assert window_turn_deg(c, w) == pytest.approx(want, rel=1e-9)


def test_a_refined_route_that_breaks_a_check_is_refused(solved):
    s, prob, sol, _ = solved
    # The host's float64 checks judge against discs 0.2 % wider than the search saw: the
    # refined route hugs the narrower ones, so it now intrudes and must be refused (the
    # polished route keeps a wider berth where the refinement tightened it).
    wide = _scenario(radii_scale=1.002)
    out, _, _ = refine_assigned(wide, prob, sol, np.array([0]), factor=8)
    assert out is None or not bool(out["accepted"][0])
