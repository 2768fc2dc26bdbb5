"""De-confliction by timing (fdsjax._deconflict) against an exact float64 reference.

The reference is test_assign's closest approach of two polylines flown at constant speed on
merged sample times (no grid) and its float64 timing; the de-confliction scores candidates
with the check's own evaluation, so these tests can fail on either.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest
from test_assign import exact_separation, polyline_problem

from fdsjax._assign import AssignProblem, evaluate_assignment
from fdsjax._deconflict import deconflict

# Two UAVs whose routes cross at the same instant under the timing rule (both at vmax,
# both 2 * sqrt(2) km long): one conflict, min distance 0.
STARTS = [[0.0, 0.0, 0.0], [0.0, 2.0, 0.0]]
TARGETS = [[2.0, 2.0, 0.0], [2.0, 0.0, 0.0]]


def _crossing(**kw) -> dict:
    return polyline_problem(STARTS, TARGETS, min_sep=0.2, n_time=256, samples=9, **kw)


def _ref_timing(d, perm, speed, wait):
    dist = np.array([d["length"][i, perm[i]] for i in range(len(perm))])
    flight = dist / speed
    return dict(speed=speed, wait=wait, flight=flight, arrival=wait + flight, dist=dist)


@pytest.mark.parametrize("window", ["speed", "wait"])
def test_deconflict_clears_a_same_time_crossing(window):
    """The timing rule crosses at the same instant (exact distance 0); the new timing keeps
    the speeds and waits in their windows and clears min_sep by the exact reference."""
    if window == "speed":  # speeds 30-50, no wait
        d = _crossing()
    else:  # one speed, waits up to 0.2 h
        d = _crossing(vmin=np.full(2, 40.0), vmax=np.full(2, 40.0), wmax=np.full(2, 0.2))
    perm = np.array([0, 1])
    p = AssignProblem(**d)
    r = evaluate_assignment(p, jnp.asarray(perm))
    s0 = _ref_timing(d, perm, np.asarray(r.speed, float), np.asarray(r.wait, float))
    assert exact_separation(d, perm, s0, 0, 1) == pytest.approx(0.0, abs=1e-6)
    assert int(r.n_violations) == 1
    got = deconflict(p, r)
    assert got is not None and got["conflicts_before"] == 1 and got["conflicts_after"] == 0
    speed, wait = got["speed"], got["wait"]
    assert np.all(speed >= d["vmin"]) and np.all(speed <= d["vmax"])
    assert np.all(wait >= d["wmin"]) and np.all(wait <= d["wmax"])
    s1 = _ref_timing(d, perm, speed, wait)
    assert exact_separation(d, perm, s1, 0, 1) >= d["min_sep"]
    # Its total by the reference: distance + the longest flight, no violation.
    assert got["total"] == pytest.approx(s1["dist"].sum() + s1["flight"].max(), rel=1e-5)
    if window == "wait":  # the speed cannot change: a wait did it, at no time cost
        assert got["total"] == pytest.approx(s0["dist"].sum() + s0["flight"].max(), rel=1e-5)


def test_deconflict_none_without_a_window():
    """One speed, no wait: no timing can change, the conflict stays (None)."""
    d = _crossing(vmin=np.full(2, 40.0), vmax=np.full(2, 40.0))
    p = AssignProblem(**d)
    r = evaluate_assignment(p, jnp.array([0, 1]))
    assert int(r.n_violations) == 1
    assert deconflict(p, r) is None
