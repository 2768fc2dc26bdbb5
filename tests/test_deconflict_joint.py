"""De-confliction's joint moves (fdsjax._deconflict): a conflict no single UAV's speed change
lowers, cleared by changing two UAVs together.

The case (straight routes, km, km/h): UAV 0 flies (0, 0) -> (20, 0) at [40, 50]; UAV 1
(fixed speed 50) crosses it at (10, 0) at the same instant under the timing rule; UAV 2
(slow, [8, 12]) crosses UAV 0's route at (14, 0) just after UAV 0 passes at top speed.
Every slow-down of UAV 0 that clears UAV 1 brings it to (14, 0) while UAV 2 is there, so no
single change lowers the conflict count (the greedy stalls); slowing UAV 0 and UAV 2 together
clears both. Reference: test_assign's exact closest approach of polylines at constant speed
(float64, no grid), brute force over the de-confliction's speed grid.
"""

from __future__ import annotations

import itertools

import jax.numpy as jnp
import numpy as np
from test_assign import exact_separation, polyline_problem

from fdsjax._assign import AssignProblem, evaluate_assignment
from fdsjax._deconflict import deconflict

MIN_SEP = 0.5
STARTS = [[0.0, 0.0, 0.0], [10.0, -10.0, 0.0], [14.0, -3.96, 0.0]]
TARGETS = [[20.0, 0.0, 0.0], [10.0, 40.0, 0.0], [14.0, 3.0, 0.0]]
VMIN, VMAX = np.array([40.0, 50.0, 8.0]), np.array([50.0, 50.0, 12.0])


def _problem() -> dict:
    return polyline_problem(STARTS, TARGETS, min_sep=MIN_SEP, n_time=512, samples=9,
                            vmin=VMIN, vmax=VMAX)


def _grid(k: int) -> np.ndarray:
    """The speeds the de-confliction tries for UAV k: vmax * (1 - x), x on a quadratic grid
    up to 1 - vmin / vmax (40 points)."""
    x = (1 - VMIN[k] / VMAX[k]) * np.linspace(0, 1, 40) ** 2
    return np.unique(VMAX[k] * (1 - x))


def _exact(d, speed) -> np.ndarray:
    """Exact closest approaches [3, 3] of every pair (upper triangle) at ``speed``, no wait."""
    perm = np.arange(3)
    dist = d["length"][perm, perm]
    sched = {"wait": np.zeros(3), "flight": dist / speed}
    out = np.full((3, 3), np.inf)
    for i, j in itertools.combinations(range(3), 2):
        out[i, j] = exact_separation(d, perm, sched, i, j)
    return out


def test_joint_move_clears_what_no_single_move_lowers():
    d = _problem()
    # The reference: at top speed only (0, 1) conflicts; no single change of a UAV in the
    # conflict on the grid (UAV 1 has one speed) lowers the count; a joint one of UAVs 0
    # and 2 clears every pair.
    sep0 = _exact(d, VMAX)
    assert np.argwhere(sep0 < MIN_SEP).tolist() == [[0, 1]]
    for v in _grid(0):
        assert (_exact(d, np.array([v, 50.0, 12.0])) < MIN_SEP).sum() >= 1
    clear = [(a, b) for a in _grid(0) for b in _grid(2)
             if _exact(d, np.array([a, 50.0, b])).min() >= MIN_SEP * 1.05]
    assert clear
    p = AssignProblem(**d)
    perm = jnp.arange(3)
    r = evaluate_assignment(p, perm)
    assert int(r.n_violations) == 1
    # Single changes only (the greedy): nothing lowers the total.
    assert deconflict(p, r, joint=False) is None
    got = deconflict(p, r)
    assert got is not None and got["conflicts_before"] == 1 and got["conflicts_after"] == 0
    speed, wait = got["speed"], got["wait"]
    assert np.all(speed >= VMIN) and np.all(speed <= VMAX) and np.all(wait == 0)
    assert set(got["changed"]) == {0, 2}
    assert _exact(d, speed).min() >= MIN_SEP
    # The plan's check of that timing: feasible, its total the reference's Eq. (11)
    # (distance + the longest flight, no violation).
    chk = evaluate_assignment(p, perm, speed=jnp.asarray(speed, jnp.float32),
                              wait=jnp.asarray(wait, jnp.float32))
    assert int(chk.n_violations) == 0
    dist = d["length"][np.arange(3), np.arange(3)]
    ref = dist.sum() + (dist / speed).max()
    np.testing.assert_allclose(float(chk.total), ref, rtol=1e-5)
