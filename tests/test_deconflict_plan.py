"""De-confliction by timing through `plan()` (the wiring after the check, `_plan.plan`'s
``checked``): two routes that cross at the same instant under the timing rule, in the only
assignment that keeps the payloads. The exact enumeration prefers the other one (one
payload violation, shorter, against one separation conflict); the plan also checks the
other methods' assignments with their conflicts re-timed, and that one is feasible.

Reference: the planned trajectories and their sample times, flown straight at constant
speed between samples, compared on a fine common time grid (float64 numpy); the timing
rule's own crossing (both at top speed, no wait) is computed the same way.
"""

from __future__ import annotations

import numpy as np

from fdsjax import Scenario, plan
from fdsjax._plan import plan_violations

MIN_SEP = 2.0


def _scenario():
    # UAV 0 flies (0, 0) -> (100, 0), UAV 1 (50, -50) -> (50, 50): the only assignment (the
    # second mission point needs UAV 1's payload); both reach (50, 0) after 50 km.
    return Scenario.from_dict({
        "name": "crossing", "unit": "km", "min_separation": MIN_SEP,
        "terrain": {"source": "flat", "height": 0.0, "fit_box": [-10, 110, -60, 60]},
        "uav": [{"start": [0.0, 0.0, 1.0], "max_range": 300, "speed": [60, 100],
                 "max_time": 5, "payload": 1},
                {"start": [50.0, -50.0, 1.0], "max_range": 300, "speed": [60, 100],
                 "max_time": 5, "payload": 2}],
        "target": [{"position": [100.0, 0.0, 1.0], "payload": 1},
                   {"position": [50.0, 50.0, 1.0], "payload": 2}],
        "planner": {"population": 10, "generations": 10, "key_points": 4, "groups": 5},
    })


def _min_distance(traj, t, grid):
    """Closest distance of UAVs 0 and 1 on `grid` (h), each at rest outside its flight."""
    pos = [np.stack([np.interp(grid, t[i], traj[i][:, k]) for k in range(3)], 1)
           for i in range(2)]
    return float(np.min(np.linalg.norm(pos[0] - pos[1], axis=1)))


def test_plan_retimes_a_same_time_crossing():
    s = _scenario()
    pl = plan(s)
    traj = np.asarray(pl.trajectory, float)
    t = np.asarray(pl.time_h, float)
    assert np.array_equal(np.asarray(pl.assignment.perm), [0, 1])
    grid = np.linspace(0.0, t.max(), 200_001)
    # The timing rule (both at 100 km/h from t = 0) would meet at the crossing.
    length = np.concatenate([np.zeros((2, 1)), np.cumsum(
        np.linalg.norm(np.diff(traj, axis=1), axis=2), axis=1)], axis=1)
    assert _min_distance(traj, length / 100.0, np.linspace(0, length.max() / 100.0, 200_001)) < MIN_SEP
    # The plan's timing keeps the separation, each UAV inside its speed window.
    assert _min_distance(traj, t, grid) >= MIN_SEP * (1 - 1e-4)
    speed = length[:, -1] / (t[:, -1] - t[:, 0])
    assert np.all(speed >= 60 * (1 - 1e-4)) and np.all(speed <= 100 * (1 + 1e-4))
    assert speed.min() < 100 * (1 - 1e-3)  # one of them was slowed
    assert plan_violations(pl, s) == []


def test_retime_candidates_are_the_other_methods_then_the_next_best_by_eq11():
    # Reference: every permutation scored one at a time (evaluate_assignment), sorted by
    # total (ties by lexicographic order); the candidates skip the chosen one and the other
    # methods' and keep at most RETIME_RUNNERS_UP.
    import itertools

    import jax.numpy as jnp

    from fdsjax._assign import MethodScore, evaluate_assignment
    from fdsjax._plan import RETIME_RUNNERS_UP, _retime_candidates, assign_problem

    s = Scenario.from_dict({
        "name": "three", "unit": "km",
        "terrain": {"source": "flat", "height": 0.0, "fit_box": [-10, 110, -10, 110]},
        "uav": [{"start": [0.0, 10.0 * i, 1.0], "max_range": 400, "speed": [60, 100],
                 "max_time": 5, "payload": 1} for i in range(3)],
        "target": [{"position": [100.0, 30.0 * j, 1.0]} for j in range(3)],
        "planner": {"population": 10, "generations": 10, "key_points": 4, "groups": 5},
    })
    pl = plan(s, polish=False)  # the DE's routes: no polish or refinement to compile
    aprob = assign_problem(s, pl.pairs)
    perms = list(itertools.permutations(range(3)))
    totals = [float(evaluate_assignment(aprob, jnp.asarray(q)).total) for q in perms]
    order = [perms[i] for i in sorted(range(len(perms)), key=lambda i: (totals[i], i))]
    chosen, other = order[0], order[3]
    info = {"methods": {"x": MethodScore(np.asarray(other), np.float32(totals[perms.index(other)]),
                                         np.int32(0))}}
    got = _retime_candidates(s, pl.pairs, info, np.asarray(chosen))
    assert [tuple(q.tolist()) for q, _ in got][0] == other
    assert got[0][1] == "another method's"
    want = [q for q in order if q not in (chosen, other)][:RETIME_RUNNERS_UP]
    assert [tuple(q.tolist()) for q, _ in got[1:]] == want
    assert all(w == "the enumeration's next best" for _, w in got[1:])
